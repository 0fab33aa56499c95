"""Every agent sgrl can train, one entry each: the registry (pure data, no JAX).

An agent is a name, one line of what it is, the learner's head it trains and the config
fields it fixes (``overrides``, on top of ``base``'s when it names one). The study's arms
are agents too: `--agent` takes every name here, and `config.json` and `metrics.jsonl`
record it. What an agent sums and needs follows from its head and its resolved method
choices (``loss_terms``, ``needs``), never from its name: code asks ``needs(...)``, and
the only comparisons of agent names are in this module. Adding an agent is one entry
here (and, for a new loss, its term in ``sgrl.losses`` and ``sgrl.learner``).

Heads (``HEADS``):

* ``"factorized"``: Q(s, a, g) with the sub-goal extractor over the expert memory, the
  TD loss on the guidance-shaped target and the TPG loss (the paper's `ours`).
* ``"q"``: Q(s, a) = W φ(s) + b, the TD loss (`dqn`), plus whatever the method choices
  add: the inverse model and the margin loss (``imitation = "idm"``), the
  discriminator's shaping (``shaping = "disc"``).
* ``"policy"``: a softmax policy on φ trained by behaviour cloning on the expert's
  (state, action) pairs (`lfd`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

HEADS = ("factorized", "q", "policy")

NEEDS = ("memory", "expert_states", "expert_actions", "inverse_model", "discriminator")
"""What an agent can need (``needs``): the expert memory with its φ cache re-encoded as
training goes (the factorized head's sub-goals); the expert's states (frames) at all;
the expert's actions (behaviour cloning); an inverse-dynamics model; a discriminator."""


@dataclasses.dataclass(frozen=True)
class Agent:
    """One registry entry.

    Attributes:
      name: what `--agent` takes and the run records.
      head: the learner's head (``HEADS``).
      summary: one line of what it is.
      overrides: the Config fields it fixes (the command line cannot change them).
    """

    name: str
    head: str
    summary: str
    overrides: Mapping[str, Any]


def _entries(*rows) -> dict[str, Agent]:
    out: dict[str, Agent] = {}
    for name, head, summary, base, overrides in rows:
        if base is not None:
            head, overrides = out[base].head, {**out[base].overrides, **overrides}
        if head not in HEADS:
            raise ValueError(f"{name}: head must be one of {HEADS}, not {head!r}")
        out[name] = Agent(name, head, summary, MappingProxyType(dict(overrides)))
    return out


def _row(name, summary, head=None, base=None, **overrides):
    return name, head, summary, base, overrides


_IDM3 = dict(imitation="idm", idm_frames=3, idm_balance=True)
# The study's successor, beyond-idm3-balanced-td-ln, as overrides of dqn.
_SUCCESSOR = dict(imitation_scale="td", phi_norm="layer", **_IDM3)

REGISTRY: dict[str, Agent] = _entries(
    # The paper's agents (Table 1).
    _row("ours", "the paper's method: sub-goals from the expert memory factorize Q, shape "
         "the target (β 0.5) and train by TPG", head="factorized"),
    _row("dqn", "the baseline: DQN on the same φ", head="q"),
    _row("lfd", "the paper's other baseline: behaviour cloning of the expert's (state, "
         "action) pairs", head="policy"),
    _row("ours-no-guidance", "ours with β = 0: sub-goals in Q, no guidance reward",
         base="ours", beta=0.0),
    _row("ours-half-data", "ours with half of the expert's pairs", base="ours",
         memory_keep=0.5),
    # sgrl's method (docs/method.md, "sgrl's method: `dqfd-idm`").
    _row("dqfd-idm", "dqn and DQfD's margin loss on the expert's states, labelled by a "
         "class-balanced inverse model of the agent's own steps (3 frames), the margin in "
         "TD's units, a state imitated only where the agent's Q rates its label within two "
         "margins of its best action", base="dqn", imitation_scale="td", value_filter=2.0,
         **_IDM3),
    # The method's development arms (results/study_notes_dev.md): most are the study's
    # successor, beyond-idm3-balanced-td-ln, with one change.
    _row("dqfd-idm-kappa", "the successor (beyond-idm3-balanced-td-ln), λ weighed by the "
         "inverse model's chance-corrected balanced accuracy on the agent's batch",
         base="dqn", imitation_trust="kappa", **_SUCCESSOR),
    _row("dqfd-idm-kappa-noln", "dqfd-idm-kappa without the LayerNorm on φ",
         base="dqfd-idm-kappa", phi_norm="none"),
    _row("dqfd-idm-quarter", "the successor with a quarter of a batch of expert pairs per "
         "update (a cheaper form)", base="dqn", imitation_pairs=0.25, **_SUCCESSOR),
    _row("dqfd-idm-vf1", "the successor, an expert state imitated only where the agent's Q "
         "rates its label within one margin of the best action", base="dqn",
         value_filter=1.0, **_SUCCESSOR),
    _row("dqfd-idm-vf1-noln", "dqfd-idm-vf1 without the LayerNorm on φ", base="dqfd-idm-vf1",
         phi_norm="none"),
    _row("dqfd-idm-vf2-noln", "dqfd-idm-vf1-noln, the label within two margins of the best "
         "action (the config of dqfd-idm)", base="dqfd-idm-vf1-noln", value_filter=2.0),
    _row("dqfd-idm-vf3-noln", "dqfd-idm-vf1-noln, the label within three margins of the best "
         "action", base="dqfd-idm-vf1-noln", value_filter=3.0),
    _row("dqfd-idm-conf50", "the successor, an expert state imitated only where the inverse "
         "model gives its label probability ≥ ½", base="dqn", label_confidence=0.5,
         **_SUCCESSOR),
    # The study's arms of the paper's method (results/study.md).
    _row("ours-beta0.05-half-data", "ours-half-data at β 0.05", base="ours-half-data",
         beta=0.05),
    _row("ours-ln", "ours with LayerNorm on φ (the successor's fix of dead features)",
         base="ours", phi_norm="layer"),
    _row("ours-beta0.05-ln", "ours-ln at β 0.05", base="ours-ln", beta=0.05),
    _row("ours-frozen", "ours, the extractor never trains (TPG off)", base="ours",
         tpg_weight=0.0),
    _row("ours-const-g", "ours with g = 1/√V and β = 0: the factorized head alone",
         base="ours", subgoal="constant", beta=0.0),
    _row("ours-l2", "ours, the top-k by the closest keys (the paper's KD-tree)", base="ours",
         similarity="l2"),
    _row("ours-baseline", "ours, TPG on R_t − max_a Q(s_t, a)", base="ours",
         tpg_baseline=True),
    _row("ours-task-return", "ours, TPG on the window's task rewards, no bootstrap",
         base="ours", tpg_return="task"),
    _row("ours-beta0.05", "ours with a 10× smaller guidance weight", base="ours", beta=0.05),
    _row("ours-refresh20", "ours, the memory re-encoded every 20 updates", base="ours",
         memory_refresh=20),
    # Beyond the paper: the study's arms (results/study.md).
    _row("beyond-pixels", "ours, the top-k by the closest expert frames (fixed principal "
         "components)", base="ours", similarity="pixels"),
    _row("beyond-pixels-rscale", "beyond-pixels, the guidance in the task reward's units",
         base="beyond-pixels", guidance_scale="reward"),
    _row("beyond-pixel-guidance", "beyond-pixels-rscale, the guidance reward comparing steps "
         "in the frames' principal components (a fixed shaping)", base="beyond-pixels-rscale",
         guidance_space="pixels"),
    _row("control-bonus", "a control for beyond-pixel-guidance: its mean bonus per step with "
         "no expert information", base="beyond-pixels-rscale", guidance_space="constant",
         beta=0.33),
    _row("beyond-idm", "dqn and DQfD's margin loss on the expert's states, labelled by an "
         "inverse model of the agent's own steps", base="dqn", imitation="idm"),
    _row("beyond-idm3", "beyond-idm, the inverse model reading 3 frames", base="beyond-idm",
         idm_frames=3),
    _row("beyond-idm3-balanced", "beyond-idm3, the inverse model trained class-balanced",
         base="beyond-idm3", idm_balance=True),
    _row("beyond-idm3-balanced-td", "beyond-idm3-balanced, the margin loss in TD's units",
         base="beyond-idm3-balanced", imitation_scale="td"),
    _row("beyond-idm3-balanced-head", "beyond-idm3-balanced, the margin loss training the Q "
         "head only", base="beyond-idm3-balanced", margin_encoder=False),
    _row("dqn-ln", "dqn with φ = ReLU(LayerNorm(dense))", base="dqn", phi_norm="layer"),
    _row("beyond-idm3-balanced-ln", "beyond-idm3-balanced with LayerNorm on φ",
         base="beyond-idm3-balanced", phi_norm="layer"),
    _row("beyond-idm3-balanced-td-ln", "beyond-idm3-balanced-td with LayerNorm on φ (the "
         "study's successor)", base="beyond-idm3-balanced-td", phi_norm="layer"),
    _row("beyond-idm3-balanced-td-ln-decay", "beyond-idm3-balanced-td-ln, λ falling to 0 "
         "over the first 1,000 updates", base="beyond-idm3-balanced-td-ln",
         imitation_decay=1000),
    _row("beyond-idm3-balanced-td-ln-gated", "beyond-idm3-balanced-td-ln, an expert state "
         "imitated only where a cloning head on φ gives no other action ½ or more",
         base="beyond-idm3-balanced-td-ln", imitation_gate=0.5),
    _row("beyond-idm3-balanced-td-ln-disc", "beyond-idm3-balanced-td-ln and beyond-disc's "
         "shaping", base="beyond-idm3-balanced-td-ln", shaping="disc"),
    _row("beyond-disc", "dqn with potential-based shaping by a discriminator of the expert's "
         "frames from the agent's", base="dqn", shaping="disc"),
)
AGENTS = tuple(REGISTRY)


def get(name: str) -> Agent:
    """The entry of ``name``; ValueError naming the choices when there is none."""
    if name not in REGISTRY:
        raise ValueError(f"unknown agent {name!r}; choose one of {', '.join(AGENTS)}")
    return REGISTRY[name]


def needs(head: str, method) -> frozenset[str]:
    """What an agent of ``head`` with the method choices ``method`` (a ``Method``: a
    Config or a LearnerConfig) needs, as names of ``NEEDS``."""
    out = set()
    if head == "factorized":
        out |= {"memory", "expert_states"}
    elif head == "policy":
        out |= {"expert_states", "expert_actions"}
    if method.imitation == "idm":
        out |= {"expert_states", "inverse_model"}
    if method.shaping == "disc":
        out |= {"expert_states", "discriminator"}
    return frozenset(out)


def needs_of(name: str) -> frozenset[str]:
    """``needs`` of the agent ``name`` with its own fields and every other method choice
    at its default."""
    from sgrl.choices import Method

    entry = get(name)
    fields = {f.name for f in dataclasses.fields(Method)}
    return needs(entry.head, Method(**{k: v for k, v in entry.overrides.items() if k in fields}))


def loss_terms(head: str, method) -> tuple[str, ...]:
    """The terms an agent's loss sums, in order: "td" (n-step TD), "tpg" (the extractor's
    transition policy gradient), "bc" (behaviour cloning), "disc" (the discriminator's
    loss, whose potential shapes the TD target), "idm" (the inverse model's
    cross-entropy), "gate" (the imitation gate's cloning head), "margin" (DQfD's
    large-margin loss on the inverse model's labels)."""
    if head == "factorized":
        return ("td", "tpg")
    if head == "policy":
        return ("bc",)
    terms = ["td"]
    if method.shaping == "disc":
        terms.append("disc")
    if method.imitation == "idm":
        terms += ["idm", *(("gate",) if method.imitation_gate > 0 else ()), "margin"]
    return tuple(terms)
