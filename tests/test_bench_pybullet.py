"""lf-bench with the camera estimator: the real camera pipeline in the protocol's loop."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("torch")

from lf_bench import cli  # noqa: E402
from lf_bench.config import ProtocolConfig  # noqa: E402
from lf_bench.rollout import rollout  # noqa: E402
from lf_env.config import WorldConfig  # noqa: E402
from lf_env.core import World  # noqa: E402

TINY = dict(
    calibration_runs=3,
    trials=2,
    methods=("nominal", "risk_aware"),
    seed=2,
    world=WorldConfig(horizon_s=5.0),
)


def test_estimator_is_validated():
    assert ProtocolConfig().estimator == "surrogate"
    assert ProtocolConfig(estimator="camera").to_dict()["estimator"] == "camera"
    with pytest.raises(ValueError, match=r"estimator must be one of \('surrogate', .*'gazebo'"):
        ProtocolConfig(estimator="gazebo")
    with pytest.raises(ValueError, match="estimator must be one of"):
        ProtocolConfig(estimator="none")


def test_protocol_import_stays_free_of_torch_and_pybullet():
    code = (
        "import sys, lf_bench.protocol, lf_bench.report; "
        "print('torch' in sys.modules, 'pybullet' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_cli_camera_end_to_end_and_deterministic(tmp_path, capsys):
    args = [
        "reproduce", "--estimator", "camera", "--calibration-runs", "2", "--trials", "1",
        "--methods", "nominal,risk_aware", "--seed", "2", "--set", "horizon_s=2.0", "--quiet",
        "--render-workers", "0",  # in this process (the workers: the test below)
        "--certify-runs", "2",
    ]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main([*args, "--out", str(tmp_path / "a")]) == 0
        assert cli.main([*args, "--out", str(tmp_path / "b"), "--no-figures"]) == 0
    printed = capsys.readouterr().out
    assert "| risk_aware |" in printed
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert a["complete"] and a["config"]["estimator"] == "camera"
    assert set(a["methods"]) == {"nominal", "risk_aware"}
    assert a["methods"] == b["methods"] and a["calibration"] == b["calibration"]
    for name in ("trials.csv", "summary.md", "fig_sim1_success.png"):
        assert (tmp_path / "a" / name).exists()
    assert "Estimator `camera`" in (tmp_path / "a" / "summary.md").read_text()
    assert (tmp_path / "a" / "trials.csv").read_text() == (
        tmp_path / "b" / "trials.csv"
    ).read_text()


def test_camera_estimates_differ_from_the_surrogate():
    seeds = [5, 6, 7]
    fast = rollout(ProtocolConfig(**TINY), seeds, ["oracle"] * 3)
    cam = rollout(
        ProtocolConfig(**TINY, estimator="camera", render_workers=0), seeds, ["oracle"] * 3
    )
    # Same seeds: same initial states (the controls then follow each estimator's estimate).
    np.testing.assert_array_equal(fast.x_true[0], cam.x_true[0])
    assert np.all(np.isfinite(cam.x_hat))
    assert not np.allclose(fast.x_hat, cam.x_hat)
    err = np.abs(cam.x_hat - cam.x_true)
    assert np.median(err[..., 0]) < 0.1 and np.median(err[..., 2]) < 0.05  # a real estimate


def test_camera_estimator_skips_worlds_not_needed():
    wcfg = ProtocolConfig(**TINY).world_config()
    world = World(wcfg, 2, estimator="camera", estimator_kwargs={"workers": 0})
    try:
        s0 = world.reset(seeds=[0, 1])
        assert s0.x_hat.shape == (2, 1, 3) and s0.detected.all()
        assert (s0.steps_since_detection == 0).all()
        s1 = world.step(np.zeros((2, 1, 2)), need=np.array([True, False]))
        assert s1.detected[0, 0] and s1.steps_since_detection[0, 0] == 0
        # World 1 not needed: not rendered, its last estimate held and flagged invalid.
        assert not s1.detected[1, 0] and s1.steps_since_detection[1, 0] == 1
        np.testing.assert_array_equal(s1.x_hat[1], s0.x_hat[1])
        s2 = world.step(np.zeros((2, 1, 2)), need=np.array([False, False]))
        np.testing.assert_array_equal(s2.x_hat, s1.x_hat)
        np.testing.assert_array_equal(s2.steps_since_detection, [[1], [2]])
    finally:
        world.close()


def test_worker_processes_give_the_in_process_estimates():
    seeds = [5, 6, 7]
    one = rollout(
        ProtocolConfig(**TINY, estimator="camera", render_workers=0), seeds, ["nominal"] * 3
    )
    two = rollout(
        ProtocolConfig(**TINY, estimator="camera", render_workers=2), seeds, ["nominal"] * 3
    )
    np.testing.assert_allclose(two.x_hat, one.x_hat, rtol=0, atol=1e-9)


def test_camera_protocol_benchmark_runs_what_the_cli_runs(tmp_path):
    """benchmarks/bench_camera_protocol.py builds the protocol that ``lf-bench reproduce
    --estimator camera`` builds with the same options, the CLI's default condition
    included."""
    from pathlib import Path

    from lf_bench.conditions import get_condition

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_camera_protocol as bench

    base = ["reproduce", "--estimator", "camera", "--methods", ",".join(bench.METHODS)]
    base += ["--calibration-runs", "3", "--trials", "2", "--out", str(tmp_path)]
    cases = (
        (["--no-certify"], {}),
        (["--certify-runs", "5"], {"certify_runs": 5}),
        (
            ["--no-certify", "--condition", "edge_bias", "--pipeline", "hsv"]
            + ["--render", "scene.style=primitive"],
            {"condition": "edge_bias", "pipeline": "hsv", "render": {"scene.style": "primitive"}},
        ),
    )
    for extra, kwargs in cases:
        args = cli._parser().parse_args(base + extra)
        expected = cli._config(args, args.seed, get_condition(args.condition))
        assert bench.protocol_config(3, 2, **kwargs) == expected
    assert bench.protocol_config(3, 2).condition == "paper"
