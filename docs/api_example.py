"""sgrl's functional API from someone else's JAX code (tests/test_api_example.py runs this file)."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sgrl import learner, subgoals

S, B, N = 2, 4, 100  # seeds, batch, expert pairs
rng = np.random.default_rng(0)

# 1. An expert memory: frames stored once, pairs (ŝ_i, ŝ'_i) as indices into them.
frames = rng.integers(0, 256, (N + 1, 80, 80, 1), dtype=np.uint8)
memory = subgoals.make_memory(frames, np.stack([np.arange(N), np.arange(1, N + 1)], 1))

# 2. S seeds of the learner: every leaf gets a leading [S] axis.
cfg = learner.LearnerConfig(head="factorized", num_actions=4, n_step=5)
state = jax.jit(jax.vmap(partial(learner.init, cfg=cfg)))(
    jax.random.split(jax.random.key(0), S))

# 3. Each seed's cache of φ over the memory, from its own encoder.
seed_axes = subgoals.seed_axes(memory)
refresh = jax.jit(jax.vmap(learner.make_refresh(cfg), in_axes=(0, None), out_axes=seed_axes))
memory = refresh(state.params, memory)  # cache f32[S, F, 64], mask bool[S, N]

# 4. One jitted, vmapped update over seeds, fed a NumPy batch [S, B, ...].
update = jax.jit(jax.vmap(learner.make_update(cfg), in_axes=(0, 0, seed_axes)),
                 donate_argnums=0, compiler_options=learner.compiler_options("update"))
u8 = lambda: rng.integers(0, 256, (S, B, 80, 80, 1), dtype=np.uint8)  # noqa: E731
f32 = lambda: np.zeros((S, B, cfg.n_step), np.float32)  # noqa: E731
batch = learner.Batch(obs=u8(), action=np.zeros((S, B), np.int32), obs_tp1=u8(),
                      rewards=f32() + 1.0, guidance=f32(), terminated=f32(),
                      truncated=f32(), obs_tpn=u8())
state, metrics = update(state, batch, memory)
print({k: np.round(np.asarray(v), 4).tolist() for k, v in metrics.items()})

# 5. A gradient through the sub-goal extractor (seed 0): d‖g·u‖/dW^k, dW^v.
seed0 = jax.tree.map(lambda x: x[0], state.params)
memory0 = memory.replace(mask=memory.mask[0], cache=memory.cache[0])
phi = learner.encoder(cfg).apply(seed0["encoder"], batch.obs[0])  # [B, 64]


def objective(extractor_params):
    g, aux = jax.vmap(subgoals.extract, (None, 0, None))(extractor_params, phi, memory0)
    return jnp.sum(g[:, 0]), aux["idx"]  # [B, 5] chosen pairs, for inspection


grads, chosen = jax.jit(jax.grad(objective, has_aux=True))(seed0["extractor"])
print("chosen pairs", np.asarray(chosen).tolist(),
      "‖∂/∂W^k‖", float(jnp.linalg.norm(grads["w_k"])))
assert all(np.isfinite(x).all() for x in jax.tree.leaves((grads, metrics)))
