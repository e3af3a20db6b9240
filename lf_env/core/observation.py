"""A follower's observation vector (its layout) and :class:`Snapshot`, everything the worlds
show after a reset or step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["OBS_DIM", "OBS_FIELDS", "OBS_INDEX", "Snapshot"]


#: Layout of a follower's observation vector: (name, size).
OBS_FIELDS: tuple[tuple[str, int], ...] = (
    ("x_hat", 3),  # perception estimate [L_hat, alpha_hat, phi_hat] (m, rad, rad)
    ("valid", 1),  # 1.0 if the delivered frame had a detection, else 0.0 (estimate held)
    ("heading_imu", 1),  # own IMU heading of the delivered frame (rad)
    ("heading_pred", 1),  # predecessor's broadcast heading of that frame (rad)
    ("u_pred", 2),  # predecessor's broadcast control [v, omega] (m/s, rad/s)
    ("setpoint", 2),  # formation setpoint [L_d, alpha_d] (m, rad)
)


def _index(fields: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in fields:
        out[name] = slice(start, start + size)
        start += size
    return out


OBS_INDEX: dict[str, slice] = _index(OBS_FIELDS)
OBS_DIM: int = sum(size for _, size in OBS_FIELDS)


@dataclass
class Snapshot:
    """Everything observable and every ground truth of the B worlds after a reset or step.

    Shapes: B worlds, N followers. Arrays are owned by the snapshot (not views of state).

    Attributes:
        obs: ``[B, N, OBS_DIM]`` follower observations (layout :data:`OBS_FIELDS`).
        x_true: ``[B, N, 3]`` true relative states [L, alpha, phi].
        x_hat: ``[B, N, 3]`` the estimator's estimates (held while not detected).
        detected: ``[B, N]`` the delivered frame had a detection (the estimate is fresh).
        steps_since_detection: ``[B, N]`` 0 when detected, counts up while held.
        heading_imu: ``[B, N]`` own IMU heading of the delivered frame, rad.
        heading_pred: ``[B, N]`` the predecessor's broadcast heading of that frame, rad.
        frame_time_s: ``[B, N]`` time (since the reset) of the frame ``x_hat`` came from.
        estimate_age_s: ``[B, N]`` ``time_s - frame_time_s``, the age of ``x_hat``.
        broadcast_age_steps: ``[B, N]`` steps since the predecessor's broadcast last arrived
            (0 without broadcast faults; see :class:`lf_env.config.FaultConfig`).
        poses: ``[B, N+1, 3]`` world poses, index 0 the leader.
        applied: ``[B, N+1, 2]`` controls applied in the last step (zeros after reset).
        u_pred: ``[B, N, 2]`` broadcast predecessor control each follower receives.
        leader_command: ``[B, 2]`` the leader's command for the coming step.
        barriers: ``[B, N, 4]`` h_l(x_true).
        h: ``[B, N]`` min_l h_l(x_true).
        safe: ``[B, N]`` x_true in the safe set.
        risk_group: ``[B, N]`` true Mondrian group of h (0 = highest risk).
        cost: ``[B, N]`` 1.0 on a safety violation, else 0.0.
        reward: ``[B, N]`` formation tracking reward -(e_L^2 + e_alpha^2) on the true state.
        action_clipped: ``[B, N]`` the follower's action was outside its box and clipped.
        leader_action_clipped: ``[B]`` the controlled leader's action was clipped.
        setpoint: ``[B, 2]`` [L_d, alpha_d].
        regime: ``[B]`` intended regime of the script (0 low, 1 medium, 2 high).
        step: ``[B]`` steps since reset.
        time_s: ``[B]`` time since reset.
        terminated: ``[B]`` a follower's true state left the safe set (if configured).
        truncated: ``[B]`` the horizon was reached.
    """

    obs: np.ndarray
    x_true: np.ndarray
    x_hat: np.ndarray
    detected: np.ndarray
    steps_since_detection: np.ndarray
    heading_imu: np.ndarray
    heading_pred: np.ndarray
    frame_time_s: np.ndarray
    estimate_age_s: np.ndarray
    broadcast_age_steps: np.ndarray
    poses: np.ndarray
    applied: np.ndarray
    u_pred: np.ndarray
    leader_command: np.ndarray
    barriers: np.ndarray
    h: np.ndarray
    safe: np.ndarray
    risk_group: np.ndarray
    cost: np.ndarray
    reward: np.ndarray
    action_clipped: np.ndarray
    leader_action_clipped: np.ndarray
    setpoint: np.ndarray
    regime: np.ndarray
    step: np.ndarray
    time_s: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    def where(self, mask: np.ndarray, other: Snapshot) -> Snapshot:
        """This snapshot with the worlds of ``mask`` ``[B]`` taken from ``other``."""
        mask = np.asarray(mask, dtype=bool)
        out = {}
        for k, v in self.__dict__.items():
            w = other.__dict__[k]
            out[k] = np.where(mask.reshape(mask.shape + (1,) * (v.ndim - 1)), w, v)
        return Snapshot(**out)

    def take(self, rows: np.ndarray) -> Snapshot:
        """The snapshot of the worlds ``rows`` ``[k]`` only, in that order (what the world
        would have given after :meth:`lf_env.core.World.keep` of ``rows``)."""
        return Snapshot(**{k: v[rows] for k, v in self.__dict__.items()})

    def world(self, b: int) -> Snapshot:
        """The snapshot of world ``b`` alone (leading axis of size 1)."""
        return Snapshot(**{k: v[b : b + 1].copy() for k, v in self.__dict__.items()})
