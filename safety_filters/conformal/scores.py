"""Per-step nonconformity scores ``s(x, x_hat) >= 0``, named by the ``score`` of a calibration.

* :class:`NormScore` (``"norm"``, the default and the paper's): ``||x - x_hat||_2``;
* :class:`BarrierScore` (``"barrier"``): ``max_l |h_l(x) - h_l(x_hat)| / L_l``, the error in
  barrier coordinates, so an error no barrier depends on does not inflate the margin.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["SCORE_NAMES", "BarrierScore", "NormScore", "Score"]

SCORE_NAMES = ("norm", "barrier")


class Score:
    """A per-step nonconformity score ``s(x, x_hat) >= 0`` (the base of the named scores).

    A subclass names itself (``name``, one of :data:`SCORE_NAMES`, recorded in a fitted
    calibration's ``score_`` and in its file) and implements ``_steps`` on ``[T, n]`` arrays.
    """

    name: ClassVar[str]

    def __call__(self, x: ArrayLike, x_hat: ArrayLike) -> np.ndarray:
        """The per-step score.

        Args:
            x: ``[..., n]`` true states.
            x_hat: ``[..., n]`` estimates, the same shape.

        Returns:
            ``[...]`` non-negative scores (0-d for a single state).
        """
        x2, x_hat2, lead = _flat_pair(x, x_hat)
        return self._steps(x2, x_hat2).reshape(lead)

    def _steps(self, x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class NormScore(Score):
    """The paper's score: the Euclidean norm of the estimation error, ``||x - x_hat||_2``.

    A margin q certifies ``||x - x_hat|| <= q``; with every barrier L_l-Lipschitz that gives
    ``h_l(x) >= h_l(x_hat) - L_l q`` for every barrier at once.
    """

    name = "norm"

    def _steps(self, x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - x_hat, axis=1)

    def __repr__(self) -> str:
        return "NormScore()"


class BarrierScore(Score):
    """The error in barrier coordinates: ``max_l |h_l(x) - h_l(x_hat)| / L_l``.

    The shield tightens barrier l to ``h_l(x_hat) - L_l q_tilde`` and needs
    ``h_l(x) >= h_l(x_hat) - L_l q_tilde``; a score ``<= q_tilde`` says exactly that for
    every l, with no Lipschitz argument, so an error component no barrier depends on
    (lf_env's alpha, for one) does not count. If every h_l is L_l-Lipschitz, the score is
    at most the norm score at every step, hence so are its quantiles on the same data (up to
    an ulp of the barrier values); constants below the true Lipschitz constants break that
    comparison, never the coverage.

    Args:
        barriers: ``barriers(x [T, n]) -> [T, n_b]`` barrier values, evaluated row by row.
        lipschitz: ``[n_b]`` positive finite constants L_l (those the shield tightens with).

    Attributes:
        lipschitz: ``[n_b]`` float array (a read-only copy).
        n_barriers: n_b.
    """

    name = "barrier"

    def __init__(self, barriers: Callable[[np.ndarray], ArrayLike], lipschitz: ArrayLike) -> None:
        if not callable(barriers):
            raise ValueError(f"barriers must be callable x [T, n] -> h [T, n_b], got {barriers!r}")
        lip = np.array(lipschitz, dtype=float)
        if lip.ndim != 1 or lip.size == 0:
            raise ValueError(
                f"lipschitz must be a non-empty 1-D sequence, one constant per barrier, "
                f"got shape {lip.shape}"
            )
        if not (np.isfinite(lip).all() and (lip > 0).all()):
            raise ValueError(f"lipschitz constants must be positive and finite, got {lip.tolist()}")
        lip.flags.writeable = False
        self.barriers = barriers
        self.lipschitz = lip

    @property
    def n_barriers(self) -> int:
        """Number of barriers n_b."""
        return self.lipschitz.size

    def per_barrier(self, x: ArrayLike, x_hat: ArrayLike) -> np.ndarray:
        """The per-barrier scores ``|h_l(x) - h_l(x_hat)| / L_l``.

        Args:
            x: ``[..., n]`` true states.
            x_hat: ``[..., n]`` estimates, the same shape.

        Returns:
            ``[..., n_b]`` non-negative scores; their max over the last axis is the score.
        """
        x2, x_hat2, lead = _flat_pair(x, x_hat)
        return self._per_barrier(x2, x_hat2).reshape(*lead, self.n_barriers)

    def _per_barrier(self, x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        diff = self._values(x, "true") - self._values(x_hat, "estimated")
        return np.abs(diff) / self.lipschitz

    def _steps(self, x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
        return self._per_barrier(x, x_hat).max(axis=1)

    def _values(self, x: np.ndarray, label: str) -> np.ndarray:
        h = np.asarray(self.barriers(x), dtype=float)
        expected = (x.shape[0], self.n_barriers)
        if h.shape != expected:
            raise ValueError(
                f"barriers returned shape {h.shape} for the {label} states of shape {x.shape}, "
                f"expected {expected} (one value per step and barrier, n_b = len(lipschitz))"
            )
        bad = ~np.isfinite(h)
        if bad.any():
            t, l = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(
                f"barriers returned {h[t, l]} for the {label} state at step {t}, barrier {l}"
            )
        return h

    def __repr__(self) -> str:
        return f"BarrierScore({self.barriers!r}, lipschitz={self.lipschitz.tolist()})"


def _flat_pair(x: ArrayLike, x_hat: ArrayLike) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``[..., n]`` pairs as ``[T, n]`` arrays and the leading shape."""
    x = np.asarray(x, dtype=float)
    x_hat = np.asarray(x_hat, dtype=float)
    if x.ndim == 0 or x.shape != x_hat.shape:
        raise ValueError(
            f"x and x_hat must be [..., n] arrays of the same shape, got {x.shape} and "
            f"{x_hat.shape}"
        )
    return x.reshape(-1, x.shape[-1]), x_hat.reshape(-1, x.shape[-1]), x.shape[:-1]
