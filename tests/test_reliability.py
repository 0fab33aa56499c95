"""Numerical faults and damaged checkpoints: caught, named, and nothing lost."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from sgrl.config import preset
from sgrl.logs import deterministic_fields
from sgrl.runs import RunError
from sgrl.train import train

pytestmark = pytest.mark.slow


def _poison_rewards_at(monkeypatch, update_number: int) -> None:
    """Makes the batch of the given update carry a NaN reward (seed 1 only)."""
    from sgrl.replay import Replay

    calls = {"n": 0}
    sample = Replay.sample

    def poisoned(self, batch_size, rngs=None):
        batch = sample(self, batch_size, rngs)
        if rngs is not None:  # a diagnostic draw, not an update's batch
            return batch
        calls["n"] += 1
        if calls["n"] == update_number:
            batch.rewards[1, 0, 0] = np.nan
        return batch

    monkeypatch.setattr(Replay, "sample", poisoned)


@pytest.mark.parametrize("policy", ["stop", "skip"])
def test_a_nan_is_caught_at_the_update_it_appears(policy, monkeypatch, tmp_path, expert_file):
    _poison_rewards_at(monkeypatch, 5)
    cfg = dataclasses.replace(preset("smoke"), seeds=2, epochs=1, expert=str(expert_file),
                              run_dir=str(tmp_path / "r"), nan_policy=policy, plot=False)
    if policy == "stop":
        with pytest.raises(RunError, match=r"non-finite loss or parameters at update 5 "
                           r"\(environment step \d+\) of seed\(s\) \[1\].*last good checkpoint "
                           r"is none yet"):
            train(cfg)
        return
    params, lines = train(cfg)
    assert [m["nan_skipped"] > 0 for m in lines] == [False, True]
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(params))


def test_a_truncated_latest_checkpoint_falls_back_to_the_one_before(tmp_path, expert_file,
                                                                      capsys):
    cfg = dataclasses.replace(preset("smoke"), expert=str(expert_file),
                              run_dir=str(tmp_path / "r"), plot=False)
    _, full = train(dataclasses.replace(cfg, epochs=3))
    # Damage the newest step on disk the way a crash mid-write or a bad disk would.
    ckpts = tmp_path / "r" / "checkpoints"
    newest = max(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    for f in (ckpts / str(newest) / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    # Asking for one more epoch resumes from the newest readable step.
    _, lines = train(dataclasses.replace(cfg, epochs=4))
    err = capsys.readouterr().err
    assert f"checkpoint step {newest} is unreadable" in err
    assert [m["epoch"] for m in lines] == [0, 1, 2, 3]
    det = lambda ms: [deterministic_fields(m) for m in ms]  # noqa: E731
    assert det(lines[:3]) == det(full)


def test_a_full_disk_during_a_checkpoint_stops_the_run_and_keeps_the_previous_one(
        monkeypatch, tmp_path, expert_file):
    import errno

    import orbax.checkpoint as ocp

    from sgrl.checkpoint import CheckpointError

    cfg = dataclasses.replace(preset("smoke"), expert=str(expert_file),
                              run_dir=str(tmp_path / "r"), plot=False)
    save = ocp.CheckpointManager.save
    calls = {"n": 0}

    def full_disk(self, step, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(self, step, *args, **kwargs)

    monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
    with pytest.raises(CheckpointError, match=r"step 48 .*No space left on device.*previous "
                       r"checkpoint \(step 24\) is intact"):
        train(cfg)
    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    _, lines = train(cfg)  # the same command resumes from step 24
    assert [m["epoch"] for m in lines] == [0, 1]
