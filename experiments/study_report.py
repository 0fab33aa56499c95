"""The study's report, rebuilt from the committed unit files alone (no training, no engine).

    python -m experiments.study report      # or: make study-report

Reads `results/study/<task>/<arm>/seed<k>/{config.json, metrics.jsonl, unit.json}` (and
the best-model evaluations where a unit has them: `eval_best.json`, `dropout.json`,
`selfteach.json`) and writes `results/study.md`, `results/study.json` and
`results/study_<stage>_<task>.png`.

Per unit (one seed): **AUC**, the mean evaluation return over all its epochs (the area
under the learning curve: "faster" without a threshold), and **final**, the mean of its
last five epochs. Per stage (screening seeds and confirmation seeds apart, so that no
verdict is tested on the data that chose it), task and arm: every seed's numbers, and
the difference to `dqn` — and for the hypotheses, to `ours` — with n, Welch's
t-interval and p, the permutation p and the bootstrap interval (``experiments.stats``);
the IQM where n ≥ 5. A verdict reads "supported" only where both Welch's test and the
permutation test give p < 0.05 on every task, "contradicted" where they do so against
it, and "open" otherwise.

The paper's tables come from the confirmation stage, on whichever of the five tasks have
units there: Table 1 (each seed's best model over its test episodes; the self-taught
policy of `ours`), Table 2 (`ours` with 100/50/10% of its memory at test time) and the
learning speed (AUC) of every arm against `dqn`, each with the paper's numbers beside.
`ours` there is whichever of ``PAPER_CANDIDATES`` (β 0.5 or 0.05) the successor's rule
picks from the screening (``successor``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from experiments import stats
from experiments.report import ANCHORS, PAPER_TABLE1, PAPER_TABLE2, digits_of, iqm, mean_se
from experiments.study_grid import (
    ARMS,
    CHALLENGERS,
    HALF_DATA,
    PAPER_CANDIDATES,
    SINGLE_TASK_TESTS,
    STAGES,
    SUCCESSOR_CANDIDATES,
    TABLE_ARMS,
    TASKS,
)
from sgrl.choices import Method
from sgrl.logs import read_metrics
from sgrl.tasks import TASK_NAMES, get_task

DIAGNOSTICS = ("guidance_mean", "guidance_reward", "guidance_share", "g_spread",
               "pairs_unique_frac", "alpha_entropy", "refresh_pairs_changed", "tpg_return_mean",
               "tpg_return_std", "q_mean", "g_norm", "g_zero_frac", "td_loss", "grad_norm",
               "idm_acc", "margin_loss", "imitation_scale", "imitation_kept", "idm_kappa",
               "phi_dead_frac", "disc_expert", "disc_agent", "shaping_mean")
"""The second-half means per unit (`metrics.jsonl`), and one derived from them:
``guidance_reward``, β·r^i per stored step (β times ``guidance_mean``), where the unit's
guidance weight is the fixed β (`guidance_scale` "fixed"; "reward" scales it per batch)."""
# (hypothesis, the arm whose change tests it, against which arm, the direction that
# supports it). Numbered as in the study's issue; H5 (too short) no arm can test.
HYPOTHESES = (
    ("H1 the guidance reward swamps the task reward and feeds itself", "ours-no-guidance",
     "ours", +1),
    ("H1 (a smaller guidance weight)", "ours-beta0.05", "ours", +1),
    ("H1 (TPG's return without the guidance-trained bootstrap)", "ours-task-return", "ours", +1),
    ("H2 TPG needs a baseline", "ours-baseline", "ours", +1),
    ("H3 inner-product top-k ignores the state; the closest keys do better", "ours-l2",
     "ours", +1),
    ("H4 g moves under the Q head (a fresher cache helps)", "ours-refresh20", "ours", +1),
    ("H4 (a constant g removes the harm)", "ours-const-g", "ours", +1),
    ("H4 (an untrained, fixed extractor does no worse)", "ours-frozen", "ours", +1),
    # Beyond the paper, where the diagnostics pointed (g did not depend on the state;
    # the guidance was ~2% of basic's target).
    ("B1 a state-dependent choice of pairs (pixels) helps", "beyond-pixels", "ours", +1),
    ("B2 the guidance in the task reward's units helps", "beyond-pixels-rscale",
     "beyond-pixels", +1),
    ("B3 a fixed shaping in the frames' components helps", "beyond-pixel-guidance",
     "beyond-pixels-rscale", +1),
    ("B4 that shaping helps by the expert's states, not by its mean bonus",
     "beyond-pixel-guidance", "control-bonus", +1),
    ("B5 the expert's states, labelled with actions by an inverse-dynamics model of the "
     "agent's own steps, make dqn faster", "beyond-idm", "dqn", +1),
    ("B6 ... with an inverse model that reads three frames", "beyond-idm3", "dqn", +1),
    ("B7 ... and trains class-balanced", "beyond-idm3-balanced", "dqn", +1),
    ("B8 ... with the margin loss in the TD loss's units", "beyond-idm3-balanced-td", "dqn",
     +1),
    ("B9 ... with the margin loss on the Q head only", "beyond-idm3-balanced-head", "dqn", +1),
    ("B10 a LayerNorm that keeps φ's units alive makes dqn faster", "dqn-ln", "dqn", +1),
    ("B11 ... and B8's successor faster than dqn", "beyond-idm3-balanced-td-ln", "dqn", +1),
    ("B12 ... and faster than B8's successor without it", "beyond-idm3-balanced-td-ln",
     "beyond-idm3-balanced-td", +1),
    ("B13 with φ kept alive, the full-strength margin loss makes dqn faster",
     "beyond-idm3-balanced-ln", "dqn", +1),
    ("B14 B11's successor, its imitation faded out by update 1,000, is faster than dqn",
     "beyond-idm3-balanced-td-ln-decay", "dqn", +1),
    ("B15 ... and faster than B11's successor, whose imitation stays",
     "beyond-idm3-balanced-td-ln-decay", "beyond-idm3-balanced-td-ln", +1),
    ("B16 B11's successor, imitating an expert state only where its own view does not "
     "speak for another action, is faster than dqn", "beyond-idm3-balanced-td-ln-gated", "dqn", +1),
    ("B17 ... and faster than B11's successor, which imitates every expert state",
     "beyond-idm3-balanced-td-ln-gated", "beyond-idm3-balanced-td-ln", +1),
    ("B18 potential-based shaping by a discriminator of the expert's states (Φ = D(s)) "
     "makes dqn faster", "beyond-disc", "dqn", +1),
    ("B19 B11's successor with B18's shaping is faster than dqn",
     "beyond-idm3-balanced-td-ln-disc", "dqn", +1),
    ("B20 ... and faster than B11's successor without it", "beyond-idm3-balanced-td-ln-disc",
     "beyond-idm3-balanced-td-ln", +1),
    # Table 1's ablation rows, each against the paper's row they ablate (`ours-beta0.05`,
    # the β that ``PAPER_CANDIDATES``' rule chose; results/study_notes_paper.md, "Table 1's
    # ablations").
    ("T1 the guidance reward makes the paper's method faster (β 0.05 against 0)",
     "ours-beta0.05", "ours-no-guidance", +1),
    ("T2 all of the expert's pairs make it faster than half of them", "ours-beta0.05",
     "ours-beta0.05-half-data", +1),
)

SUCCESSOR_STAGE = "screen"


def _judged(by: dict[tuple[str, str, str], list[dict]], arms) -> dict[str, dict]:
    """Per arm: Welch's t of its screening AUCs against ``dqn``'s on each of ``TASKS``, its
    n there, and the smaller t ("worst"; NaN until it has ≥ 2 seeds on every task)."""
    def aucs(task, arm):
        return [u["auc"] for u in by.get((SUCCESSOR_STAGE, task, arm), [])]

    out = {}
    for arm in arms:
        ts = {t: stats.welch_t(aucs(t, arm), aucs(t, "dqn")) for t in TASKS}
        out[arm] = dict(welch_t=ts, n={t: len(aucs(t, arm)) for t in TASKS},
                        worst=min(ts.values()))
    return out


def _pick(judged: dict[str, dict]) -> str | None:
    """The arm whose smaller t is the larger; None until every arm has one."""
    if not all(np.isfinite(v["worst"]) for v in judged.values()):
        return None
    return max(judged, key=lambda a: judged[a]["worst"])


def successor(by: dict[tuple[str, str, str], list[dict]]) -> dict[str, Any]:
    """The rule, fixed before its data: the successor is the one of
    ``SUCCESSOR_CANDIDATES`` whose smaller screening t against ``dqn`` is the larger
    ("chosen" None until every candidate has ≥ 2 seeds on every task). Each of
    ``CHALLENGERS`` is "promoted" (to a confirmation on seeds 20–29) if its smaller t is
    larger than the successor's. The same rule over ``PAPER_CANDIDATES`` picks the arm
    that fills the paper's rows of the tables ("paper": `ours` until it can pick)."""
    worst, challengers = _judged(by, SUCCESSOR_CANDIDATES), _judged(by, CHALLENGERS)
    chosen = _pick(worst)
    for c in challengers.values():  # None until it, and the successor, can be judged
        c["promoted"] = (bool(c["worst"] > worst[chosen]["worst"])
                         if chosen and np.isfinite(c["worst"]) else None)
    paper = _judged(by, PAPER_CANDIDATES)
    paper_arm = _pick(paper)
    return {"stage": SUCCESSOR_STAGE, "candidates": worst, "chosen": chosen,
            "challengers": challengers,
            "paper": dict(candidates=paper, chosen=paper_arm or PAPER_CANDIDATES[0],
                          judged=paper_arm is not None)}


SINGLE_TASK_STAGE = "confirm"


def single_task(by: dict[tuple[str, str, str], list[dict]]) -> list[dict[str, Any]]:
    """``SINGLE_TASK_TESTS``' rule, fixed before its data: per (arm, task, against), the
    AUC test of `arm` against `against` on the confirmation seeds, and "faster", "slower"
    or "not told apart" once both have every seed of the stage ("pending" until then)."""
    full = len(STAGES[SINGLE_TASK_STAGE])
    out = []
    for arm, task, against in SINGLE_TASK_TESTS:
        a = [u["auc"] for u in by.get((SINGLE_TASK_STAGE, task, arm), [])]
        b = [u["auc"] for u in by.get((SINGLE_TASK_STAGE, task, against), [])]
        d = stats.difference(a, b) if a and b else None
        verdict = ("pending" if min(len(a), len(b)) < full
                   else "not told apart" if not stats.significant(d)
                   else "faster" if d["diff"] > 0 else "slower")
        out.append(dict(arm=arm, task=task, against=against, n_a=len(a), n_b=len(b),
                        full=full, auc=d, verdict=verdict))
    return out


def stage_of(seed: int) -> str:
    return next((name for name, seeds in STAGES.items() if seed in seeds), "other")


def evaluations(unit: Path) -> dict[str, Any]:
    """A unit's test-time scores (one seed each): best model, memory kept, self-taught."""
    out: dict[str, Any] = {}
    if (unit / "eval_best.json").exists():
        out["best"] = json.loads((unit / "eval_best.json").read_text())["per_seed_mean"][0]
    if (unit / "dropout.json").exists():
        keeps = json.loads((unit / "dropout.json").read_text())["keeps"]
        out["dropout"] = {k: v["per_seed_mean"][0] for k, v in keeps.items()}
    if (unit / "selfteach.json").exists():
        st = json.loads((unit / "selfteach.json").read_text())
        out["selfteach"] = st["per_seed_mean"][0]
        out["selfteach_agreement"] = st["agreement"][0]
    return out


def _late_actions(late: list[dict]) -> list[float] | None:
    """The fraction of training steps on each action, averaged over the second half."""
    fracs = [m["train_action_frac"] for m in late if m.get("train_action_frac")]
    return np.mean(fracs, axis=0).tolist() if fracs else None


def load_units(results: Path) -> list[dict[str, Any]]:
    """Every finished unit: its task, arm, seed, stage, curve, last-epoch diagnostics and
    test-time evaluations (where it has them). The final stage's units are not among them:
    their one report is `experiments.final`'s (results/final.md)."""
    units = []
    for info_path in sorted(results.glob("*/*/seed*/unit.json")):
        info = json.loads(info_path.read_text())
        if stage_of(info["seed"]) == "final":
            continue
        lines = sorted(read_metrics(info_path.parent / "metrics.jsonl"),
                       key=lambda m: m["epoch"])
        if not lines:
            continue
        curve = np.array([m["eval_return_mean"] for m in lines])
        late = lines[len(lines) // 2:]  # the diagnostics of the second half of training
        diag = {k: float(np.mean([m[k] for m in late if m.get(k) is not None]))
                for k in DIAGNOSTICS if any(m.get(k) is not None for m in late)}
        cfg = json.loads((info_path.parent / "config.json").read_text())
        scale = cfg.get("guidance_scale", Method.guidance_scale)  # older configs lack it
        if "guidance_mean" in diag and "beta" in cfg and scale == "fixed":
            diag["guidance_reward"] = cfg["beta"] * diag["guidance_mean"]
        units.append(dict(task=info["task"], arm=info["arm"], seed=info["seed"],
                          stage=stage_of(info["seed"]), commit=info.get("commit"),
                          curve=curve.tolist(), auc=float(curve.mean()),
                          final=float(curve[-5:].mean()), diagnostics=diag,
                          actions=lines[-1].get("train_action_frac"),
                          actions_late=_late_actions(late),
                          epoch_time=float(np.sum([m["epoch_time"] for m in lines])),
                          wall_s=info.get("wall_s_this_call"),
                          **evaluations(info_path.parent)))
    return units


def cells(units) -> dict[tuple[str, str, str], list[dict]]:
    out: dict[tuple[str, str, str], list[dict]] = {}
    for u in units:
        out.setdefault((u["stage"], u["task"], u["arm"]), []).append(u)
    for v in out.values():
        v.sort(key=lambda u: u["seed"])
    return out


def compare(cell_a, cell_b) -> dict[str, Any]:
    return {m: stats.difference([u[m] for u in cell_a], [u[m] for u in cell_b])
            for m in ("auc", "final")}


TABLE_STAGE = "confirm"
"""The stage whose units fill the paper's tables (never the screening seeds)."""


def _entry(us: list[dict], value) -> dict[str, Any] | None:
    """Mean ± s.e. over the units that have `value(u)`, with their n and seeds."""
    have = [(u["seed"], value(u)) for u in us if value(u) is not None]
    if not have:
        return None
    mean, se = mean_se([v for _, v in have])
    return {"mean": mean, "stderr": se, "n": len(have), "seeds": [s for s, _ in have],
            "per_seed": [v for _, v in have]}


def paper_tables(by: dict[tuple[str, str, str], list[dict]],
                 successor: str | None = None, paper: str = "ours", stage: str = TABLE_STAGE,
                 arms: tuple[str, ...] = TABLE_ARMS) -> dict[str, Any]:
    """Table 1 (best model of `arms` and of `successor`; the self-taught policy), Table 2
    (part of the memory at test time) and the learning speed against `dqn`, from `stage`'s
    units. `paper` (an arm of the paper's method) stands in for `ours`, and its
    ``HALF_DATA`` arm, where it has one, for `ours-half-data`."""
    stand_in = {"ours": paper, "ours-half-data": HALF_DATA.get(paper, "ours-half-data")}
    tasks = [t for t in TASK_NAMES if any(k[:2] == (stage, t) for k in by)]

    def rows(named_values):
        out = {}
        for name, arm, value in named_values:
            cells_ = {t: _entry(by.get((stage, t, arm), []), value) for t in tasks}
            if any(cells_.values()):
                out[name] = {t: c for t, c in cells_.items() if c}
        return out

    self_taught = (f"{paper}, self-taught μ (no memory)", paper, lambda u: u.get("selfteach"))
    table1 = rows([(stand_in.get(a, a), stand_in.get(a, a), lambda u: u.get("best"))
                   for a in TABLE_ARMS + ((successor,) if successor else ())] + [self_taught])
    table2 = rows([(f"{paper}, {float(k):.0%} of memory", paper,
                    lambda u, k=k: u.get("dropout", {}).get(k)) for k in ("1.0", "0.5", "0.1")]
                  + [self_taught])
    speed = {}
    for arm in ARMS:
        for t in tasks:
            if arm != "dqn" and (stage, t, arm) in by and (stage, t, "dqn") in by:
                speed.setdefault(arm, {})[t] = compare(by[(stage, t, arm)],
                                                       by[(stage, t, "dqn")])["auc"]
    # The cells that hold a test (a Welch p; one seed in a cell gives none): the factor of a
    # Bonferroni correction over the table.
    tests = sum(bool(np.isfinite(d["welch_p"])) for per in speed.values() for d in per.values())
    return {"stage": stage, "tasks": tasks, "paper_arm": paper, "table1": table1,
            "table2": table2, "speed_vs_dqn": speed, "speed_tests": tests}


def build(results: Path) -> dict[str, Any]:
    units = load_units(results)
    by = cells(units)
    table, verdicts = [], []
    order = {a: i for i, a in enumerate(ARMS)}
    for (stage, task, arm), us in sorted(by.items(), key=lambda kv: (
            kv[0][0], kv[0][1], order.get(kv[0][2], len(order)), kv[0][2])):
        row = dict(stage=stage, task=task, arm=arm, seeds=[u["seed"] for u in us],
                   auc=[u["auc"] for u in us], final=[u["final"] for u in us],
                   diagnostics={k: float(np.mean([u["diagnostics"][k] for u in us
                                                  if k in u["diagnostics"]]))
                                for k in DIAGNOSTICS if any(k in u["diagnostics"] for u in us)},
                   iqm_auc=iqm([u["auc"] for u in us]) if len(us) >= 5 else None)
        if arm != "dqn" and (stage, task, "dqn") in by:
            row["vs_dqn"] = compare(us, by[(stage, task, "dqn")])
        table.append(row)
    for stage in STAGES:
        for text, arm, base, sign in HYPOTHESES:
            per_task = {t: compare(by[(stage, t, arm)], by[(stage, t, base)])["auc"]
                        for t in TASKS if (stage, t, arm) in by and (stage, t, base) in by}
            if not per_task:
                continue
            sig = [stats.significant(d) for d in per_task.values()]
            up = [sign * d["diff"] > 0 for d in per_task.values()]
            verdict = ("supported" if all(sig) and all(up) and len(per_task) == len(TASKS)
                       else "contradicted" if all(sig) and not any(up) else "open")
            verdicts.append(dict(stage=stage, hypothesis=text, arm=arm, against=base,
                                 verdict=verdict, auc=per_task))
    chosen = successor(by)
    tables = paper_tables(by, chosen["chosen"], chosen["paper"]["chosen"])
    return {"units": units, "table": table, "verdicts": verdicts, "successor": chosen,
            "single_task": single_task(by), "coverage": coverage(by), "tables": tables,
            "behaviour": behaviour(by, chosen["chosen"])}


BEHAVIOUR_STAGE = "confirm"
PARTS = 3
"""The learning curve is cut into this many equal parts of its epochs."""


def behaviour(by: dict[tuple[str, str, str], list[dict]], arm: str | None) -> dict[str, Any]:
    """Exploratory (read after the data was seen; no verdict): where `arm` and `dqn` differ
    on `BEHAVIOUR_STAGE`, per task where both have ≥ 2 seeds. `parts`: the mean evaluation
    return over each of `PARTS` equal parts of the epochs; `actions`: the fraction of
    training steps on each action over the second half. Each an arm − `dqn` difference
    (``stats.difference``), many per task: a p below 0.05 among them is no finding."""
    out: dict[str, Any] = {"stage": BEHAVIOUR_STAGE, "arm": arm, "tasks": {}}
    for task in TASK_NAMES:
        a, b = (by.get((BEHAVIOUR_STAGE, task, x), []) for x in (arm, "dqn"))
        if arm is None or len(a) < 2 or len(b) < 2:
            continue
        E = min(len(u["curve"]) for u in a + b)
        edges = np.linspace(0, E, PARTS + 1).round().astype(int)
        parts = [{"epochs": [int(lo), int(hi) - 1], **stats.difference(
                     *([np.mean(u["curve"][lo:hi]) for u in us] for us in (a, b)))}
                 for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
        acts = {}
        if all(u.get("actions_late") for u in a + b):
            for i, name in enumerate(get_task(task).action_names):
                acts[name] = stats.difference(*([u["actions_late"][i] for u in us]
                                                for us in (a, b)))
        out["tasks"][task] = {"parts": parts, "actions": acts}
    return out


def coverage(by: dict[tuple[str, str, str], list[dict]]) -> dict[str, Any]:
    """How much of the grid has run: for every arm of `ARMS` (and any other arm with
    units), the number of finished seeds per task and stage (0 where none). The tasks
    are the study's two and any other that has units, in `TASK_NAMES`' order."""
    tasks = [t for t in TASK_NAMES if t in TASKS or any(k[1] == t for k in by)]
    arms = list(ARMS) + sorted({k[2] for k in by} - set(ARMS))
    return {"tasks": tasks, "n": {arm: {task: {stage: len(by.get((stage, task, arm), []))
                                               for stage in STAGES} for task in tasks}
                                  for arm in arms}}


def wall_times_markdown(units: list[dict]) -> list[str]:
    """Each (task, arm)'s unit wall time (`wall_s_this_call`: training and the test-time
    evaluations, as the unit ran; units ran pinned to a core, two side by side), in
    minutes: median and range over its units, with n."""
    cells: dict[tuple[str, str], list[float]] = {}
    for u in units:
        if u.get("wall_s"):
            cells.setdefault((u["task"], u["arm"]), []).append(u["wall_s"] / 60)
    out = ["## Unit wall times", "",
           "Minutes per unit (`wall_s_this_call` in `unit.json`: training and the test-time "
           "evaluations; pinned to one core, two units side by side, other work beside them "
           "at times): median [range], n.", "",
           "| task | arm | median | range | n |", "|---|---|---:|---|---:|"]
    order = {a: i for i, a in enumerate(ARMS)}
    for (task, arm), v in sorted(cells.items(), key=lambda kv: (
            TASK_NAMES.index(kv[0][0]), order.get(kv[0][1], len(order)), kv[0][1])):
        out.append(f"| {task} | `{arm}` | {np.median(v):.1f} | {min(v):.1f}–{max(v):.1f} | "
                   f"{len(v)} |")
    return out + [""]


def coverage_markdown(c: dict[str, Any]) -> list[str]:
    used = [s for s in STAGES if any(per[t][s] for per in c["n"].values() for t in c["tasks"])]
    cols = [(t, s) for t in c["tasks"] for s in used]  # (stages no unit has yet left out)
    out = ["## What the grid holds", "",
           "Finished seeds per arm, task and stage (screening: 3 seeds of every arm on both "
           "tasks; confirmation: 10 of the arms that matter; — : none yet). The final "
           "stage's units (seeds 100–109) are reported in results/final.md alone.", "",
           "| arm | " + " | ".join(f"{t} `{s}`" for t, s in cols) + " |",
           "|---|" + "---:|" * len(cols)]
    for arm, per in c["n"].items():
        out.append(f"| `{arm}` | " + " | ".join(str(per[t][s]) if per[t][s] else "—"
                                               for t, s in cols) + " |")
    return out + [""]


def _num(x: float, fmt: str) -> str:
    return "—" if x is None or not np.isfinite(x) else format(x, fmt)


def _p(p: float) -> str:
    """A p-value: 3 decimals, or 2 significant digits below 0.001 (a Monte Carlo
    permutation p can reach 1/(reps + 1), which "0.000" would hide)."""
    return _num(p, ".3f" if p is None or not np.isfinite(p) or p >= 0.001 else ".1e")


def _fmt_diff(d: dict, task: str) -> str:
    f = f"+.{digits_of(task)}f"
    lo, hi = d["welch_ci95"]
    b_lo, b_hi = d["bootstrap_ci95"]
    if not np.isfinite(lo):  # fewer than 2 seeds in a group: a difference, no test
        return f"{d['diff']:{f}} (n < 2: no test) | — | — | —"
    return (f"{d['diff']:{f}} [{lo:{f}}, {hi:{f}}] | {_p(d['welch_p'])} | "
            f"{_p(d['perm_p'])} | [{b_lo:{f}}, {b_hi:{f}}]")


def _fmt_test(d: dict, task: str) -> str:
    """diff [Welch 95%], Welch p, perm. p, in the task's digits (`report.digits_of`)."""
    f = f"+.{digits_of(task)}f"
    return (f"{d['diff']:{f}} [{_num(d['welch_ci95'][0], f)}, {_num(d['welch_ci95'][1], f)}], "
            f"{_p(d['welch_p'])}, {_p(d['perm_p'])}")


def markdown(report: dict[str, Any]) -> str:
    units, table = report["units"], report["table"]
    commits = sorted({u["commit"] for u in units if u["commit"]})
    out = ["# The study: why `ours` learns slower or faster than `dqn`", "",
           f"{len(units)} finished units (one seed each) from `results/study/`, on commit(s) "
           f"{', '.join(f'`{c}`' for c in commits) or '—'}. Schedule: "
           "`experiments/study_grid.py` (`SCHEDULE`). AUC = mean evaluation return over all "
           "epochs (5 episodes each, ε = 0.05); final = mean of the last 5 epochs. "
           "Differences are arm − `dqn` on the same stage's seeds: Welch's 95% t-interval "
           "and p, the two-sided permutation p (exact, over every relabelling, up to "
           f"{stats.EXACT_LIMIT:,} of them, which covers every comparison of 11 seeds "
           "against 11 or fewer; beyond, Monte Carlo over "
           f"{stats.PERM_REPS:,} draws, whose p is never below "
           f"{stats.monte_carlo_floor():.0e}), "
           "and the 95% percentile bootstrap (seeds resampled), which alone decides "
           "nothing. n is the number of seeds in each cell.", "",
           "Rebuilt from the committed files by `make study-report`.", "",
           *coverage_markdown(report["coverage"]), *wall_times_markdown(units)]
    for stage in STAGES:
        rows = [r for r in table if r["stage"] == stage]
        if not rows:
            continue
        out += [f"## Stage `{stage}` (seeds {STAGES[stage].start}–{STAGES[stage].stop - 1})", ""]
        for task in TASK_NAMES:
            trows = [r for r in rows if r["task"] == task]
            if not trows:
                continue
            out += [f"### {task}", "",
                    "| arm | n | AUC (per seed) | AUC mean | final mean | AUC − dqn [Welch 95%] "
                    "| Welch p | perm. p | bootstrap 95% |",
                    "|---|---:|---|---:|---:|---|---:|---:|---|"]
            for r in trows:
                d = r.get("vs_dqn")
                diff = _fmt_diff(d["auc"], task) if d else "— | — | — | —"
                f = f".{digits_of(task)}f"
                out.append(f"| `{r['arm']}` | {len(r['seeds'])} | "
                           f"{', '.join(f'{x:{f}}' for x in r['auc'])} | "
                           f"{np.mean(r['auc']):{f}} | {np.mean(r['final']):{f}} | {diff} |")
            out += ["", f"![{task}, {stage}](study_{stage}_{task}.png)", "",
                    "Diagnostics (mean over seeds of each seed's second-half mean):", "",
                    "| arm | " + " | ".join(DIAGNOSTICS) + " |",
                    "|---|" + "---:|" * len(DIAGNOSTICS)]
            for r in trows:
                out.append(f"| `{r['arm']}` | " + " | ".join(
                    f"{r['diagnostics'][k]:.3g}" if k in r["diagnostics"] else "—"
                    for k in DIAGNOSTICS) + " |")
            out.append("")
        vs = [v for v in report["verdicts"] if v["stage"] == stage]
        if vs:
            out += [f"### Hypotheses, stage `{stage}` (AUC, arm − against)", "",
                     "| hypothesis | arm − against | verdict | per task: diff [Welch 95%], "
                     "Welch p, perm. p |", "|---|---|---|---|"]
            for v in vs:
                per = "; ".join(f"{t} {_fmt_test(d, t)} (n {d['n_a']}/{d['n_b']})"
                                for t, d in v["auc"].items())
                out.append(f"| {v['hypothesis']} | `{v['arm']}` − `{v['against']}` | "
                           f"**{v['verdict']}** | {per} |")
            out += ["", "H5 (runs too short and too few) is not an arm: the confirmation "
                    "stage's 10 seeds answer its second half; its first needs a longer "
                    "schedule.", ""]
    return "\n".join(out + successor_markdown(report["successor"])
                     + single_task_markdown(report["single_task"])
                     + tables_markdown(report["tables"])
                     + behaviour_markdown(report["behaviour"])) + "\n"


def behaviour_markdown(b: dict[str, Any]) -> list[str]:
    if not b["tasks"]:
        return []
    out = [f"## Exploratory: where `{b['arm']}` and `dqn` differ (stage `{b['stage']}`)", "",
           "Cuts chosen after the curves were seen, so no verdict: many differences per "
           "task, each arm − `dqn` with Welch's 95% interval, Welch p and permutation p "
           "(n arm/dqn). The mean evaluation return over each part of the epochs, and the "
           "fraction of training steps (ε-greedy) on each action over the second half.", ""]
    for task, t in b["tasks"].items():
        out += [f"### {task}", "", "| measure | arm | dqn | arm − dqn [Welch 95%] | Welch p "
                "| perm. p | n |", "|---|---:|---:|---|---:|---:|---:|"]
        rows = [(f"return, epochs {p['epochs'][0]}–{p['epochs'][1]}", p, ".2f")
                for p in t["parts"]]
        rows += [(f"training steps on {name}", d, ".3f") for name, d in t["actions"].items()]
        for label, d, f in rows:
            lo, hi = d["welch_ci95"]
            out.append(f"| {label} | {d['mean_a']:{f}} | {d['mean_b']:{f}} | "
                       f"{d['diff']:+{f}} [{_num(lo, '+' + f)}, {_num(hi, '+' + f)}] | "
                       f"{_p(d['welch_p'])} | {_p(d['perm_p'])} | {d['n_a']}/{d['n_b']} |")
        out.append("")
    return out


def successor_markdown(s: dict[str, Any]) -> list[str]:
    out = [f"## The successor (the rule of docs/method.md, on stage `{s['stage']}`)", "",
           "Welch's t of each candidate's AUC against `dqn`'s, per task (n = the "
           "candidate's seeds); the successor is the candidate whose smaller t is larger.",
           "", "| candidate | " + " | ".join(f"t, {t}" for t in TASKS) + " | smaller t |",
           "|---|" + "---:|" * (len(TASKS) + 1)]
    challengers = s.get("challengers", {})
    for arm, c in {**s["candidates"], **challengers}.items():
        name = f"`{arm}` (challenger)" if arm in challengers else f"`{arm}`"
        out.append(f"| {name} | " + " | ".join(
            f"{_num(c['welch_t'][t], '+.2f')} (n={c['n'][t]})" for t in TASKS)
            + f" | {_num(c['worst'], '+.2f')} |")
    out += ["", f"Successor: `{s['chosen']}`." if s["chosen"] else
            "Successor: not yet (a candidate lacks 2 seeds on a task).", ""]
    verdict = {True: "promoted to a confirmation on seeds 20–29",
               False: "not promoted (its smaller t is not larger than the successor's)",
               None: "not yet judged (fewer than 2 seeds on a task)"}
    out += [f"Challenger `{arm}`: {verdict[c['promoted']]}." for arm, c in challengers.items()]
    out += [""] if challengers else []
    paper = s["paper"]
    return out + ["The paper's rows of the tables, by the same rule over "
                  + ", ".join(f"`{a}` (smaller t {_num(c['worst'], '+.2f')})"
                              for a, c in paper["candidates"].items())
                  + f": `{paper['chosen']}`"
                  + ("." if paper["judged"] else " until each has 2 seeds on both tasks."), ""]


def single_task_markdown(tests: list[dict[str, Any]]) -> list[str]:
    out = [f"## Single-task tests (stage `{SINGLE_TASK_STAGE}`, docs/method.md)", "",
           "One arm against another on one task, without the two-task requirement; called "
           "faster or slower only where both p < 0.05 with every seed of the stage.", ""]
    for t in tests:
        d = t["auc"]
        test = f"{_fmt_test(d, t['task'])} (n {d['n_a']}/{d['n_b']})" if d else "—"
        out.append(f"- `{t['arm']}` on {t['task']}: AUC − `{t['against']}` {test}: "
                   f"**{t['verdict']}**"
                   + (f" (n {t['n_a']}/{t['n_b']} of {t['full']}/{t['full']})."
                      if t["verdict"] == "pending" else "."))
    return out + [""]


def _cell(e: dict | None, task: str) -> str:
    if e is None:
        return "—"
    d = digits_of(task)
    if e["n"] < 2:  # one seed: no standard error to give
        return f"{e['mean']:.{d}f} (n=1)"
    return f"{e['mean']:.{d}f} ± {e['stderr']:.{d}f} (n={e['n']})"


def tables_markdown(t: dict[str, Any]) -> list[str]:
    tasks = t["tasks"]
    if not tasks:
        return []
    head = ["| row | " + " | ".join(tasks) + " |", "|---|" + "---:|" * len(tasks)]

    def body(rows: dict[str, dict]) -> list[str]:
        return [f"| {name} | " + " | ".join(_cell(r.get(task), task) for task in tasks) + " |"
                for name, r in rows.items()]

    def paper(name: str, numbers: dict[str, float]) -> str:
        return f"| paper: {name} | " + " | ".join(str(numbers.get(x, "—")) for x in tasks) + " |"

    out = [f"## The paper's tables (stage `{t['stage']}`)", "",
           "Each seed's best model (by its per-epoch evaluation) played over its test "
           "episodes (`eval_best.json`: 100 at ε = 0.05), mean ± standard error over seeds; "
           "n = seeds. The paper's numbers (its own schedule: 700 epochs, one update per "
           "step) are beside for scale, not as a like-for-like comparison.", "",
           "### Table 1: best-model score", "", *head, *body(t["table1"]),
           *(paper(a, PAPER_TABLE1[a]) for a in PAPER_TABLE1), "",
           f"### Table 2: `{t['paper_arm']}` with part of its memory at test time", "", *head,
           *body(t["table2"]),
           *(paper(f"ours, {float(k):.0%} of memory", v) for k, v in PAPER_TABLE2.items()), "",
           "### Learning speed: AUC − `dqn` [Welch 95%], Welch p, permutation p (n arm/dqn)", "",
           "The last figure, `d80`, is the difference that a Welch test of this n and these "
           "seeds' spreads would detect with 80% power (`experiments.stats.detectable`): "
           "where no difference is found, a true one well below it could have gone unseen; "
           "the interval says which differences the data rule out.", "",
           *head]
    for arm, per in t["speed_vs_dqn"].items():
        out.append(f"| `{arm}` | " + " | ".join(
            f"{_fmt_test(d, task)} ({d['n_a']}/{d['n_b']}; d80 "
            f"{_num(d['detectable80'], f'.{digits_of(task)}f')})" if (d := per.get(task))
            else "—" for task in tasks) + " |")
    n = t["speed_tests"]
    return out + ["", f"{n} of these cells hold a test (a Welch p): a Bonferroni correction "
                  f"over the table multiplies each p by {n} (each test at 0.05/{n} = "
                  f"{0.05 / max(n, 1):.2g}).", ""]


def plot(report: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for stage, task in ((st, t) for st in STAGES for t in TASK_NAMES):
        units = [u for u in report["units"] if u["task"] == task and u["stage"] == stage]
        if not units:
            continue
        arms = [a for a in ARMS if any(u["arm"] == a for u in units)]
        cols = min(5, len(arms))
        rows = -(-len(arms) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), sharey=True,
                                 squeeze=False)
        dqn = [u["curve"] for u in units if u["arm"] == "dqn"]
        lo, hi = ANCHORS[task]
        for ax, arm in zip(axes.flat, arms, strict=False):
            curves = [u["curve"] for u in units if u["arm"] == arm]
            for c in curves:
                ax.plot(c, lw=0.6, alpha=0.45, color="C0")
            E = min(len(c) for c in curves)
            ax.plot(np.mean([c[:E] for c in curves], 0), lw=2, color="C0", label=arm)
            if dqn and arm != "dqn":
                Ed = min(len(c) for c in dqn)
                ax.plot(np.mean([c[:Ed] for c in dqn], 0), lw=1.2, color="0.4", ls="--",
                        label="dqn mean")
            ax.axhline(hi, color="C2", lw=0.8, ls=":", label="scripted expert")
            ax.axhline(lo, color="C3", lw=0.8, ls=":", label="random")
            ax.set_title(f"{arm} (n={len(curves)})", fontsize=9)
            ax.tick_params(labelsize=7)
        for ax in list(axes.flat)[len(arms):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=6, loc="lower right")
        fig.supxlabel("epoch", fontsize=8)
        fig.supylabel("eval return", fontsize=8)
        fig.suptitle(f"{task}, stage {stage}: every seed (thin), the mean (thick), dqn's mean "
                     "(dashed)", fontsize=10)
        fig.tight_layout()
        path = out / f"study_{stage}_{task}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def write(results: Path, out: Path) -> dict[str, Any]:
    """Writes study.md, study.json and the plots under `out`; returns the report."""
    report = build(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "study.md").write_text(markdown(report))
    plot(report, out)
    print(f"[study] {len(report['units'])} units -> {out / 'study.md'}", flush=True)
    return report
