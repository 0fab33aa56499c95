"""The final test's pre-registered analysis (experiments/final.py), on synthetic data."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from experiments import final, stats, study_grid
from sgrl.tasks import TASK_NAMES

FREEZE = {"method": "m", "secondary": ("dqn-ln",), "alpha": 0.05,
          "predicted": dict.fromkeys(TASK_NAMES, "faster")}


def _units(effect: dict[str, float], n: int = 10, seed: int = 0) -> list[dict]:
    """dqn and the method on every task, AUCs ~ N(0, 1) and N(effect, 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for task in TASK_NAMES:
        for arm, shift in (("dqn", 0.0), ("m", effect.get(task, 0.0))):
            for s in final.SEEDS[:n]:
                auc = float(rng.normal(shift, 1.0))
                out.append(dict(task=task, arm=arm, seed=s, commit="abc", curve=[auc] * 3,
                                auc=auc, final=auc, wall_s=1.0, best=auc + 100.0))
    return out


def test_holm_over_the_five_tasks_decides_each_verdict():
    tests = {t: {"p": p, "diff": d} for t, p, d in zip(
        TASK_NAMES, [0.001, 0.02, 0.011, 0.3, 0.004], [1, 1, -1, 1, 1], strict=True)}
    out = final.decide(tests)
    # sorted p: 0.001 ×5, 0.004 ×4, 0.011 ×3, 0.02 ×2, 0.3 ×1 (running maximum).
    assert out["holm_p"] == pytest.approx(dict(zip(
        TASK_NAMES, [0.005, 0.04, 0.033, 0.3, 0.016], strict=True)))
    assert out["verdict"] == dict(zip(TASK_NAMES, ["faster", "faster", "slower",
                                                  "not told apart", "faster"], strict=True))
    assert out["complete"] and not out["goal"]
    # Unadjusted, 0.02 and 0.011 would pass either way; 0.04 after Holm is still < 0.05.
    pending = final.decide({**tests, TASK_NAMES[0]: None})
    assert not pending["complete"] and set(pending["verdict"].values()) == {"pending"}


def test_a_clear_speed_up_on_every_task_reaches_the_goal():
    report = final.analyse(_units(dict.fromkeys(TASK_NAMES, 3.0)), FREEZE)
    assert report["complete"] and report["goal"]
    assert set(report["verdict"].values()) == {"faster"}
    t = report["tests"][TASK_NAMES[0]]
    assert t["perm"] == "exact" and t["p"] == max(t["welch_p"], t["perm_p"])
    # The exact permutation p of 10 against 10 cannot go below 2 / C(20, 10).
    assert t["perm_p"] >= 2 / 184_756


def test_no_difference_reaches_no_verdict_and_a_missing_seed_is_pending():
    report = final.analyse(_units({}), FREEZE)
    assert report["complete"] and not report["goal"]
    assert all(v != "faster" for v in report["verdict"].values())
    short = [u for u in _units(dict.fromkeys(TASK_NAMES, 3.0))
             if not (u["task"] == "health" and u["arm"] == "m" and u["seed"] == 109)]
    report = final.analyse(short, FREEZE)
    assert report["tests"]["health"] is None and not report["complete"]
    assert report["verdict"]["health"] == "pending" and not report["goal"]


def test_the_adjusted_p_is_holms_over_the_five_tasks_larger_p():
    report = final.analyse(_units(dict.fromkeys(TASK_NAMES, 1.0), seed=3), FREEZE)
    ps = [report["tests"][t]["p"] for t in TASK_NAMES]
    assert ps == [max(report["tests"][t]["welch_p"], report["tests"][t]["perm_p"])
                  for t in TASK_NAMES]
    assert [report["holm_p"][t] for t in TASK_NAMES] == pytest.approx(stats.holm(ps))


def _git(repo: Path, *args) -> str:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True,
                          text=True).stdout.strip()


def test_units_count_only_on_descendants_of_the_frozen_commit_with_the_frozen_config(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty",
         "-m", "before")
    before = _git(repo, "rev-parse", "--short", "HEAD")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty",
         "-m", "freeze")
    frozen = _git(repo, "rev-parse", "--short", "HEAD")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty",
         "-m", "after")
    after = _git(repo, "rev-parse", "--short", "HEAD")
    results = tmp_path / "study"
    cfg = {"agent": "m", "lr": 1e-3, "run_dir": "anywhere"}

    def unit(task, arm, seed, commit, config):
        d = results / task / arm / f"seed{seed}"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps(config))
        (d / "metrics.jsonl").write_text("".join(
            json.dumps({"epoch": e, "eval_return_mean": float(e + seed)}) + "\n"
            for e in range(3)))
        (d / "unit.json").write_text(json.dumps({"commit": commit, "wall_s_this_call": 9.0}))

    unit("basic", "m", 100, frozen, cfg)
    unit("basic", "m", 101, after, dict(cfg, run_dir="elsewhere"))  # where it ran: ignored
    unit("basic", "m", 102, before, cfg)
    unit("basic", "m", 103, after + "+dirty", cfg)
    unit("basic", "m", 104, after, dict(cfg, lr=5e-4))
    unit("basic", "other-arm", 100, after, cfg)  # not an arm of the freeze: not read
    counted, excluded = final.load_final_units(results, FREEZE, frozen,
                                               lambda task, arm, seed: cfg, repo=repo)
    assert [u["seed"] for u in counted] == [100, 101]
    why = {u["seed"]: u["why"] for u in excluded}
    assert set(why) == {102, 103, 104}
    assert "does not descend" in why[102] and "does not descend" in why[103]
    assert why[104] == "config differs in lr"
    assert counted[0]["auc"] == pytest.approx(101.0) and counted[0]["curve"] == [100, 101, 102]


def test_final_json_has_the_issues_shape_and_rebuilds_the_markdown(tmp_path, monkeypatch):
    units = _units(dict.fromkeys(TASK_NAMES, 3.0))
    monkeypatch.setattr(final, "load_final_units", lambda *a, **k: (units, []))
    (tmp_path / "frozen_commit").write_text("f00d\n")
    args = final.Args(results=str(tmp_path), out=str(tmp_path / "out"),
                      frozen_commit_file=str(tmp_path / "frozen_commit"))
    final.write(args, FREEZE)
    report = json.loads((tmp_path / "out" / "final.json").read_text())
    assert report["frozen_commit"] == "f00d" and report["method"] == "m"
    cell = report["cells"][0]
    assert set(cell) >= {"task", "arm", "seeds", "auc", "commits"}
    assert len(report["cells"]) == 2 * len(TASK_NAMES) and cell["seeds"] == list(final.SEEDS)
    md = (tmp_path / "out" / "final.md").read_text()
    assert "**reached**" in md and md.count("**faster**") == len(TASK_NAMES)
    assert all((tmp_path / "out" / f"final_{t}.png").exists() for t in TASK_NAMES)
    # Table 1 from the final units' best models, the paper's rows beside.
    table1 = report["tables"]["table1"]
    assert set(table1) == {"dqn", "m"} and table1["m"]["basic"]["n"] == 10
    best = np.mean([u["best"] for u in units if u["arm"] == "m" and u["task"] == "basic"])
    assert table1["m"]["basic"]["mean"] == pytest.approx(best)
    assert "### Table 1: best-model score" in md and "| paper: dqn | 82.5 |" in md


def test_before_the_freeze_the_report_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(study_grid, "FREEZE", None)
    args = final.Args(results=str(tmp_path), out=str(tmp_path / "out"),
                      frozen_commit_file=str(tmp_path / "none"))
    final.write(args)
    assert "not frozen yet" in (tmp_path / "out" / "final.md").read_text()
    assert json.loads((tmp_path / "out" / "final.json").read_text())["freeze"] is None


def test_the_final_stage_runs_only_after_the_freeze_and_only_its_arms(monkeypatch, capsys):
    from experiments import study

    monkeypatch.setattr(study_grid, "FREEZE", None)
    assert study.main(["run", "--stage", "final", "--arms", "dqn", "--tasks", "basic"]) == 2
    assert "only after the method's freeze" in capsys.readouterr().err
    assert study.main(["run", "--stage", "dev", "--seeds", "3,104", "--arms", "dqn"]) == 2
    monkeypatch.setattr(study_grid, "FREEZE", FREEZE)
    assert study.main(["run", "--stage", "final", "--arms", "ours", "--tasks", "basic"]) == 2
    assert "only the frozen arms" in capsys.readouterr().err


def test_the_final_stage_defaults_to_the_frozen_arms(monkeypatch):
    from experiments import study

    monkeypatch.setattr(study_grid, "FREEZE", {"method": "dqfd-idm", "secondary": ("dqn-ln",)})
    units, configs, _ = study._units(study.Args(stage="final", tasks="basic"))
    assert sorted({arm for _, arm, _ in units}) == ["dqfd-idm", "dqn", "dqn-ln"]
    assert sorted({seed for _, _, seed in units}) == list(final.SEEDS)
    assert all(configs[u].agent == u[1] for u in units)
