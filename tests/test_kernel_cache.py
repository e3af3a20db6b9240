"""The kernels' disk cache is keyed on their sources: a change in a formula another file's
kernel inlines compiles that kernel again (numba's own cache would load the old code)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba

import lf_env
import safety_filters
from lf_env.geometry import _relative_rows
from lf_env.jit import source_key
from safety_filters.cbf import _solve_cbf_rows

ROOT = Path(__file__).resolve().parents[1]

#: A package whose kernel (in kernel.py) inlines a formula of another file (formula.py).
KERNEL = """
from pathlib import Path
from lf_env.jit import jit, use_source_keyed_cache
use_source_keyed_cache(Path(__file__).parent)
from minipkg.formula import f

@jit
def kernel(x):
    return f(x)
"""


def _run(pkg_parent: Path, cache: Path) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": f"{pkg_parent}:{ROOT}"}
    code = "from minipkg.kernel import kernel; print(kernel(2.0))"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_a_changed_formula_in_another_file_is_compiled_again(tmp_path):
    pkg = tmp_path / "src" / "minipkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "kernel.py").write_text(textwrap.dedent(KERNEL))
    formula = "from lf_env.jit import jit\n\n@jit\ndef f(x):\n    return {}\n"
    (pkg / "formula.py").write_text(formula.format("x + 1.0"))
    cache = tmp_path / "cache"
    assert _run(pkg.parent, cache) == "3.0"
    assert _run(pkg.parent, cache) == "3.0"  # loaded from the cache
    folders = {p for p in cache.iterdir() if p.is_dir()}
    (pkg / "formula.py").write_text(formula.format("x * 10.0"))  # kernel.py is untouched
    assert _run(pkg.parent, cache) == "20.0"
    assert len({p for p in cache.iterdir() if p.is_dir()} - folders) == 1  # a new version's


def test_the_key_covers_every_source_file(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("A = 1\n")
    (pkg / "sub" / "b.py").write_text("B = 2\n")
    key = source_key(pkg)
    assert source_key(pkg) == key
    (pkg / "sub" / "b.py").write_text("B = 3\n")
    changed = source_key(pkg)
    assert changed != key
    (pkg / "notes.txt").write_text("not a source")
    assert source_key(pkg) == changed


def test_the_packages_kernels_are_cached_under_their_sources_key():
    lf_dir = Path(lf_env.__file__).parent
    sf_dir = Path(safety_filters.__file__).parent
    for kernel, key in ((_relative_rows, source_key(lf_dir)),
                        (_solve_cbf_rows, None)):  # fmt: skip
        path = Path(kernel._cache._cache_path)
        if key is None:  # safety_filters' own hash of its sources
            assert any(part.startswith(f"{sf_dir.name}-") for part in path.parts), path
        else:
            assert f"{lf_dir.name}-{key}" in path.parts, (kernel, path)
    assert numba.config.CACHE_DIR
