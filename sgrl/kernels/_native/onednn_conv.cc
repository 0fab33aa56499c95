// oneDNN convolutions for sgrl's encoder, as XLA FFI handlers (sgrl/onednn.py).
//
// Three handlers, each a SAME-padded stride-1 2-D convolution on NHWC activations
// and HWIO kernels (the layouts flax and lax use), so no transpose is needed on
// either side:
//   sgrl_onednn_conv_fwd          (x, w)  -> y
//   sgrl_onednn_conv_bwd_data     (dy, w) -> dx
//   sgrl_onednn_conv_bwd_weights  (x, dy) -> dw
// Activations may be f32 or bf16; outputs take the dtype of the result buffer
// XLA hands us (bf16 inputs accumulate in f32 inside oneDNN). With attribute
// `bf16_math` = 1, f32 tensors are computed with bf16 products (oneDNN's
// fpmath_mode::bf16, i.e. AMX on CPUs that have it) and f32 accumulation.
//
// Primitive descriptors are built once per shape and cached; every call
// allocates its own scratchpad. Calls run one at a time, all on one worker thread
// (worker.h says why).

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>
#include <vector>

#include "oneapi/dnnl/dnnl.hpp"
#include "worker.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;

namespace {

dnnl::engine& Engine() {
  static dnnl::engine eng(dnnl::engine::kind::cpu, 0);
  return eng;
}

memory::data_type DnnlType(ffi::DataType t) {
  switch (t) {
    case ffi::DataType::F32: return memory::data_type::f32;
    case ffi::DataType::BF16: return memory::data_type::bf16;
    default: return memory::data_type::undef;
  }
}

// Logical oneDNN dims of an NHWC activation / HWIO kernel buffer.
memory::dims ActDims(ffi::AnyBuffer::Dimensions d) { return {d[0], d[3], d[1], d[2]}; }
memory::dims KerDims(ffi::AnyBuffer::Dimensions d) { return {d[3], d[2], d[0], d[1]}; }

struct Geometry {
  memory::dims src, wei, dst, strides, pad_l, pad_r;
};

Geometry SameConv(memory::dims src, memory::dims wei) {
  Geometry g;
  g.src = src;
  g.wei = wei;
  g.dst = {src[0], wei[0], src[2], src[3]};
  g.strides = {1, 1};
  int64_t kh = wei[2], kw = wei[3];
  g.pad_l = {(kh - 1) / 2, (kw - 1) / 2};
  g.pad_r = {kh - 1 - (kh - 1) / 2, kw - 1 - (kw - 1) / 2};
  return g;
}

dnnl::primitive_attr Attr(bool bf16_math) {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  if (bf16_math) attr.set_fpmath_mode(dnnl::fpmath_mode::bf16);
  return attr;
}

// One cached primitive, with the kernel layout it wants and the reorders to and
// from the HWIO buffer.
struct Entry {
  dnnl::primitive prim;
  memory::desc wei_user, wei_prim, scratch;
  bool reorder;
  dnnl::reorder to_prim, from_prim;  // HWIO -> primitive layout, and back
};

using Key = std::tuple<int, memory::dims, memory::dims, int, int, int, int>;

std::mutex cache_mu;

std::map<Key, std::shared_ptr<Entry>> cache;

memory::desc Act(const memory::dims& d, memory::data_type t) {
  return memory::desc(d, t, memory::format_tag::nhwc);
}

dnnl::convolution_forward::primitive_desc FwdPd(const Geometry& g, memory::data_type ts,
                                               memory::data_type tw, memory::data_type td,
                                               const dnnl::primitive_attr& attr) {
  return dnnl::convolution_forward::primitive_desc(
      Engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct,
      Act(g.src, ts), memory::desc(g.wei, tw, memory::format_tag::any), Act(g.dst, td),
      g.strides, g.pad_l, g.pad_r, attr);
}

// kind 0: forward, 1: backward data, 2: backward weights.
std::shared_ptr<Entry> Get(int kind, const Geometry& g, memory::data_type t_a,
                           memory::data_type t_b, memory::data_type t_out, bool bf16_math) {
  Key key{kind, g.src, g.wei, int(t_a), int(t_b), int(t_out), int(bf16_math)};
  {
    std::lock_guard<std::mutex> lock(cache_mu);
    auto it = cache.find(key);
    if (it != cache.end()) return it->second;
  }
  auto e = std::make_shared<Entry>();
  dnnl::primitive_attr attr = Attr(bf16_math);
  memory::data_type t_wei = kind == 2 ? t_out : t_b;
  e->wei_user = memory::desc(g.wei, t_wei, memory::format_tag::hwio);
  if (kind == 0) {
    auto pd = FwdPd(g, t_a, t_b, t_out, attr);
    e->wei_prim = pd.weights_desc();
    e->scratch = pd.scratchpad_desc();
    e->prim = dnnl::convolution_forward(pd);
  } else if (kind == 1) {  // a = dy, b = w, out = dx
    auto hint = FwdPd(g, t_a, t_b, t_a, attr);
    auto pd = dnnl::convolution_backward_data::primitive_desc(
        Engine(), dnnl::algorithm::convolution_direct, Act(g.src, t_out),
        memory::desc(g.wei, t_b, memory::format_tag::any), Act(g.dst, t_a), g.strides,
        g.pad_l, g.pad_r, hint, attr);
    e->wei_prim = pd.weights_desc();
    e->scratch = pd.scratchpad_desc();
    e->prim = dnnl::convolution_backward_data(pd);
  } else {  // a = x, b = dy, out = dw
    auto hint = FwdPd(g, t_a, t_a, t_b, attr);
    auto pd = dnnl::convolution_backward_weights::primitive_desc(
        Engine(), dnnl::algorithm::convolution_direct, Act(g.src, t_a),
        memory::desc(g.wei, t_out, memory::format_tag::any), Act(g.dst, t_b), g.strides,
        g.pad_l, g.pad_r, hint, attr);
    e->wei_prim = pd.diff_weights_desc();
    e->scratch = pd.scratchpad_desc();
    e->prim = dnnl::convolution_backward_weights(pd);
  }
  e->reorder = e->wei_prim != e->wei_user;
  if (e->reorder) {
    e->to_prim = dnnl::reorder(dnnl::reorder::primitive_desc(Engine(), e->wei_user, Engine(),
                                                             e->wei_prim));
    e->from_prim = dnnl::reorder(dnnl::reorder::primitive_desc(Engine(), e->wei_prim,
                                                               Engine(), e->wei_user));
  }
  std::lock_guard<std::mutex> lock(cache_mu);
  return cache.emplace(key, e).first->second;
}

ffi::Error Check(ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::AnyBuffer out) {
  for (auto* buf : {&a, &b, &out}) {
    if (buf->dimensions().size() != 4)
      return ffi::Error::InvalidArgument("sgrl onednn conv: every operand must have rank 4");
    if (DnnlType(buf->element_type()) == memory::data_type::undef)
      return ffi::Error::InvalidArgument("sgrl onednn conv: dtypes must be f32 or bf16");
  }
  return ffi::Error::Success();
}

ffi::Error Execute(int kind, const Geometry& g, ffi::AnyBuffer a, ffi::AnyBuffer b,
                   ffi::AnyBuffer out, int64_t bf16_math) {
  try {
    auto e = Get(kind, g, DnnlType(a.element_type()), DnnlType(b.element_type()),
                 DnnlType(out.element_type()), bf16_math != 0);
    dnnl::stream s(Engine());
    std::vector<uint8_t> scratch_buf(e->scratch.get_size());
    memory scratch(e->scratch, Engine(), scratch_buf.data());
    memory::data_type ta = DnnlType(a.element_type()), tb = DnnlType(b.element_type()),
                      to = DnnlType(out.element_type());
    if (kind == 0) {  // a = x, b = w
      memory src(Act(g.src, ta), Engine(), a.untyped_data());
      memory wei(e->wei_user, Engine(), b.untyped_data());
      memory dst(Act(g.dst, to), Engine(), out.untyped_data());
      memory w = wei;
      if (e->reorder) {
        w = memory(e->wei_prim, Engine());
        e->to_prim.execute(s, wei, w);
      }
      e->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, w}, {DNNL_ARG_DST, dst},
                          {DNNL_ARG_SCRATCHPAD, scratch}});
    } else if (kind == 1) {  // a = dy, b = w, out = dx
      memory ddst(Act(g.dst, ta), Engine(), a.untyped_data());
      memory wei(e->wei_user, Engine(), b.untyped_data());
      memory dsrc(Act(g.src, to), Engine(), out.untyped_data());
      memory w = wei;
      if (e->reorder) {
        w = memory(e->wei_prim, Engine());
        e->to_prim.execute(s, wei, w);
      }
      e->prim.execute(s, {{DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_WEIGHTS, w},
                          {DNNL_ARG_DIFF_SRC, dsrc}, {DNNL_ARG_SCRATCHPAD, scratch}});
    } else {  // a = x, b = dy, out = dw
      memory src(Act(g.src, ta), Engine(), a.untyped_data());
      memory ddst(Act(g.dst, tb), Engine(), b.untyped_data());
      memory dwei(e->wei_user, Engine(), out.untyped_data());
      memory dw = e->reorder ? memory(e->wei_prim, Engine()) : dwei;
      e->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, ddst},
                          {DNNL_ARG_DIFF_WEIGHTS, dw}, {DNNL_ARG_SCRATCHPAD, scratch}});
      if (e->reorder) e->from_prim.execute(s, dw, dwei);
    }
    s.wait();
  } catch (const dnnl::error& err) {
    return ffi::Error::Internal(std::string("sgrl onednn conv: ") + err.what());
  }
  return ffi::Error::Success();
}

ffi::Error Run(int kind, const Geometry& g, ffi::AnyBuffer a, ffi::AnyBuffer b,
               ffi::AnyBuffer out, int64_t bf16_math) {
  ffi::Error result = ffi::Error::Success();
  sgrl::TheWorker().Run([&] { result = Execute(kind, g, a, b, out, bf16_math); });
  return result;
}

ffi::Error Fwd(ffi::AnyBuffer x, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> y,
               int64_t bf16_math) {
  if (auto err = Check(x, w, *y); err.failure()) return err;
  return Run(0, SameConv(ActDims(x.dimensions()), KerDims(w.dimensions())), x, w, *y,
             bf16_math);
}

ffi::Error BwdData(ffi::AnyBuffer dy, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> dx,
                   int64_t bf16_math) {
  if (auto err = Check(dy, w, *dx); err.failure()) return err;
  return Run(1, SameConv(ActDims(dx->dimensions()), KerDims(w.dimensions())), dy, w, *dx,
             bf16_math);
}

ffi::Error BwdWeights(ffi::AnyBuffer x, ffi::AnyBuffer dy, ffi::Result<ffi::AnyBuffer> dw,
                      int64_t bf16_math) {
  if (auto err = Check(x, dy, *dw); err.failure()) return err;
  return Run(2, SameConv(ActDims(x.dimensions()), KerDims(dw->dimensions())), x, dy, *dw,
             bf16_math);
}

}  // namespace

// The three handlers' signature: two operands, one result, the bf16_math attribute.
auto Binding() {
  return ffi::Ffi::Bind()
      .Arg<ffi::AnyBuffer>()
      .Arg<ffi::AnyBuffer>()
      .Ret<ffi::AnyBuffer>()
      .Attr<int64_t>("bf16_math");
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlOnednnConvFwd, Fwd, Binding());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlOnednnConvBwdData, BwdData, Binding());
XLA_FFI_DEFINE_HANDLER_SYMBOL(SgrlOnednnConvBwdWeights, BwdWeights, Binding());
