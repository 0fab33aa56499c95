"""Expert memory: exact top-k, extraction against a NumPy brute force, NaN-freedom, refresh."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import subgoals
from sgrl.networks import Encoder

SHAPE = (16, 16, 1)  # the encoder works on any frame ≥ 15×15; small keeps the suite fast


def _memory(rng, num_pairs, hidden=64, frames=None, mask=None):
    frames = frames if frames is not None else num_pairs + 1
    mem = subgoals.make_memory(
        rng.integers(0, 256, (frames, *SHAPE), dtype=np.uint8),
        np.stack([np.arange(num_pairs), np.arange(1, num_pairs + 1)], 1) % frames, mask)
    return mem.replace(cache=jnp.asarray(rng.random((frames, hidden), np.float32)))


def _brute_force_topk(scores, mask, k):
    s = np.where(mask, scores, -np.inf)
    idx = np.argsort(-s, kind="stable")[:k]  # ties: lower index first, like lax.top_k
    return s[idx], idx


@pytest.mark.parametrize("n, k, ties, drop", [
    (10, 5, False, 0.0), (1000, 5, True, 0.0), (1000, 5, True, 0.5), (100_000, 5, False, 0.3),
    (100_000, 5, True, 0.5), (7, 5, False, 0.8)])
def test_top_k_exact_against_argsort(n, k, ties, drop):
    rng = np.random.default_rng(n + k)
    scores = rng.integers(-3, 4, n).astype(np.float32) if ties else rng.normal(size=n)
    scores = scores.astype(np.float32)
    mask = rng.random(n) >= drop
    values, idx = jax.jit(subgoals.top_k_masked, static_argnums=2)(scores, mask, k)
    expected_values, expected_idx = _brute_force_topk(scores, mask, k)
    np.testing.assert_array_equal(values, expected_values)
    np.testing.assert_array_equal(idx, expected_idx)


def _numpy_extract(params, phi, cache, pairs, mask, k, eps=subgoals.EPS):
    # Scores per frame, then per pair: pairs that share a frame tie exactly. (A matmul
    # over the pairs' rows can round identical rows differently by their position in
    # the BLAS kernel's blocks, as OpenBLAS does with AVX2, which breaks such ties.)
    scores = ((cache @ params["w_k"]) @ (phi @ params["w_k"]))[pairs[:, 0]]
    vals, idx = _brute_force_topk(scores, mask, k)
    valid = np.isfinite(vals)
    w = np.exp(vals - vals[valid].max()) * valid if valid.any() else np.zeros(k)
    w = w / w.sum() if valid.any() else w
    v = (cache[pairs[idx, 0]] - cache[pairs[idx, 1]]) @ params["w_v"]
    g_hat = np.maximum(w @ v, 0)
    norm = np.linalg.norm(g_hat)
    return (g_hat / norm if norm >= eps else np.zeros_like(g_hat)), idx, w


@pytest.mark.parametrize("n, drop", [(50, 0.0), (2000, 0.5), (100_000, 0.2)])
def test_extract_against_numpy(n, drop):
    rng = np.random.default_rng(n)
    mem = _memory(rng, n, frames=min(n + 1, 5000), mask=rng.random(n) >= drop)
    params = subgoals.init_extractor(jax.random.key(n))
    phi = rng.random((8, 64), np.float32)
    g, aux = jax.jit(jax.vmap(subgoals.extract, (None, 0, None)))(params, phi, mem)
    numpy_params = jax.tree.map(np.asarray, params)
    for b in range(8):
        g_np, idx_np, w_np = _numpy_extract(numpy_params, phi[b], np.asarray(mem.cache),
                                            np.asarray(mem.pairs), np.asarray(mem.mask), 5)
        np.testing.assert_array_equal(aux["idx"][b], idx_np)
        np.testing.assert_allclose(aux["weights"][b], w_np, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(g[b], g_np, rtol=1e-4, atol=1e-5)
    norms = np.linalg.norm(np.asarray(g), axis=-1)
    assert np.all((np.abs(norms - 1) < 1e-5) | (norms == 0))


def _extract_grad(params, phi, mem):
    def f(params, phi):
        g, _ = subgoals.extract(params, phi, mem)
        return jnp.sum(g * jnp.arange(1.0, 9.0))
    return jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(params, phi)


def _dense_extract(params, phi, mem, k=5):
    """The extractor as first written: g from the top-k *values* of all N scores (the
    gradient flows back through a dense [N] cotangent and every key)."""
    scores = subgoals.keys(params, mem) @ (phi @ params["w_k"])
    top, idx = subgoals.top_k_masked(scores, mem.mask, k)
    valid = top > -jnp.inf
    weights = jax.nn.softmax(jnp.where(valid, top, jnp.finfo(top.dtype).min)) * valid
    g, _ = subgoals.safe_normalize(jax.nn.relu(weights @ subgoals.values(params, mem, idx)))
    return g


@pytest.mark.parametrize("drop", [0.0, 0.5])
def test_recomputed_top_k_scores_give_the_dense_gradient(drop):
    rng = np.random.default_rng(5)
    mem = _memory(rng, 3000, mask=rng.random(3000) >= drop)
    params = subgoals.init_extractor(jax.random.key(5))
    phi = jnp.asarray(rng.random(64, np.float32))
    weight = jnp.arange(1.0, 9.0)

    def loss(extract):
        return lambda p, phi: jnp.sum(extract(p, phi) * weight)
    ours = jax.jit(jax.value_and_grad(loss(lambda p, phi: subgoals.extract(p, phi, mem)[0]),
                                      (0, 1)))(params, phi)
    dense = jax.jit(jax.value_and_grad(loss(lambda p, phi: _dense_extract(p, phi, mem)),
                                       (0, 1)))(params, phi)
    assert float(jnp.abs(dense[1][0]["w_k"]).max()) > 0
    chex.assert_trees_all_close(ours, dense, rtol=1e-5, atol=1e-6)


def test_all_pairs_masked_gives_zero_not_nan():
    rng = np.random.default_rng(0)
    mem = _memory(rng, 20, mask=np.zeros(20, bool))
    params = subgoals.init_extractor(jax.random.key(0))
    g, aux = jax.jit(subgoals.extract)(params, jnp.ones(64), mem)
    chex.assert_trees_all_close(g, jnp.zeros(8))
    chex.assert_trees_all_close(aux["weights"], jnp.zeros(5))
    value, grads = _extract_grad(params, jnp.ones(64), mem)
    assert float(value) == 0.0
    chex.assert_tree_all_finite(grads)


def test_fewer_valid_pairs_than_k():
    rng = np.random.default_rng(1)
    mask = np.zeros(20, bool)
    mask[[3, 11]] = True
    mem = _memory(rng, 20, mask=mask)
    _, aux = jax.jit(subgoals.extract)(subgoals.init_extractor(jax.random.key(1)),
                                       jnp.ones(64), mem)
    assert set(np.asarray(aux["idx"][:2])) == {3, 11}
    np.testing.assert_allclose(aux["weights"][2:], 0.0)
    np.testing.assert_allclose(aux["weights"].sum(), 1.0, rtol=1e-6)


@pytest.mark.parametrize("case", ["relu_kills_all", "zero_directions"])
def test_zero_subgoal_is_zero_not_nan(case):
    rng = np.random.default_rng(2)
    mem = _memory(rng, 20)
    params = subgoals.init_extractor(jax.random.key(2))
    if case == "relu_kills_all":
        # φ ≥ 0 and ŝ − ŝ' chosen ≥ 0 everywhere, W^v ≤ 0: every value ≤ 0, ReLU → ĝ = 0.
        cache = np.sort(rng.random((21, 64), np.float32), axis=0)[::-1].copy()
        mem = mem.replace(cache=jnp.asarray(cache))
        params["w_v"] = -jnp.abs(params["w_v"])
    else:
        mem = mem.replace(cache=jnp.ones((21, 64)))  # φ(ŝ) = φ(ŝ'): every v_i = 0
    g, aux = jax.jit(subgoals.extract)(params, jnp.ones(64), mem)
    chex.assert_trees_all_close(g, jnp.zeros(8))
    assert float(aux["g_norm"]) == 0.0
    _, grads = _extract_grad(params, jnp.ones(64), mem)
    chex.assert_tree_all_finite(grads)


def test_gradient_flows_to_extractor_not_cache():
    rng = np.random.default_rng(3)
    mem = _memory(rng, 200)
    params = subgoals.init_extractor(jax.random.key(3))

    def f(params, cache):
        g, _ = subgoals.extract(params, jnp.ones(64), mem.replace(cache=cache))
        return jnp.sum(g * jnp.arange(1.0, 9.0))
    grads, grad_cache = jax.grad(f, argnums=(0, 1))(params, mem.cache)
    assert float(jnp.abs(grads["w_k"]).sum()) > 0 and float(jnp.abs(grads["w_v"]).sum()) > 0
    chex.assert_trees_all_close(grad_cache, jnp.zeros_like(mem.cache))


def test_refresh_encodes_every_frame_in_chunks():
    rng = np.random.default_rng(4)
    mem = _memory(rng, 40, frames=37)
    enc = Encoder()
    enc_params = enc.init(jax.random.key(4), mem.frames[:1])
    fresh = jax.jit(lambda p, m: subgoals.refresh(p, m, encoder=enc, chunk_size=8))(
        enc_params, mem)  # 37 frames: the last chunk is padded
    chex.assert_trees_all_close(fresh.cache, enc.apply(enc_params, mem.frames),
                                rtol=1e-5, atol=1e-5)


def test_seed_axes_and_masks():
    rng = np.random.default_rng(5)
    mem = subgoals.broadcast_seeds(_memory(rng, 30), 3)
    chex.assert_shape([mem.cache, mem.mask], [(3, 31, 64), (3, 30)])
    mem = mem.replace(mask=mem.mask.at[1, :].set(False))
    params = jax.vmap(subgoals.init_extractor)(jax.random.split(jax.random.key(5), 3))
    g, _ = jax.vmap(subgoals.extract, (0, None, subgoals.seed_axes(mem)))(
        params, jnp.ones(64), mem)
    chex.assert_shape(g, (3, 8))
    chex.assert_trees_all_close(g[1], jnp.zeros(8))  # seed 1 has every pair masked
    dropped = subgoals.drop_pairs(_memory(rng, 1000), jax.random.key(6), 0.5)
    assert dropped.mask.shape == (1000,) and 400 < int(dropped.mask.sum()) < 600


def test_make_memory_validates():
    frames = np.zeros((5, *SHAPE), np.uint8)
    with pytest.raises(ValueError):
        subgoals.make_memory(frames.astype(np.float32), [[0, 1]])
    with pytest.raises(ValueError):
        subgoals.make_memory(frames, [[0, 5]])
    with pytest.raises(ValueError):
        subgoals.make_memory(frames, [[0, 1]], mask=[True, False])
