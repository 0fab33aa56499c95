"""Expert state-sequence datasets: collection, the file format, validated loading.

The method learns from an expert's *states* only, so the dataset API is split in
two. `load_states` returns an `ExpertStates` (frames, index pairs, episode
boundaries and returns): it never reads the file's action array and holds no
reference to it. `load_actions` reads the actions, for the LfD baseline only.

A dataset is one ``.npz`` file (see docs/experts.md for every array and field)::

    frames          u8[F, 80, 80, 1]  every observation, stored once
    pairs           i32[N, 2]         (ŝ_i, ŝ'_i) as indices into frames
    episode_starts  i32[E]            index of each episode's first frame
    returns         f32[E]            task return of the recorded steps
    terminated      bool[E]           episode ended by death or goal
    truncated       bool[E]           episode ended by timeout
    episode_seeds   i64[E]            the seed passed to env.reset
    actions         i32[N]            action taken in ŝ_i (LfD only)
    meta            u8[M]             UTF-8 JSON: version, task, profile, expert,
                                      seed, limits, counts, SHA-256 checksums

Collection is written against the gymnasium interface: a policy is a plain
callable ``policy(obs u8[80,80,1], privileged) -> int``, so a trained DQN
expert plugs into the same code as the scripted ones (`sgrl.scripted`).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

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

FORMAT_VERSION = 1
FRAME_SHAPE = (80, 80, 1)
DEFAULT_EPSILON = 0.05
DEFAULT_MAX_EPISODES = 5000
DEFAULT_MAX_PAIRS = 10000

Policy = Callable[[np.ndarray, Any], int]

# name -> (dtype, shape with None for the free axes; the symbolic sizes are
# checked against the counts in meta by `_check_arrays`).
_SPECS: dict[str, tuple[np.dtype, tuple[Any, ...]]] = {
    "frames": (np.dtype(np.uint8), ("F", *FRAME_SHAPE)),
    "pairs": (np.dtype(np.int32), ("N", 2)),
    "episode_starts": (np.dtype(np.int32), ("E",)),
    "returns": (np.dtype(np.float32), ("E",)),
    "terminated": (np.dtype(np.bool_), ("E",)),
    "truncated": (np.dtype(np.bool_), ("E",)),
    "episode_seeds": (np.dtype(np.int64), ("E",)),
    "actions": (np.dtype(np.int32), ("N",)),
}
_STATE_ARRAYS = ("frames", "pairs", "episode_starts", "returns")
_COUNT_KEYS = {"F": "num_frames", "N": "num_pairs", "E": "num_episodes"}
_META_KEYS = (
    "format_version",
    "task",
    "profile",
    "expert",
    "seed",
    "epsilon",
    "max_episodes",
    "max_pairs",
    "num_actions",
    "num_frames",
    "num_pairs",
    "num_episodes",
    "array_sha256",
    "checksum",
)
# Meta fields handed to the learner with the states (no array digests, no path).
_PUBLIC_META = (
    "format_version",
    "task",
    "profile",
    "expert",
    "seed",
    "epsilon",
    "max_episodes",
    "max_pairs",
    "num_actions",
)


class DatasetError(ValueError):
    """An expert dataset file that cannot be used; the message says why and what to do."""


class ExpertStates(NamedTuple):
    """The expert's state sequences: everything `ours` may see, and no actions.

    Attributes:
      frames: u8[F, 80, 80, 1], each observation stored once (read-only).
      pairs: i32[N, 2], consecutive states (ŝ_i, ŝ'_i) as indices into `frames`.
      episode_starts: i32[E], index into `frames` of each episode's first frame;
        episode e spans frames[episode_starts[e]:episode_starts[e + 1]].
      returns: f32[E], the task return of each episode's recorded steps.
      meta: task, profile, expert, seed, epsilon, limits, num_actions, version.
    """

    frames: np.ndarray
    pairs: np.ndarray
    episode_starts: np.ndarray
    returns: np.ndarray
    meta: Mapping[str, Any]


@dataclass(frozen=True)
class Dataset:
    """A collected dataset as it is written to disk (states *and* actions).

    Attributes:
      arrays: name -> array, exactly the arrays listed in the module docstring
        except `meta`.
      meta: task, profile, expert, seed, epsilon, max_episodes, max_pairs,
        num_actions (the counts, digests and checksum are added by `save`).
    """

    arrays: Mapping[str, np.ndarray]
    meta: Mapping[str, Any]


# --------------------------------------------------------------------------- checksums


def _array_digest(array: np.ndarray) -> str:
    """SHA-256 over dtype, shape and bytes, so a reshaped or recast array differs."""
    h = hashlib.sha256()
    h.update(array.dtype.str.encode())
    h.update(repr(tuple(array.shape)).encode())
    h.update(np.ascontiguousarray(array).data)
    return h.hexdigest()


def _meta_checksum(meta: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of meta without its own checksum field.

    The per-array digests are part of meta, so this one value covers the whole file.
    """
    body = {k: v for k, v in meta.items() if k != "checksum"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


# --------------------------------------------------------------------------- writing


def _full_meta(dataset: Dataset) -> dict[str, Any]:
    """Completes the collection meta with version, counts, digests and checksum."""
    arrays = dataset.arrays
    meta = dict(dataset.meta)
    meta.update(
        format_version=FORMAT_VERSION,
        num_frames=int(arrays["frames"].shape[0]),
        num_pairs=int(arrays["pairs"].shape[0]),
        num_episodes=int(arrays["episode_starts"].shape[0]),
        array_sha256={name: _array_digest(np.asarray(arrays[name])) for name in _SPECS},
    )
    meta["checksum"] = _meta_checksum(meta)
    return meta


def _encode_meta(meta: Mapping[str, Any]) -> np.ndarray:
    """JSON as a u8 array, so the file loads with allow_pickle=False."""
    return np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)


def _write_npz(file, arrays: Mapping[str, np.ndarray]) -> None:
    """Writes the arrays to an open binary file (the seam the atomic-write test breaks)."""
    np.savez_compressed(file, **arrays)


def save(path: str | os.PathLike, dataset: Dataset) -> Path:
    """Writes a dataset atomically: a temp file in the same directory, fsync, os.replace.

    A crash at any point leaves either the old file or the new one under `path`,
    never a partial file; the temp file is removed on failure.

    Args:
      path: destination (its parent directory is created).
      dataset: the arrays and meta, as returned by `collect`.

    Returns:
      The destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: np.asarray(dataset.arrays[name], dtype=_SPECS[name][0]) for name in _SPECS}
    meta = _full_meta(Dataset(arrays, dataset.meta))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            _write_npz(f, {**arrays, "meta": _encode_meta(meta)})
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(directory: Path) -> None:
    """Makes the rename durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- reading


def _recollect_hint(meta: Mapping[str, Any] | None = None) -> str:
    task = (meta or {}).get("task", "<task>")
    expert = (meta or {}).get("expert", "scripted")
    return f"re-create it with `python -m sgrl.experts --task {task} --expert {expert}`"


def _open(path: Path) -> np.lib.npyio.NpzFile:
    """Opens the archive lazily (arrays are read only when accessed)."""
    if not path.exists():
        raise DatasetError(f"{path}: no such expert dataset; {_recollect_hint()}")
    try:
        return np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise DatasetError(
            f"{path}: not a readable .npz archive, probably truncated by an interrupted "
            f"copy or write ({e}); {_recollect_hint()}"
        ) from e


def _read(npz: np.lib.npyio.NpzFile, name: str, path: Path, meta=None) -> np.ndarray:
    """Reads one member, turning zip/zlib/format failures into a DatasetError."""
    if name not in npz.files:
        raise DatasetError(f"{path}: missing array {name!r}; {_recollect_hint(meta)}")
    try:
        return npz[name]
    except Exception as e:  # zlib.error, EOFError, BadZipFile, ValueError, ...
        raise DatasetError(
            f"{path}: array {name!r} is unreadable, the file is probably truncated or "
            f"corrupted ({type(e).__name__}: {e}); {_recollect_hint(meta)}"
        ) from e


def _read_meta(npz, path: Path) -> dict[str, Any]:
    """Parses and authenticates meta: version first, then fields, then checksum."""
    raw = _read(npz, "meta", path)
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: meta is not valid JSON ({e}); {_recollect_hint()}") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: meta is not a JSON object; {_recollect_hint()}")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: unknown format version {version!r} (this sgrl reads version "
            f"{FORMAT_VERSION}); {_recollect_hint(meta)} with this version of sgrl"
        )
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        raise DatasetError(f"{path}: meta lacks {missing}; {_recollect_hint(meta)}")
    if meta["checksum"] != _meta_checksum(meta):
        raise DatasetError(
            f"{path}: checksum mismatch in meta (the file was modified or corrupted); "
            f"{_recollect_hint(meta)}"
        )
    return meta


def _check_identity(meta, path: Path, task: str | None, profile: str | None) -> None:
    """Refuses a dataset made for another task or profile than the caller's."""
    for field, want in (("task", task), ("profile", profile)):
        if want is not None and meta[field] != want:
            raise DatasetError(
                f"{path}: dataset is for {field} {meta[field]!r}, but {field} {want!r} "
                f"was asked for; pass the {want!r} dataset (data/experts/"
                f"<task>-<profile>-<expert>.npz) or create it with `python -m sgrl.experts "
                f"--task {task or meta['task']} --profile {profile or meta['profile']}`"
            )


def _check_array(name: str, array: np.ndarray, meta, path: Path) -> None:
    """Checks dtype, shape (against meta's counts) and the SHA-256 of one array."""
    dtype, spec = _SPECS[name]
    want = tuple(meta[_COUNT_KEYS[d]] if isinstance(d, str) else d for d in spec)
    if array.dtype != dtype:
        raise DatasetError(
            f"{path}: array {name!r} has dtype {array.dtype}, expected {dtype}; "
            f"{_recollect_hint(meta)}"
        )
    if tuple(array.shape) != want:
        raise DatasetError(
            f"{path}: array {name!r} has shape {tuple(array.shape)}, expected {want}; "
            f"{_recollect_hint(meta)}"
        )
    if _array_digest(array) != meta["array_sha256"].get(name):
        raise DatasetError(
            f"{path}: checksum mismatch in array {name!r} (the file was modified or "
            f"corrupted); {_recollect_hint(meta)}"
        )


def _check_structure(arrays: Mapping[str, np.ndarray], meta, path: Path) -> None:
    """Pairs are consecutive frames of one episode; episodes tile the frames in order."""
    frames, pairs, starts = arrays["frames"], arrays["pairs"], arrays["episode_starts"]
    num_frames = frames.shape[0]
    problems = []
    if len(starts) and (starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= num_frames):
        problems.append("episode_starts is not an increasing sequence from 0 inside frames")
    if len(pairs):
        if pairs.min() < 0 or pairs.max() >= num_frames:
            problems.append("pairs index outside frames")
        elif np.any(pairs[:, 1] != pairs[:, 0] + 1):
            problems.append("pairs are not consecutive frames")
        elif np.any(np.isin(pairs[:, 1], starts)):
            problems.append("a pair crosses an episode boundary")
    if len(pairs) != num_frames - len(starts):
        problems.append("pair count is not frames minus episodes")
    if problems:
        raise DatasetError(f"{path}: {'; '.join(problems)}; {_recollect_hint(meta)}")


def load_states(
    path: str | os.PathLike, task: str | None = None, profile: str | None = None
) -> ExpertStates:
    """Loads and validates the expert's states; the action array is never read.

    Args:
      path: an ``.npz`` written by `save`.
      task: if given, refuse a dataset collected on another task.
      profile: if given, refuse a dataset collected under another profile.

    Returns:
      ExpertStates(frames u8[F,80,80,1], pairs i32[N,2], episode_starts i32[E],
      returns f32[E], meta), arrays read-only.

    Raises:
      DatasetError: missing, truncated or modified file, unknown version, wrong task
        or profile, wrong dtype or shape, checksum mismatch, inconsistent indices.
    """
    path = Path(path)
    with _open(path) as npz:
        meta = _read_meta(npz, path)
        _check_identity(meta, path, task, profile)
        arrays = {}
        for name in _STATE_ARRAYS:
            arrays[name] = _read(npz, name, path, meta)
            _check_array(name, arrays[name], meta, path)
    _check_structure(arrays, meta, path)
    for array in arrays.values():
        array.flags.writeable = False
    public = {k: meta[k] for k in _PUBLIC_META}
    return ExpertStates(meta=public, **arrays)


def load_actions(
    path: str | os.PathLike, task: str | None = None, profile: str | None = None
) -> np.ndarray:
    """Loads the expert's actions, one per pair: for the LfD baseline only.

    Args:
      path: an ``.npz`` written by `save`.
      task: if given, refuse a dataset collected on another task.
      profile: if given, refuse a dataset collected under another profile.

    Returns:
      i32[N], actions[i] is the action taken in frames[pairs[i, 0]] (in
      [0, meta["num_actions"])), aligned with `load_states(path).pairs`.

    Raises:
      DatasetError: as `load_states`, or an action outside the action space.
    """
    path = Path(path)
    with _open(path) as npz:
        meta = _read_meta(npz, path)
        _check_identity(meta, path, task, profile)
        actions = _read(npz, "actions", path, meta)
        _check_array("actions", actions, meta, path)
    if len(actions) and (actions.min() < 0 or actions.max() >= meta["num_actions"]):
        raise DatasetError(
            f"{path}: actions outside [0, {meta['num_actions']}); {_recollect_hint(meta)}"
        )
    return actions


# --------------------------------------------------------------------------- collection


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
        import jax

        from sgrl.learner import make_act
        from sgrl.train import load_trained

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
                       if trained.lcfg.agent == "ours" else None)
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

    from sgrl.train import RunError  # (the trained-DQN expert loads a run)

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
