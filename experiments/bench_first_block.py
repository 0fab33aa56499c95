"""The fused first block against oneDNN's convolution and the native pool, in one run.

Times a `dqn` update (batch 64, one seed) and the first block alone (forward, and with
its VJP) with ``sgrl.kernels.convs.FUSE_FIRST_BLOCK`` on and off, and the update on
XLA's reference convolutions, each the median of 5 calls after one warm-up:

    python -m experiments.bench_first_block
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench_learner import timeit
from sgrl import kernels, learner, subgoals
from sgrl.kernels import convs
from sgrl.learner import Batch

B, SHAPE, N_STEP = 64, (80, 80, 1), 5


def _update_time(backend) -> float:
    cfg = learner.LearnerConfig(head="q", num_actions=4, n_step=N_STEP, backend=backend)
    rng = np.random.default_rng(0)
    u8 = lambda: rng.integers(0, 256, (B, *SHAPE), dtype=np.uint8)  # noqa: E731
    z = np.zeros((B, N_STEP), np.float32)
    batch = Batch(u8(), rng.integers(0, 4, B).astype(np.int32), u8(), z, z, z, z, u8())
    memory = subgoals.make_memory(u8()[:2], np.array([[0, 1]]), mask=np.zeros(1, bool))
    update = jax.jit(learner.make_update(cfg), compiler_options=learner.compiler_options())
    state = learner.init(jax.random.key(0), cfg)
    return timeit(lambda: update(state, batch, memory)[1])


def _block_times() -> tuple[float, float]:
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.random((B, *SHAPE), np.float32))
    kernel = jnp.asarray(rng.normal(size=(5, 5, 1, 32)).astype(np.float32) * 0.1)
    bias = jnp.zeros(32)
    block = convs.make_block("onednn")
    fwd = jax.jit(block)
    vjp = jax.jit(jax.grad(lambda k: jnp.sum(block(x, k, bias) ** 2)))
    return timeit(fwd, x, kernel, bias), timeit(vjp, kernel)


def main() -> None:
    print(f"AVX-512 here: {convs._has_avx512()} (FUSE_FIRST_BLOCK default "
          f"{convs.FUSE_FIRST_BLOCK})")
    native = kernels.backend("native")
    rows = {}
    for fuse in (True, False):
        convs.FUSE_FIRST_BLOCK = fuse
        jax.clear_caches()
        fwd, vjp = _block_times()
        rows[f"onednn, first block {'fused' if fuse else 'unfused'}"] = (
            fwd, vjp, _update_time(native))
    jax.clear_caches()
    rows["xla (reference convolutions)"] = (float("nan"), float("nan"),  # (no block row)
                                            _update_time(kernels.backend("xla")))
    print("| encoder | first block fwd (ms) | with VJP (ms) | dqn update (ms) |")
    print("|---|---:|---:|---:|")
    for name, (fwd, vjp, upd) in rows.items():
        print(f"| {name} | {fwd * 1e3:.1f} | {vjp * 1e3:.1f} | {upd * 1e3:.1f} |")


if __name__ == "__main__":
    main()
