"""The paper's settings (Section V of "Formation-Aware Adaptive Conformalized Perception for
Safe Leader-Follower Multi-Robot Systems"), written once.

The configs, the model's CBF gain, lf-bench and the perception analysis read these; values
the paper does not give are lf-env's own and live with their configs.
"""

from __future__ import annotations

__all__ = [
    "BUFFER",
    "CALIBRATION_RUNS",
    "CAMERA_OFFSET_M",
    "CBF_GAIN",
    "D_MAX_M",
    "D_MIN_M",
    "FOV_RAD",
    "GLOBAL_HIGH_MISCOVERAGE",
    "GLOBAL_LOW_MISCOVERAGE",
    "K_ALPHA",
    "K_L",
    "MISCOVERAGE",
    "NUM_BEARING_BINS",
    "PAPER_SUCCESS",
    "RISK_AWARE",
    "RISK_THRESHOLDS",
    "TRIALS",
]

#: Camera offset d ahead of the follower's centre, m.
CAMERA_OFFSET_M = 0.254
#: Range limits of the perception-safe set, m.
D_MIN_M = 0.3
D_MAX_M = 3.0
#: Horizontal field of view 2 psi_max, rad.
FOV_RAD = 1.52
#: Gains of the formation controller (eq:controller).
K_L = 3.0
K_ALPHA = 1.85
#: Class-K gain gamma of every CBF.
CBF_GAIN = 3.0
#: Bearing classes of the network over the FOV.
NUM_BEARING_BINS = 21
#: Mondrian thresholds tau on h(x_hat) (high, medium, low risk).
RISK_THRESHOLDS = (0.1, 0.45)
#: Risk-aware per-group miscoverage delta (high, medium, low risk).
MISCOVERAGE = (0.01, 0.10, 0.45)
#: Smooth-margin buffer epsilon.
BUFFER = 0.12
#: The global baselines: calibrated on the low-risk group only (optimistic) or the
#: high-risk group only (pessimistic), with that group's delta.
GLOBAL_LOW_MISCOVERAGE = 0.45
GLOBAL_HIGH_MISCOVERAGE = 0.01
#: The risk-aware calibration's settings: ``RiskAwareMondrianCP(**paper.RISK_AWARE)``.
RISK_AWARE = {"thresholds": RISK_THRESHOLDS, "miscoverage": MISCOVERAGE, "buffer": BUFFER}
#: Independent calibration runs and test trials per method.
CALIBRATION_RUNS = 450
TRIALS = 100
#: Success rates the paper reports (Gazebo, camera pipeline, 100 trials each).
PAPER_SUCCESS = {"risk_aware": 0.95, "nominal": 0.04, "global_low": 0.23, "global_high": 0.73}
