"""The camera estimator's render workers: twin worlds (seeded alike) share their frames
while their closed loops agree, every world's estimates being those it gets alone; and the
workers' allocator setting."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("torch")

from lf_env.config import WorldConfig  # noqa: E402
from lf_env.core import World  # noqa: E402

CONFIG = WorldConfig(horizon_s=2.0)
SEEDS = [3, 3, 3, 4, 3]
STEPS = 5


def _actions(step: int) -> np.ndarray:
    """``[5, 1, 2]``: worlds 0, 1 and 4 always alike, world 2 leaves them at step 2."""
    u = np.tile([0.4, 0.1], (len(SEEDS), 1, 1))
    if step >= 2:
        u[2, 0] = [0.2, -0.3]
    u[3, 0] = [0.3, 0.2]
    return u


def _needed(step: int) -> np.ndarray:
    """World 4 is not rendered at step 1 (its generator falls behind its twins')."""
    need = np.ones(len(SEEDS), dtype=bool)
    need[4] = step != 1
    return need


def _run(seeds, rows, workers, actions=_actions, needed=_needed):
    world = World(CONFIG, len(rows), estimator="camera", estimator_kwargs={"workers": workers})
    try:
        out = [world.reset(seeds=seeds).x_hat]
        for t in range(STEPS):
            out.append(world.step(actions(t)[rows], need=needed(t)[rows]).x_hat)
        return np.stack(out), world.estimator.stats()
    finally:
        world.close()


@pytest.fixture(scope="module")
def alone():
    """Each world in a world of its own (no twins)."""
    return np.concatenate([_run([s], [b], 0)[0] for b, s in enumerate(SEEDS)], axis=1)


@pytest.mark.parametrize("workers", [0, 2], ids=["in_process", "processes"])
def test_twins_give_each_world_its_own_estimates(alone, workers):
    together, stats = _run(SEEDS, list(range(len(SEEDS))), workers)
    # Batch composition may move a float's last bit (as across worker counts).
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-9)
    assert np.isfinite(together[:, :4]).all()
    # Rendered: the reset 2 distinct (seed 3, seed 4); step 0 the same; step 1 world 4
    # sits out (3 rendered: worlds 0-2 as one, world 3); step 2 on, world 2 has left and
    # world 4 is behind its twins: 4 distinct of 5.
    assert stats["frames"] == 2 + 2 + 2 + 4 * 3
    assert stats["shared_frames"] == 3 + 3 + 2 + 1 * 3
    assert sum(w["frames"] for w in stats["workers"]) == stats["frames"]


def test_twins_are_dealt_to_one_worker():
    """Worlds seeded alike meet on one worker (whatever their indices), so that they share
    their frames: two seeds, two workers, one distinct frame per worker and step."""
    rows = list(range(5))
    same = lambda t: np.tile([0.4, 0.1], (5, 1, 1))  # noqa: E731
    everyone = lambda t: np.ones(5, dtype=bool)  # noqa: E731
    x_hat, stats = _run([7, 8, 7, 8, 7], rows, 2, same, everyone)
    assert [w["frames"] for w in stats["workers"]] == [STEPS + 1, STEPS + 1]
    assert stats["shared_frames"] == 3 * (STEPS + 1)
    np.testing.assert_array_equal(x_hat[:, 2], x_hat[:, 0])
    np.testing.assert_array_equal(x_hat[:, 3], x_hat[:, 1])


def test_render_workers_keep_freed_memory_on_glibc():
    """The allocator setting of render workers (perception.estimator.keep_freed_memory)
    takes on glibc Linux, in a process of its own."""
    import platform
    import subprocess
    import sys

    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc only")
    code = "from perception.estimator import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_reseeding_some_worlds_keeps_the_workers_balanced():
    """Worlds reset one seed at a time go to the worker with the fewest worlds, twins
    together, and a world going on from its own generator stays where it is."""
    from perception.estimator import CameraEstimator

    est = CameraEstimator.__new__(CameraEstimator)  # the deal only: no workers started
    est.num_worlds, est.workers = 6, 2
    est._owner = np.arange(6) % 2
    est._call = lambda *args: []
    est._start(np.arange(6), [1, 1, 1, 2, 3, 4], None)
    np.testing.assert_array_equal(est._owner, [0, 0, 0, 1, 1, 1])  # twins together, 3 + 3
    est._owner[:] = 0  # everything on worker 0, then the worlds reseeded one at a time
    for row in range(6):
        est._start(np.array([row]), [100 + row], None)
    assert np.bincount(est._owner, minlength=2).tolist() == [3, 3]
    before = est._owner.copy()
    est._start(np.arange(6), [None] * 6, None)
    np.testing.assert_array_equal(est._owner, before)
