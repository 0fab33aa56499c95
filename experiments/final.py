"""The final test of sgrl's method, pre-registered: `make final-report` rebuilds
`results/final.json` and `results/final.md` from the committed unit files alone.

    python -m experiments.final            # or: make final-report

**The protocol** (docs/method.md, "Development and the final test"), fixed in
``experiments.study_grid.FREEZE`` before any final unit runs; the commit that fixes it is
``frozen_commit``, written to `results/final/frozen_commit` by the next commit:

* **Units.** Seeds 100–109 (the study's stage `final`, which no other stage uses) of
  `dqn` and the method on all five tasks, 10 each; the secondary arms (``FREEZE``'s
  `secondary`) on at least 5. Each is a study unit (`make study STAGE=final`), its files
  under `results/study/<task>/<arm>/seed<k>/`.
* **The test, per task.** AUC (the mean evaluation return over the unit's epochs) of the
  method − `dqn`: Welch's 95% t-interval and p, and the exact two-sided permutation p
  over all C(20, 10) = 184,756 relabellings (``experiments.stats``). The task's p is the
  larger of the two. Holm's step-down adjustment runs over the five tasks' p. A task
  reads **faster** where the difference is > 0 and its adjusted p < 0.05, **slower**
  where the difference is < 0 and its adjusted p < 0.05, else **not told apart**; a task
  without all 10 + 10 seeds reads **pending**, and Holm waits for all five. The goal:
  faster on all five.
* **Secondary arms** (``FREEZE["secondary"]``): each − `dqn` per task, Welch and
  permutation p, no correction: exploratory, and labelled so.
* **Integrity.** A final unit counts only if its recorded commit descends from
  ``frozen_commit`` (``git merge-base --is-ancestor``) and its `config.json` equals the
  config that the frozen grid gives it (``experiments.study.unit_config``). Units that
  fail are listed, not counted.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from experiments import cli, stats, study_grid, study_report
from experiments.report import ANCHORS, digits_of
from experiments.study_grid import STAGES
from sgrl.logs import read_metrics
from sgrl.tasks import TASK_NAMES

SEEDS = tuple(STAGES["final"])
PRIMARY_N = 10
"""Seeds each of `dqn` and the method need on a task before its test is read."""
SECONDARY_N = 5
CONFIG_IGNORED = ("run_dir", "expert", "plot")
"""config.json fields that name where a unit ran, not what it ran."""


@dataclass(frozen=True)
class Args:
    """Rebuild results/final.json and final.md from the committed unit files."""

    results: str = "results/study"
    """Where the finished units are."""
    out: str = "results"
    """Where final.json, final.md and final_<task>.png go."""
    frozen_commit_file: str = "results/final/frozen_commit"
    """The file holding frozen_commit (written by the commit after the freeze)."""


def task_test(method: list[float], dqn: list[float]) -> dict[str, Any]:
    """One task's test: the difference of mean AUCs, Welch's interval and p, the exact
    permutation p and their larger, ``p``."""
    d = stats.difference(method, dqn)
    return {**d, "p": max(d["welch_p"], d["perm_p"])}


def decide(tests: dict[str, dict[str, Any] | None], alpha: float = 0.05) -> dict[str, Any]:
    """Holm over the tasks whose test is complete and each task's verdict (the module
    docstring's rule). ``tests[task]`` is None where the task's seeds are not all in: it
    reads "pending", and so do the adjusted p of every task until all are in (Holm's m is
    the number of tasks, fixed in advance)."""
    complete = all(t is not None for t in tests.values())
    adjusted = (dict(zip(tests, stats.holm([t["p"] for t in tests.values()]), strict=True))
                if complete else dict.fromkeys(tests))
    verdicts = {}
    for task, t in tests.items():
        if t is None or adjusted[task] is None:
            verdicts[task] = "pending"
        elif adjusted[task] < alpha and t["diff"] > 0:
            verdicts[task] = "faster"
        elif adjusted[task] < alpha and t["diff"] < 0:
            verdicts[task] = "slower"
        else:
            verdicts[task] = "not told apart"
    return {"holm_p": adjusted, "verdict": verdicts, "complete": complete,
            "goal": complete and all(v == "faster" for v in verdicts.values())}


def descends(commit: str | None, frozen: str, repo: Path = Path(".")) -> bool:
    """Whether ``commit`` (as a unit records it) is ``frozen`` or a descendant of it; a
    dirty tree ("+dirty") or an unknown commit never is."""
    if not commit or "+" in commit or commit == "unknown":
        return False
    res = subprocess.run(["git", "merge-base", "--is-ancestor", frozen, commit], cwd=repo,
                         capture_output=True)
    return res.returncode == 0


def config_matches(unit_dir: Path, expected: dict[str, Any]) -> list[str]:
    """The config.json fields of a unit that differ from ``expected`` (``CONFIG_IGNORED``
    aside)."""
    got = json.loads((unit_dir / "config.json").read_text())
    keys = (set(got) | set(expected)) - set(CONFIG_IGNORED)
    return sorted(k for k in keys if got.get(k) != expected.get(k))


def frozen_config(task: str, arm: str, seed: int, **unit_kwargs) -> dict[str, Any]:
    """A final unit's config as the frozen grid gives it and the trainer records it on a
    CPU: the study's ``unit_config``, resolved for the CPU backend (which fills the fields
    left to the backend, such as ``memory_refresh``). ``unit_kwargs`` go to ``unit_config``
    (the tests' root, preset and expert directory)."""
    from experiments.study import unit_config
    from sgrl.config import resolve

    return json.loads(resolve(unit_config(task, arm, seed, **unit_kwargs),
                              backend="cpu").to_json())


def load_final_units(results: Path, freeze: dict[str, Any], frozen: str | None,
                     expected_config=None, repo: Path = Path(".")):
    """The final units of ``freeze``'s arms: (counted, excluded), each a list of dicts
    (task, arm, seed, commit, auc, final, curve; excluded ones with ``why``).
    ``expected_config(task, arm, seed)`` gives the frozen config as a dict (default:
    ``frozen_config``)."""
    expected_config = expected_config or frozen_config

    arms = ("dqn", freeze["method"], *freeze.get("secondary", ()))
    counted, excluded = [], []
    for task in TASK_NAMES:
        for arm in arms:
            for seed in SEEDS:
                d = results / task / arm / f"seed{seed}"
                if not (d / "unit.json").exists():
                    continue
                info = json.loads((d / "unit.json").read_text())
                lines = sorted(read_metrics(d / "metrics.jsonl"), key=lambda m: m["epoch"])
                curve = [m["eval_return_mean"] for m in lines]
                u = dict(task=task, arm=arm, seed=seed, commit=info.get("commit"),
                         curve=curve, auc=float(np.mean(curve)),
                         final=float(np.mean(curve[-5:])),
                         wall_s=info.get("wall_s_this_call"), **study_report.evaluations(d))
                why = []
                if frozen is None:
                    why.append("no frozen_commit")
                elif not descends(u["commit"], frozen, repo):
                    why.append(f"commit {u['commit']} does not descend from {frozen}")
                diff = config_matches(d, expected_config(task, arm, seed))
                if diff:
                    why.append("config differs in " + ", ".join(diff))
                (excluded if why else counted).append(dict(u, why="; ".join(why)) if why
                                                      else u)
    return counted, excluded


def analyse(units: list[dict], freeze: dict[str, Any]) -> dict[str, Any]:
    """The pre-registered tests and the exploratory ones over counted final units."""
    def aucs(task, arm):
        return [u["auc"] for u in sorted(units, key=lambda u: u["seed"])
                if u["task"] == task and u["arm"] == arm]

    method, alpha = freeze["method"], freeze.get("alpha", 0.05)
    tests = {}
    for task in TASK_NAMES:
        a, b = aucs(task, method), aucs(task, "dqn")
        tests[task] = task_test(a, b) if min(len(a), len(b)) >= PRIMARY_N else None
    decision = decide(tests, alpha)
    secondary = {}
    for arm in freeze.get("secondary", ()):
        for task in TASK_NAMES:
            a, b = aucs(task, arm), aucs(task, "dqn")
            if len(a) >= 2 and len(b) >= 2:
                secondary.setdefault(arm, {})[task] = {
                    **stats.difference(a, b), "complete": len(a) >= SECONDARY_N}
    cells = []
    for task in TASK_NAMES:
        for arm in ("dqn", method, *freeze.get("secondary", ())):
            us = sorted((u for u in units if u["task"] == task and u["arm"] == arm),
                        key=lambda u: u["seed"])
            if us:
                cells.append({"task": task, "arm": arm, "seeds": [u["seed"] for u in us],
                              "auc": [u["auc"] for u in us],
                              "final": [u["final"] for u in us],
                              "commits": [u["commit"] for u in us],
                              "wall_s": [u["wall_s"] for u in us]})
    by = study_report.cells([dict(u, stage="final") for u in units])
    secondary_arms = tuple(a for a in freeze.get("secondary", ()) if a != freeze.get("paper"))
    tables = study_report.paper_tables(by, method, freeze.get("paper", "ours"), stage="final",
                                       arms=("dqn", "ours", *secondary_arms))
    return {"method": method, "predicted": freeze.get("predicted", {}), "alpha": alpha,
            "tests": tests, **decision, "secondary": secondary, "cells": cells,
            "tables": tables}


def _p(p) -> str:
    if p is None or not np.isfinite(p):
        return "—"
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"


def markdown(report: dict[str, Any]) -> str:
    if report.get("freeze") is None:
        return ("# The final test\n\nThe method is not frozen yet (`experiments.study_grid.FREEZE` "
                "is None): no final unit runs and no test is read before it is.\n")
    method = report["method"]
    out = [f"# The final test: `{method}` against `dqn`, seeds {SEEDS[0]}–{SEEDS[-1]}", "",
           f"Frozen at `{report['frozen_commit']}`. Pre-registered (`experiments/final.py`): "
           "per task, AUC of the method − `dqn` with Welch's 95% interval and p and the "
           "exact permutation p; the task's p is the larger; Holm over the five tasks; "
           f"bold where the adjusted p < {report['alpha']}. Rebuilt by `make final-report`.",
           "", "| task | n | method AUC per seed | dqn AUC per seed | diff [Welch 95%] | "
           "Welch p | perm. p | Holm p | verdict | predicted |",
           "|---|---:|---|---|---|---:|---:|---:|---|---|"]
    cell = {(c["task"], c["arm"]): c for c in report["cells"]}
    for task in TASK_NAMES:
        t, f = report["tests"][task], f"+.{digits_of(task)}f"
        a, b = cell.get((task, method)), cell.get((task, "dqn"))
        def seeds(c, f=f):
            return ", ".join(f"{x:{f[1:]}}" for x in c["auc"]) if c else "—"

        n = f"{len(a['auc']) if a else 0}/{len(b['auc']) if b else 0}"
        verdict = report["verdict"][task]
        if t is None:
            out.append(f"| {task} | {n} | {seeds(a)} | {seeds(b)} | — | — | — | — | pending | "
                       f"{report['predicted'].get(task, '—')} |")
            continue
        lo, hi = t["welch_ci95"]
        bold = "**" if verdict in ("faster", "slower") else ""
        out.append(f"| {task} | {n} | {seeds(a)} | {seeds(b)} | {bold}{t['diff']:{f}} "
                   f"[{lo:{f}}, {hi:{f}}]{bold} | {_p(t['welch_p'])} | {_p(t['perm_p'])} | "
                   f"{_p(report['holm_p'][task])} | {bold}{verdict}{bold} | "
                   f"{report['predicted'].get(task, '—')} |")
    out += ["", "The goal (faster on all five): " + (
        "**reached**." if report["goal"] else "not reached." if report["complete"]
        else "pending (not every task has its seeds)."), "",
            "The configuration, why each of its parts, the predictions and what development "
            "ruled out: docs/method.md (\"sgrl's method\", \"Development and the final "
            "test\") and results/study_notes_dev.md (seeds 0–9, exploratory).", ""]
    if report["secondary"]:
        out += ["## Exploratory: the secondary arms − `dqn` (no correction)", "",
                "| arm | task | n | diff [Welch 95%] | Welch p | perm. p |",
                "|---|---|---:|---|---:|---:|"]
        for arm, per in report["secondary"].items():
            for task, d in per.items():
                f = f"+.{digits_of(task)}f"
                lo, hi = d["welch_ci95"]
                out.append(f"| `{arm}` | {task} | {d['n_a']}/{d['n_b']} | {d['diff']:{f}} "
                           f"[{lo:{f}}, {hi:{f}}] | {_p(d['welch_p'])} | {_p(d['perm_p'])} |")
        out.append("")
    out += study_report.tables_markdown(report["tables"])
    out += ["## Every unit", "", "| task | arm | seeds | AUC | final | wall s |",
            "|---|---|---|---|---|---|"]
    for c in report["cells"]:
        f = f".{digits_of(c['task'])}f"
        out.append(f"| {c['task']} | `{c['arm']}` | {', '.join(map(str, c['seeds']))} | "
                   f"{', '.join(format(x, f) for x in c['auc'])} | "
                   f"{', '.join(format(x, f) for x in c['final'])} | "
                   f"{', '.join(str(w) for w in c['wall_s'])} |")
    if report["excluded"]:
        out += ["", "## Units not counted", ""]
        out += [f"- {u['task']} `{u['arm']}` seed {u['seed']}: {u['why']}"
                for u in report["excluded"]]
    out += ["", *[f"![{t}](final_{t}.png)" for t in report["plots"]], ""]
    return "\n".join(out)


def plot(units: list[dict], method: str, out: Path) -> list[str]:
    """final_<task>.png: every seed's curve (thin) and the mean (thick) of `dqn` and the
    method on one axis per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for task in TASK_NAMES:
        us = [u for u in units if u["task"] == task and u["arm"] in ("dqn", method)]
        if not us:
            continue
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for color, arm in (("0.4", "dqn"), ("C0", method)):
            curves = [u["curve"] for u in us if u["arm"] == arm]
            for c in curves:
                ax.plot(c, lw=0.6, alpha=0.4, color=color)
            if curves:
                E = min(map(len, curves))
                ax.plot(np.mean([c[:E] for c in curves], 0), lw=2, color=color,
                        label=f"{arm} (n={len(curves)})")
        lo, hi = ANCHORS[task]
        ax.axhline(hi, color="C2", lw=0.8, ls=":", label="scripted expert")
        ax.axhline(lo, color="C3", lw=0.8, ls=":", label="random")
        ax.set(xlabel="epoch", ylabel="eval return", title=f"{task}: every seed, and the mean")
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / f"final_{task}.png", dpi=110)
        plt.close(fig)
        written.append(task)
    return written


def build(args: Args, freeze: dict[str, Any] | None = None) -> dict[str, Any]:
    freeze = study_grid.FREEZE if freeze is None else freeze
    path = Path(args.frozen_commit_file)
    frozen = path.read_text().strip() if path.exists() else None
    if freeze is None:
        return {"frozen_commit": frozen, "freeze": None, "method": None, "cells": []}
    counted, excluded = load_final_units(Path(args.results), freeze, frozen)
    report = analyse(counted, freeze)
    return {"frozen_commit": frozen, "freeze": freeze, **report, "excluded": excluded,
            "units": counted}


def write(args: Args, freeze: dict[str, Any] | None = None) -> dict[str, Any]:
    report = build(args, freeze)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    units = report.pop("units", [])
    report["plots"] = plot(units, report["method"], out) if units else []
    (out / "final.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "final.md").write_text(markdown(report))
    print(f"[final] {len(units)} counted units -> {out / 'final.md'}", flush=True)
    return report


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv, prog="make final-report")
    return cli.exit_status(lambda: write(args))


if __name__ == "__main__":
    sys.exit(main())
