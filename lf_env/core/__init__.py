"""The batched leader-follower world: B independent worlds x (leader + N followers).

:class:`World` holds every world in arrays with a leading world axis and steps them all at
once; the Gymnasium, vector and PettingZoo environments are thin views over it. A step
validates and clips the actions (ramped by acceleration limits, if any), integrates every
unicycle exactly over dt, and hands the new ground truth to the world's estimator
(:mod:`lf_env.estimation`). Randomness is counter based (:mod:`lf_env.rng`), so world b of a
batch equals a lone world seeded alike.
"""

from __future__ import annotations

from lf_env.core.observation import OBS_DIM, OBS_FIELDS, OBS_INDEX, Snapshot
from lf_env.core.world import World

__all__ = ["OBS_DIM", "OBS_FIELDS", "OBS_INDEX", "Snapshot", "World"]
