"""The one validation helper module (lf_env.checks) and the configs that use it: the
world's, the camera world's and the perception pipeline's."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import checks as check
from lf_env.bullet.config import DepthNoiseConfig, ImageNoiseConfig, SceneConfig
from perception.detector import ColourTarget
from perception.pipeline import PipelineConfig


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: check.choice("mode", "x", ("a", "b", "c")), r"mode must be 'a', 'b' or 'c'"),
        (lambda: check.choice("mode", 0, (None, "rgb_array")), r"be None or 'rgb_array', got 0"),
        (lambda: check.int_at_least("n", 0, 1), r"n must be an int >= 1, got 0"),
        (lambda: check.int_at_least("n", 2.0, 1), r"n must be an int >= 1, got 2.0"),
        (lambda: check.int_at_least("n", True, 1), r"n must be an int >= 1, got True"),
        (lambda: check.tuple_of("size", (1.0, 2.0), 3, check.positive, "(l, w, h)"),
         r"size must be a tuple \(l, w, h\) of 3 entries, got \(1.0, 2.0\)"),
        (lambda: check.tuple_of("size", (1.0, -2.0, 1.0), 3, check.positive, "(l, w, h)"),
         r"size must be > 0, got -2.0"),
        (lambda: check.pair("r", [0.0, 1.0]), r"r must be a tuple \(low, high\)"),
        (lambda: check.pair("r", (0.0, float("nan"))), r"r must be a finite number, got nan"),
        (lambda: check.interval("r", (2.0, 1.0)), r"r must be \(low, high\) with -inf <= low"),
        (lambda: check.interval("r", (0.0, 3.0), 0.0, 2.0), r"high <= 2.0, got \(0.0, 3.0\)"),
        (lambda: check.positive_or_none("f", 0.0), r"f must be None or a finite number > 0"),
        (lambda: check.positive_or_none("f", True), r"f must be None or a finite number > 0"),
    ],
)  # fmt: skip
def test_helpers_name_the_field_and_what_they_got(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_helpers_accept_what_they_promise():
    check.choice("render_mode", None, (None, "rgb_array"))
    assert check.int_at_least("n", np.int64(3), 1) == 3
    assert check.pair("r", (0, 1.5)) == (0, 1.5)
    check.interval("r", (1.0, 1.0), 0.0, 2.0)
    check.positive_or_none("f", 2)


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: SceneConfig(leader_size_m=(0.2, 0.2)), r"leader_size_m must be a tuple \(length"),
        (lambda: SceneConfig(follower_size_m=(0.5, 0.0, 0.2)), r"follower_size_m must be > 0"),
        (lambda: SceneConfig(ground_rgb=(0.1, 0.2)), r"ground_rgb must be a tuple \(red, green"),
        (lambda: SceneConfig(track_points=16.0), r"track_points must be an int >= 16"),
        (lambda: DepthNoiseConfig(smooth_grid=(3, 1)), r"smooth_grid must be an int >= 2, got 1"),
        (lambda: DepthNoiseConfig(enabled=1), r"enabled must be a bool \(True or False\), got 1"),
        (lambda: ImageNoiseConfig(shadows="no"), r"shadows must be a bool"),
        (lambda: ImageNoiseConfig(ambient_range=(0.5, 2.5)), r"ambient_range must be \(low,"),
        (lambda: PipelineConfig(central_fraction=0.0), r"central_fraction must be in \(0, 1\]"),
        (lambda: PipelineConfig(central_fraction="half"), r"central_fraction must be a finite"),
        (lambda: PipelineConfig(min_area_px=0), r"min_area_px must be an int >= 1, got 0"),
        (lambda: PipelineConfig(euclidean="yes"), r"euclidean must be a bool"),
        (lambda: PipelineConfig(surface_offset_m=float("inf")), r"surface_offset_m must be a fin"),
        (lambda: PipelineConfig(target="red"), r"target must be a ColourTarget, got 'red'"),
        (lambda: PipelineConfig(bearing="magic"), r"bearing must be 'net' or 'box', got 'magic'"),
        (lambda: ColourTarget(hue_deg="red"), r"hue_deg must be a finite number, got 'red'"),
        (lambda: ColourTarget(hue_deg=360.0), r"hue_deg must be in \[0, 360\), got 360.0"),
        (lambda: ColourTarget(hue_tol_deg=0.0), r"hue_tol_deg must be > 0, got 0.0"),
        (lambda: ColourTarget(hue_tol_deg=200.0), r"hue_tol_deg must be in \(0, 180\]"),
        (lambda: ColourTarget(min_value=1.5), r"min_value must be in \[0, 1\], got 1.5"),
    ],
)  # fmt: skip
def test_configs_validate_through_the_helpers(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()
