"""lf-bench fidelity: the surrogate and the camera estimator on one condition, compared."""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from lf_bench import cli
from lf_bench.conditions import get_condition
from lf_bench.fidelity import (
    COMPONENTS,
    PHI_BANDS,
    compare_steps,
    fidelity_config,
    run_fidelity,
    step_errors,
    write_fidelity,
)
from lf_env.config import SafeSetConfig

TAU = (0.1, 0.45)


def test_step_errors_wrap_angles_and_use_the_true_state_for_the_cells():
    safe = SafeSetConfig()
    x = np.array([[1.5, 3.1, 0.05], [0.45, 0.0, 0.3], [1.5, -3.1, 0.7]])
    x_hat = np.array([[1.4, -3.1, 0.05], [0.5, 0.1, 0.5], [1.5, 3.1, 0.0]])
    out = step_errors([x[:2], x[2:]], [x_hat[:2], x_hat[2:]], safe, TAU)
    expected = np.array([[0.1, 6.2 - 2 * math.pi, 0.0], [-0.05, -0.1, -0.2],
                         [0.0, 2 * math.pi - 6.2, 0.7]])  # fmt: skip
    np.testing.assert_allclose(out["error"][:, :3], expected, atol=1e-12)
    # inward: sign(phi) (phi - phi_hat); phi_hat nearer the image centre is > 0
    np.testing.assert_allclose(out["error"][:, 3], [0.0, -0.2, 0.7], atol=1e-12)
    np.testing.assert_allclose(out["error"][:, 4], np.linalg.norm(expected, axis=1), atol=1e-12)
    # h(x): min(L - 0.3, 3 - L, psi_max -+ phi): 1.2 -> low, 0.15 -> medium, 0.06 -> high
    assert out["group"].tolist() == [2, 1, 0]
    assert out["band"].tolist() == [0, 1, len(PHI_BANDS)]


def test_compare_steps_counts_moments_and_ks_distance_by_hand():
    rng = np.random.default_rng(0)
    k = len(COMPONENTS)
    a = {"error": rng.normal(0.0, 1.0, (200, k)), "group": np.repeat([0, 2], 100)}
    b = {"error": rng.normal(0.5, 2.0, (150, k)), "group": np.repeat([0, 2], [50, 100])}
    rows = compare_steps(a, b, "group", ["high", "medium", "low"])
    assert len(rows) == 3 * len(COMPONENTS)
    high_l = rows[0]
    sa, sb = a["error"][:100, 0], b["error"][:50, 0]
    assert (high_l["n_surrogate"], high_l["n_camera"]) == (100, 50)
    assert high_l["bias_camera"] == pytest.approx(sb.mean())
    assert high_l["spread_surrogate"] == pytest.approx(sa.std())
    grid = np.sort(np.concatenate([sa, sb]))
    cdf = np.abs(
        np.searchsorted(np.sort(sa), grid, "right") / 100
        - np.searchsorted(np.sort(sb), grid, "right") / 50
    )
    assert high_l["ks_distance"] == pytest.approx(cdf.max())
    assert 0.0 <= high_l["ks_p_value"] <= 1.0
    medium = [r for r in rows if r["group"] == "medium"]
    assert all(r["n_surrogate"] == r["n_camera"] == 0 and r["ks_distance"] is None for r in medium)


def test_cli_rejects_bad_options_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        cli.main(["fidelity", "--methods", "nominal,bogus", "--out", str(tmp_path)])
    assert err.value.code == 2
    assert "unknown methods ['bogus']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["fidelity", "--condition", "nowhere", "--out", str(tmp_path)])
    assert "unknown condition 'nowhere'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_fidelity_end_to_end_on_both_estimators(tmp_path):
    pytest.importorskip("pybullet")
    pytest.importorskip("torch")
    cond = get_condition("paper")
    config = fidelity_config(
        cond, calibration_runs=2, trials=1, methods=("nominal", "risk_aware"), seed=2,
        render_workers=0, world=replace(cond.world(), horizon_s=2.0),
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, runs = run_fidelity(config, progress=False)
    write_fidelity(result, runs, tmp_path)
    assert json.loads((tmp_path / "fidelity.json").read_text()) == result
    assert "# Surrogate fidelity: condition `paper`" in (tmp_path / "fidelity.md").read_text()
    for estimator in ("surrogate", "camera"):
        summary = json.loads((tmp_path / estimator / "summary.json").read_text())
        assert summary["config"]["estimator"] == estimator
        assert summary["config"]["calibration_runs"] == 2
        assert set(result["results"][estimator]) == {"nominal", "risk_aware"}
        assert len(result["trajectory_scores"][estimator]) == 3
    assert (result["condition"], result["calibration_runs"], result["trials"]) == ("paper", 2, 1)
    by_group = result["steps_by_group"]
    assert len(by_group) == 3 * len(COMPONENTS)
    assert len(result["steps_by_phi_band"]) == (len(PHI_BANDS) + 1) * len(COMPONENTS)
    # Every step of the calibration runs falls in one group and one band, on each side.
    for side in ("n_surrogate", "n_camera"):
        total = sum(r[side] for r in by_group if r["component"] == "L")
        assert total > 0
        assert total == sum(r[side] for r in result["steps_by_phi_band"] if r["component"] == "L")
    assert all(0.0 <= r["ks_distance"] <= 1.0 for r in by_group if r["ks_distance"] is not None)
    # The camera's estimate is not the surrogate's: the two sides differ somewhere.
    assert any(r["ks_distance"] for r in by_group if r["ks_distance"] is not None)
