"""The run's jitted, seed-vmapped learner functions, shard-parallel over the seed mesh.

The pure functions of `sgrl.learner`, compiled once per run: ``Learner`` holds
`jit(shard_map(vmap(f)))` of each (update, act, the guidance reward, the memory
refresh, the diagnostics). The actors (`sgrl.actors`) and the trainer (`sgrl.train`)
call them; this module imports neither.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import learner as L
from sgrl import parallel, subgoals


def make_refresh_seeds(lcfg: L.LearnerConfig):
    """`refresh(params [S], memory [S]) -> memory`: each seed's cache re-encoded by its φ."""
    refresh = L.make_refresh(lcfg)

    def refresh_seeds(params, memory):
        # Seeds in turn inside one program: a vmapped refresh (batched per-seed
        # convolutions over F frames) took 1.27 x the seeds' refreshes in turn here.
        def one(p_and_mask):
            p, mask = p_and_mask
            return refresh(p, memory.replace(mask=mask, cache=memory.cache[0])).cache

        return memory.replace(cache=jax.lax.map(one, (params, memory.mask)))

    return refresh_seeds



class Learner:
    """The jitted, seed-vmapped learner functions of one run, shard-parallel over `mesh`.

    Each is `jit(shard_map(vmap(f)))`: every device runs the vmap over its own block of
    seeds; the pure functions of `sgrl.learner` are used unchanged. `act`, `encode` and
    `guidance` take a second axis, the k environments of each seed: `[S, k, ...]`.
    """

    def __init__(self, lcfg: L.LearnerConfig, memory: subgoals.Memory,
                 mesh: parallel.SeedMesh):
        axes = subgoals.seed_axes(memory)
        self.uses_memory = "memory" in L.needs(lcfg)
        update = jax.vmap(finite_or_unchanged(L.make_update(lcfg)), in_axes=(0, 0, axes))
        self.update = jax.jit(mesh.shard_map(update, (0, 0, axes), 0), donate_argnums=0,
                              compiler_options=L.compiler_options("update"))
        # obs [S, k, ...]: k environments per seed; stream j acts with the key of
        # environment step `counter + j`.
        self.act = jax.jit(mesh.shard_map(L.make_act_seeds(lcfg), (0, axes, 0, 0, None, None),
                                          0),
                           compiler_options=L.compiler_options("act"))
        # A final state in the guidance reward's space (it is never acted on).
        guide_state = jax.vmap(jax.vmap(L.make_guide_state(lcfg), in_axes=(None, None, 0)),
                               in_axes=(0, axes, 0))  # obs: [S, k, ...]
        self.guide_state = jax.jit(mesh.shard_map(guide_state, (0, axes, 0), 0))
        reward = partial(L.guidance_reward, eps=lcfg.eps, space=lcfg.guidance_space)
        guidance = jax.vmap(jax.vmap(reward, in_axes=(None, 0, 0, 0)))  # [S, k]
        self.guidance = jax.jit(mesh.shard_map(guidance, 0, 0))
        self.refresh = jax.jit(mesh.shard_map(make_refresh_seeds(lcfg), (0, axes), axes),
                               compiler_options=L.compiler_options("refresh"))
        # Read at log time only (the study's diagnostics; sgrl.learner.make_diagnostics).
        diagnose = jax.vmap(L.make_diagnostics(lcfg), in_axes=(0, 0, axes))
        self.diagnose = jax.jit(mesh.shard_map(diagnose, (0, 0, axes), 0))
        if self.uses_memory:
            chosen = jax.vmap(L.make_chosen(lcfg), in_axes=(0, 0, axes))
            self.chosen = jax.jit(mesh.shard_map(chosen, (0, 0, axes), 0))
        self.mesh = mesh

    def policy(self, params, memory: subgoals.Memory, keys, first_step: int,
               epsilon: float):
        """``act(obs u8[S, h, w, 1], step) -> actions i32[S]``, one environment per seed
        (the evaluation loop's `sgrl.evaluation.play_episodes`): ε-greedy with the key of
        step ``first_step + step``, on this process's seeds."""
        def act(obs: np.ndarray, step: int) -> np.ndarray:
            actions, _ = self.act(params, memory, self.mesh.shard(obs[:, None]), keys,
                                  first_step + step, epsilon)
            return self.mesh.local(actions)[:, 0]

        return act


def finite_or_unchanged(update):
    """Wraps `update` so that a non-finite loss or parameter leaves the state as it was.

    Returns `update'(state, batch, memory) -> (state, metrics, finite bool[])`; the host
    reads `finite` and stops or skips (`Config.nan_policy`) — training never continues
    from garbage.
    """
    def guarded(state, batch, memory):
        new, metrics = update(state, batch, memory)
        finite = jnp.isfinite(metrics["loss"]) & jnp.all(jnp.stack(
            [jnp.isfinite(x).all() for x in jax.tree.leaves(new.params)]))
        keep = lambda a, b: jax.tree.map(lambda x, y: jnp.where(finite, x, y), a, b)  # noqa: E731
        new = new.replace(params=keep(new.params, state.params),
                          target_params=keep(new.target_params, state.target_params),
                          opt_state=keep(new.opt_state, state.opt_state),
                          step=jnp.where(finite, new.step, state.step))
        return new, metrics, finite

    return guarded


@jax.jit
def select_seeds(which, new, old):
    """Per seed, `new` where `which` bool[S] else `old` (trees with a leading [S])."""
    return jax.tree.map(
        lambda a, b: jnp.where(which.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)
