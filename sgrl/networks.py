"""Networks of the method (flax.linen): the encoder φ and the three heads.

The encoder has exactly the paper's four layers (conv32 5×5 → max-pool 3×3/2 →
conv32 3×3 → pool → conv64 2×2 → pool → dense H, ReLU after each). Convolutions
use SAME padding and pools VALID padding (flax's defaults), so an 80×80 frame
becomes 39×39 → 19×19 → 9×9×64 before the dense layer.

Two implementations of the same function share one parameter layout:

* ``impl="patches"`` (default): each convolution is an im2col of shifted slices
  followed by one matmul, and the 3×3/2 max-pool is separable with a custom VJP.
  Under ``jax.vmap`` over seeds the per-seed weights become a batch dimension
  of a ``dot_general`` instead of a grouped convolution, which XLA's CPU backend
  runs several times slower (see docs/method.md for the measurements).
* ``impl="conv"``: ``lax.conv_general_dilated`` and ``nn.max_pool``, the
  reference the tests compare against.
"""

from collections.abc import Sequence
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

POOL_WINDOW = 3
POOL_STRIDE = 2


def _same_pads(k: int) -> tuple[int, int]:
    """SAME padding of a stride-1 kernel of size ``k`` (low, high), as lax computes it."""
    return (k - 1) // 2, k - 1 - (k - 1) // 2


def conv_patches(x: jax.Array, kh: int, kw: int) -> jax.Array:
    """im2col by shifted slices (no FLOPs, unlike ``conv_general_dilated_patches``).

    Args:
      x: f32[B, H, W, C].
      kh, kw: kernel size.

    Returns:
      f32[B, H, W, kh*kw*C], ordered (i, j, c) like ``kernel.reshape(-1, F)``
      for a kernel of shape [kh, kw, C, F].
    """
    _, h, w, _ = x.shape
    xp = jnp.pad(x, ((0, 0), _same_pads(kh), _same_pads(kw), (0, 0)))
    cols = [xp[:, i:i + h, j:j + w, :] for i in range(kh) for j in range(kw)]
    return jnp.concatenate(cols, axis=-1)


def _pool_views(x: jax.Array, axis: int) -> list[jax.Array]:
    n_out = (x.shape[axis] - POOL_WINDOW) // POOL_STRIDE + 1
    limit = POOL_STRIDE * (n_out - 1) + 1
    return [lax.slice_in_dim(x, k, k + limit, POOL_STRIDE, axis) for k in range(POOL_WINDOW)]


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def _max_pool_1d(x: jax.Array, axis: int) -> jax.Array:
    return _max_pool_1d_fwd(x, axis)[0]


def _max_pool_1d_fwd(x, axis):
    views = _pool_views(x, axis)
    y = jnp.maximum(jnp.maximum(views[0], views[1]), views[2])
    # Which tap won (first on ties, like XLA's select-and-scatter): an int8 residual
    # instead of keeping the input alive.
    arg = jnp.where(views[0] == y, 0, jnp.where(views[1] == y, 1, 2)).astype(jnp.int8)
    return y, (arg, x.shape[axis])


def _max_pool_1d_bwd(axis, res, g):
    arg, n = res
    n_out = g.shape[axis]
    dx = None
    for k in range(POOL_WINDOW):
        config = [(0, 0, 0)] * g.ndim
        # Interior padding puts tap k of output i back at input 2i + k.
        config[axis] = (k, n - k - POOL_STRIDE * (n_out - 1) - 1, POOL_STRIDE - 1)
        part = lax.pad(jnp.where(arg == k, g, 0).astype(g.dtype), jnp.zeros((), g.dtype), config)
        dx = part if dx is None else dx + part
    return (dx,)


_max_pool_1d.defvjp(_max_pool_1d_fwd, _max_pool_1d_bwd)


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


class Conv(nn.Module):
    """A stride-1 SAME convolution with a [kh, kw, C, F] kernel; see module docstring."""

    features: int
    kernel_size: tuple[int, int]
    impl: str = "patches"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        c = x.shape[-1]
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (kh, kw, c, self.features)
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if self.impl == "conv":
            y = lax.conv_general_dilated(
                x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
        elif self.impl == "patches":
            y = conv_patches(x, kh, kw) @ kernel.reshape(kh * kw * c, self.features)
        else:
            raise ValueError(f"unknown encoder impl {self.impl!r}")
        return y + bias


class Encoder(nn.Module):
    """φ: uint8 frames → f32[..., H] features (the paper's four layers).

    Attributes:
      hidden: H, the width of the dense layer (64 in the paper).
      impl: "patches" (matmul formulation, fast under seed-vmap) or "conv".
      dtype: compute dtype of the convolutions (parameters stay f32).
    """

    hidden: int = 64
    impl: str = "patches"
    channels: Sequence[int] = (32, 32, 64)
    kernels: Sequence[int] = (5, 3, 2)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """Args: obs u8[B, h, w, 1] (any h, w ≥ 15). Returns: f32[B, H], ReLU'd."""
        x = obs.astype(self.dtype) / 255.0
        for i, (ch, k) in enumerate(zip(self.channels, self.kernels, strict=True)):
            x = nn.relu(Conv(ch, (k, k), self.impl, name=f"conv{i}")(x)).astype(self.dtype)
            x = max_pool(x) if self.impl == "patches" else nn.max_pool(x, (3, 3), (2, 2))
        x = x.reshape(x.shape[0], -1).astype(jnp.float32)
        return nn.relu(nn.Dense(self.hidden, name="dense")(x))


class FactorizedQ(nn.Module):
    """Q(s, a, g) = g W^a φ(s) + b^a with W ∈ R^{A×V×H}.

    Attributes:
      num_actions: A.
      value_dim: V, the sub-goal dimension (8 in the paper).
    """

    num_actions: int
    value_dim: int = 8

    @nn.compact
    def __call__(self, phi: jax.Array, g: jax.Array) -> jax.Array:
        """Args: phi f32[B, H], g f32[B, V]. Returns: q f32[B, A]."""
        h = phi.shape[-1]
        w = self.param(
            "w", nn.initializers.lecun_normal(in_axis=-1, out_axis=(0, 1)),
            (self.num_actions, self.value_dim, h),
        )
        b = self.param("b", nn.initializers.zeros_init(), (self.num_actions,))
        u = (phi @ w.reshape(-1, h).T).reshape(*phi.shape[:-1], self.num_actions, -1)
        return jnp.einsum("...av,...v->...a", u, g) + b  # [B, A]


class DQNHead(nn.Module):
    """The DQN baseline's head: Q(s, ·) = W φ(s) + b, f32[B, H] → f32[B, A]."""

    num_actions: int

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        return nn.Dense(self.num_actions)(phi)


class PolicyHead(nn.Module):
    """Softmax policy μ(a|s) for LfD and self-teaching: f32[B, H] → logits f32[B, A]."""

    num_actions: int

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        return nn.Dense(self.num_actions)(phi)
