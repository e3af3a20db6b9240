"""The decorators of safety_filters' compiled kernels (numba, cached on disk in a folder per
version of safety_filters' sources, see :func:`_use_source_keyed_cache`).

Floats follow numpy's error model (a division by zero gives inf or NaN, never an exception)
and numpy's arithmetic (no fast-math contraction), so a kernel computes what the same numpy
expression computes. The first run compiles the kernels, later runs load them.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numba

__all__ = ["jit", "row_jit"]


def _use_source_keyed_cache(keep: int = 4) -> None:
    """Cache the kernels decorated from now on in a folder of this version of the package's
    sources (below ``NUMBA_CACHE_DIR``, or ``~/.cache/lf-env/numba``; the ``keep`` most
    recent other versions stay). numba's own cache notices a change only in a kernel's own
    file, and the fused kernels inline row functions of other files. lf_env keys its kernels
    the same way (``lf_env.jit``); the two packages share no code."""
    package = Path(__file__).parent
    digest = hashlib.sha256(numba.__version__.encode())
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes())
    root = Path(os.environ.get("NUMBA_CACHE_DIR") or Path.home() / ".cache/lf-env/numba")
    folder = root / f"safety_filters-{digest.hexdigest()[:16]}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)
        mine = sorted(root.glob("safety_filters-*"), key=lambda p: p.stat().st_mtime)
        for old in [p for p in mine if p != folder][:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    except OSError:  # a read-only home: numba's own locations
        return
    numba.config.CACHE_DIR = str(folder)


_use_source_keyed_cache()

#: The decorator of every kernel of safety_filters.
jit = numba.njit(cache=True, error_model="numpy", nogil=True)

#: The decorator of a row function (whole arrays and an instance index, called by kernels
#: once per instance): numba inlines it into each caller, since a call that passes many
#: arrays costs more than a row's arithmetic and LLVM does not inline it.
row_jit = numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
