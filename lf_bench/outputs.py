"""Writing a run's files into its output folder so that nothing is lost or half-written.

Written into a temporary folder, moved in when complete, the index file last; stale files
of an earlier run are removed (docs/benchmark.md, "Outputs").
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["publish"]


def publish(
    out: str | os.PathLike,
    write: Callable[[Path], list[Path]],
    index: str,
    patterns: tuple[str, ...],
) -> list[Path]:
    """Write a run's files atomically into ``out``.

    Args:
        out: The output folder (created if missing).
        write: Writes the files into the folder it is given and returns their paths; the
            index file among them is moved in last.
        index: The name of the index file.
        patterns: Glob patterns of the files this kind of run writes; those in ``out``
            that this run did not write are removed as stale.

    Returns:
        The final paths, the index last.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
    try:
        written = write(tmp)
        names = {p.name for p in written}
        (out / index).unlink(missing_ok=True)
        for old in out.iterdir():
            if (
                old.is_file()
                and old.name not in names
                and any(fnmatch.fnmatch(old.name, pat) for pat in patterns)
            ):
                old.unlink()
        final = []
        for path in sorted(written, key=lambda p: p.name == index):
            target = out / path.name
            os.replace(path, target)
            final.append(target)
        return final
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
