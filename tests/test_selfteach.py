"""Self-teaching: μ reproduces its labels, labels are Q's greedy actions, seeds are independent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import learner as L
from sgrl import selfteach as ST
from sgrl import subgoals

HW, A = 20, 4  # small frames (the encoder takes any size >= 15): seconds, not minutes


def _stripes(rng, S, M):
    """Frames whose brightest of A vertical stripes is the label: a learnable rule."""
    labels = rng.integers(0, A, (S, M))
    frames = rng.integers(0, 60, (S, M, HW, HW, 1)).astype(np.uint8)
    for s in range(S):
        for m in range(M):
            frames[s, m, :, labels[s, m] * 5:(labels[s, m] + 1) * 5] += 150
    return frames, labels.astype(np.int32)


def _teacher(S):
    lcfg = L.LearnerConfig(head="factorized", num_actions=A)
    params = jax.vmap(lambda k: L.init(k, lcfg, (HW, HW, 1)))(
        jax.random.split(jax.random.key(0), S)).params
    frames = np.random.default_rng(1).integers(0, 256, (33, HW, HW, 1), dtype=np.uint8)
    memory = subgoals.broadcast_seeds(
        subgoals.make_memory(frames, np.stack([np.arange(32), np.arange(1, 33)], 1)), S)
    axes = subgoals.seed_axes(memory)
    memory = jax.jit(jax.vmap(L.make_refresh(lcfg), in_axes=(0, axes), out_axes=axes))(
        params, memory)
    return lcfg, params, memory


def _greedy(lcfg, params, memory, states):
    """argmax of `act` at ε = 0 for each state of each seed, i32[S, M]."""
    act = L.make_act(lcfg)
    axes = None if memory is None else subgoals.seed_axes(memory)
    one = lambda p, m, o, k: act(p, m, o, k, 0.0)[0]  # noqa: E731
    per_seed = jax.vmap(one, in_axes=(None, None, 0, 0))
    S, M = states.shape[:2]
    keys = jax.random.split(jax.random.key(7), S * M).reshape(S, M)
    return np.asarray(jax.jit(jax.vmap(per_seed, in_axes=(0, axes, 0, 0)))(
        params, memory, states, keys))


@pytest.mark.slow
def test_student_reproduces_labelling_policy():
    lcfg, teacher, _ = _teacher(2)
    states, labels = _stripes(np.random.default_rng(0), 2, 64)
    scfg = ST.SelfTeachConfig(steps=150, batch_size=32, lr=3e-3, init="fresh")
    params, info = ST.train_student([0, 1], lcfg, teacher, states, labels, scfg)
    assert (info["agreement"] >= 0.95).all(), info
    # μ acting greedily (as the evaluation acts, no memory) takes the labelled actions.
    acted = _greedy(ST.student_config(lcfg), params, None, states)
    assert (acted == labels).mean(axis=1).min() >= 0.95


@pytest.mark.slow
def test_labels_are_greedy_q_actions_and_learned_init_keeps_teacher():
    lcfg, teacher, memory = _teacher(2)
    states = np.random.default_rng(2).integers(0, 256, (2, 48, HW, HW, 1), dtype=np.uint8)
    labels = ST.label_seeds(lcfg, teacher, memory, states)
    np.testing.assert_array_equal(labels, _greedy(lcfg, teacher, memory, states))
    before = jax.tree.map(np.asarray, teacher)
    scfg = ST.SelfTeachConfig(steps=20, batch_size=32, lr=3e-3, init="learned")
    params, _ = ST.train_student([0, 1], lcfg, teacher, states, labels, scfg)
    assert not np.allclose(params["encoder"]["params"]["dense"]["kernel"],
                           before["encoder"]["params"]["dense"]["kernel"])  # fine-tuned
    # The student's encoder started as a copy: the teacher is intact (not donated).
    jax.tree.map(np.testing.assert_array_equal, before, jax.tree.map(np.asarray, teacher))


@pytest.mark.slow
def test_seed_vmap_equals_single_seed():
    lcfg, teacher, _ = _teacher(2)
    states, labels = _stripes(np.random.default_rng(3), 2, 32)
    scfg = ST.SelfTeachConfig(steps=8, batch_size=16, init="fresh")
    both, _ = ST.train_student([0, 1], lcfg, teacher, states, labels, scfg)
    one_teacher = jax.tree.map(lambda x: x[1:], teacher)
    alone, _ = ST.train_student([1], lcfg, one_teacher, states[1:], labels[1:], scfg)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[1], b[0], rtol=1e-4, atol=1e-5),
                 both, alone)
    # ...and the two seeds are different runs (own init, own minibatches).
    assert not np.allclose(both["policy"]["params"]["Dense_0"]["kernel"][0],
                           both["policy"]["params"]["Dense_0"]["kernel"][1])


def test_last_states_newest_acted_on_oldest_first():
    C = 6
    frames = np.arange(2 * C, dtype=np.uint8).reshape(2, C, 1, 1, 1)
    valid = np.array([[1, 1, 0, 1, 1, 0], [1, 1, 1, 1, 1, 1]], bool)
    head = np.array([5, 2])  # seed 0: newest frame at slot 5; seed 1 has wrapped
    out = ST.last_states({"frames": frames, "valid": valid, "head": head}, 3)
    np.testing.assert_array_equal(out[:, :, 0, 0, 0], [[1, 3, 4], [C + 5, C + 0, C + 1]])
    # Fewer states than asked: the minimum over seeds, so the result stays [S, M'].
    assert ST.last_states({"frames": frames, "valid": valid, "head": head}, 99).shape[1] == 4


def test_config_checks():
    with pytest.raises(ValueError, match="init"):
        ST.SelfTeachConfig(init="pretrained")
    with pytest.raises(ValueError, match="teacher"):
        ST.SelfTeachConfig(teacher="worst")
    assert jnp.asarray(ST.SelfTeachConfig().states) == 10_000


def test_last_states_interleave_a_seeds_streams_newest_first():
    C = 4  # one seed, two streams of 4 slots; frame value = 10 * stream + step
    frames = np.array([[0, 1, 2, 3], [10, 11, 12, 13]], np.uint8).reshape(2, C, 1, 1, 1)
    valid = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)
    head = np.array([3, 3])
    out = ST.last_states({"frames": frames, "valid": valid, "head": head}, 4, streams=2)
    np.testing.assert_array_equal(out[0, :, 0, 0, 0], [11, 1, 12, 2])
    assert ST.last_states({"frames": frames, "valid": valid, "head": head}, 99,
                          streams=2).shape[:2] == (1, 6)
