"""Exact binomial tests and bounds: Clopper–Pearson bounds and the PAC conformal rank.

One exact primitive serves both the certification of a shield and the PAC rank: the
largest count j with ``P(Binomial(n, p) <= j) <= 1 - confidence``, summed in integer
arithmetic from the decimal spelling of p and of the confidence (as
:func:`~safety_filters.conformal.conformal_rank` forms its rank), never in floating point.
The Clopper–Pearson bounds are the reported numbers (scipy's beta quantiles); a verdict is
always the exact count comparison.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from safety_filters.conformal.mondrian import _check_count, _exact_miscoverage

__all__ = [
    "clopper_pearson_lower",
    "clopper_pearson_upper",
    "max_certified_exceedances",
    "min_certification_size",
    "pac_conformal_rank",
]


def _error_rate(confidence: float) -> Fraction:
    """``1 - confidence`` exactly, the confidence checked to be in (0, 1)."""
    return 1 - _exact_miscoverage(confidence, name="confidence")


def _largest_count_below(n: int, p: Fraction, level: Fraction) -> int:
    """The largest j in ``-1..n`` with ``P(Binomial(n, p) <= j) <= level`` (exactly).

    With ``p = a / D``, ``P(X = i) = T_i / D**n`` where ``T_i = C(n, i) a**i (D - a)**(n - i)``
    are integers, and ``T_{i+1} = T_i (n - i) a / ((i + 1) (D - a))`` divides exactly. The
    cumulative sum is compared with ``level * D**n`` in integers; j = -1 means that even
    ``P(X = 0) = (1 - p)**n`` exceeds the level.
    """
    a, den = p.numerator, p.denominator
    b = den - a
    bound = level.numerator * den**n
    term = b**n
    cum = 0
    for j in range(n + 1):
        cum += term
        if cum * level.denominator > bound:
            return j - 1
        term = term * (n - j) * a // ((j + 1) * b)
    return n


def max_certified_exceedances(n: int, miscoverage: float, confidence: float) -> int:
    """The most exceedances among n runs that still certify a rate <= delta.

    The one-sided binomial test of ``H0: rate > delta`` rejects (certifies) at level
    ``1 - confidence`` when the exceedance count e satisfies
    ``P(Binomial(n, delta) <= e) <= 1 - confidence``; this is exactly when the
    Clopper–Pearson upper bound on the rate (:func:`clopper_pearson_upper`) is at most delta.

    Args:
        n: Number of runs (trials), ``n >= 0``.
        miscoverage: delta in (0, 1), the rate to certify.
        confidence: 1 - alpha in (0, 1).

    Returns:
        The largest certifiable count, ``-1 <= e_max <= n``; -1 means that n runs certify
        nothing even with zero exceedances (``(1 - delta)**n > 1 - confidence``).

    Raises:
        ValueError: n not a non-negative integer, delta or confidence not in (0, 1).
    """
    n = _check_count(n)
    delta = _exact_miscoverage(miscoverage)
    return _largest_count_below(n, delta, _error_rate(confidence))


def min_certification_size(miscoverage: float, confidence: float) -> int:
    """Smallest n for which zero exceedances certify delta: ``(1 - delta)**n <= 1 - confidence``.

    E.g. 299 for delta = 0.01 at confidence 0.95, 29 for 0.1, 6 for 0.45. Computed exactly.

    Args:
        miscoverage: delta in (0, 1).
        confidence: 1 - alpha in (0, 1).

    Returns:
        The minimal number of runs (visits), at least 1.
    """
    delta = _exact_miscoverage(miscoverage)
    alpha = _error_rate(confidence)
    # Start just below the real-valued answer and step exactly: (1 - delta)^n is decreasing.
    n = max(1, math.floor(math.log(alpha) / math.log(1 - delta)) - 2)
    while (1 - delta) ** n > alpha:
        n += 1
    while n > 1 and (1 - delta) ** (n - 1) <= alpha:
        n -= 1
    return n


def pac_conformal_rank(n: int, miscoverage: float, confidence: float) -> int:
    """The training-conditional (PAC) conformal rank (Vovk 2012; Park et al. 2020).

    The smallest k with ``P(Binomial(n, 1 - delta) <= k - 1) >= confidence``. For n
    exchangeable scores with a continuous distribution F, ``F(s_(k)) < 1 - delta`` happens
    exactly when at least k scores fall below F's ``1 - delta`` quantile, which has
    probability ``P(Binomial(n, 1 - delta) >= k)``; with this k that is at most
    ``1 - confidence``. So, with probability at least ``confidence`` over the calibration
    draw, the k-th smallest score covers a fresh score with probability at least
    ``1 - delta`` (ties only help). The marginal rank
    (:func:`~safety_filters.conformal.conformal_rank`) promises ``1 - delta`` on average
    over the draws only.

    By the symmetry ``n - Binomial(n, 1 - delta) ~ Binomial(n, delta)``, ``k = n - j`` with
    j = :func:`max_certified_exceedances` ``(n, delta, confidence)``: the same exact sum.

    Args:
        n: Number of calibration scores, ``n >= 0``.
        miscoverage: delta in (0, 1).
        confidence: The probability over the calibration draw, in (0, 1).

    Returns:
        The 1-indexed rank k, ``1 <= k <= n + 1``; ``k > n`` means no finite quantile.

    Raises:
        ValueError: n not a non-negative integer, delta or confidence not in (0, 1).
    """
    return n - max_certified_exceedances(n, miscoverage, confidence)


def _bound_args(k: ArrayLike, n: ArrayLike, confidence: float) -> tuple:
    k = np.asarray(k)
    n = np.asarray(n)
    for name, arr in (("k", k), ("n", n)):
        if arr.dtype.kind not in "iu" and not (
            arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))
        ):
            raise ValueError(f"{name} must be integer counts, got {arr.tolist()!r}")
    if np.any(n < 0) or np.any(k < 0) or np.any(k > n):
        raise ValueError(f"counts must satisfy 0 <= k <= n, got k={k.tolist()!r}, n={n.tolist()!r}")
    alpha = float(_error_rate(confidence))
    k, n = np.broadcast_arrays(k.astype(float), n.astype(float))
    return k, n, alpha


def clopper_pearson_upper(k: ArrayLike, n: ArrayLike, confidence: float) -> np.ndarray:
    """One-sided Clopper–Pearson upper bound on a binomial rate (e.g. an exceedance rate).

    The p with ``P(Binomial(n, p) <= k) = 1 - confidence``, i.e. the ``confidence``
    quantile of Beta(k + 1, n - k); 1 when ``k = n`` (including ``n = 0``). With
    probability at least ``confidence`` the true rate is at most the bound.

    Args:
        k: ``[...]`` observed counts (exceedances), integers.
        n: ``[...]`` trials, integers, ``0 <= k <= n``; broadcast with k.
        confidence: 1 - alpha in (0, 1).

    Returns:
        ``[...]`` float bounds in (0, 1] (0-d for scalars).

    Raises:
        ValueError: counts that are not integers with ``0 <= k <= n``; confidence not in (0, 1).
    """
    k, n, alpha = _bound_args(k, n, confidence)
    full = k >= n
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = stats.beta.ppf(1 - alpha, k + 1, np.where(full, 1.0, n - k))
    return np.where(full, 1.0, bound)


def clopper_pearson_lower(k: ArrayLike, n: ArrayLike, confidence: float) -> np.ndarray:
    """One-sided Clopper–Pearson lower bound on a binomial rate (e.g. a safety rate).

    The p with ``P(Binomial(n, p) >= k) = 1 - confidence``, i.e. the ``1 - confidence``
    quantile of Beta(k, n - k + 1); 0 when ``k = 0`` (including ``n = 0``). With
    probability at least ``confidence`` the true rate is at least the bound.

    Args:
        k: ``[...]`` observed successes (safe runs), integers.
        n: ``[...]`` trials, integers, ``0 <= k <= n``; broadcast with k.
        confidence: 1 - alpha in (0, 1).

    Returns:
        ``[...]`` float bounds in [0, 1) (0-d for scalars).

    Raises:
        ValueError: as for :func:`clopper_pearson_upper`.
    """
    k, n, alpha = _bound_args(k, n, confidence)
    none = k <= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = stats.beta.ppf(alpha, np.where(none, 1.0, k), n - k + 1)
    return np.where(none, 0.0, bound)
