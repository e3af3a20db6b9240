"""stable-baselines3's ``VecEnv`` over a native Gymnasium vector env: B worlds, one call.

:class:`SB3VecEnv` gives what a ``DummyVecEnv`` of ``gym.make`` envs with the same seeds
gives, with every world in one batched step; :func:`pettingzoo_vec_env` does the same for a
PettingZoo chain whose followers share a policy. Needs ``pip install 'lf-env[rl]'``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from lf_env import checks as check

try:
    from stable_baselines3.common.vec_env import VecEnv
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices
except ImportError as exc:  # pragma: no cover - exercised only without stable-baselines3
    raise ImportError(
        "lf_env.sb3 needs stable-baselines3, which is not installed; install the rl extra: "
        "pip install 'lf-env[rl]'"
    ) from exc

__all__ = ["SB3VecEnv", "pettingzoo_vec_env", "split_infos"]

_PARTIAL_RESET_MODES = (gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.DISABLED)


def split_infos(
    infos: dict[str, Any], num_envs: int, keys: Iterable[str] | None = None
) -> list[dict[str, Any]]:
    """One info dict per world from a vector env's dict of ``[B, ...]`` arrays.

    Args:
        infos: Gymnasium vector infos: each entry an array with a leading ``[B]`` axis (or a
            nested dict of such), optionally with ``"_key"`` masks of the worlds that carry
            ``key``. Entries that are not ``[B, ...]`` arrays (a method name, a solve time)
            are given to every world as they are.
        num_envs: B.
        keys: The top-level keys to copy (default: all).

    Returns:
        ``B`` dicts: 1-d entries as numpy scalars, others as copies of world b's row.
    """
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    names = [k for k in infos if not k.startswith("_")] if keys is None else list(keys)
    for key in names:
        if key not in infos:
            continue
        value = infos[key]
        if isinstance(value, dict):
            column: Sequence[Any] = split_infos(value, num_envs)
        elif isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == num_envs:
            column = list(value) if value.ndim == 1 else list(value.copy())
        else:
            column = [value] * num_envs
        mask = infos.get(f"_{key}")
        if mask is None or bool(np.all(mask)):
            for d, v in zip(out, column, strict=True):
                d[key] = v
        else:
            for b in np.flatnonzero(mask):
                out[b][key] = column[b]
    return out


class SB3VecEnv(VecEnv):
    """stable-baselines3 ``VecEnv`` over a Gymnasium vector env that batches its worlds.

    Args:
        venv: A :class:`gymnasium.vector.VectorEnv` (lf_env's ``LeaderFollowerVectorEnv``,
            possibly under ``VectorSafetyFilterWrapper``) whose ``reset`` takes
            ``options={"reset_mask": mask}`` and whose autoreset mode is next-step or
            disabled; Box observation space.
        info_keys: Top-level info keys copied into each world's dict (default: all). The
            adapter always adds ``terminal_observation`` and ``TimeLimit.truncated``.

    Raises:
        ValueError: ``venv`` is not a vector env, its observations are not a Box, or it
            resets its worlds in the same step (it cannot hand back the last observation).
    """

    def __init__(self, venv: gym.vector.VectorEnv, info_keys: Iterable[str] | None = None):
        if not isinstance(venv, gym.vector.VectorEnv):
            raise ValueError(
                f"SB3VecEnv needs a gymnasium.vector.VectorEnv, got {type(venv).__name__}; "
                "for single envs use stable_baselines3's DummyVecEnv"
            )
        if not isinstance(venv.single_observation_space, gym.spaces.Box):
            raise ValueError(
                f"SB3VecEnv needs a Box observation space, got {venv.single_observation_space}"
            )
        mode = (venv.metadata or {}).get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode not in _PARTIAL_RESET_MODES:
            raise ValueError(
                f"SB3VecEnv needs a vector env in next-step or disabled autoreset mode, got {mode}"
            )
        self.venv = venv
        self.info_keys = None if info_keys is None else tuple(info_keys)
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._obs_dtype = self.observation_space.dtype

    # ------------------------------------------------------------------ stepping
    def reset(self) -> np.ndarray:
        """Reset every world (with the seeds of :meth:`seed`, then unseeded); observations."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, infos = self.venv.reset(seed=seeds, options=self._common_options())
        self.reset_infos = split_infos(infos, self.num_envs, self.info_keys)
        self._reset_seeds()
        self._reset_options()
        return np.asarray(obs, dtype=self._obs_dtype)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, infos = self.venv.step(actions)
        obs = np.asarray(obs, dtype=self._obs_dtype)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        out = split_infos(infos, self.num_envs, self.info_keys)
        for d, cut in zip(out, (truncated & ~terminated).tolist(), strict=True):
            d["TimeLimit.truncated"] = cut
        if dones.any():
            ended = np.flatnonzero(dones)
            for b in ended:
                out[b]["terminal_observation"] = obs[b].copy()
            new_obs, new_infos = self.venv.reset(options={"reset_mask": dones})
            obs = np.where(dones[:, None], np.asarray(new_obs, dtype=self._obs_dtype), obs)
            fresh = split_infos(new_infos, self.num_envs, self.info_keys)
            for b in ended:
                self.reset_infos[b] = fresh[b]
        return obs, np.asarray(rewards, dtype=np.float32), dones, out

    def _common_options(self) -> dict | None:
        """The reset options of :meth:`set_options`: one dict for the whole batch."""
        if not any(self._options):
            return None
        first = self._options[0]
        if any(o != first for o in self._options[1:]):
            raise ValueError(
                "SB3VecEnv resets all worlds in one call and takes one options dict for all of "
                f"them; got different options per world: {self._options}"
            )
        return dict(first)

    def close(self) -> None:
        self.venv.close()

    # ---------------------------------------------------------------- rendering
    def get_images(self) -> Sequence[np.ndarray | None]:
        """Each world's frame (the vector env's ``render()`` in ``rgb_array`` mode)."""
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)

    # ------------------------------------------------------- attributes, methods
    def _chain(self) -> list[Any]:
        """The vector env and the envs it wraps, outermost first."""
        chain, env = [], self.venv
        while env is not None and env not in chain:
            chain.append(env)
            env = getattr(env, "env", None)
        return chain

    def _find(self, name: str) -> Any:
        for env in self._chain():
            if hasattr(env, name):
                return env
        raise AttributeError(f"{type(self.venv).__name__} and the envs it wraps have no {name!r}")

    def _all_worlds(self, indices: VecEnvIndices, what: str) -> list[int]:
        idx = list(self._get_indices(indices))
        if sorted(idx) != list(range(self.num_envs)):
            raise ValueError(
                f"{what} acts on the one batched env of all {self.num_envs} worlds; "
                f"indices must be None or all of them, got {idx}"
            )
        return idx

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The batched env's attribute (searched through its wrappers), once per index."""
        value = getattr(self._find(attr_name), attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env (all worlds share it)."""
        self._all_worlds(indices, "set_attr")
        try:
            target = self._find(attr_name)
        except AttributeError:
            target = self.venv
        setattr(target, attr_name, value)

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        """Call a method of the batched env once; its result, once per world."""
        idx = self._all_worlds(indices, "env_method")
        result = getattr(self._find(method_name), method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        """Whether the batched env's wrapper chain contains ``wrapper_class``."""
        wrapped = any(isinstance(env, wrapper_class) for env in self._chain())
        return [wrapped for _ in self._get_indices(indices)]

    def __repr__(self) -> str:
        return f"SB3VecEnv({self.venv!r})"


def pettingzoo_vec_env(parallel_env: Any, num_worlds: int) -> VecEnv:
    """An SB3 ``VecEnv`` of ``num_worlds`` copies of a PettingZoo parallel env, one entry per
    (world, agent), through SuperSuit (``pettingzoo_env_to_vec_env_v1`` and
    ``concat_vec_envs_v1``; the worlds are stepped in a Python loop).

    Entry ``w * n_agents + k`` is agent k of world w. On top of SuperSuit's SB3 wrapper,
    ``seed(s)`` then ``reset()`` seeds world w with ``s + w`` (SuperSuit drops SB3's
    seeds), and ``infos`` carry ``TimeLimit.truncated`` (True on a truncation that is not a
    termination, so PPO bootstraps the lap's end instead of treating it as a failure).

    The info of an episode's last step is that step's, as SB3's own vector envs give it
    (with ``terminal_observation``), and the new episode's first info is in
    ``reset_infos``: SuperSuit merges the reset info over the last step's, which would
    overwrite its ``cost`` and ``safe`` with the new episode's, so the reset info travels
    under a key of its own through SuperSuit and is taken out here.

    Args:
        parallel_env: A PettingZoo ``ParallelEnv`` whose agents all have the same spaces
            and end their episodes together (e.g. ``FollowersOnly(...)``); it is copied
            once per world.
        num_worlds: Worlds (>= 1).

    Raises:
        ImportError: SuperSuit is not installed (``pip install 'lf-env[rl]'``).
        ValueError: ``num_worlds`` is not a positive integer.
    """
    check.int_at_least("num_worlds", num_worlds, 1)
    try:
        import supersuit
        from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper
    except ImportError as exc:  # pragma: no cover - exercised only without SuperSuit
        raise ImportError(
            "pettingzoo_vec_env needs SuperSuit, which is not installed; install the rl extra: "
            "pip install 'lf-env[rl]'"
        ) from exc

    markov = supersuit.pettingzoo_env_to_vec_env_v1(_ResetInfoApart(parallel_env))
    concat = supersuit.concat_vec_envs_v1(
        markov, int(num_worlds), num_cpus=0, base_class="gymnasium"
    )
    return _SeededSB3VecEnv(concat, num_worlds, SB3VecEnvWrapper)


#: The info key under which a reset's info crosses SuperSuit (taken out before SB3 sees it).
_RESET_INFO = "reset_info"


class _ResetInfoApart(BaseParallelWrapper):
    """A parallel env whose ``reset()`` infos travel under :data:`_RESET_INFO`."""

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, {agent: {_RESET_INFO: info} for agent, info in infos.items()}


def _SeededSB3VecEnv(venv: Any, num_worlds: int, base: type) -> VecEnv:
    """SuperSuit's SB3 wrapper with SB3's seeds, truncation flags and reset infos."""

    class SeededSB3VecEnv(base):
        _seed: int | None = None

        def seed(self, seed: int | None = None) -> list[int | None]:
            self._seed = seed
            agents = self.num_envs // num_worlds
            return [None if seed is None else seed + i // agents for i in range(self.num_envs)]

        def reset(self):
            seed, self._seed = self._seed, None
            obs, infos = self.venv.reset(seed=seed)
            self.reset_infos = [info.get(_RESET_INFO, info) for info in infos]
            return obs

        def step_wait(self):
            obs, rewards, terminated, truncated, infos = self.venv.step_wait()
            terminated = np.asarray(terminated, dtype=bool)
            truncated = np.asarray(truncated, dtype=bool)
            for i, (info, cut) in enumerate(
                zip(infos, (truncated & ~terminated).tolist(), strict=True)
            ):
                if _RESET_INFO in info:
                    self.reset_infos[i] = info.pop(_RESET_INFO)
                info["TimeLimit.truncated"] = cut
            return obs, rewards, terminated | truncated, infos

    return SeededSB3VecEnv(venv)
