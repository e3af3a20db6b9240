"""Measure a snippet in this tree and in an earlier revision's, alternately, in one run.

The baseline revision is checked out into a temporary git worktree (so this needs the
repository's history) and each measurement runs in a fresh subprocess with that tree on
``PYTHONPATH``, so both sides run the same snippet under the same load.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: The end of a snippet that times ``env`` under the formation controller: 3 warm-up steps,
#: then ``steps`` steps; prints follower-steps per second (``batch`` worlds).
TIMED_STEPS = r"""
policy = FormationController()
obs, _ = env.reset(seed=0)
for _ in range(3):
    obs, *_ = env.step(policy(obs))
t0 = time.perf_counter()
for _ in range(steps):
    obs, *_ = env.step(policy(obs))
print(steps * batch / (time.perf_counter() - t0))
"""


@contextlib.contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """A temporary checkout of ``rev``, removed afterwards."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), rev],
            check=True, capture_output=True,
        )  # fmt: skip
        try:
            yield base
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                check=False, capture_output=True,
            )  # fmt: skip


def _last_line(tree: Path, snippet: str, *args: str) -> str:
    """Run ``snippet`` with ``tree`` importable; its last output line."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", snippet, *args],
        check=True, capture_output=True, text=True, env=env, cwd=tree,
    )  # fmt: skip
    return out.stdout.strip().splitlines()[-1]


def measure(tree: Path, snippet: str, *args: str) -> float:
    """Run ``snippet`` with ``tree`` importable; the float on its last output line."""
    return float(_last_line(tree, snippet, *args))


def measure_json(tree: Path, snippet: str, *args: str) -> dict:
    """Run ``snippet`` with ``tree`` importable; the JSON object on its last output line."""
    return json.loads(_last_line(tree, snippet, *args))


def best_alternating(trees: dict[str, Path], snippet: str, rounds: int, *args: str) -> dict:
    """Best of ``rounds`` measurements per tree, the trees taking turns."""
    best = dict.fromkeys(trees, 0.0)
    for _ in range(rounds):
        for name, tree in trees.items():
            best[name] = max(best[name], measure(tree, snippet, *args))
    return best
