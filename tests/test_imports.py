"""The public import paths of safety_filters (those from before the package split and since).

The names are spelled out (not read from the live ``__all__``) so that dropping one is
caught here rather than silently accepted.
"""

from __future__ import annotations

import importlib

import pytest

PUBLIC = {
    "safety_filters": [
        "BarrierScore",
        "ConformalCBFShield",
        "ConformalWarning",
        "GlobalCP",
        "ParallelSafetyFilterWrapper",
        "PerBarrierMondrianCP",
        "RiskAwareMondrianCP",
        "SafetyFilterWrapper",
        "VectorSafetyFilterWrapper",
        "collect_calibration_data",
        "load_calibration",
    ],
    "safety_filters.conformal": [
        "FORMAT_TAG",
        "FORMAT_VERSION",
        "BarrierScore",
        "CalibrationFileError",
        "ConformalWarning",
        "GlobalCP",
        "MarginSource",
        "NormScore",
        "PerBarrierMondrianCP",
        "RiskAwareMondrianCP",
        "Score",
        "ZeroMargin",
        "check_compatible",
        "conformal_quantile",
        "conformal_rank",
        "load_calibration",
        "min_calibration_size",
        "risk_group",
        "smooth_margin",
        "trajectory_scores",
    ],
    "safety_filters.qp": [
        "BACKENDS",
        "CvxpyBackend",
        "OSQPBackend",
        "QPData",
        "QPResult",
        "available_backends",
        "cbf_residual",
        "prepare_qp",
        "solve_qp",
    ],
    "safety_filters.shield": [
        "FALLBACKS",
        "ConformalCBFShield",
        "RowMargins",
        "ShieldReport",
    ],
    "safety_filters.cbf": [
        "CBFConstraints",
        "ControlAffineModel",
        "cbf_constraints",
        "lie_derivatives",
    ],
    "safety_filters.wrappers": [
        "ParallelSafetyFilterWrapper",
        "SafetyFilterWrapper",
        "VectorSafetyFilterWrapper",
        "make_shield",
    ],
}

CASES = [(module, name) for module, names in PUBLIC.items() for name in names]


@pytest.mark.parametrize(("module", "name"), CASES, ids=[f"{m}.{n}" for m, n in CASES])
def test_public_name_imports_from_its_path(module, name):
    mod = importlib.import_module(module)
    assert name in mod.__all__, f"{name} left {module}.__all__"
    # `from module import name` is getattr after the import.
    exec(f"from {module} import {name}", {})


def test_star_imports_give_the_public_names():
    for module, names in PUBLIC.items():
        namespace: dict = {}
        exec(f"from {module} import *", namespace)
        missing = sorted(set(names) - set(namespace))
        assert not missing, f"from {module} import * lacks {missing}"


def test_top_level_names_are_the_submodules_objects():
    import safety_filters

    for module in ("safety_filters.conformal", "safety_filters.qp", "safety_filters.shield",
                   "safety_filters.cbf"):  # fmt: skip
        mod = importlib.import_module(module)
        for name in set(PUBLIC["safety_filters"]) & set(PUBLIC[module]):
            assert getattr(safety_filters, name) is getattr(mod, name), f"{module}.{name}"
