"""Measurement models of the surrogate estimator: camera perception, IMU, broadcast.

They reproduce the mechanisms behind a camera pipeline's heteroscedastic error (the image
edge cutting the leader, bearing classes, range noise growing with L^2, AR(1) correlation
in time), described in docs/estimation.md ("The surrogate's error model"). Pure and
batched; random draws come in as arguments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lf_env.config import SafeSetConfig, SensorConfig
from lf_env.geometry import wrap_angle

__all__ = [
    "NoiseState",
    "PerceptionOutput",
    "bearing_bin_centers",
    "leader_bearing",
    "measure_camera",
    "measure_headings",
    "perceive",
    "visibility",
]


@dataclass
class NoiseState:
    """AR(1) states of the error processes (unit variance), batched ``[...]``.

    Attributes:
        bearing: Bearing-noise state.
        range: Range-noise state.
        heading_own: Own IMU heading-noise state.
        heading_pred: Broadcast predecessor heading-noise state.
    """

    bearing: np.ndarray
    range: np.ndarray
    heading_own: np.ndarray
    heading_pred: np.ndarray

    @classmethod
    def fresh(cls, draws: np.ndarray) -> NoiseState:
        """Stationary initial states from standard normal ``draws [..., 4]``."""
        return cls(draws[..., 0], draws[..., 1], draws[..., 2], draws[..., 3])

    def advance(self, rho: float, draws: np.ndarray) -> NoiseState:
        """One AR(1) step with innovations ``draws [..., 4]`` (keeps unit variance)."""
        s = np.sqrt(1.0 - rho * rho)
        return NoiseState(
            rho * self.bearing + s * draws[..., 0],
            rho * self.range + s * draws[..., 1],
            rho * self.heading_own + s * draws[..., 2],
            rho * self.heading_pred + s * draws[..., 3],
        )


@dataclass
class PerceptionOutput:
    """What the surrogate perception returns, batched ``[...]``.

    Attributes:
        x_hat: ``[..., 3]`` estimate [L_hat, alpha_hat, phi_hat].
        detected: ``[...]`` whether the leader was detected this step.
        heading_imu: ``[...]`` own heading from the IMU, rad.
        heading_pred: ``[...]`` predecessor heading as broadcast, rad.
        cut_fraction: ``[...]`` fraction of the leader's angular width outside the image.
    """

    x_hat: np.ndarray
    detected: np.ndarray
    heading_imu: np.ndarray
    heading_pred: np.ndarray
    cut_fraction: np.ndarray


def bearing_bin_centers(psi_max_rad: float, num_bins: int) -> np.ndarray:
    """Centres ``[num_bins]`` of the uniform bearing classes over [-psi_max, psi_max]."""
    width = 2.0 * psi_max_rad / num_bins
    return -psi_max_rad + width * (np.arange(num_bins) + 0.5)


def visibility(
    x: np.ndarray, psi_max_rad: float, half_width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Visible part of the leader in the image.

    Args:
        x: ``[..., 3]`` true relative state.
        psi_max_rad: Half FOV.
        half_width_m: Leader half width.

    Returns:
        ``(center [...], visible_fraction [...])``: bearing of the centre of the visible
        angular interval (rad; the true phi when fully visible) and the visible fraction of
        the leader's angular width in [0, 1].
    """
    phi = x[..., 2]
    half = np.arctan2(half_width_m, np.maximum(x[..., 0], 1e-6))
    lo = np.maximum(phi - half, -psi_max_rad)
    hi = np.minimum(phi + half, psi_max_rad)
    width = np.maximum(hi - lo, 0.0)
    frac = np.clip(width / (2.0 * half), 0.0, 1.0)
    center = np.where(width > 0, 0.5 * (lo + hi), np.clip(phi, -psi_max_rad, psi_max_rad))
    return center, frac


def measure_camera(
    x: np.ndarray,
    bearing_noise: np.ndarray,
    range_noise: np.ndarray,
    misclass_uniform: np.ndarray,
    sensor: SensorConfig,
    safe_set: SafeSetConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the surrogate camera pipeline measures in one frame: range, bearing, detection.

    Args:
        x: ``[..., 3]`` true relative state [L, alpha, phi].
        bearing_noise: ``[...]`` unit-variance bearing-noise state of this frame.
        range_noise: ``[...]`` unit-variance range-noise state.
        misclass_uniform: ``[..., 2]`` uniforms in (0, 1): whether and which way a bin slips.
        sensor: Error model parameters.
        safe_set: Gives psi_max (the image half width).

    Returns:
        ``(l_hat, phi_hat, detected, cut_fraction)``, each ``[...]``; where ``detected`` is
        False the values are still computed from the clipped geometry (the caller decides
        what to hold).
    """
    psi = safe_set.psi_max_rad
    dist = x[..., 0]
    center, frac = visibility(x, psi, sensor.leader_half_width_m)
    cut = 1.0 - frac
    detected = frac >= max(sensor.detect_min_visible, 1e-9)

    # Bearing: visible-box centre + noise, quantised into classes, occasional bin slips.
    sigma_b = sensor.bearing_noise_rad + sensor.bearing_noise_cut_rad * cut
    raw = center + sigma_b * bearing_noise
    k = sensor.num_bearing_bins
    width = 2.0 * psi / k
    idx = np.clip(np.floor((raw + psi) / width), 0, k - 1)
    p_slip = sensor.misclass_prob + (sensor.misclass_prob_cut - sensor.misclass_prob) * cut
    slip = misclass_uniform[..., 0] < p_slip
    direction = np.where(misclass_uniform[..., 1] < 0.5, -1.0, 1.0)
    idx = np.clip(idx + np.where(slip, direction, 0.0), 0, k - 1)
    phi_hat = -psi + width * (idx + 0.5)

    # Range: mean depth in the box; noise ~ L^2; background mixes in when the box is cut.
    sigma_l = sensor.range_noise_m + sensor.range_noise_quad * dist * dist
    l_hat = dist * (1.0 + sensor.range_bias_cut * cut) + sigma_l * range_noise
    if sensor.range_z_depth:  # a z-depth, not converted to a distance: short by cos(phi)
        l_hat = l_hat * np.cos(x[..., 2])
    if sensor.range_bias_m:
        l_hat = l_hat + sensor.range_bias_m
    l_hat = np.maximum(l_hat, 0.05)
    return l_hat, phi_hat, detected, cut


def measure_headings(
    heading_own: np.ndarray,
    heading_pred: np.ndarray,
    own_noise: np.ndarray,
    pred_noise: np.ndarray,
    sensor: SensorConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The IMU's own heading and the predecessor's broadcast heading, with their noise.

    Args:
        heading_own: ``[...]`` follower's true heading, rad.
        heading_pred: ``[...]`` predecessor's true heading, rad.
        own_noise: ``[...]`` unit-variance noise state of the IMU.
        pred_noise: ``[...]`` unit-variance noise state of the broadcast heading.
        sensor: Gives ``heading_noise_rad``.

    Returns:
        ``(theta_imu, theta_pred)`` wrapped to [-pi, pi).
    """
    th_own = wrap_angle(heading_own + sensor.heading_noise_rad * own_noise)
    th_pred = wrap_angle(heading_pred + sensor.heading_noise_rad * pred_noise)
    return th_own, th_pred


def leader_bearing(theta_pred: np.ndarray, theta_imu: np.ndarray, phi_hat: np.ndarray):
    """alpha_hat = wrap(theta_pred - theta_imu - phi_hat) (docs/conventions.md §2 sign)."""
    return wrap_angle(theta_pred - theta_imu - phi_hat)


def perceive(
    x: np.ndarray,
    heading_own: np.ndarray,
    heading_pred: np.ndarray,
    noise: NoiseState,
    misclass_uniform: np.ndarray,
    sensor: SensorConfig,
    safe_set: SafeSetConfig,
) -> PerceptionOutput:
    """One frame of the surrogate pipeline: :func:`measure_camera`,
    :func:`measure_headings` and :func:`leader_bearing` together (arguments as theirs;
    ``noise`` holds this frame's AR(1) states). Where ``detected`` is False, ``x_hat`` is
    still computed from the clipped geometry; the caller decides what to hold."""
    l_hat, phi_hat, detected, cut = measure_camera(
        x, noise.bearing, noise.range, misclass_uniform, sensor, safe_set
    )
    th_own, th_pred = measure_headings(
        heading_own, heading_pred, noise.heading_own, noise.heading_pred, sensor
    )
    x_hat = np.empty(l_hat.shape + (3,))
    x_hat[..., 0] = l_hat
    x_hat[..., 1] = leader_bearing(th_pred, th_own, phi_hat)
    x_hat[..., 2] = phi_hat
    return PerceptionOutput(x_hat, detected, th_own, th_pred, cut)
