"""Scale-out: what the seed mesh costs on one device, and the same run on 1 vs 2 devices.

    python -m experiments.bench scale          # both
    python -m experiments.bench_scale overhead # only the first

Overhead: the trainer's update (`sgrl.train.Learner`, `jit(shard_map(vmap(update)))`
on a 1-device mesh) against a plain `jit(vmap(update))`, 2 seeds of `ours`, batch 64,
a 2,000-pair memory, timed alternately (medians of 6 after a warm-up call).

Each configuration is a real training run (`cpu` preset on basic, `ours`, 2 seeds,
3 epochs of 60 steps, 2 evaluation episodes) in its own process with
`XLA_FLAGS=--xla_force_host_platform_device_count=2`; the numbers are the last
epoch's `env_steps_per_s` and `updates_per_s` (all seeds together) from its
metrics.jsonl, so compilation is not counted. On one machine the two devices share
its cores: this measures what the mesh costs or gains where devices are not extra
hardware; on several GPUs or hosts each device brings its own.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from sgrl.logs import read_metrics

ROOT = Path(__file__).resolve().parents[1]
EXPERT = ROOT / "data" / "experts" / "basic-paper-scripted.npz"


def one(devices: int, workdir: Path) -> dict:
    run = workdir / f"devices-{devices}"
    args = [sys.executable, "-m", "experiments.exp", "cpu", "--task", "basic", "--seeds", "2",
            "--devices", str(devices), "--epochs", "3", "--steps-per-epoch", "60",
            "--eval-episodes", "2", "--no-plot", "--expert", str(EXPERT), "--run-dir", str(run)]
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    last = [m for m in read_metrics(run / "metrics.jsonl") if m["epoch"] == 2][0]
    return {k: last[k] for k in ("env_steps_per_s", "updates_per_s", "epoch_time",
                                 "update_time", "refresh_time")}


def overhead(S: int = 2, reps: int = 6) -> None:
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from sgrl import learner as L
    from sgrl import parallel, subgoals
    from sgrl.train import Learner, _finite_or_unchanged

    cfg = L.LearnerConfig(agent="ours", num_actions=4)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (2000, 80, 80, 1), dtype=np.uint8)
    pairs = np.stack([np.arange(1999), np.arange(1, 2000)], 1)
    memory = subgoals.broadcast_seeds(subgoals.make_memory(frames, pairs), S)
    axes = subgoals.seed_axes(memory)
    mesh = parallel.SeedMesh(S, 1)
    memories = {"mesh": mesh.put(memory, axes), "plain": memory}
    fns = {"mesh": Learner(cfg, memories["mesh"], mesh).update,
           "plain": jax.jit(jax.vmap(_finite_or_unchanged(L.make_update(cfg)),
                                     in_axes=(0, 0, axes)),
                            donate_argnums=0, compiler_options=L.compiler_options("update"))}
    init = lambda: jax.vmap(lambda k: L.init(k, cfg))(  # noqa: E731
        jax.vmap(jax.random.key)(jnp.arange(S)))
    states = {"mesh": mesh.put(init()), "plain": init()}
    obs = lambda: rng.integers(0, 255, (S, 64, 80, 80, 1), dtype=np.uint8)  # noqa: E731
    z = np.zeros((S, 64, 5), np.float32)
    batch = L.Batch(obs(), rng.integers(0, 4, (S, 64)).astype(np.int32), obs(), z, z, z, z,
                    obs())
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(reps + 1):
        for k, f in fns.items():
            t0 = time.perf_counter()
            states[k], _, finite = f(states[k], batch, memories[k])
            jax.block_until_ready(finite)
            if r:  # (the first call compiles)
                times[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"update of {S} seeds, batch 64: seed mesh (1 device) {med['mesh']:.3f} s, plain "
          f"jit(vmap) {med['plain']:.3f} s, ratio {med['mesh'] / med['plain']:.2f}")


def main(parts: tuple[str, ...] = ("overhead", "devices")) -> None:
    if "overhead" in parts:
        overhead()
    if "devices" in parts:
        devices()


def devices() -> None:
    if not EXPERT.exists():
        sys.exit(f"{EXPERT} is missing: run `make expert TASK=basic` first")
    with tempfile.TemporaryDirectory() as tmp:
        rows = {d: one(d, Path(tmp)) for d in (1, 2)}
    print("| devices | env steps/s | updates/s (seed-updates) | epoch | update | refresh |")
    print("|---:|---:|---:|---:|---:|---:|")
    for d, r in rows.items():
        print(f"| {d} | {r['env_steps_per_s']:.2f} | {r['updates_per_s']:.2f} | "
              f"{r['epoch_time']:.1f} s | {r['update_time']:.1f} s | {r['refresh_time']:.1f} s |")
    print(f"2 devices / 1 device, updates/s: "
          f"{rows[2]['updates_per_s'] / rows[1]['updates_per_s']:.2f}")


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or ("overhead", "devices"))
