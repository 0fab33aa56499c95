"""The learner: gradient routing, seeds, tracing, jit agreement, target sync, a learning check."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgrl import kernels, learner, losses, subgoals
from sgrl.kernels import native
from sgrl.learner import Batch, LearnerConfig

SHAPE = (16, 16, 1)  # small frames keep compiles short; the layers are the paper's
B, N_STEP, A = 8, 3, 3
# On the backend the trainer uses (sgrl.kernels.backend("auto")).
CFG = LearnerConfig(head="factorized", num_actions=A, n_step=N_STEP, target_period=2,
                   backend=kernels.backend())
init = jax.jit(learner.init, static_argnums=(1, 2))


def make_batch(rng, batch=B, n=N_STEP, lead=()) -> Batch:
    def u8():
        return rng.integers(0, 256, (*lead, batch, *SHAPE), dtype=np.uint8)

    def f32(p=None):
        shape = (*lead, batch, n)
        x = rng.random(shape) < p if p else rng.normal(size=shape)
        return x.astype(np.float32)
    return Batch(obs=u8(), action=rng.integers(0, A, (*lead, batch)).astype(np.int32),
                 obs_tp1=u8(), rewards=f32(), guidance=f32(), terminated=f32(0.2),
                 truncated=f32(0.2), obs_tpn=u8())


@functools.cache
def _memory():
    rng = np.random.default_rng(0)
    mem = subgoals.make_memory(rng.integers(0, 256, (41, *SHAPE), dtype=np.uint8),
                               np.stack([np.arange(40), np.arange(1, 41)], 1), pixel_dim=6)
    params = init(jax.random.key(100), CFG, SHAPE).params
    return jax.jit(learner.make_refresh(CFG))(params, mem)


@functools.cache
def _jit_update():
    """One compiled update for every test that uses CFG's shapes; it may trace only once."""
    return jax.jit(chex.assert_max_traces(learner.make_update(CFG), n=1))


@functools.cache
def _seed_states():
    return jax.jit(jax.vmap(init, (0, None, None)), static_argnums=(1, 2))(
        jax.random.split(jax.random.key(2), 3), CFG, SHAPE)


@pytest.fixture()
def memory():
    return _memory()


@pytest.fixture()
def jit_update():
    return _jit_update()


def _leaves_zero(tree) -> bool:
    return all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(tree))


def _term_grads(loss, state, batch, memory, *terms):
    """The gradient of each logged loss term (``loss``'s metrics) in ``state.params``."""
    def grad_of(params, term):
        return jax.grad(lambda p: loss(p, state, batch, memory)[1][term])(params)
    return jax.jit(lambda p: [grad_of(p, t) for t in terms])(state.params)


def _shaping(cfg, state, batch):
    """The shaping term f32[B] the update should add: γ^m Φ(s_{t+m}) − Φ(s_t) under the
    target discriminator."""
    pot = [learner.potential(cfg, state.target_params["disc"], o) for o in
           (batch.obs, batch.obs_tpn)]
    return jax.vmap(losses.potential_shaping, (0, 0, 0, 0, None))(
        *pot, batch.terminated, batch.truncated, cfg.gamma)


def test_gradient_routing(memory):
    state = init(jax.random.key(1), CFG, SHAPE)
    loss = learner.make_loss(CFG)
    batch = make_batch(np.random.default_rng(1))

    td, tpg = _term_grads(loss, state, batch, memory, "td_loss", "tpg_loss")
    assert _leaves_zero(td["extractor"]), "TD loss must not train W^k, W^v"
    assert not _leaves_zero(td["encoder"]) and not _leaves_zero(td["q"])
    assert _leaves_zero(tpg["encoder"]) and _leaves_zero(tpg["q"]), "TPG trains W^k, W^v only"
    assert not _leaves_zero(tpg["extractor"]["w_k"])
    assert not _leaves_zero(tpg["extractor"]["w_v"])


@pytest.mark.parametrize("mode", ["auto", "loop", "batched"])
def test_vmap_over_three_seeds_equals_three_single_seed_updates(memory, jit_update, mode):
    """"auto" is "map" where the native kernels are built (and "loop" elsewhere); "batched"
    is the reference backend's vmap traced through the update."""
    # Fresh containers (the test edits them) and fresh keys: slicing a key consumes it.
    state = jax.tree.map(lambda x: x, _seed_states())
    state = state.replace(key=jax.random.split(jax.random.key(2), 3))
    # Per-seed hyperparameters are traced state: give each seed its own lr and γ.
    state.opt_state.hyperparams["learning_rate"] = jnp.array([1e-3, 3e-4, 1e-4])
    state.hparams["gamma"] = jnp.array([0.99, 0.9, 0.5])
    mem = subgoals.broadcast_seeds(memory, 3)
    mem = mem.replace(mask=mem.mask.at[1, ::2].set(False))
    batch = make_batch(np.random.default_rng(2), lead=(3,))
    cfg = dataclasses.replace(CFG, backend=kernels.backend(
        seed_vmap=None if mode == "auto" else mode))
    vmapped = jax.jit(jax.vmap(learner.make_update(cfg), (0, 0, subgoals.seed_axes(mem))))
    new, metrics = vmapped(state, batch, mem)
    for s in range(3):
        pick = lambda x, s=s: x[s]  # noqa: E731
        one, one_metrics = jit_update(jax.tree.map(pick, state), jax.tree.map(pick, batch),
                                      mem.replace(mask=mem.mask[s], cache=mem.cache[s]))
        chex.assert_trees_all_close(jax.tree.map(pick, metrics), one_metrics,
                                    rtol=1e-4, atol=1e-5)
        chex.assert_trees_all_close(jax.tree.map(pick, new.params), one.params,
                                    rtol=1e-4, atol=1e-6)


def test_different_seed_keys_give_different_params():
    states = _seed_states()
    for leaf in jax.tree.leaves(states.params):
        if float(jnp.abs(leaf).max()) > 0:  # biases start at zero everywhere
            assert not np.allclose(leaf[0], leaf[1]) and not np.allclose(leaf[1], leaf[2])


@pytest.mark.skipif(not native.available(), reason="seed_vmap='map' is for the native kernels")
def test_seed_map_reuses_one_seeds_buffers(memory):
    """seed_vmap="map" runs the seeds as one lax.map body, so its temporary buffers do
    not grow with the seed count (446 kB at S = 2 and 4 when written, one seed 202 kB:
    the rest is the stacked inputs and results); the unrolled "loop" adds one seed's
    worth per seed (467 → 1,147 kB)."""
    # Shapes only (compiles, runs nothing; no key is used twice).
    spec = lambda tree, lead=(): jax.tree.map(  # noqa: E731
        lambda x: jax.ShapeDtypeStruct((*lead, *x.shape), x.dtype), tree)
    state = jax.eval_shape(lambda k: learner.init(k, CFG, SHAPE), jax.random.key(7))
    batch = make_batch(np.random.default_rng(7))

    def temp(fn, *args):
        return jax.jit(fn).lower(*args).compile().memory_analysis().temp_size_in_bytes
    one = temp(learner.make_update(CFG), state, spec(batch), memory)
    seeds = {}
    for mode in ("map", "loop"):
        update = learner.make_update(dataclasses.replace(
            CFG, backend=kernels.backend(seed_vmap=mode)))
        for s in (2, 4):
            mem = subgoals.broadcast_seeds(memory, s)
            seeds[mode, s] = temp(jax.vmap(update, (0, 0, subgoals.seed_axes(mem))),
                                  spec(state, (s,)), spec(batch, (s,)), mem)
    assert seeds["map", 4] <= 1.05 * seeds["map", 2], seeds
    assert seeds["loop", 4] - seeds["loop", 2] > 1.5 * one, (one, seeds)


def test_backend_choices_must_be_known():
    with pytest.raises(ValueError, match="seed_vmap must be one of"):
        kernels.backend(seed_vmap="scan")
    with pytest.raises(ValueError, match="needs a per_seed wrapper"):
        learner.Backend(seed_vmap="loop")
    with pytest.raises(ValueError, match="kernels must be one of"):
        kernels.backend("fast")


def test_seed_vmap_moves_no_more_bytes_per_seed_than_one_seed(memory):
    """Under jax.vmap, the update runs once per seed in one program, so XLA's cost
    analysis counts about the single-seed program's bytes for every seed (here
    1.08×: the per-seed slices and stacks; 1.01× at 80×80). Measured when this test
    was written: ``seed_vmap="batched"`` gives 1.78× here (2.44× at 80×80).

    On XLA's convolutions and pools: the cost analysis cannot see into FFI calls, so
    with the native kernels it would count little but the per-seed slices (1.34×
    measured, of a much smaller total). The seed loop is the same for every
    encoder."""
    cfg = dataclasses.replace(CFG, backend=kernels.backend("seed"))
    update, batch = learner.make_update(cfg), make_batch(np.random.default_rng(7))
    state = init(jax.random.key(7), cfg, SHAPE)

    def bytes_accessed(fn, *args):
        cost = jax.jit(fn).lower(*args).compile().cost_analysis()
        return (cost[0] if isinstance(cost, list) else cost)["bytes accessed"]

    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x, x, x]), tree)  # noqa: E731
    mem = subgoals.broadcast_seeds(memory, 3)
    per_seed = bytes_accessed(jax.vmap(update, (0, 0, subgoals.seed_axes(mem))),
                              stack(state), stack(batch), mem) / 3
    assert per_seed <= 1.2 * bytes_accessed(update, state, batch, memory)


def test_update_traces_once_across_new_data_and_masks(memory, jit_update):
    update = jit_update  # wrapped in chex.assert_max_traces(n=1)
    state = init(jax.random.key(4), CFG, SHAPE)
    rng = np.random.default_rng(4)
    for _ in range(3):
        mem = memory.replace(mask=jnp.asarray(rng.random(40) < 0.5))
        state, _ = update(state, make_batch(rng), mem)
    assert int(state.step) == 3


class UpdateJitTest(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_jit_and_no_jit_agree(self):
        mem, state = _memory(), init(jax.random.key(5), CFG, SHAPE)
        batch = make_batch(np.random.default_rng(5))
        new, metrics = self.variant(learner.make_update(CFG))(state, batch, mem)
        ref, ref_metrics = _jit_update()(state, batch, mem)
        chex.assert_trees_all_close(metrics, ref_metrics, rtol=1e-4, atol=1e-5)
        chex.assert_trees_all_close(new.params, ref.params, rtol=1e-4, atol=1e-6)
        self.assertEqual(set(metrics), set(learner.METRICS))


def test_target_network_synced_by_period(memory, jit_update):
    state = init(jax.random.key(6), CFG, SHAPE)  # target_period = 2
    rng = np.random.default_rng(6)
    s1, _ = jit_update(state, make_batch(rng), memory)
    chex.assert_trees_all_close(s1.target_params, state.params)
    assert not np.allclose(s1.params["encoder"]["params"]["dense"]["kernel"],
                           state.params["encoder"]["params"]["dense"]["kernel"])
    s2, _ = jit_update(s1, make_batch(rng), memory)
    chex.assert_trees_all_close(s2.target_params, s2.params)


@pytest.mark.parametrize("head", ["q", "policy"])
def test_baselines_update(head):
    cfg = LearnerConfig(head=head, num_actions=A, n_step=N_STEP)
    state = init(jax.random.key(7), cfg, SHAPE)
    new, metrics = jax.jit(learner.make_update(cfg))(state, make_batch(np.random.default_rng(7)))
    assert set(metrics) == set(learner.METRICS)
    chex.assert_tree_all_finite((new.params, metrics))
    assert "extractor" not in new.params
    assert float(metrics["td_loss" if head == "q" else "bc_loss"]) > 0


def test_act_and_guidance_reward(memory):
    state = init(jax.random.key(8), CFG, SHAPE)
    act = jax.jit(learner.make_act(CFG))
    obs = make_batch(np.random.default_rng(8)).obs
    greedy, aux = act(state.params, memory, obs[0], jax.random.key(9), 0.0)
    assert int(greedy) == int(jnp.argmax(aux["q"]))
    chex.assert_shape([aux["phi"], aux["g"], aux["q"]], [(64,), (8,), (A,)])
    keys = jax.random.split(jax.random.key(10), 40)
    random = {int(act(state.params, memory, obs[0], k, 1.0)[0]) for k in keys}
    assert random == set(range(A))
    _, aux_t = act(state.params, memory, obs[1], jax.random.key(11), 0.0)
    r = learner.guidance_reward(state.params, aux["phi"], aux_t["phi"], aux["g"])
    assert -1.0 <= float(r) <= 1.0
    dqn = LearnerConfig(head="q", num_actions=A)
    dqn_params = init(jax.random.key(12), dqn, SHAPE).params
    _, dqn_aux = jax.jit(learner.make_act(dqn))(dqn_params, None, obs[0], jax.random.key(13), 0.)
    chex.assert_trees_all_close(dqn_aux["g"], jnp.zeros(8))
    assert float(learner.guidance_reward(dqn_params, aux["phi"], aux_t["phi"], aux["g"])) == 0.


def _two_action_problem(rng, batch):
    """Frames bright on the left or the right; action 0 pays on the left, 1 on the right."""
    side = rng.integers(0, 2, batch)
    obs = rng.integers(0, 40, (batch, *SHAPE), dtype=np.uint8)
    left = np.arange(SHAPE[1]) < SHAPE[1] // 2  # [W]
    bright = (side[:, None] == 0) == left[None, :]  # [B, W]
    obs[bright[:, None, :, None].repeat(SHAPE[0], 1)] = 220
    action = rng.integers(0, 2, batch).astype(np.int32)
    reward = np.zeros((batch, N_STEP), np.float32)
    reward[:, 0] = (action == side).astype(np.float32)
    term = np.zeros((batch, N_STEP), np.float32)
    term[:, 0] = 1.0  # one-step episodes: the target is the reward
    zeros = np.zeros_like(reward)
    return Batch(obs, action, obs, reward, zeros, term, zeros, obs)


def test_learning_check_ours_td_loss_falls_tenfold(jit_update):
    rng = np.random.default_rng(9)
    state = init(jax.random.key(14), CFG, SHAPE)
    expert = _two_action_problem(rng, 41)
    mem = subgoals.make_memory(expert.obs, np.stack([np.arange(40), np.arange(1, 41)], 1))
    mem = jax.jit(learner.make_refresh(CFG))(state.params, mem)
    history = []
    for _ in range(300):
        state, metrics = jit_update(state, _two_action_problem(rng, B), mem)
        history.append(metrics["td_loss"])
    history = np.asarray(jax.device_get(history))
    assert np.isfinite(history).all()
    first, last = history[:20].mean(), history[-30:].mean()
    assert last * 10 <= first, f"TD loss {first:.4f} → {last:.4f}: less than 10× lower"


@pytest.mark.parametrize("over", [
    dict(similarity="l2"), dict(subgoal="constant", beta=0.0), dict(tpg_return="task"),
    dict(tpg_baseline=True), dict(tpg_weight=0.0), dict(huber_delta=None),
    dict(guidance_scale="reward"), dict(similarity="pixels"),
    dict(similarity="pixels", guidance_space="pixels"), dict(guidance_space="constant")])
def test_method_choices_update_and_diagnose(memory, over):
    """Each study arm's learner runs an update and its diagnostics, finite, in their ranges."""
    cfg = dataclasses.replace(CFG, **over)
    state = init(jax.random.key(3), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(3))
    new, metrics = jax.jit(learner.make_update(cfg))(state, batch, memory)
    diag = jax.jit(learner.make_diagnostics(cfg))(new, batch, memory)
    assert set(diag) == set(learner.DIAGNOSTICS)
    assert all(np.isfinite(float(v)) for v in [*metrics.values(), *diag.values()])
    assert 0.0 <= float(diag["guidance_share"]) <= 1.0
    assert 0.0 <= float(diag["alpha_entropy"]) <= np.log(cfg.top_k) + 1e-5
    assert 0.0 < float(diag["pairs_unique_frac"]) <= 1.0
    if cfg.subgoal == "constant":  # g does not depend on the state, and TPG does nothing
        assert float(diag["g_spread"]) < 1e-6 and float(metrics["tpg_loss"]) == 0.0
        assert _leaves_zero(jax.tree.map(lambda a, b: a - b, new.params["extractor"],
                                         state.params["extractor"]))
    else:
        assert float(diag["g_spread"]) > 0.0


def test_l2_similarity_chooses_the_closest_keys():
    """similarity="l2" picks the keys nearest the query, exactly; "dot" the largest ⟨q, k⟩."""
    rng = np.random.default_rng(0)
    keys = jnp.asarray(rng.normal(size=(50, 4)) * rng.uniform(0.1, 5.0, (50, 1)), jnp.float32)
    q = jnp.asarray(rng.normal(size=4), jnp.float32)
    mask = jnp.ones(50, bool)
    near = subgoals.top_k_pairs(*subgoals.search_keys(keys, q, "l2"), mask, 5)
    dot = subgoals.top_k_pairs(*subgoals.search_keys(keys, q, "dot"), mask, 5)
    dist = np.linalg.norm(np.asarray(keys) - np.asarray(q), axis=1)
    np.testing.assert_array_equal(np.sort(np.asarray(near)), np.sort(np.argsort(dist)[:5]))
    scores = np.asarray(keys) @ np.asarray(q)
    np.testing.assert_array_equal(np.asarray(dot), np.argsort(-scores)[:5])
    assert set(np.asarray(near).tolist()) != set(np.asarray(dot).tolist())


def test_reward_scaled_guidance_weighs_r_i_in_the_task_rewards_units():
    batch = make_batch(np.random.default_rng(4))
    batch = batch._replace(rewards=np.full_like(batch.rewards, -4.0))
    hp = {"beta": jnp.float32(0.5)}
    fixed = dataclasses.replace(CFG, guidance_scale="fixed")
    scaled = dataclasses.replace(CFG, guidance_scale="reward")
    assert float(learner.guidance_weight(fixed, hp, batch)) == pytest.approx(0.5)
    assert float(learner.guidance_weight(scaled, hp, batch)) == pytest.approx(2.0)


def test_pixel_guidance_compares_steps_with_the_nearest_expert_steps(memory):
    """guidance_space="pixels": act's guide_g is the normalized mean ŝ_i − ŝ'_i of the k
    pairs nearest the frame (in the principal components), and r^i its cosine with the
    agent's own step there; parameters play no part."""
    cfg = dataclasses.replace(CFG, guidance_space="pixels")
    frames = np.asarray(memory.frames)
    basis, mean = np.asarray(memory.pixel_basis), np.asarray(memory.pixel_mean)
    proj = lambda f: (f.reshape(-1) / np.float32(255.0) - mean) @ basis  # noqa: E731
    act = jax.jit(learner.make_act(cfg))
    aux = {}
    for seed in (6, 7):  # two parameter draws: the same sub-goal and reward
        params = init(jax.random.key(seed), cfg, SHAPE).params
        _, a0 = act(params, memory, jnp.asarray(frames[3]), jax.random.key(0), 0.0)
        _, a1 = act(params, memory, jnp.asarray(frames[4]), jax.random.key(0), 0.0)
        aux[seed] = a0, a1, float(learner.guidance_reward(
            params, a0["guide_x"], a1["guide_x"], a0["guide_g"], space="pixels"))
    a0, a1, r = aux[6]
    keys = np.asarray(memory.pixel_keys)
    near = np.argsort(np.linalg.norm(keys - proj(frames[3]), axis=1))[:cfg.top_k]
    step = np.mean([proj(frames[i]) - proj(frames[i + 1]) for i in near], 0)
    np.testing.assert_allclose(a0["guide_x"], proj(frames[3]), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a0["guide_g"], step / np.linalg.norm(step), rtol=1e-4, atol=1e-5)
    d = proj(frames[3]) - proj(frames[4])  # frames 3 → 4 is expert pair 3: near its own step
    assert r == pytest.approx(d @ step / np.linalg.norm(d) / np.linalg.norm(step), abs=1e-4)
    assert r == pytest.approx(aux[7][2], abs=1e-6)
    assert float(learner.guidance_reward(params, a0["guide_x"], a1["guide_x"], a0["guide_g"],
                                         space="constant")) == 1.0
    guide_state = jax.jit(learner.make_guide_state(cfg))
    np.testing.assert_allclose(guide_state(init(jax.random.key(6), cfg, SHAPE).params, memory,
                                           jnp.asarray(frames[4])), a1["guide_x"], atol=1e-5)
    with pytest.raises(ValueError, match="pixel_dim"):
        subgoals.pixel_subgoal(subgoals.make_memory(frames, [[0, 1]] * 5), jnp.asarray(frames[0]))


def test_pixel_similarity_chooses_the_expert_states_nearest_the_frame(memory):
    """similarity="pixels": the k pairs whose ŝ_i is closest to the state's own frame in
    the expert frames' principal components; a frame of the memory picks its own pair."""
    frames = np.asarray(memory.frames)
    for i in (0, 7, 23):
        obs = frames[i]  # ŝ_i of pair i
        g, aux = subgoals.extract(init(jax.random.key(5), CFG, SHAPE).params["extractor"],
                                  jnp.ones((CFG.hidden,)), memory, 5, similarity="pixels",
                                  obs=jnp.asarray(obs))
        q = subgoals.pixel_query(memory, jnp.asarray(obs))
        dist = np.linalg.norm(np.asarray(memory.pixel_keys) - np.asarray(q), axis=1)
        assert int(aux["idx"][0]) == i
        np.testing.assert_array_equal(np.sort(np.asarray(aux["idx"])),
                                      np.sort(np.argsort(dist)[:5]))
    with pytest.raises(ValueError, match="pixel_dim"):
        subgoals.extract(init(jax.random.key(5), CFG, SHAPE).params["extractor"],
                         jnp.ones((CFG.hidden,)), subgoals.make_memory(frames, [[0, 1]] * 5),
                         5, similarity="pixels", obs=jnp.asarray(frames[0]))


IDM = LearnerConfig(head="q", num_actions=A, n_step=N_STEP, target_period=2,
                    imitation="idm", backend=kernels.backend())


@pytest.mark.parametrize("margin_encoder", [True, False])
def test_imitation_gradient_routing_and_metrics(memory, margin_encoder):
    """idm: the inverse-dynamics loss trains its own network, the margin loss Q and (unless
    margin_encoder is False) φ; the labels are constants (the margin loss never reaches
    the inverse-dynamics model)."""
    cfg = dataclasses.replace(IDM, margin_encoder=margin_encoder)
    state = init(jax.random.key(21), cfg, SHAPE)
    assert set(state.params) == {"encoder", "q", "idm"}
    loss = learner.make_loss(cfg)
    batch = make_batch(np.random.default_rng(21))

    idm, margin, td = _term_grads(loss, state, batch, memory,
                                  "idm_loss", "margin_loss", "td_loss")
    assert _leaves_zero(idm["q"]) and _leaves_zero(idm["encoder"])
    assert not _leaves_zero(idm["idm"])
    assert _leaves_zero(margin["idm"]), "the labels must carry no gradient"
    assert not _leaves_zero(margin["q"])
    assert _leaves_zero(margin["encoder"]) != margin_encoder
    assert _leaves_zero(td["idm"]) and not _leaves_zero(td["encoder"])
    new, metrics = jax.jit(learner.make_update(cfg))(state, batch, memory)
    assert set(metrics) == set(learner.METRICS)
    chex.assert_tree_all_finite((new.params, metrics))
    assert float(metrics["idm_loss"]) > 0 and 0.0 <= float(metrics["idm_acc"]) <= 1.0
    # The dqn learner without imitation has no such head.
    assert "idm" not in init(jax.random.key(21), dataclasses.replace(IDM, imitation="none"),
                             SHAPE).params


def test_imitation_scale_is_the_size_of_the_td_losss_pull_on_q():
    """"td": c = mean |clip(δ, ±huber_delta)|; "fixed": 1."""
    err = jnp.array([0.1, -0.3, 5.0, -2.0])
    td = dataclasses.replace(IDM, imitation_scale="td")
    scale = functools.partial(learner.imitation_scale, td)
    assert float(scale(err)) == pytest.approx((0.1 + 0.3 + 1.0 + 1.0) / 4)
    assert float(learner.imitation_scale(
        dataclasses.replace(IDM, imitation_scale="td", huber_delta=None), err)) == \
        pytest.approx((0.1 + 0.3 + 5.0 + 2.0) / 4)
    assert float(learner.imitation_scale(IDM, err)) == 1.0
    with pytest.raises(ValueError, match="imitation_scale"):
        learner.imitation_scale(dataclasses.replace(IDM, imitation_scale="reward"), err)


@pytest.mark.parametrize("imitation_scale", ["fixed", "td"])
def test_imitation_scale_weighs_and_sizes_the_margin_loss(memory, imitation_scale):
    """loss = TD + inverse model + λ c J(Q; c m), c as ``imitation_scale`` says; with a
    margin of c m, J stays ≤ its value at the margin m (c ≤ huber_delta = 1 here)."""
    cfg = dataclasses.replace(IDM, imitation_scale=imitation_scale, imitation_weight=0.7)
    state = init(jax.random.key(22), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(22))
    _, m = jax.jit(learner.make_loss(cfg))(state.params, state, batch, memory)
    c = float(m["imitation_scale"])
    assert c == 1.0 if imitation_scale == "fixed" else 0.0 < c < 1.0
    assert float(m["loss"]) == pytest.approx(
        float(m["td_loss"] + m["idm_loss"]) + 0.7 * c * float(m["margin_loss"]), rel=1e-5)
    _, fixed = jax.jit(learner.make_loss(IDM))(state.params, state, batch, memory)
    assert float(m["margin_loss"]) <= float(fixed["margin_loss"]) + 1e-6


def test_imitation_decay_takes_the_margin_loss_out_linearly(memory):
    """λ (1 − u / D) at update u: the whole margin loss at u = 0, half at D / 2, none from
    D on; the inverse model's loss stays whole."""
    cfg = dataclasses.replace(IDM, imitation_weight=0.7, imitation_decay=100)
    state = init(jax.random.key(23), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(23))
    loss = jax.jit(learner.make_loss(cfg))
    for step, factor in ((0, 1.0), (50, 0.5), (100, 0.0), (400, 0.0)):
        _, m = loss(state.params, state.replace(step=jnp.int32(step)), batch, memory)
        assert m["margin_loss"] > 0 and m["idm_loss"] > 0
        assert float(m["loss"]) == pytest.approx(
            float(m["td_loss"] + m["idm_loss"]) + 0.7 * factor * float(m["margin_loss"]),
            rel=1e-5)


def test_imitation_pairs_sets_how_many_expert_pairs_the_margin_loss_reads(memory):
    """With one pair per update (imitation_pairs = 1/B), the margin loss is DQfD's loss of
    the one pair drawn with fold_in(key, step), labelled by the inverse model."""
    cfg = dataclasses.replace(IDM, imitation_pairs=1 / B)
    state = init(jax.random.key(28), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(28))
    _, m = jax.jit(learner.make_loss(cfg))(state.params, state, batch, memory)
    pair = learner.draw_expert_pairs(jax.random.fold_in(state.key, state.step), memory, 1)[0]
    s_e, s_e1 = memory.frames[pair[0]][None], memory.frames[pair[1]][None]
    label = jnp.argmax(learner._idm(cfg).apply(state.params["idm"], s_e, s_e1), -1)[0]
    q_e = learner._head(cfg).apply(state.params["q"], learner.encoder(cfg).apply(
        state.params["encoder"], s_e))[0]
    expected = losses.large_margin_loss(q_e, label.astype(jnp.int32), cfg.margin)
    assert float(m["margin_loss"]) == pytest.approx(float(expected), rel=1e-5, abs=1e-6)
    _, half = jax.jit(learner.make_loss(dataclasses.replace(IDM, imitation_pairs=0.5)))(
        state.params, state, batch, memory)
    _, default = jax.jit(learner.make_loss(IDM))(state.params, state, batch, memory)
    assert float(half["margin_loss"]) == float(default["margin_loss"])  # B // 2 pairs


def test_value_consistent_keeps_labels_within_the_tolerance_of_the_best_action():
    q = jnp.array([[1.0, 3.0, 2.0], [0.0, 0.0, 5.0]])
    np.testing.assert_array_equal(losses.value_consistent(q, jnp.array([2, 2]), 0.5), [0, 1])
    np.testing.assert_array_equal(losses.value_consistent(q, jnp.array([2, 0]), 1.0), [1, 0])
    np.testing.assert_array_equal(losses.value_consistent(q, jnp.array([1, 2]), 0.0), [1, 1])


def test_value_filter_leaves_out_the_labels_the_agents_values_reject(memory):
    """A tolerance no gap exceeds keeps every state (the unfiltered margin loss); a zero
    tolerance keeps only the states whose label is already Q's greedy action."""
    state = init(jax.random.key(29), IDM, SHAPE)
    batch = make_batch(np.random.default_rng(29))
    _, m0 = jax.jit(learner.make_loss(IDM))(state.params, state, batch, memory)
    wide = dataclasses.replace(IDM, value_filter=1e9)
    _, m_wide = jax.jit(learner.make_loss(wide))(state.params, state, batch, memory)
    assert float(m_wide["imitation_kept"]) == 1.0
    assert float(m_wide["margin_loss"]) == pytest.approx(float(m0["margin_loss"]), rel=1e-6)
    narrow = dataclasses.replace(IDM, value_filter=1e-12)
    _, m_narrow = jax.jit(learner.make_loss(narrow))(state.params, state, batch, memory)
    assert 0.0 <= float(m_narrow["imitation_kept"]) < 1.0
    assert float(m_narrow["margin_loss"]) < float(m0["margin_loss"])


def test_label_trust_is_balanced_accuracy_with_chance_removed():
    assert float(losses.label_trust(jnp.float32(1.0), 4)) == 1.0
    assert float(losses.label_trust(jnp.float32(0.25), 4)) == 0.0  # chance: 1/C
    assert float(losses.label_trust(jnp.float32(0.1), 4)) == 0.0  # worse than chance
    assert float(losses.label_trust(jnp.float32(0.625), 4)) == pytest.approx(0.5)


def test_kappa_trust_weighs_the_margin_loss_by_the_inverse_models_batch_accuracy(memory):
    """loss = TD + inverse model + λ κ c J, κ = label_trust of the inverse model's
    class-balanced hits on the batch's own (valid) transitions; the margin loss itself, and
    every other metric, is the untrusted one's."""
    cfg = dataclasses.replace(IDM, imitation_trust="kappa", imitation_weight=0.7)
    state = init(jax.random.key(25), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(25))
    _, m = jax.jit(learner.make_loss(cfg))(state.params, state, batch, memory)
    _, m0 = jax.jit(learner.make_loss(dataclasses.replace(IDM, imitation_weight=0.7)))(
        state.params, state, batch, memory)
    # κ from the inverse model's own predictions on the batch.
    x, x_last = learner.idm_inputs(batch.obs, batch.obs_tp1)
    pred = np.argmax(np.asarray(learner._idm(IDM).apply(state.params["idm"], x, x_last)), -1)
    action = np.asarray(batch.action)
    recall = [np.mean(pred[action == a] == a) for a in np.unique(action)]
    kappa = max(0.0, (np.mean(recall) - 1 / A) / (1 - 1 / A))
    assert float(m["idm_kappa"]) == pytest.approx(kappa, abs=1e-6)
    assert float(m["margin_loss"]) == pytest.approx(float(m0["margin_loss"]), rel=1e-6)
    assert float(m["loss"]) == pytest.approx(float(
        m["td_loss"] + m["idm_loss"] + 0.7 * kappa * m["imitation_scale"] * m["margin_loss"]),
        rel=1e-5, abs=1e-6)
    # A perfect inverse model (κ = 1) imitates in full; the trust has no gradient.
    grads = jax.grad(lambda p: learner.make_loss(cfg)(p, state, batch, memory)[1]["idm_kappa"])(
        state.params)
    assert all(_leaves_zero(g) for g in grads.values())
    with pytest.raises(ValueError, match="imitation_trust"):
        learner.make_loss(dataclasses.replace(IDM, imitation_trust="always"))


def test_label_confidence_leaves_out_the_expert_states_the_inverse_model_is_unsure_of(memory):
    """With a threshold no label reaches, no expert state is imitated (J = 0); with 0 < τ
    below every label's probability (≥ 1/A), every state is, and J is the unfiltered one."""
    state = init(jax.random.key(26), IDM, SHAPE)
    batch = make_batch(np.random.default_rng(26))
    _, m0 = jax.jit(learner.make_loss(IDM))(state.params, state, batch, memory)
    low = dataclasses.replace(IDM, label_confidence=1 / A - 1e-3)
    _, m_low = jax.jit(learner.make_loss(low))(state.params, state, batch, memory)
    assert float(m_low["imitation_kept"]) == 1.0
    assert float(m_low["margin_loss"]) == pytest.approx(float(m0["margin_loss"]), rel=1e-6)
    high = dataclasses.replace(IDM, label_confidence=0.999)
    _, m_high = jax.jit(learner.make_loss(high))(state.params, state, batch, memory)
    assert float(m_high["imitation_kept"]) == 0.0 and float(m_high["margin_loss"]) == 0.0
    assert float(m0["margin_loss"]) > 0
    assert float(m_high["loss"]) == pytest.approx(float(m_high["td_loss"] + m_high["idm_loss"]),
                                                  rel=1e-6)


def test_imitation_kept_leaves_out_the_states_where_another_action_is_likely():
    probs = jnp.array([[0.9, 0.05, 0.05, 0.0],  # the label (0) settled
                       [0.5, 0.5, 0.0, 0.0],  # a coin between the label and action 1
                       [0.25, 0.25, 0.25, 0.25],  # uniform: nothing speaks against it
                       [0.1, 0.2, 0.7, 0.0]])  # another action likely, label or not
    kept = learner.imitation_kept(probs, jnp.array([0, 0, 3, 2]), 1 / 3)
    np.testing.assert_array_equal(np.asarray(kept), [1.0, 0.0, 1.0, 1.0])
    assert float(learner.imitation_kept(probs[3:], jnp.array([1]), 1 / 3)[0]) == 0.0


def test_imitation_gate_trains_its_head_alone_and_masks_the_margin_loss(memory):
    """The gate's cloning head μ starts uniform (every state kept: the loss is the ungated
    one), trains on the labels alone (not φ, not Q, not the inverse model), and a state it
    leaves out adds nothing to the margin loss."""
    cfg = dataclasses.replace(IDM, imitation_gate=0.5)  # (A = 3 here: 1/A = 1/3)
    state = init(jax.random.key(24), cfg, SHAPE)
    assert set(state.params) == {"encoder", "q", "idm", "gate"}
    ungated = init(jax.random.key(24), IDM, SHAPE)
    chex.assert_trees_all_equal(ungated.params, {k: v for k, v in state.params.items()
                                                 if k != "gate"})
    batch = make_batch(np.random.default_rng(24))
    loss = jax.jit(learner.make_loss(cfg))
    _, m = loss(state.params, state, batch, memory)
    _, m0 = jax.jit(learner.make_loss(IDM))(ungated.params, ungated, batch, memory)
    assert float(m["imitation_kept"]) == 1.0 and float(m0["imitation_kept"]) == 0.0
    assert float(m["margin_loss"]) == pytest.approx(float(m0["margin_loss"]), rel=1e-6)
    assert float(m["bc_loss"]) == pytest.approx(np.log(A), rel=1e-6)  # uniform μ
    assert float(m["loss"]) == pytest.approx(float(m0["loss"] + m["bc_loss"]), rel=1e-5)
    grads = jax.grad(lambda p: loss(p, state, batch, memory)[1]["bc_loss"])(state.params)
    assert not _leaves_zero(grads["gate"])
    assert all(_leaves_zero(grads[k]) for k in ("encoder", "q", "idm"))
    # μ a coin between actions 0 and 1 everywhere: whatever the label, another action
    # has ½ ≥ the gate, so every state is left out and the margin loss is 0.
    coin = jax.tree.map(jnp.copy, state.params)
    coin["gate"]["params"]["Dense_0"]["bias"] = jnp.array([50.0, 50.0] + [-50.0] * (A - 2))
    _, m2 = loss(coin, state, batch, memory)
    assert float(m2["imitation_kept"]) == 0.0 and float(m2["margin_loss"]) == 0.0
    assert float(m0["margin_loss"]) > 0
    with pytest.raises(ValueError, match="imitation_gate must exceed 1/num_actions"):
        learner.make_loss(dataclasses.replace(IDM, imitation_gate=1 / 3))
    new, metrics = jax.jit(learner.make_update(cfg))(state, batch, memory)
    assert set(metrics) == set(learner.METRICS)
    chex.assert_tree_all_finite((new.params, metrics))


def test_dead_fraction_counts_the_units_no_state_activates():
    phi = jnp.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0], [0.0, 3.0, 0.0, 0.0]])
    assert float(learner.dead_fraction(phi)) == 0.5


def test_expert_pairs_are_drawn_from_the_allowed_pairs_by_key(memory):
    mem = memory.replace(mask=jnp.zeros_like(memory.mask).at[jnp.array([3, 7])].set(True))
    draw = jax.jit(learner.draw_expert_pairs, static_argnums=2)
    pairs = np.asarray(draw(jax.random.key(5), mem, 200))  # (a key is used once: fresh ones)
    assert {tuple(p) for p in pairs} == {tuple(np.asarray(mem.pairs[i])) for i in (3, 7)}
    np.testing.assert_array_equal(pairs, draw(jax.random.key(5), mem, 200))
    assert not np.array_equal(pairs, draw(jax.random.fold_in(jax.random.key(5), 1), mem, 200))


def test_imitation_must_be_known_and_needs_the_q_head():
    with pytest.raises(ValueError, match="imitation"):
        learner.make_loss(dataclasses.replace(IDM, imitation="bc"))
    with pytest.raises(ValueError, match="needs the head 'q'"):
        learner.make_loss(dataclasses.replace(CFG, imitation="idm"))
    with pytest.raises(ValueError, match="head must be one of"):
        learner.make_loss(dataclasses.replace(CFG, head="ours"))


def test_the_loss_is_the_sum_of_the_agents_terms_in_order(memory):
    """make_loss sums exactly ``agents.loss_terms``' terms: each term's part, added in
    order, is the loss."""
    from sgrl import agents

    cfg = dataclasses.replace(IDM, imitation_weight=0.7)
    state = init(jax.random.key(27), cfg, SHAPE)
    batch = make_batch(np.random.default_rng(27))
    assert agents.loss_terms(cfg.head, cfg) == ("td", "idm", "margin")
    f = learner._q_forward(state.params, state, batch, memory, cfg)
    parts = [learner.TERMS[t](state.params, state, batch, memory, cfg, f)[0]
             for t in agents.loss_terms(cfg.head, cfg)]
    loss, m = learner.make_loss(cfg)(state.params, state, batch, memory)
    assert float(loss) == pytest.approx(float(parts[0] + parts[1] + parts[2]), rel=1e-6)
    assert float(m["td_loss"]) == pytest.approx(float(parts[0]), rel=1e-6)
    assert agents.loss_terms("factorized", CFG) == ("td", "tpg")
    assert agents.loss_terms("policy", CFG) == ("bc",)


def _shift_problem(rng, n, actions=None):
    """A bright column at x ∈ [2, W−3]; action 0 moves it 2 left, 1 moves it 2 right, 2 keeps
    it. Returns frames before and after, and the actions (random unless given)."""
    W = SHAPE[1]
    x = rng.integers(2, W - 2, n)
    a = rng.integers(0, A, n) if actions is None else actions(x)
    x1 = np.clip(x + np.where(a == 0, -2, np.where(a == 1, 2, 0)), 0, W - 1)

    def frames(col):
        f = np.full((n, *SHAPE), 20, np.uint8)
        f[np.arange(n), :, col, 0] = 230
        return f
    return frames(x), frames(x1), a.astype(np.int32)


def test_learning_check_idm_labels_the_experts_states_and_q_imitates_them():
    """No reward at all: Q's greedy action on the expert's states comes to match the
    expert's (never read) actions through the inverse-dynamics labels alone."""
    rng = np.random.default_rng(22)
    toward_centre = lambda x: np.where(x < SHAPE[1] // 2, 1, 0)  # noqa: E731
    s, s1, a_expert = _shift_problem(rng, 40, toward_centre)
    mem = subgoals.make_memory(np.concatenate([s, s1]),
                               np.stack([np.arange(40), np.arange(40, 80)], 1))
    state = init(jax.random.key(22), IDM, SHAPE)
    update = jax.jit(learner.make_update(IDM))
    zeros = np.zeros((B, N_STEP), np.float32)
    for _ in range(400):
        obs, obs1, a = _shift_problem(rng, B)
        state, metrics = update(state, Batch(obs, a, obs1, zeros, zeros, zeros + 1.0, zeros,
                                             obs1), mem)
    assert float(metrics["idm_acc"]) >= 0.75
    enc, head = learner.encoder(IDM), learner._head(IDM)
    q = head.apply(state.params["q"], enc.apply(state.params["encoder"], s))
    agree = float(np.mean(np.asarray(jnp.argmax(q, -1)) == a_expert))
    assert agree >= 0.9, f"greedy Q matches the expert's actions on {agree:.0%} of its states"


def _late_shift_problem(rng, n, expert=False):
    """As `_shift_problem`, but an action shows one step late: s_t → s_{t+1} moves the
    column by the previous (random) action, s_{t+1} → s_{t+2} by a_t. The expert's a_t
    moves the column toward the centre from where it was at s_t."""
    W = SHAPE[1]
    x0 = rng.integers(4, W - 4, n)
    prev = rng.integers(0, A, n)
    a = np.where(x0 < W // 2, 1, 0) if expert else rng.integers(0, A, n)

    def move(x, act):
        return x + np.where(act == 0, -2, np.where(act == 1, 2, 0))

    def frames(col):
        f = np.full((n, *SHAPE), 20, np.uint8)
        f[np.arange(n), :, col, 0] = 230
        return f
    x1 = move(x0, prev)
    return frames(x0), frames(x1), frames(move(x1, a)), a.astype(np.int32)


@pytest.mark.parametrize("frames, balance, readable", [(3, True, True), (2, False, False)])
def test_learning_check_three_frames_read_an_action_that_shows_late(frames, balance, readable):
    """idm_frames = 3 labels an action whose effect shows one step late, and Q imitates
    the expert through those labels (with the class-balanced inverse model, the method's);
    a two-frame model (unbalanced) sees only the previous action."""
    cfg = dataclasses.replace(IDM, idm_frames=frames, idm_balance=balance)
    rng = np.random.default_rng(23)
    s0, s1, s2, a_expert = _late_shift_problem(rng, 40, expert=True)
    # 40 expert episodes of 3 frames: pairs (s0, s1), which has a successor, and (s1, s2).
    mem = subgoals.make_memory(np.stack([s0, s1, s2], 1).reshape(-1, *SHAPE),
                               np.concatenate([np.stack([3 * np.arange(40) + k,
                                                         3 * np.arange(40) + k + 1], 1)
                                               for k in (0, 1)]))
    state = init(jax.random.key(23), cfg, SHAPE)
    update = jax.jit(learner.make_update(cfg))
    zeros = np.zeros((B, N_STEP), np.float32)
    ends = zeros.copy()
    ends[:, 1] = 1.0  # the episode ends after step t+1: s_{t+2} exists, targets are 0
    for _ in range(400):
        obs, obs1, obs2, a = _late_shift_problem(rng, B)
        state, metrics = update(state, Batch(obs, a, obs1, zeros, zeros, ends, zeros, obs2,
                                             obs_tp2=obs2), mem)
    enc, head = learner.encoder(cfg), learner._head(cfg)
    q = head.apply(state.params["q"], enc.apply(state.params["encoder"], s0))
    agree = float(np.mean(np.asarray(jnp.argmax(q, -1)) == a_expert))
    if readable:
        assert float(metrics["idm_acc"]) >= 0.75
        assert agree >= 0.9, f"greedy Q matches the expert on {agree:.0%} of its states"
    else:
        assert float(metrics["idm_acc"]) < 0.6, "two frames cannot see a_t"


DISC = LearnerConfig(head="q", num_actions=A, n_step=N_STEP, target_period=2,
                     shaping="disc", backend=kernels.backend())


def test_shaping_gradient_routing_and_target(memory):
    """disc: the discriminator's loss trains the discriminator only; TD trains φ and Q, not
    the discriminator; the target is dqn's plus shaping_weight · (γ^m Φ(s_{t+m}) − Φ(s_t))
    with Φ the target discriminator's D; dqn's own parameters start as plain dqn's."""
    state = init(jax.random.key(23), DISC, SHAPE)
    assert set(state.params) == {"encoder", "q", "disc"}
    plain_cfg = dataclasses.replace(DISC, shaping="none")
    plain = init(jax.random.key(23), plain_cfg, SHAPE)
    chex.assert_trees_all_equal({k: state.params[k] for k in ("encoder", "q")}, plain.params)
    loss = learner.make_loss(DISC)
    batch = make_batch(np.random.default_rng(23))

    disc, td = _term_grads(loss, state, batch, memory, "disc_loss", "td_loss")
    assert _leaves_zero(disc["encoder"]) and _leaves_zero(disc["q"])
    assert not _leaves_zero(disc["disc"])
    assert _leaves_zero(td["disc"]) and not _leaves_zero(td["encoder"])
    _, m = jax.jit(loss)(state.params, state, batch, memory)
    _, m_plain = jax.jit(learner.make_loss(plain_cfg))(plain.params, plain, batch, None)
    shaping = _shaping(DISC, state, batch)
    np.testing.assert_allclose(float(m["target_mean"]), float(m_plain["target_mean"])
                               + DISC.shaping_weight * float(jnp.mean(shaping)), rtol=1e-5)
    assert float(m_plain["disc_loss"]) == 0.0
    assert float(m["disc_loss"]) > 0 and 0 < float(m["disc_expert"]) < 1
    new, metrics = jax.jit(learner.make_update(DISC))(state, batch, memory)
    assert set(metrics) == set(learner.METRICS)
    chex.assert_tree_all_finite((new.params, metrics))
    with pytest.raises(ValueError, match="shaping"):
        learner.make_loss(dataclasses.replace(CFG, shaping="disc"))


def test_shaping_and_imitation_compose(memory):
    """shaping="disc" with imitation="idm" (the study's -td-ln-disc arm): both networks
    are there, each trained by its own loss alone; the target is the imitation arm's plus
    the shaping, and the loss is the two arms' terms summed."""
    cfg = dataclasses.replace(IDM, shaping="disc", imitation_scale="td")
    state = init(jax.random.key(25), cfg, SHAPE)
    assert set(state.params) == {"encoder", "q", "idm", "disc"}
    alone = init(jax.random.key(25), dataclasses.replace(cfg, shaping="none"), SHAPE)
    chex.assert_trees_all_equal({k: state.params[k] for k in alone.params}, alone.params)
    loss = learner.make_loss(cfg)
    batch = make_batch(np.random.default_rng(25))

    disc, idm = _term_grads(loss, state, batch, memory, "disc_loss", "idm_loss")
    assert not _leaves_zero(disc["disc"]) and not _leaves_zero(idm["idm"])
    assert all(_leaves_zero(disc[k]) for k in ("encoder", "q", "idm"))
    assert all(_leaves_zero(idm[k]) for k in ("encoder", "q", "disc"))
    total, m = jax.jit(loss)(state.params, state, batch, memory)
    _, m_alone = jax.jit(learner.make_loss(dataclasses.replace(cfg, shaping="none")))(
        alone.params, alone, batch, memory)
    shaping = _shaping(cfg, state, batch)
    np.testing.assert_allclose(float(m["target_mean"]), float(m_alone["target_mean"])
                               + cfg.shaping_weight * float(jnp.mean(shaping)), rtol=1e-5)
    assert float(m["disc_loss"]) > 0 and float(m["idm_loss"]) > 0
    np.testing.assert_allclose(float(total), float(
        m["td_loss"] + m["disc_loss"] + m["idm_loss"]
        + cfg.imitation_weight * m["imitation_scale"] * m["margin_loss"]), rtol=1e-5)
    new, metrics = jax.jit(learner.make_update(cfg))(state, batch, memory)
    chex.assert_tree_all_finite((new.params, metrics))


def test_learning_check_the_discriminator_tells_the_experts_frames_and_shapes_towards_them():
    """Expert frames are bright, the agent's dark: D comes to tell them apart, and a step
    from a dark frame into a bright one earns a positive shaping term, the reverse a
    negative one (no reward at all)."""
    rng = np.random.default_rng(24)
    bright = rng.integers(160, 256, (41, *SHAPE), dtype=np.uint8)
    mem = subgoals.make_memory(bright, np.stack([np.arange(40), np.arange(1, 41)], 1))
    state = init(jax.random.key(24), DISC, SHAPE)
    update = jax.jit(learner.make_update(DISC))
    zeros = np.zeros((B, N_STEP), np.float32)

    def dark():
        return rng.integers(0, 96, (B, *SHAPE), dtype=np.uint8)
    for _ in range(150):
        obs = dark()
        state, metrics = update(state, Batch(obs, np.zeros(B, np.int32), obs, zeros, zeros,
                                             zeros, zeros, dark()), mem)
    assert float(metrics["disc_expert"]) > 0.9 and float(metrics["disc_agent"]) < 0.1
    tp = state.target_params["disc"]
    pot_dark = learner.potential(DISC, tp, dark())
    pot_bright = learner.potential(DISC, tp, bright[:B])
    shape = jax.vmap(losses.potential_shaping, (0, 0, 0, 0, None))
    up = shape(pot_dark, pot_bright, zeros, zeros, DISC.gamma)
    down = shape(pot_bright, pot_dark, zeros, zeros, DISC.gamma)
    assert float(jnp.min(up)) > 0.5 and float(jnp.max(down)) < -0.5
