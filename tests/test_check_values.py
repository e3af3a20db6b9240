"""``check_values=False``, the math functions' hot path: the same numbers as the checked call,
no value checks (NaN passes through), and the shape checks still in force."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env.config import ControllerGains, SafeSetConfig
from lf_env.controllers import formation_control
from lf_env.dynamics import f, g, integrate_unicycle, relative_dynamics, unicycle_velocity
from lf_env.geometry import follower_pose_from_relative, relative_state
from lf_env.safe_set import barrier_gradients, barriers

D, DT, SS, GAINS = 0.254, 0.05, SafeSetConfig(), ControllerGains()
FUNCTIONS = {
    "relative_state": (lambda a, b, **k: relative_state(a, b, D, **k), ["pose", "pose"]),
    "follower_pose_from_relative": (
        lambda a, b, **k: follower_pose_from_relative(a, b, D, **k),
        ["pose", "state"],
    ),
    "f": (f, ["state", "control"]),
    "g": (lambda x, **k: g(x, D, **k), ["state"]),
    "g_paper_row": (lambda x, **k: g(x, D, True, **k), ["state"]),
    "relative_dynamics": (
        lambda x, uf, ul, **k: relative_dynamics(x, uf, ul, D, **k),
        ["state", "control", "control"],
    ),
    "unicycle_velocity": (unicycle_velocity, ["pose", "control"]),
    "integrate_unicycle": (
        lambda p, u, **k: integrate_unicycle(p, u, DT, **k),
        ["pose", "control"],
    ),
    "barriers": (lambda x, **k: barriers(x, SS, **k), ["state"]),
    "barrier_gradients": (barrier_gradients, ["state"]),
    "formation_control": (
        lambda x, u, sp, **k: formation_control(x, u, sp, D, GAINS, **k),
        ["state", "control", "setpoint"],
    ),
}


def _draw(rng: np.random.Generator, kind: str, batch: tuple[int, ...]) -> np.ndarray:
    if kind == "state":
        return np.stack(
            [rng.uniform(0.1, 4.0, batch), rng.uniform(-7, 7, batch), rng.uniform(-7, 7, batch)],
            axis=-1,
        )
    if kind == "setpoint":
        return np.stack([rng.uniform(0.3, 3.0, batch), rng.uniform(-3, 3, batch)], axis=-1)
    size = 3 if kind == "pose" else 2
    # Include exact zeros of omega (the integrator's series branch).
    out = rng.normal(size=batch + (size,))
    out[..., -1] *= rng.random(batch) < 0.8
    return out


@pytest.mark.parametrize("name", FUNCTIONS)
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_unchecked_equals_checked(name, batch):
    fn, kinds = FUNCTIONS[name]
    rng = np.random.default_rng(abs(hash((name, batch))) % 2**32)
    args = [_draw(rng, k, batch) for k in kinds]
    np.testing.assert_array_equal(fn(*args, check_values=False), fn(*args))


@pytest.mark.parametrize("name", FUNCTIONS)
def test_unchecked_passes_nan_through(name):
    fn, kinds = FUNCTIONS[name]
    rng = np.random.default_rng(1)
    args = [_draw(rng, k, (4,)) for k in kinds]
    args[0][1] = np.nan
    with pytest.raises(ValueError, match="must be finite|must be > 0"):
        fn(*args)
    with np.errstate(invalid="ignore"):
        out = fn(*args, check_values=False)
    assert out.shape[0] == 4
    if name != "barrier_gradients":  # constant gradients: only the shape matters
        assert np.isnan(out[1]).any() and np.isfinite(np.delete(out, 1, axis=0)).all()


@pytest.mark.parametrize("name", FUNCTIONS)
def test_unchecked_still_checks_shapes(name):
    fn, kinds = FUNCTIONS[name]
    rng = np.random.default_rng(2)
    args = [_draw(rng, k, (4,)) for k in kinds]
    args[0] = args[0][..., :-1]
    with pytest.raises(ValueError, match=r"must have shape \[\.\.\., [23]\]"):
        fn(*args, check_values=False)
    if len(args) > 1:
        args = [_draw(rng, k, (4,)) for k in kinds]
        args[1] = _draw(rng, kinds[1], (3,))
        with pytest.raises(ValueError, match="must broadcast against each other"):
            fn(*args, check_values=False)
