"""Atomic publication of a report directory.

A report is written into a temporary directory next to its target (same file system, so the
final rename is atomic) and only renamed into place once complete.  An existing report is first
renamed aside, the new one renamed in, and the old one deleted: a run that fails or is interrupted
at any point before the swap leaves the previous report exactly as it was, and the swap itself is
two renames (between them, for microseconds, the target name is absent but the old report still
exists under its aside name, ``.<name>.old-*``, and is never deleted before the new one is in).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from pathlib import Path

from studio.errors import StudioError


class StagedDirectory:
    """A temporary directory that becomes ``target`` on :meth:`publish`.

    Parameters
    ----------
    target : str or os.PathLike
        The report directory to (re)place.
    force : bool
        Replace an existing ``target``; without it an existing target is a one-line
        :class:`StudioError` (raised by the constructor, before any work is done).

    Examples
    --------
    >>> with StagedDirectory("results/thesis", force=True) as stage:  # doctest: +SKIP
    ...     (stage.path / "REPORT.md").write_text("...")
    ...     stage.publish()
    """

    def __init__(self, target, force: bool = False):
        self.target = Path(target)
        self.force = bool(force)
        check_target(self.target, self.force)
        self.path: Path | None = None
        self.published = False

    def __enter__(self) -> "StagedDirectory":
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(dir=parent, prefix=f".{self.target.name}.tmp-"))
        except OSError as exc:
            raise StudioError(f"cannot create the report directory ({exc.strerror}); choose "
                              "another --out", where=str(self.target)) from None
        return self

    def publish(self) -> Path:
        """Move the staged directory onto the target (see the module docstring)."""
        # Checked again: another run may have written the target while this one worked.
        check_target(self.target, self.force)
        os.chmod(self.path, 0o755)  # mkdtemp makes it 0700; a report is meant to be read
        aside = None
        if self.target.exists() or self.target.is_symlink():
            aside = self.target.parent / f".{self.target.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.target, aside)
        try:
            os.replace(self.path, self.target)
        except BaseException:
            if aside is not None:
                os.replace(aside, self.target)
            raise
        self.published = True
        if aside is not None:
            if aside.is_dir() and not aside.is_symlink():
                shutil.rmtree(aside, ignore_errors=True)
            else:
                aside.unlink(missing_ok=True)
        return self.target

    def discard(self) -> None:
        """Delete the staged directory (nothing else is touched)."""
        if self.path is not None and self.path.exists() and not self.published:
            shutil.rmtree(self.path, ignore_errors=True)

    def __exit__(self, exc_type, exc, tb):
        self.discard()
        return False


def check_target(target: Path, force: bool) -> None:
    """Refuse an existing report without ``force``, and a target that is a file."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise StudioError("exists and is not a directory; choose another --out",
                          where=str(target))
    if target.exists() and not force:
        raise StudioError("a report exists here; pass --force to replace it (or --out DIR)",
                          where=str(target))
