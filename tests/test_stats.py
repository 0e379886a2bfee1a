"""cartan.harness.stats against exact enumerations, closed forms, textbook tables, scipy's
numbers (scipy 1.17.1, computed once in a separate environment and written here: scipy is
not a dependency) and the committed planning episodes' McNemar p-values of the issue-20 audit."""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from cartan.harness import stats

ROOT = Path(__file__).resolve().parents[1]


def test_bootstrap_of_two_seeds_is_the_three_point_distribution():
    # resampling [0, 1] twice gives means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4
    iv = stats.bootstrap_ci([0.0, 1.0], n_boot=20_000)
    assert iv.mean == 0.5 and (iv.low, iv.high) == (0.0, 1.0) and iv.n == 2
    iv = stats.bootstrap_ci([0.0, 1.0], level=0.4, n_boot=20_000)
    assert (iv.low, iv.high) == (0.5, 0.5)  # the middle 40% is all 0.5
    point = stats.bootstrap_ci([3.0])
    assert (point.mean, point.low, point.high) == (3.0, 3.0, 3.0)


def test_bootstrap_matches_scipy_percentile_interval():
    x = np.array([0.1, 0.4, 0.35, 0.8, 0.55])
    iv = stats.bootstrap_ci(x, n_boot=20_000)
    # scipy.stats.bootstrap(method="percentile", n_resamples=20000) gives [0.25, 0.65]
    assert abs(iv.low - 0.25) <= 0.011 and abs(iv.high - 0.65) <= 0.011


def test_bootstrap_interval_covers_the_true_mean_about_95_percent():
    rng = np.random.default_rng(1)
    hits = sum(stats.bootstrap_ci(rng.normal(2.0, 1.0, 25), n_boot=2000, seed=i).excludes(2.0)
               is False for i in range(300))
    assert 0.88 <= hits / 300 <= 0.98  # percentile bootstrap at n = 25 under-covers slightly


def test_episodes_are_averaged_within_a_seed_and_pairing_removes_seed_spread():
    per_seed = np.array([[0.0, 2.0], [10.0, 12.0], [20.0, 22.0]])
    assert stats.bootstrap_ci(per_seed).mean == pytest.approx(11.0)
    # a constant paired difference on top of a large spread between seeds: a point interval
    iv = stats.paired_bootstrap_ci(per_seed + 0.5, per_seed)
    assert (iv.mean, iv.low, iv.high) == (0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="same shape"):
        stats.paired_bootstrap_ci([1, 2], [1, 2, 3])


def test_t_distribution_against_closed_forms_tables_and_scipy():
    assert stats.t_sf(1.0, 1) == pytest.approx(0.25, abs=1e-14)  # Cauchy: 1/2 - atan(1)/pi
    for t in (0.3, 1.7, 12.0):  # df = 2: 1/2 - t / (2 sqrt(2 + t^2))
        assert stats.t_sf(t, 2) == pytest.approx(0.5 - t / (2 * math.sqrt(2 + t * t)), abs=1e-13)
    assert stats.t_sf(2.776445105, 4) == pytest.approx(0.025, abs=1e-9)  # the t table
    assert stats.t_sf(2.228138852, 10) == pytest.approx(0.025, abs=1e-9)
    scipy_values = {(0.5, 3): 0.3257239824240755, (3.0, 7): 0.009971063065996268,
                    (1.3, 30): 0.10175047926905843, (-0.7, 5): 0.7424255258425918}
    for (t, df), want in scipy_values.items():
        assert stats.t_sf(t, df) == pytest.approx(want, rel=1e-10)
    assert stats.t_sf(1.5, 1e6) == pytest.approx(0.5 * math.erfc(1.5 / math.sqrt(2)), rel=1e-5)


A = [0.604717, -0.739984, 1.050451, 1.240565, -1.651035, -1.00218, 0.42784]
B = [-0.316243, -0.016801, -0.853044, 0.879398, 0.777792, 0.066031, 1.127241]


def test_paired_t_test_by_hand_and_against_scipy():
    r = stats.paired_t_test([2.0, 3.0, 4.0], [1.0, 1.0, 1.0])  # d = 1, 2, 3: t = 2 sqrt 3
    assert r["t"] == pytest.approx(2 * math.sqrt(3)) and r["df"] == 2
    assert r["p"] == pytest.approx(1 - 2 * math.sqrt(3) / math.sqrt(14), abs=1e-13)
    r = stats.paired_t_test(A, B)  # scipy.stats.ttest_rel: t = -0.45915..., p = 0.66229...
    assert r["t"] == pytest.approx(-0.45915031060550543, rel=1e-12)
    assert r["p"] == pytest.approx(0.662290366013112, rel=1e-10)
    assert stats.paired_t_test([1, 2], [1, 2])["p"] == 1.0
    assert stats.paired_t_test([2, 3], [1, 2])["p"] == 0.0


def test_sign_flip_test_is_the_exact_enumeration():
    r = stats.sign_flip_test([1, 2, 3], [0, 0, 0])  # |+-1+-2+-3| >= 6 for 2 of 8 patterns
    assert r["p"] == 0.25 and r["exact"]
    d = np.array(A) - np.array(B)
    brute = np.mean([abs(np.dot(s, d)) >= abs(d.sum()) - 1e-12
                     for s in itertools.product((-1, 1), repeat=len(d))])
    r = stats.sign_flip_test(A, B)
    assert r["p"] == pytest.approx(brute) == pytest.approx(0.671875)  # scipy permutation_test
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.4, 1, 24), rng.normal(0, 1, 24)
    mc = stats.sign_flip_test(a, b, n_resamples=200_000)
    t = stats.paired_t_test(a, b)["p"]
    assert not mc["exact"] and abs(mc["p"] - t) < 0.03  # the two tests agree for normal data
    assert stats.sign_flip_test([1, 1], [1, 1])["p"] == 1.0


def test_mcnemar_exact_by_hand_and_on_the_committed_planning_episodes():
    r = stats.mcnemar_exact([1] * 9 + [0] + [1] * 5, [0] * 9 + [1] + [1] * 5)
    assert (r["a_only"], r["b_only"]) == (9, 1)
    assert r["p"] == pytest.approx(2 * (1 + 10) / 1024)
    assert stats.mcnemar_exact([1, 0], [1, 0])["p"] == 1.0

    def p(env, key, fraction):
        rows = list(csv.DictReader(open(ROOT / f"docs/results/{env}/planning/episodes.csv")))
        arm = {a: {(r["seed"], r["episode"]): int(r[key]) for r in rows
                   if r["arm"] == a and r["fraction"] == fraction}
               for a in ("symmetric", "baseline")}
        keys = sorted(arm["symmetric"])
        return stats.mcnemar_exact([arm["symmetric"][k] for k in keys],
                                   [arm["baseline"][k] for k in keys])["p"]

    # the audit's numbers (issue 20): 0.001, 0.004, 0.09; binomtest gives the same (scipy)
    assert p("reacher", "success_reached", "0.01") == pytest.approx(0.000728607177734375)
    assert p("parking", "success_both", "0.01") == pytest.approx(0.004180908203125)
    assert p("parking", "success_both", "1.0") == pytest.approx(0.09228515625)


def test_first_crossing_and_its_interval():
    budgets = [100, 200, 300, 400]
    assert stats.first_crossing(budgets, [0, 1, 2, 3], 1.5) == 300
    assert stats.first_crossing(budgets, [0, 1, 2, 3], 9) == math.inf
    a = np.array([[0, 1, 2, 3]] * 5, dtype=float)  # every seed the same: a point interval
    b = np.array([[0, 0, 0, 2]] * 5, dtype=float)
    r = stats.crossing_ci(budgets, a, b, n_boot=500)
    assert (r["budget"], r["low"], r["high"], r["target"]) == (300, 300, 300, 2.0)
    never = stats.crossing_ci(budgets, b - 1, a, n_boot=200)
    assert never["budget"] == math.inf and never["reached_fraction"] == 0.0


def test_formatting_says_not_significant():
    assert stats.format_p(0.09228) == "p = 0.092 (n.s.)"
    assert stats.format_p(0.004) == "p = 0.004"
    assert stats.format_p(0.0001) == "p < 0.001"
    assert stats.format_p(0.5) == "p = 0.50 (n.s.)"
    assert stats.format_interval(stats.Interval(0.5, 0.25, 0.75)) == "0.50 [0.25, 0.75]"
