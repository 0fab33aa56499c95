"""Test-time evaluation: memory dropout masks, no recompilation, who reads expert actions."""

import dataclasses

import chex
import jax
import numpy as np
import pytest

from sgrl import evaluation as E
from sgrl import learner as L
from sgrl import subgoals


def test_dropout_keeps_the_fraction_per_seed_nested_and_seeded():
    mask = np.ones((3, 300), bool)
    mask[1, ::2] = False  # a half-data seed: 150 valid pairs
    seeds = [0, 1, 2]
    masks = {k: E.dropout_mask(mask, seeds, k) for k in (1.0, 0.5, 0.1)}
    for keep, m in masks.items():
        assert m.shape == mask.shape and not (m & ~mask).any()  # a subset of the trained mask
        np.testing.assert_array_equal(m.sum(1), np.round(keep * mask.sum(1)))
    assert not (masks[0.1] & ~masks[0.5]).any() and not (masks[0.5] & ~masks[1.0]).any()
    assert not np.array_equal(masks[0.5][0], masks[0.5][2])  # each seed draws its own
    np.testing.assert_array_equal(masks[0.5], E.dropout_mask(mask, seeds, 0.5))  # seeded
    # A seed's pairs do not depend on which other seeds are evaluated beside it.
    np.testing.assert_array_equal(masks[0.5][2], E.dropout_mask(mask[2:], [2], 0.5)[0])
    assert E.dropout_mask(mask, seeds, 1e-6).sum(1).min() == 1
    with pytest.raises(ValueError, match="keep"):
        E.dropout_mask(mask, seeds, 0.0)


def test_episode_seeds_prefix_stable_and_per_seed():
    np.testing.assert_array_equal(E.episode_seeds(3, 5), E.episode_seeds(3, 100)[:5])
    assert not np.array_equal(E.episode_seeds(3, 5), E.episode_seeds(4, 5))


def test_dropout_evaluation_does_not_recompile():
    from sgrl import envs

    S, A = 2, 4
    lcfg = L.LearnerConfig(head="factorized", num_actions=A)
    params = jax.vmap(lambda k: L.init(k, lcfg))(jax.random.split(jax.random.key(0), S)).params
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (41, 80, 80, 1), dtype=np.uint8)
    memory = subgoals.broadcast_seeds(
        subgoals.make_memory(frames, np.stack([np.arange(40), np.arange(1, 41)], 1)), S)
    act = chex.assert_max_traces(L.make_act_seeds(lcfg), n=1)
    evaluator = E.Evaluator(lcfg, lambda: envs.make("basic", "paper", timeout=40), [0, 1],
                            act_fn=act)
    try:
        out = {}
        for keep in (1.0, 0.5, 0.1):
            m = memory.replace(mask=E.dropout_mask(np.asarray(memory.mask), [0, 1], keep))
            out[keep] = evaluator.run(params, m, episodes=2)
            assert out[keep].shape == (S, 2)
        again = evaluator.run(params, memory, episodes=2)  # same episodes and keys
    finally:
        evaluator.close()
    np.testing.assert_array_equal(out[1.0], again)


@pytest.mark.slow
def test_only_lfd_reads_expert_actions(expert_file, tmp_path, monkeypatch):
    from sgrl import datasets
    from sgrl.config import preset
    from sgrl.train import train

    calls = []
    real = datasets.load_actions

    def spy(path, *args, **kwargs):
        calls.append(str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(datasets, "load_actions", spy)
    base = dataclasses.replace(preset("smoke"), epochs=1, steps_per_epoch=12, plot=False,
                               expert=str(expert_file))
    for agent in ("ours", "ours-half-data"):
        train(dataclasses.replace(base, agent=agent, run_dir=str(tmp_path / agent)))
    assert calls == []  # ours has no path to the expert's actions
    train(dataclasses.replace(base, agent="lfd", run_dir=str(tmp_path / "lfd")))
    assert calls == [str(expert_file)]


def test_a_run_directory_without_checkpoints_is_refused_and_left_as_it_was(tmp_path):
    """A committed unit holds its config.json and no checkpoints: load_trained names the
    problem and creates nothing there (probes read it this way)."""
    import shutil
    from pathlib import Path

    from sgrl.runs import RunError, load_config, load_trained

    unit = Path(__file__).parents[1] / "results/study/defend_center/dqn/seed0"
    shutil.copy(unit / "config.json", tmp_path / "config.json")
    cfg, lcfg = load_config(tmp_path)
    assert (cfg.task, lcfg.head, lcfg.num_actions) == ("defend_center", "q", 4)
    with pytest.raises(RunError, match="has no checkpoint yet"):
        load_trained(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]
