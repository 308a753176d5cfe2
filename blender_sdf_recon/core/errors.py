"""Exceptions a user can act on.

Every error raised on purpose by this package is an :class:`SDFReconError` whose message is a
sentence a person understands: which file and line, what was wrong, what to do. Operators turn
them into an ERROR report, the CLI into a one-line message and a non-zero exit code.
"""

from __future__ import annotations

from pathlib import Path


class SDFReconError(Exception):
    """Base class of errors the user can fix (bad input, impossible settings)."""


class InputFileError(SDFReconError):
    """A point cloud or mesh file that cannot be read as asked.

    ``path`` and ``line`` (1-based, may be ``None``) say where; the message says what and how
    to fix it.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.detail = message
        where = ""
        if self.path is not None:
            where = Path(self.path).name
            if line is not None:
                where += f", line {line}"
            where += ": "
        super().__init__(where + message)


class MissingNormalsError(InputFileError):
    """The file has positions but no normals; normals can be estimated instead."""


class NoSurfaceError(SDFReconError):
    """The field has no zero level set inside the grid, so there is nothing to mesh."""


class ResourceError(SDFReconError):
    """A request that would not fit in memory (or is otherwise too large to run)."""


class ModelFileError(SDFReconError):
    """A saved decoder that cannot be loaded safely (unsafe, truncated or mismatched)."""


class Cancelled(Exception):
    """Raised inside a job when the user asked it to stop. Not an error: nothing is reported."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP reached the command line: raised like Ctrl-C's KeyboardInterrupt
    (so every ``with`` block and ``except BaseException`` cleans up the same way), at the next
    progress check (see :mod:`.safeio`)."""

    def __init__(self, signum: int):
        import signal

        self.signum = int(signum)
        try:
            self.name = signal.Signals(signum).name
        except ValueError:
            self.name = f"signal {signum}"
        super().__init__(self.name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class JobBusyError(SDFReconError):
    """A reconstruction is already running for this object."""
