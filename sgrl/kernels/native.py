"""sgrl's native kernels as XLA FFI calls: oneDNN's convolutions, the encoder's pools
and the extractor's top-k.

XLA's CPU convolutions (Eigen) need the weight gradient's operands transposed
([C, H, W, B] and [H, W, B, F]). Per layer and pass on this machine they take from
about oneDNN's time (the second layer's input gradient) to 3.8 × it (the weight
gradients), transposes included (``python -m experiments.bench_layers``).
``sgrl/kernels/_native/onednn_conv.cc`` wraps oneDNN's forward, backward-data and
backward-weights convolutions (NHWC activations, HWIO kernels: no transposes)
as three FFI handlers, and ``sgrl/kernels/_native/pool.cc`` the 3×3/2 max-pool with its bias
and ReLU (forward with an int8 residual, forward without, backward; docs/performance.md,
"Native pool") and the encoder's one-channel first block, convolution and pool fused
(the same three passes, kernel and bias gradients; "Fused first block"), and
``sgrl/kernels/_native/topk.cc`` the extractor's scores with their exact top-k in one pass
(``dot_top_k``; "Native top-k"); this module builds, loads and calls them. The
convolutions and pools run on one worker thread (``sgrl/kernels/_native/worker.h``), so one
OpenMP team serves them all; the top-k, single-threaded, on XLA's calling thread.

``pip install`` builds the library (setup.py: an optional setuptools extension that
compiles against jaxlib's FFI headers and links the ``onednn-devel-cpu-gomp`` wheel,
a Linux x86-64 dependency of sgrl); ``python -m sgrl.kernels`` says whether it is
there. Without it (another OS, no compiler, a GPU backend) ``available()`` is
False and ``sgrl.kernels.backend("auto")`` falls back to XLA's convolutions
(the "seed" backend): the same function, another rounding.
"""

import ctypes
import functools
import importlib.metadata
import sys
from pathlib import Path

import jax
import numpy as np

NATIVE = Path(__file__).parent / "_native"
SOURCES = (NATIVE / "onednn_conv.cc", NATIVE / "pool.cc", NATIVE / "topk.cc")
HEADERS = (NATIVE / "worker.h",)
LIBRARY = NATIVE / "libsgrl_kernels.so"
_HANDLERS = {"sgrl_onednn_conv_fwd": "SgrlOnednnConvFwd",
             "sgrl_onednn_conv_bwd_data": "SgrlOnednnConvBwdData",
             "sgrl_onednn_conv_bwd_weights": "SgrlOnednnConvBwdWeights",
             "sgrl_pool_fwd": "SgrlPoolFwd", "sgrl_pool_infer": "SgrlPoolInfer",
             "sgrl_pool_bwd": "SgrlPoolBwd", "sgrl_conv1_pool_fwd": "SgrlConv1PoolFwd",
             "sgrl_conv1_pool_infer": "SgrlConv1PoolInfer",
             "sgrl_conv1_pool_bwd": "SgrlConv1PoolBwd",
             "sgrl_dot_top_k": "SgrlDotTopK"}


REBUILD = "pip install -e . (make install)"


def _load_onednn() -> None:
    """Loads the installed oneDNN (``libdnnl.so.3``) where the library's ``NEEDED`` entry
    finds it: the library records no path, because pip builds it in a temporary
    environment whose oneDNN is gone afterwards.

    Raises:
      OSError: naming what is missing.
    """
    try:
        dist = importlib.metadata.distribution("onednn-cpu-gomp")
    except importlib.metadata.PackageNotFoundError:
        raise OSError("onednn-cpu-gomp is not installed") from None
    lib = next((f for f in dist.files or () if f.name == "libdnnl.so.3"), None)
    if lib is None:
        raise OSError(f"onednn-cpu-gomp {dist.version} has no libdnnl.so.3")
    ctypes.CDLL(str(dist.locate_file(lib)), mode=ctypes.RTLD_GLOBAL)


@functools.cache
def available() -> bool:
    """Whether the oneDNN convolutions can run: the library is built (and not older
    than its source), loads, and the default backend is the CPU."""
    if jax.default_backend() != "cpu" or not LIBRARY.exists():
        return False
    # An editable install keeps the sources beside the library: a library older than
    # them was built from other code.
    stale = [p.name for p in SOURCES + HEADERS
             if p.exists() and LIBRARY.stat().st_mtime < p.stat().st_mtime]
    if stale:
        print(f"sgrl: {LIBRARY.name} is older than {', '.join(stale)}; using XLA's "
              f"convolutions (rebuild: {REBUILD})", file=sys.stderr)
        return False
    # OpenMP's wait policy is left at libgomp's default: a thread spins a bounded while
    # (300,000 iterations) after a parallel region, then sleeps. The refresh, hundreds
    # of short kernels in a row, ran 1.36–1.38 s against 1.66–1.82 s with
    # OMP_WAIT_POLICY=passive, the dqn update 64–66 vs
    # 68–77 ms (alternating fresh processes). OMP_WAIT_POLICY=active (endless
    # spinning) slowed even an XLA-only update in the same process 1.6–2 ×
    # (docs/performance.md). A user's setting is never touched.
    try:
        _load_onednn()
        lib = ctypes.cdll.LoadLibrary(str(LIBRARY))
    except OSError as e:
        print(f"sgrl: cannot load {LIBRARY}: {e}; using XLA's convolutions", file=sys.stderr)
        return False
    for name, symbol in _HANDLERS.items():
        jax.ffi.register_ffi_target(name,
                                    jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True


def _call(name: str, out, *args: jax.Array, vmap_method: str = "sequential", **attrs):
    if not available():
        raise RuntimeError("sgrl's native kernels (oneDNN convolutions, pools) are not "
                           f"built: {REBUILD} (or use the backend 'seed')")
    ys = jax.ffi.ffi_call(name, out, vmap_method=vmap_method)(*args, **attrs)
    # An FFI result carries no manual-axis type. Inside shard_map it would count as
    # invariant over the seed axis, and autodiff would psum its cotangent over seeds.
    return jax.tree.map(lambda y: vary_like(y, *args), ys)


def _conv_call(name: str, out: jax.ShapeDtypeStruct, a: jax.Array, b: jax.Array,
               bf16_math: bool) -> jax.Array:
    return _call(f"sgrl_onednn_conv_{name}", out, a, b, bf16_math=np.int64(bf16_math))


def vary_like(y: jax.Array, *xs: jax.Array) -> jax.Array:
    """``y`` marked as varying over every manual mesh axis (shard_map) that ``xs`` vary over."""
    missing = set().union(*(_varying(x) for x in xs)) - _varying(y)
    return jax.lax.pcast(y, tuple(sorted(missing)), to="varying") if missing else y


def _varying(x: jax.Array) -> frozenset:
    aval = jax.typeof(x)
    mat = getattr(aval, "mat", None)  # jax 0.10: a ManualAxisType; earlier jax: aval.vma
    return frozenset(mat.varying if mat is not None else getattr(aval, "vma", ()))


def conv(x: jax.Array, kernel: jax.Array, bf16_math: bool = False) -> jax.Array:
    """SAME stride-1 convolution, f32[B, H, W, C] * f32[kh, kw, C, F] → f32[B, H, W, F].

    ``bf16_math``: products in bf16 (AMX), accumulation in f32. bf16 inputs also work.
    Not differentiable by itself: ``sgrl.networks.dnn_conv`` adds the VJP.
    """
    return _conv_call("fwd", jax.ShapeDtypeStruct((*x.shape[:3], kernel.shape[3]), x.dtype),
                      x, kernel, bf16_math)


def conv_input_grad(dy: jax.Array, kernel: jax.Array, bf16_math: bool = False) -> jax.Array:
    """∂/∂x of ``conv`` for the output cotangent dy: f32[B, H, W, F] → f32[B, H, W, C]."""
    out = jax.ShapeDtypeStruct((*dy.shape[:3], kernel.shape[2]), dy.dtype)
    return _conv_call("bwd_data", out, dy, kernel, bf16_math)


def conv_kernel_grad(x: jax.Array, dy: jax.Array, kernel_shape: tuple[int, ...],
                     bf16_math: bool = False) -> jax.Array:
    """∂/∂kernel of ``conv``: Σ over batch and positions, f32[kh, kw, C, F]."""
    return _conv_call("bwd_weights", jax.ShapeDtypeStruct(tuple(kernel_shape), np.float32),
                      x, dy, bf16_math)


def pool_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    """The shape of a 3×3 stride-2 VALID pool's output for an NHWC input of ``shape``."""
    if len(shape) != 4 or min(shape[1:3]) < 3:
        raise ValueError(f"the 3×3 pool needs NHWC frames of at least 3×3, got shape {shape}")
    b, h, w, c = shape
    return b, (h - 3) // 2 + 1, (w - 3) // 2 + 1, c


def pool_bias_relu(y: jax.Array, bias: jax.Array) -> tuple[jax.Array, jax.Array]:
    """ReLU(max_pool_3×3/2(y) + bias) in one pass, and which tap won each window.

    Args:
      y: f32[B, H, W, C]; bias: f32[C].

    Returns:
      out f32[B, Ho, Wo, C], and arg s8[B, Ho, Wo, C]: the winning tap 3·row + column
      (on ties the first column, then the first row), or −1 where the ReLU cut the
      window. Not differentiable by itself: ``sgrl.networks.dnn_pool_bias_relu`` adds
      the VJP (``pool_bias_relu_grad``).
    """
    out = pool_shape(y.shape)
    return tuple(_call("sgrl_pool_fwd", (jax.ShapeDtypeStruct(out, np.float32),
                                         jax.ShapeDtypeStruct(out, np.int8)), y, bias))


def pool_bias_relu_infer(y: jax.Array, bias: jax.Array) -> jax.Array:
    """``pool_bias_relu``'s out alone (no residual written): for forwards that need no
    gradient."""
    return _call("sgrl_pool_infer", jax.ShapeDtypeStruct(pool_shape(y.shape), np.float32),
                 y, bias)


def pool_bias_relu_grad(g: jax.Array, arg: jax.Array,
                        y_shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """The VJP of ``pool_bias_relu`` for the output cotangent g: (dy f32[y_shape], db f32[C])."""
    return tuple(_call("sgrl_pool_bwd", (jax.ShapeDtypeStruct(tuple(y_shape), np.float32),
                                         jax.ShapeDtypeStruct(y_shape[-1:], np.float32)),
                       g, arg))


def conv1_pool_bias_relu(x: jax.Array, kernel: jax.Array,
                         bias: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``pool_bias_relu(conv(x, kernel), bias)`` fused, for a one-channel input: the
    convolution's output is pooled image by image and never written out.

    Args:
      x: f32[B, H, W, 1]; kernel: f32[k, k, 1, C] with C a multiple of 16; bias: f32[C].

    Returns:
      (out, arg) as ``pool_bias_relu`` returns them.
    """
    out = _conv1_pool_shape(x.shape, kernel.shape)
    return tuple(_call("sgrl_conv1_pool_fwd", (jax.ShapeDtypeStruct(out, np.float32),
                                               jax.ShapeDtypeStruct(out, np.int8)),
                       x, kernel, bias))


def conv1_pool_bias_relu_infer(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``conv1_pool_bias_relu``'s out alone (no residual written)."""
    return _call("sgrl_conv1_pool_infer",
                 jax.ShapeDtypeStruct(_conv1_pool_shape(x.shape, kernel.shape), np.float32),
                 x, kernel, bias)


def conv1_pool_bias_relu_grad(x: jax.Array, arg: jax.Array, g: jax.Array,
                              kernel_shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """The VJP of ``conv1_pool_bias_relu`` for the kernel and the bias: (dkernel
    f32[kernel_shape], dbias f32[C]), from x, the residual arg and the cotangent g."""
    _conv1_pool_shape(x.shape, tuple(kernel_shape))  # validates
    return tuple(_call("sgrl_conv1_pool_bwd",
                       (jax.ShapeDtypeStruct(tuple(kernel_shape), np.float32),
                        jax.ShapeDtypeStruct(tuple(kernel_shape[-1:]), np.float32)), x, arg, g))


def conv1_pool_ok(x_shape: tuple[int, ...], kernel_shape: tuple[int, ...]) -> bool:
    """Whether the fused first block takes these shapes: a one-channel NHWC input, a
    square [k, k, 1, C] kernel with C a multiple of 16, frames of at least 3×3."""
    return (len(x_shape) == 4 and x_shape[-1] == 1 and min(x_shape[1:3]) >= 3
            and len(kernel_shape) == 4 and kernel_shape[0] == kernel_shape[1]
            and kernel_shape[2] == 1 and kernel_shape[3] % 16 == 0)


def _conv1_pool_shape(x_shape: tuple[int, ...], kernel_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The fused first block's output shape; a ValueError naming the shapes it rejects."""
    if not conv1_pool_ok(x_shape, kernel_shape):
        raise ValueError(f"the fused first block needs x [B,H,W,1] (H, W ≥ 3) and a kernel "
                         f"[k,k,1,C] with C a multiple of 16, got x {tuple(x_shape)}, kernel "
                         f"{tuple(kernel_shape)}: use conv and pool_bias_relu instead")
    return pool_shape((*x_shape[:3], kernel_shape[3]))


def dot_top_k(q: jax.Array, keys: jax.Array, mask: jax.Array, k: int) -> jax.Array:
    """The indices i32[k] of the k largest scores ``keys @ q`` over ``mask``, in one
    pass over the keys, without writing the scores out.

    Args:
      q: f32[K], a query; keys: f32[N, K]; mask: bool[N] (a masked key scores −inf);
        k: 1 ≤ k ≤ N.

    The order is ``jax.lax.top_k``'s (larger first, ties to the lower index, over the
    IEEE total order) on fp32 scores summed over K in index order, which may differ
    from XLA's matmul in the last bit. vmap over any operand is one call. Not
    differentiable: ``sgrl.subgoals.extract`` recomputes the chosen scores.

    Raises:
      ValueError: naming the operand shapes or dtypes it rejects.
    """
    ok = (q.dtype == keys.dtype == np.float32 and mask.dtype == np.bool_ and q.ndim == 1
          and keys.shape == (*mask.shape, *q.shape) and 1 <= k <= mask.shape[0])
    if not ok:
        raise ValueError(f"native dot_top_k needs q f32[K], keys f32[N, K], mask bool[N] "
                         f"and 1 ≤ k ≤ N, got q {q.dtype}{list(q.shape)}, keys "
                         f"{keys.dtype}{list(keys.shape)}, mask {mask.dtype}"
                         f"{list(mask.shape)}, k = {k}: use jax.lax.top_k on the scores")
    # Unbatched operands get size-1 leading dimensions under vmap; the kernel broadcasts.
    return _call("sgrl_dot_top_k", jax.ShapeDtypeStruct((k,), np.int32), q, keys, mask,
                 vmap_method="expand_dims")


def status() -> str:
    """One line: whether the native kernels run here, and if not, why and the fix."""
    if available():
        return f"sgrl.kernels: native kernels loaded from {LIBRARY}"
    if jax.default_backend() != "cpu":
        why = f"JAX's backend is {jax.default_backend()}, they are CPU kernels"
    elif not LIBRARY.exists():
        why = (f"{LIBRARY.name} was not built (the build needs Linux x86-64, g++ and "
               f"onednn-devel-cpu-gomp; its log: pip install -v -e .)")
    else:
        why = "it is stale or does not load (the line above says which)"
    return f"sgrl.kernels: native kernels not available: {why}; sgrl runs on XLA"
