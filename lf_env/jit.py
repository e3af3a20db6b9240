"""The compiled kernels' common ground: the numba decorator and rows of broadcast arguments.

Each formula of the math core is one scalar function compiled with :data:`jit`; the public
functions and the world's hot path loop over rows with the same function. Kernels are
cached on disk (``cache=True``) in a folder keyed on the sources they may compile in
(:func:`use_source_keyed_cache`): the first run of a version of them compiles, later runs
load. Floats
follow numpy's error model (a division by zero gives inf or NaN, never an exception) and
numpy's arithmetic (no fast-math contraction), so a kernel computes what the same numpy
expression computes.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
from pathlib import Path

import numba
import numpy as np

__all__ = [
    "as_grid",
    "as_rows",
    "jit",
    "maximum",
    "minimum",
    "source_key",
    "use_source_keyed_cache",
]


def source_key(*packages: Path) -> str:
    """A hash of every ``.py`` file below the folders ``packages`` (paths and contents) and
    of numba's version."""
    digest = hashlib.sha256(numba.__version__.encode())
    for package in packages:
        for path in sorted(Path(package).rglob("*.py")):
            digest.update(str(path.relative_to(package.parent)).encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def use_source_keyed_cache(package: Path, keep: int = 4) -> Path:
    """Cache the kernels decorated from now on in a folder of this version of the sources
    below ``package`` (those of the kernels and of every formula they inline).

    numba's own cache notices a change only in the file that defines a kernel, so a kernel
    that inlines a formula of another file would load its old machine code after that file
    changed; keyed on the sources (:func:`source_key`), any change starts a fresh cache.
    The folder is ``<package name>-<key>`` below ``NUMBA_CACHE_DIR`` when that is set, else
    below ``~/.cache/lf-env/numba``; the ``keep`` most recent other versions of the package
    stay, older ones are deleted. (safety_filters keys its kernels the same way: the two
    packages share no code.)

    Returns:
        The folder.
    """
    root = Path(os.environ.get("NUMBA_CACHE_DIR") or Path.home() / ".cache/lf-env/numba")
    folder = root / f"{package.name}-{source_key(package)}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)  # the most recently used
        mine = sorted(root.glob(f"{package.name}-*"), key=lambda p: p.stat().st_mtime)
        for old in [p for p in mine if p != folder][:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    except OSError:  # a read-only home: numba's own locations
        return folder
    numba.config.CACHE_DIR = str(folder)
    return folder


use_source_keyed_cache(Path(__file__).parent)

#: The decorator of every kernel of lf_env.
jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@jit
def maximum(a: float, b: float) -> float:
    """``np.maximum`` of two numbers: NaN if either is NaN, else the larger (``a`` on a tie)."""
    return a if (a >= b or np.isnan(a)) else b


@jit
def minimum(a: float, b: float) -> float:
    """``np.minimum`` of two numbers: NaN if either is NaN, else the smaller (``a`` on a tie)."""
    return a if (a <= b or np.isnan(a)) else b


def as_rows(*arrays: np.ndarray) -> tuple[tuple[int, ...], list[np.ndarray]]:
    """Broadcast the leading axes of float arrays ``[..., k_i]`` against each other.

    Returns:
        ``(leading shape, [array [R, k_i] C-contiguous float64])`` with R the product of
        the leading shape (views where the arrays already have it).
    """
    lead = arrays[0].shape[:-1]
    if any(a.shape[:-1] != lead for a in arrays[1:]):  # (broadcast_shapes costs microseconds)
        lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    rows = []
    for a in arrays:
        if a.shape[:-1] != lead:
            a = np.broadcast_to(a, lead + a.shape[-1:])
        row = a.reshape(-1, a.shape[-1])
        if row.dtype != np.float64 or not row.flags.c_contiguous:
            row = np.ascontiguousarray(row, dtype=np.float64)
        rows.append(row)
    return lead, rows


def as_grid(array: np.ndarray) -> np.ndarray:
    """A float array ``[..., k]`` as ``[A, B, k]`` float64 with ``A * B`` its leading entries
    (``B`` its last leading axis of size other than 1), a view where its layout allows:
    a strided array (a fancy-indexed ``[T, k, 3]``, or ``[T, k, 1, 3]``, say) is read in
    place, where :func:`as_rows` copies it to rows.
    """
    if array.dtype != np.float64:
        array = array.astype(np.float64)
    # Dropping axes of size 1 is always a view; merging the others may copy.
    lead = [size for size in array.shape[:-1] if size != 1]
    if len(lead) < 2:
        lead = [1] * (2 - len(lead)) + lead
    return array.reshape(math.prod(lead[:-1]), lead[-1], array.shape[-1])
