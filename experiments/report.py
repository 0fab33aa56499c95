"""`make report`: tables, curves and an aggregate with intervals, from finished runs.

    python -m experiments.report [--runs runs/paper/cpu] [--out results] [--episodes 100]

Reads `<runs>/<task>/<agent>/` run directories (as `make paper` writes them) whose
`metrics.jsonl` holds every seed's last epoch, and writes under `--out`:

* `curves_<task>.png` (+ `.json`, the plotted numbers): evaluation return against
  environment steps, mean ± standard error over seeds, one line per agent
  (`sgrl.logs.learning_curves` / `plot_curves`).
* `table1.md` (+ `table1.json`): best-model score per agent × task — each seed's best
  checkpoint over `--episodes` test episodes (`sgrl.evaluation.best_scores`, cached in
  the run's `eval_best.json`), mean ± s.e. over seeds, the paper's Table 1 beside; and
  the learning speed: the mean evaluation return over all epochs (area under the
  curve), from `metrics.jsonl`.
* `table2.md` (+ `table2.json`): `ours` with 100/50/10% of its memory and the
  self-taught μ (the runs' `dropout.json`, `selfteach.json`; missing ones are made
  unless `--no-evaluate`).
* `aggregate.md` (+ `aggregate.json`): IQM of normalized scores over (seeds × tasks)
  with 95% stratified-bootstrap confidence intervals, per agent.

Every number carries its source file in the JSON files and in the tables' notes.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sgrl import agents
from sgrl.config import AGENTS
from sgrl.tasks import TASK_NAMES

# The baselines first, then every agent of the registry (`sgrl.agents.REGISTRY`) in its order.
AGENT_ORDER = ("dqn", "lfd", *(a for a in AGENTS if a not in ("dqn", "lfd")))
# docs/design.md, "Paper Table 1 (game score, best model)".
PAPER_TABLE1 = {
    "dqn": dict(basic=82.5, corridor=2071, defend_center=11.82, health=1628,
                predict_position=0.37),
    "ours": dict(basic=83.0, corridor=2093, defend_center=15.38, health=1644,
                 predict_position=0.52),
}
# The paper's Table 2: `ours`' best model with this fraction of its memory kept at test time.
PAPER_TABLE2 = {
    "1.0": dict(basic=83.0, defend_center=15.38),
    "0.5": dict(basic=-202.6, defend_center=12.05),
    "0.1": dict(basic=-340.5, defend_center=0.85),
}
# Normalization anchors (docs/experts.md, "Scores": paper profile, 100 episodes, greedy):
# 0 = the random policy, 1 = the scripted expert that made the memory.
ANCHORS = {
    "basic": (-194.26, 77.76),
    "corridor": (165.23, 2263.04),
    "defend_center": (0.12, 22.16),
    "health": (369.88, 2100.00),
    "predict_position": (0.09, 0.63),
}


@dataclass(frozen=True)
class Args:
    """Build the paper's tables and curves from finished run directories."""

    runs: str = "runs/paper/cpu"
    """Directory of <task>/<agent>/ run directories (make paper's <root>/<preset>)."""
    out: str = "runs/report"
    """Where the tables and plots go."""
    episodes: int = 100
    """Test episodes per seed of the best-model evaluation (Table 1, Table 2)."""
    epsilon: float = 0.05
    """Exploration during the test episodes."""
    evaluate: bool = True
    """Compute missing or stale evaluations (else: report only what is cached)."""
    reps: int = 2000
    """Bootstrap resamples of the aggregate's confidence intervals."""
    seed: int = 0
    """Seed of the bootstrap."""


# --------------------------------------------------------------------------- statistics
def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's trim_mean(x, 0.25), as
    rliable's `aggregate_iqm`): floor(n/4) values are cut from each end of the sorted
    flattened scores."""
    x = np.sort(np.asarray(x, float).ravel())
    cut = int(0.25 * len(x))
    return float(x[cut:len(x) - cut].mean())


def stratified_bootstrap(scores: list[np.ndarray], stat=iqm, reps: int = 2000,
                         alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """Point estimate and percentile CI of `stat` over pooled scores, resampling runs
    with replacement within each task (stratum), as rliable's StratifiedBootstrap.

    Args:
      scores: one f64[n_t] array per task (runs of that task; n_t may differ).
      stat: statistic of the pooled scores.
      reps: bootstrap resamples.
      alpha: 1 − confidence level.
      seed: seed of the resampling.

    Returns:
      (stat of the data, lower, upper).
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    scores = [np.asarray(s, float) for s in scores if len(s)]
    point = stat(np.concatenate(scores))
    boots = np.empty(reps)
    for r in range(reps):
        boots[r] = stat(np.concatenate([s[rng.integers(len(s), size=len(s))] for s in scores]))
    lo, hi = np.percentile(boots, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return point, float(lo), float(hi)


def normalize(task: str, x) -> np.ndarray:
    """(x − random) / (scripted expert − random), with the anchors of `ANCHORS`."""
    lo, hi = ANCHORS[task]
    return (np.asarray(x, float) - lo) / (hi - lo)


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error over seeds (0 for one seed)."""
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


# --------------------------------------------------------------------------- reading runs
def discover(root: Path) -> tuple[dict[tuple[str, str], Path], list[Path]]:
    """Finished runs {(task, agent): run_dir} under `root`, and the unfinished ones."""
    from sgrl.config import Config
    from sgrl.logs import read_metrics

    finished, unfinished = {}, []
    for cfg_path in sorted(root.glob("*/*/config.json")):
        cfg = Config(**json.loads(cfg_path.read_text()))
        lines = read_metrics(cfg_path.parent / "metrics.jsonl")
        done = {m["seed"] for m in lines if m["epoch"] == cfg.epochs - 1}
        if done >= {cfg.seed + i for i in range(cfg.seeds)}:
            finished[(cfg.task, cfg.agent)] = cfg_path.parent
        else:
            unfinished.append(cfg_path.parent)
    return finished, unfinished


def auc_per_seed(lines: list[dict[str, Any]]) -> dict[int, float]:
    """Mean evaluation return over all logged epochs, per seed (area under the curve)."""
    by_seed: dict[int, list[float]] = {}
    for m in lines:
        by_seed.setdefault(m["seed"], []).append(m["eval_return_mean"])
    return {s: float(np.mean(v)) for s, v in sorted(by_seed.items())}


def load_results(run_dir: Path, args: Args, agent: str) -> dict[str, Any]:
    """A run's cached evaluations (computed first when `args.evaluate` and missing)."""
    from sgrl import evaluation as E
    from sgrl import selfteach

    out: dict[str, Any] = {}
    if args.evaluate:
        out["best"] = E.best_scores(run_dir, args.episodes, args.epsilon)
        if "memory" in agents.needs_of(agent):
            out["dropout"] = E.memory_dropout(run_dir, args.episodes, epsilon=args.epsilon)
            st = E.read_json(run_dir / selfteach.RESULT_FILE)
            scfg = selfteach.SelfTeachConfig(**st["selfteach"]) if st else None
            out["selfteach"] = selfteach.self_teach(
                run_dir, scfg or selfteach.SelfTeachConfig(), args.episodes, args.epsilon)
        return out
    for key, name in (("best", E.BEST_FILE), ("dropout", E.DROPOUT_FILE),
                      ("selfteach", selfteach.RESULT_FILE)):
        cached = E.read_json(run_dir / name)
        if cached is not None:
            out[key] = cached
    return out


# --------------------------------------------------------------------------- tables
def cell(x: dict[str, Any] | None, digits: int) -> str:
    if x is None:
        return "—"
    return f"{x['mean']:.{digits}f} ± {x['stderr']:.{digits}f} (n={len(x['per_seed'])})"


def digits_of(task: str) -> int:
    return {"corridor": 0, "health": 0, "predict_position": 3}.get(task, 2)


def entry(per_seed: list[float], source: str, **extra) -> dict[str, Any]:
    mean, se = mean_se(per_seed)
    return {"mean": mean, "stderr": se, "per_seed": list(per_seed), "source": source, **extra}


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def build_table1(runs, results, lines_of, tasks, agents, args: Args) -> dict[str, Any]:
    """{"best": {agent: {task: entry}}, "auc": {...}} from eval_best.json / metrics.jsonl."""
    best: dict[str, dict[str, Any]] = {}
    auc: dict[str, dict[str, Any]] = {}
    for (task, agent), run_dir in runs.items():
        res = results[(task, agent)].get("best")
        if res is not None:
            best.setdefault(agent, {})[task] = entry(
                res["per_seed_mean"], str(run_dir / "eval_best.json"),
                episodes=res["episodes"], seeds=res["seeds"])
        per_seed = auc_per_seed(lines_of[(task, agent)])
        auc.setdefault(agent, {})[task] = entry(
            list(per_seed.values()), str(run_dir / "metrics.jsonl"), seeds=list(per_seed))
    return {"best": best, "auc": auc, "tasks": tasks, "agents": agents,
            "episodes": args.episodes, "epsilon": args.epsilon}


def table1_markdown(t1: dict[str, Any]) -> str:
    tasks, agents = t1["tasks"], t1["agents"]
    rows = [[a] + [cell(t1["best"].get(a, {}).get(t), digits_of(t)) for t in tasks]
            for a in agents]
    rows += [[f"paper: {a}"] + [str(PAPER_TABLE1[a][t]) for t in tasks] for a in PAPER_TABLE1]
    auc_rows = [[a] + [cell(t1["auc"].get(a, {}).get(t), digits_of(t)) for t in tasks]
                for a in agents]
    sources = sorted({e["source"] for part in ("best", "auc") for d in t1[part].values()
                      for e in d.values()})
    return (
        "# Table 1: best-model score\n\n"
        f"Each seed's best checkpoint (by its per-epoch evaluation) played over "
        f"{t1['episodes']} test episodes at ε = {t1['epsilon']}; mean ± standard error over "
        "seeds (n = seeds). Paper rows: docs/design.md (the paper's Table 1).\n\n"
        + markdown_table(["agent"] + tasks, rows)
        + "\n## Learning speed: mean evaluation return over training (area under the curve)\n\n"
        "The per-epoch evaluation return (metrics.jsonl `eval_return_mean`) averaged over "
        "all epochs, per seed; mean ± standard error over seeds. Higher = learned faster.\n\n"
        + markdown_table(["agent"] + tasks, auc_rows)
        + "\nSources (per-seed values in table1.json):\n\n"
        + "".join(f"- `{s}`\n" for s in sources))


def build_table2(runs, results, tasks) -> dict[str, Any]:
    """{row: {task: entry}} from the ours runs' dropout.json and selfteach.json."""
    rows: dict[str, dict[str, Any]] = {}
    for task in tasks:
        run_dir = runs.get((task, "ours"))
        if run_dir is None:
            continue
        res = results[(task, "ours")]
        if "dropout" in res:
            keeps = sorted(res["dropout"]["keeps"].items(), key=lambda kv: -float(kv[0]))
            for keep, row in keeps:
                rows.setdefault(f"ours, {float(keep):.0%} of memory", {})[task] = entry(
                    row["per_seed_mean"], str(run_dir / "dropout.json"),
                    pairs_kept=row["pairs_kept"])
        if "selfteach" in res:
            st = res["selfteach"]
            rows.setdefault("self-taught μ (no memory)", {})[task] = entry(
                st["per_seed_mean"], str(run_dir / "selfteach.json"),
                agreement=st["agreement"], num_states=st["num_states"])
    return {"rows": rows, "tasks": tasks}


def table2_markdown(t2: dict[str, Any]) -> str:
    tasks = t2["tasks"]
    body = [[name] + [cell(d.get(t), digits_of(t)) for t in tasks]
            for name, d in t2["rows"].items()]
    agree = [["μ's agreement with Q's greedy labels (min over seeds)"]
             + [f"{min(d[t]['agreement']):.3f}" if t in d else "—" for t in tasks]
             for n, d in t2["rows"].items() if n.startswith("self-taught")]
    paper = [[f"paper: ours, {float(k):.0%} of memory"] + [str(v.get(t, "—")) for t in tasks]
             for k, v in PAPER_TABLE2.items()]
    sources = sorted({e["source"] for d in t2["rows"].values() for e in d.values()})
    return (
        "# Table 2: memory dropout at test time, and self-teaching\n\n"
        "`ours`' best models with a fraction of each seed's expert pairs kept at test time "
        "(a mask, drawn per seed; the 10% set is inside the 50% set), and the self-taught "
        "policy μ(a|s), which plays without any memory. Mean ± standard error over seeds. "
        "The paper's rows are its Table 2 (basic and defend_center only).\n\n"
        + markdown_table(["row"] + tasks, body + agree + paper)
        + "\nSources:\n\n" + "".join(f"- `{s}`\n" for s in sources))


def build_aggregate(t1: dict[str, Any], args: Args) -> dict[str, Any]:
    """IQM and stratified-bootstrap CI of normalized best and AUC scores, per agent."""
    out: dict[str, Any] = {"reps": args.reps, "seed": args.seed, "anchors": ANCHORS}
    for part in ("best", "auc"):
        out[part] = {}
        for agent, by_task in t1[part].items():
            scores = [normalize(t, e["per_seed"]) for t, e in by_task.items()]
            point, lo, hi = stratified_bootstrap(scores, iqm, args.reps, seed=args.seed)
            out[part][agent] = {"iqm": point, "ci95": [lo, hi], "tasks": list(by_task),
                                "runs": int(sum(len(s) for s in scores))}
    return out


def aggregate_markdown(agg: dict[str, Any]) -> str:
    def rows(part):
        return [[a, f"{v['iqm']:.3f}", f"[{v['ci95'][0]:.3f}, {v['ci95'][1]:.3f}]",
                 str(v["runs"]), ", ".join(v["tasks"])] for a, v in agg[part].items()]

    header = ["agent", "IQM", "95% CI", "runs (seeds × tasks)", "tasks"]
    return (
        "# Aggregate: IQM of normalized scores, 95% stratified-bootstrap CIs\n\n"
        "Normalized score = (score − random) / (scripted expert − random), with the random "
        "and scripted-expert scores of docs/experts.md (100 episodes, greedy). IQM over all "
        "(seed, task) runs of an agent; CI by resampling seeds with replacement within each "
        f"task ({agg['reps']} resamples, percentile interval, seed {agg['seed']}).\n\n"
        "## Best model (Table 1)\n\n" + markdown_table(header, rows("best"))
        + "\n## Learning speed (mean evaluation return over training)\n\n"
        + markdown_table(header, rows("auc")))


# --------------------------------------------------------------------------- main
def write(out: Path, name: str, text: str | None = None, obj: Any = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if text is not None:
        (out / f"{name}.md").write_text(text)
    if obj is not None:
        (out / f"{name}.json").write_text(json.dumps(obj, indent=1, default=float))


def plot_task(task: str, runs, lines_of, out: Path) -> None:
    """curves_<task>.png from every agent's metrics lines, and the plotted numbers."""
    from sgrl.logs import learning_curves, plot_curves

    lines = [m for k in runs if k[0] == task for m in lines_of[k]]
    plot_curves(lines, out / f"curves_{task}.png", f"{task}: evaluation return (mean ± s.e.)")
    curves = {a: {"env_steps": s.tolist(), "mean": m.tolist(), "stderr": e.tolist()}
              for a, (s, m, e) in learning_curves(lines).items()}
    write(out, f"curves_{task}", obj={"curves": curves, "sources": sorted(
        str(r / "metrics.jsonl") for (t, _), r in runs.items() if t == task)})


def report(args: Args) -> dict[str, Any]:
    """Builds every output of `make report`; returns the tables' JSON objects."""
    from sgrl.logs import read_metrics

    root, out = Path(args.runs), Path(args.out)
    runs, unfinished = discover(root)
    for r in unfinished:
        print(f"skipping unfinished run {r}", file=sys.stderr)
    if not runs:
        raise SystemExit(f"error: no finished runs under {root} (make paper writes them)")
    tasks = [t for t in TASK_NAMES if any(k[0] == t for k in runs)]
    agents = [a for a in AGENT_ORDER if any(k[1] == a for k in runs)]
    lines_of = {k: read_metrics(r / "metrics.jsonl") for k, r in runs.items()}
    results = {}
    for (task, agent), run_dir in runs.items():
        print(f"[{task}] {agent}: {run_dir}", flush=True)
        results[(task, agent)] = load_results(run_dir, args, agent)
    out.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        plot_task(task, runs, lines_of, out)
    t1 = build_table1(runs, results, lines_of, tasks, agents, args)
    t2 = build_table2(runs, results, tasks)
    agg = build_aggregate(t1, args)
    write(out, "table1", table1_markdown(t1), t1)
    write(out, "table2", table2_markdown(t2), t2)
    write(out, "aggregate", aggregate_markdown(agg), agg)
    print(f"wrote {out}/table1.md, table2.md, aggregate.md, curves_<task>.png", flush=True)
    return {"table1": t1, "table2": t2, "aggregate": agg}


def main(argv: list[str] | None = None) -> int:
    import tyro

    report(tyro.cli(Args, args=sys.argv[1:] if argv is None else argv, prog="make report"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
