"""The fingerprint of a world: what its perception errors depend on, as plain JSON data.

A conformal calibration holds only in the closed loop it was fitted in (docs/conventions.md
§12). :func:`world_fingerprint` names that world: the parts of a :class:`WorldConfig`
that shape the errors and the trajectories they are scored on, and the estimator with
what of the sensor configuration it reads (and, for a camera pipeline, its provenance).
A calibration records it (``fit(..., world=env.unwrapped.world_fingerprint)``) and the
safety-filter wrappers compare it with the env's.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from typing import Any

from lf_env.config.sensor import SensorConfig
from lf_env.config.world import WorldConfig

__all__ = ["FINGERPRINT_PARTS", "world_fingerprint"]

#: The fields of :class:`WorldConfig` a fingerprint holds: the control period, the camera
#: and the safe set (the barriers the risk and the scores are measured with), both robots'
#: limits, the scripted controller's gains, the scenario (leader script and initial
#: states), the timing and the faults; ``sensor`` as the estimator reads it. Left out:
#: ``horizon_s`` (how long an episode runs, not what happens in it), ``num_followers``
#: (a follower's loop does not depend on the followers behind it; which follower a
#: calibration belongs to is in its ``source_``), ``risk_thresholds`` (the wrappers check a
#: calibration's thresholds on their own) and ``terminate_on_violation``.
FINGERPRINT_PARTS = (
    "dt_s", "camera", "safe_set", "follower_limits", "leader_limits", "gains", "scenario",
    "timing", "faults",
)  # fmt: skip

_SENSOR_FIELDS = tuple(f.name for f in dataclasses.fields(SensorConfig))


def _plain(value: Any) -> Any:
    """A config part as JSON data (tuples as lists), as it reads back from a JSON file."""
    data = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    return json.loads(json.dumps(data, allow_nan=False))


def world_fingerprint(
    config: WorldConfig,
    estimator: str = "surrogate",
    *,
    sensor_fields: Sequence[str] | None = None,
    perception: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The fingerprint of the world ``config`` with estimates from ``estimator``.

    Args:
        config: The world's configuration.
        estimator: The estimator's name (``"surrogate"``, ``"camera"``, ``"none"``...).
        sensor_fields: The :class:`SensorConfig` fields the estimator's errors depend on
            (None: all of them, as the surrogate's); the others are left out, so that a
            camera world does not differ by a surrogate-only field.
        perception: What else the estimator's errors depend on, as JSON data (the camera
            pipeline's configuration, its weights' sha256 and the render configuration:
            ``perception.analysis.provenance.camera_world_fingerprint``); None: nothing.

    Returns:
        A JSON-ready dict: ``estimator``, the :data:`FINGERPRINT_PARTS` (each part a dict of
        its fields), ``sensor`` (the chosen fields) and, when given, ``perception``. Two
        worlds with equal configurations and estimators give equal fingerprints.

    Raises:
        ValueError: ``config`` is not a WorldConfig, ``estimator`` not a non-empty string,
            a sensor field unknown, or ``perception`` not a JSON-serialisable mapping.
    """
    if not isinstance(config, WorldConfig):
        raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
    if not isinstance(estimator, str) or not estimator:
        raise ValueError(f"estimator must be a non-empty name, got {estimator!r}")
    fields = _SENSOR_FIELDS if sensor_fields is None else tuple(sensor_fields)
    unknown = [f for f in fields if f not in _SENSOR_FIELDS]
    if unknown:
        raise ValueError(
            f"unknown sensor fields {unknown}; SensorConfig has {list(_SENSOR_FIELDS)}"
        )
    out: dict[str, Any] = {"estimator": estimator}
    out.update({part: _plain(getattr(config, part)) for part in FINGERPRINT_PARTS})
    out["sensor"] = {f: _plain(getattr(config.sensor, f)) for f in fields}
    if perception is not None:
        if not isinstance(perception, Mapping):
            raise ValueError(f"perception must be a mapping or None, got {perception!r}")
        try:
            out["perception"] = _plain(dict(perception))
        except (TypeError, ValueError) as err:
            raise ValueError(f"perception must be JSON-serialisable: {err}") from err
    return out
