"""lf_env.safe_set.risk_group: the Mondrian taxonomy on the scalar risk h (conventions §4)."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env.safe_set import min_barrier, risk_group

TAU = (0.1, 0.45)


def test_groups_and_ties_go_up():
    h = [-1.0, 0.0, 0.0999, 0.1, 0.2, 0.45, 3.0]
    np.testing.assert_array_equal(risk_group(h, TAU), [0, 0, 0, 1, 1, 2, 2])


def test_any_leading_shape_and_a_scalar():
    h = np.random.default_rng(0).uniform(-0.5, 1.0, (2, 3, 4))
    groups = risk_group(h, list(TAU))
    assert groups.shape == h.shape
    for idx in np.ndindex(h.shape):
        assert risk_group(float(h[idx]), TAU) == groups[idx]
    assert np.ndim(risk_group(0.3, TAU)) == 0


def test_agrees_with_the_world_and_the_definition():
    from lf_env.config import WorldConfig
    from lf_env.core import World

    world = World(WorldConfig(), 8)
    snap = world.reset(seeds=list(range(8)))
    for _ in range(30):
        snap = world.step(np.zeros((8, 1, 2)))
    np.testing.assert_array_equal(snap.risk_group, risk_group(snap.h, world.config.risk_thresholds))
    h, _ = min_barrier(snap.x_true, world.config.safe_set)
    want = np.where(h < TAU[0], 0, np.where(h < TAU[1], 1, 2))
    np.testing.assert_array_equal(risk_group(h, TAU), want)


@pytest.mark.parametrize(
    ("h", "tau", "match"),
    [
        (0.2, (0.45, 0.1), "strictly increasing"),
        (0.2, (), "non-empty"),
        (0.2, [[0.1, 0.45]], "sequence"),
        (0.2, (0.1, np.inf), "finite numbers"),
        (np.nan, TAU, "h must be real and finite"),
        (["a"], TAU, "h must be real and finite"),
    ],
)
def test_bad_input_says_what_it_got(h, tau, match):
    with pytest.raises(ValueError, match=match):
        risk_group(h, tau)
