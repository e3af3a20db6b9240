"""The benchmark of conditions: the registry, conditions files, the suite end to end, its
determinism, and the paper cell against lf-bench reproduce."""

from __future__ import annotations

import json
import warnings

import pytest

from lf_bench import cli
from lf_bench.conditions import CONDITIONS, DEFAULT_CONDITION, Condition, load_conditions
from lf_bench.config import ProtocolConfig
from lf_bench.metrics import CAUSES
from lf_bench.report import run_reproduction
from lf_bench.suite import cell_config, run_suite, write_suite
from lf_env.config import SENSOR_PRESETS, WorldConfig

TINY = dict(trials=3, calibration_runs=12, methods=("nominal", "global_low", "risk_aware"),
            world=WorldConfig(horizon_s=8.0))  # fmt: skip
SUITE_KEYS = {"success_rate", "success_ci95", "failure_causes", "mean_margin", "quantiles",
              "e_L_mean", "e_alpha_mean", "coverage_by_group", "per_seed", "coverage_test",
              "certificate", "certified", "validity", "mean_intervention"}  # fmt: skip


def test_registry_has_every_condition_with_a_reason_and_a_source():
    assert len(CONDITIONS) >= 8 and DEFAULT_CONDITION == "paper"
    for name, cond in CONDITIONS.items():
        assert cond.name == name and len(cond.description) > 40 and cond.source
        world = cond.world()
        assert world != WorldConfig() or name == "improved_range", name
    assert CONDITIONS["paper"].world().sensor == SENSOR_PRESETS["paper"]
    assert CONDITIONS["paper"].world().sensor.range_z_depth
    assert CONDITIONS["latency_100ms_15hz"].world().timing.frame_rate_hz == 15.0


def test_conditions_round_trip_through_a_file(tmp_path):
    for name in ("a.json", "a.toml"):
        original = {c.name: c for c in CONDITIONS.values()}
        path = tmp_path / name
        renamed = {f"my_{k}": v.to_dict() for k, v in original.items()}
        if name.endswith(".json"):
            path.write_text(json.dumps(renamed))
        else:
            path.write_text(_toml(renamed))
        loaded = load_conditions(path)
        for k, v in original.items():
            mine = loaded[f"my_{k}"]
            assert mine.world() == v.world() and mine.pipeline_spec() == v.pipeline_spec()
            assert mine.description == v.description


def _toml(table: dict) -> str:
    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{json.dumps(k)} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)

    out = []
    for name, entry in table.items():
        out.append(f"[{name}]")
        out += [f"{k} = {value(v)}" for k, v in entry.items()]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('{"x": {"description": "d", "source": "s", "overides": {}}}',
         r"unknown keys \['overides'\]; valid keys are \['description'"),
        ('{"x": {"description": "d"}}', r"needs \['source'\]"),
        ('{"x": {"description": "d", "source": "s", "overrides": {"timing.latncy_s": 1}}}',
         r"timing has no field 'latncy_s'; expected one of \['frame_rate_hz', 'latency_s'\]"),
        ('{"x": {"description": "d", "source": "s", "overrides": {"sensor": "nope"}}}',
         r"unknown sensor preset 'nope'"),
        ('{"x": {"description": "d", "source": "s", "pipeline": "magic"}}',
         r"unknown pipeline 'magic'"),
        ('{"x": {"description": "d", "source": "s", "pipeline": {"bearing_net": 1}}}',
         r"unknown pipeline settings \['bearing_net'\]"),
        ('{"paper": {"description": "d", "source": "s"}}', r"'paper' is a built-in"),
        ("[1, 2]", "expected a table of conditions"),
        ("{not json", "not valid JSON"),
    ],
)  # fmt: skip
def test_bad_conditions_files_are_one_line_errors(tmp_path, content, match):
    path = tmp_path / "c.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        load_conditions(path)


def test_cli_bad_condition_names_exit_2_listing_the_valid_ones(tmp_path, capsys):
    for argv in (
        ["suite", "--conditions", "paper,nope", "--out", str(tmp_path / "s")],
        ["reproduce", "--condition", "nope", "--out", str(tmp_path / "r")],
        ["suite", "--conditions-file", str(tmp_path / "missing.toml"), "--out", str(tmp_path)],
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("lf-bench: error:")
    with pytest.raises(SystemExit):
        cli.main(["suite", "--conditions", "paper,nope", "--out", str(tmp_path / "s")])
    assert "expected one of" in capsys.readouterr().err and "latency_50ms" in str(CONDITIONS)


@pytest.fixture(scope="module")
def tiny_suite():
    conds = [CONDITIONS["paper"], CONDITIONS["latency_100ms_15hz"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_suite(conds, [1, 2], ProtocolConfig(**TINY), jobs=1, progress=False)


def test_tiny_suite_schema_and_files(tiny_suite, tmp_path):
    paths = write_suite(tiny_suite, tmp_path)
    names = {p.name for p in paths}
    assert {"suite.json", "suite.md", "fig_suite_success.png", "fig_suite_margin_tracking.png",
            "fig_suite_scores.png", "fig_suite_coverage.png"} <= names  # fmt: skip
    data = json.loads((tmp_path / "suite.json").read_text())
    assert data["complete"] and data["config"]["seeds"] == [1, 2]
    assert list(data["conditions"]) == ["paper", "latency_100ms_15hz"]
    for cond in data["conditions"].values():
        assert {"description", "source", "overrides", "methods", "scores"} <= set(cond)
        assert list(cond["methods"]) == list(TINY["methods"])
        for m, e in cond["methods"].items():
            assert SUITE_KEYS <= set(e), m
            assert e["trials"] == 6 and len(e["per_seed"]) == 2
            assert set(e["failure_causes"]) == set(CAUSES)
        assert cond["methods"]["nominal"]["quantiles"] is None
        assert len(cond["methods"]["risk_aware"]["quantiles"]) == 3
        assert len(set(cond["methods"]["global_low"]["quantiles"])) == 1
    md = (tmp_path / "suite.md").read_text()
    assert "| nominal |" in md and "latency_100ms_15hz" in md and "V" in md
    assert not list(tmp_path.glob(".partial-*"))


def test_the_paper_cell_equals_lf_bench_reproduce(tiny_suite):
    cell = next(c for c in tiny_suite["_cells"] if c["condition"] == "paper" and c["seed"] == 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_reproduction(cell_config(ProtocolConfig(**TINY), CONDITIONS["paper"], 1),
                               progress=False)  # fmt: skip
    assert json.dumps(run.summary, sort_keys=True) == json.dumps(cell["summary"], sort_keys=True)


def test_suite_is_deterministic_and_independent_of_jobs(tiny_suite):
    conds = [CONDITIONS["paper"], CONDITIONS["latency_100ms_15hz"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = run_suite(conds, [1, 2], ProtocolConfig(**TINY), jobs=2, progress=False)
    assert json.dumps(again["conditions"], sort_keys=True) == json.dumps(
        tiny_suite["conditions"], sort_keys=True
    )


def test_suite_refuses_repeated_seeds_and_no_conditions():
    with pytest.raises(ValueError, match="seeds must not repeat"):
        run_suite([CONDITIONS["paper"]], [0, 0], ProtocolConfig(**TINY), progress=False)
    with pytest.raises(ValueError, match="at least one condition"):
        run_suite([], [0], ProtocolConfig(**TINY), progress=False)


def test_cli_suite_end_to_end(tmp_path, capsys):
    conds = tmp_path / "mine.toml"
    conds.write_text('[slow_camera]\ndescription = "a 10 Hz camera, whose frames are every '
                     'other control step"\nsource = "a test"\n'
                     'overrides = { "timing.frame_rate_hz" = 10.0 }\n')  # fmt: skip
    argv = ["suite", "--conditions", "improved_range,slow_camera", "--conditions-file",
            str(conds), "--trials", "2", "--calibration-runs", "8", "--methods",
            "nominal,risk_aware", "--set", "horizon_s=6.0", "--no-figures", "--quiet",
            "--jobs", "1", "--out", str(tmp_path / "out")]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "| method | improved_range | slow_camera |" in out and ".png" not in out
    data = json.loads((tmp_path / "out" / "suite.json").read_text())
    assert data["conditions"]["slow_camera"]["overrides"] == {"timing.frame_rate_hz": 10.0}


def test_condition_validation():
    with pytest.raises(ValueError, match="a condition name must be"):
        Condition("bad name", "d", "s")
    with pytest.raises(ValueError, match="description must be a non-empty string"):
        Condition("x", "", "s")


def test_a_cells_pipeline_and_render_take_the_command_lines_after_the_conditions():
    from dataclasses import replace

    edge = Condition("edge_cam", "d", "s", {}, pipeline="edge_bias", render={"scene.props": False})
    base = ProtocolConfig(**TINY, estimator="camera")
    cell = cell_config(base, edge, 0)
    assert cell.pipeline == "edge_bias" and cell.render == {"scene.props": False}
    mine = replace(base, pipeline="hsv", render={"scene.style": "primitive"})
    cell = cell_config(mine, edge, 0)
    assert cell.pipeline == "hsv"
    assert cell.render == {"scene.props": False, "scene.style": "primitive"}
    cell = cell_config(replace(base, render={"scene.props": True}), edge, 0)
    assert cell.render == {"scene.props": True} and cell.pipeline == "edge_bias"


def test_the_suite_records_a_camera_world_given_for_every_cell(tmp_path):
    from dataclasses import replace

    base = replace(ProtocolConfig(**TINY), pipeline="hsv", render={"scene.style": "primitive"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = run_suite([CONDITIONS["paper"]], [0], base, progress=False)
    assert result["config"]["pipeline"] == "hsv"
    assert result["config"]["render"] == {"scene.style": "primitive"}
    write_suite(result, tmp_path, figures=False)
    md = (tmp_path / "suite.md").read_text()
    assert "Every cell's camera world, after its condition's: pipeline `\"hsv\"`" in md
    plain = ProtocolConfig(**TINY)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = run_suite([CONDITIONS["paper"]], [0], plain, progress=False)
    assert "pipeline" not in result["config"] and "render" not in result["config"]
