"""The surrogate estimator's camera-perception error model and its named, fitted presets."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lf_env import paper
from lf_env.checks import finite as _finite
from lf_env.checks import non_negative as _non_negative
from lf_env.checks import positive as _positive

__all__ = ["SENSOR_PRESETS_FILE", "SENSOR_PRESETS", "SENSOR_PRESET_PROVENANCE", "SensorConfig"]


@dataclass(frozen=True)
class SensorConfig:
    """Camera-perception error model of the surrogate estimator (see lf_env.sensors).

    The error structure follows docs/conventions.md §9: the leader's image is cut by the FOV edge,
    which biases the bounding-box bearing toward the image centre and widens its spread;
    depth noise grows with L^2 and mixes in background once the box is cut; the bearing is
    quantised into ``num_bearing_bins`` classes over the FOV; errors are AR(1)-correlated.

    The defaults are :data:`SENSOR_PRESETS` ``["default"]``: the fit (maximum likelihood
    per step, ``perception.fit``) of lf-env's default camera pipeline (the learned
    detector, the two-type bearing network, the median depth of the detection's pixels) on
    the default camera world (the realistic scene) in closed loop under the nominal
    controller, ``python -m perception.analysis --pipeline default --preset default``;
    ``SENSOR_PRESET_PROVENANCE["default"]`` records what it was fitted to. Notable
    findings of that fit (docs/camera.md): the range noise is small and grows slowly with
    L^2 (the median of the leader's own pixels); the network shows little inward bias while
    the leader is cut inside the FOV, but its errors widen once the edge cuts the leader,
    which the fit expresses as a wide cut noise (``bearing_noise_cut_rad`` about 1 rad at
    a full cut); its closed-loop error autocorrelation is not positive (quantisation limit
    cycles), so the fitted correlation is 0.

    Attributes:
        leader_half_width_m: Half width of the leader's visible body, metres (ROSbot 2 Pro
            is about 0.2 m wide and 0.24 m long).
        num_bearing_bins: Bearing classes over the FOV (paper: 21).
        bearing_noise_rad: Std of the classifier's pre-quantisation bearing noise when the
            leader is fully visible.
        bearing_noise_cut_rad: Extra std when the leader is cut, scaled by the cut fraction.
        misclass_prob: Per-step probability of a one-bin misclassification when fully visible.
        misclass_prob_cut: Same when fully cut (interpolated by cut fraction).
        range_noise_m: Range noise std at L = 0 (metres).
        range_noise_quad: Coefficient of the L^2 growth of the range std (1/m).
        range_bias_cut: Relative over-estimate of range from background pixels when cut
            (fraction of L at full cut).
        range_z_depth: The range is a z-depth (the mean depth along the optical axis, with
            no conversion to a distance by cos phi_hat, as the paper's estimator):
            ``L_hat = L cos(phi) + ...``, short by L (1 - cos phi) off the image centre.
        range_bias_m: Constant range bias, m (e.g. the leader's visible surface lies nearer
            than its centre, and a loose box mixes in the background).
        correlation: AR(1) coefficient of the error processes per control step, in [0, 1).
        heading_noise_rad: Std of the IMU heading noise (own and broadcast).
        detect_min_visible: Smallest visible fraction of the leader's angular width that
            still gives a detection; below it the estimate is flagged invalid.
    """

    leader_half_width_m: float = 0.09
    num_bearing_bins: int = paper.NUM_BEARING_BINS
    bearing_noise_rad: float = 0.0098
    bearing_noise_cut_rad: float = 1.0583
    misclass_prob: float = 0.0001
    misclass_prob_cut: float = 0.0
    range_noise_m: float = 0.0127
    range_noise_quad: float = 0.0028
    range_bias_cut: float = 0.0136
    range_z_depth: bool = False
    range_bias_m: float = -0.0062
    correlation: float = 0.0
    heading_noise_rad: float = 0.01
    detect_min_visible: float = 0.01

    def __post_init__(self) -> None:
        _positive("leader_half_width_m", self.leader_half_width_m)
        if not isinstance(self.num_bearing_bins, int) or self.num_bearing_bins < 1:
            raise ValueError(
                f"num_bearing_bins must be a positive int, got {self.num_bearing_bins!r}"
            )
        for name in (
            "bearing_noise_rad",
            "bearing_noise_cut_rad",
            "range_noise_m",
            "range_noise_quad",
            "range_bias_cut",
            "heading_noise_rad",
        ):
            _non_negative(name, getattr(self, name))
        if not isinstance(self.range_z_depth, bool):
            raise ValueError(f"range_z_depth must be a bool, got {self.range_z_depth!r}")
        _finite("range_bias_m", self.range_bias_m)
        for name in ("misclass_prob", "misclass_prob_cut", "detect_min_visible"):
            value = getattr(self, name)
            _finite(name, value)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        _finite("correlation", self.correlation)
        if not 0.0 <= self.correlation < 1.0:
            raise ValueError(f"correlation must be in [0, 1), got {self.correlation!r}")


#: The fitted presets and what each was fitted to (package data, written by
#: ``python -m perception.analysis --preset NAME``).
SENSOR_PRESETS_FILE = Path(__file__).with_name("sensor_presets.json")


def _load_presets() -> tuple[dict[str, SensorConfig], dict[str, dict[str, Any]]]:
    data = json.loads(SENSOR_PRESETS_FILE.read_text())
    if data.get("format") != "lf_env.sensor_presets/1":
        raise ValueError(f"{SENSOR_PRESETS_FILE}: unknown format {data.get('format')!r}")
    presets = {name: SensorConfig(**e["sensor"]) for name, e in data["presets"].items()}
    return presets, {name: e["fitted_to"] for name, e in data["presets"].items()}


#: Named error models of the surrogate estimator (``override(world, {"sensor": name})``):
#: each is the fit of the camera pipeline of the same name
#: (``perception.pipeline.PIPELINE_PRESETS``) on the default camera world; ``"default"``
#: (lf-env's own pipeline) is :class:`SensorConfig` ``()``.
SENSOR_PRESETS: dict[str, SensorConfig]
#: What each preset was fitted to: the render and camera configuration, the pipeline
#: configuration, the sha256 of the network weights, the command and its seed
#: (``perception.analysis.provenance``; ``tests/test_sensor_presets.py`` checks that they
#: are still the default camera world's).
SENSOR_PRESET_PROVENANCE: dict[str, dict[str, Any]]
SENSOR_PRESETS, SENSOR_PRESET_PROVENANCE = _load_presets()
