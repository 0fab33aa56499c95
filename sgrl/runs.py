"""A run directory's parts that outlive the trainer: its learner config, its expert
memory, its replay (`make_replay`, `load_replay`) and its trained models
(`load_trained`), for evaluation, self-teaching, trained experts and the probes, which
read a run without importing the training loop.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import agents, datasets, kernels, seeding, subgoals
from sgrl import learner as L
from sgrl.checkpoint import Checkpointer
from sgrl.choices import Method
from sgrl.compiled import make_refresh_seeds
from sgrl.config import Config, ConfigError, head
from sgrl.replay import Replay
from sgrl.tasks import get_task


class RunError(RuntimeError):
    """The run cannot start or continue; the message says why and what to do."""


# What `Config` hands the learner by name: the method's choices (`sgrl.choices.Method`,
# which both inherit) and the task's learning rate and target period.
LEARNER_FIELDS = (*(f.name for f in dataclasses.fields(Method)), "lr", "target_period")


def kernels_backend(cfg: Config) -> L.Backend:
    """The learner's backend that ``cfg.kernels`` resolves to on this machine.

    Raises:
      ConfigError: ``--kernels native`` where sgrl's native kernels are not built.
    """
    try:
        return kernels.backend(cfg.kernels)
    except ValueError as e:
        raise ConfigError(f"--kernels {cfg.kernels}: {e}") from None


def learner_config(cfg: Config, num_actions: int) -> L.LearnerConfig:
    """The learner's config of a run, on the backend ``kernels_backend(cfg)``.

    Raises:
      ConfigError: ``--imitation-gate`` at or below 1/`num_actions` (this task's).
    """
    if 0 < cfg.imitation_gate <= 1 / num_actions:
        raise ConfigError(f"--imitation-gate {cfg.imitation_gate} must exceed 1/{num_actions}, "
                          f"one over {cfg.task}'s action count (a uniform cloning head would "
                          "leave every expert state out); pass a larger gate, or 0 for none")
    return L.LearnerConfig(head=head(cfg.agent), num_actions=num_actions,
                           backend=kernels_backend(cfg),
                           **{name: getattr(cfg, name) for name in LEARNER_FIELDS})


def make_replay(cfg: Config, seeds: list[int] | None = None,
                obs_shape: tuple[int, ...] = (80, 80, 1)) -> Replay:
    """The replay of ``seeds`` (default: all of the run's), ``cfg.envs_per_seed`` streams
    each: training fills it, and ``load_replay`` restores a checkpoint's arrays into its
    shapes. s_{t+2} is gathered where the learner reads it (``idm_frames = 3``)."""
    seeds = [cfg.seed + i for i in range(cfg.seeds)] if seeds is None else seeds
    return Replay(len(seeds), cfg.replay_capacity, obs_shape, cfg.n_step, seeds,
                  cfg.envs_per_seed, with_tp2=cfg.imitation == "idm" and cfg.idm_frames == 3)


def load_replay(run_dir: str | os.PathLike, trained: Trained) -> dict[str, np.ndarray]:
    """The replay arrays (``Replay.state_dict``) of the checkpoint ``trained`` was loaded
    from."""
    import orbax.checkpoint as ocp

    abstract = make_replay(trained.cfg).state_dict()
    ckpt = Checkpointer(run_dir, trained.cfg.keep_checkpoints)
    try:
        out = ckpt.manager.restore(trained.step, args=ocp.args.Composite(
            replay=ocp.args.StandardRestore(abstract)))
    finally:
        ckpt.close()
    return {k: np.asarray(v) for k, v in out["replay"].items()}


def load_memory(cfg: Config, seeds: list[int]) -> tuple[subgoals.Memory, np.ndarray | None]:
    """The [S]-seeded expert memory, and the expert's actions where the agent needs them
    (behaviour cloning; else None).

    An agent that needs no expert states (`dqn`, unless `imitation` or `shaping` asks
    for them; `sgrl.agents.needs`) reads no expert data: it gets a one-pair, fully masked
    memory.
    """
    S = len(seeds)
    need = agents.needs(head(cfg.agent), cfg)
    if "expert_states" not in need:
        memory = subgoals.make_memory(np.zeros((1, 80, 80, 1), np.uint8), np.zeros((1, 2)),
                                      mask=np.zeros(1, bool), hidden=cfg.hidden)
        return subgoals.broadcast_seeds(memory, S), None
    if not Path(cfg.expert).exists():
        raise RunError(f"expert dataset {cfg.expert} does not exist: make it with "
                       f"`make expert TASK={cfg.task}` (or pass --expert PATH)")
    states = datasets.load_states(cfg.expert, task=cfg.task, profile=cfg.profile)
    if cfg.top_k > len(states.pairs):
        raise ConfigError(f"--top-k {cfg.top_k} exceeds the {len(states.pairs)} pairs of "
                          f"{cfg.expert}; lower it or collect more expert data")
    pixel_dim = cfg.pixel_dim if "pixels" in (cfg.similarity, cfg.guidance_space) else 0
    memory = subgoals.make_memory(states.frames, states.pairs, hidden=cfg.hidden,
                                  pixel_dim=pixel_dim)
    memory = subgoals.broadcast_seeds(memory, S)
    if cfg.memory_keep < 1:
        # Each seed drops its own pairs, once, before learning starts (ours-half-data).
        keep = np.stack([seeding.rng(s, seeding.DROP_PAIRS)
                         .random(len(states.pairs)) < cfg.memory_keep for s in seeds])
        memory = memory.replace(mask=memory.mask & keep)
    actions = datasets.load_actions(cfg.expert) if "expert_actions" in need else None
    return memory, actions


@dataclasses.dataclass(frozen=True)
class Trained:
    """A run's learned parameters, as its newest readable checkpoint holds them.

    Attributes:
      cfg: the run's resolved config; lcfg: its learner config.
      params, best_params: [S]-stacked parameters, latest and each seed's best.
      memory: the [S]-seeded expert memory (cache and mask as trained: the cache is
        φ of the latest parameters' last refresh).
      best_memory: the same memory with each seed's cache re-encoded by its best
        parameters' encoder — the memory the best model is defined with. (The latest
        cache would give the best model another model's keys.)
      best_epoch, best_return: per seed, when the best model was evaluated and its return.
      step: environment steps per seed at the checkpoint.
    """

    cfg: Config
    lcfg: L.LearnerConfig
    params: Any
    best_params: Any
    memory: subgoals.Memory
    best_memory: subgoals.Memory
    best_epoch: np.ndarray
    best_return: np.ndarray
    step: int


def load_config(run_dir: str | os.PathLike) -> tuple[Config, L.LearnerConfig]:
    """A run directory's `Config` (its `config.json`) and the `LearnerConfig` it trains."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise RunError(f"{run_dir} is not an sgrl run directory (no config.json)")
    cfg = Config(**json.loads(path.read_text()))
    return cfg, learner_config(cfg, len(get_task(cfg.task, cfg.profile).action_names))


def load_trained(run_dir: str | os.PathLike) -> Trained:
    """Loads a run directory's models for evaluation (no environment is started)."""
    cfg, lcfg = load_config(run_dir)
    if not (Path(run_dir) / "checkpoints").is_dir():  # (a Checkpointer would create it)
        raise RunError(f"{run_dir} has no checkpoint yet")
    seeds = [cfg.seed + i for i in range(cfg.seeds)]
    memory, _ = load_memory(cfg, seeds)
    state = jax.vmap(lambda k: L.init(k, lcfg))(jax.vmap(jax.random.key)(jnp.asarray(seeds)))
    target = {"train": state, "cache": memory.cache, "mask": memory.mask,
              "best_params": state.params}
    checkpointer = Checkpointer(run_dir, cfg.keep_checkpoints)
    try:
        out = checkpointer.restore(target, None)
    finally:
        checkpointer.close()
    if out is None:
        raise RunError(f"{run_dir} has no checkpoint yet")
    step, item, _, host, _ = out
    hosts = host.get("processes", [host])  # (one record per process that trained it)
    memory = memory.replace(cache=item["cache"], mask=item["mask"])
    best_memory = memory
    if "memory" in L.needs(lcfg):
        refresh = jax.jit(make_refresh_seeds(lcfg), compiler_options=L.compiler_options("refresh"))
        best_memory = refresh(item["best_params"], memory)
    return Trained(cfg=cfg, lcfg=lcfg, params=item["train"].params,
                   best_params=item["best_params"], memory=memory, best_memory=best_memory,
                   best_epoch=np.concatenate([h["best_epoch"] for h in hosts]),
                   best_return=np.concatenate([h["best_return"] for h in hosts]), step=step)
