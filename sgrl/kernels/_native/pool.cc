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
//
// The encoder's first block, whose convolution has one input channel, also runs
// fused with its pool:
//   sgrl_conv1_pool_fwd   (x f32[B,H,W,1], w f32[k,k,1,C], bias) -> out, arg
//   sgrl_conv1_pool_infer (x, w, bias)                          -> out
//   sgrl_conv1_pool_bwd   (x, arg, g)                  -> dw f32[k,k,1,C], db f32[C]
// out = ReLU(max_pool(conv_SAME(x, w)) + bias), arg as above, with C a multiple of
// 16. Each image's convolution is computed into a per-thread buffer (in L2) and
// pooled from there, so the first layer's output (52 MB at batch 64, 80×80×32)
// never goes to memory: oneDNN took ~8 ms to write it and the pool 2.5 ms to read
// it back. The backward likewise keeps each image's cotangent of that output in a
// per-thread buffer between the pool's backward and the weight gradient.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "worker.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kWindow = 3, kStride = 2, kTaps = kWindow * kWindow;

struct Shape {
  int64_t b, h, w, c, ho, wo;
};

Shape PoolShape(int64_t b, int64_t h, int64_t w, int64_t c) {
  Shape s{b, h, w, c, 0, 0};
  s.ho = (s.h - kWindow) / kStride + 1;
  s.wo = (s.w - kWindow) / kStride + 1;
  return s;
}

Shape PoolShape(ffi::Span<const int64_t> in) { return PoolShape(in[0], in[1], in[2], in[3]); }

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

// 16 floats: GCC lowers the arithmetic to one AVX-512 register, two AVX2 or four SSE
// registers in the clones below (unaligned: aligned(4); it reads float buffers:
// may_alias).
typedef float V16 __attribute__((vector_size(64), aligned(4), may_alias));
constexpr int kLanes = 16;

// kP output pixels × kG·16 channels starting at y, summed over the k·k taps in
// row-major order from the padded rows at p: kP·kG independent FMA chains, held in
// registers. Each tap loads kG weight vectors and broadcasts kP inputs from memory.
template <int kP, int kG, int kK>
__attribute__((always_inline)) inline void ConvBlock1(const float* p, int64_t wp, int64_t k,
                                                      const float* w, int64_t c, float* y) {
  const int64_t kk = kK ? kK : k;  // kK > 0: the kernel size, known to the compiler
  V16 acc[kP][kG];
#pragma GCC unroll 16
  for (int q = 0; q < kP; ++q)
#pragma GCC unroll 4
    for (int g = 0; g < kG; ++g) acc[q][g] = V16{};
  for (int64_t dy = 0; dy < kk; ++dy) {
    for (int64_t dx = 0; dx < kk; ++dx) {
      const float* row = p + dy * wp + dx;
      // Opaque to GCC: otherwise it slides the scalars row[q] through registers from
      // one tap to the next, and the register broadcasts that costs compete with the
      // FMAs for a port (1.3× slower); this way each FMA broadcasts from memory.
      asm("" : "+r"(row));
      V16 wv[kG];
#pragma GCC unroll 4
      for (int g = 0; g < kG; ++g)
        wv[g] = *reinterpret_cast<const V16*>(w + (dy * kk + dx) * c + g * kLanes);
#pragma GCC unroll 16
      for (int q = 0; q < kP; ++q)
#pragma GCC unroll 4
        for (int g = 0; g < kG; ++g) acc[q][g] += row[q] * wv[g];
    }
  }
#pragma GCC unroll 16
  for (int q = 0; q < kP; ++q)
#pragma GCC unroll 4
    for (int g = 0; g < kG; ++g) *reinterpret_cast<V16*>(y + q * c + g * kLanes) = acc[q][g];
}

// One output row's channels [g·16, (g + kG)·16): blocks of 16 / kG pixels, then one
// pixel at a time.
template <int kG, int kK>
__attribute__((always_inline)) inline void ConvRow1(const float* pr, int64_t wp, int64_t k,
                                                    const float* w, int64_t c, int64_t width,
                                                    float* yr) {
  constexpr int kP = 16 / kG;  // 16 accumulators
  int64_t x0 = 0;
  for (; x0 + kP <= width; x0 += kP) ConvBlock1<kP, kG, kK>(pr + x0, wp, k, w, c, yr + x0 * c);
  for (; x0 < width; ++x0) ConvBlock1<1, kG, kK>(pr + x0, wp, k, w, c, yr + x0 * c);
}

// p = one image's x[H, W] zero-padded to (H + k − 1) × (W + k − 1) for a SAME k×k
// convolution.
void Pad1(const Shape& s, int64_t k, const float* x, float* p) {
  const int64_t lo = (k - 1) / 2, wp = s.w + k - 1;
  std::fill(p, p + (s.h + k - 1) * wp, 0.0f);
  for (int64_t r = 0; r < s.h; ++r) std::copy(x + r * s.w, x + (r + 1) * s.w, p + (r + lo) * wp + lo);
}

// One image's SAME convolution with one input channel: y[H, W, C] from x[H, W] and
// w[k, k, C], through p (Pad1). The paper's layer (k = 5, C = 32) has its own instance:
// all 32 channels per block, 25 taps unrolled.
SGRL_CLONES void ConvImage1(const Shape& s, int64_t k, const float* x, const float* w, float* y,
                            float* p) {
  const int64_t c = s.c, wp = s.w + k - 1;
  Pad1(s, k, x, p);
  for (int64_t r = 0; r < s.h; ++r) {
    const float* pr = p + r * wp;
    float* yr = y + r * s.w * c;
    if (k == 5 && c == 32) {
      ConvRow1<2, 5>(pr, wp, k, w, c, s.w, yr);
    } else {
      for (int64_t g = 0; g < c; g += kLanes) ConvRow1<1, 0>(pr, wp, k, w + g, c, s.w, yr + g);
    }
  }
}

// One image's weight gradient of that convolution: dw[dy, dx, :] = Σ over output
// pixels (r, x) of p[r + dy, x + dx] · d[r, x, :], with p the padded input and d[H, W, C]
// the output cotangent, summed in pixel order. The paper's layer (k = 5, C = 32) keeps
// one kernel row's 5 taps × 32 channels in 10 registers over all pixels, loading each
// cotangent vector once per kernel row; other shapes take a plain loop per tap.
SGRL_CLONES void WgradImage1(const Shape& s, int64_t k, const float* p, const float* d,
                             float* dw) {
  const int64_t c = s.c, wp = s.w + k - 1;
  if (k == 5 && c == 32) {
    constexpr int kK = 5, kG = 2;
    for (int64_t dy = 0; dy < kK; ++dy) {
      V16 acc[kK][kG];
#pragma GCC unroll 8
      for (int t = 0; t < kK; ++t)
        for (int g = 0; g < kG; ++g) acc[t][g] = V16{};
      for (int64_t r = 0; r < s.h; ++r) {
        const float* pr = p + (r + dy) * wp;
        const float* dr = d + r * s.w * c;
        for (int64_t x = 0; x < s.w; ++x) {
          const float* px = pr + x;
          asm("" : "+r"(px));  // broadcasts from memory, as in ConvBlock1
          V16 dv[kG];
          for (int g = 0; g < kG; ++g) dv[g] = *reinterpret_cast<const V16*>(dr + x * c + g * kLanes);
#pragma GCC unroll 8
          for (int t = 0; t < kK; ++t)
            for (int g = 0; g < kG; ++g) acc[t][g] += px[t] * dv[g];
        }
      }
      for (int t = 0; t < kK; ++t)
        for (int g = 0; g < kG; ++g)
          *reinterpret_cast<V16*>(dw + (dy * kK + t) * c + g * kLanes) = acc[t][g];
    }
    return;
  }
  for (int64_t dy = 0; dy < k; ++dy)
    for (int64_t dx = 0; dx < k; ++dx)
      for (int64_t g = 0; g < c; g += kLanes) {
        V16 acc = {};
        for (int64_t r = 0; r < s.h; ++r)
          for (int64_t x = 0; x < s.w; ++x)
            acc += p[(r + dy) * wp + x + dx] * *reinterpret_cast<const V16*>(d + (r * s.w + x) * c + g);
        *reinterpret_cast<V16*>(dw + (dy * k + dx) * c + g) = acc;
      }
}

// Image n's pool forward from its conv output yn (arg = nullptr: no residual).
void PoolImage(const Shape& s, int64_t n, const float* yn, const float* bias, float* out,
               int8_t* arg, float* m, float* t) {
  const int64_t pooled = s.ho * s.wo * s.c;
  if (arg)
    FwdImage<true>(s, yn, bias, out + n * pooled, arg + n * pooled, m, t);
  else
    FwdImage<false>(s, yn, bias, out + n * pooled, nullptr, m, t);
}

// per_image[n * len + i] summed over the images in order into out[len]: the same sums
// for any thread count.
void SumOverImages(const std::vector<float>& per_image, int64_t images, int64_t len,
                   float* out) {
  std::fill(out, out + len, 0.0f);
  for (int64_t n = 0; n < images; ++n)
    for (int64_t i = 0; i < len; ++i) out[i] += per_image[n * len + i];
}

// The first block over every image (conv into a per-thread buffer, then the pool), on
// the worker's team; arg = nullptr: no residual.
void FusedForward(const Shape& s, int64_t k, const float* x, const float* w, const float* bias,
                  float* out, int8_t* arg) {
  sgrl::TheWorker().Run([&] {
#pragma omp parallel
    {
      std::vector<float> y(s.h * s.w * s.c), p((s.h + k - 1) * (s.w + k - 1));
      std::vector<float> m(s.w * s.c), t(s.w * s.c);
#pragma omp for schedule(static)
      for (int64_t n = 0; n < s.b; ++n) {
        ConvImage1(s, k, x + n * s.h * s.w, w, y.data(), p.data());
        PoolImage(s, n, y.data(), bias, out, arg, m.data(), t.data());
      }
    }
  });
}

// The forward over every image, on the worker's team; arg = nullptr: no residual.
void Forward(const Shape& s, const float* y, const float* bias, float* out, int8_t* arg) {
  sgrl::TheWorker().Run([&] {
#pragma omp parallel
    {
      std::vector<float> m(s.w * s.c);
      std::vector<float> t(s.w * s.c);
#pragma omp for schedule(static)
      for (int64_t n = 0; n < s.b; ++n)
        PoolImage(s, n, y + n * s.h * s.w * s.c, bias, out, arg, m.data(), t.data());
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

// The first block's x [B,H,W,1] and kernel (or its gradient) [k,k,1,C], C a multiple of
// 16; then the pool's shapes: pooled [B,Ho,Wo,C] and bias (or its gradient) [C].
ffi::Error CheckFirstBlock(ffi::Span<const int64_t> xd, ffi::Span<const int64_t> wd,
                           ffi::Span<const int64_t> pooled, ffi::Span<const int64_t> bias,
                           Shape* s) {
  if (xd.size() != 4 || xd[3] != 1 || wd.size() != 4 || wd[0] != wd[1] || wd[2] != 1 ||
      bias.size() != 1)
    return ffi::Error::InvalidArgument(
        "sgrl conv1 pool: x must be [B,H,W,1], w [k,k,1,C] and bias [C]");
  if (wd[3] % kLanes != 0)
    return ffi::Error::InvalidArgument("sgrl conv1 pool: C must be a multiple of 16");
  *s = PoolShape(xd[0], xd[1], xd[2], wd[3]);
  return CheckShapes(*s, pooled, bias[0]);
}

// Checks the first block's operands and runs FusedForward (arg = nullptr: infer).
ffi::Error CheckedFused(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                        ffi::Buffer<ffi::F32> bias, float* out, ffi::Span<const int64_t> out_dims,
                        int8_t* arg) {
  Shape s;
  if (auto err = CheckFirstBlock(x.dimensions(), w.dimensions(), out_dims, bias.dimensions(), &s);
      err.failure())
    return err;
  FusedForward(s, w.dimensions()[0], x.typed_data(), w.typed_data(), bias.typed_data(), out, arg);
  return ffi::Error::Success();
}

ffi::Error FusedFwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w, ffi::Buffer<ffi::F32> bias,
                    ffi::Result<ffi::Buffer<ffi::F32>> out,
                    ffi::Result<ffi::Buffer<ffi::S8>> arg) {
  return CheckedFused(x, w, bias, out->typed_data(), out->dimensions(), arg->typed_data());
}

ffi::Error FusedInfer(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                      ffi::Buffer<ffi::F32> bias, ffi::Result<ffi::Buffer<ffi::F32>> out) {
  return CheckedFused(x, w, bias, out->typed_data(), out->dimensions(), nullptr);
}

// The first block's backward for the kernel and the bias: per image, the pool's
// backward into a per-thread cotangent buffer (in L2), then that image's weight
// gradient; both are summed over the images in order (thread-count independent).
ffi::Error FusedBwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::S8> arg, ffi::Buffer<ffi::F32> g,
                    ffi::Result<ffi::Buffer<ffi::F32>> dw, ffi::Result<ffi::Buffer<ffi::F32>> db) {
  Shape s;
  if (auto err = CheckFirstBlock(x.dimensions(), dw->dimensions(), g.dimensions(),
                                 db->dimensions(), &s);
      err.failure())
    return err;
  if (arg.element_count() != g.element_count())
    return ffi::Error::InvalidArgument("sgrl conv1 pool bwd: arg must have g's shape");
  const int64_t k = dw->dimensions()[0], taps = k * k * s.c, in = s.h * s.w,
                pooled = s.ho * s.wo * s.c;
  std::vector<float> per_image_dw(s.b * taps), per_image_db(s.b * s.c);
  sgrl::TheWorker().Run([&] {
#pragma omp parallel
    {
      std::vector<float> dy(in * s.c), p((s.h + k - 1) * (s.w + k - 1));
#pragma omp for schedule(static)
      for (int64_t n = 0; n < s.b; ++n) {
        BwdImage(s, g.typed_data() + n * pooled, arg.typed_data() + n * pooled, dy.data(),
                 per_image_db.data() + n * s.c);
        Pad1(s, k, x.typed_data() + n * in, p.data());
        WgradImage1(s, k, p.data(), dy.data(), per_image_dw.data() + n * taps);
      }
    }
  });
  SumOverImages(per_image_dw, s.b, taps, dw->typed_data());
  SumOverImages(per_image_db, s.b, s.c, db->typed_data());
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
  SumOverImages(per_image, s.b, s.c, db->typed_data());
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
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlConv1PoolFwd, FusedFwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S8>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlConv1PoolInfer, FusedInfer,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlConv1PoolBwd, FusedBwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S8>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
