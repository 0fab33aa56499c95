"""Scale-out: the seed mesh's cost on one device, 1 vs 2 devices, and k environments per seed.

    python -m experiments.bench scale              # all three
    python -m experiments.bench_scale overhead     # one of them: overhead, devices, envs

Overhead: the trainer's update (`sgrl.compiled.Learner`, `jit(shard_map(vmap(update)))`
on a 1-device mesh) against a plain `jit(vmap(update))`, 2 seeds of `ours`, batch 64,
a 10,000-pair memory, timed alternately (`bench_learner.interleaved`, medians of 6).

Each configuration is a real training run (`cpu` preset on basic, `ours`, 2 seeds,
3 epochs of 60 steps, 2 evaluation episodes) in its own process with
`XLA_FLAGS=--xla_force_host_platform_device_count=2`; the numbers are the last
epoch's `env_steps_per_s` and `updates_per_s` (all seeds together) from its
metrics.jsonl, so compilation is not counted. On one machine the two devices share
its cores: this measures what the mesh costs or gains where devices are not extra
hardware; on several GPUs or hosts each device brings its own.

Environments per seed (`envs`): the same kind of run with `--envs-per-seed` 1, 2 and 4
(120-step epochs), in two regimes: `train`, the cpu preset (one update per 2 steps),
and `actor`, no updates at all (`--update-every` larger than the run), which is what
a learner much faster than this CPU's would leave: the engines and `act`. "Steps/s"
leaves out the evaluation (it plays one environment per seed whatever k is); "actor
loop" also leaves out the updates and the once-per-epoch memory refresh: engines,
`act`, replay writes and the host's bookkeeping.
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


def one(name: str, workdir: Path, *extra: str, steps: int = 60) -> dict:
    """A 2-seed cpu-preset run of `ours` on basic with `extra` flags; its last epoch's rates."""
    run = workdir / name
    args = [sys.executable, "-m", "experiments.exp", "cpu", "--task", "basic", "--seeds", "2",
            "--epochs", "3", "--steps-per-epoch", str(steps), "--eval-episodes", "2",
            "--no-plot", "--expert", str(EXPERT), "--run-dir", str(run), *extra]
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    last = [m for m in read_metrics(run / "metrics.jsonl") if m["epoch"] == 2][0]
    rates = {k: last[k] for k in ("env_steps_per_s", "updates_per_s", "epoch_time",
                                  "update_time", "refresh_time", "env_time", "act_time",
                                  "eval_time")}
    rates["train_steps_per_s"] = steps * 2 / (rates["epoch_time"] - rates["eval_time"])
    rates["actor_steps_per_s"] = steps * 2 / (rates["epoch_time"] - rates["eval_time"]
                                              - rates["refresh_time"] - rates["update_time"])
    return rates


def overhead(S: int = 2) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from experiments.bench_learner import interleaved, make_batch, make_memory
    from sgrl import kernels, parallel, subgoals
    from sgrl import learner as L
    from sgrl.compiled import Learner, finite_or_unchanged

    cfg = L.LearnerConfig(head="factorized", num_actions=4, backend=kernels.backend())
    rng = np.random.default_rng(0)
    memory = subgoals.broadcast_seeds(make_memory(rng, cfg), S)
    axes = subgoals.seed_axes(memory)
    mesh = parallel.SeedMesh(S, 1)
    memories = {"mesh": mesh.put(memory, axes), "plain": memory}
    fns = {"mesh": Learner(cfg, memories["mesh"], mesh).update,
           "plain": jax.jit(jax.vmap(finite_or_unchanged(L.make_update(cfg)),
                                     in_axes=(0, 0, axes)),
                            donate_argnums=0, compiler_options=L.compiler_options("update"))}
    init = jax.vmap(lambda k: L.init(k, cfg))(jax.vmap(jax.random.key)(jnp.arange(S)))
    states = {"mesh": mesh.put(init), "plain": jax.tree.map(jnp.copy, init)}
    batch = make_batch(rng, (S,))

    def step(name):
        def run():
            states[name], _, finite = fns[name](states[name], batch, memories[name])
            return finite
        return run

    med = interleaved({name: step(name) for name in fns}, reps=6)
    print(f"update of {S} seeds, batch 64: seed mesh (1 device) {med['mesh']:.3f} s, plain "
          f"jit(vmap) {med['plain']:.3f} s, ratio {med['mesh'] / med['plain']:.2f}")


PARTS = ("overhead", "devices", "envs")


def main(parts: tuple[str, ...] = PARTS) -> None:
    bad = [p for p in parts if p not in PARTS]
    if bad:
        sys.exit(f"unknown part(s) {bad}; choose from {', '.join(PARTS)}")
    if "overhead" in parts:
        overhead()
    if set(parts) & {"devices", "envs"} and not EXPERT.exists():
        sys.exit(f"{EXPERT} is missing: run `make expert TASK=basic` first")
    if "devices" in parts:
        devices()
    if "envs" in parts:
        envs()


def envs(ks: tuple[int, ...] = (1, 2, 4), regimes: tuple[str, ...] = ("train", "actor")) -> None:
    flags = {"train": (), "actor": ("--update-every", "1000000")}
    with tempfile.TemporaryDirectory() as tmp:
        rows = {(regime, k): one(f"{regime}-k{k}", Path(tmp), "--envs-per-seed", str(k),
                                 *flags[regime], steps=120)
                for regime in regimes for k in ks}
    print("| regime | envs per seed | env steps/s (no eval) | actor loop steps/s | "
          "seed-updates/s | engines | act | update |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for (regime, k), r in rows.items():
        print(f"| {regime} | {k} | {r['train_steps_per_s']:.2f} | {r['actor_steps_per_s']:.1f} "
              f"| {r['updates_per_s']:.2f} | {r['env_time']:.2f} s | {r['act_time']:.2f} s | "
              f"{r['update_time']:.1f} s |")
    for regime in regimes:
        key = "train_steps_per_s" if regime == "train" else "actor_steps_per_s"
        base = rows[(regime, ks[0])][key]
        print(f"{regime}: {key} relative to k={ks[0]}: " + ", ".join(
            f"k={k} {rows[(regime, k)][key] / base:.2f}" for k in ks))


def devices() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rows = {d: one(f"devices-{d}", Path(tmp), "--devices", str(d)) for d in (1, 2)}
    print("| devices | env steps/s | updates/s (seed-updates) | epoch | update | refresh |")
    print("|---:|---:|---:|---:|---:|---:|")
    for d, r in rows.items():
        print(f"| {d} | {r['env_steps_per_s']:.2f} | {r['updates_per_s']:.2f} | "
              f"{r['epoch_time']:.1f} s | {r['update_time']:.1f} s | {r['refresh_time']:.1f} s |")
    print(f"2 devices / 1 device, updates/s: "
          f"{rows[2]['updates_per_s'] / rows[1]['updates_per_s']:.2f}")


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or PARTS)
