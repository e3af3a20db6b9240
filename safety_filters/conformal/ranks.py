"""Exact rank and binomial arithmetic: conformal ranks, the PAC rank, binomial tests and bounds.

Everything here is computed from the decimal spelling of a rate (``0.44`` is ``44/100``,
:func:`exact_rate`) in rational or integer arithmetic, never in floating point: the
split-conformal rank of a calibration (:func:`conformal_rank`), the training-conditional
(PAC) rank (:func:`pac_conformal_rank`) and the exact one-sided binomial test a certificate
applies (:func:`max_certified_exceedances`, :func:`min_certification_size`) share one exact
tail sum, and so does the binomial CDF a coverage test reports (:func:`binomial_cdf`). The
Clopper–Pearson bounds are the reported numbers (the beta quantiles, ``scipy.special``,
imported on first use); a verdict is always the exact count comparison.
"""

from __future__ import annotations

import math
import numbers
from decimal import Decimal
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "binomial_cdf",
    "check_count",
    "clopper_pearson_lower",
    "clopper_pearson_upper",
    "conformal_rank",
    "exact_rate",
    "kth_smallest",
    "max_certified_exceedances",
    "min_calibration_size",
    "min_certification_size",
    "pac_conformal_rank",
]


def exact_rate(value: Any, name: str = "miscoverage") -> Fraction:
    """A rate (a miscoverage, a confidence) as the exact fraction of its decimal spelling.

    A float is read through its shortest round-trip decimal (``repr``), so ``0.44`` becomes
    ``44/100`` and not the binary double ``0.440000000000000002220...``.

    Args:
        value: A float, int, ``Fraction`` or ``Decimal`` in the open interval (0, 1).
        name: What the value is, for the message.

    Raises:
        ValueError: not a real number, or not in (0, 1).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real | Decimal):
        raise ValueError(
            f"{name} must be a real number in the open interval (0, 1), got {value!r} "
            f"({type(value).__name__})"
        )
    if isinstance(value, numbers.Rational):
        frac = Fraction(int(value.numerator), int(value.denominator))
    elif isinstance(value, Decimal):
        if not value.is_finite():
            raise ValueError(f"{name} must be in the open interval (0, 1), got {value!r}")
        frac = Fraction(value)
    else:
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{name} must be in the open interval (0, 1), got {value!r}")
        frac = Fraction(repr(number))
    if not 0 < frac < 1:
        raise ValueError(f"{name} must be in the open interval (0, 1), got {value!r}")
    return frac


def check_count(n: Any, name: str = "n") -> int:
    """``n`` as an int, checked to be a non-negative integer (bools refused).

    Raises:
        ValueError: not an integer, or negative.
    """
    if isinstance(n, bool) or not isinstance(n, numbers.Integral):
        raise ValueError(f"{name} must be a non-negative integer, got {n!r} ({type(n).__name__})")
    if n < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {n!r}")
    return int(n)


def kth_smallest(scores: np.ndarray, k: int) -> float:
    """The k-th smallest of ``scores [n]`` (1-indexed); +inf when ``k > n``."""
    if k > scores.size:
        return math.inf
    return float(np.partition(scores, k - 1)[k - 1])


# ------------------------------------------------------------------------ conformal ranks


def conformal_rank(n: int, miscoverage: float) -> int:
    """The split-conformal rank ``k = ceil((n + 1)(1 - delta))``, computed exactly.

    The product is formed in rational arithmetic from the decimal spelling of ``delta``. In
    floating point the rank is one off in thousands of ordinary cases: for ``n = 24`` and
    ``delta = 0.44``, ``25 * (1 - 0.44)`` evaluates to ``14.000000000000002`` and its ceiling
    to 15, while the exact value is ``25 * 56/100 = 14``.

    Args:
        n: Number of calibration scores, ``n >= 0``.
        miscoverage: delta in (0, 1); a float, ``Fraction`` or ``Decimal``.

    Returns:
        The 1-indexed rank k, ``1 <= k <= n + 1``; ``k > n`` means no finite quantile.

    Raises:
        ValueError: n is not a non-negative integer or delta is not in (0, 1).
    """
    n = check_count(n)
    return math.ceil((n + 1) * (1 - exact_rate(miscoverage)))


def min_calibration_size(miscoverage: float) -> int:
    """Smallest n for which ``conformal_rank(n, delta) <= n`` (a finite quantile exists).

    ``ceil((n + 1)(1 - delta)) <= n`` iff ``n >= 1/delta - 1``, evaluated exactly (99 for
    delta = 0.01, 9 for 0.1, 2 for 0.45).

    Args:
        miscoverage: delta in (0, 1).

    Returns:
        The minimal calibration-set size, at least 1.
    """
    return max(1, math.ceil(1 / exact_rate(miscoverage) - 1))


def pac_conformal_rank(n: int, miscoverage: float, confidence: float) -> int:
    """The training-conditional (PAC) conformal rank (Vovk 2012; Park et al. 2020).

    The smallest k with ``P(Binomial(n, 1 - delta) <= k - 1) >= confidence``. For n
    exchangeable scores with a continuous distribution F, ``F(s_(k)) < 1 - delta`` happens
    exactly when at least k scores fall below F's ``1 - delta`` quantile, which has
    probability ``P(Binomial(n, 1 - delta) >= k)``; with this k that is at most
    ``1 - confidence``. So, with probability at least ``confidence`` over the calibration
    draw, the k-th smallest score covers a fresh score with probability at least
    ``1 - delta`` (ties only help). The marginal rank (:func:`conformal_rank`) promises
    ``1 - delta`` on average over the draws only.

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


# --------------------------------------------------------------------- binomial tests


def _error_rate(confidence: float) -> Fraction:
    """``1 - confidence`` exactly, the confidence checked to be in (0, 1)."""
    return 1 - exact_rate(confidence, name="confidence")


def _binomial_terms(n: int, p: Fraction):
    """The integers ``T_i = C(n, i) a**i (D - a)**(n - i)``, i = 0..n, of ``p = a / D``.

    ``P(Binomial(n, p) = i) = T_i / D**n``, and ``T_{i+1} = T_i (n - i) a / ((i + 1) (D - a))``
    divides exactly.
    """
    a, den = p.numerator, p.denominator
    b = den - a
    term = b**n
    for i in range(n + 1):
        yield term
        term = term * (n - i) * a // ((i + 1) * b)


def _largest_count_below(n: int, p: Fraction, level: Fraction) -> int:
    """The largest j in ``-1..n`` with ``P(Binomial(n, p) <= j) <= level`` (exactly).

    The cumulative sum of :func:`_binomial_terms` is compared with ``level * D**n`` in
    integers; j = -1 means that even ``P(X = 0) = (1 - p)**n`` exceeds the level.
    """
    bound = level.numerator * p.denominator**n
    cum = 0
    for j, term in enumerate(_binomial_terms(n, p)):
        cum += term
        if cum * level.denominator > bound:
            return j - 1
    return n


def binomial_cdf(k: int, n: int, p: float) -> float:
    """``P(Binomial(n, p) <= k)``, summed exactly from p's decimal spelling and rounded once.

    Args:
        k: The count, ``0 <= k <= n``.
        n: Number of trials, ``n >= 0``.
        p: The success rate in (0, 1) (read as :func:`exact_rate` reads it).

    Raises:
        ValueError: counts that are not integers with ``0 <= k <= n``; p not in (0, 1).
    """
    n, k = check_count(n), check_count(k, "k")
    if k > n:
        raise ValueError(f"counts must satisfy 0 <= k <= n, got k={k}, n={n}")
    rate = exact_rate(p, name="p")
    terms = _binomial_terms(n, rate)
    return float(Fraction(sum(next(terms) for _ in range(k + 1)), rate.denominator**n))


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
    n = check_count(n)
    delta = exact_rate(miscoverage)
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
    delta = exact_rate(miscoverage)
    alpha = _error_rate(confidence)
    # Start just below the real-valued answer and step exactly: (1 - delta)^n is decreasing.
    n = max(1, math.floor(math.log(alpha) / math.log(1 - delta)) - 2)
    while (1 - delta) ** n > alpha:
        n += 1
    while n > 1 and (1 - delta) ** (n - 1) <= alpha:
        n -= 1
    return n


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
    from scipy import special  # on first use: a large import only these bounds need

    k, n, alpha = _bound_args(k, n, confidence)
    full = k >= n
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = special.betaincinv(k + 1, np.where(full, 1.0, n - k), 1 - alpha)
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
    from scipy import special

    k, n, alpha = _bound_args(k, n, confidence)
    none = k <= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = special.betaincinv(np.where(none, 1.0, k), n - k + 1, alpha)
    return np.where(none, 0.0, bound)
