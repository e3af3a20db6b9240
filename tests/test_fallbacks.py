"""The shield's fallbacks, chosen per cause: each choice against an independent reference
(the same QP built another way), the report of which acted, and the wrappers' hold state."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import LeaderFollowerModel
from lf_env.gym_env import LeaderFollowerEnv
from safety_filters import ConformalCBFShield, GlobalCP, RiskAwareMondrianCP, SafetyFilterWrapper
from safety_filters.conformal import ZeroMargin
from safety_filters.shield import DEFAULT_FALLBACKS, FALLBACK_ACTIONS, FALLBACKS
from safety_filters.wrappers import PREFIX

MODEL = LeaderFollowerModel()
#: No certificate in the high-risk group (too few runs), finite margins elsewhere.
THIN = RiskAwareMondrianCP.from_quantiles(
    (0.1, 0.45), (0.01, 0.10, 0.45), [np.inf, 0.12, 0.05], 0.12
)
#: In the high-risk group (phi near the FOV edge), turning the wrong way.
X = np.array([[1.5, 0.0, 0.7], [1.5, 0.0, 0.0]])
U_NOM = np.array([[1.0, -2.5], [1.0, 0.3]])
U_LEAD = np.array([[0.5, 0.0], [0.5, 0.0]])


def _filter(fallback, **kw):
    shield = ConformalCBFShield(MODEL, THIN, fallback=fallback, backend="osqp")
    return shield.filter(X, U_NOM, U_LEAD, **kw)


def _names(rep):
    return list(zip(rep.fallback_names(), rep.fallback_action_names(), strict=True))


def test_no_certificate_choices_against_the_same_qp_built_another_way():
    # largest_margin = the QP under the calibration's largest finite group margin, 0.12
    u, rep = _filter({"no_certificate": "largest_margin"})
    ref, _ = ConformalCBFShield(MODEL, GlobalCP.from_quantile(0.1, 0.12), backend="cvxpy").filter(
        X[:1], U_NOM[:1], U_LEAD[:1]
    )
    np.testing.assert_allclose(u[0], ref[0], atol=1e-5)
    assert _names(rep) == [("no_certificate", "largest_margin"), ("none", "none")]
    assert not rep.feasible[0] and rep.feasible[1]
    assert np.isinf(rep.margin[0])  # the calibration's margin: no certificate
    # nominal_cbf = the CBF on the raw estimate
    u, rep = _filter({"no_certificate": "nominal_cbf"})
    ref, _ = ConformalCBFShield(MODEL, ZeroMargin(), backend="cvxpy").filter(
        X[:1], U_NOM[:1], U_LEAD[:1]
    )
    np.testing.assert_allclose(u[0], ref[0], atol=1e-5)
    assert _names(rep)[0] == ("no_certificate", "nominal_cbf")
    # stop
    u, rep = _filter({"no_certificate": "stop"})
    np.testing.assert_array_equal(u[0], [0.0, 0.0])
    assert _names(rep)[0] == ("no_certificate", "stop")
    # hold: the last safe action given, else stop
    u, rep = _filter({"no_certificate": "hold"}, last_safe=np.array([[0.3, 0.4], [0.0, 0.0]]))
    np.testing.assert_array_equal(u[0], [0.3, 0.4])
    assert _names(rep)[0] == ("no_certificate", "hold")
    u, rep = _filter({"no_certificate": "hold"}, last_safe=np.full((2, 2), np.nan))
    np.testing.assert_array_equal(u[0], [0.0, 0.0])
    assert _names(rep)[0] == ("no_certificate", "stop")
    # the row with a certificate is untouched by every choice
    ref, _ = ConformalCBFShield(MODEL, THIN, backend="osqp").filter(X[1:], U_NOM[1:], U_LEAD[1:])
    np.testing.assert_allclose(u[1], ref[0], atol=1e-9)


def test_a_callable_fallback_gets_its_rows_and_is_clipped():
    seen = {}

    def fallback(x_hat, u_nom, u_lead):
        seen["shapes"] = (x_hat.shape, u_nom.shape, u_lead.shape)
        return np.array([[9.0, -9.0]])

    u, rep = _filter({"no_certificate": fallback})
    assert seen["shapes"] == ((1, 3), (1, 2), (1, 2))
    np.testing.assert_array_equal(u[0], [MODEL.u_max[0], MODEL.u_min[1]])
    assert _names(rep)[0] == ("no_certificate", "callable")
    u, rep = _filter({"no_certificate": lambda *a: np.array([[np.nan, 0.0]])})
    np.testing.assert_array_equal(u[0], [0.0, 0.0])
    assert _names(rep)[0] == ("no_certificate", "stop")
    with pytest.raises(ValueError, match=r"must return shape \(1, 2\).*got \(2,\)"):
        _filter({"no_certificate": lambda *a: np.zeros(2)})


def test_estimate_lost_and_broadcast_lost_choose_too():
    kw = {"estimate_valid": np.array([False, True]), "steps_since_valid": np.array([50, 0])}
    cp = GlobalCP.from_quantile(0.1, 0.05)
    shield = ConformalCBFShield(MODEL, cp, fallback={"estimate_lost": "nominal_cbf"})
    u, rep = shield.filter(X, U_NOM, U_LEAD, **kw)
    ref, _ = ConformalCBFShield(MODEL, ZeroMargin()).filter(X[:1], U_NOM[:1], U_LEAD[:1])
    np.testing.assert_allclose(u[0], ref[0], atol=1e-9)
    assert _names(rep)[0] == ("estimate_lost", "nominal_cbf")
    shield = ConformalCBFShield(MODEL, cp, fallback={"broadcast_lost": "largest_margin"})
    u, rep = shield.filter(X, U_NOM, U_LEAD, broadcast_age=np.array([0, 99]))
    ref, _ = ConformalCBFShield(MODEL, cp).filter(X[1:], U_NOM[1:], U_LEAD[1:])
    np.testing.assert_allclose(u[1], ref[0], atol=1e-9)  # the margin 0.05, the stale u_lead
    assert _names(rep)[1] == ("broadcast_lost", "largest_margin")


def test_infeasible_qp_choices():
    # A margin so large that the tightened FOV barriers are deeply negative: infeasible.
    cp = GlobalCP.from_quantile(0.01, 0.9)
    x, u_nom, u_lead = np.array([[1.5, 0.0, 0.5]]), np.array([[1.0, 2.0]]), U_LEAD[:1]
    u, rep = ConformalCBFShield(MODEL, cp).filter(x, u_nom, u_lead)
    assert _names(rep) == [("infeasible", "relaxed")] and rep.relaxation[0] > 0
    shield = ConformalCBFShield(MODEL, cp, fallback={"infeasible": "nominal_cbf"})
    u, rep = shield.filter(x, u_nom, u_lead)
    ref, _ = ConformalCBFShield(MODEL, ZeroMargin()).filter(x, u_nom, u_lead)
    np.testing.assert_allclose(u, ref, atol=1e-9)
    assert _names(rep) == [("infeasible", "nominal_cbf")] and not rep.feasible[0]
    u, rep = ConformalCBFShield(MODEL, cp, fallback={"infeasible": "stop"}).filter(x, u_nom, u_lead)
    assert _names(rep) == [("infeasible", "stop")] and rep.relaxation[0] == 0


def test_bad_fallback_arguments_are_refused():
    with pytest.raises(ValueError, match=r"fallback for 'infeasible' must be one of"):
        ConformalCBFShield(MODEL, fallback={"infeasible": "largest_margin"})
    with pytest.raises(ValueError, match=r"unknown fallback cause 'bad_input'"):
        ConformalCBFShield(MODEL, fallback={"bad_input": "hold"})
    with pytest.raises(ValueError, match="is no choice of any cause"):
        ConformalCBFShield(MODEL, fallback="teleport")
    shield = ConformalCBFShield(MODEL, fallback="hold")  # every cause that may hold
    assert set(shield.fallback.values()) == {"hold"}
    assert set(DEFAULT_FALLBACKS) == set(FALLBACKS) - {"none", "bad_input"}


def test_the_wrapper_holds_the_last_safe_action_of_the_episode_and_reports_it():
    env = SafetyFilterWrapper(
        LeaderFollowerEnv(terminate_on_violation=False), method="risk_aware",
        calibration=THIN, fallback={"no_certificate": "hold"},
    )  # fmt: skip
    _, info = env.reset(seed=0)
    safe = None
    for _ in range(400):
        *_, info = env.step(np.array([1.0, 2.5], np.float32))  # drive to the FOV edge
        if info[PREFIX + "feasible"]:
            safe = info[PREFIX + "action"].copy()
        elif FALLBACKS[info[PREFIX + "fallback"]] == "no_certificate":
            assert FALLBACK_ACTIONS[info[PREFIX + "fallback_action"]] == "hold"
            np.testing.assert_array_equal(info[PREFIX + "action"], safe)
            break
    else:
        pytest.fail("never reached the high-risk group")
    _, info = env.reset(seed=1)  # a new episode has nothing to hold yet
    assert env._filter.last_safe is not None and np.isnan(env._filter.last_safe).all()


def test_the_new_users_case_stays_safe_with_the_default_fallback():
    """An aggressive policy, a thin calibration (no certificate in the high-risk group):
    a stop drives the formation out of the safe set; the default fallback does not."""
    from lf_env import FormationController, paper
    from lf_env.config import ControllerGains
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from safety_filters import VectorSafetyFilterWrapper

    policy = FormationController(gains=ControllerGains(3 * paper.K_L, 3 * paper.K_ALPHA))
    thin = RiskAwareMondrianCP.from_quantiles(
        (0.1, 0.45),
        (0.01, 0.10, 0.45),
        [np.inf, 0.141, 0.088],
        0.12,  # 30 runs' quantiles
    )
    violated = {}
    for name, fallback in (("default", None), ("stop", {"no_certificate": "stop"})):
        env = VectorSafetyFilterWrapper(
            LeaderFollowerVectorEnv(8, horizon_s=45.0), method="risk_aware", calibration=thin,
            fallback=fallback,
        )  # fmt: skip
        obs, _ = env.reset(seed=1_000_000)
        running, bad = np.ones(8, bool), np.zeros(8, bool)
        while running.any():
            obs, _, term, trunc, info = env.step(policy(obs))
            bad |= running & ~info["safe"]
            running &= ~(term | trunc)
        violated[name] = int(bad.sum())
    assert violated == {"default": 0, "stop": 8}
