"""What a surrogate preset was fitted to, and whether it still describes that world.

Each preset of :data:`lf_env.config.SENSOR_PRESETS` is the fit (``python -m
perception.analysis --pipeline NAME --preset NAME``) of the pipeline of the same name
(:data:`perception.pipeline.PIPELINE_PRESETS`) on the default camera world. lf_env ships
the fitted values with what they were fitted to (``lf_env/config/sensor_presets.json``):
the render and camera configuration, the pipeline configuration, the sha256 of the
network weights, the command and its seed. :func:`preset_mismatches` compares such a
record with today's defaults and weights, so that retraining a network or changing a
default without refitting the preset is seen (``tests/test_sensor_presets.py``).
:func:`camera_world_fingerprint` is the same record of a running camera estimator, as
the world fingerprint a calibration made on its runs carries.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

from lf_env.config import SensorConfig, WorldConfig
from lf_env.config.sensor import SENSOR_PRESETS_FILE

__all__ = [
    "camera_world_fingerprint",
    "fitted_to",
    "preset_mismatches",
    "record_preset",
    "weights_record",
]


def _plain(value: Any) -> Any:
    """A dataclass (nested) as JSON data, exactly as it reads back from a JSON file."""
    data = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    return json.loads(json.dumps(data, default=str))


def _revision() -> str:
    """The git commit of the code that made the fit (``+`` if the tree had changes)."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+" if dirty else "")


def weights_record(config, camera) -> dict[str, dict[str, str]]:
    """The network weights a pipeline runs with: per network (``bearing``, ``detector``)
    the file's name (its path if it is not a shipped one) and its sha256.

    Args:
        config: A :class:`perception.pipeline.PipelineConfig`.
        camera: The :class:`lf_env.config.CameraConfig` (which bearing weights are the
            default depends on the resolution).
    """
    files: dict[str, Path] = {}
    if config.bearing == "net":
        from perception.bearing_net import default_weights

        files["bearing"] = Path(
            config.weights or default_weights(camera.width_px, camera.height_px)
        )
    if config.detector == "net":
        from perception.detector_net import DEFAULT_WEIGHTS

        files["detector"] = Path(config.detector_weights or DEFAULT_WEIGHTS)
    shipped = Path(__file__).resolve().parents[1] / "weights"
    out = {}
    for net, path in files.items():
        path = path.resolve()
        name = path.name if path.parent == shipped else str(path)
        out[net] = {"file": name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    return out


def camera_world_fingerprint(world: WorldConfig, pipeline=None, render=None) -> dict[str, Any]:
    """The world fingerprint (:func:`lf_env.config.world_fingerprint`) of the camera
    estimator: the world's configuration, the sensor fields every frame estimator reads
    (the IMU's) and, as ``perception``, the pipeline configuration, the network weights'
    sha256 (:func:`weights_record`) and the render configuration.

    Args:
        world: The world's configuration.
        pipeline: A :class:`perception.pipeline.PipelineConfig`, a built
            :class:`~perception.pipeline.PerceptionPipeline` (its config; a network it was
            given as an object, not loaded from a file, is recorded as such, without a
            sha256) or None (the default pipeline).
        render: The :class:`lf_env.bullet.RenderConfig` (None: the default).
    """
    from lf_env.bullet import RenderConfig
    from lf_env.config import world_fingerprint
    from lf_env.estimation import IMU_FIELDS
    from perception.pipeline import PerceptionPipeline, PipelineConfig

    given: set[str] = set()
    if isinstance(pipeline, PerceptionPipeline):
        config = pipeline.config
        given = {
            net
            for net, used, meta in (
                ("bearing", config.bearing == "net", pipeline.meta),
                ("detector", config.detector == "net", pipeline.detector_meta),
            )
            if used and not meta
        }
    else:
        config = pipeline or PipelineConfig()
    weights = weights_record(config, world.camera)
    for net in given:
        weights[net] = {"file": "a network object given in code", "sha256": None}
    perception = {
        "pipeline": _plain(config),
        "weights": weights,
        "render": _plain(render or RenderConfig()),
    }
    return world_fingerprint(world, "camera", sensor_fields=IMU_FIELDS, perception=perception)


def fitted_to(
    world: WorldConfig,
    render,
    config,
    pipeline_preset: str,
    command: str,
    seed: int,
    sizes: dict[str, int],
) -> dict[str, Any]:
    """The record of what a fit was made on (see the module docstring).

    Args:
        world: The world of the closed-loop runs (its sensor is the surrogate being
            fitted, and is left out).
        render: The :class:`lf_env.bullet.RenderConfig` of the camera world.
        config: The :class:`perception.pipeline.PipelineConfig` that ran.
        pipeline_preset: The name of the pipeline preset it is.
        command: The command line of the fit.
        seed: Its seed.
        sizes: Its run sizes (episodes, renders).
    """
    parts = _plain(world)
    parts.pop("sensor")
    return {
        "pipeline_preset": pipeline_preset,
        "pipeline": _plain(config),
        "weights": weights_record(config, world.camera),
        "render": _plain(render),
        "camera": parts.pop("camera"),
        "world": parts,
        "command": command,
        "seed": int(seed),
        "sizes": {k: int(v) for k, v in sizes.items()},
        "revision": _revision(),
    }


def preset_mismatches(record: dict[str, Any]) -> list[str]:
    """Where a preset's record no longer describes the default camera world: its pipeline
    configuration against that of the pipeline preset it names, its weights' sha256
    against the files today's pipeline loads, and its render and camera configuration
    against the defaults. An empty list: the fit still stands."""
    from lf_env.bullet import RenderConfig
    from lf_env.config import CameraConfig
    from perception.pipeline import PIPELINE_PRESETS

    name = record["pipeline_preset"]
    if name not in PIPELINE_PRESETS:
        return [f"pipeline preset {name!r} no longer exists"]
    config = PIPELINE_PRESETS[name]
    expected = {
        "pipeline": _plain(config),
        "weights": weights_record(config, CameraConfig()),
        "render": _plain(RenderConfig()),
        "camera": _plain(CameraConfig()),
    }
    out = []
    for part, now in expected.items():
        then = record.get(part)
        if then == now:
            continue
        if isinstance(then, dict) and isinstance(now, dict):
            keys = sorted(k for k in set(then) | set(now) if then.get(k) != now.get(k))
            out += [f"{part}.{k}: fitted with {then.get(k)!r}, now {now.get(k)!r}" for k in keys]
        else:
            out.append(f"{part}: fitted with {then!r}, now {now!r}")
    return out


def record_preset(name: str, sensor: SensorConfig, provenance: dict[str, Any]) -> Path:
    """Write (or replace) the preset ``name`` in lf_env's presets file: the fitted
    :class:`~lf_env.config.SensorConfig` and what it was fitted to. Returns the file."""
    data = json.loads(SENSOR_PRESETS_FILE.read_text())
    data["presets"][name] = {"sensor": _plain(sensor), "fitted_to": provenance}
    data["presets"] = dict(sorted(data["presets"].items()))
    SENSOR_PRESETS_FILE.write_text(json.dumps(data, indent=2) + "\n")
    return SENSOR_PRESETS_FILE
