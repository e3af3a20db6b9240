"""What crosses the estimation seam: the ground truth an estimator measures, the estimate it
returns and the :class:`Estimator` protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Estimate", "Estimator", "GroundTruth"]


@dataclass(frozen=True)
class GroundTruth:
    """The true scene of B worlds at one control instant: what an estimator measures.

    Attributes:
        poses: ``[B, N+1, 3]`` world poses (x, y, theta), index 0 the leader.
        x_true: ``[B, N, 3]`` true relative states [L, alpha, phi] of the followers.
        step: ``[B]`` control steps since the episode's reset.
        time_s: ``[B]`` time since the reset, s.
        setpoint: ``[B, 2]`` formation setpoint [L_d, alpha_d].
        rng_key: ``[B]`` uint64 counter-based key of each world's episode (:mod:`lf_env.rng`).
        dt_s: Control period, s.
        broadcast_heading: ``[B, N]`` the predecessor's TRUE heading as its broadcast
            delivers it to each follower (delayed or held under broadcast faults); None:
            the current one, ``poses[:, :-1, 2]``.
    """

    poses: np.ndarray
    x_true: np.ndarray
    step: np.ndarray
    time_s: np.ndarray
    setpoint: np.ndarray
    rng_key: np.ndarray
    dt_s: float
    broadcast_heading: np.ndarray | None = None

    @property
    def predecessor_heading(self) -> np.ndarray:
        """``[B, N]`` the broadcast heading each follower receives (true, before noise)."""
        if self.broadcast_heading is None:
            return self.poses[:, :-1, 2]
        return self.broadcast_heading

    def take(self, rows: np.ndarray | None) -> GroundTruth:
        """The ground truth of the worlds ``rows`` only (``None``: all, this object)."""
        if rows is None:
            return self
        return GroundTruth(
            self.poses[rows],
            self.x_true[rows],
            self.step[rows],
            self.time_s[rows],
            self.setpoint[rows],
            self.rng_key[rows],
            self.dt_s,
            None if self.broadcast_heading is None else self.broadcast_heading[rows],
        )


@dataclass
class Estimate:
    """Each follower's estimate of its predecessor, B worlds x N followers.

    Attributes:
        x_hat: ``[B, N, 3]`` estimate [L_hat, alpha_hat, phi_hat] (held while not valid).
        valid: ``[B, N]`` the delivered frame had a detection.
        steps_since_valid: ``[B, N]`` control steps since a delivered frame last had one.
        frame_time_s: ``[B, N]`` time (since the reset) of the frame ``x_hat`` came from.
        heading_imu: ``[B, N]`` own IMU heading of the latest delivered frame, rad.
        heading_pred: ``[B, N]`` the predecessor's broadcast heading of that frame, rad.
    """

    x_hat: np.ndarray
    valid: np.ndarray
    steps_since_valid: np.ndarray
    frame_time_s: np.ndarray
    heading_imu: np.ndarray
    heading_pred: np.ndarray


@runtime_checkable
class Estimator(Protocol):
    """What the world needs of an estimator.

    Both methods return the :class:`Estimate` of ALL B worlds; worlds outside ``mask``
    keep what they had. Neither may change the arrays of an Estimate it returned earlier.

    Optional:

    - ``world_fingerprint() -> dict``, the fingerprint of the world its estimates come from
      (:func:`lf_env.config.world_fingerprint`; :class:`FrameEstimator` has it). Without it
      the world records the config and the estimator's class
      (:attr:`lf_env.core.World.world_fingerprint`).
    - ``keep(rows) -> None``: keep the worlds ``rows`` only (``[k]`` strictly increasing
      indices), every per-world state subset and ``num_worlds`` set to k, each kept world
      going on as it would have (:meth:`lf_env.core.World.keep`; :class:`FrameEstimator` has
      it). Without it the world cannot drop worlds: it keeps stepping all of them.
    """

    num_worlds: int

    def reset(
        self,
        truth: GroundTruth,
        seeds: Sequence[int | None] | None = None,
        mask: np.ndarray | None = None,
    ) -> Estimate:
        """Start new episodes in the worlds of ``mask`` (default all).

        ``seeds[b]`` is world b's new seed, or None where the world continues from its
        current one (an estimator with its own random state then draws on from it).
        """
        ...

    def estimate(
        self, truth: GroundTruth, mask: np.ndarray | None = None, need: np.ndarray | None = None
    ) -> Estimate:
        """The estimate after one control step of the worlds in ``mask`` (default all).

        ``need``: ``[B]`` worlds whose estimate matters; an estimator may skip measuring
        the others (their frames count as without a detection).
        """
        ...

    def close(self) -> None:
        """Release what the estimator holds (render processes, simulators)."""
        ...
