"""Networks of the method (flax.linen): the encoder φ and the three heads (and,
beyond the paper, an inverse-dynamics model and a state discriminator).

The encoder has exactly the paper's four layers (conv32 5×5 → max-pool 3×3/2 →
conv32 3×3 → pool → conv64 2×2 → pool → dense H, ReLU after each). Convolutions
use SAME padding and pools VALID padding (flax's defaults), so an 80×80 frame
becomes 39×39 → 19×19 → 9×9×64 before the dense layer.

How a conv → pool block is computed is the caller's choice, not the method's: the
encoder takes the block as a function (``Encoder.block``), by default
``conv_pool_block`` here (XLA's convolution and ``nn.max_pool``). ``sgrl.kernels``
holds faster formulations of the same function with the same parameters (XLA's
convolutions once per seed under vmap, oneDNN's through XLA's FFI, a native pool),
and ``sgrl.kernels.backend`` chooses them for the trainer.
"""

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

Block = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
"""``block(x f32[B, H, W, C], kernel f32[k, k, C, F], bias f32[F]) -> f32[B, H', W', F]``:
ReLU(max-pool 3×3/2(conv SAME stride 1(x, kernel)) + bias), H' = (H − 3)//2 + 1."""


def conv_pool_block(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """The reference ``Block``: ``lax.conv_general_dilated`` then ``nn.max_pool``.

    Under a vmap over per-seed parameters XLA turns the convolution into a grouped one
    (correct, and on CPU about 2× slower than the seeds' convolutions in turn, which
    ``sgrl.kernels.convs`` provides).
    """
    y = lax.conv_general_dilated(x, kernel, (1, 1), "SAME",
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return nn.max_pool(nn.relu(y + bias.astype(y.dtype)), (3, 3), (2, 2))


class ConvBlock(nn.Module):
    """conv (SAME, stride 1) → ReLU → max-pool 3×3/2, with a [kh, kw, C, F] kernel and an
    [F] bias, computed by ``block`` (the parameters are the same for every block).

    ReLU(pool(conv(x)) + b) is the same function as pool(ReLU(conv(x) + b)): max
    commutes with a per-channel bias and with ReLU.
    """

    features: int
    kernel_size: int
    block: Block = conv_pool_block

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return self.block(x, kernel.astype(x.dtype), bias)


class Encoder(nn.Module):
    """φ: uint8 frames → f32[..., H] features (the paper's four layers).

    Attributes:
      hidden: H, the width of the dense layer (64 in the paper).
      block: how each conv → pool block is computed (``Block``; default
        ``conv_pool_block``, XLA's reference). ``sgrl.kernels.convs.make_block`` gives
        the faster formulations; every block takes the same parameters.
      dtype: compute dtype of the convolutions (parameters stay f32).
      norm: "none" (the paper) or "layer": a LayerNorm on the dense layer's output
        before its ReLU (beyond the paper), so that every state activates about half
        of the H units and no shared shift of the pre-activations can switch them all
        off (``Method.phi_norm``).
    """

    hidden: int = 64
    block: Block = conv_pool_block
    channels: Sequence[int] = (32, 32, 64)
    kernels: Sequence[int] = (5, 3, 2)
    dtype: jnp.dtype = jnp.float32
    norm: str = "none"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """Args: obs u8[B, h, w, 1] (any h, w ≥ 15). Returns: f32[B, H], ReLU'd."""
        x = obs.astype(self.dtype) / 255.0
        for i, (ch, k) in enumerate(zip(self.channels, self.kernels, strict=True)):
            x = ConvBlock(ch, k, self.block, name=f"conv{i}")(x)
        x = nn.Dense(self.hidden, name="dense")(x.reshape(x.shape[0], -1).astype(jnp.float32))
        if self.norm == "layer":
            x = nn.LayerNorm(name="norm")(x)
        elif self.norm != "none":
            raise ValueError(f"Encoder.norm must be 'none' or 'layer', got {self.norm!r}")
        return nn.relu(x)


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


class InverseDynamics(nn.Module):
    """Beyond the paper: p(a | s, s') from two frames, u8[B, h, w, 1] × 2 → logits f32[B, A]
    (``imitation="idm"``: it labels the expert's state pairs with actions). Its own
    encoder (the paper's layers, narrower) on the two frames stacked as channels, apart
    from φ, computed by the same ``block`` as φ (the learner's backend)."""

    num_actions: int
    hidden: int = 64
    block: Block = conv_pool_block
    channels: Sequence[int] = (16, 32, 32)

    @nn.compact
    def __call__(self, obs: jax.Array, obs_next: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, obs_next], axis=-1)
        phi = Encoder(self.hidden, self.block, self.channels, name="encoder")(x)
        return nn.Dense(self.num_actions)(phi)


class Discriminator(nn.Module):
    """Beyond the paper: the logit of D(s), the odds that a frame is the expert's, u8[B, h,
    w, 1] → f32[B] (``shaping="disc"``). Its own encoder (the paper's layers, narrower, as
    the inverse model's), apart from φ, computed by the same ``block`` as φ."""

    hidden: int = 64
    block: Block = conv_pool_block
    channels: Sequence[int] = (16, 32, 32)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        phi = Encoder(self.hidden, self.block, self.channels, name="encoder")(obs)
        return nn.Dense(1)(phi)[:, 0]


class PolicyHead(nn.Module):
    """Softmax policy μ(a|s) for LfD and self-teaching: f32[B, H] → logits f32[B, A]."""

    num_actions: int

    @nn.compact
    def __call__(self, phi: jax.Array) -> jax.Array:
        return nn.Dense(self.num_actions)(phi)
