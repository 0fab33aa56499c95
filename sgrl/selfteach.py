"""Self-teaching: a memory-free policy μ(a|s) distilled from the learned Q(s, a, g).

After training, the last M (10,000) states the agent acted on in training are
labelled with the greedy action of the learned Q(s, a, g(s)), and a softmax policy
μ(a|s) — `PolicyHead` on an `Encoder` — is trained on them by cross-entropy
(`losses.bc_loss`), all seeds at once (`jit(vmap(...))`). μ then plays without
any expert memory (Table 2's "self-teaching" row).

Decisions (docs/experiments.md):

* **States**: the replay buffer of the run's last checkpoint, newest first, the
  slots that hold a transition (a state the agent acted on); with the default
  10k-transition replay these are exactly the last 10,000 training states. No
  environment is run to get them, and they are the states the agent visited at
  the end of training, as the paper describes.
* **Teacher**: each seed's best model (`teacher="best"`, the one Table 1 and the
  memory-dropout rows evaluate), with the memory its own encoder gives
  (`Trained.best_memory`).
* **Initialization**: μ's encoder starts from the teacher's learned encoder and is
  fine-tuned with a fresh policy head (`init="learned"`); `init="fresh"` trains
  it from scratch. Learned init is "the same encoder" of the issue and reaches
  high agreement in few updates.

`train_student` is pure given its inputs (arrays in, parameters out); `self_teach`
does the I/O (checkpoint, environments, `selfteach.json`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sgrl import envs, losses, subgoals
from sgrl import learner as L
from sgrl.networks import DQNHead, FactorizedQ, PolicyHead
from sgrl.runs import load_replay, load_trained

RESULT_FILE = "selfteach.json"
STUDENT_TAG = 0x5E1F  # folded into key(seed): the student's init and minibatch keys


@dataclasses.dataclass(frozen=True)
class SelfTeachConfig:
    """Settings of self-teaching (hashable: closed over by the jitted functions)."""

    states: int = 10_000
    """M, the number of last training states labelled and trained on."""
    steps: int = 1_000
    """Cross-entropy updates (batch `batch_size`, uniform over the M states)."""
    batch_size: int = 64
    """States per update and seed."""
    lr: float = 1e-3
    """Adam learning rate."""
    init: str = "learned"
    """μ's encoder: "learned" (the teacher's, fine-tuned) or "fresh" (new init)."""
    teacher: str = "best"
    """Which parameters label the states: "best" (each seed's best model) or "latest"."""
    chunk: int = 100
    """Updates between progress reports; the reported (and returned) loss is their mean."""

    def __post_init__(self):
        if self.init not in ("learned", "fresh"):
            raise ValueError(f"init must be 'learned' or 'fresh', got {self.init!r}")
        if self.teacher not in ("best", "latest"):
            raise ValueError(f"teacher must be 'best' or 'latest', got {self.teacher!r}")
        if min(self.states, self.steps, self.batch_size, self.chunk) < 1:
            raise ValueError("states, steps, batch_size and chunk must be >= 1")


def student_config(lcfg: L.LearnerConfig) -> L.LearnerConfig:
    """The learner config under which μ's params {"encoder", "policy"} act (as lfd does)."""
    return dataclasses.replace(lcfg, head="policy")


# --------------------------------------------------------------------------- labels
def q_values(lcfg: L.LearnerConfig, params, memory: subgoals.Memory | None,
             obs: jax.Array) -> jax.Array:
    """Q(s, ·, g(s)) of one seed (ours) or Q(s, ·) (dqn): f32[B, A] for obs u8[B, h, w, 1]."""
    phi = L.encoder(lcfg, "act").apply(params["encoder"], obs)  # [B, H]
    if lcfg.head == "factorized":
        # g as the agent computes it (its similarity, its subgoal choice): L.subgoal.
        extract = jax.vmap(lambda p, o: L.subgoal(lcfg, params["extractor"], p, memory, o)[0])
        return FactorizedQ(lcfg.num_actions, lcfg.value_dim).apply(params["q"], phi,
                                                                    extract(phi, obs))
    if lcfg.head == "q":
        return DQNHead(lcfg.num_actions).apply(params["q"], phi)
    raise ValueError(f"self-teaching needs a Q function (head factorized or q), not "
                     f"{lcfg.head!r}")


def make_label(lcfg: L.LearnerConfig, batch_size: int = 256):
    """Returns the pure `label(params, memory, states u8[M,h,w,1]) -> i32[M]` of one seed.

    The label is argmax_a Q(s, a, g(s)), exactly the greedy action `act` takes.
    """
    def label(params, memory, states):
        greedy = lambda o: jnp.argmax(q_values(lcfg, params, memory, o[None])[0])  # noqa: E731
        return jax.lax.map(greedy, states, batch_size=batch_size).astype(jnp.int32)

    return label


def label_seeds(lcfg: L.LearnerConfig, params, memory, states) -> np.ndarray:
    """Greedy labels of every seed's states: i32[S, M] (params and memory [S]-seeded)."""
    axes = None if memory is None else subgoals.seed_axes(memory)
    fn = jax.jit(jax.vmap(make_label(lcfg), in_axes=(0, axes, 0)))
    return np.asarray(fn(params, memory, states))


# --------------------------------------------------------------------------- training μ
def init_student(key: jax.Array, lcfg: L.LearnerConfig, teacher_params, init: str,
                 obs_shape=(80, 80, 1)):
    """μ's parameters of one seed: {"encoder": learned or fresh, "policy": fresh head}."""
    k_enc, k_head = jax.random.split(key)
    if init == "learned":
        enc = teacher_params["encoder"]
    else:
        enc = L.encoder(lcfg).init(k_enc, jnp.zeros((1, *obs_shape), jnp.uint8))
    head = PolicyHead(lcfg.num_actions).init(k_head, jnp.zeros((1, lcfg.hidden)))
    return {"encoder": enc, "policy": head}


def _bc(lcfg: L.LearnerConfig, params, obs, actions, part: str = "update"):
    logits = PolicyHead(lcfg.num_actions).apply(
        params["policy"], L.encoder(lcfg, part).apply(params["encoder"], obs))  # [B, A]
    return jnp.mean(jax.vmap(losses.bc_loss)(logits, actions)), logits


def make_train_step(lcfg: L.LearnerConfig, scfg: SelfTeachConfig):
    """Returns the pure `step(params, opt_state, states, labels, seed, counter)` of one seed.

    One Adam update of the cross-entropy on a minibatch drawn uniformly from
    (states u8[M,h,w,1], labels i32[M]); returns (params, opt_state, loss f32[]).
    The minibatch key is made inside from (seed, counter), so no key is passed in
    twice. The host loops over steps: measured on this CPU, the same update inside a
    `lax.scan` ran about 30× slower (XLA's convolutions inside a while loop).
    """
    tx = optax.adam(scfg.lr)

    def step(params, opt_state, states, labels, seed, counter):
        base = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), STUDENT_TAG), 1)
        key = jax.random.fold_in(base, counter)
        idx = jax.random.randint(key, (scfg.batch_size,), 0, states.shape[0])
        grad_fn = jax.value_and_grad(lambda p: _bc(lcfg, p, states[idx], labels[idx])[0])
        loss, grads = grad_fn(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step, tx


def make_agreement(lcfg: L.LearnerConfig, batch_size: int = 256):
    """Returns `agreement(params, states, labels) -> f32[]`: the fraction of states where
    argmax μ(·|s) equals the label (one seed)."""
    def agreement(params, states, labels):
        pred = jax.lax.map(
            lambda o: jnp.argmax(_bc(lcfg, params, o[None], jnp.zeros(1, jnp.int32),
                                     "act")[1][0]), states, batch_size=batch_size)
        return jnp.mean(pred == labels)

    return agreement


def train_student(seeds: list[int], lcfg: L.LearnerConfig, teacher_params, states, labels,
                  scfg: SelfTeachConfig = SelfTeachConfig(), progress=None):
    """Trains μ for S seeds at once by cross-entropy on (states, labels).

    Args:
      seeds: the S run seeds (μ's init and minibatch keys derive from them).
      lcfg: the teacher's learner config (its encoder settings and action count).
      teacher_params: [S]-stacked teacher parameters (for `init="learned"`).
      states: u8[S, M, h, w, 1]; labels: i32[S, M].
      scfg: the settings.
      progress: optional `progress(updates_done, mean_loss f32[S])` after each chunk.

    Returns:
      (params [S]-stacked {"encoder", "policy"}, info: "loss" f32[S], the mean of the last
      `chunk` updates,
      "agreement" f32[S] on the training states).
    """
    seed_arr = jnp.asarray(seeds, jnp.int32)
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(s), STUDENT_TAG))(seed_arr)
    obs_shape = tuple(states.shape[2:])
    params = jax.vmap(lambda k, t: init_student(k, lcfg, t, scfg.init, obs_shape))(
        keys, teacher_params)
    params = jax.tree.map(jnp.copy, params)  # a learned encoder must not alias the teacher's,
    # which the donated update would otherwise delete
    step_fn, tx = make_train_step(lcfg, scfg)
    opt_state = jax.vmap(tx.init)(params)
    step = jax.jit(jax.vmap(step_fn, in_axes=(0, 0, 0, 0, 0, None)),
                   donate_argnums=(0, 1), compiler_options=L.compiler_options("update"))
    states, labels = jnp.asarray(states), jnp.asarray(labels, jnp.int32)
    losses_ = []
    for t in range(scfg.steps):
        params, opt_state, loss = step(params, opt_state, states, labels, seed_arr, t)
        losses_.append(loss)
        if progress is not None and ((t + 1) % scfg.chunk == 0 or t + 1 == scfg.steps):
            progress(t + 1, np.mean(jax.device_get(losses_[-scfg.chunk:]), 0))
    loss = np.mean(jax.device_get(losses_[-scfg.chunk:]), 0)
    agree = jax.jit(jax.vmap(make_agreement(lcfg)))(params, states, labels)
    return params, {"loss": loss, "agreement": np.asarray(agree)}


# --------------------------------------------------------------------------- I/O
def last_states(replay: dict[str, np.ndarray], num_states: int,
                streams: int = 1) -> np.ndarray:
    """The newest `num_states` acted-on states of each seed, oldest first.

    Args:
      replay: `Replay.state_dict()` arrays ("frames" u8[R,C,h,w,1], "valid" bool[R,C],
        "head" i64[R], R = S × streams).
      num_states: M; fewer are returned if some seed holds fewer (the minimum over
        seeds, so that the result stays one [S, M'] array).
      streams: environments per seed (`Config.envs_per_seed`). They stepped in lockstep,
        so a seed's states are taken newest first across its streams in turn.

    Returns:
      u8[S, M', h, w, 1].
    """
    frames, valid, head = (np.asarray(replay[k]) for k in ("frames", "valid", "head"))
    R, C = valid.shape
    order = (head[:, None] - 1 - np.arange(C)[None]) % C  # [R, C], newest first
    newest = [o[valid[r, o]] for r, o in enumerate(order)]  # per row: valid slots
    picked = []  # per seed: (row, slot) newest first, its streams interleaved
    for s in range(R // streams):
        rows = range(s * streams, (s + 1) * streams)
        ranked = sorted((rank, r, slot) for r in rows for rank, slot in enumerate(newest[r]))
        picked.append([(r, slot) for _, r, slot in ranked])
    m = min(num_states, *(len(p) for p in picked))
    if m == 0:
        raise ValueError("the checkpoint's replay holds no transitions to self-teach on")
    return np.stack([frames[tuple(np.array(p[:m][::-1]).T)] for p in picked])


def self_teach(run_dir: str | Path, scfg: SelfTeachConfig = SelfTeachConfig(),
               episodes: int = 100, epsilon: float = 0.05, trained=None,
               verbose: bool = True) -> dict[str, Any]:
    """Self-teaches μ for every seed of an `ours` run, evaluates it without memory,
    and writes `<run_dir>/selfteach.json` (reused when current).

    Returns:
      The JSON object: provenance, settings, "agreement" [S], "label_counts" [S][A],
      "returns" [S][E] and `evaluation.summarize`'s fields.
    """
    from sgrl import evaluation as E
    trained = trained or load_trained(run_dir)
    settings = dict(episodes=episodes, epsilon=epsilon, selfteach=dataclasses.asdict(scfg))
    path = Path(run_dir) / RESULT_FILE
    cached = E.read_json(path)
    if E.is_current(cached, trained, **settings):
        return cached
    start = time.perf_counter()
    seeds = [trained.cfg.seed + i for i in range(trained.cfg.seeds)]
    states = last_states(load_replay(run_dir, trained), scfg.states,
                         trained.cfg.envs_per_seed)
    teacher, memory = ((trained.best_params, trained.best_memory) if scfg.teacher == "best"
                       else (trained.params, trained.memory))
    labels = label_seeds(trained.lcfg, teacher, memory, states)
    log = (lambda n, loss: print(f"  self-teaching {n}/{scfg.steps}: loss "  # noqa: E731
                                 f"{np.round(loss, 3).tolist()}", flush=True)) if verbose else None
    params, info = train_student(seeds, trained.lcfg, teacher, states, labels, scfg, log)
    train_time = time.perf_counter() - start
    env_fn = envs.factory(trained.cfg.task, trained.cfg.profile, trained.cfg.timeout)
    evaluator = E.Evaluator(student_config(trained.lcfg), env_fn, seeds)
    try:
        returns = evaluator.run(params, None, episodes, epsilon)
    finally:
        evaluator.close()
    A = trained.lcfg.num_actions
    out = {**E.provenance(trained), **settings, "task": trained.cfg.task,
           "agent": trained.cfg.agent, "num_states": int(states.shape[1]),
           "agreement": info["agreement"].tolist(), "final_loss": info["loss"].tolist(),
           "label_counts": [np.bincount(lab, minlength=A).tolist() for lab in labels],
           "returns": returns.tolist(), **E.summarize(returns), "train_time": train_time,
           "eval_time": time.perf_counter() - start - train_time}
    E.write_json(path, out)
    return out
