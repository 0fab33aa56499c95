"""Expert datasets on the real engine: round trip, every refusal, atomic write, limits,
no action leak, and each scripted expert against a random policy."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from sgrl import datasets, envs, experts, scripted
from sgrl.datasets import DatasetError, ExpertStates


def ALWAYS_ATTACK(obs, privileged):  # noqa: N802  (basic: action 1 presses ATTACK)
    return 1


def IDLE(obs, privileged):  # noqa: N802  (action 0 is the no-op)
    return 0


@pytest.fixture(scope="module")
def basic_env():
    env = envs.make("basic", privileged=True)
    yield env
    env.close()


def _collect(env, policy=None, **kw):
    policy = policy or scripted.scripted_expert(env.task)
    kw = {"task": env.task.name, "profile": "paper", "expert": "scripted", "progress": False, **kw}
    return experts.collect(env, policy, **kw)


@pytest.fixture(scope="module")
def basic_dataset(basic_env):
    return _collect(basic_env, max_episodes=4, max_pairs=10_000, epsilon=0.2)


@pytest.fixture
def saved_file(tmp_path, basic_dataset):
    """A real collected basic dataset, saved to a temp directory."""
    return datasets.save(tmp_path / "d.npz", basic_dataset), basic_dataset


# --------------------------------------------------------------------------- format


def test_round_trip(saved_file):
    path, dataset = saved_file
    states = datasets.load_states(path, task="basic", profile="paper")
    for name in ("frames", "pairs", "episode_starts", "returns"):
        np.testing.assert_array_equal(getattr(states, name), dataset.arrays[name])
    np.testing.assert_array_equal(datasets.load_actions(path), dataset.arrays["actions"])
    assert states.meta["task"] == "basic" and states.meta["expert"] == "scripted"
    assert states.meta["num_actions"] == 4 and states.frames.shape[1:] == (80, 80, 1)
    assert not states.frames.flags.writeable
    assert len(states.pairs) == len(states.frames) - len(states.episode_starts)


def _rewrite(path, *, meta_edit=None, arrays_edit=None, rehash=True):
    """Rewrites a saved file with edited arrays/meta, re-signing it unless rehash=False."""
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    if arrays_edit:
        arrays_edit(arrays)
    if rehash:
        meta["array_sha256"] = {k: datasets._array_digest(v) for k, v in arrays.items()}
    if meta_edit:
        meta_edit(meta)
    if rehash:
        meta["checksum"] = datasets._meta_checksum(meta)
    np.savez_compressed(path, **arrays, meta=datasets._encode_meta(meta))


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
def test_load_refuses(saved_file, edit, kwargs, message):
    path, _ = saved_file
    if edit:
        _rewrite(path, **edit)
    with pytest.raises(DatasetError, match=message) as info:
        datasets.load_states(path, **kwargs)
    assert str(path) in str(info.value) and "python -m sgrl.experts" in str(info.value)


@pytest.mark.parametrize("keep", [0.3, 0.9, 0.999])
def test_load_refuses_truncated_file(saved_file, keep):
    path, _ = saved_file
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DatasetError, match="truncated"):
        datasets.load_states(path)
    with pytest.raises(DatasetError, match="truncated"):
        datasets.load_actions(path)


def test_load_refuses_missing_and_non_npz(tmp_path):
    with pytest.raises(DatasetError, match="no such expert dataset"):
        datasets.load_states(tmp_path / "absent.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(DatasetError, match="truncated"):
        datasets.load_states(tmp_path / "junk.npz")


def test_dataset_error_is_value_error():
    assert issubclass(DatasetError, ValueError)


# --------------------------------------------------------------------------- atomic write


def _crashing_writer(real):
    def write(file, arrays):
        real(file, arrays)  # a complete archive is in the temp file...
        file.write(b"partial")
        raise KeyboardInterrupt("simulated crash mid-write")  # ...but the job dies here

    return write


def test_atomic_write_crash_leaves_no_file(tmp_path, monkeypatch, basic_dataset):
    dataset = basic_dataset
    monkeypatch.setattr(datasets, "_write_npz", _crashing_writer(datasets._write_npz))
    with pytest.raises(KeyboardInterrupt):
        datasets.save(tmp_path / "d.npz", dataset)
    assert list(tmp_path.iterdir()) == []  # neither the final name nor a temp file


def test_atomic_write_crash_keeps_existing_file(saved_file, monkeypatch, basic_env):
    path, _ = saved_file
    before = path.read_bytes()
    monkeypatch.setattr(datasets, "_write_npz", _crashing_writer(datasets._write_npz))
    with pytest.raises(KeyboardInterrupt):
        datasets.save(path, _collect(basic_env, max_episodes=1, seed=5))
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.npz"]
    datasets.load_states(path)


# --------------------------------------------------------------------------- no action leak


def test_states_api_exposes_no_actions(saved_file, monkeypatch):
    path, dataset = saved_file
    read = []
    real_getitem = np.lib.npyio.NpzFile.__getitem__

    def spy(self, key):
        read.append(key)
        return real_getitem(self, key)

    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", spy)
    states = datasets.load_states(path)
    assert "actions" not in read
    # The object: exactly the contracted fields, none of them holds the actions.
    assert ExpertStates._fields == ("frames", "pairs", "episode_starts", "returns", "meta")
    assert not [n for n in dir(states) if "action" in n.lower()]
    assert not [k for k in states.meta if "action" in k.lower() and k != "num_actions"]
    actions = dataset.arrays["actions"]
    for value in states[:4]:
        assert value.shape != actions.shape or value.dtype != actions.dtype
    assert "sha256" not in json.dumps(dict(states.meta))


def test_corrupt_actions_do_not_affect_states(saved_file):
    path, _ = saved_file
    _rewrite(path, arrays_edit=lambda a: a["actions"].__setitem__(0, 2), rehash=False)
    datasets.load_states(path)  # never reads the action array
    with pytest.raises(DatasetError, match="checksum mismatch in array 'actions'"):
        datasets.load_actions(path)


# --------------------------------------------------------------------------- collection


def test_collect_stops_at_episode_limit(basic_dataset):
    arrays = basic_dataset.arrays  # max_episodes=4 reached long before 10,000 pairs
    assert len(arrays["episode_starts"]) == 4 and len(arrays["pairs"]) < 10_000
    assert np.all(arrays["terminated"] | arrays["truncated"])
    assert len(arrays["pairs"]) == len(arrays["frames"]) - 4


def test_collect_stops_at_pair_limit(basic_env):
    arrays = _collect(basic_env, IDLE, max_episodes=5000, max_pairs=120, epsilon=0.0).arrays
    assert len(arrays["pairs"]) == 120  # an idle episode times out after 350 / 4 → 88 steps
    assert len(arrays["episode_starts"]) == 2
    assert not (arrays["terminated"][-1] or arrays["truncated"][-1])  # cut by the limit


def test_collect_is_deterministic_and_seeded(basic_env):
    a, b = (_collect(basic_env, max_pairs=60, seed=3) for _ in range(2))
    c = _collect(basic_env, max_pairs=60, seed=4)
    for name in set(a.arrays) - {"frames"}:
        np.testing.assert_array_equal(a.arrays[name], b.arrays[name])
    # Game logic is seeded; the renderer's particles (bullet puffs) are not, so a
    # few pixels of a frame may differ between two runs of the same episode.
    same = np.all(a.arrays["frames"] == b.arrays["frames"], axis=(1, 2, 3))
    assert same.mean() > 0.9
    assert not np.array_equal(a.arrays["episode_seeds"], c.arrays["episode_seeds"])
    assert a.arrays["frames"].std() > 0  # real frames, not a blank screen


def test_collect_epsilon_explores(basic_env):
    greedy = _collect(basic_env, ALWAYS_ATTACK, max_pairs=100, epsilon=0.0).arrays["actions"]
    explored = _collect(basic_env, ALWAYS_ATTACK, max_pairs=400, epsilon=0.5).arrays["actions"]
    assert np.all(greedy == 1)
    assert 0.25 < np.mean(explored != 1) < 0.5  # ε · 3/4 of the random picks differ


def test_dataset_is_frozen(basic_dataset):
    with pytest.raises(dataclasses.FrozenInstanceError):
        basic_dataset.meta = {}


def test_npz_members(saved_file):
    path, _ = saved_file
    with zipfile.ZipFile(path) as z:
        names = sorted(n.removesuffix(".npy") for n in z.namelist())
    assert names == sorted([*datasets._SPECS, "meta"])


# --------------------------------------------------------------------------- experts vs random

# task -> (episodes, margin): the scripted expert's mean return over the fixed
# evaluation seeds must exceed the random policy's by `margin` (100-episode
# scores in docs/experts.md: basic 77.8 vs -194, corridor 2263 vs 165, defend_center
# 22.2 vs 0.1, health 2100 vs 370, predict_position 0.63 vs 0.09).
BEATS_RANDOM = {
    "basic": (10, 100.0),
    "corridor": (4, 1000.0),
    "defend_center": (4, 8.0),
    "health": (3, 800.0),
    "predict_position": (20, 0.3),
}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(BEATS_RANDOM))
def test_scripted_expert_beats_random(task):
    episodes, margin = BEATS_RANDOM[task]
    with envs.make(task, privileged=True) as env:
        expert, _, _ = experts.evaluate(env, scripted.scripted_expert(env.task), episodes)
        random, _, _ = experts.evaluate(env, experts.RandomPolicy(env.action_space.n), episodes)
    assert expert > random + margin, (task, expert, random)
