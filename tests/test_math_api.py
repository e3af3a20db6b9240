"""The public math API over shapes, dtypes and bad inputs.

Every public function of lf_env.geometry, lf_env.dynamics, lf_env.safe_set, the
LeaderFollowerModel methods and the formation controller:

* takes zero or more leading axes: unbatched equals batched[0], batched equals looped, an
  unbatched argument broadcasts against a batched one;
* takes lists, ints and float32 and gives what float64 of the same values gives;
* is invariant under 2 pi shifts of every input angle, and wraps its output angles;
* raises ValueError naming the argument, the expected and the received shape or value for
  every validation branch (the model's methods check shapes only, by design).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lf_env.config import ControllerGains, RobotLimits, SafeSetConfig, WorldConfig
from lf_env.controllers import FormationController, formation_control
from lf_env.dynamics import f, g, integrate_unicycle, relative_dynamics, unicycle_velocity
from lf_env.geometry import follower_pose_from_relative, relative_state, wrap_angle
from lf_env.model import LeaderFollowerModel
from lf_env.safe_set import (
    barrier_gradients,
    barriers,
    is_safe,
    lipschitz_constants,
    min_barrier,
)

D = 0.254
DT = 0.05
SS = SafeSetConfig()
GAINS = ControllerGains()
MODEL = LeaderFollowerModel()
PAPER_MODEL = LeaderFollowerModel(paper_phi_row=True)
POLICY = FormationController()
TWO_PI = 2.0 * np.pi

# Per kind of argument: (float range, int range) of each column of the last axis, and the
# columns that are angles. Angles range over several turns: wrapping is part of the API.
_ANGLE = (-10.0, 10.0)
KINDS: dict[str, tuple[list[tuple[float, float]], list[tuple[int, int]], tuple[int, ...]]] = {
    "angle": ([_ANGLE], [(-9, 9)], (0,)),
    "state": ([(0.05, 5.0), _ANGLE, _ANGLE], [(1, 4), (-9, 9), (-9, 9)], (1, 2)),
    "pose": ([(-10.0, 10.0), (-10.0, 10.0), _ANGLE], [(-5, 5), (-5, 5), (-9, 9)], (2,)),
    "control": ([(-2.0, 2.0), (-3.0, 3.0)], [(-2, 2), (-3, 3)], ()),
    "setpoint": ([(0.3, 3.0), (-3.0, 3.0)], [(1, 3), (-3, 3)], (1,)),
    # OBS_FIELDS: x_hat (3), valid, heading_imu, heading_pred, u_pred (2), setpoint (2).
    "obs": (
        [(0.05, 5.0), _ANGLE, _ANGLE, (0.0, 1.0), _ANGLE, _ANGLE]
        + [(-2.0, 2.0), (-3.0, 3.0), (0.3, 3.0), (-3.0, 3.0)],
        [(1, 4), (-9, 9), (-9, 9), (0, 1), (-9, 9), (-9, 9), (-2, 2), (-3, 3), (1, 3), (-3, 3)],
        (1, 2, 4, 5, 9),
    ),
}

# Every public function: (callable, kinds of its array arguments, angle columns of its
# output's last axis or "all" for an output that is an angle array). Tuple outputs
# (min_barrier, lie_derivatives) are compared element by element.
CASES = {
    "wrap_angle": (wrap_angle, ["angle"], "all"),
    "relative_state": (lambda lp, fp: relative_state(lp, fp, D), ["pose", "pose"], (1, 2)),
    "follower_pose_from_relative": (
        lambda lp, x: follower_pose_from_relative(lp, x, D),
        ["pose", "state"],
        (2,),
    ),
    "f": (f, ["state", "control"], ()),
    "g": (lambda x: g(x, D), ["state"], ()),
    "g_paper_row": (lambda x: g(x, D, paper_phi_row=True), ["state"], ()),
    "relative_dynamics": (
        lambda x, uf, ul: relative_dynamics(x, uf, ul, D),
        ["state", "control", "control"],
        (),
    ),
    "unicycle_velocity": (unicycle_velocity, ["pose", "control"], ()),
    "integrate_unicycle": (lambda p, u: integrate_unicycle(p, u, DT), ["pose", "control"], (2,)),
    "barriers": (lambda x: barriers(x, SS), ["state"], ()),
    "barrier_gradients": (barrier_gradients, ["state"], ()),
    "min_barrier": (lambda x: min_barrier(x, SS), ["state"], ()),
    "is_safe": (lambda x: is_safe(x, SS), ["state"], ()),
    "formation_control": (
        lambda x, u, sp: formation_control(x, u, sp, D, GAINS),
        ["state", "control", "setpoint"],
        (),
    ),
    "model.f": (MODEL.f, ["state", "control"], ()),
    "model.g": (MODEL.g, ["state"], ()),
    "model.g_paper_row": (PAPER_MODEL.g, ["state"], ()),
    "model.barriers": (MODEL.barriers, ["state"], ()),
    "model.barrier_jacobian": (MODEL.barrier_jacobian, ["state"], ()),
    "model.lie_derivatives": (MODEL.lie_derivatives, ["state", "control"], ()),
    "model.barriers_and_lie_derivatives": (
        MODEL.barriers_and_lie_derivatives,
        ["state", "control"],
        (),
    ),
    "FormationController": (POLICY, ["obs"], ()),
}

BATCHES = st.sampled_from([(), (1,), (7,), (2, 3)])
DTYPES = st.sampled_from(["float64", "float32", "int", "list", "int_list"])
PROPERTY = settings(max_examples=25, deadline=None)


def _core(kind: str) -> tuple[int, ...]:
    return () if kind == "angle" else (len(KINDS[kind][0]),)


@st.composite
def _values(draw, kind: str, batch: tuple[int, ...], integer: bool) -> np.ndarray:
    """float64 values of one argument of shape ``batch + core``; integral if ``integer``."""
    floats, ints, _ = KINDS[kind]
    shape = batch + _core(kind)
    unit = draw(hnp.arrays(np.float64, shape, elements=st.floats(0.0, 1.0)))
    lo = np.array([r[0] for r in (ints if integer else floats)], dtype=float)
    hi = np.array([r[1] for r in (ints if integer else floats)], dtype=float)
    if kind == "angle":
        lo, hi = lo[0], hi[0]
    out = lo + (hi - lo) * unit
    return np.round(out) if integer else out


def _as(value: np.ndarray, dtype: str):
    if dtype == "list":
        return value.tolist()
    if dtype == "int_list":  # Python ints
        return value.astype(np.int64).tolist()
    return value.astype({"float64": np.float64, "float32": np.float32, "int": np.int64}[dtype])


def _parts(out) -> tuple[np.ndarray, ...]:
    return tuple(np.asarray(o) for o in out) if isinstance(out, tuple) else (np.asarray(out),)


def _assert_same(got, want) -> None:
    got, want = _parts(got), _parts(want)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def _at(out, idx: tuple[int, ...]):
    return tuple(o[idx] for o in out) if isinstance(out, tuple) else np.asarray(out)[idx]


# ------------------------------------------------------------- shapes and dtypes
@pytest.mark.parametrize("name", CASES)
@PROPERTY
@given(data=st.data())
def test_batched_equals_looped_for_every_dtype(name, data):
    fn, kinds, _ = CASES[name]
    batch = data.draw(BATCHES, label="batch")
    dtype = data.draw(DTYPES, label="dtype")
    integer = dtype in ("int", "int_list")
    values = [data.draw(_values(k, batch, integer), label=k) for k in kinds]
    if dtype == "float32":  # compare with float64 of the very values passed
        values = [v.astype(np.float32).astype(np.float64) for v in values]
    out = fn(*[_as(v, dtype) for v in values])
    _assert_same(out, fn(*values))
    for part in _parts(out):
        assert part.dtype in (np.float64, np.bool_, np.intp)
    for idx in np.ndindex(*batch):
        # One element as its own unbatched argument (a list or a 0-d/1-d array).
        single = [_as(np.asarray(v[idx]), dtype) for v in values]
        _assert_same(fn(*single), _at(out, idx))
    if batch == ():
        _assert_same(out, _at(fn(*[v[None] for v in values]), 0))


MULTI = [name for name, (_, kinds, _) in CASES.items() if len(kinds) > 1]


@pytest.mark.parametrize("name", MULTI)
@PROPERTY
@given(data=st.data())
def test_an_unbatched_argument_broadcasts(name, data):
    fn, kinds, _ = CASES[name]
    batch = data.draw(st.sampled_from([(1,), (7,), (2, 3)]), label="batch")
    lone = data.draw(st.integers(0, len(kinds) - 1), label="unbatched argument")
    values = [
        data.draw(_values(k, () if i == lone else batch, False), label=k)
        for i, k in enumerate(kinds)
    ]
    full = [
        np.broadcast_to(v, batch + _core(k)) if i == lone else v
        for i, (k, v) in enumerate(zip(kinds, values, strict=True))
    ]
    _assert_same(fn(*values), fn(*full))


def test_lipschitz_constants():
    np.testing.assert_array_equal(lipschitz_constants(), np.ones(4))


def test_zero_worlds():
    """A batch of no states is a batch too."""
    x, u, p = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3))
    assert relative_dynamics(x, u, u, D).shape == (0, 3)
    assert g(x, D).shape == (0, 3, 2)
    assert barriers(x, SS).shape == (0, 4)
    assert relative_state(p, p, D).shape == (0, 3)
    assert formation_control(x, u, u, D, GAINS).shape == (0, 2)
    assert MODEL.lie_derivatives(x, u)[1].shape == (0, 4, 2)


def test_named_bugs_of_the_issue():
    """g and relative_dynamics of one state of shape (3,); barriers of phi = 0.1 + 2 pi."""
    x, u = np.array([1.5, 0.2, -0.3]), np.array([0.5, 0.1])
    np.testing.assert_array_equal(g(x, D), g(x[None], D)[0])
    np.testing.assert_array_equal(
        relative_dynamics(x, u, u, D), relative_dynamics(x[None], u[None], u[None], D)[0]
    )
    wrapped = [1.5, 0.0, 0.1 + TWO_PI]
    np.testing.assert_allclose(barriers(wrapped, SS), barriers([1.5, 0.0, 0.1], SS), atol=1e-12)
    assert is_safe(wrapped, SS)
    assert MODEL.barriers(np.array([wrapped])).min() > 0.0


# --------------------------------------------------------------------- angles
def _angle_close(a: np.ndarray, b: np.ndarray) -> None:
    np.testing.assert_allclose(wrap_angle(a - b), 0.0, atol=1e-9)


def _near_cut(values, kinds) -> bool:
    """An angle within 1e-6 of +-pi (mod 2 pi): shifting it may cross the wrap's cut."""
    for v, k in zip(values, kinds, strict=True):
        cols = KINDS[k][2]
        ang = v if k == "angle" else v[..., list(cols)]
        if np.size(ang) and np.any(np.abs(np.abs(wrap_angle(ang)) - np.pi) < 1e-6):
            return True
    return False


@pytest.mark.parametrize("name", CASES)
@PROPERTY
@given(data=st.data())
def test_input_angles_are_wrapped(name, data):
    """Shifting every input angle by 2 pi k changes nothing (output angles modulo 2 pi)."""
    fn, kinds, out_angles = CASES[name]
    batch = data.draw(st.sampled_from([(), (7,)]), label="batch")
    values = [data.draw(_values(k, batch, False), label=k) for k in kinds]
    assume(not _near_cut(values, kinds))
    turns = data.draw(st.integers(-3, 3).filter(bool), label="turns")
    shifted = []
    for v, k in zip(values, kinds, strict=True):
        v = v.copy()
        cols = KINDS[k][2]
        if k == "angle":
            v = v + TWO_PI * turns
        elif cols:
            v[..., list(cols)] += TWO_PI * turns
        shifted.append(v)
    got, want = _parts(fn(*shifted)), _parts(fn(*values))
    for a, b in zip(got, want, strict=True):
        if out_angles == "all":
            _angle_close(a, b)
        elif a.dtype != np.float64:  # argmin, is_safe: away from ties and the boundary
            h = barriers(values[0], SS)
            gaps = np.abs(h[..., :, None] - h[..., None, :]) + np.eye(4)
            assume(np.all(np.abs(h) > 1e-9) and np.all(gaps > 1e-9))
            np.testing.assert_array_equal(a, b)
        else:
            rest = [c for c in range(a.shape[-1]) if c not in out_angles] if a.ndim else []
            if out_angles:
                _angle_close(a[..., list(out_angles)], b[..., list(out_angles)])
                a, b = a[..., rest], b[..., rest]
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", [n for n, (_, _, out) in CASES.items() if out])
@PROPERTY
@given(data=st.data())
def test_output_angles_are_in_range(name, data):
    fn, kinds, out_angles = CASES[name]
    values = [data.draw(_values(k, (7,), False), label=k) for k in kinds]
    out = np.asarray(fn(*values))
    ang = out if out_angles == "all" else out[..., list(out_angles)]
    # [-pi, pi) up to one rounding error at the lower end (see wrap_angle).
    assert np.all(ang >= -np.pi - 1e-15) and np.all(ang < np.pi)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_wrap_angle_is_congruent_and_in_range(angle):
    w = float(wrap_angle(angle))
    assert -np.pi - 1e-15 <= w < np.pi
    turns = (angle - w) / TWO_PI
    assert abs(turns - round(turns)) < 1e-9 * max(1.0, abs(angle))


def test_wrap_angle_passes_nan_through():
    """The documented exception: an elementwise map on angles, NaN marks a missing value."""
    with np.errstate(invalid="ignore"):
        out = wrap_angle([np.nan, np.inf, 0.5])
    assert np.isnan(out[:2]).all() and out[2] == 0.5


# ----------------------------------------------------------------- validation
# (public function, its array arguments as (name, kind)) for the value-checking functions.
CHECKED = {
    "relative_state": (
        lambda lp, fp: relative_state(lp, fp, D),
        [("leader_pose", "pose"), ("follower_pose", "pose")],
    ),
    "follower_pose_from_relative": (
        lambda lp, x: follower_pose_from_relative(lp, x, D),
        [("leader_pose", "pose"), ("x", "state")],
    ),
    "f": (f, [("x", "state"), ("u_leader", "control")]),
    "g": (lambda x: g(x, D), [("x", "state")]),
    "relative_dynamics": (
        lambda x, uf, ul: relative_dynamics(x, uf, ul, D),
        [("x", "state"), ("u_follower", "control"), ("u_leader", "control")],
    ),
    "unicycle_velocity": (unicycle_velocity, [("pose", "pose"), ("u", "control")]),
    "integrate_unicycle": (
        lambda p, u: integrate_unicycle(p, u, DT),
        [("pose", "pose"), ("u", "control")],
    ),
    "barriers": (lambda x: barriers(x, SS), [("x", "state")]),
    "barrier_gradients": (barrier_gradients, [("x", "state")]),
    "min_barrier": (lambda x: min_barrier(x, SS), [("x", "state")]),
    "is_safe": (lambda x: is_safe(x, SS), [("x", "state")]),
    "formation_control": (
        lambda x, u, sp: formation_control(x, u, sp, D, GAINS),
        [("x", "state"), ("u_pred", "control"), ("setpoint", "setpoint")],
    ),
}
# (callable, array arguments) of the model's methods: shapes checked, values not.
MODEL_METHODS = {
    "model.f": (MODEL.f, [("x", "state"), ("u_lead", "control")]),
    "model.g": (MODEL.g, [("x", "state")]),
    "model.barriers": (MODEL.barriers, [("x", "state")]),
    "model.barrier_jacobian": (MODEL.barrier_jacobian, [("x", "state")]),
    "model.lie_derivatives": (MODEL.lie_derivatives, [("x", "state"), ("u_lead", "control")]),
    "model.barriers_and_lie_derivatives": (
        MODEL.barriers_and_lie_derivatives,
        [("x", "state"), ("u_lead", "control")],
    ),
    "FormationController": (POLICY, [("obs", "obs")]),
}
ALL_SHAPED = {**CHECKED, **MODEL_METHODS}
_VALID = {
    "state": [1.5, 0.2, -0.3],
    "pose": [0.4, -0.2, 0.3],
    "control": [0.5, 0.1],
    "setpoint": [1.2, 0.1],
    "obs": [1.5, 0.2, -0.3, 1.0, 0.1, 0.2, 0.5, 0.1, 1.2, 0.1],
}


def _each_argument(cases, kinds=None):
    """pytest params ``(fn, args, i)`` for every array argument i of every case."""
    return [
        pytest.param(fn, args, i, id=f"{case}-{args[i][0]}")
        for case, (fn, args) in cases.items()
        for i in range(len(args))
        if kinds is None or args[i][1] in kinds
    ]


def _call(fn, args, i, bad):
    """Call ``fn`` with valid arguments [B=4] except argument ``i``, which is ``bad``."""
    values = [np.tile(_VALID[kind], (4, 1)) for _, kind in args]
    values[i] = bad
    return fn(*values)


@pytest.mark.parametrize(("fn", "args", "i"), _each_argument(ALL_SHAPED))
def test_wrong_last_axis_names_argument_expected_and_received(fn, args, i):
    name, kind = args[i]
    size = len(_VALID[kind])
    expected = rf"{name} must have shape \[\.\.\., {size}\]"
    for bad in (np.ones((4, size + 1)), np.ones((4, size - 1)), np.ones(size + 1), np.ones(())):
        with pytest.raises(ValueError, match=rf"{expected}.*got shape {re.escape(str(bad.shape))}"):
            _call(fn, args, i, bad)


@pytest.mark.parametrize(("fn", "args", "i"), _each_argument(ALL_SHAPED))
def test_non_numeric_arrays_are_rejected(fn, args, i):
    name, kind = args[i]
    good = np.array(_VALID[kind])
    for bad in (good.astype(str), good.astype(complex), good > 0, good.astype(object)):
        with pytest.raises(ValueError, match=rf"{name} must hold real numbers.*got dtype"):
            _call(fn, args, i, bad)
    with pytest.raises(ValueError, match=rf"{name} must be a real array of shape"):
        _call(fn, args, i, [[1.0, 2.0, 3.0], [1.0]])


@pytest.mark.parametrize("name", [n for n, (_, args) in ALL_SHAPED.items() if len(args) > 1])
def test_leading_axes_that_do_not_broadcast(name):
    fn, args = ALL_SHAPED[name]
    values = [np.tile(_VALID[kind], (4 + k, 1)) for k, (_, kind) in enumerate(args)]
    got = rf"{args[0][0]} \(4, {len(_VALID[args[0][1]])}\), {args[1][0]} \(5, "
    with pytest.raises(ValueError, match=rf"must broadcast against each other, got shapes {got}"):
        fn(*values)


@pytest.mark.parametrize(("fn", "args", "i"), _each_argument(CHECKED))
def test_nan_and_inf_are_rejected_with_their_index(fn, args, i):
    """In every column: relative_state, follower_pose_from_relative and integrate_unicycle
    find them through their result (every entry reaches it), the others directly."""
    name, kind = args[i]
    for col in range(len(_VALID[kind])):
        for value, shown in ((np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf")):
            bad = np.tile(_VALID[kind], (4, 1))
            bad[2, col] = value
            with pytest.raises(
                ValueError, match=rf"{name} must be finite, got {shown} at index \(2, {col}\)"
            ):
                _call(fn, args, i, bad)


def test_overflow_of_finite_arguments_is_not_an_error():
    """Huge but finite poses are valid input; an infinite distance is numpy's honest answer."""
    with np.errstate(over="ignore"):
        x = relative_state([1e308, 0.0, 0.0], [-1e308, 0.0, 0.0], D)
    assert x[0] == np.inf


@pytest.mark.parametrize(("fn", "args", "i"), _each_argument(CHECKED, ("state", "setpoint")))
def test_non_positive_distance_is_rejected(fn, args, i):
    name, kind = args[i]
    what = "L, m" if kind == "state" else "L_d, m"
    for value in (0.0, -1.0):
        bad = np.tile(_VALID[kind], (4, 1))
        bad[3, 0] = value
        with pytest.raises(
            ValueError,
            match=rf"{name}\[\.\.\., 0\] \({what}\) must be > 0, got {value} at index \(3,\)",
        ):
            _call(fn, args, i, bad)


OFFSET_FUNCTIONS = {
    "relative_state": lambda d: relative_state(_VALID["pose"], [0.0, 0.0, 0.0], d),
    "follower_pose_from_relative": lambda d: follower_pose_from_relative(
        _VALID["pose"], _VALID["state"], d
    ),
    "g": lambda d: g(_VALID["state"], d),
    "relative_dynamics": lambda d: relative_dynamics(
        _VALID["state"], _VALID["control"], _VALID["control"], d
    ),
    "formation_control": lambda d: formation_control(
        _VALID["state"], _VALID["control"], _VALID["setpoint"], d, GAINS
    ),
    "LeaderFollowerModel": LeaderFollowerModel,
    "FormationController": FormationController,
}


@pytest.mark.parametrize("name", OFFSET_FUNCTIONS)
@pytest.mark.parametrize("offset", [0.0, -0.254, np.nan, np.inf, "0.254", True, [0.254], None])
def test_bad_camera_offset(name, offset):
    with pytest.raises(ValueError, match=r"camera_offset_m must be a finite number > 0, got "):
        OFFSET_FUNCTIONS[name](offset)


def test_offset_of_any_real_type_is_accepted():
    ref = g(_VALID["state"], D)
    for d in (np.float32(D), np.float64(D), np.array(D)):
        np.testing.assert_allclose(g(_VALID["state"], d), ref, rtol=1e-7)
    np.testing.assert_array_equal(g(_VALID["state"], 1), g(_VALID["state"], 1.0))


@pytest.mark.parametrize("dt_s", [0.0, -0.05, np.nan, np.inf, "0.05"])
def test_bad_time_step(dt_s):
    with pytest.raises(ValueError, match=r"dt_s must be a finite number > 0, got "):
        integrate_unicycle(_VALID["pose"], _VALID["control"], dt_s)


def test_leader_at_the_camera_is_rejected():
    follower = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, np.pi / 2]])
    leader = follower + [[D, 0.0, 0.3], [0.0, 0.0, 0.0]]
    leader[1, 1] += 1.0  # the second leader is 1 m ahead of the centre, 0.746 m from the camera
    with pytest.raises(
        ValueError, match=r"leader's centre is at the follower's camera at index \(0,\)"
    ):
        relative_state(leader, follower, D)


def test_wrong_config_types_and_flags():
    with pytest.raises(ValueError, match=r"safe_set must be a SafeSetConfig, got \{"):
        barriers(_VALID["state"], {"d_min_m": 0.3})
    with pytest.raises(ValueError, match="safe_set must be a SafeSetConfig"):
        min_barrier(_VALID["state"], None)
    with pytest.raises(ValueError, match="gains must be a ControllerGains, got"):
        formation_control(_VALID["state"], _VALID["control"], _VALID["setpoint"], D, (3.0, 1.85))
    with pytest.raises(ValueError, match="paper_phi_row must be a bool .*got 1"):
        g(_VALID["state"], D, paper_phi_row=1)
    with pytest.raises(ValueError, match="paper_phi_row must be a bool"):
        relative_dynamics(_VALID["state"], [0, 0], [0, 0], D, paper_phi_row="yes")
    with pytest.raises(ValueError, match="safe_set_config must be a SafeSetConfig"):
        LeaderFollowerModel(safe_set_config=RobotLimits())
    with pytest.raises(ValueError, match="limits must be a RobotLimits"):
        LeaderFollowerModel(limits=SafeSetConfig())
    with pytest.raises(ValueError, match="paper_phi_row must be a bool"):
        LeaderFollowerModel(paper_phi_row=None)
    with pytest.raises(ValueError, match="config must be a WorldConfig"):
        LeaderFollowerModel.from_config(SafeSetConfig())
    with pytest.raises(ValueError, match="gains must be a ControllerGains"):
        FormationController(gains={"k_l": 3.0})
    assert LeaderFollowerModel.from_config(WorldConfig()).camera_offset_m == D


def test_model_checks_shapes_but_passes_bad_values_through():
    """The documented choice: the shield's hot path never raises on values (it reports)."""
    x = np.array([[1.5, 0.0, 0.1], [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    u = np.tile([0.5, 0.1], (4, 1))
    obs = np.tile(_VALID["obs"], (2, 1))
    obs[1, 0] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        lf, lg = MODEL.lie_derivatives(x, u)
        h = MODEL.barriers(x)
        fx, gx = MODEL.f(x, u), MODEL.g(x)
    assert np.all(np.isfinite(lf[0])) and np.all(np.isfinite(lg[0]))
    assert np.isnan(lf[1]).any()
    # L <= 0 is no state of this model: NaN rows, which the shield reports as bad input.
    for arr in (lf, lg, fx, gx):
        assert np.isnan(arr[2:]).all() and np.isfinite(arr[0]).all()
    assert np.isnan(h[1]).any()
    np.testing.assert_allclose(h[3], [-1.3, 4.0, 0.76, 0.76])
    np.testing.assert_array_equal(MODEL.barrier_jacobian(x), barrier_gradients(np.ones((4, 3))))
    # The policy is no hot path of the shield: it checks its observations like every
    # public function (lf_env's envs never give it a NaN estimate).
    assert np.isfinite(POLICY(obs[0])).all()
    with pytest.raises(ValueError, match=r"obs must be finite, got nan at index \(1, 0\)"):
        POLICY(obs)


def test_shield_still_reports_bad_estimates_instead_of_raising():
    from safety_filters import ConformalCBFShield

    shield = ConformalCBFShield(MODEL)
    x = np.array([[1.5, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    u = np.tile([0.5, 0.0], (4, 1))
    actions, report = shield.filter(x, u, u)
    assert report.fallback_names() == ["none"] + ["bad_input"] * 3
    np.testing.assert_array_equal(actions[1:], 0.0)
