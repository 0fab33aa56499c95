"""The encoder's fast paths: formulations of its conv → pool blocks, and the per-seed rule.

Each formulation computes the block of ``sgrl.networks.conv_pool_block`` (a SAME
stride-1 convolution, then ReLU(pool(·) + b) with the 3×3/2 max-pool) and takes the
same parameters; ``make_block(impl)`` returns one as the function the encoder calls
(``sgrl.networks.Encoder.block``). By name (``IMPLS``):

* "onednn": oneDNN's convolutions and sgrl's native pool as XLA FFI calls
  (``dnn_conv``, ``dnn_pool_bias_relu``, ``sgrl.kernels.native``), once per seed under
  vmap like "seed"; the one-channel first block fused with its pool
  (``dnn_conv1_pool``).
* "seed": XLA's own convolutions (``seed_conv``), whose forward, input gradient and
  weight gradient each run once per seed under ``jax.vmap``
  (``jax.custom_batching.custom_vmap``), instead of becoming a grouped convolution,
  which XLA's CPU backend runs about 2× slower than the same convolutions in turn;
  the one-channel first layer as a 3×3 convolution on the 2×2 space-to-depth grid
  (``s2d_kernel``); and the separable 3×3/2 max-pool with a custom VJP, bias and ReLU
  folded in (``pool_bias_relu``).
* "patches": im2col of shifted slices + one matmul per convolution (``patch_conv``),
  so the seed axis becomes a batch dimension of a ``dot_general``; correct and
  cleanly partitionable, but memory-bound on CPU.
* "conv": ``lax.conv_general_dilated`` and ``nn.max_pool``, the reference
  (``sgrl.networks.conv_pool_block``) the tests compare against.

``per_seed`` is the rule behind "seed" and "onednn", and behind the learner's
``seed_vmap`` (``sgrl.kernels.backend``). docs/performance.md has the measurements.
"""

import functools
from collections.abc import Callable
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sgrl.kernels import native

POOL_WINDOW = 3
POOL_STRIDE = 2


def _has_avx512() -> bool:
    """Whether this CPU has AVX-512F (read from /proc/cpuinfo; False where it cannot be)."""
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


FUSE_FIRST_BLOCK = _has_avx512()
"""Whether "onednn" fuses the one-channel first block with its pool (``dnn_conv1_pool``).
The fused kernel holds 16 accumulators of 16 floats: one register each with AVX-512;
with AVX2 each takes two of the 16 registers and they spill. On a 2-core AMD EPYC with
AVX2 it took 136 ms forward and 362 ms backward at batch 64 (``dqn`` update 560 ms),
where oneDNN's convolution and the native pool run the same block in a fraction of that
(update 188 ms with XLA's pool): without AVX-512 the first block is those."""


def _same_pads(k: int) -> tuple[int, int]:
    """SAME padding of a stride-1 kernel of size ``k`` (low, high), as lax computes it."""
    return (k - 1) // 2, k - 1 - (k - 1) // 2


def conv_patches(x: jax.Array, kh: int, kw: int, flip: bool = False) -> jax.Array:
    """im2col by shifted slices (no FLOPs, unlike ``conv_general_dilated_patches``).

    Args:
      x: f32[B, H, W, C].
      kh, kw: kernel size.
      flip: swap the SAME pads' sides (for the input gradient, a correlation
        with the flipped kernel).

    Returns:
      f32[B, H, W, kh*kw*C], ordered (i, j, c) like ``kernel.reshape(-1, F)``
      for a kernel of shape [kh, kw, C, F].
    """
    _, h, w, _ = x.shape
    ph, pw = _same_pads(kh), _same_pads(kw)
    if flip:
        ph, pw = ph[::-1], pw[::-1]
    xp = jnp.pad(x, ((0, 0), ph, pw, (0, 0)))
    cols = [xp[:, i:i + h, j:j + w, :] for i in range(kh) for j in range(kw)]
    return jnp.concatenate(cols, axis=-1)


_DIMS = ("NHWC", "HWIO", "NHWC")


def _lax_conv(x, kernel):
    return lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=_DIMS)


def per_seed(f, fold: bool = False, sequential: bool = False):
    """Wraps ``f`` so that ``jax.vmap`` runs it once per vmapped index.

    Arguments and results may be pytrees (typed PRNG keys included); unbatched
    arguments are shared by every index, and every result comes back stacked.
    A vmap over per-seed weights would otherwise turn a convolution into a
    grouped convolution, which XLA's CPU backend runs several times slower than
    the same convolutions one after another; ``sgrl.learner.make_update`` uses
    the same rule for the whole update (docs/performance.md has the measurements).
    With ``fold``, a vmap that batches only the first argument folds the vmapped
    axis into that argument's leading axis instead (one big call, not a loop).

    The indices are unrolled in one program by default. With ``sequential`` they
    run as one ``lax.map`` body instead: the program holds one copy of ``f``, so
    its buffers are reused from one index to the next. That is the faster form for
    the whole update on the native kernels, and ~50× slower on XLA's own
    convolutions, which lose their fast path inside a loop body (docs/performance.md).
    """

    @functools.wraps(f)
    def wrapped(*args):
        # Keys cross the custom_vmap boundary as raw key data: jax's key-reuse checker
        # cannot see through a custom_vmap call and would count a key passed through
        # (TrainState.key) as consumed.
        leaves, tree = jax.tree.flatten(args)
        impls = _key_impls(leaves)
        out = {}  # the result's treedef and key impls, recorded when `body` is traced

        def body(*data):
            ys, out["tree"] = jax.tree.flatten(f(*jax.tree.unflatten(tree, _wrap(data, impls))))
            out["impls"] = _key_impls(ys)
            return _unwrap(ys, out["impls"])

        body = jax.custom_batching.custom_vmap(body)

        @body.def_vmap
        def rule(axis_size, in_batched, *data):
            if fold and in_batched[0] and not any(in_batched[1:]):
                x = data[0]
                ys = body(x.reshape(-1, *x.shape[2:]), *data[1:])
                return [y.reshape(axis_size, -1, *y.shape[1:]) for y in ys], [True] * len(ys)
            if sequential:
                def one(xs):  # xs: this index's slice of every batched argument
                    it = iter(xs)
                    return body(*[next(it) if b else d
                                  for d, b in zip(data, in_batched, strict=True)])
                ys = jax.lax.map(one, [d for d, b in zip(data, in_batched, strict=True) if b])
                return list(ys), [True] * len(ys)
            per_index = [body(*[d[i] if b else d for d, b in zip(data, in_batched, strict=True)])
                         for i in range(axis_size)]
            ys = [jnp.stack(y) for y in zip(*per_index, strict=True)]
            return ys, [True] * len(ys)

        ys = body(*_unwrap(leaves, impls))
        return jax.tree.unflatten(out["tree"], _wrap(ys, out["impls"]))

    return wrapped


def _key_impls(leaves: list) -> list:
    """Each leaf's PRNG impl if it is a typed key, else None."""
    return [jax.random.key_impl(x) if _is_key(x) else None for x in leaves]


def _unwrap(leaves: list, impls: list) -> list:
    return [jax.random.key_data(x) if m else x for x, m in zip(leaves, impls, strict=True)]


def _wrap(leaves, impls: list) -> list:
    return [jax.random.wrap_key_data(x, impl=m) if m else x
            for x, m in zip(leaves, impls, strict=True)]


def _is_key(x) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)


def _make_seed_conv(fwd, dx, dw, doc: str):
    """A SAME stride-1 convolution with a custom VJP, each of whose three parts
    (``fwd(x, k)``, ``dx(dy, k)``, ``dw(x, dy, k)``) runs once per seed under
    ``jax.vmap`` (``per_seed``), so a vmap over per-seed (x, kernel) never
    becomes a grouped convolution."""
    fwd, dx, dw = per_seed(fwd, fold=True), per_seed(dx, fold=True), per_seed(dw)

    @jax.custom_vjp
    def conv(x: jax.Array, kernel: jax.Array) -> jax.Array:
        return fwd(x, kernel)

    def bwd(res, dy):
        x, k = res
        # Inside shard_map a custom VJP's cotangent must carry its primal's axis types.
        return native.vary_like(dx(dy, k), x), native.vary_like(dw(x, dy, k), k)

    conv.defvjp(lambda x, k: (fwd(x, k), (x, k)), bwd)
    conv.__doc__ = doc
    return conv


def _lax_conv_dx(dy, kernel):
    x = jax.ShapeDtypeStruct((*dy.shape[:3], kernel.shape[2]), dy.dtype)
    return jax.linear_transpose(lambda x: _lax_conv(x, kernel), x)(dy)[0]


_ARGS_DOC = """

    Args:
      x: f32[B, H, W, C]; kernel: f32[kh, kw, C, F].

    Returns:
      f32[B, H, W, F] (no bias).
    """

seed_conv = _make_seed_conv(
    _lax_conv, _lax_conv_dx, lambda x, dy, k: jax.vjp(lambda k: _lax_conv(x, k), k)[1](dy)[0],
    """SAME stride-1 ``lax`` convolution whose seed-vmap runs one convolution per seed.

    Forward, input gradient and weight gradient are each a plain convolution
    (XLA's CPU convolution kernels)."""
    + _ARGS_DOC)

dnn_conv = _make_seed_conv(
    native.conv, native.conv_input_grad,
    lambda x, dy, k: native.conv_kernel_grad(x, dy, k.shape),
    """SAME stride-1 convolution by oneDNN (``sgrl.kernels.native``), one call per seed under vmap.

    Forward, input gradient and weight gradient are each one oneDNN primitive on
    the NHWC/HWIO buffers, with no transposes around them."""
    + _ARGS_DOC)

dnn_conv_bf16 = _make_seed_conv(
    partial(native.conv, bf16_math=True), partial(native.conv_input_grad, bf16_math=True),
    lambda x, dy, k: native.conv_kernel_grad(x, dy, k.shape, bf16_math=True),
    """``dnn_conv`` with bf16 products and f32 accumulation (oneDNN's bf16 fpmath
    mode: AMX where the CPU has it); f32 in, f32 out, ~3e-3 relative error."""
    + _ARGS_DOC)

CONV_MATHS = ("fp32", "bf16")


def space_to_depth(x: jax.Array) -> jax.Array:
    """f32[B, H, W, C] → f32[B, H/2, W/2, 4C], channels ordered (row parity, column parity, c)."""
    b, h, w, c = x.shape
    return x.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(
        b, h // 2, w // 2, 4 * c)


def s2d_kernel(kernel: jax.Array) -> jax.Array:
    """The k×k SAME kernel of a one-channel conv, as a kernel on the space-to-depth grid.

    Args:
      kernel: f32[k, k, 1, F], k odd.

    Returns:
      f32[m, m, 4, 4F] with m = 2⌈(k−1)/4⌉ + 1, inputs ordered (sh, sw), outputs
      (oh, ow, f), such that ``_lax_conv(space_to_depth(x), s2d_kernel(kernel))``
      holds ``_lax_conv(x, kernel)`` at [b, 2p + oh, 2q + ow, f] in [b, p, q, (oh, ow, f)].
      Output (p, oh) reads input block p + a − a0 at parity sh, i.e. kernel tap
      2(a − a0) + sh − oh + lo; taps outside [0, k) are zero.
    """
    k, f = kernel.shape[0], kernel.shape[-1]
    lo = (k - 1) // 2
    a0 = -(-lo // 2)
    m = 2 * a0 + 1
    a, sh, oh = np.meshgrid(np.arange(m), np.arange(2), np.arange(2), indexing="ij")
    tap = 2 * (a - a0) + sh - oh + lo  # [m, 2, 2] over (a, sh, oh)
    ok = (tap >= 0) & (tap < k)
    tap = np.clip(tap, 0, k - 1)
    # [a, b, sh, sw, oh, ow, f] = kernel[tap[a, sh, oh], tap[b, sw, ow], 0, f]
    rows = tap[:, None, :, None, :, None]
    cols = tap[None, :, None, :, None, :]
    valid = ok[:, None, :, None, :, None] & ok[None, :, None, :, None, :]
    g = jnp.where(valid[..., None], kernel[rows, cols, 0], 0)
    return g.reshape(m, m, 4, 4 * f)


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def patch_conv(x: jax.Array, kernel: jax.Array, kh: int, kw: int) -> jax.Array:
    """SAME stride-1 convolution as im2col + one matmul, with a matmul-only VJP.

    The seed axis of a vmap over (x, kernel) becomes a batch dimension of each
    ``dot_general``. The VJP keeps the forward patches for the weight gradient
    and computes the input gradient as im2col of the output gradient times the
    flipped kernel (contraction over kh·kw·F, not F), instead of letting JAX
    transpose the im2col (a K=F matmul and kh·kw strided scatters).

    Args:
      x: f32[B, H, W, C]; kernel: f32[kh, kw, C, F].

    Returns:
      f32[B, H, W, F] (no bias).
    """
    return _patch_conv_fwd(x, kernel, kh, kw)[0]


def _patch_conv_fwd(x, kernel, kh, kw):
    patches = conv_patches(x, kh, kw)  # [B, H, W, kh*kw*C]
    return patches @ kernel.reshape(-1, kernel.shape[-1]), (patches, kernel)


def _patch_conv_bwd(kh, kw, res, dy):
    patches, kernel = res
    # XLA transposes the left operand of this contraction: let that be the smaller one.
    if patches.shape[-1] <= dy.shape[-1]:
        dw = jnp.einsum("bhwk,bhwf->kf", patches, dy)
    else:
        dw = jnp.einsum("bhwf,bhwk->fk", dy, patches).T
    dw = dw.reshape(kernel.shape)
    flipped = jnp.swapaxes(kernel[::-1, ::-1], 2, 3)  # [kh, kw, F, C]
    dx = conv_patches(dy, kh, kw, flip=True) @ flipped.reshape(-1, kernel.shape[2])
    return dx, dw


patch_conv.defvjp(_patch_conv_fwd, _patch_conv_bwd)


def _pool_views(x: jax.Array, axis: int, split: bool) -> list[jax.Array]:
    """The three taps of each 3/2 window along ``axis``.

    With ``split``, ``axis`` holds n blocks of two positions whose sub-index is the
    major half of the channel axis (the space-to-depth layout that ``s2d_kernel`` convolves into):
    window i covers (block i, sub 0), (block i, sub 1) and (block i+1, sub 0).
    """
    if split:
        n, c = x.shape[axis], x.shape[-1] // 2
        sub = lambda k, lo: lax.slice_in_dim(  # noqa: E731
            lax.slice_in_dim(x, k * c, (k + 1) * c, axis=x.ndim - 1), lo, lo + n - 1, axis=axis)
        return [sub(0, 0), sub(1, 0), sub(0, 1)]
    n_out = (x.shape[axis] - POOL_WINDOW) // POOL_STRIDE + 1
    limit = POOL_STRIDE * (n_out - 1) + 1
    return [lax.slice_in_dim(x, k, k + limit, POOL_STRIDE, axis) for k in range(POOL_WINDOW)]


def _taps_max(x: jax.Array, axis: int, split: bool) -> jax.Array:
    """max over the three taps of each window (``_pool_views``), as one fusible loop."""
    views = _pool_views(x, axis, split)
    return jnp.maximum(jnp.maximum(views[0], views[1]), views[2])


@partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _max_pool_1d(x: jax.Array, axis: int, split: bool = False, relu: bool = False) -> jax.Array:
    """The 3/2 max-pool along one axis; with ``relu``, ReLU(pool(x)) in the same pass."""
    return _max_pool_1d_fwd(x, axis, split, relu)[0]


def _max_pool_1d_fwd(x, axis, split, relu):
    views = _pool_views(x, axis, split)
    if split:
        y = _taps_max(x, axis, split)
        y = jnp.maximum(y, 0) if relu else y
    else:
        # A reduce-window, not max(views): XLA never duplicates a reduce-window into
        # its consumers, while it re-fused the three-slice max of a 52 MB conv output
        # into the weight gradient's transposes, recomputing the pool in their
        # cache-hostile order (the dqn update: 5.86 → 7.72 updates/s in an interleaved A/B,
        # docs/performance.md).
        window = tuple(POOL_WINDOW if a == axis else 1 for a in range(x.ndim))
        strides = tuple(POOL_STRIDE if a == axis else 1 for a in range(x.ndim))
        # Starting from 0 instead of −inf computes ReLU(max) in the same pass.
        init = jnp.array(0 if relu else -jnp.inf, x.dtype)
        y = lax.reduce_window(x, init, lax.max, window, strides, "VALID")
    # Which tap won (first on ties, like XLA's select-and-scatter): an int8 residual
    # instead of keeping the input alive. 3 = none: ReLU cut the window (y = 0 has
    # zero gradient, as jax.nn.relu has at 0).
    arg = jnp.where(views[0] == y, 0, jnp.where(views[1] == y, 1, 2))
    arg = jnp.where(y > 0, arg, 3) if relu else arg
    return y, (arg.astype(jnp.int8), x.shape[axis])


def _max_pool_1d_bwd(axis, split, relu, res, g):
    arg, n = res
    taps = [jnp.where(arg == k, g, 0).astype(g.dtype) for k in range(POOL_WINDOW)]
    pad = lambda x, lo, hi: lax.pad(  # noqa: E731
        x, jnp.zeros((), g.dtype), [(lo, hi, 0) if a == axis else (0, 0, 0)
                                    for a in range(g.ndim)])
    # Input 2i gets tap 0 of window i and tap 2 of window i−1; input 2i+1 gets tap 1
    # of window i. Interleaving the two is one reshape (or, split, one channel
    # concatenate), with no strided scatter.
    even = pad(taps[0], 0, 1) + pad(taps[2], 1, 0)  # [.., n_out + 1, ..]
    odd = pad(taps[1], 0, 1)
    if split:
        return (jnp.concatenate([even, odd], axis=-1),)
    dx = jnp.stack([even, odd], axis=axis + 1)
    dx = dx.reshape(*g.shape[:axis], -1, *g.shape[axis + 1:])
    return (lax.slice_in_dim(dx, 0, n, axis=axis),)


_max_pool_1d.defvjp(_max_pool_1d_fwd, _max_pool_1d_bwd)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def pool_bias_relu(y: jax.Array, bias: jax.Array, split: bool = False) -> jax.Array:
    """ReLU(max_pool(y) + bias).

    Undifferentiated (the refresh, acting, the target network) it is one fused pass
    over y, a max over the nine taps. Differentiated it is two: the row pool with the
    bias added, then the column pool as a reduce-window from 0 (the ReLU), each with
    its int8 residual (``_max_pool_1d``).

    Args:
      y: f32[B, H, W, F] conv output; with ``split``, the space-to-depth layout of
        ``s2d_kernel``: f32[B, P, Q, 4F] holding y[b, 2p + oh, 2q + ow, f] at
        [b, p, q, (oh, ow, f)]. The row pool then reads the parity halves of the
        channels, and its output's column blocks and column parity are adjacent, so
        the column pool is the ordinary one after a free reshape.
      bias: f32[F].

    Returns:
      f32[B, (H−3)//2+1, (W−3)//2+1, F] (split: f32[B, P−1, Q−1, F]).
    """
    u = _cols(_taps_max(y, 1, split), split) + bias.astype(y.dtype)
    return jnp.maximum(_taps_max(u, 2, False), 0)


def _cols(u: jax.Array, split: bool) -> jax.Array:
    """The row pool's output with column blocks and parities merged (split), else u."""
    if not split:
        return u
    b, p, q, c = u.shape
    return u.reshape(b, p, 2 * q, c // 2)


def _two_pass(y, bias, split):
    u = _cols(_max_pool_1d(y, 1, split), split)
    return _max_pool_1d(u + bias.astype(y.dtype), 2, False, True)


def _pool_bias_relu_fwd(y, bias, split):
    return jax.vjp(partial(_two_pass, split=split), y, bias)  # the vjp is a pytree


pool_bias_relu.defvjp(_pool_bias_relu_fwd, lambda split, vjp, g: vjp(g))


def dnn_pool_bias_relu(y: jax.Array, bias: jax.Array) -> jax.Array:
    """``pool_bias_relu`` (not split) as sgrl's native kernels (``sgrl.kernels.native``):
    one pass forward, writing the winning tap as an int8 residual when differentiated,
    and one backward, each run once per seed under vmap. The values equal
    ``pool_bias_relu``'s (a max and one add); on ties the gradient goes to the
    window's first maximum in column-major order.

    Args:
      y: f32[B, H, W, F] conv output; bias: f32[F].

    Returns:
      f32[B, (H−3)//2+1, (W−3)//2+1, F].
    """
    return _dnn_pool(tuple(y.shape[1:3]))(y, bias)


@functools.cache
def _dnn_pool(hw: tuple[int, int]):
    """The custom-VJP pool for frames of height and width ``hw`` (the backward's
    output shape, which the pooled cotangent does not determine)."""
    infer = per_seed(native.pool_bias_relu_infer)
    fwd = per_seed(native.pool_bias_relu)  # (out, arg): arg is the residual
    grad = per_seed(lambda arg, g: native.pool_bias_relu_grad(
        g, arg, (g.shape[0], *hw, g.shape[-1])))

    @jax.custom_vjp
    def pool(y, bias):
        return infer(y, bias)  # undifferentiated: no residual written

    # The cotangents carry their axis types already: every FFI result varies like its
    # inputs (native._call), and arg varies like y and bias.
    pool.defvjp(fwd, grad)
    return pool


def dnn_conv1_pool(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``dnn_pool_bias_relu(dnn_conv(x, kernel), bias)`` for a one-channel input, fused
    (``sgrl.native.conv1_pool_bias_relu``): each image's convolution is pooled from
    a per-thread buffer, so the first layer's output never goes to memory, and the
    backward keeps that output's cotangent per image in the same way (kernel and bias
    gradients; the input gradient is the unfused pool backward and oneDNN's, which
    XLA drops where nothing reads it). Each part runs once per seed under vmap.

    Args:
      x: f32[B, H, W, 1]; kernel: f32[k, k, 1, F] with F a multiple of 16
        (``native.conv1_pool_ok``); bias: f32[F].

    Returns:
      f32[B, (H−3)//2+1, (W−3)//2+1, F].
    """
    return _conv1_pool(x, kernel, bias)


def _conv1_pool_grad(x, kernel, arg, g):
    dkernel, dbias = native.conv1_pool_bias_relu_grad(x, arg, g, kernel.shape)
    # The input gradient, unfused; nothing reads it in sgrl (x is the frames), and XLA
    # drops a result nobody reads.
    dy, _ = native.pool_bias_relu_grad(g, arg, (*x.shape[:3], kernel.shape[-1]))
    return native.conv_input_grad(dy, kernel), dkernel, dbias


_conv1_pool_infer = per_seed(native.conv1_pool_bias_relu_infer, fold=True)
_conv1_pool_fwd = per_seed(native.conv1_pool_bias_relu, fold=True)  # (out, arg)
_conv1_pool_bwd = per_seed(_conv1_pool_grad)


@jax.custom_vjp
def _conv1_pool(x, kernel, bias):
    return _conv1_pool_infer(x, kernel, bias)  # undifferentiated: no residual written


def _conv1_pool_vjp_fwd(x, kernel, bias):
    out, arg = _conv1_pool_fwd(x, kernel, bias)
    return out, (x, kernel, arg)


def _conv1_pool_vjp_bwd(res, g):
    x, kernel, arg = res
    return _conv1_pool_bwd(x, kernel, arg, g)


_conv1_pool.defvjp(_conv1_pool_vjp_fwd, _conv1_pool_vjp_bwd)


def max_pool(x: jax.Array) -> jax.Array:
    """3×3 stride-2 VALID max-pool as two separable 1-D pools with a cheap VJP.

    Args:
      x: f32[B, H, W, C].

    Returns:
      f32[B, (H-3)//2+1, (W-3)//2+1, C]; equals ``nn.max_pool(x, (3, 3), (2, 2))``,
      and so does its gradient when the window maximum is unique (on ties both
      send the whole gradient to one maximal element, possibly a different one).
    """
    return _max_pool_1d(_max_pool_1d(x, 1), 2)


IMPLS = {"seed": ("seed", "custom"), "onednn": ("onednn", "native"),
         "patches": ("patches", "custom"), "conv": ("lax", "flax")}
"""Encoder formulations by name → (convolution, pool); "conv+custom" etc. also parse."""

CONVS = ("seed", "onednn", "patches", "patches_ad", "lax")
POOLS = ("native", "custom", "flax")
"""Pools: sgrl's C++ kernel (``dnn_pool_bias_relu``; f32 only, other dtypes take
"custom"), XLA's custom VJP (``pool_bias_relu``), ``nn.max_pool``."""


def _s2d_ok(x: jax.Array, k: int) -> bool:
    """Whether a block's conv runs on the space-to-depth grid: one input channel, an
    odd kernel, even frame sides."""
    return x.shape[-1] == 1 and k % 2 == 1 and x.shape[1] % 2 == 0 and x.shape[2] % 2 == 0


def make_block(impl: str = "seed", conv_math: str = "fp32") -> Callable:
    """The block ``(x f32[B, H, W, C], kernel f32[k, k, C, F], bias f32[F]) -> f32[B, H', W', F]``
    of formulation ``impl`` (``IMPLS``, or "<conv>+<pool>" with conv in ``CONVS`` and pool
    in ``POOLS``), with convolution products as ``conv_math`` says ("fp32", or "bf16":
    oneDNN's convolutions only, bf16 products and f32 accumulation).

    Cached: the same arguments give the same function, so a config that holds it hashes
    the same and jit does not retrace.

    Raises:
      ValueError: naming an unknown formulation or a conv_math it cannot run.
    """
    return _make_block(impl, conv_math)  # (positional: one cache key per choice)


@functools.cache
def _make_block(impl: str, conv_math: str) -> Callable:
    conv, pool = IMPLS.get(impl) or (tuple(impl.split("+")) + ("", ""))[:2]
    if conv not in CONVS or pool not in POOLS or impl.count("+") > 1:
        raise ValueError(f"unknown encoder impl {impl!r}: use {', '.join(IMPLS)}, "
                         f"or <conv>+<pool> with conv in {CONVS} and pool in {POOLS}")
    if conv_math not in CONV_MATHS or (conv_math == "bf16" and conv != "onednn"):
        raise ValueError(f"conv_math={conv_math!r} with encoder impl {impl!r}: use 'fp32', "
                         "or 'bf16' with the oneDNN convolutions (impl 'onednn')")

    def block(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
        k, c = kernel.shape[0], x.shape[-1]
        if conv == "seed" and pool == "custom" and _s2d_ok(x, k):
            # A one-channel input on the space-to-depth grid: a 3×3 conv with 4 input and
            # 4F output channels, which XLA's CPU kernels run 2.2× faster than the 5×5 one
            # with a single input channel (experiments.bench_layers); the pool reads that
            # layout.
            return pool_bias_relu(seed_conv(space_to_depth(x), s2d_kernel(kernel)), bias, True)
        if (conv == "onednn" and pool == "native" and x.dtype == jnp.float32
                and FUSE_FIRST_BLOCK and native.conv1_pool_ok(x.shape, kernel.shape)):
            # The one-channel first layer fused with its pool (bf16 math is a no-op
            # there, below).
            return dnn_conv1_pool(x, kernel, bias)
        if conv == "lax":
            y = _lax_conv(x, kernel)
        elif conv == "seed":
            y = seed_conv(x, kernel)
        elif conv == "onednn":  # the plain layout: oneDNN runs the one-channel layer well
            # bf16 products on the multi-channel layers only. For the one-channel first
            # layer oneDNN's bf16 fpmath mode changes nothing: it runs the fp32 kernel
            # (bitwise-equal outputs, equal times in an interleaved probe).
            bf16 = conv_math == "bf16" and c > 1
            y = (dnn_conv_bf16 if bf16 else dnn_conv)(x, kernel)
        elif conv == "patches":
            y = patch_conv(x, kernel, k, k)
        else:  # "patches_ad": the same im2col, differentiated by JAX
            y = conv_patches(x, k, k) @ kernel.reshape(k * k * c, kernel.shape[-1])
        if pool == "native" and y.dtype == jnp.float32:
            return dnn_pool_bias_relu(y, bias)
        if pool in ("native", "custom"):  # the native pool is f32 only
            return pool_bias_relu(y, bias)
        return nn.max_pool(nn.relu(y + bias.astype(y.dtype)), (3, 3), (2, 2))

    block.__name__ = block.__qualname__ = f"block_{impl}_{conv_math}".replace("+", "_")
    return block
