"""The development table of `results/study_notes_dev.md`: each arm's development units
(seeds 0–9) on one task, against `dqn`'s, from the committed unit files alone.

    python -m experiments.dev_table corridor dqn,dqn-ln,dqfd-idm,dqfd-idm-vf1

Per arm: its seeds and AUC per seed, the mean AUC, the mean evaluation return over the
first ten epochs, the difference to `dqn` (Welch's 95% interval and p, the permutation p;
`experiments.stats`) and the median unit wall time in minutes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments import stats
from experiments.study_report import load_units

DEV_SEEDS = range(0, 10)


def rows(task: str, arms: list[str], results: Path = Path("results/study")) -> list[str]:
    units = [u for u in load_units(results) if u["task"] == task and u["seed"] in DEV_SEEDS]
    cell = {arm: sorted((u for u in units if u["arm"] == arm), key=lambda u: u["seed"])
            for arm in arms}
    base = [u["auc"] for u in cell.get("dqn") or
            sorted((u for u in units if u["arm"] == "dqn"), key=lambda u: u["seed"])]
    out = ["| arm | seeds | AUC per seed | mean AUC | epochs 0–9 mean | − `dqn` [Welch 95%], "
           "Welch p, perm. p | min per unit |", "|---|---|---|---:|---:|---|---:|"]
    for arm, us in cell.items():
        if not us:
            continue
        auc = [u["auc"] for u in us]
        diff = "—"
        if arm != "dqn" and base:
            d = stats.difference(auc, base)
            lo, hi = d["welch_ci95"]
            diff = (f"{d['diff']:+.0f} [{lo:+.0f}, {hi:+.0f}], {d['welch_p']:.3f}, "
                    f"{d['perm_p']:.3f} (n {d['n_a']}/{d['n_b']})" if np.isfinite(lo)
                    else f"{d['diff']:+.0f} (n {d['n_a']}: no test)")
        wall = [u["wall_s"] / 60 for u in us if u.get("wall_s")]
        minutes = f"{np.median(wall):.1f}" if wall else "—"
        out.append(f"| `{arm}` | {', '.join(str(u['seed']) for u in us)} | "
                   f"{', '.join(f'{x:.0f}' for x in auc)} | {np.mean(auc):.0f} | "
                   f"{np.mean([np.mean(u['curve'][:10]) for u in us]):.0f} | {diff} | "
                   f"{minutes} |")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m experiments.dev_table TASK ARM,ARM,...", file=sys.stderr)
        return 2
    print("\n".join(rows(argv[0], argv[1].split(","))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
