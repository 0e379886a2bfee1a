"""Statistics for comparing arms: bootstrap intervals over seeds and paired tests.

Everything here is numpy and the standard library, seeded, and small enough to check by hand
(``tests/test_stats.py`` checks it against exact enumerations, textbook tables and, where it
is installed, scipy).

* :func:`bootstrap_ci`: the mean over seeds with its percentile-bootstrap interval (resampling
  seeds with replacement; ``values`` may be (seeds,) or (seeds, episodes), episodes averaged
  within each resampled seed).
* :func:`paired_bootstrap_ci`: the mean difference of two arms measured on the same seeds and
  the same episodes (reset seeds), with the interval from resampling seeds (each resampled
  seed brings its paired episode differences along).
* :func:`paired_t_test`: Student's paired t-test on per-seed mean differences (two-sided),
  with its own t distribution (:func:`t_sf`, through the regularised incomplete beta).
* :func:`sign_flip_test`: the exact paired permutation (sign-flip) test of the mean
  difference, two-sided; exact enumeration up to 20 pairs, else Monte Carlo.
* :func:`mcnemar_exact`: the exact McNemar test for paired successes (binomial on the
  discordant pairs, two-sided).
* :func:`first_crossing`: the first budget at which a curve reaches a level, and
  :func:`crossing_ci`: its bootstrap interval over paired seeds.

A p-value is "significant" in the reports when below 0.05; an interval is 95% unless stated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Interval", "bootstrap_ci", "paired_bootstrap_ci", "t_sf", "paired_t_test",
           "sign_flip_test", "mcnemar_exact", "first_crossing", "crossing_ci", "ALPHA",
           "format_interval", "format_p"]

ALPHA = 0.05  # the significance level the reports use
N_BOOT = 10_000  # bootstrap resamples


@dataclass(frozen=True)
class Interval:
    """An estimate with its interval: ``mean`` and ``[low, high]`` at ``level``, from ``n``
    units (seeds)."""

    mean: float
    low: float
    high: float
    level: float = 0.95
    n: int = 0

    def excludes(self, value: float = 0.0) -> bool:
        """Whether ``value`` lies outside the interval."""
        return not (self.low <= value <= self.high)

    def as_dict(self, prefix: str = "") -> dict:
        return {f"{prefix}mean": self.mean, f"{prefix}low": self.low, f"{prefix}high": self.high}


def _unit_means(values) -> np.ndarray:
    """(seeds,) -> itself; (seeds, episodes) -> the per-seed mean (NaN episodes ignored)."""
    a = np.asarray(values, dtype=float)
    if a.ndim == 1:
        return a
    if a.ndim != 2:
        raise ValueError(f"values must be (seeds,) or (seeds, episodes), got shape {a.shape}")
    return np.nanmean(a, axis=1)


def _percentile_interval(stats: np.ndarray, level: float) -> tuple[float, float]:
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(stats, [tail, 100.0 - tail])
    return float(low), float(high)


def bootstrap_ci(values, level: float = 0.95, n_boot: int = N_BOOT, seed: int = 0) -> Interval:
    """Mean over seeds of ``values`` ((seeds,) or (seeds, episodes)) with the percentile
    bootstrap interval from resampling seeds with replacement. One seed: the interval is
    the point (no spread can be estimated)."""
    means = _unit_means(values)
    k = len(means)
    if k == 0:
        raise ValueError("bootstrap_ci needs at least one seed")
    estimate = float(means.mean())
    if k == 1:
        return Interval(estimate, estimate, estimate, level, 1)
    rng = np.random.default_rng(seed)
    draws = means[rng.integers(0, k, size=(n_boot, k))].mean(axis=1)
    return Interval(estimate, *_percentile_interval(draws, level), level, k)


def paired_bootstrap_ci(a, b, level: float = 0.95, n_boot: int = N_BOOT,
                        seed: int = 0) -> Interval:
    """Mean of ``a - b`` for two arms on the same seeds (and, for (seeds, episodes) arrays, the
    same episodes), with the interval from resampling seeds: each resampled seed brings its
    episode differences, so the pairing is kept."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"paired arrays must have the same shape, got {a.shape} and {b.shape}")
    return bootstrap_ci(a - b, level, n_boot, seed)


# --------------------------------------------------------------------------------------------
# Student's t distribution
# --------------------------------------------------------------------------------------------

def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                     + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_sf(t: float, df: float) -> float:
    """P(T > t) for Student's t with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    if math.isinf(t):
        return 0.0 if t > 0 else 1.0
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return tail if t >= 0 else 1.0 - tail


def paired_t_test(a, b) -> dict:
    """Two-sided paired t-test of mean(a) = mean(b) on per-seed values ((seeds,), or (seeds,
    episodes) averaged per seed): ``{"t", "df", "p", "mean_diff"}``. All differences equal:
    p = 1 when they are 0, else 0 (a constant nonzero difference)."""
    d = _unit_means(a) - _unit_means(b)
    k = len(d)
    if k < 2:
        raise ValueError("a paired t-test needs at least two seeds")
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    if sd == 0.0:
        return {"t": math.copysign(math.inf, mean) if mean else 0.0, "df": k - 1,
                "p": 1.0 if mean == 0 else 0.0, "mean_diff": mean}
    t = mean / (sd / math.sqrt(k))
    return {"t": t, "df": k - 1, "p": min(1.0, 2.0 * t_sf(abs(t), k - 1)), "mean_diff": mean}


# --------------------------------------------------------------------------------------------
# permutation and exact tests
# --------------------------------------------------------------------------------------------

EXACT_PAIRS = 20  # sign-flip test: exact enumeration up to 2**20 sign patterns


def sign_flip_test(a, b, n_resamples: int = 100_000, seed: int = 0) -> dict:
    """Two-sided paired permutation test of the mean difference: under the null each pair's
    difference is as likely to have either sign. Pairs are the rows of ``a`` and ``b`` (flat
    arrays of paired units). Exact up to :data:`EXACT_PAIRS` nonzero pairs (every sign
    pattern), else Monte Carlo with ``n_resamples`` patterns, p = (hits + 1) / (n + 1).
    Returns ``{"p", "mean_diff", "pairs", "exact"}``."""
    d = np.asarray(a, dtype=float).ravel() - np.asarray(b, dtype=float).ravel()
    d = d[np.isfinite(d)]
    mean = float(d.mean()) if len(d) else 0.0
    nz = d[d != 0]
    n = len(nz)
    if n == 0:
        return {"p": 1.0, "mean_diff": mean, "pairs": int(len(d)), "exact": True}
    observed = abs(nz.sum()) * (1 - 1e-12)  # a tolerance for float ties
    if n <= EXACT_PAIRS:
        patterns = ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1) * 2 - 1
        sums = np.abs(patterns @ nz)
        return {"p": float(np.mean(sums >= observed)), "mean_diff": mean, "pairs": int(len(d)),
                "exact": True}
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, n_resamples, 10_000):
        k = min(10_000, n_resamples - start)
        signs = rng.integers(0, 2, size=(k, n)) * 2 - 1
        hits += int(np.sum(np.abs(signs @ nz) >= observed))
    return {"p": (hits + 1) / (n_resamples + 1), "mean_diff": mean, "pairs": int(len(d)),
            "exact": False}


def mcnemar_exact(a, b) -> dict:
    """Exact two-sided McNemar test for paired binary outcomes (success of arm a and of arm b on
    the same episodes): with n01 (b only) and n10 (a only) discordant pairs, p = min(1, 2 P(X <=
    min(n01, n10))) for X ~ Binomial(n01 + n10, 1/2). Returns ``{"p", "a_only", "b_only",
    "pairs", "rate_a", "rate_b"}``."""
    a = np.asarray(a).ravel().astype(bool)
    b = np.asarray(b).ravel().astype(bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have the same length, got {a.size} and {b.size}")
    n10, n01 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = n10 + n01
    if n == 0:
        p = 1.0
    else:
        k = min(n10, n01)
        p = min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n)
    return {"p": p, "a_only": n10, "b_only": n01, "pairs": int(a.size),
            "rate_a": float(a.mean()) if a.size else math.nan,
            "rate_b": float(b.mean()) if b.size else math.nan}


# --------------------------------------------------------------------------------------------
# where a learning curve reaches a level
# --------------------------------------------------------------------------------------------

def first_crossing(budgets, curve, level: float) -> float:
    """The first budget at which ``curve`` (values at increasing ``budgets``) is at least
    ``level``; ``inf`` when it never is."""
    budgets, curve = np.asarray(budgets, dtype=float), np.asarray(curve, dtype=float)
    hit = np.nonzero(curve >= level)[0]
    return float(budgets[hit[0]]) if len(hit) else math.inf


def crossing_ci(budgets, a, b, level: float = 0.95, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """At which budget does arm ``a``'s mean curve first reach arm ``b``'s final mean value?

    ``a`` and ``b`` are (seeds, budgets) curves on the same seeds (paired). The estimate uses
    every seed; the interval resamples seeds (the same draw for both arms) and recomputes
    both b's final value and a's first crossing. ``inf`` means "not within the budgets"; the
    interval's ends may be ``inf``. Returns ``{"budget", "low", "high", "target",
    "reached_fraction"}`` (the fraction of resamples in which a reaches the target)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"curves must be (seeds, budgets) of one shape, got {a.shape}, {b.shape}")
    target = float(b[:, -1].mean())
    estimate = first_crossing(budgets, a.mean(axis=0), target)
    rng = np.random.default_rng(seed)
    k = a.shape[0]
    draws = np.empty(n_boot)
    for i in range(n_boot):
        idx = rng.integers(0, k, size=k)
        draws[i] = first_crossing(budgets, a[idx].mean(axis=0), b[idx, -1].mean())
    tail = 100.0 * (1.0 - level) / 2.0
    # percentiles of a sample that may hold inf: sort, then take order statistics
    ordered = np.sort(draws)
    lo = ordered[int(math.floor(tail / 100.0 * (n_boot - 1)))]
    hi = ordered[int(math.ceil((1.0 - tail / 100.0) * (n_boot - 1)))]
    return {"budget": estimate, "low": float(lo), "high": float(hi), "target": target,
            "reached_fraction": float(np.mean(np.isfinite(draws)))}


def format_interval(iv: Interval, digits: int = 2) -> str:
    """``0.53 [0.40, 0.66]``."""
    return f"{iv.mean:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]"


def format_p(p: float) -> str:
    """``p = 0.004`` / ``p < 0.001``, with "(n.s.)" when not below :data:`ALPHA`."""
    text = "p < 0.001" if p < 0.001 else f"p = {p:.3f}" if p < 0.1 else f"p = {p:.2f}"
    return text if p < ALPHA else text + " (n.s.)"
