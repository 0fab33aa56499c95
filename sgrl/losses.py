"""Per-example losses and targets in the rlax manner; callers add the batch axis with vmap.

Each function handles one transition. Names follow rlax: ``_tm1`` is the state
where the action was taken, ``_t`` what came after it. Which parameters a loss
trains is decided by the ``stop_gradient`` calls here and in ``sgrl.learner``:

* ``td_loss`` trains whatever produced ``q_tm1`` (the encoder and the Q head);
  its target is a constant.
* ``tpg_loss`` trains whatever produced ``g_tm1`` (the extractor W^k, W^v); the
  realized direction and the return are constants (as in FeUdal).
* ``bc_loss`` trains whatever produced ``logits_tm1`` (encoder + policy head).
* ``discriminator_loss`` trains whatever produced the logits (the discriminator);
  ``potential_shaping`` is a constant, like the target it is added to.
"""

import chex
import jax
import jax.numpy as jnp

from sgrl.subgoals import EPS, safe_normalize


def cosine(x: jax.Array, y: jax.Array, eps: float = EPS) -> jax.Array:
    """cos(x, y), and 0 when either norm is below ``eps`` (finite value and gradient).

    Args:
      x, y: f32[V].

    Returns:
      f32[].
    """
    chex.assert_rank([x, y], 1)
    return jnp.dot(safe_normalize(x, eps)[0], safe_normalize(y, eps)[0])


def guidance_reward(d_t: jax.Array, g_tm1: jax.Array, eps: float = EPS) -> jax.Array:
    """r^i_t = cos(W^v(φ(s_{t−1}) − φ(s_t)), g(s_{t−1})).

    Args:
      d_t: f32[V], the realized direction W^v(φ(s_{t−1}) − φ(s_t)).
      g_tm1: f32[V], the sub-goal chosen at s_{t−1}.
      eps: norms below this give a reward of 0.

    Returns:
      f32[] in [−1, 1].
    """
    chex.assert_rank([d_t, g_tm1], 1)
    chex.assert_type([d_t, g_tm1], float)
    return cosine(d_t, g_tm1, eps)


def n_step_target(r_t: jax.Array, guidance_t: jax.Array, terminated_t: jax.Array,
                  truncated_t: jax.Array, q_tpn: jax.Array, gamma: jax.Array,
                  beta: jax.Array) -> jax.Array:
    """R^(n) = Σ_{k<m} γ^k (r_k + β r^i_k) + γ^m max_b Q(s_{t+m}, b) [not after termination].

    The window is cut at its first end: m is n, or the index of the first
    terminated/truncated step plus one; steps after it are ignored whatever they
    hold. The bootstrap is dropped if the window ended by termination and kept
    on truncation (a timeout is not a terminal state).

    Args:
      r_t: f32[n] task rewards r_{t+1..t+n}.
      guidance_t: f32[n] guidance rewards of the same steps.
      terminated_t: f32[n], 1 where the episode terminated at that step.
      truncated_t: f32[n], 1 where the episode was truncated at that step.
      q_tpn: f32[A], Q(s_{t+m}, ·) from the target network.
      gamma: f32[] discount; beta: f32[] weight of the guidance reward.

    Returns:
      f32[], the target, with no gradient.
    """
    chex.assert_rank([r_t, guidance_t, terminated_t, truncated_t, q_tpn], 1)
    chex.assert_equal_shape([r_t, guidance_t, terminated_t, truncated_t])
    alive, m, kept = _window(terminated_t, truncated_t)
    steps = jnp.arange(r_t.shape[0], dtype=r_t.dtype)
    discounted = jnp.sum(alive * gamma**steps * (r_t + beta * guidance_t))
    bootstrap = kept * gamma**m * jnp.max(q_tpn)
    return jax.lax.stop_gradient(discounted + bootstrap)


def _window(terminated_t: jax.Array, truncated_t: jax.Array):
    """(alive f32[n], m f32[], kept f32[]) of an n-step window: alive_k = 1 until (and
    including) the first end, m = Σ alive (the steps to s_{t+m}), kept = 0 if the window
    ended by termination (no value after it), else 1."""
    ends = jnp.maximum(terminated_t, truncated_t)
    alive = jnp.cumprod(jnp.concatenate([jnp.ones((1,)), 1.0 - ends[:-1]]))
    return alive, jnp.sum(alive), 1.0 - jnp.sum(alive * terminated_t)


def potential_shaping(pot_tm1: jax.Array, pot_tpn: jax.Array, terminated_t: jax.Array,
                      truncated_t: jax.Array, gamma: jax.Array) -> jax.Array:
    """Σ_{k<m} γ^k F_k for potential-based shaping F = γ Φ(s') − Φ(s) (Ng et al. 1999):
    the sum telescopes to γ^m Φ(s_{t+m}) − Φ(s_t), with Φ = 0 after a termination (so
    every episode's shaped return differs from its own by −Φ(s_0) alone, and the optimal
    policies are the task's) and Φ(s_{t+m}) kept on truncation.

    Args:
      pot_tm1: f32[], Φ(s_t); pot_tpn: f32[], Φ(s_{t+m}) (m as in ``n_step_target``).
      terminated_t, truncated_t: f32[n], the window's ends.
      gamma: f32[] discount.

    Returns:
      f32[], with no gradient: add it, weighted, to the n-step target.
    """
    chex.assert_rank([pot_tm1, pot_tpn, terminated_t, truncated_t], [0, 0, 1, 1])
    _, m, kept = _window(terminated_t, truncated_t)
    return jax.lax.stop_gradient(kept * gamma**m * pot_tpn - pot_tm1)


def discriminator_loss(logit_expert: jax.Array, logit_agent: jax.Array) -> jax.Array:
    """Logistic loss of a state discriminator D = sigmoid(logit): expert states are 1,
    the agent's 0, each half weighing ½ whatever its size.

    Args:
      logit_expert: f32[E], logits of expert states; logit_agent: f32[B], the agent's.

    Returns:
      f32[], ½ mean −log D(ŝ) + ½ mean −log(1 − D(s)).
    """
    chex.assert_rank([logit_expert, logit_agent], 1)
    return 0.5 * (jnp.mean(jax.nn.softplus(-logit_expert))
                  + jnp.mean(jax.nn.softplus(logit_agent)))


def td_loss(q_tm1: jax.Array, a_tm1: jax.Array, target_tm1: jax.Array,
            huber_delta: float | None = 1.0) -> jax.Array:
    """Huber (or, with ``huber_delta=None``, ½ squared) TD error of one transition.

    Args:
      q_tm1: f32[A], Q(s_t, ·) of the online network (trains encoder + Q head).
      a_tm1: i32[], the action taken.
      target_tm1: f32[], the n-step target (treated as a constant).
      huber_delta: quadratic-to-linear point; ``None`` gives ½ δ².

    Returns:
      f32[].
    """
    chex.assert_rank([q_tm1, a_tm1, target_tm1], [1, 0, 0])
    chex.assert_type([q_tm1, a_tm1, target_tm1], [float, int, float])
    err = jax.lax.stop_gradient(target_tm1) - q_tm1[a_tm1]
    if huber_delta is None:
        return 0.5 * jnp.square(err)
    abs_err = jnp.abs(err)
    quad = jnp.minimum(abs_err, huber_delta)
    return 0.5 * jnp.square(quad) + huber_delta * (abs_err - quad)


def tpg_loss(d_t: jax.Array, g_tm1: jax.Array, return_tm1: jax.Array,
             eps: float = EPS) -> jax.Array:
    """Transition policy gradient: −cos(d_t, g(s_t)) · R_t, descended.

    Its gradient is −∇_g cos(W^v(φ(s_t) − φ(s_{t+1})), g(s_t)) · R_t: only the
    sub-goal moves. The realized direction ``d_t`` and the return are fixed
    targets (stop-gradient), as in FeUdal networks.

    Args:
      d_t: f32[V], W^v(φ(s_t) − φ(s_{t+1})) (made a constant here).
      g_tm1: f32[V], g(s_t) (trains the extractor).
      return_tm1: f32[], R_t, the task return (or advantage) of the transition.

    Returns:
      f32[].
    """
    chex.assert_rank([d_t, g_tm1, return_tm1], [1, 1, 0])
    d_t = jax.lax.stop_gradient(d_t)
    return -cosine(d_t, g_tm1, eps) * jax.lax.stop_gradient(return_tm1)


def bc_loss(logits_tm1: jax.Array, a_tm1: jax.Array) -> jax.Array:
    """Cross-entropy of the softmax policy on a demonstrated (or self-taught) action.

    Args:
      logits_tm1: f32[A].
      a_tm1: i32[].

    Returns:
      f32[], −log μ(a_tm1 | s).
    """
    chex.assert_rank([logits_tm1, a_tm1], [1, 0])
    chex.assert_type([logits_tm1, a_tm1], [float, int])
    return -jax.nn.log_softmax(logits_tm1)[a_tm1]


def class_balanced_mean(per_example: jax.Array, label: jax.Array, num_classes: int,
                        weight: jax.Array | None = None) -> jax.Array:
    """The mean over the classes present in the batch of each class's mean loss.

    Args:
      per_example: f32[B], a loss per example.
      label: i32[B], each example's class.
      num_classes: C.
      weight: f32[B] of 0/1, which examples count (default: all).

    Returns:
      f32[], Σ_c [n_c > 0] mean_{i: label_i = c} loss_i / #{c: n_c > 0}, where n_c counts
      the batch's (counted) examples of class c: every class present weighs the same.
    """
    chex.assert_rank([per_example, label], [1, 1])
    chex.assert_equal_shape([per_example, label])
    weight = jnp.ones_like(per_example) if weight is None else weight
    counts = jnp.zeros(num_classes, per_example.dtype).at[label].add(weight)
    w = weight / (jnp.maximum(counts[label], 1.0) * jnp.maximum(jnp.sum(counts > 0), 1))
    return jnp.sum(jax.lax.stop_gradient(w) * per_example)


def large_margin_loss(q_tm1: jax.Array, a_tm1: jax.Array,
                      margin: float | jax.Array) -> jax.Array:
    """DQfD's supervised loss: max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), l = margin · [a ≠ a_E].

    Args:
      q_tm1: f32[A], Q of a demonstrated state.
      a_tm1: i32[], the action demonstrated (or, for ``imitation="idm"``, inferred) there.
      margin: how far above the other actions' Q the demonstrated one is pushed (f32[]).

    Returns:
      f32[], 0 once a_E leads every other action by the margin.
    """
    chex.assert_rank([q_tm1, a_tm1], [1, 0])
    chex.assert_type([q_tm1, a_tm1], [float, int])
    penalty = margin * (jnp.arange(q_tm1.shape[0]) != a_tm1)
    return jnp.max(q_tm1 + penalty) - q_tm1[a_tm1]


def label_trust(balanced_accuracy: jax.Array, num_classes: int) -> jax.Array:
    """κ = clip((acc − 1/C) / (1 − 1/C), 0, 1): a classifier's balanced accuracy with chance
    removed, 0 for one that tells no class apart (or worse), 1 for a perfect one.

    Args:
      balanced_accuracy: f32[], the mean over the classes present of each class's recall
        (``class_balanced_mean`` of the 0/1 hits).
      num_classes: C ≥ 2.

    Returns:
      f32[] in [0, 1] (``Method.imitation_trust = "kappa"`` weighs the margin loss by it).
    """
    chance = 1.0 / num_classes
    return jnp.clip((balanced_accuracy - chance) / (1.0 - chance), 0.0, 1.0)


def value_consistent(q_tm1: jax.Array, a_tm1: jax.Array, tolerance: float | jax.Array) -> jax.Array:
    """1 where the labelled action's value is within ``tolerance`` of the best one,
    max_a Q(s, a) − Q(s, a_E) ≤ tolerance, else 0 (a value filter on imitation, after the
    Q-filter of Nair et al. 2018: a label that the agent's own values rate far below its
    greedy action is not imitated; one within the tolerance is, and the margin loss then
    settles a near tie in the label's favour).

    Args:
      q_tm1: f32[B, A], Q of the labelled states (held constant by the caller).
      a_tm1: i32[B], the labels.
      tolerance: how far below the best action a label may lie (f32[] or a float).

    Returns:
      f32[B] of 0/1.
    """
    chex.assert_rank([q_tm1, a_tm1], [2, 1])
    gap = jnp.max(q_tm1, -1) - jnp.take_along_axis(q_tm1, a_tm1[:, None], -1)[:, 0]
    return (gap <= tolerance).astype(jnp.float32)
