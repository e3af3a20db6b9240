"""lf-bench: the paper's comparison and the benchmark of conditions, on lf_env, perception and
safety_filters (the ``lf-bench`` command is :func:`lf_bench.cli.main`)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from lf_bench.config import ProtocolConfig
from lf_bench.report import run_reproduction

try:
    __version__ = _version("lf-env")
except PackageNotFoundError:  # the source tree, not installed
    __version__ = "0+unknown"

__all__ = ["ProtocolConfig", "run_reproduction"]
