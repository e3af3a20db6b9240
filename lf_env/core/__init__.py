"""The batched leader-follower world: B independent worlds x (leader + N followers).

:class:`World` steps every world at once in arrays with a leading world axis; the envs are
thin views over it. Counter-based noise (:mod:`lf_env.rng`) makes world b of a batch equal
a lone world seeded alike.
"""

from __future__ import annotations

from lf_env.core.observation import OBS_DIM, OBS_FIELDS, OBS_INDEX, Snapshot
from lf_env.core.world import World, horizon_steps

__all__ = ["OBS_DIM", "OBS_FIELDS", "OBS_INDEX", "Snapshot", "World", "horizon_steps"]
