"""The shield as Gymnasium, native vector and PettingZoo parallel wrappers, and the shield of a
method (:func:`make_shield`).

A wrapper filters the policy's (nominal) action with a
:class:`~safety_filters.shield.ConformalCBFShield`, executes the filtered action and puts the
shield's report into info as flat numeric entries (:data:`REPORT_KEYS`, each prefixed with
``"shield_"``), after every reset and step. It reads only documented info keys and env
attributes (:class:`SafetyFilterWrapper`); safety_filters does not import the environment's
package.
"""

from __future__ import annotations

import copy
import inspect
import os
import warnings
from collections.abc import Callable
from dataclasses import replace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec, WrapperSpec
from pettingzoo.utils.wrappers import BaseParallelWrapper

from safety_filters.cbf import ControlAffineModel
from safety_filters.conformal import ConformalWarning, MarginSource, ZeroMargin, load_calibration
from safety_filters.conformal.world import check_same_world
from safety_filters.methods import Method, check_calibration, get_method
from safety_filters.shield import FALLBACK_ACTIONS, FALLBACKS, ConformalCBFShield

__all__ = [
    "PREFIX",
    "REPORT_KEYS",
    "ParallelSafetyFilterWrapper",
    "SafetyFilterWrapper",
    "VectorSafetyFilterWrapper",
    "make_shield",
]

#: The prefix of the report's info keys.
PREFIX = "shield_"
#: The :class:`~safety_filters.shield.ShieldReport` fields a wrapper puts in info.
_REPORT_FIELDS = (
    "feasible", "fallback", "fallback_action", "margin", "barrier_margin", "risk",
    "risk_group", "h_tilde", "active", "intervention", "relaxation", "estimate_held", "u_nom",
)  # fmt: skip
#: The report's info keys after every reset and step (without the prefix): the fields above,
#: ``action`` (the executed action, physical units), ``certified`` and ``union_bound`` (the
#: calibration's closed-loop certificate, False and 0.0 without one). Optional:
#: ``u_nom_normalized`` and ``action_normalized`` over an env with normalised actions,
#: ``solve_time_s`` with ``report_timing=True``.
REPORT_KEYS = (*_REPORT_FIELDS, "action", "certified", "union_bound")


def make_shield(
    method: str,
    model: ControlAffineModel,
    calibration: MarginSource | None = None,
    **shield_kwargs: Any,
) -> ConformalCBFShield | None:
    """The shield of a method (``None`` for ``"no_filter"``).

    Args:
        method: A name of :data:`safety_filters.methods.METHODS`.
        model: The control-affine model.
        calibration: The margin source the method needs (checked).
        **shield_kwargs: Passed to :class:`ConformalCBFShield` (``cbf_gain``, ``backend``...).

    Raises:
        ValueError: for an unknown method or a calibration of the wrong kind.
        TypeError: for an unknown shield argument.
    """
    spec = get_method(method)
    check_calibration(spec, calibration)
    _check_shield_kwargs(spec, shield_kwargs)
    if spec.filter == "none":
        return None
    margin = ZeroMargin() if calibration is None else calibration
    return ConformalCBFShield(model, margin, **shield_kwargs)


#: The keyword arguments of the shield a wrapper passes on (its model and margin aside).
_SHIELD_KWARGS = tuple(inspect.signature(ConformalCBFShield).parameters)[2:]


def _check_shield_kwargs(method: Method, shield_kwargs: dict) -> None:
    unknown = sorted(set(shield_kwargs) - set(_SHIELD_KWARGS))
    if unknown:
        raise TypeError(
            f"unexpected keyword arguments {unknown}: no such shield arguments; the shield "
            f"takes {list(_SHIELD_KWARGS)}"
        )
    if method.filter == "none" and shield_kwargs:
        raise ValueError(
            f"method {method.name!r} has no shield, so the shield arguments "
            f"{sorted(shield_kwargs)} would be ignored; do not pass them"
        )


def _check_method(method: str, calibration: Any) -> Method:
    """The method of a wrapper that shields one policy."""
    spec = get_method(method)
    if isinstance(calibration, dict):
        raise ValueError(
            "a dict of calibrations (one per agent) is for ParallelSafetyFilterWrapper; "
            "this wrapper shields one policy: pass one calibration"
        )
    return spec


def _thresholds_of(calibration: Any) -> tuple[float, ...]:
    """The risk thresholds a calibration's groups are defined by (() for none)."""
    for attr in ("thresholds", "calibration_thresholds_"):
        value = getattr(calibration, attr, None)
        if value is not None and len(value):
            return tuple(float(t) for t in value)
    return ()


def _check_thresholds(env: Any, calibrations: list, check: bool) -> None:
    """Each calibration's thresholds equal the env's ``risk_thresholds`` (if ``check``)."""
    if not isinstance(check, bool):
        raise ValueError(f"check_thresholds must be True or False, got {check!r}")
    if not check:
        return
    for calibration in calibrations:
        own = _thresholds_of(calibration)
        if not own:
            continue  # a margin that does not depend on the groups
        expected = getattr(getattr(env, "unwrapped", env), "risk_thresholds", None)
        if expected is None:
            raise ValueError(
                f"the calibration's risk thresholds {list(own)} cannot be checked: "
                f"{type(env).__name__} has no risk_thresholds attribute. Pass "
                "check_thresholds=False to use the calibration unchecked"
            )
        want = tuple(float(t) for t in expected)
        if len(own) != len(want) or not np.allclose(own, want, rtol=0.0, atol=1e-12):
            raise ValueError(
                f"the calibration's risk thresholds {list(own)} differ from the env's "
                f"risk_thresholds {list(want)}, so its groups are not the env's; recalibrate, "
                "or pass check_thresholds=False to use it anyway"
            )


def _check_world(env: Any, calibrations: list[tuple[str | None, Any]], check: bool) -> None:
    """Each calibration that records its world (``world_``) was fitted in the env's world
    (``world_fingerprint``), if ``check``; else warn that it goes unchecked.

    ``calibrations``: ``(agent, calibration)`` pairs (agent None for one policy).
    """
    if not isinstance(check, bool):
        raise ValueError(f"check_world must be True or False, got {check!r}")
    recorded = [(a, c) for a, c in calibrations if getattr(c, "world_", None) is not None]
    if not recorded:
        return  # nothing to check: no margin, or a calibration made without its world
    if not check:
        warnings.warn(
            "check_world=False: the world the calibration was fitted in is not checked "
            "against the env's; its margins cover the errors of that world only",
            ConformalWarning,
            stacklevel=3,
        )
        return
    target = getattr(env, "unwrapped", env)
    env_world = getattr(target, "world_fingerprint", None)
    if env_world is None:
        raise ValueError(
            f"the calibration records the world it was fitted in, which cannot be checked: "
            f"{type(target).__name__} has no world_fingerprint attribute. Pass "
            "check_world=False to use the calibration unchecked"
        )
    for agent, calibration in recorded:
        where = "the env's" if agent is None else f"the env's (agent {agent!r})"
        check_same_world(
            calibration, env_world, where=where,
            remedy="calibrate on runs of this env, or pass check_world=False to use it anyway",
        )  # fmt: skip


def _model_of(env: Any, model: ControlAffineModel | None) -> ControlAffineModel:
    if model is not None:
        return model
    found = getattr(getattr(env, "unwrapped", env), "control_affine_model", None)
    if found is None:
        raise ValueError(
            f"{type(env).__name__} has no control_affine_model attribute; pass model=... "
            "(an object with f, g, barriers, barrier_jacobian, lipschitz, u_min, u_max)"
        )
    return found


def _action_check(env: Any, space: gym.spaces.Box, shape: tuple, *agent: str) -> Callable:
    """The check of a nominal action: the env's own (``check_action``), else the space's.

    Either returns the action as a float array of ``shape`` (NaN allowed: the shield answers
    it) or raises ValueError; neither reshapes. Picklable, as the wrappers are.
    """
    target = getattr(env, "unwrapped", env)
    if callable(getattr(target, "check_action", None)):
        return _EnvCheck(target, agent)
    return _SpaceCheck(space, shape, agent)


class _EnvCheck:
    """The env's own ``check_action`` (of one agent, for a PettingZoo env)."""

    def __init__(self, env: Any, agent: tuple[str, ...]) -> None:
        self.env, self.agent = env, agent

    def __call__(self, action: Any) -> np.ndarray:
        return self.env.check_action(*self.agent, action)


class _SpaceCheck:
    """Real numbers of the action space's shape."""

    def __init__(self, space: gym.spaces.Box, shape: tuple, agent: tuple[str, ...]) -> None:
        self.space, self.shape, self.agent = space, shape, agent

    def __call__(self, action: Any) -> np.ndarray:
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError):
            arr = np.asarray(None)
        if arr.shape != self.shape or arr.dtype.kind not in "iuf":
            whose = f" of {self.agent[0]}" if self.agent else ""
            raise ValueError(
                f"the action{whose} must be real numbers of shape {self.shape} (the action "
                f"space {self.space}), got {action!r}"
            )
        return arr.astype(float, copy=False)


def _read(info: dict, truth: bool, batch: int | None):
    """x (estimate or truth), u_pred, valid, since, broadcast age from an info dict (arrays
    if batched)."""
    state_key = "x_true" if truth else "x_hat"
    for key in (state_key, "u_pred"):
        if key not in info:
            raise KeyError(
                f"the safety filter reads info[{key!r}], which the environment did not "
                f"provide; available keys: {sorted(info)}"
            )
    x = np.asarray(info[state_key], dtype=float)
    u_pred = np.asarray(info["u_pred"], dtype=float)
    shape = () if batch is None else (batch,)
    if truth:
        valid = np.ones(shape, bool)
        since = np.zeros(shape, int)
    else:
        valid = np.asarray(info.get("estimate_valid", np.ones(shape, bool)), bool)
        since = np.asarray(info.get("steps_since_detection", np.zeros(shape, int)))
    age = np.asarray(info.get("broadcast_age_steps", np.zeros(shape, int)))
    if batch is None:
        return x[None], u_pred[None], valid.reshape(1), since.reshape(1), age.reshape(1)
    return x, u_pred, valid, since, age


def _required_info(env: Any, truth: bool) -> None:
    """Refuse, at construction, an env that declares info without the keys the filter reads
    (``info_keys``; an env without the attribute is checked at its first step)."""
    declared = getattr(getattr(env, "unwrapped", env), "info_keys", None)
    if declared is None:
        return
    missing = [k for k in ("x_true" if truth else "x_hat", "u_pred") if k not in declared]
    if missing:
        raise ValueError(
            f"{type(getattr(env, 'unwrapped', env)).__name__} cannot be shielded: the safety "
            f"filter reads info{missing}, which its info does not have (its info_keys: "
            f"{sorted(declared)}); an env without a state estimate has nothing to filter on"
        )


def _calibration(calibration: Any) -> Any:
    """A calibration object, loaded when given as a path to a calibration file."""
    if isinstance(calibration, (str, os.PathLike)):
        return load_calibration(calibration)
    return calibration


class _Units:
    """The env's action units: physical, or normalised to [-1, 1] over the model's box."""

    def __init__(self, env: Any, model: ControlAffineModel) -> None:
        self.normalized = bool(getattr(getattr(env, "unwrapped", env), "normalize_actions", False))
        self.low = np.asarray(model.u_min, dtype=float)
        self.half = 0.5 * (np.asarray(model.u_max, dtype=float) - self.low)

    def physical(self, action: np.ndarray) -> np.ndarray:
        return self.low + (action + 1.0) * self.half if self.normalized else action

    def of_env(self, u: np.ndarray) -> np.ndarray:
        return (u - self.low) / self.half - 1.0 if self.normalized else u


class _Filter:
    """One shielded policy: its method's shield (or none), the check of its actions, the
    report's info entries and the state a shield keeps per episode (the last safe action).
    """

    def __init__(
        self, spec: Method, model, calibration, shield_kwargs: dict, check_action, units: _Units,
        report_timing: bool,
    ) -> None:  # fmt: skip
        self.spec = spec
        self.method = spec.name
        self.shield = make_shield(self.method, model, calibration, **shield_kwargs)
        # no_filter filters nothing; its report still reads the estimate (no margin).
        self._assessor = self.shield or ConformalCBFShield(model, ZeroMargin(), cbf_gain=1.0)
        self.check_action = check_action
        self.units = units
        self.report_timing = report_timing
        self.lipschitz = np.asarray(model.lipschitz, dtype=float)
        certificate = getattr(calibration, "certificate_", None)
        matches = getattr(certificate, "matches", None)
        self.certified = np.bool_(
            certificate is not None
            and bool(certificate.certified)
            and (not callable(matches) or matches(calibration))
        )
        self.union_bound = np.float64(certificate.union_bound if self.certified else 0.0)
        self.last_safe: np.ndarray | None = None
        # The last safe action is kept only for a shield that may hold it.
        choices = () if self.shield is None else self.shield.fallback.values()
        self._holds = any(c == "hold" for c in choices)
        self._constant: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, info: dict, action: Any, batch: int | None):
        """The action to execute (the env's units; ``[m]``, or ``[B, m]`` if batched) and
        the report's info entries (None for ``no_filter``, whose action passes unchanged
        and is reported by :meth:`passed`)."""
        if self.shield is None:
            return action, None
        u_nom = self.units.physical(self.check_action(action))
        x, u_pred, valid, since, age = _read(info, self.spec.uses_truth, batch)
        u_nom = u_nom[None] if batch is None else u_nom
        if self._holds and (self.last_safe is None or self.last_safe.shape != u_nom.shape):
            self.last_safe = np.full(u_nom.shape, np.nan)
        u, report = self.shield.filter(
            x, u_nom, u_pred, estimate_valid=valid, steps_since_valid=since,
            broadcast_age=age, last_safe=self.last_safe,
        )  # fmt: skip
        if self._holds:
            self.last_safe = np.where(report.feasible[:, None], u, self.last_safe)
        entries = self.entries(report, u, batch)
        u_env = self.units.of_env(u)
        return (u_env[0] if batch is None else u_env), entries

    def passed(self, info: dict, action: Any, batch: int | None) -> dict[str, Any]:
        """The report of ``no_filter`` for an action the env accepted as it was."""
        u = np.asarray(action, dtype=float)
        u_phys = self.units.physical(u)
        report = self.assess(info, batch)
        u2 = u_phys[None] if batch is None else u_phys
        return self.entries(replace(report, u_nom=u2), u2, batch)

    def assess(self, info: dict, batch: int | None):
        """The shield's report of an observation nothing was filtered on yet."""
        x, u_pred, valid, since, age = _read(info, self.spec.uses_truth, batch)
        return self._assessor.assess(
            x, u_pred, estimate_valid=valid, steps_since_valid=since, broadcast_age=age
        )

    def reset(self, info: dict, batch: int | None, rows: np.ndarray | None = None):
        """The report entries after a reset of ``rows`` (default all): nothing filtered, no
        safe action to hold yet."""
        if self.last_safe is not None:
            if rows is None:
                self.last_safe[:] = np.nan
            else:
                self.last_safe[rows] = np.nan
        report = self.assess(info, batch)
        return self.entries(report, report.u_nom, batch)

    def entries(self, report, u: np.ndarray, batch: int | None) -> dict[str, Any]:
        """The report as flat info entries: numpy scalars (one instance) or ``[B, ...]``
        arrays, keys :data:`REPORT_KEYS` (and the optional ones)."""
        out = {f"{PREFIX}{name}": getattr(report, name) for name in _REPORT_FIELDS}
        out[f"{PREFIX}action"] = u
        if self.units.normalized:
            out[f"{PREFIX}u_nom_normalized"] = self.units.of_env(report.u_nom)
            out[f"{PREFIX}action_normalized"] = self.units.of_env(u)
        b = u.shape[0]
        if b not in self._constant:  # the same for every step: made once per batch size
            self._constant[b] = (np.full(b, self.certified), np.full(b, self.union_bound))
        out[f"{PREFIX}certified"], out[f"{PREFIX}union_bound"] = self._constant[b]
        if self.report_timing:
            out[f"{PREFIX}solve_time_s"] = np.full(b, report.solve_time_s)
        if batch is None:
            return {k: v[0] if v.ndim == 1 else v[0].copy() for k, v in out.items()}
        return out

    def overlay(self, entries: dict[str, Any], batch: int | None) -> dict[str, Any]:
        """What the env draws of a report (:meth:`lf_env.views.WorldView.show_shield`)."""
        get = {k: np.asarray(entries[f"{PREFIX}{k}"]) for k in
               ("barrier_margin", "u_nom", "action", "fallback", "fallback_action")}  # fmt: skip
        if batch is None:
            get = {k: v[None] for k, v in get.items()}
        labels = [
            "" if c == 0 else f"{FALLBACKS[c]} -> {FALLBACK_ACTIONS[a]}"
            for c, a in zip(
                get["fallback"].tolist(), get["fallback_action"].tolist(), strict=True
            )  # fmt: skip
        ]
        return {
            "tightening": get["barrier_margin"] * self.lipschitz,
            "u_nom": get["u_nom"],
            "action": get["action"],
            "label": labels,
        }


def _with_timing(shield_kwargs: dict) -> tuple[dict, bool]:
    kwargs = dict(shield_kwargs)
    timing = kwargs.pop("report_timing", False)
    if not isinstance(timing, bool):
        raise ValueError(f"report_timing must be True or False, got {timing!r}")
    return kwargs, timing


def _show(env: Any, agent: str, filt: _Filter, entries: dict, batch: int | None) -> None:
    """Hand the report to the env's render (where it draws one and renders at all)."""
    target = getattr(env, "unwrapped", env)
    show = getattr(target, "show_shield", None)
    if callable(show) and getattr(target, "render_mode", None) is not None:
        show(agent, filt.overlay(entries, batch))


class _ShieldedWrapper:
    """The Gymnasium and the vector wrapper: construction, reset and the filtered step."""

    env: Any
    _batched: ClassVar[bool]

    def __init__(
        self,
        env: Any,
        method: str = "risk_aware",
        calibration: MarginSource | str | os.PathLike | None = None,
        model: ControlAffineModel | None = None,
        check_thresholds: bool = True,
        check_world: bool = True,
        report_timing: bool = False,
        **shield_kwargs: Any,
    ) -> None:
        if self._batched:
            gym.vector.VectorWrapper.__init__(self, env)
            space = env.single_action_space
            self._batch = self.num_envs
            shape = (self.num_envs, *getattr(space, "shape", ()))
        else:
            gym.Wrapper.__init__(self, env)
            space = env.action_space
            self._batch = None
            shape = getattr(space, "shape", None)
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"{type(self).__name__} needs a Box action space, got {space}")
        given = calibration
        calibration = _calibration(calibration)
        spec = _check_method(method, calibration)
        _required_info(self.env, spec.uses_truth)
        _check_thresholds(self.env, [calibration], check_thresholds)
        _check_world(self.env, [(None, calibration)], check_world)
        _, timing = _with_timing({"report_timing": report_timing})
        self._space = space
        found = _model_of(self.env, model)
        self._filter = _Filter(
            spec, found, calibration, shield_kwargs, _action_check(self.env, space, shape),
            _Units(self.env, found), timing,
        )  # fmt: skip
        self._last_info: dict | None = None
        self._autoreset = None
        gym.utils.RecordConstructorArgs.__init__(
            self, method=spec.name, calibration=given, model=model,
            check_thresholds=check_thresholds, check_world=check_world,
            report_timing=report_timing, **shield_kwargs,
        )  # fmt: skip

    @property
    def method(self) -> str:
        """The filtering method."""
        return self._filter.method

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info = dict(info)
        batch = self._batch
        mask = None
        options = kwargs.get("options") or {}
        if batch is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
        entries = self._filter.reset(info, batch, None if mask is None else np.flatnonzero(mask))
        if mask is not None and self._last_info is not None:
            # The worlds outside the mask keep their last step's report.
            entries = {k: _rows(mask, v, self._last_info[k]) for k, v in entries.items()}
        if batch is not None:
            self._autoreset = np.zeros(batch, bool) if mask is None else self._autoreset & ~mask
        self._publish(info, entries)
        return obs, info

    def step(self, action):
        if self._last_info is None:
            raise RuntimeError("call reset() before step()")
        filt = self._filter
        u, entries = filt(self._last_info, action, self._batch)
        applied = u if entries is None else u.astype(self._space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        if entries is None:
            entries = filt.passed(self._last_info, action, self._batch)
        info = dict(info)
        if self._batch is not None:
            entries = self._after_vector_step(info, entries, terminated, truncated)
        self._publish(info, entries)
        return obs, reward, terminated, truncated, info

    def _after_vector_step(self, info, entries, terminated, truncated) -> dict:
        """The reports of worlds the vector env reset in this step (their entries become
        the reset reports; with same-step autoreset the step's go to ``final_info``)."""
        batch, filt = self._batch, self._filter
        mode = self.autoreset_mode
        done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        reset = None
        if mode == gym.vector.AutoresetMode.NEXT_STEP:
            reset, self._autoreset = self._autoreset, done
        elif mode == gym.vector.AutoresetMode.SAME_STEP and done.any():
            final = dict(info.get("final_info", {}))
            for k, v in entries.items():
                final[k], final[f"_{k}"] = v, done
            info["final_info"] = final
            reset = done
        if reset is not None and reset.any():
            fresh = filt.reset(info, batch, np.flatnonzero(reset))
            entries = {k: _rows(reset, fresh[k], v) for k, v in entries.items()}
        return entries

    def _publish(self, info: dict, entries: dict) -> None:
        info.update(entries)
        if self._batch is not None:
            if getattr(self, "_present", None) is None:
                self._present = np.ones(self._batch, dtype=bool)  # made once, never written
            info.update({f"_{k}": self._present for k in entries})
        self._last_info = info
        _show(self.env, "follower_1", self._filter, entries, self._batch)


def _rows(mask: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """``new`` in the rows of ``mask``, ``old`` elsewhere."""
    return np.where(mask.reshape(mask.shape + (1,) * (np.ndim(new) - 1)), new, old)


class SafetyFilterWrapper(_ShieldedWrapper, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a single Gymnasium env's actions with a conformal CBF-QP.

    The policy acts as usual; the wrapper executes the filtered action and adds the report to
    info as flat numeric entries, ``"shield_" + key`` for each key of :data:`REPORT_KEYS`:
    ``shield_feasible``, ``shield_fallback`` (why a fallback acted, an index into
    :data:`~safety_filters.shield.FALLBACKS`), ``shield_fallback_action`` (which acted, an
    index into :data:`~safety_filters.shield.FALLBACK_ACTIONS`), ``shield_margin``,
    ``shield_barrier_margin``, ``shield_risk``, ``shield_risk_group``, ``shield_h_tilde``,
    ``shield_active``, ``shield_intervention``, ``shield_relaxation``,
    ``shield_estimate_held``, ``shield_u_nom`` and ``shield_action`` (the nominal and the
    executed action, in physical units), ``shield_certified`` and ``shield_union_bound``
    (the calibration's closed-loop certificate, if it carries one in ``certificate_``). The
    values are numpy scalars and arrays, and ``reset()`` adds the same keys (the report of
    the first observation: its margin and risk, nothing filtered), so info can become
    tensors (TorchRL, BenchMARL) and passes the checkers' determinism tests. Wall-clock
    timing is opt-in (``report_timing=True`` adds ``shield_solve_time_s``). The method is
    the wrapper's :attr:`method`. stable-baselines3 policies work through it in training
    and evaluation.

    The filter reads the **previous step's info** (lf_env's environments provide it all):

    =========================  ==========================================================
    key                        meaning
    =========================  ==========================================================
    ``x_hat``                  ``[n]`` the perception estimate the action is computed from
    ``u_pred``                 ``[m]`` the predecessor's broadcast control (for L_f h)
    ``estimate_valid``         bool, the estimate is fresh (not held); optional
    ``steps_since_detection``  int, steps since it was last fresh; optional
    ``broadcast_age_steps``    int, steps since the predecessor's broadcast arrived;
                               optional
    ``x_true``                 ``[n]`` the true state; read only by ``method="oracle"``
    =========================  ==========================================================

    and these attributes of the unwrapped environment:

    =========================  ==========================================================
    attribute                  use
    =========================  ==========================================================
    ``control_affine_model``   the model (f, g, barriers, box), unless ``model=`` is given
    ``risk_thresholds``        the thresholds tau of the env's risk groups: a
                               calibration's thresholds must equal them
                               (``check_thresholds=False`` opts out)
    ``world_fingerprint``      the fingerprint of the env's world (JSON data; lf_env's
                               :func:`lf_env.config.world_fingerprint`): a calibration
                               that records the world it was fitted in (``world_``) must
                               have been fitted in this one (``check_world=False`` opts
                               out); needed only for such a calibration
    ``check_action``           optional: the env's own check of an action
                               (``check_action(action)``; PettingZoo:
                               ``check_action(agent, action)``), so that a wrong action
                               raises the env's own ValueError; without it, the wrapper
                               checks the action against the action space. Never a reshape.
    ``control_affine_agents``  PettingZoo only, optional: the agents to shield by default
    ``info_keys``              optional: the keys of the env's (a follower's) info; an env
                               whose info lacks ``x_hat`` (``x_true`` for the oracle) or
                               ``u_pred`` is refused at construction
    ``normalize_actions``      optional: True when the env's actions are normalised to
                               [-1, 1] over the model's box; the shield then converts the
                               policy's action to physical units, filters it there and
                               converts back (``shield_u_nom_normalized`` and
                               ``shield_action_normalized`` report both)
    ``show_shield``            optional: ``show_shield(agent, overlay)`` draws the report
                               on the env's rendered frames (a wrapper calls it only when
                               the env renders)
    =========================  ==========================================================

    ``no_filter`` passes the policy's action to the env unchanged (so the env's own checks
    apply to it: a NaN action raises the env's ValueError) and reports no fallback and no
    margin; every other method never raises on the values of a step (NaN in the estimate or
    the action gets the ``bad_input`` cause's stop of
    :class:`~safety_filters.shield.ConformalCBFShield`, whose ``fallback=`` argument chooses
    the other causes' fallbacks).

    The wrapper records its arguments as Gymnasium's ``RecordConstructorArgs`` does
    (``wrapper._saved_kwargs``, the calibration a deep copy taken at construction), so
    ``env.spec`` lists it among ``additional_wrappers`` and ``gym.make(env.spec)`` rebuilds
    the shielded stack, same seed, same numbers (``model=None`` means the rebuilt env's own
    model). ``calibration`` may be the path of a calibration file (``cp.save(path)``): the
    spec then records the path, and ``EnvSpec.to_json()``, ``EnvSpec.from_json()`` and
    ``gym.make`` round-trip the stack; a calibration object cannot be written as JSON. The
    wrappers pickle (stdlib ``pickle``) like the envs.

    Args:
        env: A Gymnasium env with a ``Box`` action space whose info carries the keys above.
        method: A name of :data:`safety_filters.methods.METHODS`.
        calibration: The margin source the method needs (None for the methods without one),
            or the path of its calibration file.
        model: The control-affine model; default ``env.unwrapped.control_affine_model``.
        check_thresholds: Check the calibration's risk thresholds against the env's
            ``risk_thresholds`` (default). False uses a calibration of other groups as is.
        check_world: Check the world a calibration was fitted in (its ``world_``, when it
            records one) against the env's ``world_fingerprint`` (default): every field
            equal, floats to a relative :data:`~safety_filters.conformal.WORLD_RTOL`
            (docs/conventions.md §12). False uses a calibration of another world, with a
            :class:`~safety_filters.ConformalWarning`. A calibration without a world is
            used unchecked (a file without one warns when it loads).
        report_timing: Add ``shield_solve_time_s``, the shield's wall time (which makes
            info differ between runs of the same seed).
        **shield_kwargs: ``cbf_gain``, ``backend``, ``max_hold_steps``,
            ``max_broadcast_age_steps``, ``expected_thresholds``, ``fallback``
            (:class:`~safety_filters.shield.ConformalCBFShield`); none for ``no_filter``.

    Raises:
        ValueError: an unknown method, a calibration of the wrong kind or thresholds, one
            fitted in another world (the message lists the differing fields, e.g.
            ``sensor.range_bias_m: calibration 0.118, env -0.0062``), an env without the
            info the filter reads, or a non-Box action space. At a step,
            an action of the wrong type or shape (the env's own message where it has
            ``check_action``).
        TypeError: an unknown shield argument.
    """

    _batched = False


class VectorSafetyFilterWrapper(
    _ShieldedWrapper, gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs
):
    """Shield a Gymnasium vector env (e.g. lf_env's native one) in one batched call.

    The report's entries are arrays with a leading ``[B]`` axis (with Gymnasium's ``"_key"``
    masks). In every autoreset mode of the vector env the entries of a world that was just
    reset are its reset report; with same-step autoreset the ending step's report is in
    ``infos["final_info"]``. ``autoreset_mode`` is the wrapped env's.
    Gymnasium's ``make_vec`` cannot apply wrappers to a vector entry point, so
    :attr:`spec` lists the wrapper (``make_vec`` refuses it rather than rebuilding an
    unshielded env) and the stack is rebuilt as
    ``VectorSafetyFilterWrapper(gym.make_vec(w.env.spec), **w._saved_kwargs)``.

    Args:
        env: A vector env whose infos carry the keys of :class:`SafetyFilterWrapper` as
            ``[B, ...]`` arrays.
        method, calibration, model, check_thresholds, check_world, report_timing,
            **shield_kwargs: as for :class:`SafetyFilterWrapper`.
    """

    _batched = True

    @property
    def autoreset_mode(self) -> gym.vector.AutoresetMode:
        """The wrapped vector env's autoreset mode (``metadata["autoreset_mode"]``)."""
        mode = getattr(self.env, "autoreset_mode", None)
        if mode is None:
            mode = self.env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        return gym.vector.AutoresetMode(mode)

    @property
    def spec(self) -> EnvSpec | None:
        """The vector env's spec with this wrapper in ``additional_wrappers``."""
        inner = self.env.spec
        if inner is None:
            return None
        spec = copy.deepcopy(inner)
        name = type(self).__name__
        entry = f"{type(self).__module__}:{name}"
        spec.additional_wrappers += (WrapperSpec(name, entry, dict(self._saved_kwargs)),)
        return spec


class ParallelSafetyFilterWrapper(BaseParallelWrapper, gym.utils.RecordConstructorArgs):
    """Shield each follower of a PettingZoo parallel env with its own calibration.

    PettingZoo has no specs: rebuild as ``type(w)(new_env, **w._saved_kwargs)``.

    Args:
        env: A PettingZoo ``ParallelEnv`` whose shielded agents' infos carry the keys of
            :class:`SafetyFilterWrapper`.
        method: A name of :data:`safety_filters.methods.METHODS`.
        calibration: One margin source for every shielded agent, or a dict agent -> source
            (each follower calibrated on its own data): its keys must be exactly the
            shielded agents.
        agents: The agents to shield, each one of ``env.possible_agents`` with a ``Box``
            action space. Default: ``env.unwrapped.control_affine_agents`` where the env has
            it (lf_env's: every follower), else the keys of a dict ``calibration``, else
            every agent whose first info has the state key (found at the first reset; none
            found raises ValueError there).
        model, check_thresholds, check_world, report_timing, **shield_kwargs: as for
            :class:`SafetyFilterWrapper` (each agent's calibration checked against the
            env's world).

    Each shielded agent's info gets the report's entries after every reset and step.

    Raises:
        ValueError: at construction, an unknown method, agent or calibration key, an agent
            without a calibration, a calibration of the wrong kind or thresholds or fitted in
            another world, or an env without the info the filter reads.
        TypeError: an unknown shield argument.
    """

    def __init__(
        self,
        env: Any,
        method: str = "risk_aware",
        calibration: MarginSource | str | os.PathLike | dict[str, Any] | None = None,
        agents: list[str] | None = None,
        model: ControlAffineModel | None = None,
        check_thresholds: bool = True,
        check_world: bool = True,
        report_timing: bool = False,
        **shield_kwargs: Any,
    ) -> None:
        method = get_method(method).name
        # Recorded first: BaseParallelWrapper's __init__ would record no arguments.
        gym.utils.RecordConstructorArgs.__init__(
            self, method=method, calibration=calibration, agents=agents, model=model,
            check_thresholds=check_thresholds, check_world=check_world,
            report_timing=report_timing, **shield_kwargs,
        )  # fmt: skip
        super().__init__(env)
        _, self._timing = _with_timing({"report_timing": report_timing})
        per_agent = isinstance(calibration, dict)
        if per_agent:
            calibration = {a: _calibration(c) for a, c in calibration.items()}
        else:
            calibration = _calibration(calibration)
        self._spec = _check_method(method, None if per_agent else calibration)
        self.method = self._spec.name
        self._model = _model_of(env, model)
        self._units = _Units(env, self._model)
        self._calibration = calibration
        self._shield_kwargs = shield_kwargs
        possible = list(getattr(env, "possible_agents", None) or [])
        if per_agent:
            unknown = sorted(set(calibration) - set(possible))
            if unknown:
                raise ValueError(
                    f"calibrations given for unknown agents {unknown}; agents are {possible}"
                )
        _check_thresholds(
            env, list(calibration.values()) if per_agent else [calibration], check_thresholds
        )
        named = list(calibration.items()) if per_agent else [(None, calibration)]
        _check_world(env, named, check_world)
        if agents is None:
            agents = getattr(getattr(env, "unwrapped", env), "control_affine_agents", None)
        if agents is None and per_agent:
            agents = list(calibration)
        self._filters: dict[str, _Filter] = {}
        self._last_info: dict | None = None
        if agents is not None:
            _required_info(env, self._spec.uses_truth)
            self._build(list(agents), possible)
        else:  # a generic env's agents are found at the first reset: check the rest now
            check_calibration(self._spec, calibration)
            _check_shield_kwargs(self._spec, shield_kwargs)

    @property
    def shielded_agents(self) -> list[str]:
        """The agents whose actions are filtered (empty before a generic env's first reset)."""
        return list(self._filters)

    def _build(self, agents: list[str], possible: list[str]) -> None:
        if len(set(agents)) != len(agents) or not all(isinstance(a, str) for a in agents):
            raise ValueError(f"agents must be distinct agent names, got {agents!r}")
        unknown = [a for a in agents if a not in possible]
        if unknown:
            raise ValueError(f"unknown agents {unknown} to shield; agents are {possible}")
        cal = self._calibration
        if isinstance(cal, dict):
            missing = [a for a in agents if a not in cal]
            if missing:
                raise ValueError(
                    f"no calibration given for agent {missing[0]!r} (shielded: {agents})"
                )
            extra = sorted(set(cal) - set(agents))
            if extra:
                raise ValueError(
                    f"calibrations given for agents {extra} that are not shielded "
                    f"(shielded: {agents}); pass agents=... to shield them"
                )
        for agent in agents:
            space = self.env.action_space(agent)
            if not isinstance(space, gym.spaces.Box):
                raise ValueError(
                    f"agent {agent!r} cannot be shielded: it needs a Box action space, got {space}"
                )
            self._filters[agent] = _Filter(
                self._spec, self._model, cal[agent] if isinstance(cal, dict) else cal,
                self._shield_kwargs, _action_check(self.env, space, space.shape, agent),
                self._units, self._timing,
            )  # fmt: skip

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        if not self._filters:
            state_key = "x_true" if self._spec.uses_truth else "x_hat"
            agents = [a for a in infos if state_key in infos[a]]
            if not agents:
                raise ValueError(
                    f"no agent's info has {state_key!r}: nothing to shield; pass agents=[...]"
                )
            self._build(agents, list(self.env.possible_agents))
        infos = {a: dict(i) for a, i in infos.items()}
        for agent, filt in self._filters.items():
            if agent in infos:
                self._publish(infos[agent], agent, filt.reset(infos[agent], None))
        self._last_info = infos
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if self._last_info is None:
            raise RuntimeError("call reset() before step()")
        actions = dict(actions)
        reports = {}
        for agent, filt in self._filters.items():
            if agent not in actions:
                continue  # the env says whether that is allowed
            u, entries = filt(self._last_info[agent], actions[agent], None)
            if entries is not None:
                actions[agent] = u.astype(self.env.action_space(agent).dtype)
            reports[agent] = entries
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        infos = {a: dict(i) for a, i in infos.items()}
        for agent, entries in reports.items():
            filt = self._filters[agent]
            if entries is None:
                entries = filt.passed(self._last_info[agent], actions[agent], None)
            if agent in infos:
                self._publish(infos[agent], agent, entries)
        self._last_info = infos
        return obs, rewards, terminations, truncations, infos

    def _publish(self, info: dict, agent: str, entries: dict) -> None:
        info.update(entries)
        _show(self.env, agent, self._filters[agent], entries, None)
