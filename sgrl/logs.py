"""Side effects of logging: metrics.jsonl, TensorBoard, curves.png, the progress bar.

`metrics.jsonl` is the source of truth (one line per seed per epoch); the plot,
TensorBoard and the report are views of it. Fields that depend on the wall clock
end in `_time` or `_per_s`, so that two runs can be compared with them left out
(`deterministic_fields`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

WALL_CLOCK_SUFFIXES = ("_time", "_per_s")


def deterministic_fields(line: dict[str, Any]) -> dict[str, Any]:
    """The part of a metrics line that is a function of the config and seed alone."""
    return {k: v for k, v in line.items() if not k.endswith(WALL_CLOCK_SUFFIXES)}


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All lines of a metrics.jsonl; a torn last line (a kill mid-write) is skipped."""
    lines = []
    path = Path(path)
    if not path.exists():
        return lines
    for raw in path.read_text().splitlines():
        try:
            lines.append(json.loads(raw))
        except json.JSONDecodeError:
            break
    return lines


class MetricsLog:
    """Appends metrics lines; on resume keeps only the epochs the checkpoint covers.

    With `write=False` (every process but the first of a multi-host run) the lines are
    kept in memory only: one process owns the file.
    """

    def __init__(self, run_dir: str | os.PathLike, resume_epoch: int, write: bool = True):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.writes = write
        kept = [m for m in read_metrics(self.path) if m["epoch"] < resume_epoch]
        if write:
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(json.dumps(m) + "\n" for m in kept))
            os.replace(tmp, self.path)
        self.lines = kept

    def write(self, lines: Iterable[dict[str, Any]]) -> None:
        lines = list(lines)
        if not self.writes:
            self.lines.extend(lines)
            return
        with self.path.open("a") as f:
            for line in lines:
                f.write(json.dumps(_plain(line)) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.lines.extend(lines)


class TensorBoard:
    """One event-file directory per seed under `<run_dir>/tb/seed_<i>`."""

    def __init__(self, run_dir: str | os.PathLike, num_seeds: int, first_seed: int):
        from tensorboardX import SummaryWriter

        self.writers = [SummaryWriter(str(Path(run_dir) / "tb" / f"seed_{first_seed + i}"))
                        for i in range(num_seeds)]

    def write(self, lines: Sequence[dict[str, Any]]) -> None:
        for writer, line in zip(self.writers, lines, strict=True):
            for name, value in line.items():
                if isinstance(value, (int, float)) and name not in ("seed", "epoch"):
                    writer.add_scalar(name, value, line["env_steps"])
            writer.flush()

    def close(self) -> None:
        for writer in self.writers:
            writer.close()


def _plain(line: dict[str, Any]) -> dict[str, Any]:
    """NumPy scalars and arrays as JSON values; non-finite floats as null."""
    out = {}
    for k, v in line.items():
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def learning_curves(lines: Sequence[dict[str, Any]]) -> dict[str, tuple[np.ndarray, ...]]:
    """Per agent: (env_steps, mean, standard error) of the evaluation return over seeds.

    Only epochs that every seed of the agent has finished are drawn.
    """
    by_agent: dict[str, dict[int, dict[int, tuple[int, float]]]] = {}
    for m in lines:
        by_agent.setdefault(m["agent"], {}).setdefault(m["epoch"], {})[m["seed"]] = (
            m["env_steps"], m["eval_return_mean"])
    curves = {}
    for agent, epochs in by_agent.items():
        seeds = set().union(*epochs.values())
        rows = [(e, v) for e, v in sorted(epochs.items()) if set(v) == seeds]
        if not rows:
            continue
        steps = np.array([next(iter(v.values()))[0] for _, v in rows], float)
        vals = np.array([[v[s][1] for s in sorted(seeds)] for _, v in rows], float)
        sem = vals.std(1, ddof=1) / np.sqrt(vals.shape[1]) if vals.shape[1] > 1 else 0 * steps
        curves[agent] = (steps, vals.mean(1), sem)
    return curves


def plot_curves(lines: Sequence[dict[str, Any]], path: str | os.PathLike, title: str) -> None:
    """Writes a PNG of evaluation return against environment steps, mean ± s.e. over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for agent, (steps, mean, sem) in sorted(learning_curves(lines).items()):
        ax.plot(steps, mean, label=agent)
        ax.fill_between(steps, mean - sem, mean + sem, alpha=0.25)
    ax.set_xlabel("environment steps (per seed)")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend()
    fig.tight_layout()
    tmp = Path(str(path) + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
