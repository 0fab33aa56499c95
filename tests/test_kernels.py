"""sgrl's native kernels (sgrl.kernels.native, FFI calls): oneDNN's convolutions, the pools
and the top-k are the same functions as XLA's, in value and VJP, under vmap, in bf16
products, and the backend that chooses them (sgrl.kernels.backend)."""

import platform
import sys
from functools import partial
from pathlib import Path

import chex
import flax.linen
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import kernels, learner, networks, subgoals
from sgrl.kernels import convs, native

# Where the Makefile builds it (Linux x86-64 with g++), the library must be there:
# a broken build fails here instead of silently running XLA's convolutions.
BUILDS_HERE = sys.platform == "linux" and platform.machine() == "x86_64"


def _cpu_flags() -> set[str]:
    cpuinfo = Path("/proc/cpuinfo")
    return set(cpuinfo.read_text().split()) if cpuinfo.exists() else set()


# oneDNN's fpmath_mode::bf16 is a hint. With AMX it multiplies in bf16 (MUST_BF16); with
# AVX512-BF16 alone it may (MAY_BF16): oneDNN 3.2 runs its f32 kernel there
# (`ONEDNN_VERBOSE=1` on an AMD EPYC family 26 prints `brgconv:avx512_core ...
# attr-fpmath:bf16`); without either it computes in f32.
FLAGS = _cpu_flags()
MUST_BF16 = "amx_bf16" in FLAGS
MAY_BF16 = MUST_BF16 or "avx512_bf16" in FLAGS
pytestmark = pytest.mark.skipif(not BUILDS_HERE and not native.available(),
                                reason="oneDNN convolutions are built on Linux x86-64 only")


def test_the_library_is_built_and_auto_picks_it():
    assert native.available(), "pip install -e . builds it (make install)"
    assert kernels.resolve("auto") == "native"
    b = kernels.backend()
    assert b.update_block is convs.make_block("onednn") and b.act_block is convs.make_block("seed")
    assert b.refresh_block is convs.make_block("onednn", "bf16")
    assert b.top_k is kernels.native_top_k and b.seed_vmap == "map"
    assert b is kernels.backend("native")  # cached: one object, one jit cache entry


def lax_conv(x, k):
    return jax.lax.conv_general_dilated(x, k, (1, 1), "SAME",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


LAYERS = [(80, 1, 32, 5), (39, 32, 32, 3), (19, 32, 64, 2), (9, 3, 5, 4)]  # (side, C, F, k)


@pytest.mark.parametrize("side,c,f,k", LAYERS)
def test_conv_and_its_vjp_equal_lax(side, c, f, k):
    x = jax.random.normal(jax.random.key(0), (3, side, side, c))
    kernel = jax.random.normal(jax.random.key(1), (k, k, c, f)) * 0.2
    y_ref, vjp_ref = jax.vjp(lax_conv, x, kernel)
    y, vjp = jax.jit(partial(jax.vjp, convs.dnn_conv))(x, kernel)
    dy = jax.random.normal(jax.random.key(2), y_ref.shape)
    chex.assert_trees_all_close(y, y_ref, rtol=1e-5, atol=1e-4)
    chex.assert_trees_all_close(vjp(dy), vjp_ref(dy), rtol=1e-4, atol=1e-3)


def test_bf16_products_are_close_to_fp32_and_differ_where_the_cpu_has_amx():
    x = jax.random.normal(jax.random.key(3), (4, 19, 19, 32))
    kernel = jax.random.normal(jax.random.key(4), (3, 3, 32, 32)) * 0.2
    ref = lax_conv(x, kernel)
    y = jax.jit(convs.dnn_conv_bf16)(x, kernel)
    err = float(jnp.max(jnp.abs(y - ref)) / jnp.max(jnp.abs(ref)))
    # bf16 products (8-bit mantissa) with f32 accumulation, or f32 products.
    assert err < (1e-2 if MAY_BF16 else 1e-5)
    if MUST_BF16:
        assert err > 1e-5
    grads = jax.jit(jax.grad(lambda x, k: jnp.sum(convs.dnn_conv_bf16(x, k) ** 2),
                             (0, 1)))(x, kernel)
    ref_grads = jax.grad(lambda x, k: jnp.sum(lax_conv(x, k) ** 2), (0, 1))(x, kernel)
    for g, r in zip(grads, ref_grads, strict=True):
        assert float(jnp.max(jnp.abs(g - r)) / jnp.max(jnp.abs(r))) < 2e-2


def test_vmap_over_per_seed_kernels_is_one_call_per_seed():
    x = jax.random.normal(jax.random.key(5), (3, 2, 12, 12, 4))
    kernel = jax.random.normal(jax.random.key(6), (3, 3, 3, 4, 6))
    loss = lambda x, k: jnp.sum(convs.dnn_conv(x, k) ** 2)  # noqa: E731
    f = jax.jit(jax.vmap(jax.value_and_grad(loss, (0, 1))))
    hlo = f.lower(x, kernel).compile().as_text()
    assert hlo.count("sgrl_onednn_conv_fwd") >= 3 and "feature_group_count" not in hlo
    value, grads = f(x, kernel)
    for s in range(3):
        v, g = jax.value_and_grad(lambda x, k: jnp.sum(lax_conv(x, k) ** 2), (0, 1))(
            x[s], kernel[s])
        chex.assert_trees_all_close((value[s], grads[0][s], grads[1][s]), (v, *g),
                                    rtol=1e-4, atol=1e-3)


def test_bad_operands_get_an_error_that_names_them():
    with pytest.raises(Exception, match="rank 4"):
        jax.block_until_ready(native.conv(jnp.zeros((2, 8, 8)), jnp.zeros((3, 3, 8, 4))))
    with pytest.raises(Exception, match="f32 or bf16"):
        jax.block_until_ready(native.conv(jnp.zeros((1, 8, 8, 2), jnp.float16),
                                          jnp.zeros((3, 3, 2, 4), jnp.float16)))
    with pytest.raises(ValueError, match="conv_math"):
        networks.Encoder(block=convs.make_block("seed", "bf16")).init(
            jax.random.key(0), jnp.zeros((1, 16, 16, 1), jnp.uint8))


def test_bf16_refresh_is_close_to_the_fp32_refresh_and_keeps_the_top_k():
    cfg = learner.LearnerConfig(num_actions=3, backend=kernels.backend())
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (41, 80, 80, 1), dtype=np.uint8)
    mem = subgoals.make_memory(frames, np.stack([np.arange(40), np.arange(1, 41)], 1))
    params = jax.jit(partial(learner.init, cfg=cfg))(jax.random.key(0)).params
    fp32 = learner.LearnerConfig(num_actions=3, backend=kernels.backend(refresh_math="fp32"))
    bf16 = jax.jit(learner.make_refresh(cfg, chunk_size=16))(params, mem).cache
    ref = jax.jit(learner.make_refresh(fp32, chunk_size=16))(params, mem).cache
    rel = float(jnp.max(jnp.abs(bf16 - ref)) / jnp.max(jnp.abs(ref)))
    assert rel < (2e-2 if MAY_BF16 else 1e-5) and (rel > 0 or not MUST_BF16), rel


def flax_pool_bias_relu(y, bias):
    return jax.nn.relu(flax.linen.max_pool(y, (3, 3), (2, 2)) + bias)


@pytest.mark.parametrize("shape", [(3, 80, 80, 32), (2, 39, 39, 32), (2, 19, 19, 64),
                                   (1, 8, 7, 5)])
def test_native_pool_and_its_vjp_equal_flax(shape):
    y = jax.random.normal(jax.random.key(7), shape) - 1.5  # unique maxima almost surely
    bias = 0.3 * jax.random.normal(jax.random.key(8), shape[-1:])  # some windows cut
    out, vjp = jax.jit(partial(jax.vjp, convs.dnn_pool_bias_relu))(y, bias)
    ref, vjp_ref = jax.vjp(flax_pool_bias_relu, y, bias)
    np.testing.assert_array_equal(out, ref)  # a max and one add: the same floats
    assert 0 < float(jnp.mean(out == 0)) < 1
    g = jax.random.normal(jax.random.key(9), ref.shape)
    (dy, db), (dy_ref, db_ref) = vjp(g), vjp_ref(g)
    np.testing.assert_array_equal(dy, dy_ref)  # one g per window tap: exact sums of ≤ 4
    np.testing.assert_allclose(db, db_ref, rtol=1e-5, atol=1e-4)  # another summation order
    grad = jax.jit(jax.grad(lambda y, b: jnp.sum(convs.dnn_pool_bias_relu(y, b))))
    assert "sgrl_pool_bwd" in grad.lower(y, bias).as_text()
    assert "sgrl_pool_infer" in jax.jit(convs.dnn_pool_bias_relu).lower(y, bias).as_text()


def test_native_pool_sends_a_tied_window_to_its_first_maximum_by_column():
    y = jnp.zeros((1, 3, 3, 2)).at[0, 1, 2, 0].set(1.0).at[0, 2, 0, 0].set(1.0)
    dy, db = jax.grad(lambda y, b: jnp.sum(convs.dnn_pool_bias_relu(y, b)), (0, 1))(
        y, jnp.array([0.0, 1.0]))
    # Channel 0: taps (1, 2) and (2, 0) tie at 1; the first in column-major order wins.
    # Channel 1: all nine tie at 0 (+ bias 1); tap (0, 0) wins.
    expected = np.zeros((1, 3, 3, 2), np.float32)
    expected[0, 2, 0, 0] = expected[0, 0, 0, 1] = 1
    np.testing.assert_array_equal(dy, expected)
    np.testing.assert_array_equal(db, [1, 1])
    # All cut by the ReLU: no gradient anywhere.
    dy, db = jax.grad(lambda y, b: jnp.sum(convs.dnn_pool_bias_relu(y, b)), (0, 1))(
        y, jnp.array([-1.0, -1.0]))
    assert not np.any(dy) and not np.any(db)


def test_native_pool_under_vmap_equals_each_seed():
    y = jax.random.normal(jax.random.key(10), (3, 2, 19, 19, 8))
    bias = jax.random.normal(jax.random.key(11), (3, 8)) * 0.3
    loss = lambda y, b: jnp.sum(convs.dnn_pool_bias_relu(y, b) ** 2)  # noqa: E731
    dy, db = jax.jit(jax.vmap(jax.grad(loss, (0, 1))))(y, bias)
    ref = lambda y, b: jnp.sum(flax_pool_bias_relu(y, b) ** 2)  # noqa: E731
    for s in range(3):
        chex.assert_trees_all_close((dy[s], db[s]), jax.grad(ref, (0, 1))(y[s], bias[s]),
                                    rtol=1e-5, atol=1e-5)


def test_native_pool_bad_operands_get_an_error_that_names_them():
    with pytest.raises(Exception, match="at least 3×3"):
        jax.block_until_ready(native.pool_bias_relu(jnp.zeros((1, 2, 8, 4)), jnp.zeros(4)))
    with pytest.raises(Exception, match="shapes do not match"):
        jax.block_until_ready(native.pool_bias_relu(jnp.zeros((1, 8, 8, 4)), jnp.zeros(3)))


FUSED = [(3, 80, 80, 5, 32), (2, 17, 13, 3, 16), (2, 12, 10, 5, 48), (1, 9, 11, 1, 64)]
"""(B, H, W, k, F): the paper's first layer (its own unrolled instance) and the generic
loop (other k, other F, odd frame sides)."""


@pytest.mark.parametrize("b,h,w,k,f", FUSED)
def test_fused_first_block_and_its_vjp_equal_lax_conv_then_flax_pool(b, h, w, k, f):
    x = jax.random.uniform(jax.random.key(12), (b, h, w, 1))  # frames / 255
    kernel = 0.3 * jax.random.normal(jax.random.key(13), (k, k, 1, f))
    bias = 0.2 * jax.random.normal(jax.random.key(14), (f,)) - 0.1  # some windows cut
    out, vjp = jax.jit(partial(jax.vjp, convs.dnn_conv1_pool))(x, kernel, bias)
    ref_fn = lambda x, k, b: flax_pool_bias_relu(  # noqa: E731
        jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", precision="highest",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC")), b)
    ref, vjp_ref = jax.vjp(ref_fn, x, kernel, bias)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    assert 0 < float(jnp.mean(out == 0)) < 1
    g = jax.random.normal(jax.random.key(15), ref.shape)
    for got, want in zip(vjp(g), vjp_ref(g), strict=True):  # dx, dkernel, dbias
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    grad = jax.jit(jax.grad(lambda *a: jnp.sum(convs.dnn_conv1_pool(*a)), (1, 2)))
    hlo = grad.lower(x, kernel, bias).as_text()
    assert "sgrl_conv1_pool_fwd" in hlo and "sgrl_conv1_pool_bwd" in hlo
    # Nor the unfused pool backward (it serves only the input gradient, unasked here):
    # XLA drops it when it compiles.
    assert "sgrl_pool_bwd" not in grad.lower(x, kernel, bias).compile().as_text()
    assert "sgrl_onednn_conv_fwd" not in hlo  # the convolution's output is never written
    infer = jax.jit(convs.dnn_conv1_pool).lower(x, kernel, bias).as_text()
    assert "sgrl_conv1_pool_infer" in infer and "sgrl_conv1_pool_fwd" not in infer


def test_the_encoder_runs_its_first_block_fused_and_the_others_unfused(monkeypatch):
    enc = networks.Encoder(block=convs.make_block("onednn"))
    obs = jnp.zeros((2, 80, 80, 1), jnp.uint8)
    params = enc.init(jax.random.key(0), obs)
    monkeypatch.setattr(convs, "FUSE_FIRST_BLOCK", True)
    hlo = jax.jit(enc.apply).lower(params, obs).as_text()
    assert hlo.count('@sgrl_conv1_pool_infer(') == 1
    assert hlo.count('@sgrl_onednn_conv_fwd(') == 2 and hlo.count('@sgrl_pool_infer(') == 2
    # Without AVX-512 (convs.FUSE_FIRST_BLOCK) the first block is unfused too.
    monkeypatch.setattr(convs, "FUSE_FIRST_BLOCK", False)
    hlo = jax.jit(enc.apply).lower(params, obs).as_text()
    assert "sgrl_conv1_pool" not in hlo
    assert hlo.count('@sgrl_onednn_conv_fwd(') == 3 and hlo.count('@sgrl_pool_infer(') == 3
    frames = jax.random.randint(jax.random.key(2), (2, 80, 80, 1), 0, 256).astype(jnp.uint8)
    np.testing.assert_allclose(jax.jit(enc.apply)(params, frames), networks.Encoder().apply(
        params, frames), rtol=1e-4, atol=1e-5)
    monkeypatch.setattr(convs, "FUSE_FIRST_BLOCK", True)
    # A first layer the fused kernel does not take (F = 8) runs unfused, and equally.
    enc8 = networks.Encoder(block=convs.make_block("onednn"), channels=(8, 32, 64))
    params8 = enc8.init(jax.random.key(0), obs)
    assert "sgrl_conv1_pool" not in jax.jit(enc8.apply).lower(params8, obs).as_text()
    obs = jax.random.randint(jax.random.key(1), (2, 80, 80, 1), 0, 256).astype(jnp.uint8)
    np.testing.assert_allclose(enc.apply(params, obs),
                               networks.Encoder().apply(params, obs),
                               rtol=1e-4, atol=1e-5)


def test_fused_first_block_under_vmap_equals_each_seed():
    x = jax.random.uniform(jax.random.key(16), (3, 2, 12, 12, 1))
    kernel = 0.3 * jax.random.normal(jax.random.key(17), (3, 5, 5, 1, 32))
    bias = 0.1 * jax.random.normal(jax.random.key(18), (3, 32))
    loss = lambda *a: jnp.sum(convs.dnn_conv1_pool(*a) ** 2)  # noqa: E731
    grads = jax.jit(jax.vmap(jax.grad(loss, (1, 2))))(x, kernel, bias)
    for s in range(3):
        chex.assert_trees_all_close(jax.tree.map(lambda a, s=s: a[s], grads),
                                    jax.grad(loss, (1, 2))(x[s], kernel[s], bias[s]),
                                    rtol=1e-6, atol=1e-6)


def test_fused_first_block_bad_operands_get_an_error_that_names_them():
    with pytest.raises(ValueError, match="multiple of 16"):
        native.conv1_pool_bias_relu(jnp.zeros((1, 8, 8, 1)), jnp.zeros((5, 5, 1, 8)),
                                    jnp.zeros(8))
    with pytest.raises(ValueError, match=r"x \[B,H,W,1\]"):
        native.conv1_pool_bias_relu_infer(jnp.zeros((1, 8, 8, 2)), jnp.zeros((5, 5, 2, 16)),
                                          jnp.zeros(16))


def _brute_force_dot_top_k(q, keys, mask, k):
    scores = np.where(mask, keys.astype(np.float64) @ q, -np.inf)
    return np.argsort(-scores, kind="stable")[:k]  # ties: the lower index first


@pytest.mark.parametrize("n,kd,k,drop", [(10_000, 16, 5, 0.0), (100_000, 16, 5, 0.5),
                                         (1000, 16, 64, 0.2), (37, 3, 5, 0.0), (7, 16, 5, 0.8),
                                         (300, 16, 300, 0.5), (1000, 24, 5, 0.1)])
def test_dot_top_k_is_the_exact_top_k_with_ties_and_masks(n, kd, k, drop):
    rng = np.random.default_rng(n + k)
    mask = rng.random(n) >= drop
    # Small integers: every product and sum is exact, so ties are real ties.
    q, keys = (rng.integers(-3, 4, shape).astype(np.float32) for shape in ((kd,), (n, kd)))
    idx = jax.jit(native.dot_top_k, static_argnums=3)(q, keys, mask, k)
    np.testing.assert_array_equal(idx, _brute_force_dot_top_k(q, keys, mask, k))
    q, keys = rng.normal(size=kd).astype(np.float32), rng.normal(size=(n, kd)).astype(np.float32)
    idx = native.dot_top_k(jnp.asarray(q), jnp.asarray(keys), jnp.asarray(mask), k)
    np.testing.assert_array_equal(idx, _brute_force_dot_top_k(q, keys, mask, k))


def test_dot_top_k_orders_zeros_infinities_and_nans_as_lax_top_k():
    """The IEEE total order, lax.top_k's comparator: −NaN < −inf < −0 < +0 < inf < NaN."""
    special = np.array([1.0, np.nan, -0.0, 0.0, np.inf, -np.inf, -np.nan, 1.0, 0.0, -0.0],
                       np.float32)
    scores = np.tile(special, 5)[:48]  # three blocks of 16
    keys, q = scores[:, None], np.ones(1, np.float32)  # K = 1: each score is 1 · its key
    mask = np.ones(48, bool)
    for k in (1, 5, 20, 48):
        np.testing.assert_array_equal(native.dot_top_k(q, keys, mask, k),
                                      jax.lax.top_k(scores, k)[1])


def test_dot_top_k_under_vmap_over_queries_seeds_and_memories():
    rng = np.random.default_rng(1)
    S, B, n, kd, k = 3, 5, 500, 16, 5
    q = rng.normal(size=(S, B, kd)).astype(np.float32)
    keys = rng.normal(size=(S, n, kd)).astype(np.float32)
    mask = rng.random((S, n)) > 0.3
    f = partial(native.dot_top_k, k=k)
    expected = np.array([[_brute_force_dot_top_k(q[s, b], keys[s], mask[s], k)
                          for b in range(B)] for s in range(S)])
    states = jax.vmap(f, (0, None, None))  # the extractor's: one seed's memory
    np.testing.assert_array_equal(jax.jit(jax.vmap(states))(q, keys, mask), expected)
    # Seeds outside, with the mask shared: the kernel broadcasts what is not batched.
    shared = np.array([[_brute_force_dot_top_k(q[s, b], keys[s], mask[0], k) for b in range(B)]
                       for s in range(S)])
    np.testing.assert_array_equal(jax.vmap(states, (0, 0, None))(q, keys, mask[0]), shared)
    # One query against each seed's memory (the query is the broadcast one).
    one = np.array([_brute_force_dot_top_k(q[0, 0], keys[s], mask[s], k) for s in range(S)])
    np.testing.assert_array_equal(jax.vmap(f, (None, 0, 0))(q[0, 0], keys, mask), one)


def test_extract_takes_the_native_top_k_and_keeps_its_gradient():
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (301, 8, 8, 1), dtype=np.uint8)
    mem = subgoals.make_memory(frames, np.stack([np.arange(300), np.arange(1, 301)], 1))
    mem = mem.replace(cache=jnp.asarray(rng.normal(size=(301, 64)), jnp.float32))
    params = subgoals.init_extractor(jax.random.key(3))
    phi = jnp.asarray(rng.normal(size=(8, 64)), jnp.float32)
    ext = lambda top_k: jax.vmap(partial(subgoals.extract, top_k=top_k), (None, 0, None))  # noqa: E731
    hlo = jax.jit(ext(kernels.native_top_k)).lower(params, phi, mem).as_text()
    assert "sgrl_dot_top_k" in hlo and "chlo.top_k" not in hlo

    def loss(params, phi, ext):
        g, _ = ext(params, phi, mem)
        return jnp.sum(g * jnp.arange(1.0, 9.0))
    fast = jax.grad(loss)(params, phi, ext(kernels.native_top_k))
    assert "chlo.top_k" in jax.jit(ext(subgoals.top_k_pairs)).lower(params, phi, mem).as_text()
    reference = jax.grad(loss)(params, phi, ext(subgoals.top_k_pairs))
    chex.assert_trees_all_close(fast, reference, rtol=1e-6, atol=1e-7)


def test_dot_top_k_bad_operands_get_an_error_that_names_them():
    q, keys, mask = jnp.zeros(16), jnp.zeros((10, 16)), jnp.ones(10, bool)
    with pytest.raises(ValueError, match="1 ≤ k ≤ N"):
        native.dot_top_k(q, keys, mask, 11)
    with pytest.raises(ValueError, match=r"keys f32\[N, K\]"):
        native.dot_top_k(q, keys.T, mask, 5)
    with pytest.raises(ValueError, match="mask bool"):
        native.dot_top_k(q, keys, mask.astype(jnp.float32), 5)
