"""Runs of a shielded closed loop: the :class:`Trajectory` record and the vector-env runner.

A certificate (:mod:`safety_filters.certify`) and a calibration made in its own loop
(:mod:`safety_filters.in_loop`) both need runs of the loop that uses the shield, recorded
step by step as the shield saw them: the true state, the estimate, the margin applied and
the risk group. :func:`run_closed_loop` records them from any Gymnasium vector env whose
infos carry the true state and the estimate.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from safety_filters.wrappers import VectorSafetyFilterWrapper

__all__ = ["Trajectory", "calibration_data", "check_seed_blocks", "run_closed_loop"]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run of a shielded closed loop, as the shield saw it (T control steps).

    Attributes:
        x_true: ``[T + 1, n]`` true states at the control instants 0..T.
        x_hat: ``[T + 1, n]`` estimates at the same instants.
        safe: ``[T + 1]`` bool, the true state is in the safe set.
        margin: ``[T]`` (one margin for every barrier) or ``[T, n_b]`` (one per barrier): the
            margin the shield applied to the action it computed from ``x_hat[t]``; +inf
            where it had no certificate (and stopped), NaN where it applied none (bad input).
        group: ``[T]`` the calibration's risk group of ``x_hat[t]`` (the shield's report).
        seed: The run's seed, or None.
    """

    x_true: np.ndarray
    x_hat: np.ndarray
    safe: np.ndarray
    margin: np.ndarray
    group: np.ndarray
    seed: int | None = None

    def __post_init__(self) -> None:
        x, x_hat = (np.array(a, dtype=float) for a in (self.x_true, self.x_hat))
        if x.ndim != 2 or x.shape != x_hat.shape or x.shape[0] < 1:
            raise ValueError(
                f"x_true and x_hat must be [T + 1, n] arrays of one shape, got {x.shape} and "
                f"{x_hat.shape}"
            )
        if not np.isfinite(x).all():
            t = int(np.argwhere(~np.isfinite(x))[0, 0])
            raise ValueError(f"x_true is not finite at step {t}: the true state must be known")
        steps = x.shape[0] - 1
        safe = np.array(self.safe)
        if safe.shape != (steps + 1,) or safe.dtype != bool:
            raise ValueError(f"safe must be [T + 1] = [{steps + 1}] bools, got {safe.shape}")
        margin = np.array(self.margin, dtype=float)
        if margin.shape[:1] != (steps,) or margin.ndim not in (1, 2) or (margin < 0).any():
            raise ValueError(
                f"margin must be [T] or [T, n_b] with T = {steps} and values >= 0 (+inf, NaN "
                f"allowed), got shape {margin.shape}"
            )
        group = np.array(self.group)
        if group.shape != (steps,) or group.dtype.kind not in "iu" or (group < 0).any():
            raise ValueError(
                f"group must be [T] = [{steps}] non-negative ints, got {group.shape} "
                f"({group.dtype})"
            )
        if self.seed is not None and (
            isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral)
        ):
            raise ValueError(f"seed must be an int or None, got {self.seed!r}")
        arrays = {"x_true": x, "x_hat": x_hat, "safe": safe, "margin": margin, "group": group}
        for name, arr in arrays.items():
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "seed", None if self.seed is None else int(self.seed))

    @property
    def steps(self) -> int:
        """T, the control steps of the run."""
        return self.margin.shape[0]

    @property
    def cut(self) -> int:
        """The first instant whose true state is unsafe (T + 1 if none): the data end there."""
        bad = np.flatnonzero(~self.safe)
        return int(bad[0]) if bad.size else self.steps + 1

    def calibration_pair(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x_true, x_hat)`` up to (excluding) the first unsafe state, as calibration data
        are cut (:func:`~safety_filters.collect_calibration_data`)."""
        return self.x_true[: self.cut], self.x_hat[: self.cut]


def calibration_data(trajectories: Sequence[Trajectory]) -> tuple[list, list]:
    """The cut ``(trues, ests)`` pairs of runs, ready for a calibration's ``fit``."""
    trues, ests = [], []
    for j, tr in enumerate(trajectories):
        if not isinstance(tr, Trajectory):
            raise ValueError(f"trajectory {j} must be a Trajectory, got {type(tr).__name__}")
        x, x_hat = tr.calibration_pair()
        trues.append(x)
        ests.append(x_hat)
    return trues, ests


def check_seed_blocks(blocks: Sequence[Sequence[int]], name: str = "seeds") -> list[list[int]]:
    """Blocks of seeds checked to be fresh runs: ints >= 0, no seed twice in any block.

    Args:
        blocks: One or more non-empty sequences of seeds.
        name: What the blocks are, for the message.

    Returns:
        The blocks as lists of ints.

    Raises:
        ValueError: an empty block or none at all, a seed that is not an int >= 0, or a
            seed that appears twice (a repeated seed repeats a run: it is not a fresh one).
    """
    out = []
    for k, block in enumerate(blocks):
        block = list(block)
        if not block or any(
            isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 0 for s in block
        ):
            raise ValueError(f"{name}[{k}] must be a non-empty list of ints >= 0, got {block!r}")
        out.append([int(s) for s in block])
    if not out:
        raise ValueError(f"{name} must hold at least one block of seeds")
    flat = [s for block in out for s in block]
    if len(set(flat)) != len(flat):
        twice = sorted({s for s in flat if flat.count(s) > 1})[:5]
        raise ValueError(
            f"{name}: seeds {twice} appear twice; a repeated seed repeats a run, which is "
            "not a fresh one"
        )
    return out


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
