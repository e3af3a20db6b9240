"""Every benchmark of the project, one table (``make bench``).

Each benchmark reports ratios against a baseline measured in the same run, because the
machine is shared and absolute times drift; the results are also written to
``results/bench.json``.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _flatten(tree: dict, prefix: str = ""):
    """(dotted key, number) pairs of a nested result dict."""
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _flatten(value, name + ".")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield name, value


def main() -> int:
    results = {}
    names = (
        "bench_qp",
        "bench_env",
        "bench_jit",
        "bench_rl",
        "bench_reproduce",
        "bench_suite",
        "bench_soak",
        "bench_camera",
        "bench_ray",
    )
    for name in names:
        if not (HERE / f"{name}.py").exists():
            continue
        module = importlib.import_module(name)
        print(f"\n== {name}")
        res = module.run(quick="--quick" in sys.argv)
        results[name] = res
        for key, value in _flatten(res):
            print(f"  {key:44s} {value:14.3f}")
    out = Path("results")
    out.mkdir(exist_ok=True)
    (out / "bench.json.tmp").write_text(json.dumps(results, indent=2, default=str))
    (out / "bench.json.tmp").replace(out / "bench.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
