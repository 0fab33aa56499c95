"""Can an inverse-dynamics model tell a task's actions apart from (s, s')? (beyond-idm)

Trains three inverse models offline on the replay of a finished run's newest checkpoint
(one seed) and prints each one's accuracy on 1,000 held-out transitions:

* ``phi (s' fixed)``: ``networks.InverseDynamics``' first form, on the encoder's φ(s),
  φ(s'), the gradient through φ(s) alone;
* ``phi (both)``: the same, trained through both;
* ``stacked``: ``networks.InverseDynamics``, its own encoder on the two frames (XLA's
  reference convolutions here).

    python -m experiments.idm_probe runs/study/basic/dqn/seed10 --steps 300

With ``--labels``, on a finished ``beyond-idm`` run instead: what its own inverse model
says the expert did, against what the expert did (the dataset's actions, which training
never reads), what its Q does on the expert's states and whether φ is alive (latest
parameters, seed 0); on a ``dqn`` run, Q and φ only:

    python -m experiments.idm_probe runs/study/defend_center/beyond-idm/seed0 --labels
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro

from sgrl import networks
from sgrl.runs import load_replay, load_trained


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
    run_dir: tyro.conf.Positional[str]
    """A finished run directory (its newest checkpoint's replay, seed 0)."""
    steps: int = 300
    """Adam steps of batch 64 per model."""
    labels: bool = False
    """Probe a beyond-idm (or dqn) run's own inverse model and Q on the expert's pairs."""
    models: str = "phi (s' fixed),phi (both),stacked"
    """Which inverse models to train (comma-separated)."""
    balanced: bool = False
    """Draw each batch's transitions action-balanced (an action, then one of its steps)."""
    offset: int = 0
    """Predict a_t from frames that start k steps later, s_{t+k}, ... (where an action's
    effect shows late)."""
    window: int = 2
    """How many consecutive frames the model sees (2: a pair; 3: s_{t+k} .. s_{t+k+2}).
    Only the ``stacked`` model takes more than 2."""


def confusion(true: np.ndarray, pred: np.ndarray, num_actions: int) -> np.ndarray:
    """i64[A, A]: row = the true action, column = the predicted one."""
    out = np.zeros((num_actions, num_actions), np.int64)
    np.add.at(out, (true, pred), 1)
    return out


def probe_labels(run_dir: str) -> dict:
    """The inverse model's labels and Q's greedy actions on every expert pair, against
    the expert's actions: confusion matrices, accuracies and per-action frequencies; and
    whether φ is alive. On a ``dqn`` run (no inverse model), Q and φ only."""
    from sgrl import datasets, learner

    trained = load_trained(run_dir)
    lcfg, A = trained.lcfg, trained.lcfg.num_actions
    if lcfg.head != "q":
        raise SystemExit(f"{run_dir} is not a dqn or beyond-idm run (learner {lcfg.head!r})")
    has_idm = lcfg.imitation == "idm"
    params = jax.tree.map(lambda x: x[0], trained.params)
    expert = datasets.load_states(trained.cfg.expert)
    frames, pairs = np.asarray(expert.frames), np.asarray(expert.pairs)
    true = datasets.load_actions(trained.cfg.expert)
    if has_idm and lcfg.idm_frames == 3:  # the pairs that training draws from
        keep = np.asarray(learner.pairs_with_successor(jnp.asarray(pairs), len(frames)))
        pairs, true = pairs[keep], true[keep]
    enc, head = learner.encoder(lcfg), learner._head(lcfg)

    @jax.jit
    def label_and_greedy(s, s1, s2):
        greedy = jnp.argmax(head.apply(params["q"], enc.apply(params["encoder"], s)), -1)
        if not has_idm:
            return greedy, greedy
        x, x_last = learner.idm_inputs(s, s1, s2 if lcfg.idm_frames == 3 else None)
        return jnp.argmax(learner._idm(lcfg).apply(params["idm"], x, x_last), -1), greedy

    label, greedy = [], []
    for i in range(0, len(pairs), 256):
        p = pairs[i:i + 256]
        last = np.minimum(p[:, 1] + 1, len(frames) - 1)  # (read with 3 frames only)
        lab, gr = label_and_greedy(frames[p[:, 0]], frames[p[:, 1]], frames[last])
        label.append(np.asarray(lab))
        greedy.append(np.asarray(gr))
    label, greedy = np.concatenate(label), np.concatenate(greedy)
    # Is φ alive? Its units' zero fraction, the fraction of units 0 on every state, its
    # spread over states, and Q's spread over actions, on 512 expert frames and 512 of
    # the agent's own (its replay).
    rep = load_replay(run_dir, trained)
    agent = rep["frames"][0][np.flatnonzero(rep["valid"][0])]
    alive = {}
    for name, x in (("expert", frames[::max(1, len(frames) // 512)][:512]),
                    ("agent", agent[::max(1, len(agent) // 512)][:512])):
        phi = np.asarray(enc.apply(params["encoder"], x))
        q = np.asarray(head.apply(params["q"], phi))
        alive |= {f"phi_zero_frac_{name}": float(np.mean(phi == 0)),
                  f"phi_dead_frac_{name}": float(learner.dead_fraction(phi)),
                  f"phi_std_over_states_{name}": float(phi.std(0).mean()),
                  f"q_spread_over_actions_{name}": float((q.max(1) - q.min(1)).mean())}
    out = {**alive, "pairs": len(pairs),
           "expert_freq": np.bincount(true, minlength=A) / len(true),
           "greedy_freq": np.bincount(greedy, minlength=A) / len(greedy),
           "greedy_vs_expert": float(np.mean(greedy == true)),
           "greedy_confusion": confusion(true, greedy, A)}
    if has_idm:
        out |= {"label_freq": np.bincount(label, minlength=A) / len(label),
                "label_acc": float(np.mean(label == true)),
                "greedy_vs_label": float(np.mean(greedy == label)),
                "label_confusion": confusion(true, label, A)}
    return out


def main(args: Args) -> None:
    if args.labels:
        out = probe_labels(args.run_dir)
        np.set_printoptions(precision=3, suppress=True)
        for k, v in out.items():
            print(f"{k}:\n{v}" if isinstance(v, np.ndarray) and v.ndim == 2 else f"{k}: {v}")
        return
    trained = load_trained(args.run_dir)
    rep = load_replay(args.run_dir, trained)
    frames, valid, action = rep["frames"][0], rep["valid"][0], rep["action"][0]
    ended = rep["terminated"][0] | rep["truncated"][0]
    n, k, w = len(valid), args.offset, args.window
    # a_t, and the frames s_{t+k} .. s_{t+k+w-1}: no episode ends in between.
    ok = valid & ~ended
    for j in range(1, k + w - 1):
        ok &= np.roll(valid & ~ended, -j)
    idx = np.flatnonzero(ok)
    # The model's two inputs: the window's first w - 1 frames as channels, and its last.
    s = np.concatenate([frames[(idx + k + j) % n] for j in range(w - 1)], -1)
    s1, a = frames[(idx + k + w - 1) % n], action[idx]
    A = trained.lcfg.num_actions
    print(f"{len(idx)} transitions; actions {np.bincount(a, minlength=A).tolist()}")
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(idx))
    test, train = perm[:1000], perm[1000:]
    models = {"phi (s' fixed)": _OnPhi(A, False), "phi (both)": _OnPhi(A, True),
              "stacked": networks.InverseDynamics(A)}
    by_action = [train[a[train] == k] for k in range(A)]
    by_action = [x for x in by_action if len(x)]
    expert = None
    if Path(trained.cfg.expert).exists():  # the expert's pairs, and its (never trained) actions
        from sgrl import datasets

        states = datasets.load_states(trained.cfg.expert)
        ep, ea = states.pairs, datasets.load_actions(trained.cfg.expert)
        i = np.arange(len(ep) - (k + w - 2))
        i = i[ep[i + k + w - 2, 0] == ep[i, 0] + k + w - 2]  # the window stays in an episode
        # Frame indices of each window: pair i's first frame + k + j.
        expert = (states.frames, ep[i, :1] + k + np.arange(w), ea[i])
    for name in args.models.split(","):
        model = models[name]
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
            if args.balanced:
                b = np.array([rng.choice(by_action[k]) for k in
                              rng.integers(len(by_action), size=64)])
            else:
                b = rng.choice(train, 64)
            params, opt, value = step(params, opt, s[b], s1[b], a[b])
        apply = jax.jit(model.apply)
        pred = jnp.argmax(apply(params, s[test], s1[test]), -1)
        print(f"{name}: held-out accuracy {float(jnp.mean(pred == a[test])):.3f}, final loss "
              f"{float(value):.3f}, {time.perf_counter() - start:.0f} s")
        if expert is not None:
            ef, ew, ea = expert

            def inputs(rows, ef=ef):
                return np.concatenate([ef[rows[:, j]] for j in range(w - 1)], -1), ef[rows[:, -1]]

            pred = np.concatenate([np.asarray(jnp.argmax(apply(
                params, *inputs(ew[i:i + 256])), -1)) for i in range(0, len(ew), 256)])
            print(f"  on the expert's {len(ew)} windows: accuracy {np.mean(pred == ea):.3f}; "
                  f"confusion (row = expert's action):\n{confusion(ea, pred, A)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
