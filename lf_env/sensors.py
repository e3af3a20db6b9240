"""Measurement models of the surrogate estimator: camera perception, IMU, broadcast.

They reproduce the mechanisms behind a camera pipeline's heteroscedastic error (the image
edge cutting the leader, bearing classes, range noise growing with L^2, AR(1) correlation
in time), described in docs/estimation.md ("The surrogate's error model"). Pure and
batched; random draws come in as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lf_env.config import SafeSetConfig, SensorConfig
from lf_env.geometry import wrap
from lf_env.jit import as_rows, jit, maximum, minimum

__all__ = [
    "NoiseState",
    "PerceptionOutput",
    "alpha_hat",
    "ar1_step",
    "bearing_bin_centers",
    "camera",
    "camera_params",
    "leader_bearing",
    "measure_camera",
    "measure_headings",
    "noisy_heading",
    "perceive",
    "visibility",
    "visible_part",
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


@jit
def ar1_step(state: float, rho: float, scale: float, draw: float) -> float:
    """One AR(1) step of a unit-variance noise state: ``rho state + scale draw``, with
    ``scale = sqrt(1 - rho^2)`` and a standard normal innovation ``draw``."""
    return rho * state + scale * draw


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
    lead, (xr,) = as_rows(np.asarray(x, dtype=float))
    center = np.empty(xr.shape[0])
    frac = np.empty(xr.shape[0])
    _visibility_rows(xr, float(psi_max_rad), float(half_width_m), center, frac)
    return center.reshape(lead), frac.reshape(lead)


@jit
def visible_part(dist: float, phi: float, psi: float, half_width: float):
    """``(center, visible_fraction)`` of one leader in the image (the formula of
    :func:`visibility`)."""
    half = math.atan2(half_width, maximum(dist, 1e-6))
    lo = maximum(phi - half, -psi)
    hi = minimum(phi + half, psi)
    width = maximum(hi - lo, 0.0)
    frac = minimum(maximum(width / (2.0 * half), 0.0), 1.0)
    if width > 0:
        return 0.5 * (lo + hi), frac
    return minimum(maximum(phi, -psi), psi), frac


@jit
def _visibility_rows(x, psi, half_width, center, frac) -> None:
    for i in range(center.shape[0]):
        center[i], frac[i] = visible_part(x[i, 0], x[i, 2], psi, half_width)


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
    lead, (xr, misclass) = as_rows(np.asarray(x, dtype=float), np.asarray(misclass_uniform))
    out = np.empty((4, xr.shape[0]))
    _camera_rows(
        xr, _flat(bearing_noise, lead), _flat(range_noise, lead), misclass,
        camera_params(sensor, safe_set), out,
    )  # fmt: skip
    l_hat, phi_hat, detected, cut = (row.reshape(lead) for row in out)
    return l_hat, phi_hat, detected > 0.5, cut


def camera_params(sensor: SensorConfig, safe_set: SafeSetConfig) -> tuple[float, ...]:
    """The surrogate camera's error model as :func:`camera` takes it: 13 floats."""
    return tuple(
        float(v)
        for v in (
            safe_set.psi_max_rad, sensor.leader_half_width_m,
            max(sensor.detect_min_visible, 1e-9), sensor.bearing_noise_rad,
            sensor.bearing_noise_cut_rad, sensor.num_bearing_bins, sensor.misclass_prob,
            sensor.misclass_prob_cut, sensor.range_noise_m, sensor.range_noise_quad,
            sensor.range_bias_cut, sensor.range_z_depth, sensor.range_bias_m,
        )
    )  # fmt: skip


@jit
def camera(
    dist: float,
    phi: float,
    bearing_noise: float,
    range_noise: float,
    u_slip: float,
    u_side: float,
    params: tuple[float, ...],
):
    """``(l_hat, phi_hat, detected, cut_fraction)`` of one leader at range ``dist`` and
    bearing ``phi`` (the formula of :func:`measure_camera`; ``u_slip``, ``u_side`` its two
    misclassification uniforms, ``params`` from :func:`camera_params`)."""
    psi, half_width, min_visible, sigma_b0, sigma_b_cut = params[0:5]
    k, p_slip0, p_slip_cut, sigma_l0, sigma_l_quad = params[5:10]
    bias_cut, z_depth, bias_m = params[10], params[11] > 0.5, params[12]
    width = 2.0 * psi / k
    center, frac = visible_part(dist, phi, psi, half_width)
    cut = 1.0 - frac
    # Bearing: visible-box centre + noise, quantised into classes, occasional bin slips.
    raw = center + (sigma_b0 + sigma_b_cut * cut) * bearing_noise
    idx = minimum(maximum(np.floor((raw + psi) / width), 0.0), k - 1)
    slip = 0.0
    if u_slip < p_slip0 + (p_slip_cut - p_slip0) * cut:
        slip = -1.0 if u_side < 0.5 else 1.0
    idx = minimum(maximum(idx + slip, 0.0), k - 1)
    # Range: mean depth in the box; noise ~ L^2; background mixes in when the box is cut.
    sigma_l = sigma_l0 + sigma_l_quad * dist * dist
    l_hat = dist * (1.0 + bias_cut * cut) + sigma_l * range_noise
    if z_depth:  # a z-depth, not converted to a distance: short by cos(phi)
        l_hat = l_hat * math.cos(phi)
    if bias_m:
        l_hat = l_hat + bias_m
    return maximum(l_hat, 0.05), -psi + width * (idx + 0.5), frac >= min_visible, cut


def _flat(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` broadcast to ``shape``, as a flat contiguous float64 array."""
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return np.ascontiguousarray(a).reshape(-1)


@jit
def _camera_rows(x, bearing_noise, range_noise, misclass, params, out) -> None:
    for i in range(x.shape[0]):
        l_hat, phi_hat, detected, cut = camera(
            x[i, 0], x[i, 2], bearing_noise[i], range_noise[i], misclass[i, 0], misclass[i, 1],
            params,
        )  # fmt: skip
        out[0, i] = l_hat
        out[1, i] = phi_hat
        out[2, i] = 1.0 if detected else 0.0
        out[3, i] = cut


@jit
def noisy_heading(heading: float, noise: float, sigma: float) -> float:
    """A heading as a sensor reads it: ``wrap(heading + sigma noise)`` (the formula of
    :func:`measure_headings`)."""
    return wrap(heading + sigma * noise)


@jit
def alpha_hat(theta_pred: float, theta_imu: float, phi_hat: float) -> float:
    """``wrap(theta_pred - theta_imu - phi_hat)`` (the formula of :func:`leader_bearing`)."""
    return wrap(theta_pred - theta_imu - phi_hat)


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
    sigma = (float(sensor.heading_noise_rad),)
    th_own = _elementwise(_noisy_heading_all, (heading_own, own_noise), sigma)
    th_pred = _elementwise(_noisy_heading_all, (heading_pred, pred_noise), sigma)
    return th_own, th_pred


def leader_bearing(theta_pred: np.ndarray, theta_imu: np.ndarray, phi_hat: np.ndarray):
    """alpha_hat = wrap(theta_pred - theta_imu - phi_hat) (docs/conventions.md §2 sign), for
    arrays that broadcast."""
    return _elementwise(_alpha_hat_all, (theta_pred, theta_imu, phi_hat))


def _elementwise(kernel, arrays, scalars=()):
    """``kernel(*flat arrays, *scalars, out)`` over the broadcast elements of ``arrays``:
    float64 of their broadcast shape (a numpy scalar for scalars)."""
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in arrays))
    out = np.empty(arrays[0].shape)
    kernel(*(np.ascontiguousarray(a).reshape(-1) for a in arrays), *scalars, out.reshape(-1))
    return out if out.ndim else out[()]


@jit
def _noisy_heading_all(heading, noise, sigma, out) -> None:
    for i in range(out.shape[0]):
        out[i] = noisy_heading(heading[i], noise[i], sigma)


@jit
def _alpha_hat_all(theta_pred, theta_imu, phi_hat, out) -> None:
    for i in range(out.shape[0]):
        out[i] = alpha_hat(theta_pred[i], theta_imu[i], phi_hat[i])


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
