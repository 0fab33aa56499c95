"""`make bench`: every benchmark of sgrl in one run, so that ratios compare like with like.

Usage: python -m experiments.bench [learner|layers|env|scale ...]   (default: all)
"""

import importlib
import sys

SUITES = {
    "env": "experiments.bench_env",
    "learner": "experiments.bench_learner",
    "layers": "experiments.bench_layers",
    "scale": "experiments.bench_scale",
}


def main(argv: list[str]) -> None:
    names = argv or list(SUITES)
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        print(f"error: unknown benchmark {', '.join(unknown)}; choose from "
              f"{', '.join(sorted(SUITES))}", file=sys.stderr)
        sys.exit(2)
    for name in names:
        print(f"\n=== bench: {name} ===", flush=True)
        importlib.import_module(SUITES[name]).main()


if __name__ == "__main__":
    main(sys.argv[1:])
