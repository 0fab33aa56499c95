"""Expert state sequences: collecting datasets and scoring policies in ViZDoom.

Collection is written against the gymnasium interface: a policy is a plain
callable ``policy(obs u8[80,80,1], privileged) -> int``, so a trained DQN
expert plugs into the same code as the scripted ones (`sgrl.scripted`). The
file format and its validated loading are `sgrl.datasets`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
    track,
)

from sgrl.datasets import FRAME_SHAPE, Dataset, save
from sgrl.learner import make_act, needs
from sgrl.runs import RunError, load_trained

DEFAULT_EPSILON = 0.05
DEFAULT_MAX_EPISODES = 5000
DEFAULT_MAX_PAIRS = 10000
Policy = Callable[[np.ndarray, Any], int]


def episode_seed_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent host RNGs for (collection episode seeds, exploration), from one seed.

    `evaluate` uses a third child, so evaluation episodes differ from the dataset's.
    """
    children = np.random.SeedSequence(seed).spawn(3)
    return np.random.default_rng(children[0]), np.random.default_rng(children[1])


def evaluation_seeds(seed: int, episodes: int) -> np.ndarray:
    """The episode seeds `evaluate` uses: i64[episodes], a function of `seed` only."""
    child = np.random.SeedSequence(seed).spawn(3)[2]
    return np.random.default_rng(child).integers(0, 2**31 - 1, size=episodes)


def _privileged(env) -> Any:
    """The env's privileged state if it offers one (scripted experts), else None."""
    fn = getattr(env.unwrapped, "privileged_state", None)
    return fn() if callable(fn) and getattr(env.unwrapped, "privileged", True) else None


def _reset_policy(policy: Policy) -> None:
    """Stateful policies (e.g. a velocity estimate) may define reset(); called per episode."""
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()


class _Recorder:
    """Accumulates frames once, index pairs, actions and per-episode records."""

    def __init__(self):
        self.frames: list[np.ndarray] = []
        self.pairs: list[tuple[int, int]] = []
        self.actions: list[int] = []
        self.starts: list[int] = []
        self.returns: list[float] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []
        self.seeds: list[int] = []

    def begin(self, obs: np.ndarray, seed: int) -> None:
        self.starts.append(len(self.frames))
        self.frames.append(np.asarray(obs, np.uint8).reshape(FRAME_SHAPE))
        self.returns.append(0.0)
        self.terminated.append(False)
        self.truncated.append(False)
        self.seeds.append(seed)

    def step(self, action: int, obs: np.ndarray, reward: float) -> None:
        index = len(self.frames) - 1
        self.frames.append(np.asarray(obs, np.uint8).reshape(FRAME_SHAPE))
        self.pairs.append((index, index + 1))
        self.actions.append(action)
        self.returns[-1] += float(reward)

    def end(self, terminated: bool, truncated: bool) -> None:
        self.terminated[-1], self.truncated[-1] = bool(terminated), bool(truncated)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "frames": np.stack(self.frames).astype(np.uint8),
            "pairs": np.asarray(self.pairs, np.int32).reshape(-1, 2),
            "episode_starts": np.asarray(self.starts, np.int32),
            "returns": np.asarray(self.returns, np.float32),
            "terminated": np.asarray(self.terminated, np.bool_),
            "truncated": np.asarray(self.truncated, np.bool_),
            "episode_seeds": np.asarray(self.seeds, np.int64),
            "actions": np.asarray(self.actions, np.int32),
        }


def _act(policy: Policy, obs, env, rng: np.random.Generator, epsilon: float) -> int:
    """ε-greedy on top of the policy; the policy is called every step so that any
    state it tracks (e.g. a target's velocity) stays current on exploratory steps."""
    action = int(policy(obs, _privileged(env)))
    if rng.random() < epsilon:
        action = int(rng.integers(env.action_space.n))
    return action


def _run_episode(env, policy, rec, seed, rng, epsilon, pairs_left, on_step) -> None:
    """Rolls out one episode into `rec`, stopping early after `pairs_left` pairs."""
    obs, _ = env.reset(seed=int(seed))
    _reset_policy(policy)
    rec.begin(obs, int(seed))
    for _ in range(pairs_left):
        action = _act(policy, obs, env, rng, epsilon)
        obs, reward, terminated, truncated, _ = env.step(action)
        if terminated:  # the env repeats the last frame: no new state, keep the reward only
            rec.returns[-1] += float(reward)
        else:
            rec.step(action, obs, reward)
            on_step()
        if terminated or truncated:
            rec.end(terminated, truncated)
            return


def collect(
    env,
    policy: Policy,
    *,
    task: str,
    profile: str,
    expert: str,
    seed: int = 0,
    max_episodes: int = DEFAULT_MAX_EPISODES,
    max_pairs: int = DEFAULT_MAX_PAIRS,
    epsilon: float = DEFAULT_EPSILON,
    progress: bool = True,
) -> Dataset:
    """Rolls out an ε-greedy expert until `max_episodes` or `max_pairs`, whichever first.

    Episode e is reset with the e-th seed drawn from `np.random.SeedSequence(seed)`,
    so a dataset is a deterministic function of (env, policy, seed). When the pair
    limit falls inside an episode, that episode is kept up to the limit (neither
    terminated nor truncated in the file). A terminating step has no next state
    (`DoomEnv` repeats the last frame), so it adds its reward to the episode's
    return but no frame and no pair; a truncating step's frame is a real state
    and is kept. Hence F = N + E.

    Args:
      env: a gymnasium env with Discrete actions and u8[80,80,1] observations
        (`sgrl.envs.make(task, profile, privileged=True)` for scripted experts).
      policy: ``policy(obs u8[80,80,1], privileged) -> int``; `privileged` is
        ``env.unwrapped.privileged_state()`` when the env offers it, else None.
      task, profile, expert: recorded in the file's meta.
      seed: the collection seed.
      max_episodes: stop after this many episodes.
      max_pairs: stop after this many (state, next state) pairs.
      epsilon: probability of a uniformly random action instead of the policy's.
      progress: show a rich progress bar.

    Returns:
      The Dataset to pass to `save`.
    """
    seeds_rng, explore_rng = episode_seed_streams(seed)
    rec = _Recorder()
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("pairs · {task.fields[episodes]} episodes"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, disable=not progress, transient=False) as bar:
        job = bar.add_task(f"{task}/{expert}", total=max_pairs, episodes=0)
        while len(rec.starts) < max_episodes and len(rec.pairs) < max_pairs:
            episode_seed = seeds_rng.integers(0, 2**31 - 1)
            _run_episode(
                env,
                policy,
                rec,
                episode_seed,
                explore_rng,
                epsilon,
                max_pairs - len(rec.pairs),
                lambda: bar.advance(job),
            )
            bar.update(job, episodes=len(rec.starts))
    meta = dict(
        task=task,
        profile=profile,
        expert=expert,
        seed=int(seed),
        epsilon=float(epsilon),
        max_episodes=int(max_episodes),
        max_pairs=int(max_pairs),
        num_actions=int(env.action_space.n),
    )
    return Dataset(arrays=rec.arrays(), meta=meta)


def evaluate(
    env,
    policy: Policy,
    episodes: int,
    *,
    seed: int = 0,
    epsilon: float = 0.0,
    progress: bool = False,
) -> tuple[float, float, np.ndarray]:
    """Scores a policy over `episodes` seeded episodes (see `evaluation_seeds`).

    Args:
      env: as for `collect`.
      policy: ``policy(obs, privileged) -> int``.
      episodes: number of episodes.
      seed: evaluation seed; episode seeds are disjoint streams from collection's.
      epsilon: exploration during evaluation (0 = the expert itself; 0.05 = the
        data-collection setting).
      progress: show a rich progress bar.

    Returns:
      (mean return, standard error of the mean, returns f64[episodes]).
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
    returns = []
    for episode_seed in track(
        evaluation_seeds(seed, episodes), disable=not progress, description="evaluating"
    ):
        obs, _ = env.reset(seed=int(episode_seed))
        _reset_policy(policy)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(_act(policy, obs, env, rng, epsilon))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    returns = np.asarray(returns, np.float64)
    stderr = returns.std(ddof=1) / np.sqrt(len(returns)) if len(returns) > 1 else 0.0
    return float(returns.mean()), float(stderr), returns


# --------------------------------------------------------------------------- experts and CLI


class RandomPolicy:
    """Uniformly random actions (the baseline the scripted experts must beat).

    Args:
      num_actions: size of the Discrete action space.
      seed: seeds its own generator (no global RNG).
    """

    def __init__(self, num_actions: int, seed: int = 0):
        self.num_actions = num_actions
        self.rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])

    def __call__(self, obs: np.ndarray, privileged: Any) -> int:
        return int(self.rng.integers(self.num_actions))


DQN_PREFIX = "dqn:"


class TrainedPolicy:
    """The greedy policy of one seed's best model in a trained sgrl run (the paper's expert).

    Args:
      run_dir: a run directory of `sgrl.train` (`config.json` + `checkpoints/`).
      seed_index: which of the run's S seeds; None takes the seed with the highest
        best evaluation return (the paper used its best DQN as the expert).

    The policy is greedy; `collect` adds its own ε-exploration. An `ours` run works as
    well (its memory, encoded by the best parameters, is used); the CLI name is
    `dqn:<run_dir>[@<seed_index>]`.
    """

    def __init__(self, run_dir: str | os.PathLike, seed_index: int | None = None):

        trained = load_trained(run_dir)
        S = trained.cfg.seeds
        index = int(np.argmax(trained.best_return)) if seed_index is None else int(seed_index)
        if not 0 <= index < S:
            raise ValueError(f"{run_dir} has seeds 0..{S - 1}; got seed index {index}")
        pick = lambda tree: jax.tree.map(lambda x: x[index], tree)  # noqa: E731
        self.task, self.profile = trained.cfg.task, trained.cfg.profile
        self.seed = trained.cfg.seed + index
        self.best_return = float(trained.best_return[index])
        self.params = pick(trained.best_params)
        best = trained.best_memory  # (its cache encoded by the best parameters)
        self.memory = (best.replace(mask=best.mask[index], cache=best.cache[index])
                       if "memory" in needs(trained.lcfg) else None)
        act = make_act(trained.lcfg)
        # Greedy acting draws nothing, but `act` takes a key: it is made inside jit from
        # the step counter, so no key is ever passed in twice (the key-reuse check).
        seed = self.seed
        self._act = jax.jit(lambda p, m, o, t: act(
            p, m, o, jax.random.fold_in(jax.random.key(seed), t), 0.0))
        self._steps = 0

    def __call__(self, obs: np.ndarray, privileged: Any) -> int:
        del privileged  # a learned expert sees the frame only
        action, _ = self._act(self.params, self.memory, obs, self._steps)
        self._steps += 1
        return int(action)


def parse_trained_name(name: str) -> tuple[str, int | None]:
    """`"dqn:<run_dir>[@<seed_index>]"` -> (run_dir, seed_index or None)."""
    spec = name[len(DQN_PREFIX):]
    run_dir, at, index = spec.rpartition("@")
    if at and index.isdigit():
        return run_dir, int(index)
    return spec, None


def expert_label(name: str) -> str:
    """The expert's short name for file names: `"dqn:runs/x"` -> `"dqn"`."""
    return "dqn" if name.startswith(DQN_PREFIX) else name


def make_expert(name: str, env, seed: int = 0) -> Policy:
    """An expert policy by name: ``"scripted"`` (per task), ``"random"``, or a trained run.

    ``"dqn:<run_dir>"`` loads the best model of a trained sgrl run (the seed with the
    highest best evaluation return; ``"dqn:<run_dir>@<i>"`` picks seed index i) as a
    greedy `TrainedPolicy`; the run must be of the env's task and profile.
    """
    if name == "scripted":
        from sgrl.scripted import scripted_expert

        return scripted_expert(env.unwrapped.task)
    if name == "random":
        return RandomPolicy(int(env.action_space.n), seed)
    if name.startswith(DQN_PREFIX):
        policy = TrainedPolicy(*parse_trained_name(name))
        task, profile = env.unwrapped.task.name, env.unwrapped.profile
        if (policy.task, policy.profile) != (task, profile):
            raise ValueError(f"expert {name!r} was trained on {policy.task} ({policy.profile}), "
                             f"not on {task} ({profile})")
        return policy
    raise ValueError(f"unknown expert {name!r}; valid experts: scripted, random, "
                     "dqn:<run_dir>[@<seed_index>]")


def default_path(task: str, profile: str, expert: str) -> Path:
    """``data/experts/<task>-<profile>-<expert>.npz``."""
    return Path("data") / "experts" / f"{task}-{profile}-{expert}.npz"


@dataclass(frozen=True)
class Args:
    """Collect an expert dataset (default) or score an expert (`--evaluate N`)."""

    task: str = "basic"
    """Task name (basic, corridor, defend_center, health, predict_position)."""
    expert: str = "scripted"
    """Expert policy: scripted, random, or dqn:<run_dir>[@<seed_index>] (a trained run)."""
    profile: str = "paper"
    """Task settings profile: paper or vizdoom."""
    out: Path | None = None
    """Output file; default data/experts/<task>-<profile>-<expert>.npz."""
    episodes: int = DEFAULT_MAX_EPISODES
    """Stop collecting after this many episodes..."""
    pairs: int = DEFAULT_MAX_PAIRS
    """...or after this many state pairs, whichever comes first."""
    seed: int = 0
    """Collection (or evaluation) seed; episode seeds are drawn from it."""
    epsilon: float = DEFAULT_EPSILON
    """Exploration of the expert while collecting."""
    evaluate: int = 0
    """If > 0, do not collect: score the expert over this many episodes."""
    eval_epsilon: float = 0.0
    """Exploration while evaluating (0 = the expert itself)."""


def run(args: Args) -> Path | tuple[float, float]:
    """Runs the CLI: collects and saves a dataset, or evaluates the expert."""
    import time

    from sgrl.envs import make

    env = make(args.task, args.profile, privileged=args.expert == "scripted")
    try:
        policy = make_expert(args.expert, env, args.seed)
        start = time.perf_counter()
        if args.evaluate > 0:
            mean, stderr, _ = evaluate(
                env, policy, args.evaluate, seed=args.seed, epsilon=args.eval_epsilon, progress=True
            )
            print(
                f"{args.task} ({args.profile}) {args.expert}: {mean:.2f} ± {stderr:.2f} "
                f"over {args.evaluate} episodes, epsilon {args.eval_epsilon} "
                f"[{time.perf_counter() - start:.1f}s]"
            )
            return mean, stderr
        dataset = collect(
            env,
            policy,
            task=env.unwrapped.task.name,
            profile=args.profile,
            expert=args.expert,
            seed=args.seed,
            max_episodes=args.episodes,
            max_pairs=args.pairs,
            epsilon=args.epsilon,
        )
        out = args.out or default_path(args.task, args.profile, expert_label(args.expert))
        path = save(out, dataset)
        a = dataset.arrays
        print(
            f"wrote {path}: {len(a['pairs'])} pairs, {len(a['episode_starts'])} episodes, "
            f"{len(a['frames'])} frames, mean return {a['returns'].mean():.2f} "
            f"[{time.perf_counter() - start:.1f}s]"
        )
        return path
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    """`make expert`: bad input (an unknown task, profile or expert, a dataset or run that
    cannot be used) exits with status 2 and one line naming it."""
    import sys

    import tyro

    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv, prog="make expert")
    try:
        run(args)
    except (ValueError, RunError) as e:  # (DatasetError is a ValueError)
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
