"""Validity in lf-bench: certificates in the protocol's batched loop, the certified methods,
seed blocks, the coverage test, the verdicts beside the union bound, lf-bench certify.

One protocol (100 calibration runs, 20 trials, risk_aware and risk_aware_certified, 400
certification runs) is shared by the session; the end-to-end test over every registered
condition at the default size is marked slow (``make bench``).
"""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import lf_env  # noqa: F401
from lf_bench import cli
from lf_bench.certification import (
    certified_steps,
    certify_calibration,
    row_certificates,
    trajectories,
)
from lf_bench.conditions import CONDITIONS
from lf_bench.config import ProtocolConfig
from lf_bench.metrics import COVERAGE_TEST_LEVEL, guarantee_line, validity_verdict
from lf_bench.protocol import run_together
from lf_bench.report import _markdown, batch_rows, run_reproduction, write_outputs
from lf_bench.rollout import rollout
from lf_bench.suite import cell_config, equal_validity_ranking
from safety_filters import (
    Certificate,
    ParallelSafetyFilterWrapper,
    RiskAwareMondrianCP,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    load_calibration,
)
from safety_filters.conformal.certificate import GroupCertificate
from safety_filters.in_loop import inflate

PROTOCOL = dict(calibration_runs=100, trials=20, methods=("risk_aware", "risk_aware_certified"))
VERDICTS = ("certified", "not certified", "unchecked", "not valid here")


@pytest.fixture(scope="session")
def run():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cond = CONDITIONS["improved_range"]
        config = ProtocolConfig(world=cond.world(), condition=cond.name, **PROTOCOL)
        return run_reproduction(config, progress=False)


# ------------------------------------------------------------------------------ seed blocks
def test_every_seed_block_is_disjoint_from_every_other():
    for config in (
        ProtocolConfig(),
        ProtocolConfig(seed=7, calibration_iterations=3, certify_runs=900, trials=1000),
        ProtocolConfig(seed=1, followers=2, certified_find_iterations=9, certified_step_runs=2000),
    ):
        blocks = config.seed_blocks()
        assert {"trials", "calibration", "refinement_1", "certification", "find_1"} <= set(blocks)
        names = list(blocks)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                assert not set(blocks[a]) & set(blocks[b]), (a, b)
    with pytest.raises(ValueError, match=r"'certification' .* and 'refinement_20' .* overlap"):
        ProtocolConfig(calibration_iterations=25)
    with pytest.raises(ValueError, match="certify_runs must be an integer >= 0, got -1"):
        ProtocolConfig(certify_runs=-1)


def test_the_certificates_are_on_their_own_fresh_seeds(run):
    cfg = run.config
    blocks = cfg.seed_blocks()
    fitted = set(cfg.calibration_seeds()) | set(cfg.trial_seeds())
    validity = run.certificates["risk_aware"][0]
    assert list(validity.seeds) == cfg.certification_seeds()
    assert not set(validity.seeds) & fitted
    own = run.certificates["risk_aware_certified"][0]
    step = own.provenance["step"]
    assert list(own.seeds) == list(blocks[f"inflation_{step}"])
    finds = {s for k in range(1, cfg.certified_find_iterations + 1) for s in blocks[f"find_{k}"]}
    assert not set(own.seeds) & (fitted | finds | set(cfg.certification_seeds()))


# ---------------------------------------------------------------------- the certified method
def test_the_certified_method_carries_its_certificate_and_the_report_says_so(run):
    cal = run.calibrations.by_method["risk_aware_certified"][0]
    cert = cal.certificate_
    record = run.summary["risk_aware_certified"]["certification"]
    assert cert.matches(cal) and cert.method == "risk_aware_certified"
    assert record["certified"] == cert.certified
    assert record["runs"] == (
        record["find_iterations"] * 100 + record["steps_tried"] * run.config.certified_step_runs
    )
    # the shield's margins are those of the certificate: the found ones, inflated
    found = np.array(record["find_margins"][-1][0], dtype=float)
    np.testing.assert_allclose(cal.margins_, found * (record["factor"] or 2.0))
    entry = run.summary["risk_aware_certified"]
    assert entry["validity"] == ("certified" if cert.certified else "not certified") or (
        entry["validity"].startswith("not valid here")
    )
    assert entry["certificate"] == [cert.to_dict()]


def test_validity_certificates_come_from_the_rows_of_the_trial_batch(run):
    methods, seeds, is_trial = batch_rows(run.config, run.config.methods)
    assert methods.count("risk_aware") == 20 + 400 and methods.count("risk_aware_certified") == 20
    assert int((~is_trial).sum()) == 400
    cert = run.certificates["risk_aware"][0]
    assert cert.runs == 400 and cert.confidence == 0.95
    assert run.calibrations.by_method["risk_aware"][0].certificate_ is cert


def test_certificates_are_the_same_batched_or_not(run, tmp_path):
    """The risk_aware certificate computed in the protocol's batch (beside the trials and the
    other method's rows) equals the one of lf-bench certify on the saved calibration file
    (its own batch), and that of a batch of a few of the rows."""
    write_outputs(run, tmp_path, figures=False)
    path = tmp_path / "calibration_risk_aware_follower1.json"
    assert load_calibration(path).certificate_ == run.certificates["risk_aware"][0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = cli.main(["certify", "--calibration", str(path), "--method", "risk_aware",
                         "--condition", "improved_range", "--runs", "400", "--quiet",
                         "--out", str(tmp_path / "c")])  # fmt: skip
    assert code == 0
    alone = Certificate.load(tmp_path / "c" / "certificate.json")
    inside = run.certificates["risk_aware"][0]
    assert alone.groups == inside.groups and alone.seeds == inside.seeds
    assert alone.safe_runs == inside.safe_runs
    assert load_calibration(tmp_path / "c" / "calibration.json").certificate_ == alone
    # a batch of 3 of the trial seeds gives those trials' runs, bit for bit
    cfg = run.config
    cal = run.calibrations.by_method["risk_aware"][0]
    rows = [b for b, m in enumerate(run.row_methods) if m == "risk_aware"]
    picked = [rows[17], rows[2], rows[9]]
    seeds = [run.seeds[b] for b in picked]
    part = rollout(cfg, seeds, ["risk_aware"] * 3, {"risk_aware": [cal]})
    mine = trajectories(part, range(3), 0, cal, seeds)
    theirs = trajectories(run.trials, picked, 0, cal, seeds)
    for a, b in zip(mine, theirs, strict=True):
        for name in ("x_true", "x_hat", "safe", "margin", "group"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_batch_that_ends_once_every_row_is_cut_gives_the_same_runs(run):
    """rollout(until_cut=True) ends at the first step at which every row is frozen and every
    follower cut; the cut pairs and the shield's runs are those of the whole horizon."""
    cfg = run.config
    cal = inflate(run.calibrations.by_method["risk_aware"][0], 20.0)  # an infeasible QP
    seeds = cfg.certification_seeds()[:30]
    methods = ["nominal"] * 15 + ["risk_aware"] * 15
    full = rollout(cfg, seeds, methods, {"risk_aware": [cal]})
    short = rollout(cfg, seeds, methods, {"risk_aware": [cal]}, until_cut=True)
    assert short.x_true.shape[0] < full.x_true.shape[0]  # every row fails and is cut
    np.testing.assert_array_equal(short.fail_step, full.fail_step)
    (short_x, short_xh), (full_x, full_xh) = (r.cut_pairs(range(30), 0) for r in (short, full))
    for a, b in zip(short_x + short_xh, full_x + full_xh, strict=True):
        np.testing.assert_array_equal(a, b)
    rows = range(15, 30)
    for a, b in zip(
        trajectories(short, rows, 0, cal, seeds[15:]),
        trajectories(full, rows, 0, cal, seeds[15:]),
        strict=True,
    ):
        for name in ("x_true", "x_hat", "safe", "margin", "group"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_certified_method_sharing_its_batches_finds_the_same_calibration(run):
    """The certified method's procedure with another procedure's rows in each of its
    batches gives the record and margins it gave in the protocol."""
    cfg = run.config
    initial = run.calibrations.by_method["risk_aware"]  # its base method's offline fit

    def other():  # a procedure of two steps, its rows in the first two batches
        for k in range(2):
            yield [("nominal", None, cfg.trial_seeds()[: 7 + k])]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (calibrations, record), _ = run_together(
            cfg, [certified_steps(cfg, "risk_aware_certified", initial), other()]
        )
    assert record == run.calibrations.certified["risk_aware_certified"]
    protocol = run.calibrations.by_method["risk_aware_certified"]
    np.testing.assert_array_equal(calibrations[0].margins_, protocol[0].margins_)
    assert calibrations[0].certificate_ == protocol[0].certificate_


def test_trajectories_record_the_margins_the_shield_applied(run):
    """The margin recomputed from the recorded risk is the one the shield reported."""
    cal = run.calibrations.by_method["risk_aware"][0]
    rows = [b for b, m in enumerate(run.row_methods) if m == "risk_aware"]
    seeds = [run.seeds[b] for b in rows]
    for b, tr in zip(rows, trajectories(run.trials, rows, 0, cal, seeds), strict=True):
        np.testing.assert_array_equal(tr.margin, run.trials.margin[: tr.steps, b, 0])
        np.testing.assert_array_equal(tr.group, cal.group(run.trials.risk[: tr.steps, b, 0]))
        assert tr.steps == run.trials.x_true.shape[0] - 1  # every trial ran to the end


# ----------------------------------------------------------------------- coverage and verdicts
def test_the_coverage_test_counts_the_certificates_event_on_the_trials(run):
    cfg = run.config
    cal = run.calibrations.by_method["risk_aware"][0]
    rows = [b for b, m in enumerate(run.row_methods) if m == "risk_aware"]
    (cert,) = row_certificates(cfg, run.trials, rows, cfg.trial_seeds(), "risk_aware", [cal])
    for test, g in zip(run.summary["risk_aware"]["coverage_test"][0], cert.groups, strict=True):
        assert (test["n"], test["n"] - test["covered"]) == (g.visits, g.exceedances)
        assert test["target"] == pytest.approx(1 - g.miscoverage)
        if test["n"]:
            p = stats.binomtest(test["covered"], test["n"], test["target"], alternative="less")
            assert test["p_value"] == pytest.approx(p.pvalue, rel=1e-9)
            assert test["below"] == (p.pvalue < COVERAGE_TEST_LEVEL)


def test_risk_aware_certified_is_valid_on_the_default_world(run):
    entry = run.summary["risk_aware_certified"]
    assert entry["certified"] is True, entry["certification"]["summary"]
    assert not any(t["below"] for t in entry["coverage_test"][0]), entry["coverage_test"]
    assert entry["validity"] == "certified"


def test_a_union_bound_is_printed_only_beside_its_verdict(run):
    md = _markdown(run)
    lines = [line for line in md.splitlines() if "union bound" in line.lower()]
    bound_lines = [line for line in lines if line.startswith("- `")]
    assert len(bound_lines) == 2
    for line in bound_lines:
        verdict = line.split("**")[1]
        assert verdict.startswith(VERDICTS) and line.index("**") < line.index("union bound")
    for line in lines:
        assert any(v in line for v in VERDICTS), line


def _entry(certified, below=False, n_certs=1):
    group = GroupCertificate(0, 400, 0, 0, 0.01, 0.95)
    cert = Certificate("m", "risk_aware_mondrian", "norm", (), (0.1,), 0.95, tuple(range(400)),
                       400, (group,)).to_dict()  # fmt: skip
    return {
        "coverage_test": [[{"group": 2, "label": "low", "n": 20, "covered": 2, "target": 0.55,
                            "p_value": 1e-5 if below else 0.5, "below": below}]],
        "certificate": [cert] * n_certs if certified is not None else None,
        "certified": certified, "certification": None, "stated_bound": 0.45,
        "success_rate": 1.0, "violation_rate": 0.0,
    }  # fmt: skip


@pytest.mark.parametrize(
    ("certified", "below", "verdict"),
    [
        (True, False, "certified"),
        (False, False, "not certified"),
        (None, False, "unchecked"),
        (True, True, "not valid here (coverage below target in group 2 (low: 2/20"),
        (None, True, "not valid here (coverage below target in group 2"),
    ],
)
def test_each_verdict_stands_before_its_bound(certified, below, verdict):
    entry = _entry(certified, below)
    entry["validity"] = validity_verdict(entry)
    assert entry["validity"].startswith(verdict)
    line = guarantee_line("m", entry)
    assert line.startswith(f"- `m`: **{verdict}") and "union bound 0.45" in line
    assert validity_verdict({"coverage_test": None}) is None


def test_the_ranking_at_equal_validity_takes_only_certified_methods():
    def entry(validity, e_l, e_a, q, u):
        return {"validity": validity, "e_L_mean": e_l, "e_alpha_mean": e_a, "mean_margin": q,
                "mean_intervention": u, "success_rate": 1.0}  # fmt: skip

    methods = {
        "a": entry("certified", 0.2, 0.3, 0.4, 1.0),
        "b": entry("certified", 0.1, 0.1, 0.1, None),
        "c": entry("not certified", 0.0, 0.0, 0.0, 0.0),
        "d": entry("not valid here (coverage below target in group 0)", 0.0, 0.0, 0.0, 0.0),
    }
    ranking = equal_validity_ranking(methods)
    assert [r["method"] for r in ranking] == ["b", "a"]
    assert ranking[0]["ranks"] == {"e_L_mean": 1, "e_alpha_mean": 1, "mean_margin": 1,
                                   "mean_intervention": 2}  # fmt: skip
    assert equal_validity_ranking({"c": methods["c"]}) == []
    # Methods without a value share the rank after every value, whatever their names.
    none = {m: entry("certified", None, None, q, 1.0) for m, q in (("a", 0.9), ("z", 0.5))}
    ranking = equal_validity_ranking({**none, "m": entry("certified", 0.2, 0.3, 0.7, 1.0)})
    assert [r["method"] for r in ranking] == ["m", "z", "a"]
    assert [r["ranks"]["e_L_mean"] for r in ranking] == [1, 2, 2]
    assert [r["ranks"]["mean_intervention"] for r in ranking] == [1, 1, 1]


# --------------------------------------------------------------------------- in the wrappers
def _certified_calibration(certified: bool = True) -> RiskAwareMondrianCP:
    cal = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.1, 0.45), [0.2, 0.15, 0.1],
                                             0.12)  # fmt: skip
    groups = tuple(
        GroupCertificate(r, 600, v, e, d, 0.95)
        for r, (v, e, d) in enumerate(
            [(0, 0, 0.01), (600, 10, 0.1), (600, 300 if not certified else 100, 0.45)]
        )
    )
    margins = tuple(cal.margins_.tolist())
    cert = Certificate("risk_aware_certified", cal.kind, "norm", cal.thresholds, margins, 0.95,
                       tuple(range(600)), 600, groups)  # fmt: skip
    return cal.set_certificate(cert)


def test_every_wrapper_takes_a_certified_calibration_and_refuses_others():
    make = lambda: gym.make("lf_env:LeaderFollower-v0")  # noqa: E731
    cal = _certified_calibration()
    SafetyFilterWrapper(make(), method="risk_aware_certified", calibration=cal)
    venv = gym.make_vec("lf_env:LeaderFollower-v0", num_envs=2,
                        vectorization_mode="vector_entry_point")  # fmt: skip
    VectorSafetyFilterWrapper(venv, method="risk_aware_certified", calibration=cal)
    penv = lf_env.leader_follower_v0.parallel_env(num_followers=2)
    ParallelSafetyFilterWrapper(penv, method="risk_aware_certified", calibration=cal)
    bare = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.1, 0.45), [0.2, 0.15, 0.1],
                                              0.12)  # fmt: skip
    with pytest.raises(ValueError, match="carries its closed-loop certificate .* has none"):
        SafetyFilterWrapper(make(), method="risk_aware_certified", calibration=bare)
    with pytest.raises(ValueError, match="does not certify it: group 2: too many exceedances"):
        SafetyFilterWrapper(
            make(), method="risk_aware_certified", calibration=_certified_calibration(False)
        )
    with pytest.raises(ValueError, match="the 'barrier' score, got one with the 'norm' score"):
        SafetyFilterWrapper(make(), method="risk_aware_barrier_certified", calibration=cal)
    # a refit drops the certificate; an inflated copy has none
    assert inflate(cal, 1.1).certificate_ is None
    SafetyFilterWrapper(make(), method="risk_aware", calibration=cal)  # it runs uncertified too


# --------------------------------------------------------------------------------- the CLI
def test_cli_certify_and_certify_runs_errors(tmp_path, capsys):
    path = tmp_path / "cal.json"
    _certified_calibration().save(path)
    for argv, message in (
        (["certify", "--calibration", str(path), "--method", "nominal"], "a method with a calib"),
        (["certify", "--calibration", str(path), "--method", "risk_aware", "--confidence",
          "1.5"], "--confidence must be in"),
        (["certify", "--calibration", str(path), "--method", "risk_aware_barrier"],
         "needs a calibration with the 'barrier' score"),
        (["reproduce", "--no-certify", "--certify-runs", "5"], "contradict each other"),
        (["reproduce", "--certify-runs", "0"], "expected a positive integer"),
    ):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            cli.main([*argv, "--out", str(tmp_path / "o")])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_certify_calibration_refuses_what_it_cannot_certify():
    cal = _certified_calibration()
    with pytest.raises(ValueError, match="uses no calibration"):
        certify_calibration(ProtocolConfig(), "oracle", cal)
    with pytest.raises(ValueError, match="one follower's calibration, got followers=2"):
        certify_calibration(ProtocolConfig(followers=2), "risk_aware", cal)
    with pytest.raises(ValueError, match="at least one run"):
        certify_calibration(ProtocolConfig(certify_runs=0), "risk_aware", cal)


def test_no_certify_leaves_the_offline_methods_unchecked(tmp_path):
    argv = ["reproduce", "--trials", "2", "--calibration-runs", "10", "--methods",
            "nominal,risk_aware", "--no-certify", "--set", "horizon_s=8.0", "--no-figures",
            "--quiet", "--out", str(tmp_path)]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cli.main(argv) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    entry = summary["methods"]["risk_aware"]
    assert entry["certificate"] is None and entry["validity"] == "unchecked"
    assert summary["config"]["certify_runs"] == 0 and summary["seeds"]["certification"] == []
    assert "**unchecked**: union bound" in (tmp_path / "summary.md").read_text()


# ------------------------------------------------------------------ every condition, full size
@pytest.mark.slow
@pytest.mark.parametrize("condition", sorted(CONDITIONS))
def test_risk_aware_certified_in_every_condition(condition):
    """At the default size (450 calibration runs, 100 trials): risk_aware_certified is
    certified and its test-trial coverage is not significantly below target in any group
    (one-sided binomial, p < 0.01); where it is not certified within the budget, the report
    says so."""
    config = cell_config(
        ProtocolConfig(methods=("risk_aware_certified",)), CONDITIONS[condition], 0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = run_reproduction(config, progress=False)
    entry = result.summary["risk_aware_certified"]
    line = guarantee_line("risk_aware_certified", entry)
    if entry["certified"]:
        assert not any(t["below"] for t in entry["coverage_test"][0]), entry["coverage_test"]
        assert entry["validity"] == "certified" and line.startswith(
            "- `risk_aware_certified`: **certified**"
        )
    else:
        assert entry["certification"]["summary"] == (
            "not certified within the budget of 5 inflation steps"
        )
        assert "**not certified**" in line or "**not valid here" in line
        assert "not certified within the budget" in line
