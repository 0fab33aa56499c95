"""Every random stream of a run, in one table (STYLE.md: no hidden RNG).

Host generators are ``np.random.default_rng(SeedSequence([seed, purpose, ...]))`` with
``seed`` the run seed of one sweep member and ``purpose`` one of the constants below, so
the streams of one seed never depend on the other seeds or on each other. Device keys
are ``jax.random.split(jax.random.key(seed), 3)``: learner init, acting, evaluation
(``sgrl.train``); test acting keys fold ``TEST_ACT_TAG`` into ``key(seed)``.

The numbers are part of every recorded run (changing one changes its episodes): they
are kept as they were chosen, not renumbered.
"""

from __future__ import annotations

import numpy as np

TRAIN_ENVS = 1
"""Training episode seeds (one SeedSequence per environment of the seed)."""
EVAL_ENVS = 2
"""The per-epoch evaluation episodes."""
DROP_PAIRS = 4
"""Which expert pairs `ours-half-data` drops, once, before learning."""
DIAGNOSTICS = 5
"""The batch the epoch's diagnostics read (with the step and a tag)."""
TEST_EPISODES = 8
"""Test episodes of the best-model evaluation (sgrl.evaluation)."""
TEST_DROPOUT = 16
"""The permutation of pairs of the test-time memory dropout."""
REPLAY = 0x5E1A7
"""Replay sampling."""
EXPERT_BATCH = 0xE4
"""`lfd`'s expert (state, action) batches."""
TEST_ACT_TAG = 0x7E57
"""Folded into key(seed) for the test acting keys."""


def sequence(seed: int, purpose: int, *more: int) -> np.random.SeedSequence:
    """The SeedSequence of one stream: ``[seed, purpose, *more]``."""
    return np.random.SeedSequence([int(seed), purpose, *map(int, more)])


def rng(seed: int, purpose: int, *more: int) -> np.random.Generator:
    """The NumPy generator of one stream."""
    return np.random.default_rng(sequence(seed, purpose, *more))
