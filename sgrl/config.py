"""Run configuration: one frozen dataclass, three presets, task defaults filled by `resolve`.

Fields left `None` take the task's value from the paper's protocol (docs/design.md,
"Protocol"); `resolve` fills them so that `config.json` records every number a
run used. Command-line overrides come from tyro (`python -m sgrl.train cpu --task
corridor --seeds 5`); see `experiments/exp.py`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from sgrl import agents
from sgrl.agents import REGISTRY
from sgrl.choices import (
    BACKENDS,
    GUIDANCE_SCALES,
    GUIDANCE_SPACES,
    IMITATION_SCALES,
    IMITATION_TRUSTS,
    IMITATIONS,
    PHI_NORMS,
    SHAPINGS,
    SIMILARITIES,
    SUBGOALS,
    TPG_RETURNS,
    Method,
)

AGENTS = agents.AGENTS
"""Every `--agent` name (the registry, `sgrl.agents.REGISTRY`)."""
PRESETS = ("paper", "cpu", "smoke")

# The paper's per-task learning rates and the choices docs/design.md fills in where it is silent.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    "basic": dict(lr=1e-3, target_period=300, replay_capacity=10_000),
    "corridor": dict(lr=5e-4, target_period=1000, replay_capacity=30_000),
    "defend_center": dict(lr=1e-3, target_period=1000, replay_capacity=10_000),
    "health": dict(lr=5e-4, target_period=1000, replay_capacity=10_000),
    "predict_position": dict(lr=3e-4, target_period=1000, replay_capacity=10_000),
}


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the field and the fix."""


@dataclass(frozen=True)
class Config(Method):
    """One training run (all seeds of it): the method's choices (`sgrl.choices.Method`,
    defined once there) and everything about the run."""

    preset: str = "paper"
    """Which preset this config started from (paper, cpu, smoke); recorded, not read."""
    task: str = "basic"
    """basic, corridor, defend_center, health or predict_position (paper names work too)."""
    profile: str = "paper"
    """Environment settings: `paper` (gym-doom 2017) or `vizdoom` (stock scenario files)."""
    agent: str = "ours"
    """An entry of the agent registry (`sgrl.agents.REGISTRY`: ours, dqn, lfd, sgrl's
    method dqfd-idm, and every arm of the study); it fixes the fields it names."""
    seeds: int = 1
    """Number of independent runs trained together (a leading [S] axis everywhere)."""
    seed: int = 0
    """Seed i of the sweep is the run with seed `seed + i`, whatever `seeds` is."""
    epochs: int = 700
    """Epochs to train."""
    steps_per_epoch: int = 200
    """Environment steps per epoch (per seed, all its environments together)."""
    update_every: int = 1
    """Environment steps per update (1: one update per step, the paper's protocol)."""
    envs_per_seed: int = 1
    """ViZDoom environments per seed, stepped in parallel (docs/scale.md). Each is
    a replay stream of replay_capacity / k slots; steps_per_epoch and update_every count
    the steps of all k, so k changes how experience is gathered, not how much."""
    batch_size: int = 64
    """Transitions per update and seed."""
    lr: float | None = None
    """Adam learning rate (None: the task's, from the paper)."""
    target_period: int | None = None
    """Updates between target-network syncs (None: 300 for basic, else 1000)."""
    replay_capacity: int | None = None
    """Transitions kept per seed (None: 30k for corridor, else 10k)."""
    eps_start: float = 1.0
    """Exploration rate of the first epoch."""
    eps_decay: float = 0.95
    """Multiplier of the exploration rate per epoch."""
    eps_min: float = 0.05
    """Floor of the exploration rate."""
    eval_episodes: int = 10
    """Evaluation episodes per seed at the end of each epoch."""
    eval_epsilon: float = 0.05
    """Exploration rate during evaluation."""
    memory_refresh: int | None = None
    """Updates between re-encodings of the expert memory (0: once per epoch; 1: exact,
    every update). None: 1 on a GPU, where a refresh is cheap, else 0."""
    memory_keep: float = 1.0
    """Fraction of expert pairs kept (ours-half-data sets 0.5)."""
    pixel_dim: int = 32
    """Principal components of the expert frames that `--similarity pixels` searches in."""
    expert: str = ""
    """Expert dataset file ('' means data/experts/<task>-<profile>-scripted.npz)."""
    timeout: int | None = None
    """Override of the task's episode timeout in tics (None: the task's)."""
    checkpoint_every: int = 1
    """Epochs between checkpoints."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""
    run_dir: str = ""
    """Run directory ('' means runs/<task>-<agent>-<preset>); the same command resumes it."""
    engine_timeout: float = 60.0
    """Seconds a ViZDoom engine may take to answer one call before it is restarted (a hang)."""
    devices: int = 0
    """Devices the seeds are sharded over (0: as many as divide --seeds; see README,
    "Scale-out"). Several processes (jax.distributed) always use all devices."""
    nan_policy: str = "stop"
    """What a non-finite loss or parameter does: `stop` the run, or `skip` the update."""
    kernels: str = "auto"
    """How the learner's functions are computed (`sgrl.choices.BACKENDS`): `native`
    (sgrl's C++ kernels), `seed` (XLA's convolutions once per seed), `xla` (the reference)
    or `auto` (native where built, else seed). The same method in each; the run log names
    the one it ran."""
    plot: bool = True
    """Refresh curves.png at each epoch's end."""

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)


def preset(name: str) -> Config:
    """The named preset (README, "Presets")."""
    if name == "paper":
        return Config(preset="paper")
    if name == "cpu":
        # Chosen by measurement on 2 cores (docs/experiments.md).
        return Config(preset="cpu", epochs=40, update_every=2, eps_decay=0.9, eval_episodes=5)
    if name == "smoke":
        return Config(preset="smoke", epochs=2, steps_per_epoch=24, batch_size=8,
                      replay_capacity=256, target_period=10, eval_episodes=1, timeout=60,
                      plot=True)
    raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")


def resolve(cfg: Config, backend: str | None = None) -> Config:
    """Fills the task defaults and checks every field; raises ConfigError naming the fix.

    Pure: it starts no JAX runtime. The one default that depends on the machine,
    `memory_refresh`, is filled only when the caller names the `backend` ("cpu", "gpu",
    …; `sgrl.train.train` does, after it has started the runtime); otherwise it stays
    None, which means the same.
    """
    from sgrl.tasks import get_task  # pure data; imported here to keep config light

    try:
        task = get_task(cfg.task, cfg.profile)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        agents.get(cfg.agent)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    defaults = TASK_DEFAULTS[task.name]
    filled = {k: (defaults[k] if getattr(cfg, k) is None else getattr(cfg, k))
              for k in defaults}
    if cfg.memory_refresh is None and backend is not None:
        filled["memory_refresh"] = 1 if backend == "gpu" else 0
    filled.update(REGISTRY[cfg.agent].overrides)
    run_dir = cfg.run_dir or f"runs/{task.name}-{cfg.agent}-{cfg.preset}"
    expert = cfg.expert or f"data/experts/{task.name}-{cfg.profile}-scripted.npz"
    out = dataclasses.replace(cfg, task=task.name, run_dir=run_dir, expert=expert, **filled)
    _check(out)
    return out


def head(agent: str) -> str:
    """The learner's head of an agent (`sgrl.agents.HEADS`)."""
    return REGISTRY[agent].head


def _check(cfg: Config) -> None:
    rules = [
        (cfg.seeds >= 1, "seeds", "must be >= 1"),
        (cfg.epochs >= 1, "epochs", "must be >= 1"),
        (cfg.steps_per_epoch >= 1, "steps_per_epoch", "must be >= 1"),
        (cfg.update_every >= 1, "update_every", "must be >= 1"),
        (cfg.batch_size >= 1, "batch_size", "must be >= 1"),
        (cfg.lr is not None and cfg.lr > 0, "lr", "must be > 0"),
        (0 <= cfg.gamma <= 1, "gamma", "must lie in [0, 1]"),
        (cfg.n_step >= 1, "n_step", "must be >= 1"),
        (cfg.beta >= 0, "beta", "must be >= 0"),
        (cfg.target_period is not None and cfg.target_period >= 1, "target_period",
         "must be >= 1"),
        (cfg.replay_capacity is not None and cfg.replay_capacity > cfg.n_step + 1,
         "replay_capacity", f"must exceed n_step + 1 = {cfg.n_step + 1}"),
        (cfg.replay_capacity is not None and cfg.batch_size <= cfg.replay_capacity,
         "batch_size", f"must not exceed replay_capacity ({cfg.replay_capacity})"),
        (0 <= cfg.eps_min <= cfg.eps_start <= 1, "eps_start/eps_min",
         "need 0 <= eps_min <= eps_start <= 1"),
        (0 < cfg.eps_decay <= 1, "eps_decay", "must lie in (0, 1]"),
        (cfg.eval_episodes >= 1, "eval_episodes", "must be >= 1"),
        (0 <= cfg.eval_epsilon <= 1, "eval_epsilon", "must lie in [0, 1]"),
        (cfg.devices >= 0, "devices", "must be >= 0 (0: automatic)"),
        (cfg.envs_per_seed >= 1, "envs_per_seed", "must be >= 1"),
        (cfg.envs_per_seed < 1 or cfg.steps_per_epoch % cfg.envs_per_seed == 0,
         "steps_per_epoch", f"must be a multiple of --envs-per-seed {cfg.envs_per_seed}"),
        (cfg.envs_per_seed < 1 or cfg.replay_capacity is None
         or (cfg.replay_capacity % cfg.envs_per_seed == 0
             and cfg.replay_capacity // cfg.envs_per_seed > cfg.n_step + 1),
         "replay_capacity", f"must be a multiple of --envs-per-seed {cfg.envs_per_seed} "
         f"with more than n_step + 1 = {cfg.n_step + 1} slots per environment"),
        (cfg.memory_refresh is None or cfg.memory_refresh >= 0, "memory_refresh",
         "must be >= 0 (0: once per epoch)"),
        (0 < cfg.memory_keep <= 1, "memory_keep", "must lie in (0, 1]"),
        (cfg.top_k >= 1, "top_k", "must be >= 1"),
        (cfg.similarity in SIMILARITIES, "similarity", f"must be one of {SIMILARITIES}"),
        (cfg.pixel_dim >= 1, "pixel_dim", "must be >= 1"),
        (cfg.subgoal in SUBGOALS, "subgoal", f"must be one of {SUBGOALS}"),
        (cfg.tpg_return in TPG_RETURNS, "tpg_return", f"must be one of {TPG_RETURNS}"),
        (cfg.guidance_scale in GUIDANCE_SCALES, "guidance_scale",
         f"must be one of {GUIDANCE_SCALES}"),
        (cfg.guidance_space in GUIDANCE_SPACES, "guidance_space",
         f"must be one of {GUIDANCE_SPACES}"),
        (min(cfg.hidden, cfg.key_dim, cfg.value_dim) >= 1, "hidden/key_dim/value_dim",
         "must be >= 1"),
        (cfg.tpg_weight >= 0, "tpg_weight", "must be >= 0"),
        (cfg.imitation in IMITATIONS, "imitation", f"must be one of {IMITATIONS}"),
        (cfg.imitation == "none" or head(cfg.agent) == "q", "imitation",
         f"{cfg.imitation!r} needs an agent with a Q head (--agent dqfd-idm, or dqn)"),
        (cfg.imitation_weight >= 0, "imitation_weight", "must be >= 0"),
        (cfg.imitation_decay >= 0, "imitation_decay",
         "must be >= 0 updates (0 keeps the imitation weight constant)"),
        (cfg.idm_frames in (2, 3), "idm_frames", "must be 2 or 3"),
        (cfg.idm_frames == 2 or cfg.n_step >= 2, "idm_frames",
         "3 needs n_step >= 2 (the replay window tells whether s_{t+2} exists)"),
        (cfg.margin >= 0, "margin", "must be >= 0"),
        (0 <= cfg.imitation_gate < 1, "imitation_gate",
         "must lie in [0, 1) (0: every labelled expert state is imitated)"),
        (cfg.imitation_gate == 0 or cfg.imitation == "idm", "imitation_gate",
         "gates the inverse model's imitation: it needs --imitation idm (--agent beyond-idm)"),
        (cfg.imitation_scale in IMITATION_SCALES, "imitation_scale",
         f"must be one of {IMITATION_SCALES}"),
        (cfg.imitation_trust in IMITATION_TRUSTS, "imitation_trust",
         f"must be one of {IMITATION_TRUSTS}"),
        (cfg.imitation_trust == "none" or cfg.imitation == "idm", "imitation_trust",
         "weighs the inverse model's imitation: it needs --imitation idm (--agent dqfd-idm)"),
        (0 < cfg.imitation_pairs <= 1, "imitation_pairs",
         "must lie in (0, 1] (a fraction of --batch-size)"),
        (cfg.value_filter >= 0, "value_filter", "must be >= 0 (0: off)"),
        (cfg.value_filter == 0 or cfg.imitation == "idm", "value_filter",
         "filters the inverse model's imitation: it needs --imitation idm (--agent dqfd-idm)"),
        (0 <= cfg.label_confidence < 1, "label_confidence",
         "must lie in [0, 1) (0: every labelled expert state is imitated)"),
        (cfg.label_confidence == 0 or cfg.imitation == "idm", "label_confidence",
         "filters the inverse model's labels: it needs --imitation idm (--agent dqfd-idm)"),
        (cfg.phi_norm in PHI_NORMS, "phi_norm", f"must be one of {PHI_NORMS}"),
        (cfg.shaping in SHAPINGS, "shaping", f"must be one of {SHAPINGS}"),
        (cfg.shaping == "none" or head(cfg.agent) == "q", "shaping",
         f"{cfg.shaping!r} needs an agent with a Q head (--agent beyond-disc, or dqn)"),
        (cfg.shaping_weight >= 0, "shaping_weight", "must be >= 0"),
        (cfg.huber_delta is None or cfg.huber_delta > 0, "huber_delta",
         "must be > 0 (or None for the squared loss)"),
        (cfg.timeout is None or cfg.timeout >= 4, "timeout", "must be >= 4 tics"),
        (cfg.checkpoint_every >= 1, "checkpoint_every", "must be >= 1"),
        (cfg.keep_checkpoints >= 2, "keep_checkpoints",
         "must be >= 2 (a corrupted latest checkpoint falls back to the one before)"),
        (cfg.nan_policy in ("stop", "skip"), "nan_policy", "must be 'stop' or 'skip'"),
        (cfg.kernels in BACKENDS, "kernels", f"must be one of {BACKENDS}"),
        (cfg.engine_timeout > 0, "engine_timeout", "must be > 0 seconds"),
    ]
    bad = [f"--{name.replace('_', '-')} {why}" for ok, name, why in rules if not ok]
    if bad:
        raise ConfigError("invalid configuration: " + "; ".join(bad))
