"""Scale-out throughput: the same 2-seed run on 1 and on 2 CPU devices (the seed mesh).

    python -m experiments.bench scale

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


def main() -> None:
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
    main()
