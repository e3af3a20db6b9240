"""The batched leader-follower world: B independent worlds x (leader + N followers).

Follower i sees its predecessor i-1 (follower 1 sees the leader). Everything is held in
arrays with a leading world axis, and :meth:`World.step` advances all worlds at once with
no Python loop over worlds. The PettingZoo, Gymnasium and vector environments are thin
views over this one class.

Randomness is counter based (:mod:`lf_env.rng`): world b's numbers depend only on its seed,
its episode count and the step, so world b of a batch equals a lone world seeded alike.

Timing within a step ``t -> t+1`` (control period ``dt_s``):

1. the followers' actions (and the leader's, when controlled) are validated and clipped to
   their boxes; the scripted leader applies its script's command for time t;
2. all unicycles are integrated exactly over dt (zero-order hold, arcs);
3. the true relative states and the broadcasts are computed for t+1, and the world's
   estimator (:mod:`lf_env.estimation`, the one seam every face of the package reads its
   estimate from) turns the ground truth into each follower's estimate. The broadcast
   ``u_pred`` that follower i sees is the predecessor's command for the coming step when
   the predecessor is the scripted leader (its plan is known), and the predecessor's last
   applied command otherwise (one step old, as on a network).

Actuation: with acceleration limits (:class:`lf_env.config.RobotLimits`) the applied
control moves from the last applied one toward the (box-clipped) command by at most
``limit * dt_s`` per component and step; the robots are at rest after a reset. The scripted
leader's broadcast plan is its rate-limited command, i.e. what it will really apply.

Modules: :mod:`~lf_env.core.world` (:class:`World`), :mod:`~lf_env.core.observation` (the
observation layout and :class:`Snapshot`), :mod:`~lf_env.core.actions` (the action check).
"""

from __future__ import annotations

from lf_env.core.observation import OBS_DIM, OBS_FIELDS, OBS_INDEX, Snapshot
from lf_env.core.world import World

__all__ = ["OBS_DIM", "OBS_FIELDS", "OBS_INDEX", "Snapshot", "World"]
