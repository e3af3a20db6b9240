"""Packaging: every package's version comes from the installed metadata, and a built wheel
installs in a clean venv and runs lf-bench there (slow: it builds and installs)."""

from __future__ import annotations

import json
import subprocess
import sys
import venv
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_each_package_has_the_installed_version():
    import lf_bench
    import lf_env
    import perception
    import safety_filters

    want = version("lf-env")
    for package in (lf_env, safety_filters, perception, lf_bench):
        assert package.__version__ == want, package.__name__


@pytest.mark.slow
def test_a_built_wheel_installs_in_a_clean_venv_and_runs_lf_bench(tmp_path):
    """Measured here: 1-3 minutes (the build, and pip installing the dependencies from its
    cache), hence slow."""
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w",
         str(dist), str(ROOT)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    (wheel,) = dist.glob("lf_env-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "-c", str(ROOT / "constraints.txt"),
         str(wheel)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    out = tmp_path / "run"
    proc = subprocess.run(
        [str(env_dir / "bin" / "lf-bench"), "reproduce", "--trials", "5", "--calibration-runs",
         "100", "--no-figures", "--out", str(out)],
        capture_output=True, text=True, cwd=tmp_path, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]
    probe = "import lf_env, safety_filters; print(lf_env.__version__, safety_filters.__version__)"
    shown = subprocess.run([str(python), "-c", probe], capture_output=True, text=True, check=True)
    assert shown.stdout.split() == [version("lf-env")] * 2
