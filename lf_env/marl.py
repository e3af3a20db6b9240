"""Multi-agent RL on the chain: the followers as the agents, the scripted leader hidden.

:class:`FollowersOnly` leaves ``follower_1`` ... ``follower_N`` as the agents, all with the
same spaces (what a parameter-shared policy and SuperSuit need), and passes the scripted
leader its only action, 0; :func:`lf_env.sb3.pettingzoo_vec_env` makes an SB3 ``VecEnv`` of it.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.wrappers import BaseParallelWrapper

from lf_env.parallel_env import LEADER

__all__ = ["FollowersOnly"]


class FollowersOnly(BaseParallelWrapper):
    """The chain's followers as the only agents of a PettingZoo parallel env.

    Args:
        env: A ``leader_follower_v0`` parallel env (or a wrapper of one) with a scripted
            leader.

    Raises:
        ValueError: the leader is controlled (it would need a policy of its own) or the
            env has no leader agent.
    """

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        if LEADER not in env.possible_agents:
            raise ValueError(f"FollowersOnly needs an env with a {LEADER!r} agent, got {env}")
        if getattr(env.unwrapped, "leader_mode", "scripted") != "scripted":
            raise ValueError(
                "FollowersOnly hides a scripted leader; this env's leader is controlled "
                f"(leader_mode={env.unwrapped.leader_mode!r}) and needs actions of its own"
            )
        self.possible_agents = [a for a in env.possible_agents if a != LEADER]
        self.metadata = {**getattr(env, "metadata", {}), "is_parallelizable": True}

    @property
    def agents(self) -> list[str]:
        return [a for a in self.env.agents if a != LEADER]

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def max_num_agents(self) -> int:
        return len(self.possible_agents)

    def _drop(self, per_agent: dict) -> dict:
        return {a: v for a, v in per_agent.items() if a != LEADER}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._drop(obs), self._drop(infos)

    def step(self, actions: dict[str, Any]):
        unknown = [a for a in actions if a not in self.possible_agents]
        if unknown:
            raise ValueError(f"actions given for {unknown}; the agents are {self.possible_agents}")
        full = dict(actions)
        if LEADER in self.env.agents:
            full[LEADER] = 0
        return tuple(self._drop(part) for part in self.env.step(full))

    def observation_space(self, agent: str):
        self._check(agent)
        return self.env.observation_space(agent)

    def action_space(self, agent: str):
        self._check(agent)
        return self.env.action_space(agent)

    def _check(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; the agents are {self.possible_agents}")
