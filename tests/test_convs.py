"""The encoder's formulations (sgrl.kernels.convs): each computes the reference block
(networks.conv_pool_block) in value and gradient, under a seed vmap too, without XLA's
grouped convolutions."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from sgrl import networks
from sgrl.kernels import convs, native

ONEDNN = pytest.param("onednn", marks=pytest.mark.skipif(
    not native.available(), reason="native kernels not built (tests/test_kernels.py)"))


@pytest.fixture(scope="module")
def full_size():
    """One 80×80 encoder, initialized once for the module (the full-size compile is slow)."""
    obs = jax.random.randint(jax.random.key(0), (2, 80, 80, 1), 0, 256).astype(jnp.uint8)
    params = jax.jit(networks.Encoder().init)(jax.random.key(1), obs)
    return obs, params


@pytest.mark.parametrize("impl", ["seed", ONEDNN, "patches"])
def test_fast_formulations_equal_lax_conv_forward_and_gradient(full_size, impl):
    obs, params = full_size

    def f(impl):
        return jax.jit(jax.value_and_grad(
            lambda p: jnp.sum(networks.Encoder(block=convs.make_block(impl)).apply(p, obs) ** 2)))
    (v_patch, g_patch), (v_conv, g_conv) = f(impl)(params), f("conv")(params)
    chex.assert_trees_all_close(v_patch, v_conv, rtol=1e-4)
    chex.assert_trees_all_close(g_patch, g_conv, rtol=2e-3, atol=1e-5)


def test_max_pool_equals_flax_and_its_gradient():
    x = jax.random.normal(jax.random.key(2), (2, 11, 9, 3))  # continuous: unique maxima
    ref = lambda x: nn.max_pool(x, (3, 3), (2, 2))  # noqa: E731
    chex.assert_trees_all_close(convs.max_pool(x), ref(x))
    cot = jax.random.normal(jax.random.key(3), ref(x).shape)
    grad = lambda f: jax.jit(jax.grad(lambda x: jnp.sum(f(x) * cot)))(x)  # noqa: E731
    chex.assert_trees_all_close(grad(convs.max_pool), grad(ref))


def test_max_pool_ties_route_the_whole_gradient_once():
    x = jnp.zeros((1, 7, 7, 1))  # every element ties
    grad = jax.grad(lambda x: jnp.sum(convs.max_pool(x)))(x)
    assert float(grad.sum()) == 9.0  # 3×3 outputs, each sends 1 to exactly one input


@pytest.mark.parametrize("k", [5, 3])
def test_space_to_depth_conv_holds_the_plain_conv(k):
    x = jax.random.normal(jax.random.key(4), (2, 12, 10, 1))
    kernel = jax.random.normal(jax.random.key(5), (k, k, 1, 6))
    z = convs._lax_conv(convs.space_to_depth(x), convs.s2d_kernel(kernel))
    b, p, q, _ = z.shape  # [b, p, q, (oh, ow, f)] → [b, 2p + oh, 2q + ow, f]
    y = z.reshape(b, p, q, 2, 2, 6).transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * p, 2 * q, 6)
    chex.assert_trees_all_close(y, convs._lax_conv(x, kernel), atol=1e-5)


@pytest.mark.parametrize("split", [False, True])
def test_pool_bias_relu_equals_flax_and_its_gradient(split):
    """ReLU(max_pool(y) + b), the ReLU folded into the column pool, on both layouts."""
    y = jax.random.normal(jax.random.key(6), (2, 12, 10, 3)) - 1.0  # some windows all < −b
    bias = jnp.array([-0.5, 0.0, 0.7])
    ref = lambda y: nn.relu(nn.max_pool(y, (3, 3), (2, 2)) + bias)  # noqa: E731

    def unsplit(z):  # the space-to-depth layout, channels (oh, ow, f), back to [B, H, W, F]
        if not split:
            return z
        return z.reshape(2, 6, 5, 2, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(2, 12, 10, 3)
    z = y.reshape(2, 6, 2, 5, 2, 3).transpose(0, 1, 3, 2, 4, 5).reshape(2, 6, 5, 12) if split else y
    f = lambda z: convs.pool_bias_relu(z, bias, split)  # noqa: E731
    chex.assert_trees_all_close(unsplit(z), y)
    chex.assert_trees_all_close(f(z), ref(y))
    cot = jax.random.normal(jax.random.key(7), ref(y).shape)
    g = jax.grad(lambda z: jnp.sum(f(z) * cot))(z)
    g_ref = jax.grad(lambda z: jnp.sum(ref(unsplit(z)) * cot))(z)
    assert float(jnp.mean(ref(y) == 0)) > 0.1  # the ReLU cut some windows
    chex.assert_trees_all_close(g, g_ref)


def test_conv_patches_ordering_matches_kernel_layout():
    x = jax.random.normal(jax.random.key(4), (1, 6, 5, 3))
    kernel = jax.random.normal(jax.random.key(5), (2, 2, 3, 4))
    ref = jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME",
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    ours = convs.conv_patches(x, 2, 2) @ kernel.reshape(12, 4)
    chex.assert_trees_all_close(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", ["seed", ONEDNN, "patches"])
def test_seed_vmap_equals_per_seed_without_grouped_convolutions(impl):
    obs = jax.random.randint(jax.random.key(6), (2, 3, 16, 16, 1), 0, 256).astype(jnp.uint8)
    enc = networks.Encoder(block=convs.make_block(impl))
    params = jax.jit(jax.vmap(enc.init))(jax.random.split(jax.random.key(7), 2), obs)
    loss = lambda p, o: jnp.sum(enc.apply(p, o) ** 2)  # noqa: E731
    stacked = jax.jit(jax.vmap(jax.value_and_grad(loss)))
    assert "feature_group_count" not in stacked.lower(params, obs).compile().as_text()
    value, grad = stacked(params, obs)
    single = jax.jit(jax.value_and_grad(loss))
    for s in range(2):
        pick = lambda x, s=s: x[s]  # noqa: E731
        one = single(jax.tree.map(pick, params), obs[s])
        chex.assert_trees_all_close((value[s], jax.tree.map(pick, grad)), one,
                                    rtol=1e-4, atol=1e-5)




def test_the_reference_block_is_the_conv_formulation_and_bad_names_are_named():
    x = jax.random.normal(jax.random.key(8), (2, 9, 9, 3))
    kernel, bias = jax.random.normal(jax.random.key(9), (3, 3, 3, 4)), jnp.arange(4.0) - 2
    chex.assert_trees_all_close(convs.make_block("conv")(x, kernel, bias),
                                networks.conv_pool_block(x, kernel, bias), rtol=1e-6)
    assert convs.make_block("seed") is convs.make_block("seed")  # cached: configs hash equal
    with pytest.raises(ValueError, match="unknown encoder impl 'im2col'"):
        convs.make_block("im2col")


def test_auto_falls_back_to_xla_where_the_native_kernels_are_not_built(monkeypatch):
    from sgrl import kernels
    from sgrl.config import Config, ConfigError
    from sgrl.runs import kernels_backend

    monkeypatch.setattr(native, "available", lambda: False)
    assert kernels.resolve("auto") == "seed"
    b = kernels.backend("auto")
    assert b.update_block is convs.make_block("seed") and b.seed_vmap == "loop"
    assert b.top_k is not kernels.native_top_k
    with pytest.raises(ConfigError, match="--kernels native: .*pip install -e ."):
        kernels_backend(Config(kernels="native"))
