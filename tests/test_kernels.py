"""The compiled kernels against straightforward numpy evaluations of the same formulas.

Each kernel's per-step output from given states must equal an independent numpy reference
written here from docs/conventions.md to 1e-12 (relative, absolute near zero; the two
references whose own rounding is larger say so). Whole
trajectories are not compared: the closed loop amplifies last-bit differences (the golden
test checks those bit for bit on the kernels' own arithmetic).
"""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import rng as draws
from lf_env.config import SENSOR_PRESETS, ControllerGains, SafeSetConfig, SensorConfig
from lf_env.controllers import formation_control
from lf_env.dynamics import f, g, integrate_unicycle
from lf_env.geometry import relative_state, wrap_angle
from lf_env.model import LeaderFollowerModel
from lf_env.safe_set import barriers_and_min, risk_group
from lf_env.sensors import measure_camera

D = 0.254
TOL = dict(rtol=1e-12, atol=1e-12)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture
def states(rng):
    n = 2000
    x = np.stack([rng.uniform(0.2, 4, n), rng.uniform(-4, 4, n), rng.uniform(-1.5, 1.5, n)], -1)
    return x, rng.normal(size=(n, 2)), rng.normal(size=(n, 3)) * [3, 3, 4]


def test_relative_state_and_wrap(states, rng):
    _, _, follower = states
    leader = rng.normal(size=follower.shape) * [3, 3, 4]
    c = follower[:, :2] + D * np.stack([np.cos(follower[:, 2]), np.sin(follower[:, 2])], -1)
    delta = leader[:, :2] - c
    beta = np.arctan2(delta[:, 1], delta[:, 0])
    want = np.stack(
        [np.linalg.norm(delta, axis=-1), _wrap(leader[:, 2] - beta), _wrap(beta - follower[:, 2])],
        -1,
    )
    np.testing.assert_allclose(relative_state(leader, follower, D), want, **TOL)
    angles = rng.normal(size=1000) * 30
    np.testing.assert_allclose(wrap_angle(angles), _wrap(angles), **TOL)


def test_unicycle_arcs(states):
    _, u, pose = states
    u[::5, 1] = 0.0  # straight lines: the series branch
    dt = 0.05
    th, v, w = pose[:, 2], u[:, 0], u[:, 1]
    straight = w == 0
    w_safe = np.where(straight, 1.0, w)
    arc_x = np.where(straight, v * dt * np.cos(th), v / w_safe * (np.sin(th + w * dt) - np.sin(th)))
    arc_y = np.where(straight, v * dt * np.sin(th), v / w_safe * (np.cos(th) - np.cos(th + w * dt)))
    want = np.stack([pose[:, 0] + arc_x, pose[:, 1] + arc_y, _wrap(th + w * dt)], -1)
    # The textbook arc cancels for small omega dt (the kernel's form does not): 1e-10 m.
    np.testing.assert_allclose(integrate_unicycle(pose, u, dt), want, rtol=1e-12, atol=1e-10)


def test_drift_input_matrix_controller_and_lie_derivatives(states, rng):
    x, u_lead, _ = states
    dist, alpha, phi = x[:, 0], x[:, 1], x[:, 2]
    v_l, w_l = u_lead[:, 0], u_lead[:, 1]
    f_ref = np.stack([np.cos(alpha) * v_l, w_l - np.sin(alpha) / dist * v_l,
                      np.sin(alpha) / dist * v_l], -1)  # fmt: skip
    g_ref = np.empty((len(x), 3, 2))
    g_ref[:, 0] = np.stack([-np.cos(phi), -D * np.sin(phi)], -1)
    g_ref[:, 1] = np.stack([-np.sin(phi) / dist, D * np.cos(phi) / dist], -1)
    g_ref[:, 2] = np.stack([np.sin(phi) / dist, -D * np.cos(phi) / dist - 1.0], -1)
    np.testing.assert_allclose(f(x, u_lead), f_ref, **TOL)
    np.testing.assert_allclose(g(x, D), g_ref, **TOL)

    setpoint = np.stack([rng.uniform(0.5, 2, len(x)), rng.uniform(-1, 1, len(x))], -1)
    gains = ControllerGains()
    rhs = (
        np.stack(
            [gains.k_l * (setpoint[:, 0] - dist), gains.k_alpha * _wrap(setpoint[:, 1] - alpha)], -1
        )
        - f_ref[:, :2]
    )
    want = np.linalg.solve(g_ref[:, :2], rhs[..., None])[..., 0]
    got = formation_control(x, u_lead, setpoint, D, gains)
    # The reference solves the 2x2 system by LU, the kernel by its closed-form inverse.
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)

    signs = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0], [0, 0, -1.0]])
    lf, lg = LeaderFollowerModel(D).lie_derivatives(x, u_lead)
    np.testing.assert_allclose(lf, np.einsum("lk,bk->bl", signs, f_ref), **TOL)
    np.testing.assert_allclose(lg, np.einsum("lk,bkm->blm", signs, g_ref), **TOL)


def test_barriers_groups_and_surrogate_camera(states, rng):
    x, _, _ = states
    s = SafeSetConfig()
    want = np.stack([x[:, 0] - s.d_min_m, s.d_max_m - x[:, 0], x[:, 2] + s.psi_max_rad,
                     s.psi_max_rad - x[:, 2]], -1)  # fmt: skip
    hb, h = barriers_and_min(x, s)
    np.testing.assert_allclose(hb, want, **TOL)
    np.testing.assert_array_equal(h, want.min(-1))
    tau = (0.1, 0.45)
    np.testing.assert_array_equal(risk_group(h, tau), np.searchsorted(tau, h, side="right"))

    bn, rn, mu = rng.normal(size=len(x)), rng.normal(size=len(x)), rng.uniform(size=(len(x), 2))
    for sensor in (SensorConfig(), SENSOR_PRESETS["paper"]):  # a distance; a z-depth
        l_hat, phi_hat, det, cut = measure_camera(x, bn, rn, mu, sensor, s)
        psi, dist = s.psi_max_rad, x[:, 0]
        half = np.arctan2(sensor.leader_half_width_m, dist)
        lo, hi = np.maximum(x[:, 2] - half, -psi), np.minimum(x[:, 2] + half, psi)
        frac = np.clip((hi - lo) / (2 * half), 0, 1)
        np.testing.assert_allclose(cut, 1 - frac, **TOL)
        np.testing.assert_array_equal(det, frac >= sensor.detect_min_visible)
        sigma_l = sensor.range_noise_m + sensor.range_noise_quad * dist**2
        want_l = dist * (1 + sensor.range_bias_cut * (1 - frac)) + sigma_l * rn
        want_l = want_l * (np.cos(x[:, 2]) if sensor.range_z_depth else 1.0)
        want_l = np.maximum(want_l + sensor.range_bias_m, 0.05)
        np.testing.assert_allclose(l_hat, want_l, **TOL)
        width = 2 * psi / sensor.num_bearing_bins
        assert np.allclose((phi_hat + psi) / width - 0.5, np.round((phi_hat + psi) / width - 0.5))


def test_counter_based_draws(rng):
    key = rng.integers(0, 2**63, size=500, dtype=np.uint64)
    mask = (1 << 64) - 1

    def mix(z: int) -> int:  # SplitMix64's finaliser, in Python integers
        z = (z + 0x9E3779B97F4A7C15) & mask
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        return z ^ (z >> 31)

    def unit(k: int, counter: int, stream: int, element: int) -> float:
        base = mix(k ^ (((stream + 1) * 0xD1B54A32D192ED03) & mask))
        base = mix((base + counter * 0x8CB92BA72F3D8DD7) & mask)
        bits = mix((base + element * 0xE7037ED1A0B428DB) & mask) >> 11
        return (bits + 0.5) / 2.0**53

    u = np.array([[unit(int(k), 7, 3, j + 1) for j in range(4)] for k in key])
    np.testing.assert_array_equal(draws.uniform(key, 7, 3, 4), u)
    # Box-Muller on uniforms 1..2 (radius) and 3..4 (angle).
    r = np.sqrt(-2 * np.log(u[:, :2]))
    want = np.concatenate([r * np.cos(2 * np.pi * u[:, 2:]), r * np.sin(2 * np.pi * u[:, 2:])], -1)
    np.testing.assert_allclose(draws.normal(key, 7, 3, 4), want, **TOL)
