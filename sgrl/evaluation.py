"""Evaluation of trained models: N seeded test episodes per seed, with or without memory.

Used by the paper's tables (`experiments/paper.py`, `experiments/report.py`):

* Table 1: each seed's best model, ε = 0.05, ≥ 100 episodes (`best_scores`, cached
  in the run directory as `eval_best.json`).
* Table 2: the best `ours` model with 100%, 50% and 10% of its expert pairs kept at
  test time (`dropout_mask`, a mask over the pairs: same shapes, no recompilation),
  and the self-taught policy μ(a|s), which acts without any memory
  (`Evaluator.run(params, None, ...)`).

Every seed acts through one jitted, seed-vmapped `act`; the host steps one
`EnvGroup` environment per seed in lockstep. Test episodes are seeded by
`episode_seeds(seed, E)`: a stream apart from training's and the per-epoch
evaluation's, and the same for every agent and every call, so two numbers in the
tables differ by the model, never by the episodes drawn (common random numbers).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sgrl import envs, seeding, subgoals
from sgrl import learner as L
from sgrl.actors import EnvGroup
from sgrl.runs import load_trained

EVAL_EPSILON = 0.05
BEST_FILE = "eval_best.json"


# --------------------------------------------------------------------------- pure parts
def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """The test episode seeds of run seed `seed`: i64[episodes].

    A prefix-stable stream: the first E seeds are the same whatever `episodes` is.
    """
    rng = seeding.rng(seed, seeding.TEST_EPISODES)
    return rng.integers(2**31 - 1, size=episodes)


def dropout_mask(mask: np.ndarray, seeds: list[int], keep: float) -> np.ndarray:
    """Keeps exactly round(keep × valid) of each seed's valid pairs, chosen per seed.

    Each seed draws one permutation of its valid pairs (from `SeedSequence([seed,
    seeding.TEST_DROPOUT])`) and keeps a prefix of it, so for one seed the kept sets are
    nested (10% ⊂ 50% ⊂ 100%) and at least one pair stays.

    Args:
      mask: bool[S, N], the pairs valid as trained (ours-half-data has dropped some).
      seeds: the S run seeds.
      keep: fraction in (0, 1].

    Returns:
      bool[S, N], a subset of `mask`.
    """
    if not 0 < keep <= 1:
        raise ValueError(f"keep must lie in (0, 1], got {keep}")
    mask = np.asarray(mask, bool)
    out = np.zeros_like(mask)
    for i, seed in enumerate(seeds):
        valid = np.flatnonzero(mask[i])
        rng = seeding.rng(seed, seeding.TEST_DROPOUT)
        kept = rng.permutation(valid)[:max(1, round(keep * len(valid)))]
        out[i, kept] = True
    return out


def summarize(returns: np.ndarray) -> dict[str, Any]:
    """Per-seed means and their mean ± standard error over seeds.

    Args:
      returns: f64[S, E], test returns.

    Returns:
      {"per_seed_mean": [S], "mean": float, "stderr": float (0 for one seed)}.
    """
    per_seed = np.asarray(returns, float).mean(axis=1)
    S = len(per_seed)
    stderr = float(per_seed.std(ddof=1) / np.sqrt(S)) if S > 1 else 0.0
    return {"per_seed_mean": per_seed.tolist(), "mean": float(per_seed.mean()),
            "stderr": stderr}


# --------------------------------------------------------------------------- the host loop
def play_episodes(envs: EnvGroup, plan, act: Callable[[np.ndarray, int], np.ndarray],
                  agree: Callable[[bool], bool] = bool) -> list[list[float]]:
    """Plays the episodes of ``plan`` on ``envs``, one environment per seed: the one
    evaluation loop of training (each epoch) and of testing (``Evaluator``).

    Args:
      envs: an ``EnvGroup`` with one environment per seed.
      plan: per seed, its episodes' seeds, played in that order.
      act: ``act(obs u8[S, h, w, 1], step) -> actions i32[S]``; ``step`` counts the
        loop's steps from 0 (the caller's acting keys derive from it).
      agree: turns "a seed still plays" into the same answer on every process (a
        multi-process run passes ``SeedMesh.any``).

    Returns:
      Per seed, each episode's return, in ``plan`` order.
    """
    episodes = np.asarray([len(p) for p in plan])
    returns: list[list[float]] = [[] for _ in plan]
    done = np.zeros(len(plan), int)
    for i, seeds in enumerate(plan):
        envs.reset(i, int(seeds[0]))
    step = 0
    while agree((done < episodes).any()):
        _, _, term, trunc, finished = envs.step(act(envs.obs, step), done < episodes)
        for i in np.flatnonzero(term | trunc):
            returns[i].append(float(finished[i]))
            done[i] += 1
            if done[i] < episodes[i]:
                envs.reset(i, int(plan[i][done[i]]))
        step += 1
    return returns



class Evaluator:
    """Plays test episodes for S seeds with one jitted, vmapped act.

    Args:
      lcfg: the learner config of the params to evaluate (head "policy" for μ).
      env_fn: builds one environment.
      seeds: the S run seeds (episode seeds and acting keys derive from them).
      act_fn: the pure acting function to jit (default `learner.make_act_seeds`); tests
        pass it wrapped in `chex.assert_max_traces`.

    The acting key of seed s at test step t is fold_in(fold_in(key(s), TEST_ACT_TAG), t).
    """

    def __init__(self, lcfg: L.LearnerConfig, env_fn, seeds: list[int], *,
                 act_fn: Callable | None = None):
        self.seeds = [int(s) for s in seeds]
        self.act = jax.jit(act_fn or L.make_act_seeds(lcfg),
                           compiler_options=L.compiler_options("act"))
        self.envs = EnvGroup(env_fn, self.seeds, seeding.TEST_EPISODES)
        self.base_keys = jax.vmap(lambda s: jax.random.fold_in(
            jax.random.key(s), seeding.TEST_ACT_TAG))(np.asarray(self.seeds, np.int32))

    def run(self, params, memory: subgoals.Memory | None, episodes: int,
            epsilon: float = EVAL_EPSILON) -> np.ndarray:
        """Plays `episodes` test episodes per seed.

        Args:
          params: [S]-stacked parameters.
          memory: the [S]-seeded memory (None when memory-free).
          episodes: E, episodes per seed.
          epsilon: exploration while testing (the paper's 0.05).

        Returns:
          f64[S, E], each episode's return, in episode-seed order.
        """
        plan = [episode_seeds(s, episodes) for s in self.seeds]
        act = lambda obs, step: np.asarray(  # noqa: E731  (one environment per seed)
            self.act(params, memory, obs[:, None], self.base_keys, step, epsilon)[0][:, 0])
        return np.asarray(play_episodes(self.envs, plan, act), np.float64).reshape(-1, episodes)

    def close(self) -> None:
        self.envs.close()


def evaluate_trained(trained, episodes: int, *, which: str = "best",
                     keeps: tuple[float, ...] = (1.0,), epsilon: float = EVAL_EPSILON
                     ) -> dict[float, np.ndarray]:
    """Test returns of a run's models, for each memory fraction in `keeps`.

    Args:
      trained: `sgrl.runs.load_trained(run_dir)`.
      episodes: E per seed.
      which: "best" (each seed's best model) or "latest".
      keeps: fractions of the trained memory's pairs kept (ignored by dqn/lfd).
      epsilon: exploration while testing.

    Returns:
      {keep: f64[S, E]}.
    """
    params = {"best": trained.best_params, "latest": trained.params}[which]
    trained_memory = {"best": trained.best_memory, "latest": trained.memory}[which]
    seeds = [trained.cfg.seed + i for i in range(trained.cfg.seeds)]
    evaluator = Evaluator(trained.lcfg, envs.factory(trained.cfg.task, trained.cfg.profile,
                                                 trained.cfg.timeout), seeds)
    try:
        out = {}
        for keep in keeps:
            memory = trained_memory
            if "memory" in L.needs(trained.lcfg) and keep < 1:
                memory = memory.replace(mask=dropout_mask(np.asarray(memory.mask), seeds, keep))
            out[keep] = evaluator.run(params, memory, episodes, epsilon)
        return out
    finally:
        evaluator.close()


# --------------------------------------------------------------------------- cached scores
def read_json(path: str | os.PathLike) -> dict[str, Any] | None:
    """A JSON file's object, or None when it is missing or torn."""
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def write_json(path: str | os.PathLike, obj: dict[str, Any]) -> None:
    """Writes atomically (temp file + rename): a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


# How a model's memory cache is made for evaluation; part of every cached result, so
# that results made otherwise are recomputed (results made with the latest parameters'
# cache, another encoder's keys, are not reused).
MEMORY_CACHE = "encoded by the evaluated parameters"


def provenance(trained) -> dict[str, Any]:
    """What a cached result depends on: the checkpoint step and each seed's best epoch."""
    return {"checkpoint_step": int(trained.step), "memory_cache": MEMORY_CACHE,
            "best_epoch": np.asarray(trained.best_epoch).tolist(),
            "seeds": [trained.cfg.seed + i for i in range(trained.cfg.seeds)]}


def is_current(cached: dict[str, Any] | None, trained, **settings) -> bool:
    """True when `cached` was computed from this checkpoint with these settings."""
    if cached is None:
        return False
    want = {**provenance(trained), **settings}
    return all(cached.get(k) == v for k, v in want.items())


def best_scores(run_dir: str | os.PathLike, episodes: int = 100,
                epsilon: float = EVAL_EPSILON, trained=None) -> dict[str, Any]:
    """Table 1's number for one run: each seed's best model over `episodes` test episodes.

    Cached in `<run_dir>/eval_best.json`; recomputed only when the checkpoint, the
    best epochs, `episodes` or `epsilon` changed.

    Returns:
      The JSON object: provenance, settings, "returns" [S][E], and `summarize`'s fields.
    """
    path = Path(run_dir) / BEST_FILE
    trained = trained or load_trained(run_dir)
    cached = read_json(path)
    if is_current(cached, trained, episodes=episodes, epsilon=epsilon):
        return cached
    start = time.perf_counter()
    returns = evaluate_trained(trained, episodes, which="best", epsilon=epsilon)[1.0]
    out = {**provenance(trained), "episodes": episodes, "epsilon": epsilon,
           "task": trained.cfg.task, "agent": trained.cfg.agent, "params": "best",
           "returns": returns.tolist(), **summarize(returns),
           "eval_time": time.perf_counter() - start}
    write_json(path, out)
    return out


DROPOUT_FILE = "dropout.json"
DROPOUT_KEEPS = (1.0, 0.5, 0.1)


def memory_dropout(run_dir: str | os.PathLike, episodes: int = 100,
                   keeps: tuple[float, ...] = DROPOUT_KEEPS, epsilon: float = EVAL_EPSILON,
                   trained=None) -> dict[str, Any]:
    """Table 2's memory-dropout rows for one `ours` run: the best models with a fraction
    of the trained memory's pairs kept at test time (`dropout_mask`).

    Cached in `<run_dir>/dropout.json`. The 100% row is `best_scores` itself (same
    params, memory, episodes and acting keys), read from its cache.

    Returns:
      The JSON object: provenance, settings, "keeps" {str(keep): {"returns" [S][E],
      "pairs_kept" [S], summarize's fields}}.
    """
    path = Path(run_dir) / DROPOUT_FILE
    trained = trained or load_trained(run_dir)
    settings = dict(episodes=episodes, epsilon=epsilon, keep_fractions=list(keeps))
    cached = read_json(path)
    if is_current(cached, trained, **settings):
        return cached
    if "memory" not in L.needs(trained.lcfg):
        raise ValueError(f"{run_dir} is a {trained.cfg.agent} run: it has no memory to drop")
    start = time.perf_counter()
    seeds = [trained.cfg.seed + i for i in range(trained.cfg.seeds)]
    full = best_scores(run_dir, episodes, epsilon, trained)
    rest = evaluate_trained(trained, episodes, which="best",
                            keeps=tuple(k for k in keeps if k < 1), epsilon=epsilon)
    mask = np.asarray(trained.memory.mask)
    rows = {}
    for keep in keeps:
        returns = np.asarray(full["returns"]) if keep >= 1 else rest[keep]
        kept = mask if keep >= 1 else dropout_mask(mask, seeds, keep)
        rows[str(keep)] = {"returns": returns.tolist(), "pairs_kept": kept.sum(1).tolist(),
                           **summarize(returns)}
    out = {**provenance(trained), **settings, "task": trained.cfg.task,
           "agent": trained.cfg.agent, "params": "best", "keeps": rows,
           "eval_time": time.perf_counter() - start}
    write_json(path, out)
    return out
