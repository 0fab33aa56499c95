"""What a finished run's best and latest models do on the agent's own states.

For seed 0 of a ``dqn``-learner run (``dqn``, ``beyond-idm``): each model (``best``, the
one its per-epoch evaluation ranked first, and ``latest``) plays E test episodes
(ε = 0.05, the test episodes of ``sgrl.evaluation``). The probe prints their returns,
steps per episode, the frequencies of the actions taken and how often a sideways action
reverses the one before it (``reversals``; for the expert's dataset too). Then both
models' greedy actions and Q spread (max − min over actions) on 512 of the agent's own
states (the newest replay) and 512 of the expert's, and how often the two agree there.

    python -m experiments.policy_probe runs/study/defend_center/dqn/seed11 --episodes 30

It reads a checkpoint and plays the engine; it writes nothing.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import tyro

from sgrl import datasets, envs, evaluation
from sgrl import learner as L
from sgrl.runs import load_replay, load_trained
from sgrl.tasks import get_task

OPPOSITES = (("TURN_RIGHT", "TURN_LEFT"), ("MOVE_RIGHT", "MOVE_LEFT"))


@dataclasses.dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """A finished run directory (seed 0 of it)."""
    episodes: int = 30
    """Test episodes per model."""


def reversals(buttons: tuple[str, ...], actions: np.ndarray) -> float | None:
    """The fraction of sideways actions (the task's first pair of opposite buttons, turns
    or strafes) that reverse the sideways action before them, other steps skipped: 0 for
    a policy that sweeps one way, about 0.5 for one that picks a side at random, near 1
    for a left-right jitter. Episodes are concatenated (their joins count, 1 per
    episode). None where the task has no such pair or fewer than two sideways actions."""
    pair = next((p for p in OPPOSITES if set(p) <= set(buttons)), None)
    if pair is None:
        return None
    side = np.zeros(len(buttons) + 1)  # action i > 0 presses buttons[i - 1]
    side[buttons.index(pair[0]) + 1], side[buttons.index(pair[1]) + 1] = 1, -1
    s = side[np.asarray(actions)]
    s = s[s != 0]
    return round(float(np.mean(s[1:] != s[:-1])), 3) if len(s) > 1 else None


def frequencies(actions: np.ndarray, num_actions: int) -> list[float]:
    return (np.bincount(actions, minlength=num_actions) / len(actions)).round(3).tolist()


def play(ev: evaluation.Evaluator, trained, params, episodes: int) -> dict:
    """Seed 0's test episodes with ``params`` on ``ev`` (memory-free: a dqn-learner run)."""
    seed, cfg = trained.cfg.seed, trained.cfg
    one = jax.tree.map(lambda x: x[:1], params)
    taken: list[int] = []

    def act(obs, step):
        a = np.asarray(ev.act(one, None, obs[:, None], ev.base_keys, step,
                              evaluation.EVAL_EPSILON)[0][:, 0])
        taken.append(int(a[0]))
        return a

    returns = evaluation.play_episodes(ev.envs, [evaluation.episode_seeds(seed, episodes)],
                                       act)[0]
    buttons = get_task(cfg.task, cfg.profile).buttons
    return {"return_mean": round(float(np.mean(returns)), 2),
            "return_std": round(float(np.std(returns)), 2),
            "steps_per_episode": round(len(taken) / episodes, 1),
            "turn_reversals": reversals(buttons, np.asarray(taken)),
            "action_freq": frequencies(np.asarray(taken), trained.lcfg.num_actions)}


def greedy(lcfg, params, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Seed 0's greedy actions i32[N] and Q spread f32[N] on frames u8[N, h, w, 1]."""
    p = jax.tree.map(lambda v: v[0], params)
    q = np.asarray(L._head(lcfg).apply(p["q"], L.encoder(lcfg).apply(p["encoder"], x)))
    return q.argmax(1), q.max(1) - q.min(1)


def main(args: Args) -> None:
    trained = load_trained(args.run_dir)
    lcfg, A = trained.lcfg, trained.lcfg.num_actions
    if lcfg.head != "q":
        raise SystemExit(f"{args.run_dir}: policy_probe reads dqn-learner runs (dqn, "
                         f"beyond-idm); this one is {lcfg.head!r}")
    print(f"best model: epoch {int(trained.best_epoch[0])}, evaluated at "
          f"{float(trained.best_return[0]):.2f}; latest: step {trained.step}")
    cfg = trained.cfg  # one engine for both models: the same episodes, started once
    ev = evaluation.Evaluator(lcfg, envs.factory(cfg.task, cfg.profile, cfg.timeout),
                              [cfg.seed])
    try:
        for which, params in (("best", trained.best_params), ("latest", trained.params)):
            print(which, play(ev, trained, params, args.episodes))
    finally:
        ev.close()
    taken = datasets.load_actions(trained.cfg.expert)
    buttons = get_task(trained.cfg.task, trained.cfg.profile).buttons
    print(f"expert dataset: turn_reversals {reversals(buttons, taken)}, "
          f"action_freq {frequencies(taken, A)}")
    rep = load_replay(args.run_dir, trained)
    agent = rep["frames"][0][np.flatnonzero(rep["valid"][0])]
    expert = np.asarray(datasets.load_states(trained.cfg.expert).frames)
    for name, x in (("agent", agent), ("expert", expert)):
        x = x[::max(1, len(x) // 512)][:512]
        (gb, sb), (gl, sl) = (greedy(lcfg, p, x) for p in (trained.best_params, trained.params))
        print(f"{name} states ({len(x)}): greedy best {frequencies(gb, A)}, latest "
              f"{frequencies(gl, A)}; agree {np.mean(gb == gl):.3f}; Q spread best "
              f"{sb.mean():.3f}, latest {sl.mean():.3f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
