"""Writing a run's files into its output folder so that nothing is lost or half-written.

Written into a temporary folder, moved in when complete, the index file last; stale files
of an earlier run are removed (docs/benchmark.md, "Outputs"). The folder is checked before
any work (:func:`check_writable`), and results that cannot be written there at the end go
to a temporary folder instead (:class:`Destination`).
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["Destination", "WriteError", "check_writable", "publish"]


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


def check_writable(out: str | os.PathLike) -> None:
    """Create the folder ``out`` and write (then remove) a test file in it, before any work.

    Raises:
        ValueError: ``out`` exists and is not a folder, or cannot be created or written
            (the message names the folder and the system's reason).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        try:
            os.write(fd, b"lf-bench write test\n")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{out} cannot be written ({exc.strerror or exc})") from None


class Destination:
    """Where a command's results go: its output folder or, once writing there has failed
    (disk full, folder removed or made read-only mid-run), a new temporary folder that
    receives everything written from then on, so that no result is lost.

    Args:
        out: The output folder.
    """

    def __init__(self, out: str | os.PathLike) -> None:
        self.out = Path(out)
        self.rescue: Path | None = None
        self.error: OSError | None = None

    def write(self, write: Callable[[Path], list[Path]], sub: str = "") -> list[Path]:
        """``write(folder)`` into ``out / sub``, or into the temporary folder's ``sub`` if
        that fails with an OSError (or failed before); returns what ``write`` returns."""
        if self.rescue is None:
            try:
                return write(self.out / sub)
            except OSError as exc:
                self.error = exc
                self.rescue = Path(tempfile.mkdtemp(prefix="lf-bench-results-"))
        return write(self.rescue / sub)

    @property
    def folder(self) -> Path:
        """The folder the results are in: ``out``, or the temporary folder."""
        return self.out if self.rescue is None else self.rescue

    def check(self) -> None:
        """Raise :class:`WriteError` if the results went to the temporary folder."""
        if self.error is not None:
            raise WriteError(self.out, self.error, self.rescue)


class WriteError(OSError):
    """The results could not be written to their folder and are in a temporary one."""

    def __init__(self, out: Path, cause: OSError, rescue: Path | None) -> None:
        reason = cause.strerror or str(cause)
        super().__init__(f"could not write the results to {out}/ ({reason}); they are in {rescue}/")
        self.out, self.cause, self.rescue = out, cause, rescue
