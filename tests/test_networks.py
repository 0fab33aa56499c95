"""Networks: the paper's layer shapes and the heads."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import networks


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


def test_layer_norm_phi_is_relu_of_the_normalized_dense_output():
    """``norm="layer"``: φ = ReLU(LayerNorm(dense)), the paper's parameters plus the norm's
    scale and bias; every state then activates at least one unit, and the default adds
    nothing (the paper's parameter tree, so old checkpoints load)."""
    obs = jax.random.randint(jax.random.key(2), (6, 20, 20, 1), 0, 256).astype(jnp.uint8)
    plain, normed = networks.Encoder(hidden=16), networks.Encoder(hidden=16, norm="layer")
    p_plain, p_norm = plain.init(jax.random.key(3), obs), normed.init(jax.random.key(3), obs)
    assert "norm" not in p_plain["params"]
    assert jax.tree.map(jnp.shape, p_norm["params"]["norm"]) == {"scale": (16,), "bias": (16,)}
    # the same dense output: capture the pre-ReLU activations of the plain encoder
    _, inter = plain.apply(p_plain, obs, capture_intermediates=True)
    pre = inter["intermediates"]["dense"]["__call__"][0]  # [6, 16]
    mu, var = pre.mean(-1, keepdims=True), pre.var(-1, keepdims=True)
    expected = np.maximum((pre - mu) / np.sqrt(var + 1e-6), 0.0)
    phi = normed.apply(p_norm, obs)
    chex.assert_trees_all_close(phi, expected, rtol=1e-4, atol=1e-5)
    assert bool(jnp.all(jnp.any(phi > 0, axis=-1)))
    with pytest.raises(ValueError, match="norm must be 'none' or 'layer'"):
        networks.Encoder(hidden=16, norm="batch").init(jax.random.key(3), obs)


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
