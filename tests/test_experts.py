"""Expert datasets: round trip, every refusal, atomic write, limits, no action leak."""

import dataclasses
import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

from sgrl import experts
from sgrl.experts import DatasetError, ExpertStates


class CountingEnv(gym.Env):
    """A tiny gymnasium env: frame t is filled with t; episode e lasts 3 + seed % 4 steps."""

    observation_space = gym.spaces.Box(0, 255, (80, 80, 1), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.length = 0, 3 + seed % 4
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        return self._obs(), float(action), done and self.t % 2 == 0, done and self.t % 2 == 1, {}

    def _obs(self):
        return np.full((80, 80, 1), self.t, np.uint8)


def _collect_fake(**kw):
    kw = {"task": "basic", "profile": "paper", "expert": "fake", "progress": False, **kw}
    return experts.collect(CountingEnv(), lambda obs, priv: 1, **kw)


@pytest.fixture
def fake_file(tmp_path):
    dataset = _collect_fake(max_episodes=20, max_pairs=50, epsilon=0.3)
    return experts.save(tmp_path / "d.npz", dataset), dataset


# --------------------------------------------------------------------------- format


def test_round_trip_fake(fake_file):
    path, dataset = fake_file
    states = experts.load_states(path, task="basic", profile="paper")
    for name in ("frames", "pairs", "episode_starts", "returns"):
        np.testing.assert_array_equal(getattr(states, name), dataset.arrays[name])
    np.testing.assert_array_equal(experts.load_actions(path), dataset.arrays["actions"])
    assert states.meta["task"] == "basic" and states.meta["expert"] == "fake"
    assert not states.frames.flags.writeable


def _rewrite(path, *, meta_edit=None, arrays_edit=None, rehash=True):
    """Rewrites a saved file with edited arrays/meta, re-signing it unless rehash=False."""
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    if arrays_edit:
        arrays_edit(arrays)
    if rehash:
        meta["array_sha256"] = {k: experts._array_digest(v) for k, v in arrays.items()}
    if meta_edit:
        meta_edit(meta)
    if rehash:
        meta["checksum"] = experts._meta_checksum(meta)
    np.savez_compressed(path, **arrays, meta=experts._encode_meta(meta))


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


@pytest.mark.parametrize(
    "edit, kwargs, message",
    [
        ({}, {"task": "corridor"}, "dataset is for task 'basic', but task 'corridor'"),
        ({}, {"profile": "vizdoom"}, "dataset is for profile 'paper', but profile 'vizdoom'"),
        ({"meta_edit": _set("format_version", 99)}, {}, "unknown format version 99"),
        (
            {"arrays_edit": lambda a: a.__setitem__("frames", a["frames"].astype(np.float32))},
            {},
            "'frames' has dtype float32, expected uint8",
        ),
        (
            {"arrays_edit": lambda a: a.__setitem__("frames", a["frames"][:, :40])},
            {},
            "'frames' has shape",
        ),
        (
            {"arrays_edit": lambda a: a.__setitem__("pairs", a["pairs"].astype(np.int64))},
            {},
            "'pairs' has dtype int64, expected int32",
        ),
        (
            {"arrays_edit": lambda a: a.__setitem__("returns", a["returns"][:-1])},
            {},
            "'returns' has shape",
        ),
        (
            {"arrays_edit": lambda a: a["frames"].__setitem__((0, 0, 0, 0), 77), "rehash": False},
            {},
            "checksum mismatch in array 'frames'",
        ),
        ({"meta_edit": _set("task", "health"), "rehash": False}, {}, "checksum mismatch in meta"),
        ({"arrays_edit": lambda a: a.pop("pairs")}, {}, "missing array 'pairs'"),
        (
            {"arrays_edit": lambda a: a["pairs"].__setitem__((1, 1), a["pairs"][1, 0] + 2)},
            {},
            "pairs are not consecutive",
        ),
    ],
)
def test_load_refuses(fake_file, edit, kwargs, message):
    path, _ = fake_file
    if edit:
        _rewrite(path, **edit)
    with pytest.raises(DatasetError, match=message) as info:
        experts.load_states(path, **kwargs)
    assert str(path) in str(info.value) and "python -m sgrl.experts" in str(info.value)


@pytest.mark.parametrize("keep", [0.3, 0.9, 0.999])
def test_load_refuses_truncated_file(fake_file, keep):
    path, _ = fake_file
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DatasetError, match="truncated"):
        experts.load_states(path)
    with pytest.raises(DatasetError, match="truncated"):
        experts.load_actions(path)


def test_load_refuses_missing_and_non_npz(tmp_path):
    with pytest.raises(DatasetError, match="no such expert dataset"):
        experts.load_states(tmp_path / "absent.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(DatasetError, match="truncated"):
        experts.load_states(tmp_path / "junk.npz")


def test_dataset_error_is_value_error():
    assert issubclass(DatasetError, ValueError)


# --------------------------------------------------------------------------- atomic write


def _crashing_writer(real):
    def write(file, arrays):
        real(file, arrays)  # a complete archive is in the temp file...
        file.write(b"partial")
        raise KeyboardInterrupt("simulated crash mid-write")  # ...but the job dies here

    return write


def test_atomic_write_crash_leaves_no_file(tmp_path, monkeypatch):
    dataset = _collect_fake(max_episodes=3)
    monkeypatch.setattr(experts, "_write_npz", _crashing_writer(experts._write_npz))
    with pytest.raises(KeyboardInterrupt):
        experts.save(tmp_path / "d.npz", dataset)
    assert list(tmp_path.iterdir()) == []  # neither the final name nor a temp file


def test_atomic_write_crash_keeps_existing_file(fake_file, monkeypatch):
    path, old = fake_file
    before = path.read_bytes()
    monkeypatch.setattr(experts, "_write_npz", _crashing_writer(experts._write_npz))
    with pytest.raises(KeyboardInterrupt):
        experts.save(path, _collect_fake(max_episodes=2, seed=5))
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.npz"]
    experts.load_states(path)


# --------------------------------------------------------------------------- no action leak


def test_states_api_exposes_no_actions(fake_file, monkeypatch):
    path, dataset = fake_file
    read = []
    real_getitem = np.lib.npyio.NpzFile.__getitem__

    def spy(self, key):
        read.append(key)
        return real_getitem(self, key)

    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", spy)
    states = experts.load_states(path)
    assert "actions" not in read
    # The object: exactly the contracted fields, none of them holds the actions.
    assert ExpertStates._fields == ("frames", "pairs", "episode_starts", "returns", "meta")
    assert not [n for n in dir(states) if "action" in n.lower()]
    assert not [k for k in states.meta if "action" in k.lower() and k != "num_actions"]
    actions = dataset.arrays["actions"]
    for value in states[:4]:
        assert value.shape != actions.shape or value.dtype != actions.dtype
    assert "sha256" not in json.dumps(dict(states.meta))


def test_corrupt_actions_do_not_affect_states(fake_file):
    path, _ = fake_file
    _rewrite(path, arrays_edit=lambda a: a["actions"].__setitem__(0, 2), rehash=False)
    experts.load_states(path)  # never reads the action array
    with pytest.raises(DatasetError, match="checksum mismatch in array 'actions'"):
        experts.load_actions(path)


# --------------------------------------------------------------------------- collection


def test_collect_stops_at_episode_limit():
    arrays = _collect_fake(max_episodes=4, max_pairs=10_000).arrays
    assert len(arrays["episode_starts"]) == 4
    assert np.all(arrays["terminated"] | arrays["truncated"])
    assert len(arrays["pairs"]) == len(arrays["frames"]) - 4


def test_collect_stops_at_pair_limit():
    arrays = _collect_fake(max_episodes=5000, max_pairs=11).arrays
    assert len(arrays["pairs"]) == 11
    assert not (arrays["terminated"][-1] or arrays["truncated"][-1])  # cut by the limit


def test_collect_is_deterministic_and_seeded():
    a, b = _collect_fake(max_episodes=6, seed=3), _collect_fake(max_episodes=6, seed=3)
    c = _collect_fake(max_episodes=6, seed=4)
    for name in a.arrays:
        np.testing.assert_array_equal(a.arrays[name], b.arrays[name])
    assert not np.array_equal(a.arrays["episode_seeds"], c.arrays["episode_seeds"])


def test_collect_epsilon_explores():
    greedy = _collect_fake(max_episodes=30, epsilon=0.0).arrays["actions"]
    explored = _collect_fake(max_episodes=30, epsilon=0.5).arrays["actions"]
    assert np.all(greedy == 1)
    assert 0.2 < np.mean(explored != 1) < 0.5  # ε · 2/3 of random picks differ


def test_dataset_is_frozen():
    dataset = _collect_fake(max_episodes=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        dataset.meta = {}


def test_npz_members(fake_file):
    path, _ = fake_file
    with zipfile.ZipFile(path) as z:
        names = sorted(n.removesuffix(".npy") for n in z.namelist())
    assert names == sorted([*experts._SPECS, "meta"])
