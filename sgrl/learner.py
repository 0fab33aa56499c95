"""The learner as pure functions: ``init``, ``make_update``, ``make_act``, for each head.

Seeds are a vmap away (every leaf of ``TrainState`` gets a leading ``[S]``)::

    state = jax.vmap(functools.partial(init, cfg=cfg))(jax.random.split(key, S))
    update = jax.jit(jax.vmap(make_update(cfg), in_axes=(0, 0, seed_axes(memory))),
                     donate_argnums=0, compiler_options=compiler_options("update"))

``compiler_options(kind)`` carries the XLA CPU settings measured by ``make bench``
(per jit, so nothing global or environment-based is needed).

How each function is computed (the encoder's convolutions and pools, the top-k, the
seed vmap) is ``cfg.backend``, a ``Backend``: XLA's reference formulations by default,
the fast ones from ``sgrl.kernels.backend()``, which this module never imports.

``cfg`` is static and hashable; everything that may differ between seeds (learning
rate, γ, β, the target period, the TPG weight) is traced state: the learning rate
lives in ``opt_state.hyperparams`` (``optax.inject_hyperparams``), the rest in
``TrainState.hparams``.

Gradient routing (the method, not an optimization):

* TD loss → encoder φ and the Q head. g enters Q through ``stop_gradient``.
* TPG loss → extractor (W^k, W^v) only. φ(s_t) enters the extractor through
  ``stop_gradient``; the realized direction and the return are constants.
* The memory cache, the target network and φ(s_{t+1}) carry no gradient.
"""

import dataclasses
from functools import partial
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from sgrl import agents, losses, networks, subgoals
from sgrl.agents import HEADS
from sgrl.batch import Batch
from sgrl.choices import (
    GUIDANCE_SCALES,
    GUIDANCE_SPACES,
    IMITATION_SCALES,
    IMITATION_TRUSTS,
    IMITATIONS,
    SHAPINGS,
    SUBGOALS,
    TPG_RETURNS,
    Method,
)
from sgrl.networks import Discriminator, DQNHead, Encoder, FactorizedQ, InverseDynamics, PolicyHead
from sgrl.subgoals import Memory

METRICS = ("loss", "td_loss", "tpg_loss", "bc_loss", "q_mean", "target_mean",
           "g_norm", "g_zero_frac", "grad_norm", "idm_loss", "idm_acc", "margin_loss",
           "imitation_scale", "imitation_kept", "idm_kappa", "phi_dead_frac", "disc_loss",
           "disc_expert", "disc_agent", "shaping_mean")
"""Keys of the metrics dict that ``update`` returns, the same for every agent (0 if unused)."""

sg = jax.lax.stop_gradient


_COMPILER_OPTIONS = {
    # Measured by `make bench` (docs/performance.md): XLA's Eigen convolutions beat the
    # default YNN kernels for the update (weight gradients) and, with the first layer
    # on the space-to-depth grid, for the large-batch refresh (3.84 s vs 6.21 s); YNN's
    # are best for batch-1 acting.
    # 512-bit vectors help the update's fused elementwise loops (pools, ReLU masks).
    # No fast-math: masked pairs are −inf.
    "update": {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT",
               "xla_cpu_prefer_vector_width": 512},
    "act": {},
    "refresh": {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"},
}


def compiler_options(kind: str = "update") -> dict:
    """Per-jit XLA options for ``jax.jit(..., compiler_options=...)`` on a CPU backend.

    Args:
      kind: "update", "act" or "refresh".

    Returns:
      A fresh dict (empty off CPU, where these options do not apply).
    """
    if jax.default_backend() != "cpu":
        return {}
    return dict(_COMPILER_OPTIONS[kind])


SEED_VMAPS = ("map", "loop", "batched")


@dataclasses.dataclass(frozen=True)
class Backend:
    """How the learner's functions are computed: the same method, other formulations.

    Chosen once by the caller (the trainer: ``sgrl.kernels.backend``) and held, hashable,
    in ``LearnerConfig.backend``. The defaults are XLA's reference formulations; the
    method modules never import the fast paths, they receive them here.

    Attributes:
      update_block, act_block, refresh_block: the encoder's conv → pool block
        (``networks.Block``) in ``update``, in ``act`` (batch 1) and in the memory
        refresh (a large batch).
      top_k: the extractor's exact top-k (``subgoals.TopK``).
      seed_vmap: how ``jax.vmap(update)`` runs (``SEED_VMAPS``): "batched" (vmap traced
        through the update), "loop" (the whole update once per seed, unrolled in one
        program) or "map" (once per seed as one ``lax.map`` body: buffers reused across
        seeds). "loop" and "map" need ``per_seed``.
      per_seed: ``per_seed(f, sequential=...)``, a wrapper under which ``jax.vmap`` runs
        ``f`` once per index (``sgrl.kernels.convs.per_seed``); None with "batched".
      name: what the choice was, for config records and logs.
    """

    update_block: networks.Block = networks.conv_pool_block
    act_block: networks.Block = networks.conv_pool_block
    refresh_block: networks.Block = networks.conv_pool_block
    top_k: subgoals.TopK = subgoals.top_k_pairs
    seed_vmap: str = "batched"
    per_seed: Any = None
    name: str = "xla"

    def __post_init__(self):
        if self.seed_vmap not in SEED_VMAPS:
            raise ValueError(f"seed_vmap must be one of {SEED_VMAPS}, not {self.seed_vmap!r}")
        if self.seed_vmap != "batched" and self.per_seed is None:
            raise ValueError(f"seed_vmap={self.seed_vmap!r} needs a per_seed wrapper "
                             "(sgrl.kernels.convs.per_seed; sgrl.kernels.backend passes it)")


@dataclasses.dataclass(frozen=True)
class LearnerConfig(Method):
    """Static settings of the learner (hashable: safe to close over in jit): the method's
    choices (``sgrl.choices.Method``), the head and its action count, the task's learning rate and
    target period, and the backend's choices (how the same function is computed)."""

    head: str = "factorized"
    """The learner's head (``sgrl.agents.HEADS``): "factorized" (sub-goals, Q(s, a, g),
    TPG: the paper's `ours`), "q" (Q = Wφ + b: `dqn`, and the imitation and shaping the
    method choices add) or "policy" (behaviour cloning: `lfd`)."""
    num_actions: int = 4
    """A, including the no-op."""
    lr: float = 1e-3
    """Adam learning rate (initial value; traced in opt_state, may differ per seed)."""
    target_period: int = 1000
    """The target network copies the online one every this many updates."""
    eps: float = subgoals.EPS
    """Norms below this count as zero (g = 0, cos = 0)."""
    backend: Backend = Backend()
    """How the functions are computed, not what they compute (``Backend``; default
    XLA's reference formulations). ``sgrl.kernels.backend`` builds the fast ones."""


@flax.struct.dataclass
class TrainState:
    """Everything that changes during training; a pytree (leading [S] under seeds)."""

    params: Any
    target_params: Any
    opt_state: Any
    step: jax.Array  # i32[]
    key: jax.Array  # for stochastic losses: fold_in(key, step) draws; never split or advanced
    hparams: dict  # traced per-seed scalars: gamma, beta, target_period, tpg_weight


def encoder(cfg: LearnerConfig, part: str = "update") -> Encoder:
    """The φ module of ``cfg`` as its backend computes it in ``part``: "update", "act" or
    "refresh" (the same parameters and function in each)."""
    blocks = {"update": cfg.backend.update_block, "act": cfg.backend.act_block,
              "refresh": cfg.backend.refresh_block}
    return Encoder(hidden=cfg.hidden, block=blocks[part], norm=cfg.phi_norm)


def _head(cfg: LearnerConfig):
    heads = {"factorized": lambda: FactorizedQ(cfg.num_actions, cfg.value_dim),
             "q": lambda: DQNHead(cfg.num_actions), "policy": lambda: PolicyHead(cfg.num_actions)}
    if cfg.head not in heads:
        raise ValueError(f"head must be one of {HEADS}, got {cfg.head!r}")
    return heads[cfg.head]()


def optimizer(cfg: LearnerConfig) -> optax.GradientTransformation:
    """Adam with the learning rate as a traced hyperparameter."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=cfg.lr)


def init(key: jax.Array, cfg: LearnerConfig, obs_shape=(80, 80, 1)) -> TrainState:
    """Fresh parameters, target copy, optimizer state and hparams from one key.

    Args:
      key: a typed key (``jax.random.key``); vmap over split keys for seeds.
      cfg: the learner config.
      obs_shape: (h, w, 1) of one observation.

    Returns:
      A TrainState; params are {"encoder", "q"} (head "q"), plus "extractor" (head
      "factorized"), or {"encoder", "policy"} (head "policy"); plus "idm", "gate" and
      "disc" where the method choices add them.
    """
    key, k_enc, k_head, k_ext = jax.random.split(key, 4)
    params = {"encoder": encoder(cfg).init(k_enc, jnp.zeros((1, *obs_shape), jnp.uint8))}
    phi = jnp.zeros((1, cfg.hidden))
    head = _head(cfg)
    if cfg.head == "factorized":
        params["q"] = head.init(k_head, phi, jnp.zeros((1, cfg.value_dim)))
        params["extractor"] = subgoals.init_extractor(
            k_ext, cfg.hidden, cfg.key_dim, cfg.value_dim)
    else:
        params["q" if cfg.head == "q" else "policy"] = head.init(k_head, phi)
    if cfg.imitation == "idm":  # (dqn has no extractor: k_ext is free; dqn's init unchanged)
        frame = jnp.zeros((1, *obs_shape), jnp.uint8)
        first = jnp.zeros((1, *obs_shape[:-1], obs_shape[-1] * (cfg.idm_frames - 1)), jnp.uint8)
        params["idm"] = _idm(cfg).init(k_ext, first, frame)
        if cfg.imitation_gate > 0:  # μ starts uniform (zeros): it keeps every state at first
            shapes = jax.eval_shape(PolicyHead(cfg.num_actions).init, k_ext, phi)
            params["gate"] = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    if cfg.shaping == "disc":  # its own key: dqn's and beyond-idm's inits stay as they were
        params["disc"] = _disc(cfg).init(jax.random.fold_in(k_ext, 1),
                                         jnp.zeros((1, *obs_shape), jnp.uint8))
    hparams = {
        "gamma": jnp.float32(cfg.gamma), "beta": jnp.float32(cfg.beta),
        "target_period": jnp.int32(cfg.target_period),
        "tpg_weight": jnp.float32(cfg.tpg_weight),
    }
    return TrainState(params=params, target_params=jax.tree.map(jnp.copy, params),
                      opt_state=optimizer(cfg).init(params), step=jnp.int32(0),
                      key=key, hparams=hparams)


def guidance_weight(cfg: LearnerConfig, hp, batch: Batch) -> jax.Array:
    """The weight of r^i in the n-step sum, f32[], as ``cfg.guidance_scale`` says."""
    if cfg.guidance_scale == "fixed":
        return hp["beta"]
    if cfg.guidance_scale == "reward":
        return hp["beta"] * sg(jnp.mean(jnp.abs(batch.rewards)))
    raise ValueError(f"guidance_scale must be one of {GUIDANCE_SCALES}, "
                     f"got {cfg.guidance_scale!r}")


def _targets(cfg, hp, batch, q_tpn, beta):
    fn = jax.vmap(losses.n_step_target, in_axes=(0, 0, 0, 0, 0, None, None))
    return fn(batch.rewards, batch.guidance, batch.terminated, batch.truncated,
              q_tpn, hp["gamma"], beta)  # [B]


def _metrics(**kw) -> dict:
    return {k: jnp.asarray(kw.get(k, 0.0), jnp.float32) for k in METRICS}


def subgoal(cfg: LearnerConfig, extractor_params, phi: jax.Array, memory: Memory,
            obs: jax.Array | None = None):
    """g(s) f32[V] and the extraction's aux of one state, as ``cfg.subgoal`` says (``obs``,
    the state's frame u8[h, w, 1], is read by ``similarity="pixels"`` only)."""
    if cfg.subgoal == "constant":
        g = jnp.full((cfg.value_dim,), cfg.value_dim**-0.5, jnp.float32)
        k = cfg.top_k
        return g, {"idx": jnp.zeros((k,), jnp.int32), "weights": jnp.full((k,), 1.0 / k),
                   "scores": jnp.zeros((k,)), "g_norm": jnp.ones(())}
    if cfg.subgoal != "extract":
        raise ValueError(f"subgoal must be one of {SUBGOALS}, got {cfg.subgoal!r}")
    return subgoals.extract(extractor_params, phi, memory, cfg.top_k, cfg.eps,
                            cfg.similarity, obs, cfg.backend.top_k)


def _tpg_return(cfg: LearnerConfig, hp, batch: Batch, q_t, q_tpn):
    """R_t of the TPG loss, f32[B], as ``cfg.tpg_return`` and ``cfg.tpg_baseline`` say."""
    if cfg.tpg_return not in TPG_RETURNS:
        raise ValueError(f"tpg_return must be one of {TPG_RETURNS}, got {cfg.tpg_return!r}")
    bootstrap = q_tpn if cfg.tpg_return == "nstep" else jnp.zeros_like(q_tpn)
    ret = _targets(cfg, hp, batch, bootstrap, 0.0)  # the task reward alone
    if cfg.tpg_baseline:
        ret = ret - sg(jnp.max(q_t, axis=-1))
    return ret


def _ours_forward(params, state: TrainState, batch: Batch, memory: Memory, cfg: LearnerConfig):
    """Everything the ours loss and its diagnostics read, for a batch."""
    enc, head, tp, hp = encoder(cfg), _head(cfg), state.target_params, state.hparams
    extract = jax.vmap(partial(subgoal, cfg), (None, 0, None, 0))
    phi_t = enc.apply(params["encoder"], batch.obs)  # [B, H]
    # TPG direction only. The parameters, not the output, are held constant, so the
    # forward runs undifferentiated (the one-pass pool, no VJP residuals).
    phi_tp1 = enc.apply(sg(params["encoder"]), batch.obs_tp1)
    phi_tpn = sg(enc.apply(tp["encoder"], batch.obs_tpn))  # target network
    # TPG → extractor only: φ(s_t) is a constant for the extractor.
    g_t, aux = extract(params["extractor"], sg(phi_t), memory, batch.obs)  # [B, V]
    g_tpn, _ = extract(tp["extractor"], phi_tpn, memory, batch.obs_tpn)
    # TD → encoder + Q head only: g is a constant for Q.
    q_t = head.apply(params["q"], phi_t, sg(g_t))  # [B, A]
    q_tpn = head.apply(tp["q"], phi_tpn, g_tpn)
    target = _targets(cfg, hp, batch, q_tpn, guidance_weight(cfg, hp, batch))
    ret = _tpg_return(cfg, hp, batch, q_t, q_tpn)  # R_t, from the task reward alone
    d_t = sg((phi_t - phi_tp1) @ params["extractor"]["w_v"])  # realized direction, fixed
    return dict(q_t=q_t, target=target, ret=ret, d_t=d_t, g_t=g_t, aux=aux, phi_t=phi_t)


def _q_forward(params, state: TrainState, batch: Batch, memory: Memory | None,
               cfg: LearnerConfig):
    """What the Q head's terms read: Q(s_t), the n-step target (shaped by the
    discriminator's potential with ``shaping = "disc"``: its loss and diagnostics under
    "disc"), φ(s_t)."""
    enc, head, tp = encoder(cfg), _head(cfg), state.target_params
    phi_t = enc.apply(params["encoder"], batch.obs)
    q_t = head.apply(params["q"], phi_t)  # [B, A]
    q_tpn = head.apply(tp["q"], enc.apply(tp["encoder"], batch.obs_tpn))
    target = _targets(cfg, state.hparams, batch, q_tpn, 0.0)  # no guidance for DQN
    out = dict(q_t=q_t, target=target, phi_t=phi_t)
    if cfg.shaping == "disc":
        shaping, out["disc"] = _disc_shaping(params, state, batch, memory, cfg)
        out["target"] = target + cfg.shaping_weight * shaping
    return out


def _policy_forward(params, state, batch: Batch, memory, cfg: LearnerConfig):
    """What behaviour cloning reads: the policy's logits on s_t and φ(s_t)."""
    del state, memory
    phi = encoder(cfg).apply(params["encoder"], batch.obs)
    return dict(logits=_head(cfg).apply(params["policy"], phi), phi_t=phi)


def _td_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    td = jax.vmap(losses.td_loss, (0, 0, 0, None))(f["q_t"], batch.action, f["target"],
                                                  cfg.huber_delta)
    return jnp.mean(td), dict(td_loss=jnp.mean(td), q_mean=jnp.mean(f["q_t"]),
                              target_mean=jnp.mean(f["target"]))


def _tpg_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    tpg = jax.vmap(losses.tpg_loss, (0, 0, 0, None))(f["d_t"], f["g_t"], f["ret"], cfg.eps)
    if cfg.subgoal == "constant":
        tpg = jnp.zeros_like(tpg)
    g_norm = f["aux"]["g_norm"]
    return state.hparams["tpg_weight"] * jnp.mean(tpg), dict(
        tpg_loss=jnp.mean(tpg), g_norm=jnp.mean(g_norm), g_zero_frac=jnp.mean(g_norm == 0.0))


def _bc_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    loss = jnp.mean(jax.vmap(losses.bc_loss)(f["logits"], batch.action))
    return loss, dict(bc_loss=loss)


def _disc_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    return f["disc"]["disc_loss"], f["disc"]


def _idm_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    """The inverse model's loss; it also labels the expert states for the "gate" and
    "margin" terms (``_idm_imitation``), which read its results from ``f``."""
    q_a = jnp.take_along_axis(f["q_t"], batch.action[:, None], -1)[:, 0]
    f["imitation_scale"] = scale = imitation_scale(cfg, f["target"] - q_a)
    f["imitation"] = imitation = _idm_imitation(params, state, batch, memory, cfg, scale)
    return imitation["idm_loss"], dict(imitation, imitation_scale=scale)


def _gate_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    return f["imitation"]["bc_loss"], {}


def _margin_term(params, state, batch: Batch, memory, cfg: LearnerConfig, f: dict):
    weight = cfg.imitation_weight * imitation_decay(cfg, state.step)
    if cfg.imitation_trust == "kappa":
        weight = weight * f["imitation"]["idm_kappa"]
    return weight * f["imitation_scale"] * f["imitation"]["margin_loss"], {}


_FORWARDS = {"factorized": _ours_forward, "q": _q_forward, "policy": _policy_forward}
"""Per head: ``forward(params, state, batch, memory, cfg) -> dict`` that its terms read."""
TERMS = {"td": _td_term, "tpg": _tpg_term, "bc": _bc_term, "disc": _disc_term,
         "idm": _idm_term, "gate": _gate_term, "margin": _margin_term}
"""Each loss term (``sgrl.agents.loss_terms`` names them): ``term(params, state, batch,
memory, cfg, f) -> (its part of the loss f32[], metrics)``, ``f`` the head's forward. The
loss is their sum, in ``loss_terms``' order."""


def _loss(params, state: TrainState, batch: Batch, memory, cfg: LearnerConfig):
    f = _FORWARDS[cfg.head](params, state, batch, memory, cfg)
    loss, metrics = None, {}
    for name in agents.loss_terms(cfg.head, cfg):
        part, m = TERMS[name](params, state, batch, memory, cfg, f)
        loss = part if loss is None else loss + part
        metrics.update(m)
    return loss, _metrics(loss=loss, phi_dead_frac=dead_fraction(f["phi_t"]), **metrics)


def _disc(cfg: LearnerConfig) -> Discriminator:
    return Discriminator(cfg.hidden, block=cfg.backend.update_block)


def potential(cfg: LearnerConfig, disc_params, obs: jax.Array) -> jax.Array:
    """Φ(s) = D(s) f32[B] of frames u8[B, h, w, 1] under ``disc_params`` (``shaping="disc"``;
    the update reads the target network's, probes any)."""
    return jax.nn.sigmoid(_disc(cfg).apply(disc_params, obs))


def _disc_shaping(params, state: TrainState, batch: Batch, memory: Memory,
                  cfg: LearnerConfig):
    """``shaping="disc"``: the shaping term f32[B] (``losses.potential_shaping``, Φ = D of
    the target network's discriminator: it moves with the target network, not at every
    update) and the discriminator's loss and diagnostics.

    The discriminator trains on the replay batch's s_t (label 0) and as many expert frames
    (label 1), the first frames of pairs drawn uniformly from the memory with
    ``fold_in(fold_in(state.key, state.step), 1)`` (the inverse model's draw is
    ``fold_in(state.key, state.step)``). Its loss trains its own parameters only: the
    shaping is a constant of the TD loss.
    """
    disc = _disc(cfg)
    key = jax.random.fold_in(jax.random.fold_in(state.key, state.step), 1)
    s_e = memory.frames[draw_expert_pairs(key, memory, batch.obs.shape[0])[:, 0]]
    logit_e, logit_a = disc.apply(params["disc"], s_e), disc.apply(params["disc"], batch.obs)
    tp = state.target_params["disc"]
    pot_t, pot_tpn = potential(cfg, tp, batch.obs), potential(cfg, tp, batch.obs_tpn)
    shaping = jax.vmap(losses.potential_shaping, (0, 0, 0, 0, None))(
        pot_t, pot_tpn, batch.terminated, batch.truncated, state.hparams["gamma"])
    return shaping, dict(disc_loss=losses.discriminator_loss(logit_e, logit_a),
                         disc_expert=jnp.mean(jax.nn.sigmoid(logit_e)),
                         disc_agent=jnp.mean(jax.nn.sigmoid(logit_a)),
                         shaping_mean=jnp.mean(shaping))


def dead_fraction(phi: jax.Array) -> jax.Array:
    """f32[]: the fraction of φ's units that are 0 on every state of the batch f32[B, H]
    (ReLU units that no state activates receive no gradient: they stay dead)."""
    return jnp.mean(jnp.all(phi <= 0.0, axis=0))


def imitation_decay(cfg: LearnerConfig, step: jax.Array) -> jax.Array:
    """f32[]: λ's factor at update ``step`` (``cfg.imitation_decay``): 1 − step / D,
    floored at 0; 1 when D = 0."""
    if cfg.imitation_decay == 0:
        return jnp.float32(1.0)
    return jnp.clip(1.0 - step / cfg.imitation_decay, 0.0, 1.0).astype(jnp.float32)


def imitation_scale(cfg: LearnerConfig, td_error: jax.Array) -> jax.Array:
    """c of ``cfg.imitation_scale``, f32[] (no gradient): 1 ("fixed"), or the mean size of
    the TD loss's gradient on Q, mean |clip(δ, ±huber_delta)| over the batch ("td")."""
    if cfg.imitation_scale == "fixed":
        return jnp.float32(1.0)
    if cfg.imitation_scale == "td":
        delta = jnp.inf if cfg.huber_delta is None else cfg.huber_delta
        return sg(jnp.mean(jnp.minimum(jnp.abs(td_error), delta)))
    raise ValueError(f"imitation_scale must be one of {IMITATION_SCALES}, "
                     f"got {cfg.imitation_scale!r}")


def _idm(cfg: LearnerConfig) -> InverseDynamics:
    return InverseDynamics(cfg.num_actions, cfg.hidden, block=cfg.backend.update_block)


def idm_inputs(s: jax.Array, s1: jax.Array, s2: jax.Array | None = None):
    """The inverse model's two inputs for a window of frames u8[B, h, w, 1]: (s, s1), or
    with s2 (``idm_frames = 3``) the first two frames as channels and s2."""
    return (s, s1) if s2 is None else (jnp.concatenate([s, s1], -1), s2)


def pairs_with_successor(pairs: jax.Array, num_frames: int) -> jax.Array:
    """bool[N]: pair (f, f+1) is followed by a pair (f+1, f+2), so frame f+2 is of the same
    episode (``idm_frames = 3``); the pairs' order does not matter."""
    starts = jnp.zeros(num_frames, bool).at[pairs[:, 0]].set(True)
    return starts[pairs[:, 1]]


def draw_expert_pairs(key: jax.Array, memory: Memory, n: int) -> jax.Array:
    """``n`` expert pairs i32[n, 2] (frame indices), uniform over the pairs ``memory.mask``
    allows (a single-seed memory), with replacement."""
    idx = jax.random.categorical(key, jnp.where(memory.mask, 0.0, -jnp.inf), shape=(n,))
    return memory.pairs[idx]


def _idm_imitation(params, state: TrainState, batch: Batch, memory: Memory,
                   cfg: LearnerConfig, scale: jax.Array):
    """``imitation="idm"``: the inverse-dynamics loss on the agent's own transitions, and
    the large-margin loss on expert states labelled by that model, its margin
    ``scale · cfg.margin`` (``imitation_scale``).

    The expert pairs, ``cfg.imitation_pairs`` of a batch (half by default), are drawn
    inside the update, uniformly over the
    memory's allowed pairs, with ``fold_in(state.key, state.step)``: a function of the
    seed and the step. Gradients: the inverse-dynamics loss trains its own network
    only; the labels are constants; the margin loss reaches the Q head, and φ unless
    ``cfg.margin_encoder`` is False. With ``cfg.imitation_gate``, a cloning head μ on
    sg(φ) learns the labels ("bc_loss", its own gradient only) and the margin loss counts
    only the states ``imitation_kept`` keeps (the mean over all states: a state left out
    adds 0); with ``cfg.label_confidence``, only those whose label has at least that
    probability under the inverse model; with ``cfg.value_filter``, only those where the
    agent's own Q does not rate the label far below its best action
    (``losses.value_consistent``). With ``cfg.imitation_trust = "kappa"`` it also
    returns "idm_kappa", the inverse model's chance-corrected balanced accuracy on the
    agent's batch (``losses.label_trust``), by which the caller weighs the margin loss.
    """
    enc, head, idm = encoder(cfg), _head(cfg), _idm(cfg)
    three = cfg.idm_frames == 3
    x, x_last = idm_inputs(batch.obs, batch.obs_tp1, batch.obs_tp2 if three else None)
    # With 3 frames, s_{t+2} exists where step t+1 is in the window.
    valid = ((1.0 - batch.terminated[:, 0]) * (1.0 - batch.truncated[:, 0]) if three
             else jnp.ones(batch.action.shape, jnp.float32))
    logits = idm.apply(params["idm"], x, x_last)  # [B, A]
    count = jnp.maximum(jnp.sum(valid), 1.0)
    ce = jax.vmap(losses.bc_loss)(logits, batch.action)
    idm_loss = (losses.class_balanced_mean(ce, batch.action, cfg.num_actions, valid)
                if cfg.idm_balance else jnp.sum(valid * ce) / count)
    hits = (jnp.argmax(logits, -1) == batch.action).astype(jnp.float32)
    idm_acc = jnp.sum(valid * hits) / count
    if three:
        memory = memory.replace(mask=memory.mask & pairs_with_successor(memory.pairs,
                                                                        memory.frames.shape[0]))
    pairs = draw_expert_pairs(jax.random.fold_in(state.key, state.step), memory,
                              max(1, int(batch.obs.shape[0] * cfg.imitation_pairs)))
    s_e = memory.frames[pairs[:, 0]]
    e, e_last = idm_inputs(s_e, memory.frames[pairs[:, 1]],
                           memory.frames[pairs[:, 1] + 1] if three else None)
    logits_label = idm.apply(sg(params["idm"]), e, e_last)
    label = jnp.argmax(logits_label, -1).astype(jnp.int32)
    enc_params = params["encoder"] if cfg.margin_encoder else sg(params["encoder"])
    phi_e = enc.apply(enc_params, s_e)
    q_e = head.apply(params["q"], phi_e)
    margin = jax.vmap(losses.large_margin_loss, (0, 0, None))(q_e, label, scale * cfg.margin)
    out = dict(idm_loss=idm_loss, idm_acc=idm_acc)
    if cfg.imitation_trust == "kappa":
        balanced = losses.class_balanced_mean(hits, batch.action, cfg.num_actions, valid)
        out["idm_kappa"] = sg(losses.label_trust(balanced, cfg.num_actions))
    kept = None  # f32[B]: which labelled expert states the margin loss counts
    if cfg.label_confidence > 0:
        kept = (jnp.max(jax.nn.softmax(logits_label), -1) >= cfg.label_confidence).astype(
            jnp.float32)
    if cfg.value_filter > 0:
        agree = losses.value_consistent(sg(q_e), label, cfg.value_filter * scale * cfg.margin)
        kept = agree if kept is None else kept * agree
    if cfg.imitation_gate > 0:
        logits_e = PolicyHead(cfg.num_actions).apply(params["gate"], sg(phi_e))
        out["bc_loss"] = jnp.mean(jax.vmap(losses.bc_loss)(logits_e, label))
        keep = imitation_kept(sg(jax.nn.softmax(logits_e)), label, cfg.imitation_gate)
        kept = keep if kept is None else kept * keep
    if kept is not None:
        margin = margin * kept
        out["imitation_kept"] = jnp.mean(kept)
    return dict(out, margin_loss=jnp.mean(margin))


def imitation_kept(probs: jax.Array, label: jax.Array, gate: float) -> jax.Array:
    """f32[B]: 1 where no action but the label has probability ≥ ``gate`` under μ
    (``probs`` f32[B, A]), else 0 (``Method.imitation_gate``)."""
    others = jnp.where(jax.nn.one_hot(label, probs.shape[-1], dtype=bool), 0.0, probs)
    return (jnp.max(others, -1) < gate).astype(jnp.float32)


def make_loss(cfg: LearnerConfig):
    """Returns ``loss(params, state, batch, memory) -> (loss f32[], metrics)`` for cfg.head.

    Its metrics "td_loss", "tpg_loss", "bc_loss" are differentiable, so the
    gradient routing of each loss can be inspected on its own.
    """
    if cfg.head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {cfg.head!r}")
    if cfg.imitation not in IMITATIONS or (cfg.imitation != "none" and cfg.head != "q"):
        raise ValueError(f"imitation must be one of {IMITATIONS}, and 'idm' needs the "
                         f"head 'q'; got {cfg.imitation!r} with {cfg.head!r}")
    if cfg.shaping not in SHAPINGS or (cfg.shaping != "none" and cfg.head != "q"):
        raise ValueError(f"shaping must be one of {SHAPINGS}, and 'disc' needs the head "
                         f"'q'; got {cfg.shaping!r} with {cfg.head!r}")
    if cfg.imitation_trust not in IMITATION_TRUSTS:
        raise ValueError(f"imitation_trust must be one of {IMITATION_TRUSTS}, "
                         f"got {cfg.imitation_trust!r}")
    if 0 < cfg.imitation_gate <= 1 / cfg.num_actions:
        raise ValueError(f"imitation_gate must exceed 1/num_actions = {1 / cfg.num_actions:.3g}"
                         f" (a uniform μ would leave every state out); got {cfg.imitation_gate}")
    return partial(_loss, cfg=cfg)


DIAGNOSTICS = ("alpha_entropy", "g_spread", "pairs_unique_frac", "guidance_share",
               "tpg_return_mean", "tpg_return_std")
"""Keys of the dict ``make_diagnostics`` returns (0 where an agent has no such part)."""


def make_diagnostics(cfg: LearnerConfig):
    """Returns ``diagnose(state, batch, memory) -> {name: f32[]}`` (names in ``DIAGNOSTICS``).

    What the study reads to explain an outcome, on one batch, at log time only:

    * ``alpha_entropy``: mean entropy of the top-k softmax α (log k: uniform weights).
    * ``g_spread``: mean ‖g(s) − ḡ‖ over the batch (0: g does not depend on the state).
    * ``pairs_unique_frac``: distinct chosen pairs / (B·k) (1/(B·k): one pair for all).
    * ``guidance_share``: mean |β Σγ^k r^i| / (mean |Σγ^k r| + mean |β Σγ^k r^i|) over
      the n-step windows, the part of the target's reward sum that is guidance.
    * ``tpg_return_mean``, ``tpg_return_std``: the R_t the TPG loss weights by.
    """
    def diagnose(state: TrainState, batch: Batch, memory: Memory | None = None):
        hp, zeros = state.hparams, jnp.zeros((batch.rewards.shape[0], cfg.num_actions))
        task = jnp.abs(_targets(cfg, hp, batch, zeros, 0.0))
        guide = jnp.abs(_targets(cfg, hp, batch._replace(rewards=jnp.zeros_like(batch.rewards)),
                                 zeros, guidance_weight(cfg, hp, batch) if cfg.head == "factorized"
                                 else 0.0))
        out = dict.fromkeys(DIAGNOSTICS, jnp.float32(0.0))
        out["guidance_share"] = jnp.mean(guide) / jnp.maximum(
            jnp.mean(task) + jnp.mean(guide), 1e-12)
        if cfg.head == "factorized":
            f = _ours_forward(state.params, state, batch, memory, cfg)
            w, g, idx = f["aux"]["weights"], f["g_t"], f["aux"]["idx"]
            out["alpha_entropy"] = jnp.mean(-jnp.sum(jnp.where(w > 0, w * jnp.log(
                jnp.where(w > 0, w, 1.0)), 0.0), -1))
            out["g_spread"] = jnp.mean(jnp.linalg.norm(g - jnp.mean(g, 0), axis=-1))
            flat = jnp.sort(idx.reshape(-1))
            out["pairs_unique_frac"] = (1 + jnp.sum(flat[1:] != flat[:-1])) / flat.size
            out["tpg_return_mean"], out["tpg_return_std"] = jnp.mean(f["ret"]), jnp.std(f["ret"])
        return {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}

    return diagnose


def make_chosen(cfg: LearnerConfig):
    """Returns ``chosen(params, obs u8[B, h, w, 1], memory) -> idx i32[B, k]``, the pairs
    each state's sub-goal attends to (zeros for a constant g)."""
    enc = encoder(cfg)

    def chosen(params, obs, memory: Memory):
        phi = enc.apply(params["encoder"], obs)
        return jax.vmap(lambda p, o: subgoal(cfg, params["extractor"], p, memory, o)[1]["idx"])(
            phi, obs)

    return chosen


def needs(cfg: LearnerConfig) -> frozenset[str]:
    """What the learner of ``cfg`` needs (``sgrl.agents.needs``: "memory" is the expert
    memory with its φ cache, which only the factorized head reads)."""
    return agents.needs(cfg.head, cfg)


def make_update(cfg: LearnerConfig):
    """Returns the pure, un-jitted ``update(state, batch, memory) -> (state, metrics)``.

    ``memory`` is a single-seed ``Memory`` (ignored by dqn and lfd; pass None there).
    ``metrics`` holds the scalars named in ``METRICS``. The target network is synced
    inside the function with ``optax.periodic_update`` (a traced period).
    """
    loss_fn, tx = make_loss(cfg), optimizer(cfg)

    def update(state: TrainState, batch: Batch, memory: Memory | None = None):
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, state, batch, memory)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        step = state.step + 1
        target = optax.periodic_update(params, state.target_params, step,
                                       state.hparams["target_period"])
        metrics["grad_norm"] = optax.tree.norm(grads)
        return state.replace(params=params, target_params=target, opt_state=opt_state,
                             step=step), metrics

    mode = cfg.backend.seed_vmap
    if mode == "batched":
        return update
    return cfg.backend.per_seed(update, sequential=mode == "map")


def make_act(cfg: LearnerConfig):
    """Returns ``act(params, memory, obs u8[h,w,1], key, epsilon) -> (action i32[], aux)``.

    ε-greedy on Q (ours, dqn) or on the policy's logits (lfd). ``aux`` has "phi"
    f32[H], "g" f32[V] (zeros for dqn/lfd), "q" f32[A], and the state and sub-goal in
    the guidance reward's space, "guide_x" and "guide_g" (``cfg.guidance_space``: φ
    and g, or the frame's principal components and ``pixel_subgoal``), so the actor
    can compute the guidance reward without another encoding.
    """
    enc, head = encoder(cfg, "act"), _head(cfg)
    guide = _guide_space(cfg)

    def act(params, memory: Memory | None, obs: jax.Array, key: jax.Array, epsilon):
        phi = enc.apply(params["encoder"], obs[None])[0]  # [H]
        g = jnp.zeros((cfg.value_dim,), jnp.float32)
        if cfg.head == "factorized":
            g, _ = subgoal(cfg, params["extractor"], phi, memory, obs)
            q = head.apply(params["q"], phi[None], g[None])[0]
        else:
            q = head.apply(params["q" if cfg.head == "q" else "policy"], phi[None])[0]
        k_explore, k_action = jax.random.split(key)
        explore = jax.random.uniform(k_explore) < epsilon
        random_action = jax.random.randint(k_action, (), 0, cfg.num_actions)
        action = jnp.where(explore, random_action, jnp.argmax(q)).astype(jnp.int32)
        aux = {"phi": phi, "g": g, "q": q, "guide_x": phi, "guide_g": g}
        if guide == "pixels" and cfg.head == "factorized":
            aux["guide_x"] = subgoals.pixel_query(memory, obs)
            aux["guide_g"] = subgoals.pixel_subgoal(memory, obs, cfg.top_k, cfg.eps,
                                                    cfg.backend.top_k)
        return action, aux

    return act


def make_act_seeds(cfg: LearnerConfig):
    """``make_act`` over S seeds of k environments each: the one acting function of
    training, evaluation and self-teaching's tests.

    Returns ``act_seeds(params [S], memory [S] or None, obs u8[S, k, h, w, 1], base_keys
    [S], counter i32[], epsilon) -> (actions i32[S, k], aux with leading [S, k])``.
    Environment j of seed s acts with ``fold_in(base_keys[s], counter + j)``: the key of
    its step, made inside jit, so no key is passed in twice. A ``None`` memory (a policy
    that needs none) is shared by every seed.
    """
    act = make_act(cfg)

    def act_seeds(params, memory: Memory | None, obs, base_keys, counter, epsilon):
        k = obs.shape[1]
        keys = jax.vmap(lambda key: jax.vmap(lambda j: jax.random.fold_in(
            key, counter + j))(jnp.arange(k)))(base_keys)  # [S, k]
        axes = None if memory is None else subgoals.seed_axes(memory)
        streams = jax.vmap(act, in_axes=(None, None, 0, 0, None))
        return jax.vmap(streams, in_axes=(0, axes, 0, 0, None))(params, memory, obs, keys,
                                                                 epsilon)

    return act_seeds


def _guide_space(cfg: LearnerConfig) -> str:
    if cfg.guidance_space not in GUIDANCE_SPACES:
        raise ValueError(f"guidance_space must be one of {GUIDANCE_SPACES}, "
                         f"got {cfg.guidance_space!r}")
    return cfg.guidance_space


def make_guide_state(cfg: LearnerConfig):
    """Returns ``guide_state(params, memory, obs u8[h,w,1]) -> x``, a state in the guidance
    reward's space (act's aux "guide_x"), for a final state that is never acted on."""
    enc, guide = encoder(cfg, "act"), _guide_space(cfg)

    def guide_state(params, memory: Memory | None, obs: jax.Array) -> jax.Array:
        if guide == "pixels" and cfg.head == "factorized":
            return subgoals.pixel_query(memory, obs)
        return enc.apply(params["encoder"], obs[None])[0]

    return guide_state


REFRESH_CHUNK = 32
"""Frames per refresh chunk. With oneDNN, 16–32 frames ran 9–10% faster than 512 in
two interleaved probes (the first layer's 26 MB output stays in cache for its pool);
``experiments.bench_learner`` times 32 against 512."""


def make_refresh(cfg: LearnerConfig, chunk_size: int = REFRESH_CHUNK):
    """Returns ``refresh(params, memory) -> memory`` re-encoding the cache with params' φ
    (its encoder as ``cfg.backend.refresh_block`` computes it)."""
    enc = encoder(cfg, "refresh")
    return partial(_refresh, enc=enc, chunk_size=chunk_size)


def _refresh(params, memory: Memory, enc: Encoder, chunk_size: int) -> Memory:
    return subgoals.refresh(params["encoder"], memory, encoder=enc, chunk_size=chunk_size)


def guidance_reward(params, phi_tm1: jax.Array, phi_t: jax.Array, g_tm1: jax.Array,
                    eps: float = subgoals.EPS, space: str = "features") -> jax.Array:
    """The actor's r^i_t = cos(W^v(φ(s_{t−1}) − φ(s_t)), g(s_{t−1})), f32[].

    Args:
      params: TrainState.params; without an extractor (dqn, lfd) the reward is 0.
      phi_tm1, phi_t: f32[H] from ``act``'s aux "guide_x" at t−1 and t (φ).
      g_tm1: f32[V] from ``act``'s aux "guide_g" at t−1.
      space: ``LearnerConfig.guidance_space``; "constant" gives 1; with "pixels" the aux
        are the frames' principal components f32[P] and the fixed sub-goal, and the step
        is compared with it directly, cos(x_{t−1} − x_t, g_{t−1}), without W^v.
    """
    if "extractor" not in params:
        return jnp.zeros((), jnp.float32)
    if space == "constant":
        return jnp.ones((), jnp.float32)
    d_t = phi_tm1 - phi_t
    if space == "features":
        d_t = d_t @ params["extractor"]["w_v"]
    return losses.guidance_reward(d_t, g_tm1, eps)
