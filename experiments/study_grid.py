r"""The study's grid: its arms, stages, tasks and schedule (`make study` runs it,
`experiments.study_report` reads it, `experiments.final` takes its frozen final test).

**Stages** (``STAGES``). `screen` (seeds 0–2) and `dev` (3–9) are the development seeds,
free to explore; `confirm` (10–19) tested the study's pre-registered hypotheses on seeds
screening never used; `final` (100–109) is the method's pre-registered test, which runs
only after ``FREEZE`` is set. `dqn` is part of every stage: every comparison is on the
same code, seeds and expert data.

**Schedule** (``SCHEDULE``): the `cpu` preset (one update per 2 environment steps,
ε × 0.9 per epoch, 5 evaluation episodes) for 30 epochs, 3,000 updates: the part of the
curve where "faster" is decided on basic (docs/design.md, "Protocol").

**Running units.** A unit is one (task, arm, seed). Two units side by side run best
pinned to a core each with one thread, each as its own `make study` over disjoint units
(docs/performance.md, "Study units", says why and what they cost):

    taskset -c 0 env OMP_NUM_THREADS=1 XLA_FLAGS=--xla_cpu_multi_thread_eigen=false \
      make study STAGE=dev ARGS="--tasks corridor --arms dqn,dqfd-idm --seeds 3,4"

`results/study.md` ("Unit wall times") gives every arm's measured unit time.
"""

from __future__ import annotations

ARMS = ("dqn", "ours", "lfd", "ours-no-guidance", "ours-half-data", "ours-beta0.05-half-data",
        "ours-frozen", "ours-const-g", "ours-l2", "ours-baseline", "ours-task-return",
        "ours-beta0.05", "ours-refresh20", "beyond-pixels", "beyond-pixels-rscale",
        "beyond-pixel-guidance", "control-bonus", "beyond-idm", "beyond-idm3",
        "beyond-idm3-balanced", "beyond-idm3-balanced-td", "beyond-idm3-balanced-head",
        "dqn-ln", "beyond-idm3-balanced-ln", "beyond-idm3-balanced-td-ln",
        "beyond-idm3-balanced-td-ln-decay", "beyond-idm3-balanced-td-ln-gated",
        "beyond-idm3-balanced-td-ln-disc", "dqfd-idm", "dqfd-idm-kappa", "dqfd-idm-kappa-noln",
        "dqfd-idm-quarter", "dqfd-idm-vf1", "dqfd-idm-vf1-noln", "dqfd-idm-vf2-noln",
        "dqfd-idm-vf3-noln", "dqfd-idm-conf50", "ours-ln", "ours-beta0.05-ln",
        "beyond-disc")
"""The study's arms, in the report's order: each is an agent of the registry
(`sgrl.agents.REGISTRY`, which says what it is), trained under its own name."""
STAGES = {"screen": range(0, 3), "dev": range(3, 10), "confirm": range(10, 20),
          "final": range(100, 110)}
"""Seeds of each stage. `screen` and `dev` together are the method's development seeds
0–9, free to explore; `final` is the method's pre-registered test (`experiments.final`),
run only after its freeze."""
TASKS = ("basic", "defend_center")
"""The study's tasks: its hypotheses are tested on both. The paper's tables take the
confirmation stage's units of any of the five tasks (`sgrl.tasks.TASK_NAMES`)."""
TABLE_ARMS = ("dqn", "lfd", "ours", "ours-no-guidance", "ours-half-data")
"""The paper's rows of Table 1 in the report, in this order (`ours` and `ours-half-data`
stand for the chosen ``PAPER_CANDIDATES`` arm and its ``HALF_DATA`` arm); the successor
that ``SUCCESSOR_CANDIDATES``' rule chooses follows them."""
PAPER_CANDIDATES = ("ours", "ours-beta0.05")
"""The paper's agent at the two values of β the study ran (the paper leaves β unstated);
the one whose smaller screening t against `dqn` is larger fills the paper's rows of the
tables (`ours` until both can be judged; results/study_notes_paper.md, "Which `ours` fills
the five-task table")."""
HALF_DATA = {"ours": "ours-half-data", "ours-beta0.05": "ours-beta0.05-half-data"}
"""Table 1's half-data row for each of ``PAPER_CANDIDATES``: the same β."""
SUCCESSOR_CANDIDATES = ("beyond-idm3-balanced-td", "beyond-idm3-balanced-td-ln")
"""The configurations beyond the paper one of which the confirmation stage trains on both
tasks; ``experiments.study_report.successor`` applies the rule (results/study_notes_beyond.md, "How
the one successor is chosen") to the screening units."""
CHALLENGERS = ("beyond-idm3-balanced-td-ln-decay", "beyond-idm3-balanced-td-ln-gated",
               "beyond-disc", "beyond-idm3-balanced-td-ln-disc", "ours-beta0.05")
"""Configurations designed after the confirmation stage began, and one screening arm made
a challenger by its first units (`ours-beta0.05`) (results/study_notes_challengers.md,
"When the decay arm earns its own confirmation", "The gated arm, and when it earns its
confirmation", "The discriminator arm, and when it earns its confirmation" and "The
successor with the discriminator's shaping"; results/study_notes_paper.md, "The paper's
`ours` on defend_center"): screened
like every arm, and promoted to a confirmation on seeds 20–29 only if their smaller t
beats the successor's."""
SINGLE_TASK_TESTS = (
    ("ours-beta0.05", "defend_center", "dqn"),
    ("ours-frozen", "defend_center", "ours"),
    ("ours-baseline", "defend_center", "ours"),
    ("ours-const-g", "defend_center", "ours"),
    ("ours-frozen", "defend_center", "dqn"),
    ("ours-baseline", "defend_center", "dqn"),
    ("ours-const-g", "defend_center", "dqn"),
    ("ours", "defend_center", "dqn"),
)
"""(arm, task, against) tested on that one task's confirmation seeds 10–19 (n = 10/10),
without the two-task requirement: faster or slower only where Welch's and the permutation
p are both below 0.05 at the full n; ``experiments.study_report.single_task`` applies it.
The first is results/study_notes_paper.md's "The paper's method on defend_center alone";
the other seven are its "The loop's confirmation on defend_center". Each was written down before any
of its units ran."""
SCHEDULE = dict(epochs=30)
"""Overrides of the `cpu` preset for every unit (the module docstring says why)."""
FREEZE: dict | None = {
    "method": "dqfd-idm",
    "paper": "ours-beta0.05-ln",
    "secondary": ("dqn-ln", "ours-beta0.05-ln"),
    "predicted": {"basic": "faster", "corridor": "not told apart",
                  "defend_center": "not told apart", "health": "faster",
                  "predict_position": "not told apart"},
    "alpha": 0.05,
}
"""The method's frozen final test (`experiments.final`), or None before the freeze:
{"method": arm, "paper": the paper's method's arm (Table 1's `ours` row and Table 2),
"secondary": (arms, the paper's arm among them), "predicted": {task: "faster" | "slower" |
"not told apart"}, "alpha": 0.05}. Set once, in the commit that becomes ``frozen_commit``, and never
changed after the first final unit runs: a change is a new freeze on new seeds (110–119)."""
