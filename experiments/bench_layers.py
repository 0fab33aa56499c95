"""The first conv layer at batch 64: plain 5×5 one-channel vs the space-to-depth form.

Times the forward and the weight gradient of each under XLA's Eigen convolutions
(sgrl's update and refresh setting) and under its default YNN kernels, one jit each,
medians of 9 calls. ``sgrl.networks`` runs the first layer on the s2d grid because
of these numbers (docs/method.md).

    python -m experiments.bench_layers
"""

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import learner, networks


def median_ms(f, *args, reps: int = 9) -> float:
    for _ in range(2):
        jax.block_until_ready(f(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def main() -> None:
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((64, 80, 80, 1), np.float32))
    kernel = jnp.asarray(rng.standard_normal((5, 5, 1, 32), np.float32) * 0.1)
    conv = networks._lax_conv

    def s2d(x, k):
        return conv(networks.space_to_depth(x), networks.s2d_kernel(k))

    def dw(f):
        return lambda x, dy, k: jax.vjp(lambda k: f(x, k), k)[1](dy)[0]
    dy = jnp.asarray(rng.standard_normal((64, 80, 80, 32), np.float32))
    dz = jnp.asarray(rng.standard_normal((64, 40, 40, 128), np.float32))
    print("| first conv layer, batch 64 | Eigen (ms) | YNN (ms) |")
    print("|---|---|---|")
    for name, f, args in (("forward, plain 5×5×1→32", conv, (x, kernel)),
                          ("forward, s2d 3×3×4→128", s2d, (x, kernel)),
                          ("weight gradient, plain", dw(conv), (x, dy, kernel)),
                          ("weight gradient, s2d", dw(s2d), (x, dz, kernel))):
        ms = [median_ms(jax.jit(f, compiler_options=o), *args)
              for o in (learner.compiler_options("update"), {})]
        print(f"| {name} | {ms[0]:.2f} | {ms[1]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
