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


def test_train_takes_the_callers_environments(tmp_path):
    """`train(cfg, env_fn=...)`: the run steps the environments the caller builds (here
    ViZDoom's basic, wrapped to count steps) for training and evaluation alike."""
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
                              plot=False, run_dir=str(tmp_path / "run"))
    _, lines = train(cfg, env_fn=env_fn)
    assert len(made) == 2  # one training and one evaluation environment for the seed
    assert len(steps) >= 12 + 1 and [m["epoch"] for m in lines] == [0]
