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


def test_each_transition_is_written_once_complete_with_its_guidance(tmp_path, expert_file):
    """A memory agent's transition enters the replay once, with the guidance reward of
    its own step: r^i of every stored slot equals the learner's r^i recomputed from the
    slot's frame and the next one (parameters held fixed: no updates here). Held
    transitions (one per environment whose episode goes on) are not in the replay yet."""
    import dataclasses

    import jax

    from sgrl import parallel
    from sgrl.config import preset, resolve
    from sgrl.train import Run

    cfg = resolve(dataclasses.replace(
        preset("smoke"), agent="ours", expert=str(expert_file), envs_per_seed=2,
        steps_per_epoch=48, run_dir=str(tmp_path / "run")), backend=parallel.backend())
    run = Run(cfg)
    try:
        run.actor.start()
        run.refresh_memory()  # (the memory's keys: as at the start of every epoch)
        for _ in range(0, 48, 2):  # 24 steps of both environments, no learning
            run.collect()
        params, replay, actor = run.state.params, run.replay, run.actor
        stored = int(replay.valid.sum())
        episodes = sum(len(r) for r in run.stats.train_returns)
        assert episodes >= 1, "no episode ended: the final-state path is not exercised"
        assert stored + int(actor.carry.pending.sum()) == 48  # every step once: stored or held
        assert actor.carry.pending.sum() == 2  # (neither episode ends at the last step here)
        assert run.stats.guidance_count == stored

        def aux_of(frame):
            obs = np.broadcast_to(frame, (1, 2, *frame.shape))
            _, aux = run.learner.act(params, run.memory, obs, run.act_keys, 0, 0.0)
            return aux["guide_x"][:, :1], aux["guide_g"][:, :1]

        C = replay.capacity
        for row, slot in zip(*np.nonzero(replay.valid), strict=True):
            x_t, g_t = aux_of(replay.frames[row, slot])
            x_tp1, _ = aux_of(replay.frames[row, (slot + 1) % C])
            r_i = float(np.asarray(run.learner.guidance(params, x_t, x_tp1, g_t))[0, 0])
            np.testing.assert_allclose(replay.guidance[row, slot], r_i, rtol=1e-4, atol=1e-5)
        assert np.abs(replay.guidance[replay.valid]).max() > 0
    finally:
        run.close()
        jax.clear_caches()
