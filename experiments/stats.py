"""Two-sample tests of "does A score higher than B?" over seeds, as a reviewer asks for them.

Every comparison reports three views of the difference of means, mean(a) − mean(b):

* **Welch's t-interval** (95%, unequal variances; ``scipy.stats.ttest_ind``);
* **a permutation p-value** (two-sided, on the difference of means): exact over every
  relabelling when there are at most ``EXACT_LIMIT`` of them (10 seeds against 10 are
  C(20, 10) = 184,756, enumerated in well under a second), else Monte Carlo over
  ``reps`` seeded draws, whose p is never below its floor 2/(reps + 1)
  (``monte_carlo_floor``; scipy's ``permutation_test``);
* **a percentile bootstrap interval** (seeds resampled within each group, seeded).

With 3 seeds against 3, the exact permutation test can never go below p = 0.1 and the
bootstrap underestimates the spread; nothing is called significant on the bootstrap
alone. ``difference`` returns all three, with n, and ``detectable``'s yardstick: the
difference this n and spread would detect with 80% power.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
from scipy import stats

EXACT_LIMIT = 1_000_000
"""Relabellings up to which the permutation test enumerates them all (C(22, 11) = 705,432:
11 seeds against 11 are still exact)."""
PERM_REPS = 100_000
"""Monte Carlo draws of the permutation test beyond ``EXACT_LIMIT``."""


def welch_interval(a, b, confidence: float = 0.95) -> tuple[float, float, float]:
    """(lower, upper, p) of Welch's t-test on mean(a) − mean(b); NaN with < 2 per group."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan, math.nan
    if np.var(a) == 0 and np.var(b) == 0:  # no spread: the interval is the point
        d = float(a.mean() - b.mean())
        return d, d, (1.0 if d == 0 else 0.0)
    res = stats.ttest_ind(a, b, equal_var=False)
    ci = res.confidence_interval(confidence)
    return float(ci.low), float(ci.high), float(res.pvalue)


def welch_t(a, b) -> float:
    """Welch's t statistic of mean(a) − mean(b) (the ``ttest_ind`` of ``welch_interval``);
    NaN with < 2 per group, ±inf (or 0) where neither group has any spread."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return math.nan
    if np.var(a) == 0 and np.var(b) == 0:
        d = float(a.mean() - b.mean())
        return 0.0 if d == 0 else math.copysign(math.inf, d)
    return float(stats.ttest_ind(a, b, equal_var=False).statistic)


def detectable(a, b, power: float = 0.8, alpha: float = 0.05) -> float:
    """The smallest |mean(a) − mean(b)| that a two-sided Welch test at ``alpha`` rejects
    with probability ``power``, were the groups' true spreads their sample spreads and
    their sizes these: (t_{1−α/2} + t_{power}) · √(s_a²/n_a + s_b²/n_b), at the
    Welch–Satterthwaite degrees of freedom. A yardstick for "no difference was found": a
    true difference well below it this n would likely have missed (which differences the
    data rule out, the Welch interval says). NaN with < 2 per group."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return math.nan
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return 0.0
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return float((stats.t.ppf(1 - alpha / 2, df) + stats.t.ppf(power, df)) * math.sqrt(va + vb))


def monte_carlo_floor(reps: int = PERM_REPS) -> float:
    """The least two-sided p a Monte Carlo permutation test of ``reps`` draws can give,
    2/(reps + 1): the observed labelling counts as one of the draws, and the smaller tail
    is doubled."""
    return 2.0 / (reps + 1)


@functools.lru_cache(maxsize=8)
def _splits(n: int, na: int) -> np.ndarray:
    """i32[C(n, na), na]: every choice of na of n indices (the report asks for the same
    sizes many times: built once)."""
    return np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(n), na)),
                       dtype=np.int32, count=math.comb(n, na) * na).reshape(-1, na)


def exact_permutation_p(a, b) -> float:
    """Two-sided exact permutation p of mean(a) − mean(b) over all C(n_a + n_b, n_a) ways
    to split the pooled values into groups of n_a and n_b: twice the smaller tail share,
    splits whose difference is at least (at most) the observed one, capped at 1. This is
    scipy's two-sided rule (``permutation_test``, whose Monte Carlo branch
    ``permutation_p`` uses), so exact and Monte Carlo p answer the same question; for
    equal group sizes it equals the share with |difference| at least |observed|. Ties
    within 1e-9 of the observed size count as ties. The observed split is one of them, so
    p ≥ 2/C(n_a + n_b, n_a)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    x, na, n = np.concatenate([a, b]), len(a), len(a) + len(b)
    sum_a = x[_splits(n, na)].sum(1)
    diffs = sum_a / na - (x.sum() - sum_a) / (n - na)
    observed = a.mean() - b.mean()
    tol = 1e-9 * max(1.0, abs(observed))
    upper, lower = np.mean(diffs >= observed - tol), np.mean(diffs <= observed + tol)
    return float(min(1.0, 2.0 * min(upper, lower)))


def permutation_p(a, b, reps: int = PERM_REPS, seed: int = 0) -> tuple[float, str]:
    """Two-sided permutation p-value of mean(a) − mean(b), and "exact" (every relabelling,
    ``exact_permutation_p``) or "monte carlo" (``reps`` seeded draws; p ≥
    ``monte_carlo_floor(reps)``)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:  # (a test needs two per group)
        return math.nan, "none"
    if math.comb(len(a) + len(b), len(a)) <= EXACT_LIMIT:
        return exact_permutation_p(a, b), "exact"
    res = stats.permutation_test(
        (a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
        permutation_type="independent", alternative="two-sided", vectorized=True,
        n_resamples=reps, rng=np.random.default_rng(seed))
    return float(res.pvalue), "monte carlo"


def bootstrap_interval(a, b, reps: int = 10_000, seed: int = 0,
                       confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(a) − mean(b), seeds resampled per group."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0]))
    boots = (a[rng.integers(len(a), size=(reps, len(a)))].mean(1)
             - b[rng.integers(len(b), size=(reps, len(b)))].mean(1))
    q = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(boots, [q, 100 - q])
    return float(lo), float(hi)


def difference(a, b, seed: int = 0) -> dict:
    """mean(a) − mean(b) with n, Welch's interval and p, the permutation p, the bootstrap."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    lo, hi, p_welch = welch_interval(a, b)
    p_perm, kind = permutation_p(a, b, seed=seed)
    return {"n_a": len(a), "n_b": len(b), "mean_a": float(a.mean()), "mean_b": float(b.mean()),
            "diff": float(a.mean() - b.mean()), "welch_ci95": [lo, hi], "welch_p": p_welch,
            "welch_t": welch_t(a, b), "detectable80": detectable(a, b),
            "perm_p": p_perm, "perm": kind,
            "bootstrap_ci95": list(bootstrap_interval(a, b, seed=seed))}


def holm(pvalues) -> list[float]:
    """Holm's step-down adjusted p-values, in the input's order: the k-th smallest of m is
    multiplied by (m − k + 1), made non-decreasing along that order, capped at 1. Rejecting
    where the adjusted p < α keeps the chance of any false rejection among the m tests at
    most α, whatever their dependence. NaN stays NaN and does not count towards m."""
    p = np.asarray(pvalues, float)
    out = np.full(p.shape, math.nan)
    finite = np.flatnonzero(np.isfinite(p))
    m, running = len(finite), 0.0
    for k, i in enumerate(finite[np.argsort(p[finite], kind="stable")]):
        running = max(running, min(1.0, (m - k) * p[i]))
        out[i] = running
    return out.tolist()


def significant(d: dict, alpha: float = 0.05) -> bool:
    """Both Welch's test and the permutation test reject equal means at ``alpha`` (False
    where either could not be computed)."""
    return bool(d["welch_p"] < alpha and d["perm_p"] < alpha)  # (NaN < alpha is False)
