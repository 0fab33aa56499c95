// The extractor's exact top-k, as an XLA FFI handler (sgrl/onednn.py, sgrl.subgoals):
//   sgrl_dot_top_k (q f32[..., K], keys f32[..., N, K], mask pred[..., N])
//                  -> idx s32[..., k], the k largest q · keys[i] over mask[i]
// in lax.top_k's order: larger first, equal scores the lower index first, over the
// IEEE total order (−NaN < −inf < −0 < +0 < +inf < +NaN), with masked scores −inf.
// It is the exact top-k of its own fp32 scores, each a sum over K in index order
// (tests/test_onednn.py), with fused multiply-adds where the CPU has them (the
// x86-64-v3 and v4 builds; the baseline build rounds each product, so a score can
// differ in its last bit from one CPU to another, as XLA's own matmuls do). The leading dimensions broadcast (a size-1 dimension
// repeats): under vmap the queries are batched and one seed's keys and mask are not.
//
// XLA took 1.4 ms for the scores and the top-5 of 64 queries over N = 10,000 keys
// (experiments.bench_learner), twice per `ours` update (the online and the target
// extractor): 0.47 ms in a [64, 16] × [16, N] matmul and its [64, N] output, the rest
// in the masking and its TopK. Here a block of 16 keys is transposed in registers
// (K = 16; other K through memory), a query's 16 scores are then K vector
// multiply-adds, 8 queries at a time (8 independent chains), and the scores are never
// written out. Each query keeps its k best so far in a small sorted buffer; a block
// of 16 scores is compared with the k-th best at once, and only a block holding a
// better score goes through the scalar insertion (after the first few hundred
// scores, rare). It runs on the calling thread (XLA's): the work is too short for a
// thread team's start.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// A float's position in the total order as a signed integer: negative floats have
// all bits but the sign flipped, so that integer order is float order.
inline int32_t Sortable(float v) {
  int32_t b;
  std::memcpy(&b, &v, sizeof b);
  return b ^ ((b >> 31) & 0x7fffffff);
}

// The float of a Sortable key (the flip keeps the sign bit, so it is its own inverse).
inline float FromSortable(int32_t s) {
  const int32_t b = s ^ ((s >> 31) & 0x7fffffff);
  float v;
  std::memcpy(&v, &b, sizeof v);
  return v;
}

// The k best (key, index) of one row so far, best first. Indices are offered in
// increasing order, so an equal key never displaces one already held.
struct Best {
  int64_t k, n = 0;
  int32_t* keys;
  int32_t* idx;

  Best(int64_t k, int32_t* keys, int32_t* idx) : k(k), keys(keys), idx(idx) {}

  void Offer(int32_t key, int32_t i) {
    if (n == k && key <= keys[k - 1]) return;
    int64_t j = n < k ? n++ : k - 1;
    for (; j > 0 && keys[j - 1] < key; --j) {
      keys[j] = keys[j - 1];
      idx[j] = idx[j - 1];
    }
    keys[j] = key;
    idx[j] = i;
  }
};

typedef float V16 __attribute__((vector_size(64), aligned(4), may_alias));
typedef int32_t I16 __attribute__((vector_size(64), aligned(4), may_alias));
constexpr int64_t kLanes = 16;  // keys per block: one vector of scores
constexpr int64_t kRows = 8;    // queries per block: eight independent FMA chains

// Whether every lane of a comparison is true (−1), as a tree of halvings.
inline bool AllTrue(I16 x) {
#if defined(__clang__) || __GNUC__ >= 12
  typedef int32_t I8 __attribute__((vector_size(32)));
  typedef int32_t I4 __attribute__((vector_size(16)));
  const I8 a = __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7) &
               __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15);
  const I4 b = __builtin_shufflevector(a, a, 0, 1, 2, 3) & __builtin_shufflevector(a, a, 4, 5, 6, 7);
  return (b[0] & b[1] & b[2] & b[3]) != 0;
#else
  int32_t all = -1;
  for (int i = 0; i < 16; ++i) all &= x[i];
  return all != 0;
#endif
}

// A 16 × 16 block transposed in registers: four stages, each swapping the off-diagonal
// d × d sub-blocks of every 2d × 2d block (64 two-source shuffles in all).
#if defined(__clang__) || __GNUC__ >= 12
template <int D, size_t... I>
inline V16 SwapLo(V16 a, V16 b, std::index_sequence<I...>) {
  return __builtin_shufflevector(a, b, ((I & D) ? 16 + I - D : I)...);
}
template <int D, size_t... I>
inline V16 SwapHi(V16 a, V16 b, std::index_sequence<I...>) {
  return __builtin_shufflevector(a, b, ((I & D) ? 16 + I : I + D)...);
}
template <int D>
__attribute__((always_inline)) inline void Stage(V16* r) {
  for (int i = 0; i < 16; ++i) {
    if (i & D) continue;
    const V16 a = r[i], b = r[i | D];
    r[i] = SwapLo<D>(a, b, std::make_index_sequence<16>{});
    r[i | D] = SwapHi<D>(a, b, std::make_index_sequence<16>{});
  }
}
#endif
__attribute__((always_inline)) inline void Transpose16(V16* r) {
#if defined(__clang__) || __GNUC__ >= 12  // __builtin_shufflevector
  Stage<8>(r);
  Stage<4>(r);
  Stage<2>(r);
  Stage<1>(r);
#else  // (older compilers: through memory, lane by lane)
  V16 t[16];
  for (int i = 0; i < 16; ++i)
    for (int j = 0; j < 16; ++j) t[j][i] = r[i][j];
  for (int i = 0; i < 16; ++i) r[i] = t[i];
#endif
}

// The 16 scores of a block of keys for kRows queries: acc[r] = Σ_j q[r, j] kt[j],
// in index order. KD > 0 fixes K at compile time (the loop unrolls, kt stays in
// registers); KD = 0 reads K from kd.
template <int KD>
__attribute__((always_inline)) inline void Scores(const float* q, const V16* kt, int64_t kd,
                                                  V16* acc) {
  const int64_t d = KD ? KD : kd;
  for (int64_t r = 0; r < kRows; ++r) acc[r] = q[r * d] * kt[0];
  for (int64_t j = 1; j < d; ++j)
    for (int64_t r = 0; r < kRows; ++r) acc[r] += q[r * d + j] * kt[j];
}

// One group: `rows` queries q[r, :] (padded with zero queries to a multiple of kRows)
// against the same keys [n, kd] and mask. Per block of 16 keys, transposed into kt
// (kd vectors: in registers for K = 16), each query's 16 scores are kd vector
// multiply-adds with the query's components broadcast. A block is offered to a query
// only where a score is not below its k-th best (a float compare; the exact order,
// −0 against +0 and NaNs, is Best's).
template <int KD>
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
void DotGroup(const float* q, int64_t rows, const float* keys, const bool* mask, int64_t n,
              int64_t kd, int64_t k, int32_t* idx, V16* kt, std::vector<int32_t>& held,
              std::vector<float>& floor) {
  std::vector<Best> best;
  best.reserve(rows);
  held.resize(rows * k);
  for (int64_t r = 0; r < rows; ++r) best.emplace_back(k, held.data() + r * k, idx + r * k);
  const float neg_inf = -std::numeric_limits<float>::infinity();
  floor.assign(rows, neg_inf);  // while a query holds < k, nothing is below its floor
  const V16 ninf = V16{} + neg_inf;
  alignas(64) float tmp[kLanes];
  V16 local[KD == kLanes ? kLanes : 1];
  V16* ktr = KD == kLanes ? local : kt;
  for (int64_t c0 = 0; c0 < n; c0 += kLanes) {
    const int64_t m = std::min(kLanes, n - c0);
    I16 ok;
    for (int64_t i = 0; i < kLanes; ++i) ok[i] = i < m && mask[c0 + i] ? -1 : 0;
    if (KD == kLanes && m == kLanes) {
      for (int64_t i = 0; i < kLanes; ++i)
        ktr[i] = *reinterpret_cast<const V16*>(keys + (c0 + i) * kLanes);
      Transpose16(ktr);
    } else {
      for (int64_t i = 0; i < kLanes; ++i)
        for (int64_t j = 0; j < kd; ++j) ktr[j][i] = i < m ? keys[(c0 + i) * kd + j] : 0.0f;
    }
    for (int64_t r0 = 0; r0 < rows; r0 += kRows) {
      V16 acc[kRows];
      Scores<KD>(q + r0 * kd, ktr, kd, acc);
      for (int64_t ri = 0; ri < kRows && r0 + ri < rows; ++ri) {
        const int64_t r = r0 + ri;
        const V16 s = ok ? acc[ri] : ninf;
        if (AllTrue(s < floor[r])) continue;
        *reinterpret_cast<V16*>(tmp) = s;
        for (int64_t i = 0; i < m; ++i)
          best[r].Offer(Sortable(tmp[i]), static_cast<int32_t>(c0 + i));
        if (best[r].n == k) floor[r] = FromSortable(best[r].keys[k - 1]);
      }
    }
  }
}

// Row-major strides of `dims`, with 0 for a size-1 dimension (it broadcasts).
std::vector<int64_t> BroadcastStrides(ffi::Span<const int64_t> dims, int64_t lead,
                                      int64_t inner) {
  std::vector<int64_t> st(lead);
  int64_t s = inner;
  for (int64_t d = lead - 1; d >= 0; --d) {
    st[d] = dims[d] == 1 ? 0 : s;
    s *= dims[d];
  }
  return st;
}

ffi::Error DotTopK(ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> keys,
                   ffi::Buffer<ffi::PRED> mask, ffi::ResultBuffer<ffi::S32> idx) {
  const auto qd = q.dimensions(), kd = keys.dimensions(), md = mask.dimensions(),
             od = idx->dimensions();
  const int64_t lead = static_cast<int64_t>(qd.size()) - 1;
  if (lead < 0 || static_cast<int64_t>(kd.size()) != lead + 2 ||
      static_cast<int64_t>(md.size()) != lead + 1 || static_cast<int64_t>(od.size()) != lead + 1)
    return ffi::Error::InvalidArgument(
        "sgrl dot_top_k: needs q [..., K], keys [..., N, K], mask [..., N] of one rank");
  const int64_t dim = qd[lead], n = kd[lead], k = od[lead];
  if (kd[lead + 1] != dim || md[lead] != n)
    return ffi::Error::InvalidArgument("sgrl dot_top_k: K or N differ between operands");
  if (k < 1 || k > n) return ffi::Error::InvalidArgument("sgrl dot_top_k: k must be in 1..N");
  for (int64_t d = 0; d < lead; ++d)
    for (int64_t size : {qd[d], kd[d], md[d]})
      if (size != 1 && size != od[d])
        return ffi::Error::InvalidArgument(
            "sgrl dot_top_k: leading dimensions do not broadcast to the result's");
  // The queries of one (keys, mask) group: the trailing leading dimensions along
  // which keys and mask both broadcast and q does not; the dimensions before them
  // index the groups.
  int64_t split = lead, rows = 1;
  while (split > 0 && kd[split - 1] == 1 && md[split - 1] == 1 && qd[split - 1] == od[split - 1])
    rows *= od[--split];
  const auto qs = BroadcastStrides(qd, split, rows * dim),
             ks = BroadcastStrides(kd, split, n * dim), ms = BroadcastStrides(md, split, n);
  int64_t groups = 1;
  for (int64_t d = 0; d < split; ++d) groups *= od[d];
  std::vector<V16> kt(dim);
  std::vector<float> floor, qpad;
  std::vector<int32_t> held;
  const int64_t padded = (rows + kRows - 1) / kRows * kRows;
  for (int64_t g = 0; g < groups; ++g) {
    int64_t qo = 0, ko = 0, mo = 0, rest = g;
    for (int64_t d = split - 1; d >= 0; --d) {
      const int64_t i = rest % od[d];
      rest /= od[d];
      qo += i * qs[d];
      ko += i * ks[d];
      mo += i * ms[d];
    }
    const float* qg = q.typed_data() + qo;
    if (padded != rows) {  // zero queries to a whole block (their picks are not kept)
      qpad.assign(padded * dim, 0.0f);
      std::copy(qg, qg + rows * dim, qpad.begin());
      qg = qpad.data();
    }
    (dim == 16 ? DotGroup<16> : DotGroup<0>)(qg, rows, keys.typed_data() + ko,
                                             mask.typed_data() + mo, n, dim, k,
                                             idx->typed_data() + g * rows * k, kt.data(),
                                             held, floor);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlDotTopK, DotTopK,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
