"""The nominal controller of a protocol run: the scripted one, or a stable-baselines3 policy.

``lf-bench reproduce --policy PATH.zip`` puts a trained SB3 model in the formation
controller's place, in the calibration runs and the trials alike. The policy acts on the
envs' raw observation ``Box(10,)`` (:data:`lf_env.core.OBS_FIELDS`, no ``VecNormalize``)
and returns ``Box(2,)`` [v, omega]; every follower of a chain shares it, its actions are
deterministic and clipped to its action box.
"""

from __future__ import annotations

import functools
import zipfile
from pathlib import Path

import numpy as np

from lf_env.controllers import FormationController
from lf_env.core import OBS_DIM

__all__ = [
    "ALGORITHMS",
    "MIN_BATCH",
    "PolicyController",
    "check_policy",
    "load_policy",
    "nominal_controller",
]

#: The fewest rows a policy is evaluated on (:meth:`PolicyController.__call__`).
MIN_BATCH = 16

#: The SB3 algorithms a model file is tried with, in order (PPO also loads A2C's files and
#: TD3 DDPG's: the policy classes are the same).
ALGORITHMS = ("PPO", "SAC", "TD3")


class PolicyController:
    """An SB3 model as a batched controller: ``[..., OBS_DIM]`` observations -> ``[..., 2]``.

    Args:
        model: A stable-baselines3 model (or anything with ``predict``,
            ``observation_space`` and ``action_space``) acting on the layout above.

    Raises:
        ValueError: its spaces are not ``Box(OBS_DIM,)`` observations and ``Box(2,)``
            actions.
    """

    def __init__(self, model) -> None:
        obs, act = model.observation_space, model.action_space
        if getattr(obs, "shape", None) != (OBS_DIM,) or getattr(act, "shape", None) != (2,):
            raise ValueError(
                f"the policy must act on the envs' layout, Box({OBS_DIM},) observations "
                f"(lf_env.core.OBS_FIELDS) and Box(2,) actions [v, omega]; got observations "
                f"{obs} and actions {act}"
            )
        self.model = model

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions ``[..., 2]`` (float64) for observations ``[..., OBS_DIM]``.

        A row's action does not depend on how many rows are evaluated with it: torch's CPU
        matrix product takes other kernels, with other last bits, for a batch of a few rows
        (here fewer than 12, except 4 and 8), and the closed loop amplifies a last bit. So a
        batch of fewer than :data:`MIN_BATCH` rows is padded (with copies of its first row)
        to that size; ``tests/test_bench_policy.py`` checks the invariance on this torch.
        """
        obs = np.asarray(obs)
        flat = obs.reshape(-1, OBS_DIM).astype(np.float32)
        rows = flat.shape[0]
        if 0 < rows < MIN_BATCH:
            flat = np.concatenate([flat, np.repeat(flat[:1], MIN_BATCH - rows, axis=0)])
        actions, _ = self.model.predict(flat, deterministic=True)
        actions = np.asarray(actions, dtype=float)[:rows]
        return actions.reshape(obs.shape[:-1] + (2,))


def check_policy(path: str) -> None:
    """Check a policy file before any work: readable, an SB3 zip, the right spaces.

    Raises:
        ValueError: one line saying what is wrong with it.
    """
    load_policy(str(path))


@functools.lru_cache(maxsize=4)
def load_policy(path: str) -> PolicyController:
    """The controller of an SB3 model zip (loaded once per process).

    Raises:
        ValueError: a missing or unreadable file, not an SB3 model, stable-baselines3 not
            installed, or spaces that are not the envs' layout.
    """
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--policy {path}: no such file")
    if not zipfile.is_zipfile(file):
        raise ValueError(f"--policy {path}: not a stable-baselines3 model (.zip) file")
    try:
        import stable_baselines3
    except ImportError:
        raise ValueError(
            "--policy needs stable-baselines3, which is not installed: pip install 'lf-env[rl]'"
        ) from None
    import torch

    # A small MLP on one batch per step: a second thread only contends with the numpy world.
    torch.set_num_threads(1)
    errors = []
    for name in ALGORITHMS:
        try:
            model = getattr(stable_baselines3, name).load(file, device="cpu")
        except Exception as exc:  # noqa: BLE001 - try the next algorithm, report all
            errors.append(f"{name}: {type(exc).__name__}: {exc}".splitlines()[0])
            continue
        try:
            return PolicyController(model)
        except ValueError as exc:
            raise ValueError(f"--policy {path}: {exc}") from None
    raise ValueError(
        f"--policy {path}: not loadable as {'/'.join(ALGORITHMS)} ({'; '.join(errors)})"
    )


def nominal_controller(policy: str | None, config):
    """The nominal controller of a world: ``policy``'s, or the scripted formation controller
    with the world's camera offset and gains when ``policy`` is None."""
    if policy is None:
        return FormationController.from_config(config)
    return load_policy(str(policy))
