"""The defaults give the golden lf-bench numbers bit for bit (tests/golden/README.md).

The closed loop amplifies a difference in the last bit of a state at a Lyapunov rate (about
a factor of 10 every 20 control steps under the nominal collector: 1e-16 becomes 1e-3 within
7 s of simulated time), so two machines whose numpy picks different SIMD kernels for
``sin``, ``cos`` or ``arctan2`` (AVX-512 against AVX2, say) give different numbers from the
same seed. The golden protocols therefore run in a subprocess with numpy's runtime dispatch
turned off (``NPY_DISABLE_CPU_FEATURES`` set to every dispatch target), so that every x86-64
machine computes them with numpy's baseline kernels.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "golden"
#: The methods lf-bench had when the golden files were made (newer methods are rows of
#: their own: adding them to a run must not change these rows).
METHODS = ("no_filter", "nominal", "global_low", "global_high", "mondrian", "risk_aware", "oracle")
CASES = {
    "reproduce_single": dict(trials=20, calibration_runs=60, seed=0),
    "reproduce_chain": dict(trials=10, calibration_runs=40, seed=2, followers=2),
}

_SCRIPT = """
import json, sys, warnings
from lf_bench.config import ProtocolConfig
from lf_bench.report import calibration_json, run_reproduction
cases, methods = json.loads(sys.argv[1]), tuple(json.loads(sys.argv[2]))
out = {}
for name, protocol in cases.items():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_reproduction(ProtocolConfig(**protocol, methods=methods), progress=False)
    out[name] = {"protocol": protocol, "methods": run.summary, "calibration": calibration_json(run)}
print(json.dumps(out, sort_keys=True, default=float))
"""


def _dispatch_targets() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_dispatch__

    return list(__cpu_dispatch__)


@functools.cache
def _results() -> dict:
    """The golden record of every case, computed with numpy's baseline kernels (one
    subprocess for all of them)."""
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(_dispatch_targets())}
    done = subprocess.run(
        [sys.executable, "-c", _SCRIPT, json.dumps(CASES), json.dumps(METHODS)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode:
        raise RuntimeError(f"the golden protocol failed:\n{done.stderr}")
    # The JSON text of the golden file, so that a float compares to its last bit.
    return json.loads(done.stdout)


@pytest.mark.skipif(
    platform.machine() not in ("x86_64", "AMD64"),
    reason="the golden numbers were computed with numpy's x86-64 baseline kernels",
)
@pytest.mark.parametrize("name", sorted(CASES))
def test_defaults_reproduce_the_golden_summary(name):
    path = GOLDEN / f"{name}.json"
    got = _results()[name]
    if os.environ.get("LF_UPDATE_GOLDEN") == "1":
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(path.read_text())
    # Every recorded number must be the same; fields added to the summary since are not
    # part of the record.
    assert got["protocol"] == want["protocol"]
    assert got["calibration"] == want["calibration"]
    assert set(got["methods"]) == set(want["methods"])
    for m, entry in want["methods"].items():
        assert _recorded(got["methods"][m], entry) == entry, m
        # A failure cause added since can only be one that never happened here.
        new = set(got["methods"][m]["failure_causes"]) - set(entry["failure_causes"])
        assert all(got["methods"][m]["failure_causes"][c] == 0 for c in new), m


def test_the_dispatch_switch_reaches_the_subprocess():
    """The subprocess's numpy really runs without its dispatch targets (else the golden test
    would silently depend on the machine again)."""
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(_dispatch_targets())}
    code = (
        "import numpy, json; from numpy._core._multiarray_umath import __cpu_features__ as f,"
        " __cpu_dispatch__ as d; print(json.dumps([t for t in d if f.get(t)]))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert json.loads(done.stdout) == []


def _recorded(got, want):
    """``got`` restricted to the keys ``want`` records (recursively in dicts)."""
    if isinstance(want, dict):
        return {k: _recorded(got[k], v) for k, v in want.items()}
    return got
