"""Does a trained run's sub-goal depend on the state? φ's geometry and the pairs chosen.

    python -m experiments.memory_probe runs/study/basic/ours/seed0 [--states 64]

Loads the run's latest parameters and memory cache (seed index 0), plays ``--states``
states of its task with a uniformly random policy (seeded), and prints:

* the spread of φ over those states (mean ‖φ(s) − φ̄‖) against the norm of their mean,
  the same over the expert frames, and the distance between the two means;
* for each similarity (``sgrl.subgoals.SIMILARITIES``), how many distinct pairs the
  top-k picks over all the states (k per state at most; k alone: one set for all).

It starts one engine and writes nothing.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import tyro


@dataclass(frozen=True)
class Args:
    """Probe a trained run's extractor on random-policy states."""

    run_dir: tyro.conf.Positional[str]
    """A run directory (an `ours` run)."""
    states: int = 64
    """States to probe."""
    seed: int = 0
    """Seed of the random policy and its episodes."""


def random_states(task: str, profile: str, n: int, seed: int) -> np.ndarray:
    from sgrl import envs

    env, rng, out = envs.make(task, profile), np.random.default_rng(seed), []
    try:
        obs, _ = env.reset(seed=seed)
        while len(out) < n:
            obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            out.append(obs)
            if term or trunc:
                obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    finally:
        env.close()
    return np.stack(out)


def probe(args: Args) -> dict:
    from sgrl import learner as L
    from sgrl import subgoals
    from sgrl.runs import load_trained

    t = load_trained(args.run_dir)
    if t.lcfg.agent != "ours":
        raise SystemExit(f"error: {args.run_dir} is a {t.lcfg.agent} run; probe an ours run")
    params = jax.tree.map(lambda x: x[0], t.params)
    pixel_dim = t.cfg.pixel_dim
    memory = t.memory.replace(mask=t.memory.mask[0], cache=t.memory.cache[0])
    if memory.pixel_keys.shape[-1] == 0:  # (built without the pixel search: add it)
        pixels = subgoals.make_memory(np.asarray(memory.frames), np.asarray(memory.pairs),
                                      pixel_dim=pixel_dim)
        memory = memory.replace(pixel_mean=pixels.pixel_mean, pixel_basis=pixels.pixel_basis,
                                pixel_keys=pixels.pixel_keys, pixel_values=pixels.pixel_values)
    obs = random_states(t.cfg.task, t.cfg.profile, args.states, args.seed)
    phi = L.encoder(t.lcfg).apply(params["encoder"], obs)
    cache = memory.cache

    def spread(x):
        return float(jnp.linalg.norm(x - x.mean(0), axis=1).mean()), float(
            jnp.linalg.norm(x.mean(0)))

    out = {"agent_phi_spread_norm": spread(phi), "expert_phi_spread_norm": spread(cache),
           "mean_distance": float(jnp.linalg.norm(phi.mean(0) - cache.mean(0))),
           "top_k": t.lcfg.top_k}
    for sim in subgoals.SIMILARITIES:
        idx = jax.vmap(lambda f, o, s=sim: subgoals.extract(
            params["extractor"], f, memory, t.lcfg.top_k, t.lcfg.eps, s, o)[1]["idx"])(phi, obs)
        out[f"distinct_pairs_{sim}"] = int(len(np.unique(np.asarray(idx))))
    return out


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=sys.argv[1:] if argv is None else argv,
                    prog="python -m experiments.memory_probe")
    out = probe(args)
    (sa, na), (se, ne) = out["agent_phi_spread_norm"], out["expert_phi_spread_norm"]
    print(f"{args.run_dir}: {args.states} random-policy states, top-{out['top_k']} per state")
    print(f"  phi spread / mean norm: agent states {sa:.2f} / {na:.1f}, expert frames "
          f"{se:.2f} / {ne:.1f}; distance between the means {out['mean_distance']:.1f}")
    for k, v in out.items():
        if k.startswith("distinct_pairs_"):
            print(f"  distinct pairs chosen, similarity {k.removeprefix('distinct_pairs_')}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
