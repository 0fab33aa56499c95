"""How fast do φ's ReLU units die, and what keeps them alive? (``Method.phi_norm``)

Trains ``dqn`` afresh, offline, on the replay of a finished run's newest checkpoint (seed
0; batch 64, the run's task learning rate and target period unless overridden) under each
``--norms`` × ``--lrs``, and prints ``phi_dead_frac`` (the fraction of φ's units that are 0
on all of 512 expert frames, ``learner.dead_fraction``) and the mean share of units a
state activates, every ``--every`` updates:

    python -m experiments.phi_probe runs/study/defend_center/dqn/seed10 --updates 300

The replay is fixed, so this isolates the optimiser's effect on φ from the data's.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from sgrl import datasets
from sgrl import learner as L
from sgrl.runs import load_replay, load_trained, make_replay


@dataclasses.dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """A finished run directory (its newest checkpoint's replay, seed 0)."""
    updates: int = 300
    every: int = 50
    norms: str = "none,layer"
    """``Method.phi_norm`` values to compare (comma-separated)."""
    lrs: str = ""
    """Learning rates to compare (comma-separated; '' is the run's own)."""
    seed: int = 0


def main(args: Args) -> None:
    trained = load_trained(args.run_dir)
    cfg = trained.cfg
    arrays = load_replay(args.run_dir, trained)
    replay = make_replay(cfg)
    replay.load_state_dict(arrays, replay.rng_states())
    expert = datasets.load_states(cfg.expert).frames
    x_exp = jnp.asarray(expert[::max(1, len(expert) // 512)][:512])
    lrs = [float(v) for v in args.lrs.split(",")] if args.lrs else [trained.lcfg.lr]
    for norm in args.norms.split(","):
        for lr in lrs:
            lcfg = dataclasses.replace(trained.lcfg, head="q", imitation="none",
                                       phi_norm=norm, lr=lr, backend=L.Backend())
            state = L.init(jax.random.key(args.seed), lcfg)
            update = jax.jit(L.make_update(lcfg))
            enc = L.encoder(lcfg)
            rng = np.random.default_rng(args.seed)
            row = []
            for u in range(args.updates + 1):
                if u % args.every == 0:
                    phi = enc.apply(state.params["encoder"], x_exp)
                    row.append(f"{u}: {float(L.dead_fraction(phi)):.2f}/"
                               f"{float(jnp.mean(phi > 0)):.2f}")
                if u == args.updates:
                    break
                b = replay.sample(64, [rng])
                batch = jax.tree.map(lambda v: None if v is None else jnp.asarray(v[0]), b)
                state, _ = update(state, batch, None)
            print(f"phi_norm={norm} lr={lr:g}  dead/active  " + "  ".join(row), flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
