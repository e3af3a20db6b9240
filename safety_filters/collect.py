"""Calibration data from an environment's ``info`` alone.

A conformal calibration needs pairs of trajectories (true state, estimate) from the closed
loop it will shield. Any Gymnasium environment that reports both in ``info`` (lf_env's do,
as ``x_true`` and ``x_hat``) gives them:

>>> trues, ests = collect_calibration_data(env, policy, episodes=120, seed=0)
>>> cp = RiskAwareMondrianCP(...).fit(trues, ests, risk_fn=...)

Each trajectory is cut where the true state first leaves the safe set (``info["safe"]``
False, when the environment reports it): after that the predecessor is lost and the estimate
no longer describes the same closed loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from tqdm.auto import tqdm

__all__ = ["collect_calibration_data"]


def collect_calibration_data(
    env: Any,
    policy: Callable[[np.ndarray], np.ndarray],
    episodes: int,
    seed: int = 0,
    *,
    safe_key: str = "safe",
    progress: bool = False,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Run ``episodes`` episodes and return their (true, estimated) trajectories.

    A vector env (``num_envs`` worlds, e.g. lf_env's native one, possibly under
    :class:`~safety_filters.VectorSafetyFilterWrapper`) runs ``num_envs`` episodes at once:
    round r resets with ``seed + r * num_envs`` (world b gets ``seed + r * num_envs + b``,
    lf_env's convention) and records each world's first episode, so the trajectories are
    those of ``episodes`` single-env episodes with seeds ``seed .. seed + episodes - 1``, in
    every autoreset mode (same-step: an episode's last step is read from ``final_info``).

    Args:
        env: A Gymnasium env or vector env (possibly wrapped, e.g. by a shield collecting
            under it) whose info carries the true state and the estimate.
        policy: ``obs -> action``.
        episodes: Episodes to run (> 0); episode k is reset with seed ``seed + k``.
        seed: The first episode's seed.
        safe_key: The info key that is False once the true state left the safe set (the
            trajectory is cut there); an env without it is not cut.
        progress: Show a progress bar (tqdm) over the episodes.

    Returns:
        ``(trues, ests)``: two lists of ``[T_j, n]`` arrays, paired.

    Raises:
        ValueError: ``episodes`` is not a positive int.
        KeyError: the info lacks the true state or the estimate.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    bar = tqdm(total=int(episodes), desc="calibration runs", unit="run", disable=not progress)
    with bar:
        if getattr(env, "num_envs", None) is not None:
            return _collect_vector(env, policy, int(episodes), seed, safe_key, bar)
        return _collect_single(env, policy, int(episodes), seed, safe_key, bar)


def _collect_single(env, policy, episodes: int, seed: int, safe_key: str, bar):
    trues, ests = [], []
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        _require(info)
        xs, xh = [np.asarray(info["x_true"], float)], [np.asarray(info["x_hat"], float)]
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            if not info.get(safe_key, True):
                break
            xs.append(np.asarray(info["x_true"], float))
            xh.append(np.asarray(info["x_hat"], float))
            if terminated or truncated:
                break
        trues.append(np.array(xs))
        ests.append(np.array(xh))
        bar.update(1)
    return trues, ests


def _require(info: dict) -> None:
    for key in ("x_true", "x_hat"):
        if key not in info:
            raise KeyError(
                f"collect_calibration_data reads info[{key!r}], which the environment did "
                f"not provide; available keys: {sorted(info)}"
            )


def _final(info: dict) -> dict:
    """The step's own infos: with same-step autoreset, the ended worlds' from
    ``final_info`` (their top-level entries are the next episode's first)."""
    final = info.get("final_info")
    if final is None:
        return info
    ended = np.asarray(info["_final_info"], bool)
    out = dict(info)
    for key, value in final.items():
        if not key.startswith("_") and key in info:
            arr = np.asarray(value)
            out[key] = np.where(ended.reshape(ended.shape + (1,) * (arr.ndim - 1)), arr, info[key])
    return out


def _collect_vector(env, policy, episodes: int, seed: int, safe_key: str, bar):
    """The vector-env case: each world's first episode of each round."""
    b = int(env.num_envs)
    trues, ests = [], []
    for start in range(0, episodes, b):
        obs, info = env.reset(seed=seed + start)
        _require(info)
        xs, xh = [np.asarray(info["x_true"], float)], [np.asarray(info["x_hat"], float)]
        ends = np.full(b, -1)  # the step a world's episode ended (its last recorded step)
        t = 0
        while (ends < 0).any():
            obs, _, terminated, truncated, info = env.step(policy(obs))
            t += 1
            info = _final(info)
            unsafe = ~np.asarray(info.get(safe_key, np.ones(b, bool)), bool)
            xs.append(np.asarray(info["x_true"], float))
            xh.append(np.asarray(info["x_hat"], float))
            # Cut before an unsafe step; an episode that ends safely keeps its last step.
            ends = np.where((ends < 0) & unsafe, t - 1, ends)
            ends = np.where((ends < 0) & (terminated | truncated), t, ends)
        x, x_hat = np.stack(xs), np.stack(xh)  # [t + 1, B, n]
        for w in range(min(b, episodes - start)):
            trues.append(x[: ends[w] + 1, w])
            ests.append(x_hat[: ends[w] + 1, w])
        bar.update(min(b, episodes - start))
    return trues, ests
