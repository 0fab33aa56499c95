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

ARMS = ("dqn", "ours", "lfd", "ours-no-guidance", "ours-half-data", "ours-beta0.05-half-data",
        "ours-frozen", "ours-const-g", "ours-l2", "ours-baseline", "ours-task-return",
        "ours-beta0.05", "ours-refresh20", "beyond-pixels", "beyond-pixels-rscale",
        "beyond-pixel-guidance", "control-bonus", "beyond-idm", "beyond-idm3",
        "beyond-idm3-balanced", "beyond-idm3-balanced-td", "beyond-idm3-balanced-head",
        "dqn-ln", "beyond-idm3-balanced-ln", "beyond-idm3-balanced-td-ln",
        "beyond-idm3-balanced-td-ln-decay", "beyond-idm3-balanced-td-ln-gated",
        "beyond-idm3-balanced-td-ln-disc", "dqfd-idm", "dqfd-idm-kappa", "dqfd-idm-conf50",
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
FREEZE: dict | None = None
"""The method's frozen final test (`experiments.final`), or None before the freeze:
{"method": arm, "secondary": (arms), "predicted": {task: "faster" | "slower" | "not told
apart"}, "alpha": 0.05}. Set once, in the commit that becomes ``frozen_commit``, and never
changed after the first final unit runs: a change is a new freeze on new seeds (110–119)."""
