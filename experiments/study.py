"""`make study`: why `ours` learns slower or faster than `dqn` — arms × tasks × seeds, resumable.

    python -m experiments.study run --stage screen [--tasks basic] [--arms ours,dqn]
    python -m experiments.study run --stage confirm --arms dqn,ours,ours-l2
    python -m experiments.study evaluate --stage confirm   # Table 1/2 files of finished units
    python -m experiments.study report          # results/study.md, .json, plots

A **unit** is one (task, arm, seed): one seed trained alone, so a unit finishes well
inside a working session and its small files can be committed as soon as it ends.
It trains in `runs/study/<task>/<arm>/seed<k>` (checkpoints: a killed unit resumes
there) and, once finished, its `config.json`, `metrics.jsonl` and `unit.json` (the
commit it ran on, the expert file's SHA-256, its wall time, and what the machine gave
it: ``_host_times``) are copied to
`results/study/<task>/<arm>/seed<k>/`, with the test-time evaluations of its best model
that the paper's tables need (`experiments.paper.evaluate_one`: `eval_best.json`, and for
`ours` `dropout.json` and `selfteach.json`; `--eval-episodes 0` skips them). `evaluate`
writes them for finished units that lack them, from their checkpoints in `runs/study`.
`run` skips every unit whose `unit.json` exists, so the same command continues a grid
on any machine that has the committed files.
`report` reads only those files: it rebuilds the study's tables without training.

The grid (arms, stages, tasks, schedule) is `experiments/study_grid.py`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from experiments import cli
from experiments.paper import Args as PaperArgs
from experiments.paper import check_evaluation, collect_if_missing, evaluate_one, parse_list
from experiments.study_grid import ARMS, SCHEDULE, STAGES, TASKS
from sgrl import agents, allocator
from sgrl.config import Config, ConfigError, head, preset, resolve
from sgrl.tasks import TASK_NAMES

ROOT, RESULTS = Path("runs/study"), Path("results/study")
UNIT_FILES = ("config.json", "metrics.jsonl")


@dataclass(frozen=True)
class Args:
    """Run (or resume) the study's units, or rebuild its report from the committed files."""

    command: tyro.conf.Positional[str] = "run"
    """`run` (train the missing units of a stage, then report), `evaluate` (write the
    missing evaluations of a stage's finished units, then report) or `report`."""
    stage: str = "screen"
    """`screen` (seeds 0-2), `dev` (3-9), `confirm` (10-19) or `final` (100-109, only
    after the method's freeze: `experiments.final`)."""
    tasks: str = ",".join(TASKS)
    """Comma-separated tasks (the study's two by default; any of the five, or `all`)."""
    arms: str = "all"
    """Comma-separated arm names (`ARMS`), or `all`."""
    seeds: str = ""
    """Seeds to run instead of the stage's, e.g. `0,1,2`."""
    max_units: int = 0
    """Stop after this many units (0: all of them)."""
    results: str = str(RESULTS)
    """Where finished units' files are (and `report` reads them)."""
    root: str = str(ROOT)
    """Where units train (their checkpoints): <root>/<task>/<arm>/seed<k>."""
    preset: str = "cpu"
    """The preset under `SCHEDULE` (`smoke` makes a seconds-long unit, for tests)."""
    expert_dir: str = "data/experts"
    """Where the scripted expert datasets are (<task>-paper-scripted.npz; collected when
    missing). Every arm of a task reads the same file."""
    out: str = "results"
    """Where study.md, study.json and the plots go."""
    eval_episodes: int = 100
    """Test episodes of each finished unit's best model (Table 1) and, for `ours`, of its
    memory dropout and self-taught policy (Table 2); 0 skips these evaluations."""
    selfteach_steps: int = PaperArgs.selfteach_steps
    """Cross-entropy updates of self-teaching (`ours` units; `make paper`'s default)."""
    selfteach_states: int = PaperArgs.selfteach_states
    """Last training states self-teaching labels and trains on."""


def unit_config(task: str, arm: str, seed: int, root: Path = ROOT, base: str = "cpu",
                expert_dir: Path = Path("data/experts")) -> Config:
    """The resolved config of one unit (`base`: the preset under `SCHEDULE`; the study's
    units use `cpu`, the tests `smoke`, whose own epochs stand)."""
    schedule = SCHEDULE if base == "cpu" else {}
    cfg = dataclasses.replace(
        preset(base), task=task, agent=arm, seeds=1, seed=seed, plot=False,
        run_dir=str(Path(root) / task / arm / f"seed{seed}"),
        expert=str(Path(expert_dir) / f"{task}-paper-scripted.npz"), **schedule)
    return resolve(cfg)


def unit_dir(results: Path, task: str, arm: str, seed: int) -> Path:
    return results / task / arm / f"seed{seed}"


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "sgrl"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) ticks of all CPUs since boot, from Linux's /proc/stat; None elsewhere."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def _cpu_name() -> str | None:
    """The first CPU's model as Linux's /proc/cpuinfo names it, with its family and model
    numbers (a VM's name can be as bare as "AMD EPYC"); None elsewhere."""
    try:
        text = Path("/proc/cpuinfo").read_text().split("\n\n", 1)[0]
    except OSError:
        return None
    info = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    info = {k.strip(): v.strip() for k, v in info.items()}
    if "model name" not in info:
        return None
    return (f"{info['model name']} (family {info.get('cpu family', '?')}, "
            f"model {info.get('model', '?')})")


def _host_times(start_ticks, start_cpu: float, wall_s: float) -> dict:
    """What the machine gave a unit (`study_grid` reports the unit-to-unit variance): the
    CPU's name, the memory allocator (`sgrl.allocator`: glibc's malloc makes an update
    page-fault its buffers in again), this process's CPU seconds per wall second (its
    threads, not ViZDoom's engine processes), and the share of all CPU time that the
    hypervisor gave to other guests (steal) while it ran. The name and the steal share are
    None where Linux's /proc files are not there."""
    end = _cpu_ticks()
    steal = None
    if start_ticks and end and end[1] > start_ticks[1]:
        steal = round((end[0] - start_ticks[0]) / (end[1] - start_ticks[1]), 4)
    return {"cpu": _cpu_name(), "allocator": allocator.active(),
            "cpu_per_wall": round((time.process_time() - start_cpu) / max(wall_s, 1e-9), 3),
            "steal_frac": steal}


def _copy(cfg: Config, arm: str, results: Path, names) -> Path:
    dest = unit_dir(results, cfg.task, arm, cfg.seed)
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy2(Path(cfg.run_dir) / name, dest / name)
    return dest


def run_unit(cfg: Config, arm: str, results: Path, eval_episodes: int,
             selfteach: tuple[int, int]) -> None:
    """Trains (or resumes) one unit, evaluates its best model (and self-teaches on
    `selfteach`'s (states, steps)), and copies its small files to `results`."""
    from sgrl.train import train

    start, start_cpu, start_ticks = time.perf_counter(), time.process_time(), _cpu_ticks()
    commit = _commit()  # the code it trains on, whatever the checkout holds when it ends
    train(cfg)
    evaluated = evaluate_one(cfg, eval_episodes, *selfteach) if eval_episodes else []
    dest = _copy(cfg, arm, results, (*UNIT_FILES, *evaluated))
    expert = Path(cfg.expert)
    info = {"task": cfg.task, "arm": arm, "seed": cfg.seed, "commit": commit,
            "expert": str(expert), "expert_sha256": _sha256(expert) if expert.exists() else None,
            "wall_s_this_call": round(wall := time.perf_counter() - start, 1),
            **_host_times(start_ticks, start_cpu, wall)}
    (dest / "unit.json").write_text(json.dumps(info, indent=1) + "\n")  # last: marks it done


def evaluate_unit(cfg: Config, arm: str, results: Path, eval_episodes: int,
                  selfteach: tuple[int, int]) -> bool:
    """Writes a finished unit's missing evaluations from its checkpoints; False when the
    unit's run directory is not on this machine (its files in `results` are all there is)."""
    if not (Path(cfg.run_dir) / "checkpoints").is_dir():
        return False
    dest = _copy(cfg, arm, results, evaluate_one(cfg, eval_episodes, *selfteach))
    info = json.loads((dest / "unit.json").read_text())
    info["eval_commit"] = _commit()  # the training commit stays `commit`
    (dest / "unit.json").write_text(json.dumps(info, indent=1) + "\n")
    return True


def _units(args: Args) -> tuple[list[tuple[str, str, int]], dict, Path]:
    """The stage's (task, arm, seed) units as `args` selects them and their configs, all
    checked before any work; and the results directory."""
    tasks = parse_list(args.tasks, TASK_NAMES, "task")
    arms = parse_list(args.arms, ARMS, "arm")
    if args.stage not in STAGES:
        raise ConfigError(f"unknown stage {args.stage!r}; choose from {', '.join(STAGES)}")
    check_evaluation(args.eval_episodes, args.selfteach_states, args.selfteach_steps)
    try:
        seeds = ([int(s) for s in args.seeds.split(",")] if args.seeds
                 else list(STAGES[args.stage]))
    except ValueError:
        raise ConfigError(f"--seeds must be comma-separated integers, got {args.seeds!r}") from None
    if args.stage == "final" or any(s in STAGES["final"] for s in seeds):
        if args.arms == "all":  # the final stage's grid is the frozen one
            from experiments.study_grid import FREEZE

            arms = list(_final_arms(FREEZE)) if FREEZE else arms
        _check_final(arms)
    units = [(t, a, s) for t in tasks for s in seeds for a in arms]
    configs = {u: unit_config(*u, root=Path(args.root), base=args.preset,
                              expert_dir=Path(args.expert_dir)) for u in units}
    return units, configs, Path(args.results)


def _final_arms(freeze: dict) -> tuple[str, ...]:
    """`dqn`, the frozen method and the secondary arms, in the order units run."""
    return ("dqn", freeze["method"], *freeze.get("secondary", ()))


def _check_final(arms) -> None:
    """The final stage's seeds run only the frozen grid's arms, and only after the freeze
    (`experiments.study_grid.FREEZE`)."""
    from experiments.study_grid import FREEZE

    if FREEZE is None:
        raise ConfigError("the final stage (seeds 100–109) runs only after the method's "
                          "freeze: set experiments.study_grid.FREEZE in a commit of its own first "
                          "(docs/method.md, \"Development and the final test\")")
    allowed = _final_arms(FREEZE)
    if extra := [a for a in arms if a not in allowed]:
        raise ConfigError(f"the final stage runs only the frozen arms ({', '.join(allowed)}); "
                          f"not {', '.join(extra)}")


def run(args: Args) -> int:
    units, configs, results = _units(args)
    todo = [u for u in units if not (unit_dir(results, *u) / "unit.json").exists()]
    print(f"[study] {args.stage}: {len(units) - len(todo)} of {len(units)} units done, "
          f"{len(todo)} to run", flush=True)
    for n, (task, arm, seed) in enumerate(todo[:args.max_units or None]):
        cfg = configs[(task, arm, seed)]
        if "expert_states" in agents.needs(head(cfg.agent), cfg):
            collect_if_missing(Path(cfg.expert), task)
        print(f"[study] unit {n + 1}/{len(todo)}: {task} {arm} seed {seed}", flush=True)
        run_unit(cfg, arm, results, args.eval_episodes,
                 (args.selfteach_states, args.selfteach_steps))
    return 0


def evaluate(args: Args) -> int:
    units, configs, results = _units(args)
    done = [u for u in units if (unit_dir(results, *u) / "unit.json").exists()]
    todo = [u for u in done if args.eval_episodes
            and not (unit_dir(results, *u) / "eval_best.json").exists()]
    print(f"[study] {args.stage}: {len(todo)} of {len(done)} finished units lack their "
          "evaluations", flush=True)
    for u in todo[:args.max_units or None]:
        if not evaluate_unit(configs[u], u[1], results, args.eval_episodes,
                             (args.selfteach_states, args.selfteach_steps)):
            print(f"[study] {' '.join(map(str, u))}: no checkpoints in {configs[u].run_dir}; "
                  "skipped", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv, prog="make study")

    def body():
        commands = {"run": run, "evaluate": evaluate, "report": lambda args: 0}
        if args.command not in commands:
            raise ConfigError(f"unknown command {args.command!r}; choose run, evaluate or "
                              "report")
        commands[args.command](args)
        from experiments import study_report  # scipy: imported once the units are done

        study_report.write(Path(args.results), Path(args.out))

    return cli.exit_status(body)


if __name__ == "__main__":
    sys.exit(main())
