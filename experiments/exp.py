"""`make exp`: train one agent on one task for S seeds (resumes an existing run directory).

    python -m experiments.exp cpu --task basic --seeds 1 --agent ours [--run-dir DIR] [...]

The first argument names a preset (paper, cpu, smoke); every Config field can be
overridden with a flag (`--help` lists them). Bad input exits with status 2 and a
message that names the problem; nothing is written before the config is checked.
`--check` only checks the configuration (the Makefile runs it before it collects the
expert data a run needs, so that a bad value is refused before any work).
"""

from __future__ import annotations

import sys

import tyro

from sgrl.config import PRESETS, Config, ConfigError, preset, resolve

DESCRIPTIONS = {
    "paper": "the paper's protocol: 700 epochs of 200 steps",
    "cpu": "a scaled-down protocol that learns basic on 2 CPU cores in about 30 minutes",
    "smoke": "seconds: a tiny end-to-end run for tests",
}


def parse(argv: list[str]) -> Config:
    if argv and not argv[0].startswith("-") and argv[0] not in PRESETS:
        raise ConfigError(f"unknown preset {argv[0]!r}; choose one of {', '.join(PRESETS)}")
    configs = {name: (DESCRIPTIONS[name], preset(name)) for name in PRESETS}
    return tyro.extras.overridable_config_cli(configs, args=argv, prog="make exp")


def main(argv: list[str] | None = None) -> int:
    from experiments import cli

    argv = sys.argv[1:] if argv is None else argv
    check = "--check" in argv

    def body():
        # Checked before JAX is imported: a refusal, or `--check`, takes about a second.
        cfg = resolve(parse([a for a in argv if a != "--check"]))
        if check:
            return
        from sgrl.train import train

        train(cfg)

    return cli.exit_status(body)


if __name__ == "__main__":
    sys.exit(main())
