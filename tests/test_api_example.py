"""Runs docs/api_example.py, the exact code the README shows."""

import pathlib
import runpy

import numpy as np

EXAMPLE = pathlib.Path(__file__).parent.parent / "docs" / "api_example.py"


def test_api_example_runs(capsys):
    namespace = runpy.run_path(str(EXAMPLE), run_name="__main__")
    out = capsys.readouterr().out
    assert "chosen pairs" in out
    assert namespace["memory"].cache.shape == (2, 101, 64)
    assert np.asarray(namespace["state"].step).tolist() == [1, 1]
    assert np.all(np.asarray(namespace["metrics"]["td_loss"]) > 0)


def test_train_takes_the_callers_environments_and_progress_fn(tmp_path):
    """`train(cfg, env_fn=..., progress_fn=...)`: the run steps the environments the caller
    builds (here ViZDoom's basic, wrapped to count steps) for training and evaluation
    alike, and the caller's progress_fn replaces the default report (no TensorBoard
    events, no plot, no printed epoch line; metrics.jsonl is the run's own record)."""
    import dataclasses

    import gymnasium as gym

    from sgrl import envs
    from sgrl.config import preset
    from sgrl.train import train

    made, steps = [], []

    class Counting(gym.Wrapper):
        def step(self, action):
            steps.append(int(action))
            return super().step(action)

    def env_fn():
        made.append(1)
        return Counting(envs.make("basic", timeout=60))

    cfg = dataclasses.replace(preset("smoke"), agent="dqn", epochs=1, steps_per_epoch=12,
                              run_dir=str(tmp_path / "run"))
    seen = []
    _, lines = train(cfg, env_fn=env_fn,
                     progress_fn=lambda epoch, epoch_lines: seen.append((epoch, epoch_lines)))
    assert len(made) == 2  # one training and one evaluation environment for the seed
    assert len(steps) >= 12 + 1 and [m["epoch"] for m in lines] == [0]
    assert seen == [(0, lines)]
    run = tmp_path / "run"
    assert (run / "metrics.jsonl").exists()
    assert not (run / "tb").exists() and not (run / "curves.png").exists()
