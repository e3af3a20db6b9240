"""Certificates of a calibrated shield from runs of its closed loop on a Gymnasium vector env.

:func:`run_closed_loop` runs the loop under the shield of ``(method, calibration)`` on any
vector env whose infos carry the true state and the estimate, and records each run as the
shield saw it (:class:`~safety_filters.conformal.certificate.Trajectory`); :func:`certify`
turns fresh runs into the shield's :class:`~safety_filters.Certificate`
(docs/conventions.md §11).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from safety_filters.conformal import BarrierScore, Score
from safety_filters.conformal.certificate import (
    Certificate,
    Trajectory,
    certify_trajectories,
    check_seed_blocks,
)
from safety_filters.wrappers import VectorSafetyFilterWrapper

__all__ = ["certify", "run_closed_loop"]


def run_closed_loop(
    env: Any,
    policy: Callable[[np.ndarray], np.ndarray],
    method: str,
    calibration: Any,
    seeds: Sequence[int],
    *,
    model: Any = None,
    safe_key: str = "safe",
    **shield_kwargs: Any,
) -> list[Trajectory]:
    """Run the closed loop shielded by ``(method, calibration)`` once per seed, to the end of
    each episode.

    ``env`` is a Gymnasium vector env (lf_env's native one, or any whose infos carry
    ``x_true``, ``x_hat``, ``u_pred`` and ``safe_key`` as ``[B, ...]`` arrays and whose
    autoreset mode is next-step). It is wrapped in a
    :class:`~safety_filters.VectorSafetyFilterWrapper` with exactly this method and
    calibration; B seeds run at a time (``reset(seed=[...])``), each world's first episode
    is recorded, and a last partial round pads with its own seeds (discarded). lf_env's
    worlds do not interact, so a run's numbers do not depend on B.

    Args:
        env: The unshielded vector env.
        policy: The nominal policy, ``obs [B, ...] -> action [B, m]``.
        method: The shield's method (:data:`safety_filters.methods.METHODS`).
        calibration: Its calibration.
        seeds: One distinct int seed per run.
        model: The control-affine model (default the env's ``control_affine_model``).
        safe_key: The info key that says the true state is in the safe set.
        **shield_kwargs: Passed to the shield (``cbf_gain``, ``backend``...).

    Returns:
        One :class:`Trajectory` per seed, in order.

    Raises:
        ValueError: a shielded or non-vector env, seeds that repeat or are not ints.
        KeyError: an info without the keys the runs record.
    """
    (seeds,) = check_seed_blocks([seeds])
    shielded = _shielded(env, method, calibration, model, shield_kwargs)
    per_barrier = isinstance(getattr(calibration, "n_barriers", None), int)
    out: list[Trajectory] = []
    b = shielded.num_envs
    for start in range(0, len(seeds), b):
        chunk = seeds[start : start + b]
        obs, info = shielded.reset(seed=chunk + [chunk[-1]] * (b - len(chunk)))
        states = [_read_states(info, safe_key)]
        margins, groups = [], []
        ends = np.full(b, -1)
        while (ends < 0).any():
            obs, _, terminated, truncated, info = shielded.step(policy(obs))
            states.append(_read_states(info, safe_key))
            margins.append(
                np.asarray(info["shield_barrier_margin" if per_barrier else "shield_margin"])
            )
            groups.append(np.asarray(info["shield_risk_group"]))
            ends = np.where((ends < 0) & (terminated | truncated), len(margins), ends)
        x, x_hat, safe = (np.stack(a, axis=1) for a in zip(*states, strict=True))  # [B, T+1..]
        margin, group = np.stack(margins, axis=1), np.stack(groups, axis=1)  # [B, T, ...]
        for w, seed in enumerate(chunk):
            t = int(ends[w])
            run = (x[w, : t + 1], x_hat[w, : t + 1], safe[w, : t + 1], margin[w, :t])
            out.append(Trajectory(*run, group[w, :t].astype(int), seed))
    return out


def _read_states(info: dict, safe_key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    missing = [k for k in ("x_true", "x_hat", safe_key) if k not in info]
    if missing:
        raise KeyError(
            f"a certified run records info{missing}, which the environment did not provide; "
            f"available keys: {sorted(info)}"
        )
    x = np.array(info["x_true"], dtype=float)
    return x, np.array(info["x_hat"], dtype=float), np.array(info[safe_key], dtype=bool)


def _shielded(env: Any, method: str, calibration: Any, model: Any, shield_kwargs: dict) -> Any:
    """``env`` under the shield of ``(method, calibration)``: all that touches the wrappers."""
    if not isinstance(env, gym.vector.VectorEnv):
        raise ValueError(
            f"run_closed_loop needs a Gymnasium vector env, got {type(env).__name__}; wrap a "
            "single env as gymnasium.vector.SyncVectorEnv([lambda: env])"
        )
    if isinstance(env, VectorSafetyFilterWrapper):
        raise ValueError(
            "env is already shielded: pass the unshielded env, the certified shield is "
            "applied here with the given method and calibration"
        )
    mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
    if mode != gym.vector.AutoresetMode.NEXT_STEP:
        raise ValueError(f"the env's autoreset mode must be next-step, got {mode!r}")
    return VectorSafetyFilterWrapper(env, method, calibration, model=model, **shield_kwargs)


def certify(
    env: Any,
    policy: Callable[[np.ndarray], np.ndarray],
    method: str,
    calibration: Any,
    seeds: Sequence[int],
    *,
    confidence: float = 0.95,
    score: Score | None = None,
    model: Any = None,
    safe_key: str = "safe",
    provenance: dict[str, Any] | None = None,
    **shield_kwargs: Any,
) -> Certificate:
    """Certify a calibrated shield in the closed loop that uses it (docs/conventions.md §11).

    Runs ``len(seeds)`` fresh episodes of ``env`` under the shield of
    ``(method, calibration)`` with ``policy`` as the nominal controller
    (:func:`run_closed_loop`) and returns :func:`certify_trajectories` of them.

    The certificate and what it guarantees, under which assumption (the runs are i.i.d. runs
    of ONE closed loop, on seeds disjoint from the calibration's and the test trials'):
    :func:`~safety_filters.conformal.certificate.certify_trajectories`.

    Args:
        env: The unshielded Gymnasium vector env (see :func:`run_closed_loop`).
        policy: The nominal policy ``obs -> action``.
        method: The shield's method name.
        calibration: Its calibration (RiskAwareMondrianCP, PerBarrierMondrianCP, GlobalCP).
        seeds: Distinct fresh seeds, one per run.
        confidence: 1 - alpha.
        score: The calibration's score; None builds it (the norm score, or a
            :class:`~safety_filters.BarrierScore` of the model's barriers).
        model: The control-affine model (default the env's ``control_affine_model``).
        safe_key: The info key that says the true state is in the safe set.
        provenance: Free-form JSON-serialisable context, for the record.
        **shield_kwargs: Passed to the shield.

    Returns:
        The :class:`Certificate`.
    """
    if score is None and getattr(calibration, "score_", None) == "barrier":
        found = model or getattr(getattr(env, "unwrapped", env), "control_affine_model", None)
        if found is None:
            raise ValueError("a barrier-scored calibration needs score= or model=")
        score = BarrierScore(found.barriers, found.lipschitz)
    runs = run_closed_loop(
        env, policy, method, calibration, seeds, model=model, safe_key=safe_key, **shield_kwargs
    )
    return certify_trajectories(
        runs,
        calibration,
        score=score,
        confidence=confidence,
        method=method,
        provenance=provenance,
    )
