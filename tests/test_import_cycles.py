"""No import cycle among the modules of the four packages, read from their source.

Every import counts, at module level, inside functions and under ``TYPE_CHECKING``: each
names the module it loads (and, for ``from X import Y``, the submodule ``X.Y`` when there
is one). An edge to a package's ``__init__`` is not followed to its submodules (that would
make every re-export a cycle), and the ``__init__`` modules' own imports are not edges.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lf_env", "safety_filters", "perception", "lf_bench")


def modules(root: Path, packages: tuple[str, ...]) -> tuple[dict[str, Path], set[str]]:
    """``{dotted module name: path}`` of every source file, and the names of the packages."""
    found: dict[str, Path] = {}
    packages_found: set[str] = set()
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
                packages_found.add(".".join(parts))
            found[".".join(parts)] = path
    return found, packages_found


def _imported(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """The dotted names an import statement may load, absolute."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    return [name] + [f"{name}.{alias.name}" for alias in node.names]


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, set[str]]:
    """Module -> the modules of ``packages`` it imports (package ``__init__`` excluded)."""
    found, package_names = modules(root, packages)
    graph: dict[str, set[str]] = {name: set() for name in found}
    for name, path in found.items():
        if name in package_names:
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            for target in _imported(node, name, False):
                if target in found and target != name and target not in package_names:
                    graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_the_packages_have_no_import_cycle():
    graph = import_graph(ROOT, PACKAGES)
    assert len(graph) > 50, "the packages' sources were not found"
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_sees_a_planted_cycle(tmp_path):
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "from pkg.a import A\n",
            "pkg/a.py": "from pkg.b import B\nA = 1\n",
            # A function-level import and a relative one close the circle a -> b -> c -> a.
            "pkg/b.py": "def f():\n    from . import c\nB = 2\n",
            "pkg/c.py": (
                "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import A\n"
            ),
            # Importing the package's __init__ is no edge to its submodules.
            "pkg/d.py": "import pkg\nfrom pkg import A\n",
            "pkg/sub/__init__.py": "",
            "pkg/sub/e.py": "from ..d import pkg\n",
        },
    )
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.c"] == {"pkg.a"} and graph["pkg.d"] == set()
    assert graph["pkg.sub.e"] == {"pkg.d"}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.c"]]


def test_a_tree_without_cycles_passes(tmp_path):
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "import pkg.b\n", "pkg/b.py": ""})
    assert cycles(import_graph(tmp_path, ("pkg",))) == []
