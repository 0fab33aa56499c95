"""Is a `beyond-disc` run's potential Φ = D(s) a guess at the value of a state?

Potential-based shaping helps where Φ ranks states as their value does: a step up in Φ is
then a step towards more return. On seed 0 of a finished run (its newest checkpoint's
replay and latest parameters), this probe computes each replay state's discounted task
return to go G_t (γ of the run; the episodes whose end the replay holds, an end by
timeout counted as an end), and prints Spearman's ρ of G with Φ(s) and, beside it, with
the run's own max_a Q(s) (what TD has learned), and D's mean on the agent's and on the
expert's frames:

    python -m experiments.disc_probe runs/study/defend_center/beyond-disc/seed0

A `dqn` run (no discriminator) prints the Q row alone.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from scipy import stats

from sgrl import datasets
from sgrl import learner as L
from sgrl.runs import RunError, load_replay, load_trained


@dataclasses.dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """A finished run directory with checkpoints (seed 0 is probed)."""
    expert_frames: int = 2048
    """Expert frames D is applied to (evenly spaced over the dataset)."""


def returns_to_go(reward: np.ndarray, ended: np.ndarray, valid: np.ndarray, head: int,
                  gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Discounted returns to go over one replay ring.

    Args:
      reward, ended, valid: [C] per slot (the transition out of slot h: its reward, whether
        the episode ended with it, whether the slot holds a transition at all).
      head: the slot of the newest frame (the ring's oldest slot is head + 1).
      gamma: the discount.

    Returns:
      (G f32[C], known bool[C]): G_h = Σ_k γ^k r_{h+k} up to the episode's end, known
      where the episode's end is in the ring (the newest, unfinished episode's slots, and
      the slots without a transition, are not).
    """
    C = len(reward)
    G, known = np.zeros(C, np.float32), np.zeros(C, bool)
    g, seen_end = 0.0, False
    for h in (head - np.arange(C)) % C:  # newest to oldest
        if not valid[h]:  # an episode's last frame, or the head: no transition here
            g, seen_end = 0.0, False
            continue
        if ended[h]:
            g, seen_end = 0.0, True
        g = float(reward[h]) + gamma * g
        G[h], known[h] = g, seen_end
    return G, known


def main(args: Args) -> None:
    try:
        trained = load_trained(args.run_dir)
    except RunError as e:  # no config.json, or no checkpoint (a committed unit has none)
        raise SystemExit(f"disc_probe: {e}; pass a run directory that holds checkpoints "
                         "(runs/study/<task>/<arm>/seed<k>)") from None
    lcfg = trained.lcfg
    if lcfg.head != "q":
        raise SystemExit(f"disc_probe: {args.run_dir} is not a dqn-learner run (learner "
                         f"{lcfg.head!r})")
    params = jax.tree.map(lambda v: v[0], trained.params)
    rep = load_replay(args.run_dir, trained)
    ended = rep["terminated"][0] | rep["truncated"][0]
    G, known = returns_to_go(rep["reward"][0], ended, rep["valid"][0], int(rep["head"][0]),
                             lcfg.gamma)
    idx = np.flatnonzero(known)
    if len(idx) < 2:
        raise SystemExit(f"disc_probe: {args.run_dir}: its replay holds no finished episode")
    enc, head = L.encoder(lcfg), L._head(lcfg)
    has_disc = "disc" in params

    @jax.jit
    def values(x):
        q = head.apply(params["q"], enc.apply(params["encoder"], x)).max(-1)
        return q, (L.potential(lcfg, params["disc"], x) if has_disc else jnp.zeros_like(q))

    def over(frames):
        out = [values(frames[i:i + 256]) for i in range(0, len(frames), 256)]
        return [np.concatenate([np.asarray(o[j]) for o in out]) for j in (0, 1)]

    q, phi = over(rep["frames"][0][idx])
    print(f"{args.run_dir}: {len(idx)} replay states of finished episodes, G mean "
          f"{G[idx].mean():.3f} (γ {lcfg.gamma})")
    print(f"  ρ(max_a Q(s), G) = {stats.spearmanr(q, G[idx]).statistic:+.3f}")
    if has_disc:
        expert = datasets.load_states(trained.cfg.expert).frames
        _, phi_e = over(expert[::max(1, len(expert) // args.expert_frames)])
        print(f"  ρ(Φ(s), G)       = {stats.spearmanr(phi, G[idx]).statistic:+.3f}")
        print(f"  D on the agent's states {phi.mean():.3f}, on the expert's {phi_e.mean():.3f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
