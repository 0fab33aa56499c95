"""Orbax checkpoints of a whole run: the [S]-stacked train state, the replay, the host state.

One checkpoint step = one finished epoch (step e means epochs 0..e-1 are done).
Each step holds three items written together, so a step on disk is always a
consistent cut of the run:
  - `state`:  the learner's TrainState pytree (all seeds, typed PRNG keys included);
  - `replay`: the replay buffer's arrays (`Replay.state_dict`);
  - `host`:   JSON — RNG states, the episode in progress of each environment (its seed
              and the actions taken so far, replayed on resume), counters.
Saving is synchronous: the replay is mutated in place right after, so an async save
could write a torn copy. Orbax writes to a temporary directory and renames it when
complete, so a kill during a save leaves the previous step as the latest.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """No checkpoint of this run could be restored."""


class Checkpointer:
    """Saves and restores a run's checkpoints under `<run_dir>/checkpoints`."""

    def __init__(self, run_dir: str | os.PathLike, keep: int):
        self.directory = Path(run_dir).absolute() / "checkpoints"
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False,
            cleanup_tmp_directories=True)  # a save cut short leaves a temporary directory
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Any, replay: dict[str, Any], host: dict[str, Any]) -> None:
        """Writes step `step` and waits until it is complete on disk."""
        args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                                  replay=ocp.args.StandardSave(replay),
                                  host=ocp.args.JsonSave(host))
        try:
            self.manager.save(step, args=args, force=True)
            self.manager.wait_until_finished()
        except Exception as e:  # a full disk, a vanished directory: orbax wraps them variously
            steps = [s for s in self.steps() if s != step]
            previous = f"step {steps[-1]}" if steps else "none"
            raise CheckpointError(
                f"writing checkpoint step {step} under {self.directory} failed "
                f"({type(e).__name__}: {e}). The previous checkpoint ({previous}) is intact. "
                "Free disk space and run the same command to resume from it.") from e

    def restore(self, abstract_state: Any, abstract_replay: dict[str, Any] | None
                ) -> tuple[int, Any, dict[str, Any], dict[str, Any], list[str]] | None:
        """Restores the newest readable step, falling back to older ones.

        Args:
          abstract_state: the TrainState's shapes (`jax.eval_shape` of the init).
          abstract_replay: the replay's arrays (NumPy, the shapes this run expects), or
            None to skip the replay (evaluation needs only the state); then replay is None.

        Returns:
          None when the run has no checkpoint; else (step, state, replay, host, warnings),
          where warnings name the steps that could not be read.

        Raises:
          CheckpointError: checkpoints exist but none could be restored.
        """
        warnings = []
        for step in reversed(self.steps()):
            items = dict(state=ocp.args.StandardRestore(abstract_state),
                         host=ocp.args.JsonRestore())
            if abstract_replay is not None:
                items["replay"] = ocp.args.StandardRestore(abstract_replay)
            try:
                out = self.manager.restore(step, args=ocp.args.Composite(**items))
            except Exception as e:  # orbax raises many types for a damaged step
                kept = self._set_aside(step)
                warnings.append(f"checkpoint step {step} is unreadable ({type(e).__name__}: "
                                f"{str(e)[:200]}); moved to {kept}, falling back to the one "
                                "before")
                log.warning(warnings[-1])
                continue
            replay = out["replay"] if abstract_replay is not None else None
            return step, out["state"], replay, out["host"], warnings
        if warnings:
            raise CheckpointError(
                f"no checkpoint under {self.directory} could be restored: " + "; ".join(warnings)
                + ". Delete the run directory to start over, or pass another --run-dir.")
        return None

    def _set_aside(self, step: int) -> Path:
        """Moves an unreadable step out of the manager's way (kept for inspection)."""
        aside = self.directory.parent / "checkpoints_unreadable"
        aside.mkdir(exist_ok=True)
        target = aside / f"{step}"
        n = 0
        while target.exists():
            n += 1
            target = aside / f"{step}.{n}"
        os.replace(self.directory / str(step), target)
        self.manager.reload()
        return target

    def close(self) -> None:
        self.manager.close()
