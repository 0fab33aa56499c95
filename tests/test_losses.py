"""Per-example losses: hand-computed cases and rlax as an oracle."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import rlax
from absl.testing import parameterized

from sgrl import losses


def _rlax_target(r, g, term, trunc, q_tpn, gamma, beta):
    """The same n-step target through rlax: a window of length m ending at the first end."""
    ends = np.maximum(term, trunc)
    m = int(np.argmax(ends)) + 1 if ends.any() else len(r)
    discount = gamma * (1.0 - term[:m])
    v = np.zeros(m, np.float32)
    v[-1] = np.max(q_tpn)  # V(s_{t+m}); rlax multiplies it by Π discounts (0 after termination)
    return rlax.n_step_bootstrapped_returns(r[:m] + beta * g[:m], discount, v, n=m)[0]


def _random_windows(rng, batch, n, num_actions):
    r = rng.normal(size=(batch, n)).astype(np.float32)
    g = rng.uniform(-1, 1, size=(batch, n)).astype(np.float32)
    end_at = rng.integers(0, 2 * n, size=batch)  # ≥ n: no end inside the window
    kind = rng.integers(0, 2, size=batch)
    term = np.zeros((batch, n), np.float32)
    trunc = np.zeros((batch, n), np.float32)
    for b in range(batch):
        if end_at[b] < n:
            (term if kind[b] else trunc)[b, end_at[b]] = 1.0
            # Garbage after the end must be ignored.
            term[b, end_at[b] + 1:] = rng.integers(0, 2, n - end_at[b] - 1)
    q = rng.normal(size=(batch, num_actions)).astype(np.float32)
    return r, g, term, trunc, q


class NStepTargetTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_hand_computed(self):
        fn = self.variant(losses.n_step_target)
        r = jnp.array([1.0, 2.0, 4.0])
        gi = jnp.array([0.5, -1.0, 1.0])
        q = jnp.array([0.0, 10.0])
        zero = jnp.zeros(3)
        gamma, beta = 0.5, 0.5
        no_end = 1.25 + 0.5 * 1.5 + 0.25 * 4.5 + 0.125 * 10.0
        chex.assert_trees_all_close(fn(r, gi, zero, zero, q, gamma, beta), no_end)
        term1 = jnp.array([0.0, 1.0, 1.0])
        chex.assert_trees_all_close(fn(r, gi, term1, zero, q, gamma, beta), 1.25 + 0.75)
        trunc1 = jnp.array([0.0, 1.0, 0.0])
        chex.assert_trees_all_close(fn(r, gi, zero, trunc1, q, gamma, beta),
                                    1.25 + 0.75 + 0.25 * 10.0)

    @chex.variants(with_jit=True, without_jit=True)
    def test_against_rlax_with_episode_ends(self):
        rng = np.random.default_rng(0)
        r, g, term, trunc, q = _random_windows(rng, 64, 5, 3)
        fn = self.variant(jax.vmap(losses.n_step_target, (0, 0, 0, 0, 0, None, None)))
        ours = fn(r, g, term, trunc, q, 0.99, 0.5)
        oracle = np.array([_rlax_target(*x, 0.99, 0.5) for x in zip(r, g, term, trunc, q,
                                                                       strict=True)])
        chex.assert_trees_all_close(ours, oracle, rtol=1e-5, atol=1e-5)

    def test_no_gradient(self):
        q = jnp.array([1.0, 2.0])
        grad = jax.grad(lambda q: losses.n_step_target(
            jnp.ones(2), jnp.ones(2), jnp.zeros(2), jnp.zeros(2), q, 0.9, 0.5))(q)
        chex.assert_trees_all_close(grad, jnp.zeros(2))


class TDLossTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_one_step_equals_rlax_q_learning(self):
        rng = np.random.default_rng(1)
        q_tm1 = rng.normal(size=(16, 3)).astype(np.float32)
        q_t = 3 * rng.normal(size=(16, 3)).astype(np.float32)
        a = rng.integers(0, 3, 16).astype(np.int32)
        r = rng.normal(size=(16, 1)).astype(np.float32)
        term = (rng.random((16, 1)) < 0.3).astype(np.float32)
        target = jax.vmap(losses.n_step_target, (0, 0, 0, 0, 0, None, None))(
            r, np.zeros_like(r), term, np.zeros_like(term), q_t, 0.9, 0.0)
        ours = self.variant(jax.vmap(losses.td_loss))(q_tm1, a, target)
        err = jax.vmap(rlax.q_learning)(q_tm1, a, r[:, 0], 0.9 * (1 - term[:, 0]), q_t)
        chex.assert_trees_all_close(ours, rlax.huber_loss(err, 1.0), rtol=1e-5, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_n_step_against_rlax(self):
        rng = np.random.default_rng(2)
        r, g, term, trunc, q_tpn = _random_windows(rng, 32, 5, 4)
        q_tm1 = rng.normal(size=(32, 4)).astype(np.float32)
        a = rng.integers(0, 4, 32).astype(np.int32)
        target = jax.vmap(losses.n_step_target, (0, 0, 0, 0, 0, None, None))(
            r, g, term, trunc, q_tpn, 0.99, 0.5)
        for delta in (1.0, None):
            ours = self.variant(jax.vmap(losses.td_loss, (0, 0, 0, None)), static_argnums=3)(
                q_tm1, a, target, delta)
            oracle_target = np.array([_rlax_target(*x, 0.99, 0.5) for x in zip(
                r, g, term, trunc, q_tpn, strict=True)])
            err = oracle_target - q_tm1[np.arange(32), a]
            oracle = rlax.huber_loss(err, delta) if delta else rlax.l2_loss(err)
            chex.assert_trees_all_close(ours, oracle, rtol=1e-5, atol=1e-5)

    def test_gradient_only_through_q(self):
        grads = jax.grad(losses.td_loss, argnums=(0, 2))(
            jnp.array([1.0, 2.0]), jnp.int32(1), jnp.float32(0.5))
        chex.assert_trees_all_close(grads, (jnp.array([0.0, 1.0]), jnp.float32(0.0)))


class CosineLossesTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_guidance_reward_hand_computed(self):
        fn = self.variant(losses.guidance_reward)
        chex.assert_trees_all_close(fn(jnp.array([1.0, 0.0]), jnp.array([1.0, 1.0])),
                                    1 / np.sqrt(2), rtol=1e-6)
        chex.assert_trees_all_close(fn(jnp.array([-2.0, 0.0]), jnp.array([1.0, 0.0])), -1.0)

    @parameterized.parameters(
        ([0.0, 0.0], [1.0, 0.0]), ([1.0, 0.0], [0.0, 0.0]), ([0.0, 0.0], [0.0, 0.0]),
        ([1e-9, 0.0], [1.0, 1.0]))
    def test_zero_length_directions_are_zero_not_nan(self, d, g):
        d, g = jnp.array(d), jnp.array(g)
        value, grads = jax.value_and_grad(losses.guidance_reward, argnums=(0, 1))(d, g)
        self.assertEqual(float(value), 0.0)
        chex.assert_tree_all_finite(grads)
        tpg, tpg_grad = jax.value_and_grad(losses.tpg_loss, argnums=1)(d, g, jnp.float32(3.0))
        self.assertEqual(float(tpg), 0.0)
        chex.assert_tree_all_finite(tpg_grad)

    def test_tpg_moves_only_the_subgoal(self):
        d, g, ret = jnp.array([1.0, 2.0, 0.0]), jnp.array([0.0, 1.0, 1.0]), jnp.float32(2.0)
        grad_d, grad_g, grad_r = jax.grad(losses.tpg_loss, argnums=(0, 1, 2))(d, g, ret)
        chex.assert_trees_all_close(grad_d, jnp.zeros(3))
        self.assertEqual(float(grad_r), 0.0)
        expected = -2.0 * jax.grad(lambda g: losses.cosine(d, g))(g)
        chex.assert_trees_all_close(grad_g, expected)
        chex.assert_trees_all_close(losses.tpg_loss(d, g, ret),
                                    -2.0 * 2.0 / (np.sqrt(5) * np.sqrt(2)), rtol=1e-6)


class BCLossTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_cross_entropy(self):
        logits = jnp.array([1.0, 2.0, 3.0])
        expected = -np.log(np.exp(2.0) / np.exp([1.0, 2.0, 3.0]).sum())
        chex.assert_trees_all_close(self.variant(losses.bc_loss)(logits, jnp.int32(1)),
                                    expected, rtol=1e-6)


class LargeMarginLossTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_hand_computed(self):
        q = jnp.array([1.0, 2.0, 3.0])
        loss = self.variant(losses.large_margin_loss)
        # a_E leads by more than the margin: nothing to push; else the margin-augmented gap.
        chex.assert_trees_all_close(loss(q, jnp.int32(2), 0.8), 0.0)
        chex.assert_trees_all_close(loss(q, jnp.int32(0), 0.8), 3.8 - 1.0, rtol=1e-6)
        chex.assert_trees_all_close(loss(q, jnp.int32(2), 1.5), 3.5 - 3.0, rtol=1e-6)

    def test_gradient_lowers_the_leader_and_raises_the_demonstrated(self):
        grad = jax.grad(losses.large_margin_loss)(jnp.array([1.0, 2.0, 3.0]), jnp.int32(0), 0.8)
        chex.assert_trees_all_close(grad, jnp.array([-1.0, 0.0, 1.0]))


class ClassBalancedMeanTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_every_present_class_weighs_the_same(self):
        # Class 0 three times (losses 1, 2, 3), class 2 once (loss 10), class 1 absent.
        loss = jnp.array([1.0, 2.0, 3.0, 10.0])
        label = jnp.array([0, 0, 0, 2], jnp.int32)
        mean = self.variant(losses.class_balanced_mean, static_argnums=2)(loss, label, 3)
        chex.assert_trees_all_close(mean, (2.0 + 10.0) / 2, rtol=1e-6)
        # One class only: the plain mean. A weight of 0 leaves an example out.
        chex.assert_trees_all_close(losses.class_balanced_mean(loss, jnp.zeros(4, jnp.int32),
                                                               3), 4.0, rtol=1e-6)
        chex.assert_trees_all_close(losses.class_balanced_mean(
            loss, label, 3, jnp.array([1.0, 1.0, 0.0, 1.0])), (1.5 + 10.0) / 2, rtol=1e-6)

    def test_gradient_gives_the_rare_class_its_share(self):
        label = jnp.array([0, 0, 0, 2], jnp.int32)
        grad = jax.grad(losses.class_balanced_mean)(jnp.ones(4), label, 3)
        chex.assert_trees_all_close(grad, jnp.array([1 / 6, 1 / 6, 1 / 6, 1 / 2]), rtol=1e-6)


class PotentialShapingTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_the_window_sum_of_shaping_rewards_telescopes(self):
        """Σ_{k<m} γ^k (γ Φ(s_{k+1}) − Φ(s_k)) step by step, with Φ = 0 after a termination,
        equals γ^m Φ(s_{t+m}) − Φ(s_t), the one term the target adds."""
        rng = np.random.default_rng(7)
        _, _, term, trunc, _ = _random_windows(rng, 32, 5, 2)
        pots = rng.uniform(0, 1, size=(32, 6)).astype(np.float32)  # Φ(s_t..s_{t+5})
        fn = self.variant(jax.vmap(losses.potential_shaping, (0, 0, 0, 0, None)))
        oracle = []
        for p, te, tr in zip(pots, term, trunc, strict=True):
            total, gamma = 0.0, 0.9
            for k in range(5):
                ended_here = te[k] or tr[k]
                nxt = 0.0 if te[k] else p[k + 1]
                total += gamma**k * (gamma * nxt - p[k])
                if ended_here:
                    break
            oracle.append(total)
        m = np.array([int(np.argmax(np.maximum(te, tr))) + 1 if np.maximum(te, tr).any()
                      else 5 for te, tr in zip(term, trunc, strict=True)])
        ours = fn(jnp.asarray(pots[:, 0]), jnp.asarray(pots[np.arange(32), m]), term, trunc,
                  0.9)
        chex.assert_trees_all_close(ours, np.array(oracle, np.float32), rtol=1e-5, atol=1e-6)
        assert np.any(term.any(1)) and np.any(trunc.any(1)), "both ends must be exercised"

    def test_discriminator_loss_is_the_mean_of_the_two_halves_log_losses(self):
        e, a = jnp.array([0.0, 2.0]), jnp.array([-1.0, 0.5, 3.0])
        want = 0.5 * (np.mean(-np.log(1 / (1 + np.exp(-np.array([0.0, 2.0])))))
                      + np.mean(-np.log(1 - 1 / (1 + np.exp(-np.array([-1.0, 0.5, 3.0]))))))
        chex.assert_trees_all_close(losses.discriminator_loss(e, a), np.float32(want),
                                    rtol=1e-5)
