"""Networks: the paper's layer shapes, the matmul formulation equals lax.conv, heads."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import networks, onednn

ONEDNN = pytest.param("onednn", marks=pytest.mark.skipif(
    not onednn.available(), reason="oneDNN convolutions not built (tests/test_onednn.py)"))


@pytest.fixture(scope="module")
def full_size():
    """One 80×80 encoder, initialized once for the module (the full-size compile is slow)."""
    obs = jax.random.randint(jax.random.key(0), (2, 80, 80, 1), 0, 256).astype(jnp.uint8)
    params = jax.jit(networks.Encoder().init)(jax.random.key(1), obs)
    return obs, params


def test_encoder_has_the_papers_four_layers(full_size):
    obs, params = full_size
    shapes = jax.tree.map(jnp.shape, params["params"])
    assert shapes == {
        "conv0": {"kernel": (5, 5, 1, 32), "bias": (32,)},
        "conv1": {"kernel": (3, 3, 32, 32), "bias": (32,)},
        "conv2": {"kernel": (2, 2, 32, 64), "bias": (64,)},
        "dense": {"kernel": (9 * 9 * 64, 64), "bias": (64,)},  # 80 → 39 → 19 → 9
    }
    phi = jax.jit(networks.Encoder().apply)(params, obs)
    chex.assert_shape(phi, (2, 64))
    assert float(phi.min()) >= 0.0  # ReLU after the dense layer too


@pytest.mark.parametrize("impl", ["seed", ONEDNN, "patches"])
def test_fast_formulations_equal_lax_conv_forward_and_gradient(full_size, impl):
    obs, params = full_size

    def f(impl):
        return jax.jit(jax.value_and_grad(
            lambda p: jnp.sum(networks.Encoder(impl=impl).apply(p, obs) ** 2)))
    (v_patch, g_patch), (v_conv, g_conv) = f(impl)(params), f("conv")(params)
    chex.assert_trees_all_close(v_patch, v_conv, rtol=1e-4)
    chex.assert_trees_all_close(g_patch, g_conv, rtol=2e-3, atol=1e-5)


def test_max_pool_equals_flax_and_its_gradient():
    x = jax.random.normal(jax.random.key(2), (2, 11, 9, 3))  # continuous: unique maxima
    ref = lambda x: nn.max_pool(x, (3, 3), (2, 2))  # noqa: E731
    chex.assert_trees_all_close(networks.max_pool(x), ref(x))
    cot = jax.random.normal(jax.random.key(3), ref(x).shape)
    grad = lambda f: jax.jit(jax.grad(lambda x: jnp.sum(f(x) * cot)))(x)  # noqa: E731
    chex.assert_trees_all_close(grad(networks.max_pool), grad(ref))


def test_max_pool_ties_route_the_whole_gradient_once():
    x = jnp.zeros((1, 7, 7, 1))  # every element ties
    grad = jax.grad(lambda x: jnp.sum(networks.max_pool(x)))(x)
    assert float(grad.sum()) == 9.0  # 3×3 outputs, each sends 1 to exactly one input


@pytest.mark.parametrize("k", [5, 3])
def test_space_to_depth_conv_holds_the_plain_conv(k):
    x = jax.random.normal(jax.random.key(4), (2, 12, 10, 1))
    kernel = jax.random.normal(jax.random.key(5), (k, k, 1, 6))
    z = networks._lax_conv(networks.space_to_depth(x), networks.s2d_kernel(kernel))
    b, p, q, _ = z.shape  # [b, p, q, (oh, ow, f)] → [b, 2p + oh, 2q + ow, f]
    y = z.reshape(b, p, q, 2, 2, 6).transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * p, 2 * q, 6)
    chex.assert_trees_all_close(y, networks._lax_conv(x, kernel), atol=1e-5)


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
    f = lambda z: networks.pool_bias_relu(z, bias, split)  # noqa: E731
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
    ours = networks.conv_patches(x, 2, 2) @ kernel.reshape(12, 4)
    chex.assert_trees_all_close(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", ["seed", ONEDNN, "patches"])
def test_seed_vmap_equals_per_seed_without_grouped_convolutions(impl):
    obs = jax.random.randint(jax.random.key(6), (2, 3, 16, 16, 1), 0, 256).astype(jnp.uint8)
    enc = networks.Encoder(impl=impl)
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


def test_factorized_q_is_g_w_phi_plus_b():
    head = networks.FactorizedQ(num_actions=3, value_dim=8)
    phi = jax.random.normal(jax.random.key(8), (4, 64))
    g = jax.random.normal(jax.random.key(9), (4, 8))
    params = head.init(jax.random.key(10), phi, g)
    w, b = params["params"]["w"], params["params"]["b"] + 1.0
    params = {"params": {"w": w, "b": b}}
    chex.assert_shape(w, (3, 8, 64))
    expected = np.einsum("bv,avh,bh->ba", g, w, phi) + b
    chex.assert_trees_all_close(head.apply(params, phi, g), expected, rtol=1e-5, atol=1e-5)
    chex.assert_trees_all_close(head.apply(params, phi, jnp.zeros((4, 8))),
                                jnp.broadcast_to(b, (4, 3)))


def test_dqn_and_policy_heads():
    phi = jnp.ones((5, 64))
    for head in (networks.DQNHead(4), networks.PolicyHead(4)):
        out = head.apply(head.init(jax.random.key(11), phi), phi)
        chex.assert_shape(out, (5, 4))
