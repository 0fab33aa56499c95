r"""The study's grid: its arms, stages, tasks and schedule (`make study` runs it,
`experiments.study_report` reads it).

**Stages.** Screening trains every arm on seeds 0–2; confirmation trains the arms that
matter on seeds 10–19, which screening never used, so that no verdict is chosen and
tested on the same data. `dqn` and `ours` are part of every stage: every comparison is
on the same code, seeds and expert data.

**Schedule** (``SCHEDULE``): the `cpu` preset (one update per 2 environment steps,
ε × 0.9 per epoch, 5 evaluation episodes) for 30 epochs, 3,000 updates. On this
2-core machine, with the cores shared with test runs, basic's first units took 304 s
(`dqn`) and 527 s (`ours`), the sum of their `epoch_time`s; in the `cpu` preset's
3-seed runs `dqn` first scored above 0 on basic at epochs
17, 23 and 24, so 30 epochs cover the part of the curve where "faster" is decided.

**Two units side by side, one core each.** Two units whose thread pools share both
cores ran 4–5 × slower each than alone (an `ours` epoch of basic: 12 s alone, 45–60 s
beside another unit). Pinned to a core each with one thread, they do not fight: in a
3-epoch `dqn` run of basic (`python -m experiments.exp cpu --task basic --agent dqn
--seeds 1 --epochs 3 --run-dir DIR`, the `update_time` of its last two epochs), 100
updates took 18.4 s alone on 2 threads and 31 s each for two runs side by side on a core
each, 1.19 × the throughput, with `metrics.jsonl` bitwise the same as the 2-thread run's
(every key but times and rates). So a grid can run as two
`make study` processes over disjoint units, each under
`taskset -c K env OMP_NUM_THREADS=1 XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`.
A test run beside a unit still slows it 2–3 ×.

**The confirmation stage** trains `dqn` and the successor the screening chose
(``SUCCESSOR_CANDIDATES``; `results/study.md`, "The successor") on seeds 10–19 of both
tasks, one task per core:

    taskset -c 0 env OMP_NUM_THREADS=1 XLA_FLAGS=--xla_cpu_multi_thread_eigen=false \
      make study STAGE=confirm ARGS="--tasks basic --arms dqn,beyond-idm3-balanced-td-ln"
    taskset -c 1 env ... ARGS="--tasks defend_center --arms dqn,beyond-idm3-balanced-td-ln"

**The five-task table** (``TABLE_ARMS``; the report's "The paper's tables") takes the
confirmation stage's units, seeds 10–14 of every task (10–19 of basic and defend_center
for `dqn` and the successor): `dqn`, the successor and the paper's agent on all five,
`lfd`, `ours-no-guidance` and the half-data arm on basic and defend_center. The paper's
agent is the ``PAPER_CANDIDATES`` arm the rule chose (`ours-beta0.05`, with
`ours-beta0.05-half-data`), e.g.

    taskset -c 0 env ... make study STAGE=confirm \
      ARGS="--tasks all --arms ours-beta0.05 --seeds 10,11,12,13,14"
    taskset -c 1 env ... make study STAGE=confirm ARGS="--tasks basic,defend_center \
      --arms ours-no-guidance,ours-beta0.05-half-data --seeds 10,11,12,13,14"

``SINGLE_TASK_TESTS`` adds `ours-beta0.05`'s defend_center seeds 15–19
(`--tasks defend_center --arms ours-beta0.05 --seeds 15,16,17,18,19`) and seeds 10–19
of `ours`, `ours-frozen`, `ours-baseline` and `ours-const-g` there, run seed by seed
across the four arms (`--tasks defend_center --arms ours --seeds 10`, then the next arm).

Pinned, two side by side, a unit's training took (`wall_s_this_call` in its `unit.json`)
8.7–9.7 min for `dqn-ln` on defend_center, 16.8–19.0 min for the successor on basic and
15.7–17.3 min for `ours` on basic; `beyond-disc` took 29–32 min on defend_center and on
basic beside another `beyond-disc` unit, and `beyond-idm3-balanced-td-ln-disc` 42–43 min
beside another of its own and 31 min beside `ours-beta0.05` on basic, which took 16 min
there (29.5–43.5 min on defend_center, 16.8–19.7 min on health). The same arm's update
time varies up to 2 × from unit to unit, which plans should allow for: in updates (the
sum of `update_time` in `metrics.jsonl`) `ours`' defend_center units spent 530 and 546 s
for seeds 0 and 2 and 1,087 s for seed 1; `ours-beta0.05`'s, each beside another of its
own, 953–986 s for seeds 0–2 and 1,283–1,500 s for seeds 10–13. Each `unit.json`
records what the machine gave the unit (`experiments.study._host_times`): its process's
CPU seconds per wall second and the hypervisor's steal share while it ran, so that a slow
unit can be told from a busy host, and its allocator. `ours-beta0.05`'s defend_center
seeds 18 and 19 took 2,508 and 2,460 s with 0.96 CPU seconds per wall second and 0.14%
steal, and its health seeds 12 and 13 2,526 and 2,392 s (0.93–0.94, 0.2% steal), 2.2 ×
seeds 10–11's 1,008–1,182 s on another machine. Those four had their core, but they were
started by hand without the Makefile's preload, under glibc's malloc: health seed 14's
epochs took 51.8–58.8 s so, and 36.2–40.3 s once resumed under mimalloc on the same
machine (docs/performance.md, "mimalloc"). Run units through `make study` (or with
`env $(python -m sgrl.allocator)`), and time a unit on the machine it runs on (its
first epochs' `epoch_time`). On an AMD EPYC family 26 (`cpu` in `unit.json`), two
pinned side by side with a test run beside them most of the time, the units of
`ours-l2`, `-baseline`, `-const-g` and `-frozen` took 14.1–24.9 min each, and their
defend_center confirmation units, two side by side with little else running, 9.8–13.9
min each, test-time evaluations included.
"""

from __future__ import annotations

from typing import Any

# name -> (agent, Config overrides, what the arm tests). Defaults are the paper's reading.
ARMS: dict[str, tuple[str, dict[str, Any], str]] = {
    "dqn": ("dqn", {}, "the baseline"),
    "ours": ("ours", {}, "the method as docs/design.md reads the paper"),
    "lfd": ("lfd", {}, "the paper's other baseline: DQN with the expert's states (Table 1)"),
    "ours-no-guidance": ("ours-no-guidance", {}, "β = 0: sub-goals in Q, no guidance reward"),
    "ours-half-data": ("ours-half-data", {}, "half of the expert's pairs (Table 1)"),
    "ours-beta0.05-half-data": ("ours-half-data", {"beta": 0.05},
                                "half of the expert's pairs at β 0.05 (Table 1, if "
                                "`ours-beta0.05` fills the table)"),
    "ours-frozen": ("ours", {"tpg_weight": 0.0}, "the extractor never trains (TPG off)"),
    "ours-const-g": ("ours", {"subgoal": "constant", "beta": 0.0},
                     "g = 1/√V, β = 0: the factorized head alone (should match dqn)"),
    "ours-l2": ("ours", {"similarity": "l2"}, "top-k by the closest keys (the paper's KD-tree)"),
    "ours-baseline": ("ours", {"tpg_baseline": True}, "TPG on R_t − max_a Q(s_t, a)"),
    "ours-task-return": ("ours", {"tpg_return": "task"},
                         "TPG on the window's task rewards, no guidance-trained bootstrap"),
    "ours-beta0.05": ("ours", {"beta": 0.05}, "a 10× smaller guidance weight"),
    "ours-refresh20": ("ours", {"memory_refresh": 20}, "the memory re-encoded every 20 updates"),
    # Beyond the paper: where the diagnostics point (docs/method.md, "Method choices").
    "beyond-pixels": ("ours", {"similarity": "pixels"},
                      "beyond the paper: the top-k by the closest expert frames (fixed "
                      "principal components), not by the learned keys"),
    "beyond-pixels-rscale": ("ours", {"similarity": "pixels", "guidance_scale": "reward"},
                             "beyond the paper: as beyond-pixels, and the guidance in the "
                             "task reward's units"),
    "beyond-pixel-guidance": ("ours", {"similarity": "pixels", "guidance_space": "pixels",
                                       "guidance_scale": "reward"},
                              "beyond the paper: as beyond-pixels-rscale, and the guidance "
                              "reward compares steps in the frames' principal components "
                              "(a fixed shaping: nothing learned moves it)"),
    "control-bonus": ("ours", {"similarity": "pixels", "guidance_space": "constant",
                               "guidance_scale": "reward", "beta": 0.33},
                      "a control for beyond-pixel-guidance: its mean bonus per step "
                      "(β · mean r^i = 0.5 · 0.66 on basic) with no expert information"),
    "beyond-idm": ("beyond-idm", {},
                   "beyond the paper: dqn, and the expert's states labelled with actions by "
                   "an inverse-dynamics model of the agent's own steps, imitated by DQfD's "
                   "large-margin loss (no memory, no sub-goals, no expert actions)"),
    "beyond-idm3": ("beyond-idm", {"idm_frames": 3},
                    "as beyond-idm, the inverse model reading (s_t, s_{t+1}, s_{t+2}): an "
                    "action that shows one step late (defend_center's shots) is seen"),
    "beyond-idm3-balanced": ("beyond-idm", {"idm_frames": 3, "idm_balance": True},
                             "as beyond-idm3, the inverse model trained class-balanced (the "
                             "agent's most frequent action is not its prior)"),
    "beyond-idm3-balanced-td": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                               "imitation_scale": "td"},
                                "as beyond-idm3-balanced, the margin loss in the TD loss's "
                                "units (it outweighed TD and killed φ on defend_center)"),
    "beyond-idm3-balanced-head": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                                 "margin_encoder": False},
                                  "as beyond-idm3-balanced, the margin loss training the Q "
                                  "head only: φ is TD's alone and cannot be silenced"),
    "dqn-ln": ("dqn", {"phi_norm": "layer"},
               "a control for B10: dqn with φ = ReLU(LayerNorm(dense)) (beyond the paper)"),
    "beyond-idm3-balanced-ln": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                               "phi_norm": "layer"},
                                "as beyond-idm3-balanced (DQfD's full-strength margin loss), "
                                "φ = ReLU(LayerNorm(dense)): can imitation that killed φ "
                                "pay once φ cannot die?"),
    "beyond-idm3-balanced-td-ln": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                                  "imitation_scale": "td",
                                                  "phi_norm": "layer"},
                                   "as beyond-idm3-balanced-td, φ = ReLU(LayerNorm(dense)): "
                                   "most of φ's units no longer die (phi_dead_frac 0.8–0.9 "
                                   "in -td and in dqn)"),
    "beyond-idm3-balanced-td-ln-decay": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                                        "imitation_scale": "td",
                                                        "phi_norm": "layer",
                                                        "imitation_decay": 1000},
                                         "as beyond-idm3-balanced-td-ln, λ falling to 0 over "
                                         "the first 1,000 of 3,000 updates: does TD, left "
                                         "alone, keep what imitation taught (defend_center's "
                                         "imitated policies turned to a left-right jitter)?"),
    "beyond-idm3-balanced-td-ln-gated": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                                        "imitation_scale": "td",
                                                        "phi_norm": "layer",
                                                        "imitation_gate": 0.5},
                                         "as beyond-idm3-balanced-td-ln, an expert state "
                                         "imitated only where the agent's view does not speak "
                                         "for another action (none at ½ or more under a "
                                         "cloning head on φ): defend_center's expert turns "
                                         "towards monsters off the screen"),
    "beyond-idm3-balanced-td-ln-disc": ("beyond-idm", {"idm_frames": 3, "idm_balance": True,
                                                       "imitation_scale": "td",
                                                       "phi_norm": "layer",
                                                       "shaping": "disc"},
                                        "as beyond-idm3-balanced-td-ln, and beyond-disc's "
                                        "shaping: the imitation that makes basic faster and "
                                        "the shaping that leads defend_center's screening, "
                                        "together"),
    "dqfd-idm": ("dqfd-idm", {},
                 "sgrl's method (the agent of that name): beyond-idm3-balanced-td-ln by name, "
                 "its config identical"),
    "dqfd-idm-kappa": ("dqfd-idm", {"imitation_trust": "kappa"},
                       "dqfd-idm, λ weighed by the inverse model's chance-corrected balanced "
                       "accuracy on the agent's batch: no imitation while the model cannot yet "
                       "tell the agent's actions apart (corridor's early labels)"),
    "dqfd-idm-conf50": ("dqfd-idm", {"label_confidence": 0.5},
                        "dqfd-idm, an expert state imitated only where the inverse model gives "
                        "its label probability ≥ ½"),
    "beyond-disc": ("beyond-disc", {},
                    "dqn with potential-based shaping, Φ = D(s) of a discriminator of the "
                    "expert's frames from the agent's: the expert's states by what they "
                    "show, not by the actions they can be labelled with (lfd on "
                    "defend_center)"),
}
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
FREEZE: dict | None = None
"""The method's frozen final test (`experiments.final`), or None before the freeze:
{"method": arm, "secondary": (arms), "predicted": {task: "faster" | "slower" | "not told
apart"}, "alpha": 0.05}. Set once, in the commit that becomes ``frozen_commit``, and never
changed after the first final unit runs: a change is a new freeze on new seeds (110–119)."""
