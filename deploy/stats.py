"""The statistics of every report: a mean with its 95 % confidence interval (Student's t)
and Welch's t-test for the difference of two means — one implementation, used by the paper,
comms, safety and policies reports.

No SciPy: Student's distribution function is the regularised incomplete beta function,
computed by its continued fraction (Lentz's method), and its quantile by bisection on it.
The 95 % quantiles for 1…30 degrees of freedom are the printed table's three decimals
(:data:`T975`; the tests check that the computed quantile rounds to each of them), beyond
30 the computed quantile rounded the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["ALPHA", "METHOD", "T975", "Welch", "compare", "covers", "fmt_ci", "holm", "mean_ci", "t975", "t_cdf",
           "t_ppf", "welch"]

#: two-sided 95 % quantiles of Student's t for 1…30 degrees of freedom (a printed table)
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)

#: the level of every comparison in the reports (two-sided)
ALPHA = 0.05

#: how every report states its statistics
METHOD = ("Means are given with their 95 % confidence interval, mean ± half-width (Student's t with n − 1 degrees "
          "of freedom, over the n runs of the cell, n stated beside it). A comparison of two means is Welch's "
          "t-test (two-sided, unequal variances): a difference is *beyond the noise* when p < 0.05, else *within "
          "the noise*.")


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
    """The regularised incomplete beta function I_x(a, b), 0 ≤ x ≤ 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T ≤ t) for Student's t with ``df`` (> 0, not necessarily whole) degrees of freedom."""
    if df <= 0 or not math.isfinite(df):
        raise ValueError(f"degrees of freedom must be finite and > 0, got {df!r}")
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def t_ppf(q: float, df: float) -> float:
    """The quantile: the t with ``t_cdf(t, df) == q``, 0 < q < 1 (bisection, to 1e-12)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must lie in (0, 1), got {q!r}")
    if q < 0.5:
        return -t_ppf(1.0 - q, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < q:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-12 * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def t975(df: int) -> float:
    """The two-sided 95 % quantile of Student's t, three decimals (:data:`T975` up to 30)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df!r}")
    return T975[df - 1] if df <= len(T975) else round(t_ppf(0.975, df), 3)


def _mean_sd(v: Sequence[float]) -> tuple[float, float]:
    m = math.fsum(v) / len(v)
    return m, math.sqrt(math.fsum((x - m) ** 2 for x in v) / (len(v) - 1))


def mean_ci(values: Sequence[float]) -> tuple[float, float] | None:
    """The mean and the half-width of its 95 % confidence interval (Student's t); None
    without values, an infinite half-width with one."""
    v = [float(x) for x in values]
    if not v:
        return None
    if len(v) == 1:
        return v[0], math.inf
    m, sd = _mean_sd(v)
    return m, t975(len(v) - 1) * sd / math.sqrt(len(v))


def fmt_ci(values: Sequence[float], nd: int = 1, unit: str = "", scale: float = 1.0) -> str:
    """``mean ± half-width`` (95 %) of ``values`` × ``scale``, or the one value, or "—"."""
    m = mean_ci([scale * x for x in values])
    if m is None:
        return "—"
    if not math.isfinite(m[1]):
        return f"{m[0]:.{nd}f}{unit}"
    return f"{m[0]:.{nd}f} ± {m[1]:.{nd}f}{unit}"


def covers(values: Sequence[float], x: float) -> str:
    """Whether ``x`` (a published value) lies inside the 95 % interval of ``values``' mean."""
    m = mean_ci(values)
    if m is None or not math.isfinite(m[1]):
        return "no interval"
    return "inside our interval" if abs(x - m[0]) <= m[1] else "outside our interval"


@dataclass(frozen=True, slots=True)
class Welch:
    """Welch's t-test of mean(a) − mean(b): the difference, t, the Welch–Satterthwaite
    degrees of freedom and the two-sided p-value."""

    diff: float
    t: float
    df: float
    p: float

    @property
    def beyond(self) -> bool:
        """The difference is beyond the noise: p < 0.05 (two-sided)."""
        return self.p < ALPHA

    def says(self, nd: int = 1, unit: str = "") -> str:
        """One phrase for a report: the difference and whether it is beyond the noise."""
        sign = "+" if self.diff >= 0 else "−"
        verdict = "beyond the noise" if self.beyond else "within the noise"
        return f"{sign}{abs(self.diff):.{nd}f}{unit}, p = {self.p:.2g}: {verdict}"


def welch(a: Sequence[float], b: Sequence[float]) -> Welch | None:
    """Welch's unequal-variances t-test; None unless both samples have two values or more.
    Two samples without spread: p = 1 if their means are equal, else 0."""
    a, b = [float(x) for x in a], [float(x) for x in b]
    if len(a) < 2 or len(b) < 2:
        return None
    (ma, sa), (mb, sb) = _mean_sd(a), _mean_sd(b)
    va, vb = sa * sa / len(a), sb * sb / len(b)
    se2 = va + vb
    if se2 == 0.0:
        return Welch(ma - mb, 0.0 if ma == mb else math.copysign(math.inf, ma - mb), math.inf,
                     1.0 if ma == mb else 0.0)
    t = (ma - mb) / math.sqrt(se2)
    df = se2 * se2 / (va * va / (len(a) - 1) + vb * vb / (len(b) - 1))
    p = _betainc(df / 2.0, 0.5, df / (df + t * t))  # two-sided: 2 · P(T > |t|)
    return Welch(ma - mb, t, df, min(1.0, max(0.0, p)))


def compare(a: Sequence[float], b: Sequence[float], nd: int = 1, unit: str = "") -> str:
    """``welch(a, b).says(…)``, or "—" when a sample has fewer than two values."""
    w = welch(a, b)
    return "—" if w is None else w.says(nd, unit)


def holm(ps: Sequence[float | None], alpha: float = ALPHA) -> list[bool]:
    """Holm's step-down correction of a family of tests: which p-values are beyond the noise
    when all of them are tested together (the family-wise error stays below ``alpha``). A
    ``None`` (no test) is never beyond and does not count in the family's size."""
    tested = sorted((p, i) for i, p in enumerate(ps) if p is not None)
    out = [False] * len(ps)
    for rank, (p, i) in enumerate(tested):
        if p >= alpha / (len(tested) - rank):
            break
        out[i] = True
    return out
