"""The study: its statistics against hand computations, its report from unit files, and
one real unit end to end (train, copy, skip on the second call)."""

import dataclasses
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from experiments import stats, study, study_report
from sgrl import allocator
from sgrl.tasks import get_task


def test_welch_interval_matches_the_welch_satterthwaite_formula():
    a, b = np.array([1.0, 2.0, 4.0, 7.0]), np.array([3.0, 5.0, 6.0, 9.0, 12.0])
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))

    half = sps.t.ppf(0.975, df) * math.sqrt(va + vb)
    lo, hi, p = stats.welch_interval(a, b)
    d = a.mean() - b.mean()
    assert lo == pytest.approx(d - half) and hi == pytest.approx(d + half)
    assert p == pytest.approx(2 * sps.t.sf(abs(d) / math.sqrt(va + vb), df))


def test_detectable_difference_is_found_with_the_stated_power():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.0, 1.0, 10), rng.normal(0.0, 2.0, 8)
    mdd = stats.detectable(a, b)

    va, vb = a.var(ddof=1) / 10, b.var(ddof=1) / 8
    df = (va + vb) ** 2 / (va**2 / 9 + vb**2 / 7)
    assert mdd == pytest.approx((sps.t.ppf(0.975, df) + sps.t.ppf(0.8, df)) * math.sqrt(va + vb))
    # Groups drawn with those spreads and that difference: Welch rejects about 80% of them.
    sa, sb = a.std(ddof=1), b.std(ddof=1)
    x, y = rng.normal(mdd, sa, (4000, 10)), rng.normal(0.0, sb, (4000, 8))
    rejected = np.mean(sps.ttest_ind(x, y, axis=1, equal_var=False).pvalue < 0.05)
    assert rejected == pytest.approx(0.8, abs=0.03)
    assert math.isnan(stats.detectable([1.0], b)) and stats.difference(a, b)["detectable80"] == mdd


def test_exact_permutation_of_three_against_three_cannot_go_below_a_tenth():
    p, kind = stats.permutation_p([10.0, 11.0, 12.0], [0.0, 1.0, 2.0])
    assert kind == "exact" and p == pytest.approx(0.1)  # 2 of the C(6,3) = 20 labellings
    d = stats.difference([10.0, 11.0, 12.0], [0.0, 1.0, 2.0])
    assert d["welch_p"] < 0.05 and not stats.significant(d)  # the permutation test says no


def test_ten_against_ten_is_exact_and_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 10), rng.normal(0.0, 1.0, 10)
    d = stats.difference(a, b)
    assert d["perm"] == "exact" and d["n_a"] == d["n_b"] == 10
    # Brute force over the C(20, 10) = 184,756 splits, counted with |difference| (equal
    # sizes: the two-sided rules agree).
    x = np.concatenate([a, b])
    mask = np.zeros((math.comb(20, 10), 20), bool)
    for r, idx in enumerate(itertools.combinations(range(20), 10)):
        mask[r, list(idx)] = True
    diffs = (np.where(mask, x, 0).sum(1) - np.where(~mask, x, 0).sum(1)) / 10
    assert d["perm_p"] == pytest.approx(np.mean(np.abs(diffs) >= abs(a.mean() - b.mean()) - 1e-12))
    lo, hi = d["bootstrap_ci95"]
    assert lo < d["diff"] < hi
    same = stats.difference(a, a + 0.0)
    assert same["perm_p"] == pytest.approx(1.0) and not stats.significant(same)


@pytest.mark.parametrize("na, nb", [(2, 3), (4, 7), (10, 5), (5, 5)])
def test_exact_permutation_is_scipys_enumeration(na, nb):
    rng = np.random.default_rng(na * 10 + nb)
    a, b = rng.normal(0.8, 1.0, na), rng.normal(0.0, 1.5, nb)
    ref = sps.permutation_test((a, b), lambda x, y, axis: x.mean(axis) - y.mean(axis),
                               permutation_type="independent", alternative="two-sided",
                               vectorized=True, n_resamples=np.inf).pvalue
    assert stats.exact_permutation_p(a, b) == pytest.approx(ref, rel=1e-12)


def test_monte_carlo_beyond_the_exact_limit_states_its_floor():
    a, b = np.arange(13.0) + 100.0, np.arange(12.0)  # C(25, 13) = 5.2M > EXACT_LIMIT
    p, kind = stats.permutation_p(a, b, reps=999)
    assert kind == "monte carlo" and math.comb(25, 13) > stats.EXACT_LIMIT
    assert p == pytest.approx(stats.monte_carlo_floor(999)) == pytest.approx(2 / 1000)


def test_holm_adjusts_step_down_in_the_input_order():
    adj = stats.holm([0.01, 0.04, 0.03, 0.005, math.nan])
    # sorted 0.005, 0.01, 0.03, 0.04 (m = 4): ×4, ×3, ×2, ×1, then running maximum.
    assert adj[:4] == pytest.approx([0.03, 0.06, 0.06, 0.02]) and math.isnan(adj[4])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # capped at 1
    assert stats.holm([0.001]) == pytest.approx([0.001])


def _write_unit(root: Path, task: str, arm: str, seed: int, curve, best=None,
                actions=None) -> None:
    """A finished unit's files; `actions(epoch)` gives that epoch's train_action_frac."""
    d = root / task / arm / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text("{}")
    with open(d / "metrics.jsonl", "w") as f:
        for e, r in enumerate(curve):
            f.write(json.dumps({"task": task, "agent": arm, "seed": seed, "epoch": e,
                                "eval_return_mean": float(r), "epoch_time": 1.0,
                                "g_spread": 0.5, "refresh_pairs_changed": None,
                                "train_action_frac": actions(e) if actions else None}) + "\n")
    (d / "unit.json").write_text(json.dumps({"task": task, "arm": arm, "seed": seed,
                                             "commit": "abc1234"}))
    if best is not None:  # the best model's test episodes (Table 1), as evaluate_one writes
        (d / "eval_best.json").write_text(json.dumps({"per_seed_mean": [best]}))


def test_the_final_stages_units_are_left_to_the_final_report(tmp_path):
    for seed in (0, 10, 100):
        _write_unit(tmp_path, "basic", "dqn", seed, [1.0] * 3)
    assert sorted(u["seed"] for u in study_report.load_units(tmp_path)) == [0, 10]


def test_the_guidance_reward_is_beta_times_r_i_where_the_weight_is_fixed(tmp_path):
    for arm, cfg in (("ours", {"beta": 0.5, "guidance_scale": "fixed"}),
                     ("ours-l2", {"beta": 0.5}),  # a config from before the field: fixed
                     ("beyond-pixels-rscale", {"beta": 0.5, "guidance_scale": "reward"})):
        _write_unit(tmp_path, "basic", arm, 0, [1.0] * 4)
        d = tmp_path / "basic" / arm / "seed0"
        (d / "config.json").write_text(json.dumps(cfg))
        lines = [dict(json.loads(x), guidance_mean=0.1 * e)
                 for e, x in enumerate((d / "metrics.jsonl").read_text().splitlines())]
        (d / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
    diag = {u["arm"]: u["diagnostics"] for u in study_report.load_units(tmp_path)}
    assert diag["ours"]["guidance_mean"] == pytest.approx(0.25)  # epochs 2-3 of 0-3
    assert diag["ours"]["guidance_reward"] == pytest.approx(0.125)
    assert diag["ours-l2"]["guidance_reward"] == pytest.approx(0.125)
    assert "guidance_reward" not in diag["beyond-pixels-rscale"]


def test_report_from_unit_files_tests_each_arm_and_states_n(tmp_path):
    rng = np.random.default_rng(1)
    for task in study.TASKS:
        for seed in range(10, 20):  # the confirmation stage's seeds
            _write_unit(tmp_path, task, "dqn", seed, rng.normal(0, 1, 8), best=float(seed))
            _write_unit(tmp_path, task, "ours", seed, rng.normal(0, 1, 8))
            _write_unit(tmp_path, task, "ours-l2", seed, rng.normal(5, 1, 8))
    _write_unit(tmp_path, "health", "dqn", 10, rng.normal(0, 1, 8), best=500.0)
    report = study_report.write(tmp_path, tmp_path / "out")
    rows = {(r["task"], r["arm"]): r for r in report["table"]}
    assert rows[("basic", "ours-l2")]["vs_dqn"]["auc"]["n_a"] == 10
    assert rows[("basic", "ours-l2")]["iqm_auc"] is not None
    assert stats.significant(rows[("basic", "ours-l2")]["vs_dqn"]["auc"])
    verdicts = {v["arm"]: v["verdict"] for v in report["verdicts"]}
    assert verdicts == {"ours-l2": "supported"}
    text = (tmp_path / "out" / "study.md").read_text()
    assert "Stage `confirm`" in text and "| `ours-l2` | 10 |" in text
    assert (tmp_path / "out" / "study_confirm_basic.png").stat().st_size > 0
    # The paper's tables: the confirmation stage's units of every task that has them.
    tables = report["tables"]
    assert tables["tasks"] == ["basic", "defend_center", "health"]
    best = tables["table1"]["dqn"]
    assert best["basic"]["n"] == 10 and best["basic"]["mean"] == pytest.approx(14.5)
    assert best["health"]["n"] == 1 and best["health"]["stderr"] == 0.0
    assert "| 500 (n=1) |" in text  # no ± for one seed
    assert [study_report._p(x) for x in (0.0123, 9.9999e-05, math.nan)] == ["0.012", "1.0e-04", "—"]
    assert "ours" not in tables["table1"]  # no unit of ours has a best-model evaluation
    assert tables["speed_vs_dqn"]["ours-l2"]["basic"]["n_a"] == 10
    assert "health" not in tables["speed_vs_dqn"]["ours-l2"]  # no ours-l2 unit there
    assert tables["speed_tests"] == 4  # ours and ours-l2 on basic and defend_center
    assert "4 of these cells hold a test" in text and "multiplies each p by 4" in text
    d80 = tables["speed_vs_dqn"]["ours-l2"]["basic"]["detectable80"]
    assert 0 < d80 < 5 and f"(10/10; d80 {d80:.2f})" in text  # basic: report.digits_of's 2
    small = {"diff": -0.0021, "welch_ci95": (-0.127, 0.1224), "welch_p": 0.848, "perm_p": 1.0}
    assert (study_report._fmt_test(small, "predict_position")
            == "-0.002 [-0.127, +0.122], 0.848, 1.000")
    assert "| dqn | 14.50 ± 0.96 (n=10) |" in text and "| paper: dqn | 82.5 |" in text
    # What the grid holds: every arm of the grid, run or not, per task and stage.
    cov = report["coverage"]
    assert cov["tasks"] == ["basic", "defend_center", "health"]
    assert cov["n"]["dqn"]["basic"] == {"screen": 0, "dev": 0, "confirm": 10, "final": 0}
    assert cov["n"]["dqn"]["health"]["confirm"] == 1
    assert cov["n"]["ours-frozen"]["defend_center"] == {
        "screen": 0, "dev": 0, "confirm": 0, "final": 0}
    assert "| `ours-l2` | 10 | 10 | — |" in text  # (stages without units: no column)
    assert "| `ours-frozen` | — | — | — |" in text


def test_the_successor_is_the_candidate_whose_worse_task_is_better(tmp_path):
    td, ln = study_report.SUCCESSOR_CANDIDATES
    aucs = {"dqn": ([0.0, 1.0, 2.0], [0.0, 1.0, 2.0]),
            td: ([20.0, 21.0, 23.0], [-1.0, 0.5, 1.0]),  # far ahead on one task, behind on one
            ln: ([2.0, 3.0, 5.0], [1.5, 2.0, 4.0])}  # ahead on both, by less
    for arm, per_task in aucs.items():
        for task, values in zip(study.TASKS, per_task, strict=True):
            for seed, v in enumerate(values):  # the screening seeds, 0-2
                _write_unit(tmp_path, task, arm, seed, [v] * 4)
    s = study_report.build(tmp_path)["successor"]
    t = s["candidates"][td]["welch_t"][study.TASKS[1]]
    a, b = np.array(aucs[td][1]), np.array(aucs["dqn"][1])
    assert t == pytest.approx((a.mean() - b.mean())
                              / math.sqrt(a.var(ddof=1) / 3 + b.var(ddof=1) / 3))
    assert s["candidates"][td]["worst"] == pytest.approx(t)
    assert s["chosen"] == ln
    assert f"Successor: `{ln}`." in study_report.markdown(study_report.build(tmp_path))
    # A challenger is promoted only if its worse task beats the successor's worse task.
    ch = study_report.CHALLENGERS[0]
    assert s["challengers"][ch]["promoted"] is None  # no units: not judged
    for worse, promoted in (([1.0, 2.0, 4.0], False), ([3.0, 4.0, 5.0], True)):
        for task, values in zip(study.TASKS, ([9.0, 10.0, 12.0], worse), strict=True):
            shutil.rmtree(tmp_path / task / ch, ignore_errors=True)
            for seed, v in enumerate(values):
                _write_unit(tmp_path, task, ch, seed, [v] * 4)
        report = study_report.build(tmp_path)
        assert report["successor"]["challengers"][ch]["promoted"] is promoted
        assert report["successor"]["chosen"] == ln  # a challenger never becomes the successor
        assert (f"Challenger `{ch}`: promoted" in study_report.markdown(report)) is promoted
    # The chosen successor, and only it, joins the paper's agents in Table 1.
    for arm in (td, ln):
        _write_unit(tmp_path, study.TASKS[0], arm, 10, [0.0] * 4, best=7.0)
    table1 = study_report.build(tmp_path)["tables"]["table1"]
    assert table1[ln][study.TASKS[0]]["mean"] == 7.0 and td not in table1
    # With one seed of a candidate on a task, no t exists there and nothing is chosen yet.
    for seed in (1, 2):
        shutil.rmtree(tmp_path / study.TASKS[0] / ln / f"seed{seed}")
    assert study_report.build(tmp_path)["successor"]["chosen"] is None


def test_the_paper_rows_take_the_beta_whose_worse_task_is_better(tmp_path):
    beta05, beta005 = study_report.PAPER_CANDIDATES
    aucs = {"dqn": ([0.0, 1.0, 2.0], [0.0, 1.0, 2.0]),
            beta05: ([-9.0, -8.0, -6.0], [-1.0, 0.0, 1.0]),  # behind on basic
            beta005: ([-2.0, -1.0, 0.0], [1.0, 2.0, 4.0])}  # behind by less
    for arm, per_task in aucs.items():
        for task, values in zip(study.TASKS, per_task, strict=True):
            for seed, v in enumerate(values[:2] if arm == beta005 else values):
                _write_unit(tmp_path, task, arm, seed, [v] * 4)
    for arm, best in ((beta05, 3.0), (beta005, 5.0), (study_report.HALF_DATA[beta005], 4.0)):
        _write_unit(tmp_path, study.TASKS[0], arm, 10, [0.0] * 4, best=best)
    report = study_report.build(tmp_path)
    paper = report["successor"]["paper"]
    assert paper["judged"] and paper["chosen"] == beta005  # 2 seeds a task are enough
    table1 = report["tables"]["table1"]
    assert table1[beta005][study.TASKS[0]]["mean"] == 5.0 and beta05 not in table1
    assert table1[study_report.HALF_DATA[beta005]][study.TASKS[0]]["mean"] == 4.0
    text = study_report.markdown(report)
    assert f"over `{beta05}` (smaller t " in text and f": `{beta005}`." in text
    # Until both can be judged, the rows are docs/design.md's `ours` (β 0.5).
    for task in study.TASKS:  # it ran seeds 0 and 1
        shutil.rmtree(tmp_path / task / beta005 / "seed1")
    report = study_report.build(tmp_path)
    assert not report["successor"]["paper"]["judged"]
    assert report["tables"]["table1"][beta05][study.TASKS[0]]["mean"] == 3.0
    assert "until each has 2 seeds on both tasks" in study_report.markdown(report)


@pytest.mark.parametrize("against", ["dqn", "ours"])
def test_a_single_task_test_waits_for_every_seed_then_needs_both_p(tmp_path, against):
    arm, task, _ = next(t for t in study_report.SINGLE_TASK_TESTS if t[2] == against)

    def test_of(report):
        (t,) = [t for t in report["single_task"] if (t["arm"], t["against"]) == (arm, against)]
        return t

    seeds = list(study_report.STAGES["confirm"])
    rng = np.random.default_rng(3)
    for seed in seeds:
        _write_unit(tmp_path, task, against, seed, rng.normal(0, 1, 4))
    for seed in seeds[:-1]:  # one seed short of the stage
        _write_unit(tmp_path, task, arm, seed, rng.normal(5, 1, 4))
    t = test_of(study_report.build(tmp_path))
    assert t["verdict"] == "pending" and (t["n_a"], t["n_b"]) == (len(seeds) - 1, len(seeds))
    for shift, verdict in ((5.0, "faster"), (-5.0, "slower"), (0.0, "not told apart")):
        shutil.rmtree(tmp_path / task / arm)
        for seed in seeds:
            _write_unit(tmp_path, task, arm, seed, rng.normal(shift, 1, 4))
        report = study_report.build(tmp_path)
        t = test_of(report)
        assert t["verdict"] == verdict, (shift, t["auc"])
        line = f"`{arm}` on {task}: AUC − `{against}` "
        (shown,) = [x for x in study_report.markdown(report).splitlines() if line in x]
        assert shown.endswith(f"**{verdict}**."), shown


def test_the_exploratory_cuts_compare_the_successor_with_dqn_by_part_and_action(tmp_path):
    td, ln = study_report.SUCCESSOR_CANDIDATES
    for arm, v in (("dqn", 0.0), (td, 1.0), (ln, 2.0)):  # screening: ln is chosen
        for task in study.TASKS:
            for seed, jitter in enumerate((0.0, 1.0, 3.0)):
                _write_unit(tmp_path, task, arm, seed, [v + jitter] * 4)
    task = study.TASKS[0]
    for seed in (10, 11, 12):  # confirmation: ln leads in the first part only, and shoots
        _write_unit(tmp_path, task, ln, seed, [5.0 + seed] * 3 + [seed] * 3,
                    actions=lambda e, s=seed: [0.1 - s / 200, 0.6 + (s - 11) / 100, 0.2 + s / 100,
                                               0.1 - s / 200] if e >= 3 else [0.25] * 4)
        _write_unit(tmp_path, task, "dqn", seed, [seed] * 6,
                    actions=lambda e, s=seed: [0.3 + s / 200, 0.1 + s / 100, 0.3 - s / 100,
                                               0.3 - s / 200])
    report = study_report.build(tmp_path)
    b = report["behaviour"]
    assert b["arm"] == ln and list(b["tasks"]) == [task]  # a task needs both arms, n >= 2
    parts = b["tasks"][task]["parts"]
    assert [p["epochs"] for p in parts] == [[0, 1], [2, 3], [4, 5]]
    assert [p["diff"] for p in parts] == pytest.approx([5.0, 2.5, 0.0])
    assert parts[0]["n_a"] == parts[0]["n_b"] == 3
    acts = b["tasks"][task]["actions"]
    assert list(acts) == ["NOOP", *get_task(task).buttons]
    # the second half is epochs 3-5: ln's fractions there, dqn's mean over seeds 10-12
    assert acts["ATTACK"]["mean_a"] == pytest.approx(0.6)
    assert acts["ATTACK"]["mean_b"] == pytest.approx(0.21)
    text = study_report.markdown(report)
    assert f"## Exploratory: where `{ln}` and `dqn` differ" in text
    assert "| return, epochs 0–1 | 16.00 | 11.00 | +5.00 [" in text
    assert "| training steps on ATTACK | 0.600 | 0.210 | +0.390 [" in text


def test_bad_study_arguments_exit_2_with_the_fix(tmp_path, capsys):
    """In this process (test_cli runs `make study` with bad values end to end); the
    directories are temporary, so a check that failed would write nothing into the repository."""
    dirs = ["--results", str(tmp_path / "results"), "--root", str(tmp_path / "runs"),
            "--out", str(tmp_path / "out"), "--expert-dir", str(tmp_path / "experts")]
    for args, needle in ((["run", "--arms", "nosucharm"], "unknown arm"),
                         (["run", "--stage", "nosuch"], "unknown stage"),
                         (["run", "--tasks", "nosuchtask"], "unknown task"),
                         (["evaluate", "--eval-episodes", "-1"], "--eval-episodes"),
                         (["run", "--selfteach-steps", "0"], "--selfteach-steps must be >= 1"),
                         (["nosuchcommand"], "unknown command")):
        assert study.main([*args, *dirs]) == 2, args
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_every_arm_resolves_to_its_own_choices():
    cfgs = {a: study.unit_config("defend_center", a, 0) for a in study.ARMS}
    assert cfgs["ours-l2"].similarity == "l2" and cfgs["ours"].similarity == "dot"
    assert cfgs["ours-const-g"].subgoal == "constant" and cfgs["ours-const-g"].beta == 0.0
    assert cfgs["ours-no-guidance"].beta == 0.0 and cfgs["ours-frozen"].tpg_weight == 0.0
    assert cfgs["dqn-ln"].phi_norm == "layer" and cfgs["dqn"].phi_norm == "none"
    ln = cfgs["beyond-idm3-balanced-td-ln"]
    assert (ln.agent, ln.imitation_scale, ln.phi_norm) == ("beyond-idm3-balanced-td-ln", "td",
                                                           "layer")
    # sgrl's method by name: the development arm it was chosen from, the successor without
    # LayerNorm and with the value filter at two margins.
    vf2 = cfgs["dqfd-idm-vf2-noln"]
    assert dataclasses.replace(cfgs["dqfd-idm"], agent=vf2.agent, run_dir=vf2.run_dir) == vf2
    assert dataclasses.replace(vf2, phi_norm="layer", value_filter=0.0, agent=ln.agent,
                               run_dir=ln.run_dir) == ln
    decay = cfgs["beyond-idm3-balanced-td-ln-decay"]
    assert ln.imitation_decay == 0 and decay == dataclasses.replace(
        ln, imitation_decay=1000, agent=decay.agent, run_dir=decay.run_dir)
    full = cfgs["beyond-idm3-balanced-ln"]
    assert (full.imitation_scale, full.phi_norm, full.idm_frames) == ("fixed", "layer", 3)
    assert (cfgs["beyond-disc"].agent, cfgs["beyond-disc"].shaping) == ("beyond-disc", "disc")
    assert cfgs["beyond-disc"].phi_norm == "none" and cfgs["dqn"].shaping == "none"
    disc = cfgs["beyond-idm3-balanced-td-ln-disc"]
    assert disc == dataclasses.replace(ln, shaping="disc", agent=disc.agent,
                                       run_dir=disc.run_dir)
    assert len({c.run_dir for c in cfgs.values()}) == len(study.ARMS)
    assert all(c.epochs == study.SCHEDULE["epochs"] and c.seeds == 1 for c in cfgs.values())


def test_every_hypothesis_compares_arms_of_the_grid_and_an_ablation_changes_one_choice():
    for text, arm, base, sign in study_report.HYPOTHESES:
        assert arm in study.ARMS and base in study.ARMS and sign in (+1, -1), text
    for arm, task, against in study_report.SINGLE_TASK_TESTS:
        assert {arm, against} <= set(study.ARMS) and task in study.TASKS, (arm, task, against)
    ablated = {"ours-no-guidance": {"beta": (0.05, 0.0)},
               "ours-beta0.05-half-data": {"memory_keep": (1.0, 0.5)}}
    full = study.unit_config("basic", "ours-beta0.05", 10)
    for arm, change in ablated.items():
        assert any(h[1:3] == ("ours-beta0.05", arm) for h in study_report.HYPOTHESES), arm
        cfg = study.unit_config("basic", arm, 10)
        pairs = {f.name: (getattr(full, f.name), getattr(cfg, f.name))
                 for f in dataclasses.fields(full) if f.name not in ("agent", "run_dir")}
        assert {k: v for k, v in pairs.items() if v[0] != v[1]} == change


def test_host_times_say_what_the_machine_gave_a_unit():
    ticks, cpu, start = study._cpu_ticks(), time.process_time(), time.perf_counter()
    assert ticks is not None and 0 <= ticks[0] <= ticks[1]  # (steal, total) from /proc/stat
    while time.process_time() - cpu < 0.2:  # busy: this process's CPU time grows
        pass
    host = study._host_times(ticks, cpu, time.perf_counter() - start)
    assert 0 < host["cpu_per_wall"] <= os.cpu_count() + 0.01
    assert 0 <= host["steal_frac"] <= 1
    named = "model name" in Path("/proc/cpuinfo").read_text()  # x86 Linux names its CPU
    assert ("family" in host["cpu"]) if named else host["cpu"] is None
    assert study._host_times(None, cpu, 1.0)["steal_frac"] is None  # no /proc/stat: unknown
    assert host["allocator"] in ("mimalloc", "system")  # glibc's malloc slows its updates


@pytest.mark.slow
def test_a_real_unit_trains_copies_its_files_and_is_skipped_next_time(tmp_path, expert_file):
    args = [sys.executable, "-m", "experiments.study", "run", "--preset", "smoke",
            "--tasks", "basic", "--arms", "beyond-pixel-guidance", "--seeds", "0",
            "--root", str(tmp_path / "runs"), "--results", str(tmp_path / "results"),
            "--out", str(tmp_path / "out"), "--expert-dir", str(expert_file.parent),
            "--eval-episodes", "2", "--selfteach-steps", "10"]
    first = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    unit = tmp_path / "results" / "basic" / "beyond-pixel-guidance" / "seed0"
    lines = [json.loads(x) for x in (unit / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [0, 1]
    config = json.loads((unit / "config.json").read_text())
    assert (config["similarity"], config["guidance_space"]) == ("pixels", "pixels")
    # The final test's integrity check reads the config the trainer wrote as the grid's.
    from experiments import final

    assert final.config_matches(unit, final.frozen_config(
        "basic", "beyond-pixel-guidance", 0, root=tmp_path / "runs", base="smoke",
        expert_dir=expert_file.parent)) == []
    assert any(m["guidance_mean"] != 0 for m in lines)  # the pixel guidance reached the replay
    info = json.loads((unit / "unit.json").read_text())
    assert info["expert_sha256"]
    assert 0 < info["cpu_per_wall"] <= os.cpu_count() + 0.01  # the process's threads, on wall
    assert 0 <= info["steal_frac"] <= 1  # Linux's /proc/stat is there on every test machine
    assert info["allocator"] == allocator.active()  # the unit inherits this process's preload
    best = json.loads((unit / "eval_best.json").read_text())  # Table 1's test episodes
    assert best["episodes"] == 2 and len(best["returns"][0]) == 2
    # Its agent is ours, so Table 2's files came too, self-taught on the steps asked for.
    assert json.loads((unit / "selfteach.json").read_text())["selfteach"]["steps"] == 10
    assert (unit / "dropout.json").exists()
    assert all(0 < m["pairs_unique_frac"] <= 1 and "train_action_frac" in m for m in lines)
    second = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0 and "0 to run" in second.stdout
    assert "1 units" in second.stdout
    # The probe of the trained unit: φ's geometry and the distinct pairs per similarity.
    from experiments import memory_probe

    out = memory_probe.probe(memory_probe.Args(str(tmp_path / "runs" / "basic" /
                                                   "beyond-pixel-guidance" / "seed0"), states=16))
    for sim in ("dot", "l2", "pixels"):
        assert 1 <= out[f"distinct_pairs_{sim}"] <= 16 * out["top_k"]
    assert out["agent_phi_spread_norm"][1] > 0 and out["mean_distance"] >= 0
    for space in ("features", "pixels"):  # one mean r^i per action of basic, a cosine
        per_action = out[f"guidance_by_action_{space}"]
        assert len(per_action) <= 4 and all(-1 <= x <= 1 for x in per_action if x == x)
        assert all(-1 <= x <= 1 for x in out[f"guidance_expert_{space}"] if x == x)


def test_returns_to_go_walk_the_ring_and_know_only_finished_episodes():
    from experiments.disc_probe import returns_to_go

    # Ring order from the oldest slot (head + 1 = 3): episode A (slots 3, 4, terminated at
    # 4), its last frame (5), episode B (6, 7, timed out at 7), its last frame (0), the
    # unfinished episode C (1) and the head (2).
    reward = np.array([0.0, 5.0, 0.0, 1.0, 2.0, 0.0, 1.0, 3.0], np.float32)
    ended = np.array([0, 0, 0, 0, 1, 0, 0, 1], bool)
    valid = np.array([0, 1, 0, 1, 1, 0, 1, 1], bool)
    G, known = returns_to_go(reward, ended, valid, head=2, gamma=0.5)
    np.testing.assert_array_equal(known, [0, 0, 0, 1, 1, 0, 1, 1])
    np.testing.assert_allclose(G[[3, 4, 6, 7]], [1 + 0.5 * 2, 2, 1 + 0.5 * 3, 3])
    # One step earlier: B has not ended, and its next frame is the head (slot 7).
    valid[7], ended[7] = False, False
    G, known = returns_to_go(reward, ended, valid, head=7, gamma=0.5)
    assert not known[6] and not known[7] and known[3] and known[4]


def test_turn_reversals_tell_a_sweep_from_a_jitter():
    from experiments.policy_probe import reversals

    turns = ("TURN_LEFT", "TURN_RIGHT", "ATTACK")  # action 1 left, 2 right, 3 attack
    assert reversals(turns, np.array([1, 3, 1, 0, 1, 1])) == 0.0  # one way, shots between
    assert reversals(turns, np.array([1, 2, 3, 1, 2])) == 1.0  # every turn undoes the last
    assert reversals(turns, np.array([1, 1, 2, 2])) == round(1 / 3, 3)
    assert reversals(turns, np.array([3, 0, 1])) is None  # one sideways step: nothing to compare
    assert reversals(("MOVE_FORWARD", "ATTACK"), np.array([1, 2])) is None
    assert reversals(("ATTACK", "MOVE_RIGHT", "MOVE_LEFT"), np.array([2, 3, 3])) == 0.5


def test_expert_view_finds_defend_centers_expert_turning_towards_what_is_off_screen():
    """On basic the one monster is always on the screen; on defend_center the expert often
    turns towards a monster the frame does not show (the real engine, privileged state)."""
    from experiments import expert_view

    basic = expert_view.probe(expert_view.Args(task="basic", episodes=2))
    assert basic["sideways_steps"] > 0 and basic["target_off_screen"] == 0.0
    assert sum(basic["actions"].values()) == pytest.approx(1.0, abs=1e-3)
    dc = expert_view.probe(expert_view.Args(task="defend_center", episodes=1))
    assert dc["target_off_screen"] > 0.1 and dc["no_monster_on_screen"] > 0.0
    assert dc["actions_with_no_monster_on_screen"]["ATTACK"] == 0.0  # nothing to shoot
    with pytest.raises(SystemExit, match="'health' aims at no monster"):
        expert_view.probe(expert_view.Args(task="health"))


def test_bc_probe_holds_out_the_last_episodes_and_clones_the_expert(expert_file, tmp_path):
    """The real dataset, network and engine: the held-out pairs are exactly the last
    episodes', and a short clone reports agreements and test returns it measured."""
    from experiments import bc_probe
    from sgrl import datasets
    from sgrl.config import preset

    data = datasets.load_states(expert_file)
    train, held = bc_probe.split(data, 0.1)
    starts = data.episode_starts
    first_held = starts[-max(1, round(0.1 * len(starts)))]
    assert len(train) + len(held) == len(data.pairs) and len(held) > 0
    assert (data.pairs[held, 0] >= first_held).all() and (data.pairs[train, 0] < first_held).all()
    train_all_but_one, _ = bc_probe.split(data, 0.999)  # one episode is always kept to train
    assert (data.pairs[train_all_but_one, 0] < starts[1]).all() and len(train_all_but_one) > 0
    run = tmp_path / "run"
    run.mkdir()
    cfg = dataclasses.replace(preset("smoke"), agent="lfd", expert=str(expert_file))
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    out = bc_probe.probe(bc_probe.Args(str(run), steps=(20,), episodes=2))
    assert out["held_out"] == len(held) and len(out["budgets"]) == 1
    b = out["budgets"][0]
    assert 0 <= b["agreement_train"] <= 1 and 0 <= b["agreement_held_out"] <= 1
    assert -400 < b["return_mean"] < 100 and b["loss"] > 0  # basic's returns: −400 to ~95
    with pytest.raises(SystemExit, match="no config.json"):
        bc_probe.probe(bc_probe.Args(str(tmp_path)))
    with pytest.raises(SystemExit, match="--episodes >= 2"):
        bc_probe.probe(bc_probe.Args(str(run), episodes=1))
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(
        dataclasses.replace(cfg, expert=str(tmp_path / "gone.npz")))))
    with pytest.raises(SystemExit, match="bc_probe: .*gone.npz: no such expert dataset"):
        bc_probe.probe(bc_probe.Args(str(run)))


def test_dev_table_reads_the_development_seeds_against_dqn(tmp_path):
    from experiments import dev_table

    for seed in (0, 1, 2, 12):  # seed 12 is a confirmation unit: not in the table
        _write_unit(tmp_path, "basic", "dqn", seed, [0.0] * 12 + [float(seed)] * 8)
        _write_unit(tmp_path, "basic", "arm", seed, [10.0 + seed] * 20)
    out = dev_table.rows("basic", ["dqn", "arm"], tmp_path)
    assert out[2].startswith("| `dqn` | 0, 1, 2 | 0, 0, 1 |")
    d = stats.difference([10.0, 11.0, 12.0], [0.0, 0.4, 0.8])
    lo, hi = d["welch_ci95"]
    assert f"| 10, 11, 12 | 11 | 11 | {d['diff']:+.0f} [{lo:+.0f}, {hi:+.0f}]" in out[3]
    assert "(n 3/3)" in out[3]
