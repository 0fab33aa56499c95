"""Does a trained run's sub-goal depend on the state? φ's geometry and the pairs chosen.

    python -m experiments.memory_probe runs/study/basic/ours/seed0 [--states 64]

Loads the run's latest parameters and memory cache (seed index 0), plays ``--states``
states of its task with a uniformly random policy (seeded), and prints:

* the spread of φ over those states (mean ‖φ(s) − φ̄‖) against the norm of their mean,
  the same over the expert frames, and the distance between the two means;
* for each similarity (``sgrl.choices.SIMILARITIES``), how many distinct pairs the
  top-k picks over all the states (k per state at most; k alone: one set for all);
* for each guidance space (``sgrl.choices.GUIDANCE_SPACES``), the mean guidance reward
  r^i of the random policy's steps per action, and over the steps where the random
  action is the one the scripted expert would take in that state against the others:
  a guidance that shapes toward the expert pays more for the first (the run's own
  extractor for "features", the expert frames' principal components for "pixels").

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


def random_steps(task: str, profile: str, n: int, seed: int):
    """``n`` steps of a uniformly random policy: (s u8[n, ...], a i32[n], s' u8[n, ...],
    the scripted expert's action in s i32[n]), the expert asked but never followed."""
    from sgrl import envs, scripted

    env, rng, out = envs.make(task, profile, privileged=True), np.random.default_rng(seed), []
    expert = scripted.scripted_expert(env.task)
    try:
        obs, _ = env.reset(seed=seed)
        while len(out) < n:
            action = int(rng.integers(env.action_space.n))
            wanted = int(expert(obs, env.privileged_state()))
            nxt, _, term, trunc, _ = env.step(action)
            out.append((obs, action, nxt, wanted))
            obs = nxt
            if term or trunc:
                obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
                getattr(expert, "reset", lambda: None)()
    finally:
        env.close()
    s, a, s2, e = zip(*out, strict=True)
    return np.stack(s), np.asarray(a, np.int32), np.stack(s2), np.asarray(e, np.int32)


def probe(args: Args) -> dict:
    from sgrl import learner as L
    from sgrl import subgoals
    from sgrl.choices import SIMILARITIES
    from sgrl.runs import load_trained

    t = load_trained(args.run_dir)
    if "memory" not in L.needs(t.lcfg):
        raise SystemExit(f"error: {args.run_dir} has no expert memory (head {t.lcfg.head}); "
                         "probe an ours run")
    params = jax.tree.map(lambda x: x[0], t.params)
    pixel_dim = t.cfg.pixel_dim
    memory = t.memory.replace(mask=t.memory.mask[0], cache=t.memory.cache[0])
    if memory.pixel_keys.shape[-1] == 0:  # (built without the pixel search: add it)
        pixels = subgoals.make_memory(np.asarray(memory.frames), np.asarray(memory.pairs),
                                      pixel_dim=pixel_dim)
        memory = memory.replace(pixel_mean=pixels.pixel_mean, pixel_basis=pixels.pixel_basis,
                                pixel_keys=pixels.pixel_keys, pixel_values=pixels.pixel_values)
    obs, actions, obs_tp1, wanted = random_steps(t.cfg.task, t.cfg.profile, args.states, args.seed)
    enc = L.encoder(t.lcfg)
    phi, phi_tp1 = enc.apply(params["encoder"], obs), enc.apply(params["encoder"], obs_tp1)
    cache = memory.cache

    def spread(x):
        return float(jnp.linalg.norm(x - x.mean(0), axis=1).mean()), float(
            jnp.linalg.norm(x.mean(0)))

    out = {"agent_phi_spread_norm": spread(phi), "expert_phi_spread_norm": spread(cache),
           "mean_distance": float(jnp.linalg.norm(phi.mean(0) - cache.mean(0))),
           "top_k": t.lcfg.top_k}
    for sim in SIMILARITIES:
        idx = jax.vmap(lambda f, o, s=sim: subgoals.extract(
            params["extractor"], f, memory, t.lcfg.top_k, t.lcfg.eps, s, o)[1]["idx"])(phi, obs)
        out[f"distinct_pairs_{sim}"] = int(len(np.unique(np.asarray(idx))))
    g = jax.vmap(lambda f, o: L.subgoal(t.lcfg, params["extractor"], f, memory, o)[0])(phi, obs)
    px, px_tp1 = (jax.vmap(lambda o: subgoals.pixel_query(memory, o))(x) for x in (obs, obs_tp1))
    g_px = jax.vmap(lambda o: subgoals.pixel_subgoal(memory, o, t.lcfg.top_k))(obs)
    reward = jax.vmap(L.guidance_reward, in_axes=(None, 0, 0, 0, None, None))
    for space, (x, x_tp1, goal) in {"features": (phi, phi_tp1, g),
                                    "pixels": (px, px_tp1, g_px)}.items():
        r = np.asarray(reward(params, x, x_tp1, goal, t.lcfg.eps, space))
        out[f"guidance_by_action_{space}"] = [
            float(r[actions == a].mean()) if (actions == a).any() else float("nan")
            for a in range(int(actions.max()) + 1)]
        agree = actions == wanted
        out[f"guidance_expert_{space}"] = [float(r[agree].mean()) if agree.any() else float("nan"),
                                           float(r[~agree].mean()) if (~agree).any()
                                           else float("nan")]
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
        if k.startswith("guidance_by_action_"):
            print(f"  mean r^i per action (0 = no-op), {k.removeprefix('guidance_by_action_')} "
                  f"space: {', '.join(f'{x:+.3f}' for x in v)}")
        if k.startswith("guidance_expert_"):
            print(f"  mean r^i, {k.removeprefix('guidance_expert_')} space: {v[0]:+.3f} where "
                  f"the action is the expert's, {v[1]:+.3f} where it is not")
    return 0


if __name__ == "__main__":
    sys.exit(main())
