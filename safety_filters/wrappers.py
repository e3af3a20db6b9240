"""The shield as Gymnasium, native vector and PettingZoo parallel wrappers, and the shield of a
method (:func:`make_shield`).

A wrapper filters the policy's (nominal) action with a
:class:`~safety_filters.shield.ConformalCBFShield`, executes the filtered action and puts the
shield's report into ``info["safety_filter"]``. It reads only documented info keys and env
attributes (:class:`SafetyFilterWrapper`); safety_filters does not import the environment's
package.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec, WrapperSpec
from pettingzoo.utils.wrappers import BaseParallelWrapper

from safety_filters.cbf import ControlAffineModel
from safety_filters.conformal import MarginSource, ZeroMargin
from safety_filters.methods import Method, check_calibration, get_method
from safety_filters.shield import FALLBACKS, ConformalCBFShield

__all__ = [
    "ParallelSafetyFilterWrapper",
    "SafetyFilterWrapper",
    "VectorSafetyFilterWrapper",
    "make_shield",
]

#: Where a wrapper puts the shield's report in info.
_INFO_KEY = "safety_filter"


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
        ValueError: for an unknown method, a calibration of the wrong kind or an unknown
            shield argument.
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
        raise ValueError(
            f"unknown shield arguments {unknown}; the shield takes {list(_SHIELD_KWARGS)}"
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
    it) or raises ValueError; neither reshapes.
    """
    own = getattr(getattr(env, "unwrapped", env), "check_action", None)
    if callable(own):
        return lambda action: own(*agent, action)

    def check(action):
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError):
            arr = np.asarray(None)
        if arr.shape != shape or arr.dtype.kind not in "iuf":
            whose = f" of {agent[0]}" if agent else ""
            raise ValueError(
                f"the action{whose} must be real numbers of shape {shape} (the action space "
                f"{space}), got {action!r}"
            )
        return arr.astype(float, copy=False)

    return check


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


def _pass_through_report(action: Any, batch: int | None) -> dict[str, Any]:
    """The report of ``no_filter`` (after the env accepted the action)."""
    u_nom = np.array(action, dtype=float)
    if batch is None:
        return {"feasible": True, "fallback": FALLBACKS[0], "margin": 0.0,
                "intervention": 0.0, "u_nom": u_nom}  # fmt: skip
    return {
        "feasible": np.ones(batch, bool),
        "fallback": np.array([FALLBACKS[0]] * batch),
        "margin": np.zeros(batch),
        "intervention": np.zeros(batch),
        "u_nom": u_nom,
    }


class _Filter:
    """One shielded policy: its method's shield (or none) and the check of its actions."""

    def __init__(self, spec: Method, model, calibration, shield_kwargs: dict, check_action):
        self.spec = spec
        self.method = spec.name
        self.shield = make_shield(self.method, model, calibration, **shield_kwargs)
        self.check_action = check_action

    def __call__(self, info: dict, action: Any, batch: int | None):
        """The action to execute (``[m]``, or ``[B, m]`` if batched) and the report as a
        dict (of arrays if batched; None for ``no_filter``, whose action passes unchanged)."""
        if self.shield is None:
            return action, None
        u_nom = self.check_action(action)
        x, u_pred, valid, since, age = _read(info, self.spec.uses_truth, batch)
        u, report = self.shield.filter(
            x, u_nom[None] if batch is None else u_nom, u_pred,
            estimate_valid=valid, steps_since_valid=since, broadcast_age=age,
        )  # fmt: skip
        return (u[0] if batch is None else u), report.as_dict(0 if batch is None else None)


class _ShieldedWrapper:
    """The Gymnasium and the vector wrapper: construction, reset and the filtered step."""

    env: Any
    _batched: ClassVar[bool]

    def __init__(
        self,
        env: Any,
        method: str = "risk_aware",
        calibration: MarginSource | None = None,
        model: ControlAffineModel | None = None,
        check_thresholds: bool = True,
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
        spec = _check_method(method, calibration)
        _check_thresholds(self.env, [calibration], check_thresholds)
        self._space = space
        self._filter = _Filter(
            spec, _model_of(self.env, model), calibration, shield_kwargs,
            _action_check(self.env, space, shape),
        )  # fmt: skip
        self._last_info: dict | None = None
        gym.utils.RecordConstructorArgs.__init__(
            self, method=spec.name, calibration=calibration, model=model,
            check_thresholds=check_thresholds, **shield_kwargs,
        )  # fmt: skip

    @property
    def method(self) -> str:
        """The filtering method."""
        return self._filter.method

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last_info = info
        return obs, info

    def step(self, action):
        if self._last_info is None:
            raise RuntimeError("call reset() before step()")
        u, report = self._filter(self._last_info, action, self._batch)
        applied = u if report is None else u.astype(self._space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        if report is None:
            report = _pass_through_report(action, self._batch)
            applied = report["u_nom"]
        info = dict(info)
        info[_INFO_KEY] = {**report, "method": self.method, "applied_action": applied}
        self._last_info = info
        return obs, reward, terminated, truncated, info


class SafetyFilterWrapper(_ShieldedWrapper, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a single Gymnasium env's actions with a conformal CBF-QP.

    The policy acts as usual; the wrapper executes the filtered action and puts the report
    into ``info["safety_filter"]`` (``feasible``, ``fallback``, ``margin``, ``risk``,
    ``risk_group``, ``h_tilde``, ``active``, ``intervention``, ``relaxation``,
    ``estimate_held``, ``u_nom``, ``solve_time_s``, ``method``, ``applied_action``).
    stable-baselines3 policies work through it in training and evaluation.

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
    ``check_action``           optional: the env's own check of an action
                               (``check_action(action)``; PettingZoo:
                               ``check_action(agent, action)``), so that a wrong action
                               raises the env's own ValueError; without it, the wrapper
                               checks the action against the action space. Never a reshape.
    ``control_affine_agents``  PettingZoo only, optional: the agents to shield by default
    =========================  ==========================================================

    ``no_filter`` passes the policy's action to the env unchanged (so the env's own checks
    apply to it: a NaN action raises the env's ValueError) and reports ``fallback="none"``;
    every other method never raises on the values of a step (NaN in the estimate or the
    action gets the ``"stop_bad_input"`` fallback of
    :class:`~safety_filters.shield.ConformalCBFShield`).

    The wrapper records its arguments as Gymnasium's ``RecordConstructorArgs`` does
    (``wrapper._saved_kwargs``, the calibration a deep copy taken at construction), so
    ``env.spec`` lists it among ``additional_wrappers`` and ``gym.make(env.spec)`` rebuilds
    the shielded stack, same seed, same numbers (``model=None`` means the rebuilt env's own
    model). ``EnvSpec.to_json()`` cannot write a calibration object: save the calibration
    (``cp.save(path)``) and pass ``load_calibration(path)`` again.

    Args:
        env: A Gymnasium env with a ``Box`` action space whose info carries the keys above.
        method: A name of :data:`safety_filters.methods.METHODS`.
        calibration: The margin source the method needs (None for the methods without one).
        model: The control-affine model; default ``env.unwrapped.control_affine_model``.
        check_thresholds: Check the calibration's risk thresholds against the env's
            ``risk_thresholds`` (default). False uses a calibration of other groups as is.
        **shield_kwargs: ``cbf_gain``, ``backend``, ``max_hold_steps``,
            ``max_broadcast_age_steps``, ``expected_thresholds``
            (:class:`~safety_filters.shield.ConformalCBFShield`); none for ``no_filter``.

    Raises:
        ValueError: an unknown method, a calibration of the wrong kind or thresholds, an
            unknown shield argument, or a non-Box action space. At a step, an action of the
            wrong type or shape (the env's own message where it has ``check_action``).
    """

    _batched = False


class VectorSafetyFilterWrapper(
    _ShieldedWrapper, gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs
):
    """Shield a Gymnasium vector env (e.g. lf_env's native one) in one batched call.

    ``infos["safety_filter"]`` holds the report as arrays with a leading ``[B]`` axis.
    Gymnasium's ``make_vec`` cannot apply wrappers to a vector entry point, so
    :attr:`spec` lists the wrapper (``make_vec`` refuses it rather than rebuilding an
    unshielded env) and the stack is rebuilt as
    ``VectorSafetyFilterWrapper(gym.make_vec(w.env.spec), **w._saved_kwargs)``.

    Args:
        env: A vector env whose infos carry the keys of :class:`SafetyFilterWrapper` as
            ``[B, ...]`` arrays.
        method, calibration, model, check_thresholds, **shield_kwargs: as for
            :class:`SafetyFilterWrapper`.
    """

    _batched = True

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
        model, check_thresholds, **shield_kwargs: as for :class:`SafetyFilterWrapper`.

    Raises:
        ValueError: at construction, an unknown method, agent or calibration key, an agent
            without a calibration, a calibration of the wrong kind or thresholds, or an
            unknown shield argument.
    """

    def __init__(
        self,
        env: Any,
        method: str = "risk_aware",
        calibration: MarginSource | dict[str, MarginSource] | None = None,
        agents: list[str] | None = None,
        model: ControlAffineModel | None = None,
        check_thresholds: bool = True,
        **shield_kwargs: Any,
    ) -> None:
        method = get_method(method).name
        # Recorded first: BaseParallelWrapper's __init__ would record no arguments.
        gym.utils.RecordConstructorArgs.__init__(
            self, method=method, calibration=calibration, agents=agents, model=model,
            check_thresholds=check_thresholds, **shield_kwargs,
        )  # fmt: skip
        super().__init__(env)
        per_agent = isinstance(calibration, dict)
        self._spec = _check_method(method, None if per_agent else calibration)
        self.method = self._spec.name
        self._model = _model_of(env, model)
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
        if agents is None:
            agents = getattr(getattr(env, "unwrapped", env), "control_affine_agents", None)
        if agents is None and per_agent:
            agents = list(calibration)
        self._filters: dict[str, _Filter] = {}
        self._last_info: dict | None = None
        if agents is not None:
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
            u, report = filt(self._last_info[agent], actions[agent], None)
            if report is None:
                reports[agent] = None
                continue
            actions[agent] = u.astype(self.env.action_space(agent).dtype)
            reports[agent] = {**report, "method": self.method, "applied_action": actions[agent]}
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        infos = {a: dict(i) for a, i in infos.items()}
        for agent, rep in reports.items():
            if rep is None:
                rep = _pass_through_report(actions[agent], None)
                rep.update(method=self.method, applied_action=rep["u_nom"])
            if agent in infos:
                infos[agent][_INFO_KEY] = rep
        self._last_info = infos
        return obs, rewards, terminations, truncations, infos
