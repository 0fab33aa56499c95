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
