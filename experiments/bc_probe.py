"""How far behaviour cloning of the expert's one-frame play goes, trained longer than a run.

`lfd` clones the expert's true actions for as many updates as a run has (the study's
schedule: 3,000). This probe asks whether that number is what holds it back: it trains
the same network (φ and a softmax head, fresh, `selfteach.train_student`) on the
expert's (state, action) pairs for each budget in ``--steps``, with the last tenth of
the expert's episodes held out, and prints for each budget the cross-entropy and the
agreement with the expert's action on the training and the held-out states, then the
return of E test episodes (ε = 0.05, the test episodes of `sgrl.evaluation`).

    python -m experiments.bc_probe results/study/defend_center/lfd/seed10 --steps 3000 12000

RUN_DIR is any run directory with a `config.json` (the committed study units have one):
its task, expert file, seed and network settings are used; no checkpoint is read. It
reads the expert's actions, like `lfd`, and writes nothing.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from sgrl import datasets, envs, evaluation, selfteach
from sgrl.runs import RunError, load_config


@dataclasses.dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """A run directory with a config.json (e.g. results/study/defend_center/lfd/seed10)."""
    steps: tuple[int, ...] = (3_000, 12_000)
    """Cross-entropy updates (batch 64), one fresh network per budget."""
    episodes: int = 30
    """Test episodes per budget (at least 2: the standard error needs them)."""
    holdout: float = 0.1
    """The fraction of the expert's episodes (the last ones) held out of training."""


def split(data: datasets.ExpertStates, holdout: float) -> tuple[np.ndarray, np.ndarray]:
    """Pair indices (train, held out): the pairs of the last ``holdout`` of the episodes
    are held out (at least one episode each way)."""
    starts = np.asarray(data.episode_starts)
    if len(starts) < 2:
        raise SystemExit("bc_probe: the expert dataset has one episode; nothing to hold out")
    held_episodes = min(len(starts) - 1, max(1, round(holdout * len(starts))))
    first_held = starts[len(starts) - held_episodes]
    held = np.asarray(data.pairs)[:, 0] >= first_held
    return np.flatnonzero(~held), np.flatnonzero(held)


def probe(args: Args) -> dict:
    """Trains and plays one fresh clone per budget; prints each budget's line as it ends.

    Returns:
      {"train": training states, "held_out": held-out states, "budgets": [{"steps",
      "loss", "agreement_train", "agreement_held_out", "return_mean", "return_se"}]}.
    """
    if not args.steps or min(args.steps) < 1 or args.episodes < 2 or not 0 < args.holdout < 1:
        raise SystemExit("bc_probe: --steps must be positive, --episodes >= 2 and "
                         "0 < --holdout < 1")
    try:
        cfg, lcfg = load_config(args.run_dir)
    except RunError as e:
        raise SystemExit(f"bc_probe: {e}; pass a run directory "
                         "(e.g. results/study/defend_center/lfd/seed10)") from None
    try:
        data = datasets.load_states(cfg.expert, cfg.task, cfg.profile)
        actions = datasets.load_actions(cfg.expert, cfg.task, cfg.profile)
    except datasets.DatasetError as e:  # the message names the file and how to re-create it
        raise SystemExit(f"bc_probe: {e}") from None
    states = np.asarray(data.frames)[np.asarray(data.pairs)[:, 0]]
    train, held = split(data, args.holdout)
    freq = np.bincount(actions, minlength=lcfg.num_actions) / len(actions)
    print(f"{cfg.task}: {len(train)} training and {len(held)} held-out expert states; "
          f"the expert's action frequencies {np.round(freq, 3).tolist()}")
    agreement = jax.jit(selfteach.make_agreement(lcfg))
    out = {"train": len(train), "held_out": len(held), "budgets": []}
    for steps in args.steps:
        scfg = selfteach.SelfTeachConfig(states=len(train), steps=steps, init="fresh",
                                         chunk=min(steps, 500))
        params, info = selfteach.train_student(
            [cfg.seed], lcfg, None, states[train][None], actions[train][None], scfg)
        one = jax.tree.map(lambda x: x[0], params)
        ev = evaluation.Evaluator(selfteach.student_config(lcfg),
                                  envs.factory(cfg.task, cfg.profile, cfg.timeout), [cfg.seed])
        try:
            returns = ev.run(params, None, args.episodes)[0]
        finally:
            ev.close()
        b = {"steps": steps, "loss": float(info["loss"][0]),
             "agreement_train": float(info["agreement"][0]),
             "agreement_held_out": float(agreement(one, jnp.asarray(states[held]),
                                                   jnp.asarray(actions[held]))),
             "return_mean": float(returns.mean()),
             "return_se": float(returns.std(ddof=1) / np.sqrt(len(returns)))}
        out["budgets"].append(b)
        print(f"steps {steps}: train loss {b['loss']:.3f}, agreement train "
              f"{b['agreement_train']:.3f}, held out {b['agreement_held_out']:.3f}; test "
              f"return {b['return_mean']:.2f} ± {b['return_se']:.2f} (mean ± s.e., "
              f"{len(returns)} episodes)", flush=True)
    return out


if __name__ == "__main__":
    probe(tyro.cli(Args))
