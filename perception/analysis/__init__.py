"""Error analysis of the real camera pipeline in the closed loop, and the surrogate's fit.

``python -m perception.analysis --out DIR [--episodes 30] [--static 4000]``

1. runs ``LeaderFollower-v0`` with the camera estimator (:mod:`perception.estimator`)
   under the nominal formation controller on the estimate (clipped to the action box) over
   the default scenario; episodes end as the world's configuration says (by default at the
   first true violation of the safe set, i.e. the first true loss of visibility; use
   ``--no-terminate`` to keep running to the horizon);
2. optionally (``--static N``) renders N independent relative poses across and beyond the
   FOV edge (where the closed loop spends few steps) and runs the pipeline on them;
3. computes per-step scores ||x - x_hat|| by risk group of h(x_hat) (tau = 0.1, 0.45, as
   the paper's Mondrian taxonomy), plots their distributions (``heteroscedastic.png``, the
   paper's Fig. heteroscedastic), the bearing and range errors against the true state
   (``errors.png``);
4. fits the surrogate (:class:`lf_env.config.SensorConfig`: leader half width,
   bearing noise, cut noise, misclassification probabilities, range noise and its L^2
   growth, range bias when cut, detection limit, AR(1) correlation) to the measured errors
   (:mod:`perception.fit`) and writes them to ``fitted_sensor_config.json``;
5. compares real and surrogate per group (``comparison.json``, ``comparison.md``,
   ``real_vs_surrogate.png``): the surrogate with the default and with the fitted
   parameters replayed on the real true trajectories, and the fitted surrogate in its own
   closed loop (with the surrogate estimator, same controller and scenario).

Modules: :mod:`~perception.analysis.runs` (the records), :mod:`~perception.analysis.tables`
(per-group statistics and diagnostics), :mod:`~perception.analysis.surrogate_fit` (the fit),
:mod:`~perception.analysis.figures`, :mod:`~perception.analysis.analyse` (the whole run)
and :mod:`~perception.analysis.cli` (the command line).
"""

from __future__ import annotations

from perception.analysis.analyse import analyse
from perception.analysis.cli import main
from perception.analysis.runs import run_closed_loop, run_static, surrogate_closed_loop
from perception.analysis.tables import GROUP_NAMES

__all__ = [
    "GROUP_NAMES",
    "analyse",
    "main",
    "run_closed_loop",
    "run_static",
    "surrogate_closed_loop",
]
