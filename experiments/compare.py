"""Does agent A learn faster than agent B? Learning speed with intervals, from metrics.jsonl.

    python -m experiments.compare --runs runs/paper/cpu --task basic [--a ours --b dqn]

Reads `<runs>/<task>/<a>/` and `<runs>/<task>/<b>/` (finished or still training) and
compares them over the epochs that every seed of both has logged, E. Per seed:

* **AUC**: the mean evaluation return over epochs 0..E−1 (the area under the learning
  curve, the measure of "faster learning" that does not pick a threshold);
* **last 5**: the mean evaluation return of the last five of those epochs;
* **epochs to threshold**: the first epoch whose evaluation return reaches the
  threshold (default: halfway from the random policy's score to the scripted
  expert's, `experiments.report.ANCHORS`), or "never" within E.

For AUC and last 5 it gives each agent's mean over seeds and the difference A − B
with n, Welch's 95% t-interval and p, a permutation p-value, and a 95% percentile
bootstrap interval beside them (``experiments.stats``). Writes
`<out>/compare_<task>.md` and `.json` (every per-seed number and its source file).
With 3 seeds against 3 the exact permutation test cannot go below p = 0.1, and the
bootstrap underestimates the spread: a difference is called significant only where
Welch's test and the permutation test both give p < 0.05.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments import stats
from experiments.report import ANCHORS
from sgrl.logs import read_metrics


@dataclass(frozen=True)
class Args:
    """Compare the learning speed of two agents on one task."""

    runs: str = "runs/paper/cpu"
    """Directory of <task>/<agent>/ run directories."""
    task: str = "basic"
    a: str = "ours"
    b: str = "dqn"
    out: str = "runs/report"
    """Where compare_<task>.md/.json go."""
    threshold: float | None = None
    """Return that counts as learned (None: halfway from random to the scripted expert)."""
    seed: int = 0


def curves(run_dir: Path) -> dict[int, dict[int, float]]:
    """{seed: {epoch: eval_return_mean}} of a run directory."""
    out: dict[int, dict[int, float]] = {}
    for m in read_metrics(run_dir / "metrics.jsonl"):
        out.setdefault(m["seed"], {})[m["epoch"]] = m["eval_return_mean"]
    return out


def common_epochs(*runs: dict[int, dict[int, float]]) -> int:
    """E: epochs 0..E−1 are logged by every seed of every run."""
    per_seed = [set(c) for run in runs for c in run.values()]
    E = 0
    while per_seed and all(E in s for s in per_seed):
        E += 1
    return E


def compare(args: Args) -> dict:
    root = Path(args.runs) / args.task
    dirs = {name: root / name for name in (args.a, args.b)}
    missing = [str(d) for d in dirs.values() if not (d / "metrics.jsonl").exists()]
    if missing:
        raise SystemExit(f"error: no metrics.jsonl in {', '.join(missing)} (make paper "
                         "writes them)")
    runs = {name: curves(d) for name, d in dirs.items()}
    E = common_epochs(*runs.values())
    if E == 0:
        raise SystemExit("error: the runs have no epoch in common yet")
    lo, hi = ANCHORS[args.task]
    threshold = args.threshold if args.threshold is not None else lo + 0.5 * (hi - lo)
    per_seed = {}
    for name, run in runs.items():
        seeds = sorted(run)
        vals = np.array([[run[s][e] for e in range(E)] for s in seeds])  # [seeds, E]
        reach = [next((e for e in range(E) if v[e] >= threshold), None) for v in vals]
        per_seed[name] = {"seeds": seeds, "auc": vals.mean(1).tolist(),
                          "last5": vals[:, -5:].mean(1).tolist(), "epochs_to_threshold": reach}
    result = {"task": args.task, "epochs": E, "threshold": threshold, "per_seed": per_seed,
              "sources": {n: str(d / "metrics.jsonl") for n, d in dirs.items()}}
    for key in ("auc", "last5"):
        a, b = (np.array(per_seed[n][key]) for n in (args.a, args.b))
        result[key] = stats.difference(a, b, seed=args.seed)
        result[key]["significant"] = stats.significant(result[key])
    return result


def markdown(r: dict, args: Args) -> str:
    a, b = args.a, args.b
    never = lambda xs: ", ".join("never" if x is None else str(x) for x in xs)  # noqa: E731
    rows = [f"| measure (per seed: mean over seeds) | `{a}` | `{b}` | {a} − {b} [Welch 95%] "
            "| Welch p | permutation p | bootstrap 95% |", "|---|---:|---:|---:|---:|---:|---:|"]
    for key, label in (("auc", f"mean eval return, epochs 0–{r['epochs'] - 1} (AUC)"),
                       ("last5", f"mean eval return, epochs {max(0, r['epochs'] - 5)}–"
                                 f"{r['epochs'] - 1}")):
        x = r[key]
        (lo, hi), (b_lo, b_hi) = x["welch_ci95"], x["bootstrap_ci95"]
        rows.append(f"| {label} | {x['mean_a']:.1f} | {x['mean_b']:.1f} | {x['diff']:+.1f} "
                    f"[{lo:+.1f}, {hi:+.1f}] | {x['welch_p']:.3f} | {x['perm_p']:.3f} "
                    f"({x['perm']}) | [{b_lo:+.1f}, {b_hi:+.1f}] |")
    rows.append(f"| first epoch with eval return ≥ {r['threshold']:.1f}, per seed | "
                f"{never(r['per_seed'][a]['epochs_to_threshold'])} | "
                f"{never(r['per_seed'][b]['epochs_to_threshold'])} | | | | |")
    seeds = "\n".join(f"- `{n}` seeds {p['seeds']}: AUC {', '.join(f'{v:.1f}' for v in p['auc'])}"
                      f"; last 5 {', '.join(f'{v:.1f}' for v in p['last5'])}"
                      for n, p in r["per_seed"].items())
    src = "\n".join(f"- `{s}`" for s in r["sources"].values())
    return (f"# {r['task']}: does `{a}` learn faster than `{b}`?\n\n"
            f"Over the {r['epochs']} epochs that every seed of both has logged; n = "
            f"{r['auc']['n_a']} (`{a}`) and {r['auc']['n_b']} (`{b}`) seeds. Intervals: "
            "Welch's 95% t-interval of the difference of means; two-sided permutation "
            "p-value; the 95% percentile bootstrap (seeds resampled within each agent) "
            "beside them, which alone decides nothing. Significant (Welch and permutation "
            "p < 0.05): AUC " + ("yes" if r["auc"]["significant"] else "no") + ", last 5 "
            + ("yes" if r["last5"]["significant"] else "no") + ".\n\n" + "\n".join(rows)
            + f"\n\nPer seed:\n{seeds}\n\nSources:\n{src}\n\n"
            f"Made by `python -m experiments.compare --runs {args.runs} --task {r['task']}`.\n")


def main(argv: list[str] | None = None) -> int:
    import tyro

    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv,
                    prog="python -m experiments.compare")
    r = compare(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(r, args)
    (out / f"compare_{args.task}.md").write_text(text)
    (out / f"compare_{args.task}.json").write_text(json.dumps(r, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
