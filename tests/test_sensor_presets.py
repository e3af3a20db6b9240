"""The surrogate presets: each the fit of its pipeline on today's default camera world.

A preset records what it was fitted to (lf_env/config/sensor_presets.json); these tests fail
when that record no longer matches the pipeline configuration and the weights it names, so
that retraining a network or changing a pipeline, render or camera default without refitting
the presets (``python -m perception.analysis --pipeline NAME --preset NAME``) fails CI.
"""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest

from lf_env.config import (
    SENSOR_PRESET_PROVENANCE,
    SENSOR_PRESETS,
    SENSOR_PRESETS_FILE,
    SensorConfig,
)

pytest.importorskip("torch")

from perception.analysis.provenance import preset_mismatches  # noqa: E402
from perception.pipeline import PIPELINE_PRESETS  # noqa: E402


def test_every_preset_is_the_fit_of_its_pipeline_on_the_default_camera_world():
    assert set(SENSOR_PRESETS) == {"default", "improved_range", "paper", "edge_bias"}
    for name, record in SENSOR_PRESET_PROVENANCE.items():
        assert record is not None, f"preset {name!r} records nothing it was fitted to"
        assert record["pipeline_preset"] == name and name in PIPELINE_PRESETS
        assert preset_mismatches(record) == [], name
        assert f"--pipeline {name} --preset {name}" in record["command"], record["command"]
        assert isinstance(record["seed"], int) and record["sizes"]["episodes"] > 0
        assert record["render"]["scene"]["style"] == "realistic"


def test_the_default_sensor_config_is_the_default_pipelines_fit():
    assert SensorConfig() == SENSOR_PRESETS["default"]
    shipped = json.loads(SENSOR_PRESETS_FILE.read_text())["presets"]
    fields = {f.name for f in dataclasses.fields(SensorConfig)}
    for name in SENSOR_PRESETS:  # every field fitted or stated: no default fills a gap
        assert set(shipped[name]["sensor"]) == fields, name


def test_a_retrained_network_or_a_changed_default_is_seen():
    record = SENSOR_PRESET_PROVENANCE["paper"]
    cases = {
        "weights.bearing": ("weights", "bearing", "sha256", "0" * 64),
        "weights.detector": ("weights", "detector", "sha256", "0" * 64),
        "pipeline.range_box": ("pipeline", "range_box", None, "central"),
        "render.scene": ("render", "scene", "style", "primitive"),
        "camera.width_px": ("camera", "width_px", None, 224),
    }
    for expected, (part, key, sub, value) in cases.items():
        changed = copy.deepcopy(record)
        if sub is None:
            changed[part][key] = value
        else:
            changed[part][key][sub] = value
        found = preset_mismatches(changed)
        assert len(found) == 1 and found[0].startswith(expected + ":"), (expected, found)
    gone = dict(copy.deepcopy(record), pipeline_preset="gone")
    assert preset_mismatches(gone) == ["pipeline preset 'gone' no longer exists"]


def test_preset_records_only_the_default_camera_world(capsys):
    from perception.analysis.cli import main

    for argv in (
        ["--out", "x", "--pipeline", "default", "--preset", "paper"],
        ["--out", "x", "--pipeline", "paper", "--preset", "paper", "--scene", "primitive"],
        ["--out", "x", "--pipeline", "paper", "--preset", "paper", "--detector", "hsv"],
    ):
        with pytest.raises(SystemExit):
            main(argv)
        assert "records the fit of --pipeline" in capsys.readouterr().err
