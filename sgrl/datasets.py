"""The expert dataset: its file format and validated loading (no environment, no JAX).

The method learns from an expert's *states* only, so loading is split in two.
`load_states` returns an `ExpertStates` (frames, index pairs, episode boundaries and
returns): it never reads the file's action array and holds no reference to it.
`load_actions` reads the actions, for the LfD baseline only. `sgrl.experts` collects
datasets; `save` writes them atomically.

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
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

FORMAT_VERSION = 1
FRAME_SHAPE = (80, 80, 1)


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
