// The encoder's 3×3 stride-2 VALID max-pool, fused with its bias and ReLU, as XLA FFI
// handlers (sgrl/onednn.py, sgrl.networks.dnn_pool_bias_relu):
//   sgrl_pool_fwd  (y f32[B,H,W,C], bias f32[C]) -> out f32[B,Ho,Wo,C], arg s8[B,Ho,Wo,C]
//   sgrl_pool_infer (y, bias)                   -> out (no residual: undifferentiated)
//   sgrl_pool_bwd  (g f32[B,Ho,Wo,C], arg s8)    -> dy f32[B,H,W,C], db f32[C]
// with out = ReLU(max over the window + bias), Ho = (H − 3) / 2 + 1, and arg the tap
// (3·row + column, 0..8) that won the window (ties: the first column, then the first
// row), or −1 where the ReLU cut it (out = 0 has zero gradient, as jax.nn.relu has
// at 0).
//
// XLA ran the same function (sgrl.networks.pool_bias_relu) as four to six fusions
// with strided slices, interleaving stacks and pads; on the first layer's 52 MB
// output the backward's fusions moved 4–6 GB/s. Here each pass reads its inputs and
// writes its outputs once, one image at a time (an 80×80×32 image is 800 kB, in L2),
// with the channel loop innermost (vectorized). Images are spread over the one
// OpenMP team on sgrl's worker thread (worker.h); db sums per image and then over
// images in order, so the result does not depend on the thread count.

#include <algorithm>
#include <cstdint>
#include <vector>

#include "worker.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kWindow = 3, kStride = 2, kTaps = kWindow * kWindow;

struct Shape {
  int64_t b, h, w, c, ho, wo;
};

Shape PoolShape(ffi::Span<const int64_t> in) {
  Shape s{in[0], in[1], in[2], in[3], 0, 0};
  s.ho = (s.h - kWindow) / kStride + 1;
  s.wo = (s.w - kWindow) / kStride + 1;
  return s;
}

ffi::Error CheckShapes(const Shape& s, ffi::Span<const int64_t> out, int64_t bias) {
  if (s.h < kWindow || s.w < kWindow)
    return ffi::Error::InvalidArgument("sgrl pool: frames must be at least 3×3");
  if (out.size() != 4 || out[0] != s.b || out[1] != s.ho || out[2] != s.wo || out[3] != s.c ||
      bias != s.c)
    return ffi::Error::InvalidArgument("sgrl pool: operand shapes do not match the pool");
  return ffi::Error::Success();
}

// Per-CPU builds of the two loops (GCC picks one when the library loads): the
// forward's nine-tap compare-and-select vectorizes over channels.
#define SGRL_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))

// One image: out (and, kArg, arg) [i, j, :] from the 3×3 window at (2i, 2j) of y,
// separably: the column maxima of rows 2i..2i+2 (one contiguous stream over the W·C
// row, with the winning row), then the maxima of three adjacent columns. Ties go to
// the first column, then the first row (column-major order). Branch-free, so that
// the loops vectorize (with branches, mispredicted compares made a nine-tap version
// 25 × slower than XLA's pool). `m` and `t` hold one row of W·C.
template <bool kArg>
SGRL_CLONES void FwdImage(const Shape& s, const float* y, const float* bias, float* out,
                          int8_t* arg, float* m, float* t) {
  const int64_t c = s.c, row = s.w * c;
  for (int64_t i = 0; i < s.ho; ++i) {
    const float* r0 = y + kStride * i * row;
    const float* r1 = r0 + row;
    const float* r2 = r1 + row;
#pragma omp simd
    for (int64_t x = 0; x < row; ++x) {
      const bool up1 = r1[x] > r0[x];  // strict: the first maximum wins ties
      const float m1 = up1 ? r1[x] : r0[x];
      const bool up2 = r2[x] > m1;
      m[x] = up2 ? r2[x] : m1;
      // The winning row as a float: with one element width GCC vectorizes the loop.
      if (kArg) t[x] = up2 ? 2.0f : (up1 ? 1.0f : 0.0f);
    }
    float* o = out + i * s.wo * c;
    int8_t* a = kArg ? arg + i * s.wo * c : nullptr;
    for (int64_t j = 0; j < s.wo; ++j) {
      const float* m0 = m + kStride * j * c;
      const float* t0 = t + kStride * j * c;
#pragma omp simd
      for (int64_t ch = 0; ch < c; ++ch) {
        const bool up1 = m0[c + ch] > m0[ch];
        const float v1 = up1 ? m0[c + ch] : m0[ch];
        const bool up2 = m0[2 * c + ch] > v1;
        const float z = (up2 ? m0[2 * c + ch] : v1) + bias[ch];
        o[j * c + ch] = z > 0 ? z : 0.0f;
        if (kArg) {
          const float tap1 = up1 ? kWindow * t0[c + ch] + 1 : kWindow * t0[ch];
          const float tap = up2 ? kWindow * t0[2 * c + ch] + 2 : tap1;
          a[j * c + ch] = static_cast<int8_t>(z > 0 ? tap : -1.0f);
        }
      }
    }
  }
}

// One image: dy = Σ over windows of g sent to the winning tap; db[:] = Σ of g not cut.
// Each pooled element adds to one input element, its tap (a scatter over channels
// with distinct addresses, branch-free: a cut element adds 0 to tap 0).
SGRL_CLONES void BwdImage(const Shape& s, const float* g, const int8_t* arg, float* dy,
                          float* db) {
  const int64_t c = s.c;
  int64_t offset[16] = {0};  // arg & 15 → the tap's offset from the window's corner
  for (int k = 0; k < kTaps; ++k) offset[k] = ((k / kWindow) * s.w + k % kWindow) * c;
  std::fill(dy, dy + s.h * s.w * c, 0.0f);
  std::fill(db, db + c, 0.0f);
  for (int64_t i = 0; i < s.ho; ++i) {
    for (int64_t j = 0; j < s.wo; ++j) {
      const float* gp = g + (i * s.wo + j) * c;
      const int8_t* a = arg + (i * s.wo + j) * c;
      float* corner = dy + ((kStride * i) * s.w + kStride * j) * c;
      for (int64_t ch = 0; ch < c; ++ch)
        corner[offset[a[ch] & 15] + ch] += a[ch] >= 0 ? gp[ch] : 0.0f;
#pragma omp simd
      for (int64_t ch = 0; ch < c; ++ch) db[ch] += a[ch] >= 0 ? gp[ch] : 0.0f;
    }
  }
}

// The forward over every image, on the worker's team; arg = nullptr: no residual.
void Forward(const Shape& s, const float* y, const float* bias, float* out, int8_t* arg) {
  sgrl::TheWorker().Run([&] {
#pragma omp parallel
    {
      std::vector<float> m(s.w * s.c);
      std::vector<float> t(s.w * s.c);
#pragma omp for schedule(static)
      for (int64_t n = 0; n < s.b; ++n) {
        const float* yn = y + n * s.h * s.w * s.c;
        float* on = out + n * s.ho * s.wo * s.c;
        if (arg)
          FwdImage<true>(s, yn, bias, on, arg + n * s.ho * s.wo * s.c, m.data(), t.data());
        else
          FwdImage<false>(s, yn, bias, on, nullptr, m.data(), t.data());
      }
    }
  });
}

// Checks the operands and runs Forward; arg = nullptr: no residual (sgrl_pool_infer).
ffi::Error CheckedForward(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> bias, float* out,
                          ffi::Span<const int64_t> out_dims, int8_t* arg) {
  if (y.dimensions().size() != 4 || bias.dimensions().size() != 1)
    return ffi::Error::InvalidArgument("sgrl pool: y must have rank 4 and bias rank 1");
  const Shape s = PoolShape(y.dimensions());
  if (auto err = CheckShapes(s, out_dims, bias.dimensions()[0]); err.failure()) return err;
  Forward(s, y.typed_data(), bias.typed_data(), out, arg);
  return ffi::Error::Success();
}

ffi::Error Fwd(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> bias,
               ffi::Result<ffi::Buffer<ffi::F32>> out, ffi::Result<ffi::Buffer<ffi::S8>> arg) {
  return CheckedForward(y, bias, out->typed_data(), out->dimensions(), arg->typed_data());
}

ffi::Error Infer(ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> bias,
                 ffi::Result<ffi::Buffer<ffi::F32>> out) {
  return CheckedForward(y, bias, out->typed_data(), out->dimensions(), nullptr);
}

ffi::Error Bwd(ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::S8> arg,
               ffi::Result<ffi::Buffer<ffi::F32>> dy, ffi::Result<ffi::Buffer<ffi::F32>> db) {
  if (dy->dimensions().size() != 4 || db->dimensions().size() != 1)
    return ffi::Error::InvalidArgument("sgrl pool: dy must have rank 4 and db rank 1");
  const Shape s = PoolShape(dy->dimensions());
  if (auto err = CheckShapes(s, g.dimensions(), db->dimensions()[0]); err.failure()) return err;
  if (arg.element_count() != g.element_count())
    return ffi::Error::InvalidArgument("sgrl pool: arg must have g's shape");
  const float* gp = g.typed_data();
  const int8_t* ap = arg.typed_data();
  float* dp = dy->typed_data();
  std::vector<float> per_image(s.b * s.c);
  sgrl::TheWorker().Run([&] {
#pragma omp parallel for schedule(static)
    for (int64_t n = 0; n < s.b; ++n)
      BwdImage(s, gp + n * s.ho * s.wo * s.c, ap + n * s.ho * s.wo * s.c,
               dp + n * s.h * s.w * s.c, per_image.data() + n * s.c);
  });
  float* dbp = db->typed_data();
  std::fill(dbp, dbp + s.c, 0.0f);
  for (int64_t n = 0; n < s.b; ++n)  // in image order: the same sum for any thread count
    for (int64_t ch = 0; ch < s.c; ++ch) dbp[ch] += per_image[n * s.c + ch];
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlPoolFwd, Fwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S8>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlPoolInfer, Infer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlPoolBwd, Bwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S8>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
