"""The camera estimator's render workers as Ray actors: the estimates of the worker
processes, bit for bit, and a clear error where the cluster cannot host them."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("torch")
pytest.importorskip("ray")

from lf_bench.config import ProtocolConfig  # noqa: E402
from lf_bench.rollout import rollout  # noqa: E402
from lf_env.config import WorldConfig  # noqa: E402
from perception.estimator import CameraEstimator  # noqa: E402

TINY = dict(calibration_runs=2, trials=2, world=WorldConfig(horizon_s=1.5))


def test_ray_actors_give_the_worker_processes_estimates(local_ray):
    seeds = [5, 6, 7]
    runs = {
        engine: rollout(
            # One worker each: dealing worlds to two is test_stats_count_every_rendered_frame's.
            ProtocolConfig(**TINY, estimator="camera", render_workers=1, render_engine=engine),
            seeds,
            ["nominal"] * 3,
        )
        for engine in ("local", "ray")
    }
    np.testing.assert_array_equal(runs["ray"].x_hat, runs["local"].x_hat)
    np.testing.assert_array_equal(runs["ray"].x_true, runs["local"].x_true)
    assert np.isfinite(runs["ray"].x_hat).any()


def test_more_actors_than_cluster_cpus_is_a_clear_error(local_ray):
    with pytest.raises(ValueError, match="3 render actors need 3 CPUs, but the Ray cluster has 2"):
        CameraEstimator(WorldConfig(), 3, workers=3, engine="ray")


def test_an_unknown_engine_names_the_choices():
    with pytest.raises(ValueError, match=r"engine must be one of \('local', 'ray'\), got 'mpi'"):
        CameraEstimator(WorldConfig(), 2, workers=1, engine="mpi")
    with pytest.raises(
        ValueError, match=r"render_engine must be one of \('local', 'ray'\), got 'mpi'"
    ):
        ProtocolConfig(estimator="camera", render_engine="mpi")


@pytest.mark.slow  # about 90 s here: every task starts its actors (torch, pybullet, weights)
def test_a_camera_protocol_on_the_ray_engine_equals_the_local_one(local_ray):
    """lf-bench's --engine ray with the camera estimator: tasks rendering through actors give the
    local run's trajectories."""
    from lf_bench.engines import ray_protocols
    from lf_bench.report import run_reproduction

    config = ProtocolConfig(
        **TINY, estimator="camera", render_workers=1, methods=("nominal", "oracle")
    )
    local = run_reproduction(config, progress=False)
    ((cfg, remote, _),) = ray_protocols([config], None, 2, progress=False)
    assert cfg.render_engine == "ray"
    np.testing.assert_array_equal(remote.trials.x_hat, local.trials.x_hat)
    np.testing.assert_array_equal(remote.trials.x_true, local.trials.x_true)


@pytest.mark.parametrize(
    "kwargs",
    [{"workers": 0}, {"workers": 2}, {"workers": 2, "engine": "ray"}],
    ids=["in_process", "processes", "ray"],
)
def test_stats_count_every_rendered_frame(local_ray, kwargs):
    """The counters of bench_camera_protocol: frames of both followers of both worlds at the
    reset and at each of three steps, and time spent on both parts."""
    from lf_env.core import World

    config = WorldConfig(horizon_s=1.0, num_followers=2)
    world = World(config, 2, estimator="camera", estimator_kwargs=kwargs)
    try:
        world.reset(seeds=[1, 2])
        for _ in range(3):
            world.step(np.tile([0.3, 0.0], (2, 2, 1)))
        stats = world.estimator.stats()
    finally:
        world.close()
    assert stats["frames"] == 2 * 2 * 4
    assert len(stats["workers"]) == max(1, kwargs["workers"])
    assert sum(w["frames"] for w in stats["workers"]) == stats["frames"]
    assert stats["render_s"] > 0 and stats["perceive_s"] > 0
