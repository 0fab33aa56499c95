"""make paper + make report on two tiny smoke runs: outputs exist and match their sources."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from experiments import paper, report
from sgrl.logs import read_metrics


# ------------------------------------------------------------------ statistics (fast)
def test_iqm_hand_computed_and_scipy():
    assert report.iqm(np.arange(1, 9)) == 4.5  # cut 2 from each end: mean(3, 4, 5, 6)
    assert report.iqm([5.0, 1.0, 3.0]) == 3.0  # n=3 cuts nothing: the plain mean
    x = np.random.default_rng(0).normal(size=(7, 5))
    assert np.isclose(report.iqm(x), scipy.stats.trim_mean(x.ravel(), 0.25))


def test_stratified_bootstrap_resamples_within_tasks():
    # Every stratified resample holds exactly two 0s and six 1s: the IQM never moves.
    # (An unstratified bootstrap of the pooled 8 values would.)
    point, lo, hi = report.stratified_bootstrap([np.zeros(2), np.ones(6)], reps=200)
    assert point == lo == hi == 1.0
    point, lo, hi = report.stratified_bootstrap([np.arange(10.0)], stat=np.mean, reps=500)
    assert lo < point == 4.5 < hi
    assert report.stratified_bootstrap([np.arange(10.0)], reps=50, seed=1) == \
        report.stratified_bootstrap([np.arange(10.0)], reps=50, seed=1)


def test_normalize_anchors():
    lo, hi = report.ANCHORS["basic"]
    np.testing.assert_allclose(report.normalize("basic", [lo, hi]), [0.0, 1.0])


# ------------------------------------------------------------------ end to end (slow)
@pytest.fixture(scope="module")
def paper_runs(expert_file, tmp_path_factory):
    """`make paper` (smoke, basic, ours, 1 seed, 2 epochs) into a temporary root: ours has
    every file of Table 1 and Table 2 (the study's real unit covers another agent)."""
    root = tmp_path_factory.mktemp("paper")
    rc = paper.main(["--tasks", "basic", "--seeds", "1", "--preset", "smoke",
                     "--agents", "ours", "--root", str(root),
                     "--expert-dir", str(Path(expert_file).parent), "--eval-episodes", "3",
                     "--selfteach-steps", "10", "--no-plot"])
    assert rc == 0
    return root / "smoke"


@pytest.mark.slow
def test_report_matches_its_sources(paper_runs, tmp_path, monkeypatch, capsys):
    from sgrl import evaluation

    out = tmp_path / "results"
    tables = report.report(report.Args(runs=str(paper_runs), out=str(out), episodes=3))
    for name in ("curves_basic.png", "table1.md", "table2.md", "aggregate.md"):
        assert (out / name).stat().st_size > 0, name
    t1, t2 = tables["table1"], tables["table2"]
    for agent in ("ours",):
        run = paper_runs / "basic" / agent
        best = json.loads((run / "eval_best.json").read_text())
        assert best["episodes"] == 3 and np.shape(best["returns"]) == (1, 3)
        cell = t1["best"][agent]["basic"]
        np.testing.assert_allclose(cell["per_seed"], np.mean(best["returns"], axis=1))
        assert cell["source"] == str(run / "eval_best.json")
        assert f"{cell['mean']:.2f} ± {cell['stderr']:.2f} (n=1)" in (out / "table1.md").read_text()
        lines = read_metrics(run / "metrics.jsonl")
        assert [m["epoch"] for m in lines] == [0, 1]
        np.testing.assert_allclose(t1["auc"][agent]["basic"]["per_seed"],
                                   [np.mean([m["eval_return_mean"] for m in lines])])
        curve = json.loads((out / "curves_basic.json").read_text())["curves"][agent]
        assert curve["env_steps"] == [m["env_steps"] for m in lines]
        assert curve["mean"] == [m["eval_return_mean"] for m in lines]
    run = paper_runs / "basic" / "ours"
    drop = json.loads((run / "dropout.json").read_text())
    st = json.loads((run / "selfteach.json").read_text())
    assert np.mean(drop["keeps"]["0.1"]["returns"]) == t2["rows"]["ours, 10% of memory"][
        "basic"]["mean"]
    assert drop["keeps"]["1.0"]["returns"] == json.loads(
        (run / "eval_best.json").read_text())["returns"]  # the 100% row is Table 1's
    assert st["mean"] == t2["rows"]["self-taught μ (no memory)"]["basic"]["mean"]
    assert st["selfteach"]["steps"] == 10 and 0 <= min(st["agreement"]) <= 1
    agg = tables["aggregate"]["best"]["ours"]
    assert np.isclose(agg["iqm"], report.normalize("basic", t1["best"]["ours"]["basic"][
        "per_seed"])[0])

    # A rerun reads the caches: no episode is played again, and paper skips the runs.
    def refuse(*a, **k):
        raise AssertionError("re-evaluated a cached result")

    monkeypatch.setattr(evaluation, "evaluate_trained", refuse)
    again = report.report(report.Args(runs=str(paper_runs), out=str(out), episodes=3))
    assert again["table1"] == t1
    capsys.readouterr()
    assert paper.main(["--tasks", "basic", "--preset", "smoke", "--agents", "ours",
                       "--root", str(paper_runs.parent), "--eval-episodes", "3",
                       "--selfteach-steps", "10"]) == 0
    assert "finished (2 epochs)" in capsys.readouterr().out


def test_paper_refuses_bad_settings_before_any_work(tmp_path, capsys):
    """A bad --envs-per-seed is refused before the expert data is collected."""
    argv = ["--tasks", "basic", "--preset", "smoke", "--expert-dir", str(tmp_path / "experts"),
            "--root", str(tmp_path / "runs")]
    assert paper.main([*argv, "--envs-per-seed", "0"]) == 2
    assert "--envs-per-seed must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "experts").exists() and not (tmp_path / "runs").exists()
    cfg = paper.run_config(paper.Args(envs_per_seed=2, preset="smoke"), "basic", "ours",
                           tmp_path / "x.npz")
    assert cfg.envs_per_seed == 2


def test_paper_refuses_unknown_names(capsys):
    assert paper.main(["--tasks", "doom2"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert paper.main(["--agents", "ours,a3c"]) == 2
    assert "unknown agent" in capsys.readouterr().err


def test_compare_learning_speed_over_common_epochs(tmp_path):
    """experiments.compare on hand-written metrics: A learns by epoch 2, B never; B has
    one epoch more than A, which is left out (only common epochs count)."""
    from experiments import compare

    curves = {"ours": {0: [-300, -100, 50, 70], 1: [-320, -50, 60, 80]},
              "dqn": {0: [-300, -300, -290, -280, -100], 1: [-310, -300, -300, -290, -90]}}
    for agent, seeds in curves.items():
        run = tmp_path / "basic" / agent
        run.mkdir(parents=True)
        with (run / "metrics.jsonl").open("w") as f:
            for seed, values in seeds.items():
                for epoch, v in enumerate(values):
                    f.write(json.dumps({"seed": seed, "epoch": epoch,
                                        "eval_return_mean": v}) + "\n")
    args = compare.Args(runs=str(tmp_path), task="basic", out=str(tmp_path / "out"))
    r = compare.compare(args)
    assert r["epochs"] == 4
    assert r["per_seed"]["ours"]["auc"] == [np.mean([-300, -100, 50, 70]),
                                           np.mean([-320, -50, 60, 80])]
    assert r["per_seed"]["ours"]["epochs_to_threshold"] == [2, 1]  # threshold ≈ −58.2
    assert r["per_seed"]["dqn"]["epochs_to_threshold"] == [None, None]
    lo, hi = r["auc"]["bootstrap_ci95"]
    assert lo <= r["auc"]["diff"] <= hi and lo > 0  # the bootstrap over 2 seeds excludes 0...
    assert r["auc"]["n_a"] == r["auc"]["n_b"] == 2
    assert r["auc"]["perm_p"] == pytest.approx(1 / 3)  # ...2 against 2 cannot go below 1/3
    w_lo, w_hi = r["auc"]["welch_ci95"]
    assert w_lo <= r["auc"]["diff"] <= w_hi and not r["auc"]["significant"]
    assert compare.main(["--runs", str(tmp_path), "--task", "basic", "--out",
                         str(tmp_path / "out")]) == 0
    assert "never, never" in (tmp_path / "out" / "compare_basic.md").read_text()
