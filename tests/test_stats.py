"""The reports' one statistics helper (deploy/stats.py) against values computed by hand."""

from __future__ import annotations

import math

import pytest

from deploy.stats import T975, compare, fmt_ci, mean_ci, t975, t_cdf, t_ppf, welch


def test_student_t_distribution_function_matches_closed_forms():
    # df = 1 is Cauchy: F(t) = 1/2 + atan(t)/π; df = 2: F(t) = 1/2 + t / (2 √(2 + t²))
    for t in (-3.0, -0.5, 0.0, 0.3, 1.0, 2.5, 40.0):
        assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)
        assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-12)
    assert t_cdf(2.0, 5) == pytest.approx(0.949030, abs=1e-6)  # two-sided p of t = 2 at df 5: 0.1019
    assert t_cdf(math.inf, 3) == 1.0 and t_cdf(-math.inf, 3) == 0.0
    with pytest.raises(ValueError):
        t_cdf(1.0, 0)


def test_student_t_quantiles_are_the_printed_table():
    for df, q in enumerate(T975, start=1):  # the 3-decimal table, reproduced by the computed quantile
        assert round(t_ppf(0.975, df), 3) == q, df
    assert t_ppf(0.975, 1) == pytest.approx(12.7062, abs=1e-4)
    # df 2 inverted by hand: t / √(2 + t²) = 2q − 1 = a, so t = a √(2 / (1 − a²))
    assert t_ppf(0.975, 2) == pytest.approx(0.95 * math.sqrt(2 / (1 - 0.95**2)), rel=1e-10)
    assert t_ppf(0.025, 7) == pytest.approx(-t_ppf(0.975, 7), abs=1e-12)
    assert t975(40) == 2.021 and t975(60) == 2.000 and t975(120) == 1.980  # tables beyond 30
    assert t_ppf(0.975, 1e7) == pytest.approx(1.959964, abs=1e-5)  # the normal's quantile in the limit


def test_mean_ci_uses_students_t_and_counts_one_value_as_unbounded():
    assert mean_ci([]) is None
    assert mean_ci([3.0]) == (3.0, math.inf)
    m, h = mean_ci([1.0, 2.0, 3.0, 4.0])  # s = √(5/3) = 1.2910, t(3) = 3.182
    assert m == 2.5 and h == pytest.approx(3.182 * math.sqrt(5 / 3) / 2, rel=1e-12)
    m, h = mean_ci([10.0] * 40 + [12.0] * 2)  # 42 values: t(41) = 2.020 beyond the printed table
    s = math.sqrt((40 * (10 - m) ** 2 + 2 * (12 - m) ** 2) / 41)
    assert h == pytest.approx(2.020 * s / math.sqrt(42), rel=1e-12)
    assert fmt_ci([1.0, 2.0, 3.0, 4.0], 2, " s") == "2.50 ± 2.05 s"
    assert fmt_ci([0.5], 1, " %", scale=100) == "50.0 %" and fmt_ci([]) == "—"


def test_welch_test_against_hand_computed_values():
    # equal variances, n = 2 each: df = 2 exactly, t = −3/√2, p = 1 − |t| / √(2 + t²)
    w = welch([0.0, 2.0], [3.0, 5.0])
    assert w is not None
    assert w.diff == -3.0 and w.t == pytest.approx(-3 / math.sqrt(2)) and w.df == pytest.approx(2.0)
    assert w.p == pytest.approx(1 - (3 / math.sqrt(2)) / math.sqrt(2 + 4.5), abs=1e-12) and not w.beyond
    # unequal variances: s²a = 5/3 (n 4), s²b = 10 (n 5): se² = 29/12, df = (29/12)² / ((5/12)²/3 + 2²/4)
    w = welch([1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0])
    assert w is not None
    assert w.t == pytest.approx(-3.5 / math.sqrt(29 / 12)) and w.df == pytest.approx((29 / 12) ** 2 / (
        (5 / 12) ** 2 / 3 + 1.0))
    assert 0.05 < w.p < 0.10  # |t| = 2.25: between t(5…6)'s 90 % (≤ 2.015) and 95 % (≥ 2.447) quantiles
    far = welch([10.0, 11.0, 10.5, 10.2], [20.0, 21.0, 20.4, 19.8])
    assert far is not None and far.beyond and far.p < 1e-4
    assert "beyond the noise" in compare([10.0, 11.0, 10.5, 10.2], [20.0, 21.0, 20.4, 19.8], 1, " s")
    assert "within the noise" in compare([0.0, 2.0], [3.0, 5.0])
    assert welch([1.0], [2.0, 3.0]) is None and compare([1.0], [2.0, 3.0]) == "—"
    same = welch([1.0, 1.0], [1.0, 1.0])
    assert same is not None and same.p == 1.0 and not same.beyond


def test_holm_steps_down_and_stops_at_the_first_p_it_keeps():
    from deploy.stats import holm

    # m = 4: thresholds 0.0125, 0.0167, 0.025, 0.05 for the sorted p-values
    assert holm([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    assert holm([0.001, 0.012, 0.02, 0.045]) == [True, True, True, True]
    assert holm([0.04]) == [True] and holm([0.06]) == [False]
    # a step that fails stops every larger p-value, even one below 0.05
    assert holm([0.02, 0.03]) == [True, True] and holm([0.026, 0.03]) == [False, False]
    assert holm([None, 0.01, None]) == [False, True, False]
