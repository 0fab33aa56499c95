"""The host replay: n-step windows, episode ends, wrap-around, per-seed sampling."""

import numpy as np
import pytest

from sgrl.replay import Replay

OBS = (2, 2, 1)


def _frame(v):
    return np.full(OBS, v, np.uint8)


def _fill(buf, episodes, seed_row=0):
    """Writes episodes of (length, end) into every seed; frame value = global counter."""
    S = buf.num_seeds
    counter = 1
    first = True
    for length, end in episodes:
        buf.start(np.stack([_frame(counter)] * S), None if first else np.ones(S, bool))
        first = False
        counter += 1
        for t in range(length):
            last = t == length - 1
            buf.add(np.full(S, t, np.int32), np.full(S, counter, np.float32),
                    np.full(S, -counter, np.float32),
                    np.full(S, last and end == "term"), np.full(S, last and end == "trunc"),
                    np.stack([_frame(counter)] * S))
            counter += 1


def test_window_cut_by_termination_has_no_bootstrap_step():
    buf = Replay(1, 32, OBS, 3, [0])
    _fill(buf, [(2, "term"), (4, "trunc")])
    # slot 0: frame 1 -> transitions t=0 (r=2) and t=1 (r=3, terminated) -> frame 3 (slot 2)
    b = buf.gather(np.array([[0, 1]]))
    np.testing.assert_array_equal(b.rewards[0], [[2, 3, 0], [3, 0, 0]])
    np.testing.assert_array_equal(b.terminated[0], [[0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(b.truncated[0], np.zeros((2, 3)))
    np.testing.assert_array_equal(b.obs_tpn[0, :, 0, 0, 0], [3, 3])
    np.testing.assert_array_equal(b.obs[0, :, 0, 0, 0], [1, 2])
    np.testing.assert_array_equal(b.obs_tp1[0, :, 0, 0, 0], [2, 3])
    np.testing.assert_array_equal(b.guidance[0], [[-2, -3, 0], [-3, 0, 0]])


def test_window_cut_by_truncation_bootstraps_from_the_last_frame():
    buf = Replay(1, 32, OBS, 3, [0])
    _fill(buf, [(2, "term"), (4, "trunc")])
    # second episode: frame 4 in slot 3, transitions at slots 3..6, final frame in slot 7.
    b = buf.gather(np.array([[3, 5, 6]]))
    np.testing.assert_array_equal(b.truncated[0], [[0, 0, 0], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(b.terminated[0], np.zeros((3, 3)))
    np.testing.assert_array_equal(b.obs_tpn[0, :, 0, 0, 0], [7, 8, 8])
    # the terminal frame of episode 1 (slot 2) is not sampleable; nor is the last one
    assert not buf.valid[0, 2] and not buf.valid[0, 7]
    assert buf.size()[0] == 6


def test_window_stops_at_the_write_head_as_a_truncation():
    buf = Replay(1, 32, OBS, 5, [0])
    _fill(buf, [(3, "none")])  # episode still running: frames in slots 0..3, head at 3
    b = buf.gather(np.array([[1]]))
    np.testing.assert_array_equal(b.rewards[0, 0], [3, 4, 0, 0, 0])
    np.testing.assert_array_equal(b.truncated[0, 0], [0, 1, 0, 0, 0])
    assert b.obs_tpn[0, 0, 0, 0, 0] == 4


def test_wrap_around_keeps_windows_inside_new_data():
    cap = 8
    buf = Replay(1, cap, OBS, 3, [0])
    _fill(buf, [(20, "none")])  # 21 frames into 8 slots
    head = buf.head[0]
    assert buf.size()[0] == cap - 1 and not buf.valid[0, head]
    idx = np.array([[(head - 1) % cap, (head - 3) % cap, (head + 1) % cap]])
    b = buf.gather(idx)
    # newest transition: one step, cut at the head
    np.testing.assert_array_equal(b.truncated[0, 0], [1, 0, 0])
    # three steps back: a full window, no end flag, bootstrap from the head frame
    np.testing.assert_array_equal(b.truncated[0, 1], [0, 0, 0])
    assert b.obs_tpn[0, 1, 0, 0, 0] == b.obs_tpn[0, 0, 0, 0, 0] == 21
    # the oldest slot: a full window of consecutive frames of old data
    vals = b.obs[0, 2, 0, 0, 0], b.obs_tp1[0, 2, 0, 0, 0], b.obs_tpn[0, 2, 0, 0, 0]
    assert vals[1] == vals[0] + 1 and vals[2] == vals[0] + 3


def test_frames_are_stored_once():
    buf = Replay(2, 64, (80, 80, 1), 5, [0, 1])
    assert buf.frames.shape == (2, 64, 80, 80, 1) and buf.frames.dtype == np.uint8
    # one frame per slot plus small per-slot fields: nothing like a second obs array
    assert buf.bytes_per_seed() < 64 * (80 * 80 + 32)


def test_seeds_sample_independently_and_reproducibly():
    buf = Replay(3, 64, OBS, 2, [0, 1, 0])
    _fill(buf, [(30, "term")])
    b = buf.sample(16)
    assert b.obs.shape == (3, 16, *OBS) and b.rewards.shape == (3, 16, 2)
    assert not np.array_equal(b.action[0], b.action[1])  # different seeds, different draws
    np.testing.assert_array_equal(b.action[0], b.action[2])  # same sampling seed, same draws
    solo = Replay(1, 64, OBS, 2, [1])
    _fill(solo, [(30, "term")])
    np.testing.assert_array_equal(solo.sample(16).action[0], b.action[1])


def test_state_dict_round_trip_resumes_the_sampling_stream():
    buf = Replay(2, 32, OBS, 3, [4, 5])
    _fill(buf, [(10, "trunc"), (5, "none")])
    buf.sample(4)
    arrays = {k: v.copy() for k, v in buf.state_dict().items()}
    rng = buf.rng_states()
    expect = buf.sample(8)
    other = Replay(2, 32, OBS, 3, [9, 9])
    other.load_state_dict(arrays, rng)
    got = other.sample(8)
    for a, b in zip(expect, got, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="capacity"):
        Replay(1, 4, OBS, 5, [0])
    buf = Replay(1, 16, OBS, 3, [0])
    with pytest.raises(RuntimeError, match="start"):
        buf.add(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1, bool), np.zeros(1, bool),
                np.zeros((1, *OBS), np.uint8))


def test_streams_are_rings_of_their_own_and_a_seed_samples_across_them():
    """k environments per seed: rows s*k + j, capacity/k slots each, sampled as one buffer."""
    S, k, C = 2, 2, 32
    buf = Replay(S, C, OBS, 3, [0, 1], streams=k)
    assert buf.frames.shape == (S * k, C // k, *OBS) and buf.num_rows == S * k
    # Row r's frame values live in [60 r, 60 r + 59]: a window that crossed rows would mix.
    buf.start(np.stack([_frame(60 * r) for r in range(S * k)]))
    for t in range(1, 40):
        ended = np.array([t % 7 == 0, False, t % 5 == 0, False])
        buf.add(np.arange(S * k, dtype=np.int32), np.full(S * k, t, np.float32),
                np.zeros(S * k, np.float32), ended, np.zeros(S * k, bool),
                np.stack([_frame(60 * r + t) for r in range(S * k)]))
        if ended.any():
            buf.start(np.stack([_frame(60 * r + 50) for r in range(S * k)]), ended)
    assert buf.size().shape == (S,)
    np.testing.assert_array_equal(buf.size(), buf.valid.reshape(S, -1).sum(1))
    b = buf.sample(256)
    rows = b.action  # the action stored is the row number
    assert set(np.unique(rows[0])) == {0, 1} and set(np.unique(rows[1])) == {2, 3}
    for x in (b.obs, b.obs_tp1, b.obs_tpn):
        np.testing.assert_array_equal(x[..., 0, 0, 0] // 60, rows)  # never another row's
    # One stream is the one-stream buffer, draw for draw.
    one = Replay(1, 16, OBS, 3, [5], streams=1)
    same = Replay(1, 16, OBS, 3, [5])
    _fill(one, [(20, "none")])
    _fill(same, [(20, "none")])
    np.testing.assert_array_equal(one.sample(8).obs, same.sample(8).obs)
    with pytest.raises(ValueError, match="split evenly over 3 stream"):
        Replay(1, 32, OBS, 3, [0], streams=3)


def test_s_tp2_is_gathered_only_when_asked():
    plain, ahead = Replay(1, 32, OBS, 3, [0]), Replay(1, 32, OBS, 3, [0], with_tp2=True)
    for buf in (plain, ahead):
        _fill(buf, [(4, "term")])
    assert plain.gather(np.array([[0, 1]])).obs_tp2 is None
    # Frames 1..5 in slots 0..4: the window at slot k reads frame k + 3 two steps on.
    b = ahead.gather(np.array([[0, 1]]))
    np.testing.assert_array_equal(b.obs_tp2[0, :, 0, 0, 0], [3, 4])
    np.testing.assert_array_equal(b.terminated[0, :, 0], [0, 0])  # step t+1 in the window
