"""Every name in every ``__all__`` of every module of the four packages imports.

The modules are found from the source tree, so a new module is covered without a list to
keep; a module that declares no ``__all__`` (scripts, ``__main__``) only has to import.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lf_env", "safety_filters", "perception", "lf_bench")


def _module_names() -> list[str]:
    names = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__main__":
                continue
            if parts[-1] == "__init__":
                parts.pop()
            names.append(".".join(parts))
    return names


MODULES = _module_names()


def test_the_modules_were_found():
    assert {"lf_env", "safety_filters", "perception", "lf_bench"} <= set(MODULES)
    assert len(MODULES) > 50


@pytest.mark.parametrize("module", MODULES)
def test_every_public_name_imports(module):
    mod = importlib.import_module(module)
    names = getattr(mod, "__all__", [])
    assert len(set(names)) == len(names), f"{module}.__all__ repeats a name"
    namespace: dict = {}
    exec(f"from {module} import *", namespace)
    missing = [name for name in names if name not in namespace]
    assert not missing, f"{module}.__all__ names {missing}, which do not import"
