"""EnvGroup on the real engine: k environments per seed, stepped in parallel threads."""

import numpy as np

from sgrl import envs
from sgrl.actors import EnvGroup

SEEDS = [3, 4]


def _env():
    return envs.make("basic", "paper", timeout=60)


def _play(group: EnvGroup, steps: int):
    """Plays a fixed action pattern (a function of seed, stream and step), resetting where
    episodes end; returns the trajectory as arrays [steps, rows, ...]."""
    k = group.streams
    seed = np.repeat(SEEDS, k)
    stream = np.tile(np.arange(k), len(SEEDS))
    group.reset_all()
    out = []
    for t in range(steps):
        actions = (7 * t + 3 * seed + 5 * stream + t * t // 5) % 3
        obs, reward, term, trunc, finished = group.step(actions)
        out.append((obs.copy(), reward, term | trunc, finished))
        group.reset_rows(np.flatnonzero(term | trunc))
    return [np.stack(x) for x in zip(*out, strict=True)]


def test_threads_step_exactly_as_in_turn_and_stream_zero_is_the_one_stream_run():
    groups = {"threads": EnvGroup(_env, SEEDS, 1, 60.0, streams=2),
              "in_turn": EnvGroup(_env, SEEDS, 1, 60.0, streams=2, workers=1),
              "one": EnvGroup(_env, SEEDS, 1, 60.0)}
    try:
        assert groups["threads"].pool is not None and groups["in_turn"].pool is None
        runs = {name: _play(g, 40) for name, g in groups.items()}
        seeds = {name: g.episode_seed.copy() for name, g in groups.items()}
    finally:
        for g in groups.values():
            g.close()
    for a, b in zip(runs["threads"], runs["in_turn"], strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(seeds["threads"], seeds["in_turn"])
    assert runs["threads"][2].sum() >= 4, "too few episodes ended to exercise the resets"
    # Rows are s * k + j. Stream 0 of each seed is the one-stream group's environment
    # (SeedSequence [seed, purpose]): the same episodes, frame for frame.
    for a, b in zip(runs["threads"], runs["one"], strict=True):
        np.testing.assert_array_equal(a[:, ::2], b)
    np.testing.assert_array_equal(seeds["threads"][::2], seeds["one"])
    # Stream 1 plays other episodes.
    assert not np.array_equal(seeds["threads"][1::2], seeds["one"])
    assert groups["one"].per_seed(np.arange(2)).tolist() == [0, 1]
    assert groups["threads"].per_seed(np.array([1, 2, 3, 4])).tolist() == [3, 7]
