"""Every named choice of a run, as pure data (no JAX): a config can be read, resolved and
checked without importing the method.

* ``Method``: the method's choices, each defined once. ``sgrl.config.Config`` (the
  command line, ``config.json``) and ``sgrl.learner.LearnerConfig`` inherit them, so
  every one is a flag and a field with the same default (docs/method.md, "Method choices").
* The names each string choice may take (``SIMILARITIES``, ``TPG_RETURNS``, …); the
  functions that read a choice check it against these.
* ``BACKENDS``: how the method's functions are computed (``sgrl.kernels.backend``),
  which is not a choice of the method: every backend computes the same function.
"""

import dataclasses

TPG_RETURNS = ("nstep", "task")
GUIDANCE_SCALES = ("fixed", "reward")
SUBGOALS = ("extract", "constant")
GUIDANCE_SPACES = ("features", "pixels", "constant")
IMITATIONS = ("none", "idm")
IMITATION_SCALES = ("fixed", "td")
IMITATION_TRUSTS = ("none", "kappa")
PHI_NORMS = ("none", "layer")
SHAPINGS = ("none", "disc")
SIMILARITIES = ("dot", "l2", "pixels")
"""How the top-k chooses pairs (``sgrl.subgoals.extract``): the largest ⟨q, k_i⟩, the
smallest ‖q − k_i‖, or (beyond the paper) the expert states closest to s in the frames'
own principal components."""

BACKENDS = ("auto", "native", "seed", "xla")
"""``backend`` names: "native" (oneDNN's convolutions, the native pools and top-k; Linux
x86-64 with the library built), "seed" (XLA's convolutions once per seed), "xla" (the
reference formulations, ``learner.Backend()``), "auto" ("native" where it is built and
the default JAX backend is the CPU, else "seed")."""


@dataclasses.dataclass(frozen=True)
class Method:
    """The method's choices, each defined once: ``LearnerConfig`` and ``sgrl.config.Config``
    inherit them, so every one is a command-line flag and a ``config.json`` field with
    the same default (docs/method.md, "Method choices"). The learning rate and the
    target period are the task's protocol (``Config`` fills them per task)."""

    gamma: float = 0.99
    """Discount γ (initial value of hparams["gamma"])."""
    n_step: int = 5
    """n of the n-step target; the Batch windows have this length."""
    beta: float = 0.5
    """Weight β of the guidance reward inside the n-step sum (hparams["beta"])."""
    guidance_scale: str = "fixed"
    """The guidance reward's units (``GUIDANCE_SCALES``): "fixed", β r^i (the paper), or
    "reward", β · mean|r| · r^i, with mean|r| the batch's mean absolute task reward per
    step (no gradient): the same β then weighs the guidance against the task reward
    on a task of −4 per step (basic) and on one of a reward per kill (defend_center)."""
    guidance_space: str = "features"
    """Where the actor's guidance reward r^i compares the agent's step with the sub-goal
    (``GUIDANCE_SPACES``): "features", cos(W^v(φ(s_{t−1}) − φ(s_t)), g(s_{t−1})) (the
    paper), or "pixels" (beyond the paper), cos(P(s_{t−1}) − P(s_t), ``pixel_subgoal``)
    in the expert frames' principal components P: a fixed shaping, a function of the
    expert data and the frames alone; or "constant", r^i = 1 at every step (a control:
    the same bonus per step as a shaping whose mean is 1, with no expert information).
    Q and TPG read the learned g either way."""
    top_k: int = 5
    """How many memory pairs the softmax attends to."""
    similarity: str = "dot"
    """How the top-k chooses pairs (``SIMILARITIES``): "dot" (largest
    ⟨q, k_i⟩), "l2" (closest keys, the paper's KD-tree) or "pixels" (beyond the paper:
    the expert states closest in the frames' principal components)."""
    subgoal: str = "extract"
    """Where g comes from (``SUBGOALS``): "extract" (the memory, the method) or
    "constant" (g = 1/√V for every state: the factorized head without sub-goals, a
    control arm; the extractor is then unused and TPG is 0)."""
    hidden: int = 64
    """H, the width of φ."""
    phi_norm: str = "none"
    """Beyond the paper (``PHI_NORMS``): "none" (the paper's φ = ReLU(dense)), or "layer",
    φ = ReLU(LayerNorm(dense)). Without it most of φ's ReLU units end up 0 on every state
    (``phi_dead_frac`` 0.7–0.9 in ``dqn`` too) and never receive a gradient again; with
    it each state activates about half of them (results/study_notes_beyond.md)."""
    key_dim: int = 16
    """K, the dimension of keys k_i = W^k φ(ŝ_i)."""
    value_dim: int = 8
    """V, the dimension of values and sub-goals."""
    tpg_weight: float = 1.0
    """Weight of the TPG loss (hparams["tpg_weight"]); it only reaches W^k, W^v anyway."""
    tpg_return: str = "nstep"
    """R_t of the TPG loss (``TPG_RETURNS``): "nstep", the n-step task return
    bootstrapped from the target network (docs/design.md's reading), or "task", the
    window's discounted task rewards alone (no bootstrap from a Q that was trained
    on the guidance reward too)."""
    tpg_baseline: bool = False
    """Use R_t − max_a Q(s_t, a) (an advantage) instead of R_t in the TPG loss."""
    huber_delta: float | None = 1.0
    """Huber δ of the TD loss; None gives the squared loss."""
    imitation: str = "none"
    """Beyond the paper (``IMITATIONS``): "none" (the paper), or "idm", for the dqn
    learner only (agent ``beyond-idm``): an inverse-dynamics model, trained on the agent's
    own transitions (s_t, a_t, s_{t+1}), labels expert pairs (ŝ, ŝ') drawn from the memory
    with the action that most likely joined them, and DQfD's large-margin loss pulls Q's
    greedy action on ŝ towards that label. The expert's actions are never read."""
    imitation_weight: float = 1.0
    """λ of the large-margin loss on the labelled expert states ("idm")."""
    imitation_decay: int = 0
    """Beyond DQfD ("idm"): λ falls linearly to 0 over this many updates, λ (1 − u / D)
    at update u, so that TD alone has the last word, as Kickstarting (Schmitt et al.
    2018) anneals its teacher; 0 keeps λ constant (DQfD). The inverse model keeps
    training. Tried as the cure of defend_center's left-right jitter, it was not one
    (results/study_notes_challengers.md, "What the decay arm showed")."""
    margin: float = 0.8
    """The large-margin loss's margin ("idm"; DQfD's 0.8)."""
    imitation_scale: str = "fixed"
    """The large-margin loss's units ("idm"; ``IMITATION_SCALES``): "fixed", λ · J(Q; m)
    (DQfD), or "td", λ c · J(Q; c m) with c = mean |clip(δ, ±huber_delta)| over the batch
    (no gradient): the size of the TD loss's pull on Q per state, where J's pull is 1.
    On basic (TD errors of tens) c ≈ 1 and nothing changes; on defend_center (errors of
    ~0.2) the margin loss no longer outweighs TD several times over
    (results/study_notes_beyond.md)."""
    imitation_pairs: float = 0.5
    """Expert pairs the margin loss reads per update, as a fraction of the batch ("idm";
    at least one): half a batch (32 of 64) by default; fewer cost less (each is an
    inverse-model forward and an encoder forward and backward)."""
    imitation_trust: str = "none"
    """How far the margin loss trusts the inverse model's labels ("idm";
    ``IMITATION_TRUSTS``): "none" (λ as it is), or "kappa", λ κ with κ the inverse model's
    chance-corrected balanced accuracy on the update's own replay batch,
    clip((acc_bal − 1/A) / (1 − 1/A), 0, 1) (no gradient; ``losses.label_trust``). An
    inverse model that cannot yet tell the agent's own actions apart (κ ≈ 0 at the start
    of training) teaches nothing, so the agent starts as DQN; the imitation grows as the
    model earns it."""
    value_filter: float = 0.0
    """Leave an expert state out of the margin loss where the agent's own Q rates its
    label more than this many margins (c m) below the best action, max_a Q(ŝ, a) −
    Q(ŝ, â) > f · c · m ("idm"; 0: off; ``losses.value_consistent``). Imitation then
    breaks the near ties of the agent's values and does not overturn what TD has
    learned (corridor's MOVE_FORWARD)."""
    label_confidence: float = 0.0
    """Leave an expert state out of the margin loss unless the inverse model gives its
    label a probability of at least this ("idm"; 0: every labelled state counts). The
    share kept is the metric ``imitation_kept``."""
    idm_frames: int = 2
    """How many consecutive frames the inverse model reads ("idm"): 2, (s_t, s_{t+1}); or
    3, (s_t, s_{t+1}, s_{t+2}), where an action shows one step late (defend_center's
    pistol fires on the frame after the press: results/study_notes_beyond.md). With 3,
    transitions whose episode ends at t+1 and expert pairs without a successor are left
    out."""
    margin_encoder: bool = True
    """The large-margin loss trains φ and the Q head ("idm"; DQfD); False: the Q head
    only, on φ held constant, so that imitation cannot reshape, or silence, the
    representation that TD learns (results/study_notes_beyond.md: on defend_center it
    did)."""
    idm_balance: bool = False
    """Train the inverse model on a class-balanced cross-entropy ("idm"): every action in
    the batch weighs the same, however often the agent took it. Otherwise the replay fills
    with the greedy action, which becomes the model's prior on the expert's ambiguous
    pairs, which pull Q further toward it (results/study_notes_beyond.md)."""
    imitation_gate: float = 0.0
    """Beyond DQfD ("idm"): leave an expert state out of the margin loss where the
    agent's own view of it speaks for another action: a behaviour-cloning head μ on φ
    (held constant: it trains itself only, by cross-entropy on the same labels) gives some
    action other than the label a probability ≥ this. 0: off (every labelled state is
    imitated). At ½, where similar views carry different labels, μ learns their odds and
    only the labels of the likelier side stay (a consistent answer, not a coin), and a
    μ that knows only the labels' overall frequencies (at most 0.40 for any action of
    basic's and defend_center's experts) keeps every state; μ starts uniform. The gate
    must exceed 1/A. On defend_center the expert turns towards a monster off the screen on
    40.5% of its turns (`python -m experiments.expert_view`): labels the frame cannot
    predict (results/study_notes_challengers.md)."""
    shaping: str = "none"
    """Beyond the paper (``SHAPINGS``), for the dqn learner only (agent ``beyond-disc``):
    "none", or "disc", potential-based shaping by a state discriminator. D(s), a network
    of its own, learns to tell the expert's frames (drawn from the memory) from the
    replay batch's; the n-step target gains ``shaping_weight`` · (γ^m Φ(s_{t+m}) − Φ(s_t))
    with Φ = D of the target network's discriminator (Φ = 0 after a termination). It
    rewards the steps into states that look like the expert's, by what the frames show,
    and leaves the task's optimal policies as they are (``losses.potential_shaping``).
    The expert's actions are never read."""
    shaping_weight: float = 1.0
    """The potential's weight ("disc"): Φ ∈ (0, 1), so a step from a state D gives 0 to
    one it gives 1 is worth this much task reward (a kill, on defend_center)."""
