"""Can an inverse-dynamics model tell a task's actions apart from (s, s')? (beyond-idm)

Trains three inverse models offline on the replay of a finished run's newest checkpoint
(one seed) and prints each one's accuracy on 1,000 held-out transitions:

* ``phi (s' fixed)``: ``networks.InverseDynamics``' first form, on the encoder's φ(s),
  φ(s'), the gradient through φ(s) alone;
* ``phi (both)``: the same, trained through both;
* ``stacked``: ``networks.InverseDynamics``, its own encoder on the two frames (XLA's
  reference convolutions here).

    python -m experiments.idm_probe runs/study/basic/dqn/seed10 --steps 300
"""

from __future__ import annotations

import dataclasses
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro

from sgrl import networks
from sgrl.runs import load_trained
from sgrl.selfteach import load_replay


class _OnPhi(nn.Module):
    num_actions: int
    both: bool

    @nn.compact
    def __call__(self, x, x1):
        enc = networks.Encoder()
        p0, p1 = enc(x), enc(x1)
        if not self.both:
            p1 = jax.lax.stop_gradient(p1)
        h = nn.relu(nn.Dense(64)(jnp.concatenate([p0, p1 - p0], -1)))
        return nn.Dense(self.num_actions)(h)


@dataclasses.dataclass
class Args:
    run_dir: str
    """A finished run directory (its newest checkpoint's replay, seed 0)."""
    steps: int = 300
    """Adam steps of batch 64 per model."""


def main(args: Args) -> None:
    trained = load_trained(args.run_dir)
    rep = load_replay(args.run_dir, trained)
    frames, valid, action = rep["frames"][0], rep["valid"][0], rep["action"][0]
    ended = rep["terminated"][0] | rep["truncated"][0]
    idx = np.flatnonzero(valid & ~ended)
    s, s1, a = frames[idx], frames[(idx + 1) % len(valid)], action[idx]
    A = trained.lcfg.num_actions
    print(f"{len(idx)} transitions; actions {np.bincount(a, minlength=A).tolist()}")
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(idx))
    test, train = perm[:1000], perm[1000:]
    models = {"phi (s' fixed)": _OnPhi(A, False), "phi (both)": _OnPhi(A, True),
              "stacked": networks.InverseDynamics(A)}
    for name, model in models.items():
        params = model.init(jax.random.key(0), s[:1], s1[:1])
        tx = optax.adam(1e-3)
        opt = tx.init(params)

        def loss(p, x, x1, y, model=model):
            logits = model.apply(p, x, x1)
            return optax.softmax_cross_entropy_with_integer_labels(logits, y).mean()

        @jax.jit
        def step(p, o, x, x1, y, loss=loss, tx=tx):
            value, g = jax.value_and_grad(loss)(p, x, x1, y)
            u, o = tx.update(g, o)
            return optax.apply_updates(p, u), o, value

        start = time.perf_counter()
        for _ in range(args.steps):
            b = rng.choice(train, 64)
            params, opt, value = step(params, opt, s[b], s1[b], a[b])
        pred = jnp.argmax(jax.jit(model.apply)(params, s[test], s1[test]), -1)
        print(f"{name}: held-out accuracy {float(jnp.mean(pred == a[test])):.3f}, final loss "
              f"{float(value):.3f}, {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main(tyro.cli(Args))
