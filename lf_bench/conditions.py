"""Conditions: named physical settings of the perception, timing and actuation under which
lf-bench compares the methods.

A condition overrides the world, the camera pipeline and the rendered scene, with a
one-line physical reason and its source; nothing is tuned to make a method win or lose.
Users add conditions from a TOML or JSON file (docs/benchmark.md, "Conditions files").
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lf_env.config import WorldConfig, override

__all__ = [
    "CONDITIONS",
    "DEFAULT_CONDITION",
    "Condition",
    "get_condition",
    "load_conditions",
]

_KEYS = ("description", "source", "overrides", "pipeline", "render")


@dataclass(frozen=True)
class Condition:
    """One named physical setting.

    Attributes:
        name: Identifier (letters, digits, ``_`` and ``-``).
        description: One line: what is physically different, and why it matters.
        source: Where the setting's values come from.
        overrides: ``{"part.field": value}`` overrides of the world (every estimator).
        pipeline: The perception pipeline of the camera estimator: a name of
            ``perception.pipeline.PIPELINE_PRESETS``, or ``PipelineConfig`` fields (empty:
            the default pipeline).
        render: ``{"part.field": value}`` overrides of the camera estimator's ``RenderConfig``.
    """

    name: str
    description: str
    source: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    pipeline: str | Mapping[str, Any] = field(default_factory=dict)
    render: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (
            not isinstance(self.name, str)
            or not self.name
            or not all(c.isalnum() or c in "_-" for c in self.name)
        ):
            raise ValueError(
                f"a condition name must be letters, digits, '_' or '-', got {self.name!r}"
            )
        for key in ("description", "source"):
            value = getattr(self, key)
            if not isinstance(value, str) or not value.strip():
                raise ValueError(f"condition {self.name!r}: {key} must be a non-empty string")
        for key in ("overrides", "pipeline", "render"):
            if key == "pipeline" and isinstance(self.pipeline, str):
                continue
            if not isinstance(getattr(self, key), Mapping):
                raise ValueError(
                    f"condition {self.name!r}: {key} must be a table of settings, got "
                    f"{getattr(self, key)!r}"
                )
        try:
            self.world(WorldConfig())
        except ValueError as exc:
            raise ValueError(f"condition {self.name!r}: {exc}") from None
        self._check_pipeline()

    def world(self, base: WorldConfig | None = None) -> WorldConfig:
        """``base`` (default: the default world) with this condition's overrides."""
        return override(base or WorldConfig(), dict(self.overrides))

    def _check_pipeline(self) -> None:
        from dataclasses import fields

        from perception.pipeline import PIPELINE_PRESETS, PipelineConfig

        if isinstance(self.pipeline, str):
            if self.pipeline not in PIPELINE_PRESETS:
                raise ValueError(
                    f"condition {self.name!r}: unknown pipeline {self.pipeline!r}; expected one "
                    f"of {sorted(PIPELINE_PRESETS)} or a table of PipelineConfig fields"
                )
            return
        allowed = {f.name for f in fields(PipelineConfig)}
        bad = sorted(set(self.pipeline) - allowed)
        if bad:
            raise ValueError(
                f"condition {self.name!r}: unknown pipeline settings {bad}; expected some of "
                f"{sorted(allowed)}"
            )

    def pipeline_spec(self) -> str | dict | None:
        """The pipeline as :class:`lf_bench.config.ProtocolConfig` takes it."""
        if isinstance(self.pipeline, str):
            return self.pipeline
        return dict(self.pipeline) or None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {
            "description": self.description,
            "source": self.source,
            "overrides": dict(self.overrides),
            "pipeline": self.pipeline if isinstance(self.pipeline, str) else dict(self.pipeline),
            "render": dict(self.render),
        }


_BUILTIN = (
    Condition(
        "paper",
        "The paper's estimators: bearing = the network's bin centre, range = the mean z-depth "
        "of the whole bounding box (no cos(phi_hat) conversion, no surface offset), so the "
        "range is short by about L (1 - cos phi) toward the image edge.",
        "The paper, Section V (perception pipeline); the surrogate's preset 'paper' is the "
        "error model fitted to that pipeline on the camera estimator (perception.analysis).",
        {"sensor": "paper"},
        "paper",
    ),
    Condition(
        "improved_range",
        "The central-box range: mean depth of the central half box, converted to a "
        "distance with cos(phi_hat), plus the leader's surface-to-centre offset (0.031 m rmse "
        "against the paper's 0.159 m on the primitive scene).",
        "perception/README.md (range study, 1,995 renders); the surrogate preset "
        "'improved_range' is the surrogate fitted to that pipeline (perception.analysis).",
        {"sensor": "improved_range"},
        "improved_range",
    ),
    Condition(
        "edge_bias",
        "Bearing from the detector's box centre instead of a network: once the FOV edge cuts "
        "the leader, the visible box's centre moves toward the image centre, an inward bias "
        "that claims more margin than there is (the mechanism the paper's method targets).",
        "docs/conventions.md §9 (box-centre bias); the preset 'edge_bias' is the surrogate "
        "fitted to the camera pipeline with bearing='box' (perception.analysis).",
        {"sensor": "edge_bias"},
        "edge_bias",
    ),
    Condition(
        "latency_50ms",
        "A 50 ms old estimate: exposure, USB transfer, inference and ROS transport of an "
        "onboard RGB-D + CNN stack; at the setpoint steps phi changes by about 3 rad/s.",
        "The 50-150 ms camera-to-controller latencies of onboard RGB-D stacks "
        "(docs/estimation.md); lf_env.config.TimingConfig.",
        {"timing.latency_s": 0.05},
    ),
    Condition(
        "latency_100ms_15hz",
        "A 15 Hz camera whose estimate arrives 100 ms after its frame: a loaded onboard "
        "computer running the detector and the network at the camera's reduced rate.",
        "RGB-D cameras stream at 15, 30 or 60 fps (e.g. Intel RealSense D400 modes); the upper "
        "end of the 50-150 ms latencies of onboard stacks.",
        {"timing.latency_s": 0.1, "timing.frame_rate_hz": 15.0},
    ),
    Condition(
        "actuation_limited",
        "The follower's velocity controller ramps its speed: 1 m/s^2 and 4 rad/s^2, so a "
        "commanded turn takes about half a second to build up; the shield assumes instant "
        "response.",
        "Husarion ROSbot 2 / PRO stock diff_drive_controller limits (husarion/rosbot_ros, "
        "rosbot_controller/config/rosbot/diff_drive_controller.yaml); lf_env.config.RobotLimits.",
        {"follower_limits.accel_max_mps2": 1.0, "follower_limits.yaw_accel_max_radps2": 4.0},
    ),
    Condition(
        "far_formation",
        "The formation held at 2.5 m, near D_max = 3 m, where RGB-D depth noise (growing with "
        "the square of the range) and the range barrier h2 matter.",
        "Depth noise of structured-light and stereo RGB-D sensors grows about quadratically "
        "with range (Khoshelham & Oude Elberink, Sensors 2012, for the Kinect); D_max from the "
        "paper.",
        {"scenario.l_d_m": 2.5, "scenario.init_l_range_m": (2.2, 2.8)},
    ),
    Condition(
        "detection_dropout",
        "The detector loses the leader in 10 % of frames, in bursts of 5 frames (0.25 s) on "
        "average: motion blur and partial occlusion; the last valid estimate is held.",
        "The order of the per-frame recall (about 0.9) of real-time CNN detectors on small "
        "objects in video, and the burstiness of their misses (temporal video-detection "
        "evaluation, e.g. arXiv:1912.10406); lf_env.config.FaultConfig.",
        {"faults.dropout_rate": 0.1, "faults.dropout_mean_frames": 5.0},
    ),
    Condition(
        "wide_leader",
        "A Jackal-size leader (0.43 m wide instead of the ROSbot's 0.20 m): the FOV edge cuts "
        "it earlier (|phi| > psi_max - atan(w / L)), so the box-centre bias starts further "
        "inside the image.",
        "Clearpath Jackal datasheet (508 x 430 x 250 mm); docs/conventions.md §9.",
        {"sensor.leader_half_width_m": 0.215},
        {},
        {"scene.leader_size_m": (0.508, 0.430, 0.250)},
    ),
)

#: The built-in conditions by name.
CONDITIONS: dict[str, Condition] = {c.name: c for c in _BUILTIN}
#: What ``lf-bench reproduce`` runs unless told otherwise: the paper's own system.
DEFAULT_CONDITION = "paper"


def get_condition(name: str, extra: Mapping[str, Condition] | None = None) -> Condition:
    """A condition by name (built-in, or from ``extra``), with the valid names on error."""
    table = {**CONDITIONS, **(extra or {})}
    if name not in table:
        raise ValueError(f"unknown condition {name!r}; expected one of {sorted(table)}")
    return table[name]


def load_conditions(path: str | Path) -> dict[str, Condition]:
    """Conditions from a TOML (``.toml``) or JSON file (see the module docstring).

    Raises:
        ValueError: an unreadable file, a bad key (the message lists the valid ones), a
            name that is also a built-in condition, or a setting a part rejects.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read the conditions file {str(path)!r}: {exc.strerror}") from None
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            raw = tomllib.loads(text)
        else:
            raw = json.loads(text)
    except (ValueError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"{path}: not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {exc}"
        ) from None
    if not isinstance(raw, dict) or not raw:
        raise ValueError(
            f"{path}: expected a table of conditions by name, got {type(raw).__name__}"
        )
    out: dict[str, Condition] = {}
    for name, entry in raw.items():
        if name in CONDITIONS:
            raise ValueError(f"{path}: {name!r} is a built-in condition; choose another name")
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: condition {name!r} must be a table, got {entry!r}")
        bad = sorted(set(entry) - set(_KEYS))
        if bad:
            raise ValueError(
                f"{path}: condition {name!r} has unknown keys {bad}; valid keys are {list(_KEYS)}"
            )
        missing = [k for k in ("description", "source") if k not in entry]
        if missing:
            raise ValueError(f"{path}: condition {name!r} needs {missing}")
        try:
            out[name] = Condition(name, **{k: _tuples(v) for k, v in entry.items()})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from None
    return out


def _tuples(value: Any) -> Any:
    """JSON and TOML give lists where the configs want tuples (ranges, sizes)."""
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value
