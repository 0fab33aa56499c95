"""The encoder's three conv layers and their pools at batch 64, one jit per cell,
medians of 9 calls.

For each layer: forward, input gradient and weight gradient (the first layer needs no
input gradient) under

* XLA's convolutions with sgrl's update options (Eigen), the first layer both plain
  and on the space-to-depth grid (``impl="seed"`` uses the s2d form);
* oneDNN through XLA's FFI (``sgrl.kernels.native``, ``impl="onednn"``), fp32 and with bf16
  products (``conv_math="bf16"``, which the refresh uses on the layers where it wins).

Each XLA cell includes the transposes XLA adds around its convolution. Then each
layer's pool, ReLU(max_pool 3×3/2(y) + b), undifferentiated and with its VJP, under
flax (``nn.max_pool``), XLA with sgrl's custom VJP (``pool_bias_relu``) and sgrl's
native kernels (``dnn_pool_bias_relu``: ``sgrl_pool_infer`` undifferentiated). The
choices in ``sgrl.kernels.convs`` (s2d for XLA, plain for oneDNN, bf16 refresh products only
past the first layer, the native pool where it is built) come from these tables
(docs/performance.md). Last, the first block (conv, bias, ReLU, pool) unfused and fused
(``convs.dnn_conv1_pool``).

    python -m experiments.bench_layers
"""

import statistics
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sgrl import learner
from sgrl.kernels import convs, native

B = 64
LAYERS = (("conv0 5×5×1→32, 80×80", 80, 1, 32, 5), ("conv1 3×3×32→32, 39×39", 39, 32, 32, 3),
          ("conv2 2×2×32→64, 19×19", 19, 32, 64, 2))


def median_ms(f, *args, reps: int = 9) -> float:
    for _ in range(2):
        jax.block_until_ready(f(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def s2d_conv(x, k):
    return convs._lax_conv(convs.space_to_depth(x), convs.s2d_kernel(k))


def parts(conv):
    """(forward, input gradient, weight gradient) functions of a differentiable conv."""
    return (conv, lambda x, k, dy: jax.vjp(lambda x: conv(x, k), x)[1](dy)[0],
            lambda x, k, dy: jax.vjp(lambda k: conv(x, k), k)[1](dy)[0])


def main() -> None:
    rng = np.random.default_rng(0)
    impls = [("XLA (Eigen)", convs._lax_conv)]
    if native.available():
        impls += [("oneDNN fp32", convs.dnn_conv), ("oneDNN bf16 products",
                                                        convs.dnn_conv_bf16)]
    else:
        print(native.status())
    opts = learner.compiler_options("update")
    print("| layer, batch 64 | formulation | forward (ms) | input grad (ms) | weight grad (ms) |")
    print("|---|---|---|---|---|")
    for name, side, c, f, k in LAYERS:
        x = jnp.asarray(rng.standard_normal((B, side, side, c), np.float32))
        kernel = jnp.asarray(rng.standard_normal((k, k, c, f), np.float32) * 0.1)
        rows = list(impls)
        if c == 1:
            rows.insert(1, ("XLA (Eigen), s2d 3×3×4→128", s2d_conv))
        for label, conv in rows:
            out = jax.eval_shape(conv, x, kernel).shape  # the s2d form's is [B, 40, 40, 4F]
            dy = jnp.asarray(rng.standard_normal(out, np.float32))
            cells = []
            for i, fn in enumerate(parts(conv)):
                if i == 1 and c == 1:
                    cells.append("—")  # the frames need no gradient
                    continue
                args = (x, kernel) if i == 0 else (x, kernel, dy)
                cells.append(f"{median_ms(jax.jit(fn, compiler_options=opts), *args):.2f}")
            print(f"| {name} | {label} | {' | '.join(cells)} |", flush=True)
    pools(rng, opts)
    first_block(rng, opts)


def first_block(rng, opts) -> None:
    """The first block, ReLU(pool(conv(x)) + b), unfused (oneDNN's conv, then the native
    pool) and fused (``convs.dnn_conv1_pool``), interleaved over 3 rounds:
    undifferentiated, and forward + VJP for the kernel and bias (what the update needs)."""
    if not native.available():
        return
    x = jnp.asarray(rng.random((B, 80, 80, 1), np.float32))
    kernel = jnp.asarray(rng.standard_normal((5, 5, 1, 32), np.float32) * 0.2)
    bias = jnp.asarray(rng.standard_normal(32, np.float32) * 0.1)
    g = jnp.asarray(rng.standard_normal((B, 39, 39, 32), np.float32))
    blocks = {"oneDNN conv + native pool":
              lambda x, k, b: convs.dnn_pool_bias_relu(convs.dnn_conv(x, k), b),
              "fused (sgrl_conv1_pool_*)": convs.dnn_conv1_pool}
    fns = {}
    for label, block in blocks.items():
        vjp = lambda x, k, b, g, f=block: jax.vjp(lambda k, b: f(x, k, b), k, b)[1](g)  # noqa: E731
        fns[label] = (jax.jit(block, compiler_options=opts), jax.jit(vjp, compiler_options=opts))
    cells = {label: ([], []) for label in blocks}
    for _ in range(3):
        for label, (fwd, vjp) in fns.items():
            cells[label][0].append(median_ms(fwd, x, kernel, bias))
            cells[label][1].append(median_ms(vjp, x, kernel, bias, g))
    print("\n| first block 5×5×1→32 + pool, 80×80, batch 64 | forward (ms) | forward + VJP (ms) |")
    print("|---|---|---|")
    for label, (fwd, vjp) in cells.items():
        print(f"| {label} | {statistics.median(fwd):.2f} | {statistics.median(vjp):.2f} |")


def flax_pool(y, bias):
    return jax.nn.relu(nn.max_pool(y, (3, 3), (2, 2)) + bias)


def pools(rng, opts) -> None:
    impls = [("flax nn.max_pool", flax_pool), ("XLA, custom VJP", convs.pool_bias_relu)]
    if native.available():
        impls.append(("native (sgrl.kernels.native)", convs.dnn_pool_bias_relu))
    print("\n| pool input, batch 64 | formulation | forward (ms) | forward + VJP (ms) |")
    print("|---|---|---|---|")
    for name, side, _, f, _ in LAYERS:
        y = jnp.asarray(rng.standard_normal((B, side, side, f), np.float32))
        bias = jnp.asarray(rng.standard_normal(f, np.float32) * 0.1)
        g = jnp.asarray(rng.standard_normal(native.pool_shape(y.shape), np.float32))
        for label, pool in impls:
            vjp = lambda y, b, g, pool=pool: jax.vjp(pool, y, b)[1](g)  # noqa: E731
            cells = [median_ms(jax.jit(pool, compiler_options=opts), y, bias),
                     median_ms(jax.jit(vjp, compiler_options=opts), y, bias, g)]
            print(f"| {name.split()[0]} output, {side}×{side}×{f} | {label} | "
                  f"{cells[0]:.2f} | {cells[1]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
