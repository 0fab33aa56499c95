"""Plot and tabulate the evaluation curves of a few run directories (one line per agent).

    python -m experiments.plot_runs OUT_PREFIX RUN_DIR [RUN_DIR ...]

Writes OUT_PREFIX.png (sgrl.logs.plot_curves) and OUT_PREFIX.md (eval return per
epoch and agent, mean over seeds, straight from each run's metrics.jsonl).
"""

from __future__ import annotations

import sys
from pathlib import Path

from sgrl.logs import learning_curves, plot_curves, read_metrics


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    out, runs = Path(argv[0]), [Path(r) for r in argv[1:]]
    lines = [m for r in runs for m in read_metrics(r / "metrics.jsonl")]
    if not lines:
        print(f"no metrics in {', '.join(map(str, runs))}", file=sys.stderr)
        return 2
    tasks = sorted({m["task"] for m in lines})
    plot_curves(lines, out.with_suffix(".png"), ", ".join(tasks))
    curves = learning_curves(lines)
    agents = sorted(curves)
    rows = ["| env steps | " + " | ".join(agents) + " |", "|---:|" + "---:|" * len(agents)]
    steps = sorted({int(s) for a in agents for s in curves[a][0]})
    for step in steps:
        cells = []
        for a in agents:
            s, mean, _ = curves[a]
            hit = [float(v) for x, v in zip(s, mean, strict=True) if int(x) == step]
            cells.append(f"{hit[0]:.1f}" if hit else "")
        rows.append(f"| {step} | " + " | ".join(cells) + " |")
    source = "\n".join(f"- `{r / 'metrics.jsonl'}`" for r in runs)
    out.with_suffix(".md").write_text(
        f"# Evaluation return per epoch ({', '.join(tasks)})\n\nSources:\n{source}\n\n"
        + "\n".join(rows) + "\n")
    print(f"wrote {out.with_suffix('.png')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
