"""Every python block of README.md runs as written, on its own, in a fresh interpreter (a
block that trains a policy in `make bench`)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 4


def _marks(code: str) -> list:
    # A block that trains a policy runs in `make bench`: `tests/test_sb3.py` trains the same
    # PPO through the same adapter at a small size in `make test`.
    return [pytest.mark.slow] if ".learn(" in code else []


@pytest.mark.parametrize(
    "index", [pytest.param(i, marks=_marks(code)) for i, code in enumerate(BLOCKS)]
)
def test_readme_block_runs_on_its_own(index, tmp_path):
    code = BLOCKS[index]
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, f"README block {index} failed:\n{code}\n{proc.stderr[-3000:]}"
