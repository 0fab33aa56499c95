"""One epoch's accumulators, which the actor and the learner add to and the epoch's
metrics lines read: `EpochStats` (returns, guidance, actions, update metrics) and
`Timers` (where the epoch's wall time goes). Plain data and NumPy: the modules that
fill them are above this one, so a step's calls go down the layers only
(docs/interfaces.md, "Who imports whom").
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any

import numpy as np

# Where an epoch's wall time goes; `host_time` in metrics.jsonl is the rest (replay
# sampling and writes, guidance bookkeeping, logging, Python).
TIMERS = ("env_time", "act_time", "update_time", "refresh_time", "eval_time")


class Timers:
    """The epoch's wall time per `TIMERS` name, in seconds (reported, never read)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.seconds = dict.fromkeys(TIMERS, 0.0)

    @contextlib.contextmanager
    def timed(self, name: str):
        """Adds the wall time of the block to `seconds[name]`."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0


@dataclasses.dataclass
class EpochStats:
    """One epoch's accumulators for this process's S seeds, what its metrics lines
    average; they save and restore themselves (a checkpoint can fall mid-epoch).

    Attributes:
      update_metrics: each update's metrics ([S] arrays), in order.
      train_returns: per seed, the returns of the training episodes that ended.
      guidance_sum, guidance_count: the guidance rewards stored (sum per seed, count).
      action_counts: i64[S, A], the training actions taken.
      refresh_changed: per seed, the fraction of chosen pairs that the epoch's first
        memory refresh changed (None until it ran).
    """

    num_seeds: int
    num_actions: int
    update_metrics: list[dict[str, Any]] = dataclasses.field(init=False)
    train_returns: list[list[float]] = dataclasses.field(init=False)
    guidance_sum: np.ndarray = dataclasses.field(init=False)
    guidance_count: int = dataclasses.field(init=False)
    action_counts: np.ndarray = dataclasses.field(init=False)
    refresh_changed: list[float] | None = dataclasses.field(init=False)

    def __post_init__(self):
        S = self.num_seeds
        self.update_metrics, self.train_returns = [], [[] for _ in range(S)]
        self.guidance_sum, self.guidance_count = np.zeros(S), 0
        self.action_counts = np.zeros((S, self.num_actions), np.int64)
        self.refresh_changed = None

    def state_dict(self) -> dict[str, Any]:
        """JSON-able; the keys of a checkpoint's host record."""
        return {"update_metrics": [{k: np.asarray(v).tolist() for k, v in m.items()}
                                   for m in self.update_metrics],
                "train_returns": self.train_returns,
                "guidance_sum": self.guidance_sum.tolist(), "guidance_count": self.guidance_count,
                "action_counts": self.action_counts.tolist(),
                "refresh_changed": self.refresh_changed}

    def load_state_dict(self, host: dict[str, Any]) -> None:
        self.update_metrics = [{k: np.asarray(v, np.float32) for k, v in m.items()}
                               for m in host["update_metrics"]]
        self.train_returns = host["train_returns"]
        self.guidance_sum = np.asarray(host["guidance_sum"])
        self.guidance_count = host["guidance_count"]
        if "action_counts" in host:  # (absent from checkpoints older than the diagnostics)
            self.action_counts = np.asarray(host["action_counts"], np.int64)
            self.refresh_changed = host["refresh_changed"]
