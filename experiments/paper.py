"""`make paper`: the paper's comparison for one task or all five, resumable.

    python -m experiments.paper --tasks basic --seeds 3 --preset cpu [--agents ours,dqn]
    python -m experiments.paper --tasks all --seeds 5 --preset paper

For each task: (1) the scripted expert dataset is collected if it is missing;
(2) each agent is trained with `sgrl.train.train` in its own run directory
`<root>/<preset>/<task>/<agent>` — the same command continues unfinished runs, and a
finished one is skipped after reading its `metrics.jsonl`; (3) the test-time
evaluations the tables need are written into each run directory as JSON:
`eval_best.json` (Table 1: each seed's best model over `--eval-episodes` episodes,
every agent), and for `ours` `dropout.json` (Table 2: 100/50/10% of the memory)
and `selfteach.json` (Table 2: the self-taught μ without memory). Each is
recomputed only when its checkpoint or settings changed. Then `make report`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from sgrl.config import AGENTS, Config, ConfigError, preset, resolve
from sgrl.tasks import TASK_NAMES

PAPER_AGENTS = ("dqn", "lfd", "ours", "ours-no-guidance", "ours-half-data")


@dataclass(frozen=True)
class Args:
    """Train the paper's agents on tasks and write the evaluations its tables need."""

    tasks: str = "basic"
    """A task, a comma-separated list, or `all`."""
    seeds: int = 1
    """Seeds per agent (trained together in one process)."""
    envs_per_seed: int = 1
    """Training environments per seed, stepped in lockstep (docs/scale.md)."""
    preset: str = "cpu"
    """Training preset: paper (700 epochs), cpu (40) or smoke."""
    agents: str = ",".join(PAPER_AGENTS)
    """Comma-separated agents to train, in this order."""
    root: str = "runs/paper"
    """Run directories are <root>/<preset>/<task>/<agent>."""
    profile: str = "paper"
    """Environment settings profile."""
    expert_dir: str = "data/experts"
    """Where the scripted expert datasets are (collected here when missing)."""
    epochs: int | None = None
    """Override the preset's number of epochs."""
    eval_episodes: int = 100
    """Test episodes per seed for Table 1, the memory dropout and self-teaching (0 skips
    these evaluations, as `--no-evaluate` does)."""
    selfteach_steps: int = 1000
    """Cross-entropy updates of self-teaching."""
    selfteach_states: int = 10_000
    """Last training states self-teaching labels and trains on."""
    evaluate: bool = True
    """Write eval_best.json / dropout.json / selfteach.json after training."""
    plot: bool = True
    """Refresh each run's curves.png during training."""


def parse_list(text: str, valid: tuple[str, ...], what: str) -> list[str]:
    """`"a,b"` -> ["a", "b"] (`all` -> every valid name); unknown names raise ConfigError."""
    names = list(valid) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ConfigError(f"unknown {what} {bad or text!r}; choose from {', '.join(valid)}"
                          " or all")
    return names


def check_evaluation(eval_episodes: int, selfteach_states: int, selfteach_steps: int) -> None:
    """Refuses evaluation settings with a ConfigError before any training, not after it."""
    if eval_episodes < 0:
        raise ConfigError(f"--eval-episodes must be >= 0, got {eval_episodes}")
    for flag, value in (("--selfteach-states", selfteach_states),
                        ("--selfteach-steps", selfteach_steps)):
        if value < 1:
            raise ConfigError(f"{flag} must be >= 1, got {value}")


def run_config(args: Args, task: str, agent: str, expert: Path) -> Config:
    """The resolved config of one (task, agent) run."""
    base = preset(args.preset)
    over = dict(task=task, agent=agent, seeds=args.seeds, envs_per_seed=args.envs_per_seed,
                profile=args.profile,
                expert=str(expert), plot=args.plot,
                run_dir=str(Path(args.root) / args.preset / task / agent))
    if args.epochs is not None:
        over["epochs"] = args.epochs
    return resolve(dataclasses.replace(base, **over))


def is_finished(cfg: Config) -> bool:
    """True when every seed of the run has logged its last epoch (no engine is started)."""
    from sgrl.logs import read_metrics

    lines = read_metrics(Path(cfg.run_dir) / "metrics.jsonl")
    done = {m["seed"] for m in lines if m["epoch"] == cfg.epochs - 1}
    return done >= {cfg.seed + i for i in range(cfg.seeds)}


def expert_path(args: Args, task: str) -> Path:
    """Where the task's scripted dataset is (or will be collected)."""
    return Path(args.expert_dir) / f"{task}-{args.profile}-scripted.npz"


def ensure_expert(args: Args, task: str) -> Path:
    """The task's scripted dataset, collected first if it is missing."""
    return collect_if_missing(expert_path(args, task), task, args.profile)


def collect_if_missing(path: Path, task: str, profile: str = "paper") -> Path:
    """`path`, the scripted expert dataset of (task, profile), collected if it is missing."""
    from sgrl import experts

    if not path.exists():
        print(f"[{task}] collecting the scripted expert dataset -> {path}", flush=True)
        experts.run(experts.Args(task=task, profile=profile, expert="scripted", out=path))
    return path


def train_one(cfg: Config) -> None:
    """Trains (or resumes) one run; a finished run is skipped."""
    from sgrl.train import train

    if is_finished(cfg):
        print(f"[{cfg.task}] {cfg.agent}: finished ({cfg.epochs} epochs) in {cfg.run_dir}",
              flush=True)
        return
    print(f"[{cfg.task}] {cfg.agent}: training {cfg.seeds} seed(s), {cfg.epochs} epochs -> "
          f"{cfg.run_dir}", flush=True)
    start = time.perf_counter()
    train(cfg)
    print(f"[{cfg.task}] {cfg.agent}: trained in {time.perf_counter() - start:.0f} s",
          flush=True)


def evaluate_one(cfg: Config, episodes: int = 100, selfteach_states: int = 10_000,
                 selfteach_steps: int = 1000) -> list[str]:
    """Writes the run's eval_best.json (Table 1), and for an agent with the expert memory
    (the factorized head: `ours` and its variants) its dropout.json and selfteach.json
    (Table 2); returns the names of the files it wrote or found current."""
    from sgrl import evaluation, selfteach
    from sgrl import learner as L
    from sgrl.runs import load_trained

    start = time.perf_counter()
    trained = load_trained(cfg.run_dir)
    best = evaluation.best_scores(cfg.run_dir, episodes, trained=trained)
    msg = f"best model {best['mean']:.2f} ± {best['stderr']:.2f}"
    written = [evaluation.BEST_FILE]
    if "memory" in L.needs(trained.lcfg):
        drop = evaluation.memory_dropout(cfg.run_dir, episodes, trained=trained)
        msg += ", memory " + ", ".join(f"{float(k):.0%} {v['mean']:.2f}"
                                       for k, v in drop["keeps"].items())
        scfg = selfteach.SelfTeachConfig(states=selfteach_states, steps=selfteach_steps)
        st = selfteach.self_teach(cfg.run_dir, scfg, episodes, trained=trained)
        msg += f", self-taught {st['mean']:.2f} (agreement {min(st['agreement']):.3f}+)"
        written += [evaluation.DROPOUT_FILE, selfteach.RESULT_FILE]
    print(f"[{cfg.task}] {cfg.agent}: {msg} over {episodes} episodes per seed "
          f"[{time.perf_counter() - start:.0f} s]", flush=True)
    return written


def main(argv: list[str] | None = None) -> int:
    import tyro

    from experiments import cli

    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv, prog="make paper")

    def body():
        tasks = parse_list(args.tasks, TASK_NAMES, "task")
        agents = parse_list(args.agents, AGENTS, "agent")
        preset(args.preset)  # refuse an unknown preset or bad settings before any work
        check_evaluation(args.eval_episodes, args.selfteach_states, args.selfteach_steps)
        for task in tasks:
            for agent in agents:
                run_config(args, task, agent, expert_path(args, task))
        for task in tasks:
            configs = [run_config(args, task, agent, ensure_expert(args, task))
                       for agent in agents]
            for cfg in configs:
                train_one(cfg)
            if args.evaluate and args.eval_episodes:
                for cfg in configs:
                    evaluate_one(cfg, args.eval_episodes, args.selfteach_states,
                                 args.selfteach_steps)

    status = cli.exit_status(body)
    if status == 0:
        print(f"done: `make report ARGS='--runs {Path(args.root) / args.preset}'` builds the "
              "tables and curves", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
