"""Two-sample tests of "does A score higher than B?" over seeds, as a reviewer asks for them.

Every comparison reports three views of the difference of means, mean(a) − mean(b):

* **Welch's t-interval** (95%, unequal variances; ``scipy.stats.ttest_ind``);
* **a permutation p-value** (two-sided, on the difference of means): exact over every
  relabelling when there are at most ``EXACT_LIMIT`` of them, else Monte Carlo
  (``scipy.stats.permutation_test``, seeded);
* **a percentile bootstrap interval** (seeds resampled within each group, seeded).

With 3 seeds against 3, the exact permutation test can never go below p = 0.1 and the
bootstrap underestimates the spread; nothing is called significant on the bootstrap
alone. ``difference`` returns all three, with n, and ``detectable``'s yardstick: the
difference this n and spread would detect with 80% power.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

EXACT_LIMIT = 20_000
"""Relabellings up to which the permutation test enumerates them all."""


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


def permutation_p(a, b, reps: int = 100_000, seed: int = 0) -> tuple[float, str]:
    """Two-sided permutation p-value of mean(a) − mean(b), and "exact" or "monte carlo"."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:  # (scipy's test needs two per group; so does any test)
        return math.nan, "none"
    exact = math.comb(len(a) + len(b), len(a)) <= EXACT_LIMIT
    res = stats.permutation_test(
        (a, b), lambda x, y, axis: np.mean(x, axis=axis) - np.mean(y, axis=axis),
        permutation_type="independent", alternative="two-sided", vectorized=True,
        n_resamples=np.inf if exact else reps, rng=np.random.default_rng(seed))
    return float(res.pvalue), ("exact" if exact else "monte carlo")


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


def significant(d: dict, alpha: float = 0.05) -> bool:
    """Both Welch's test and the permutation test reject equal means at ``alpha`` (False
    where either could not be computed)."""
    return bool(d["welch_p"] < alpha and d["perm_p"] < alpha)  # (NaN < alpha is False)
