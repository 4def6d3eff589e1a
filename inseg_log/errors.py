"""Exception types with the exit codes the CLI maps them to.

Every error a user can cause (bad paths, corrupt files, invalid config) is an ``InsegError`` whose
message is one line; the CLI prints it without a traceback and exits with ``exit_code``.
"""

from __future__ import annotations


class InsegError(Exception):
    """Base class of all user-facing errors."""

    exit_code: int = 1


class ConfigError(InsegError):
    """An invalid configuration file, override or option."""

    exit_code = 2


class InputError(InsegError):
    """A missing, unreadable, corrupt or unsuitable input file."""

    exit_code = 2


class RecordingError(InputError):
    """A recording that cannot be read or lacks what was asked of it."""


class OutputExistsError(InsegError):
    """The output path exists and overwriting was not allowed."""

    exit_code = 2


class SchemaMismatchError(RecordingError):
    """A recording's message schema differs from this version's."""


class OutputError(InsegError):
    """An output that cannot be written (permissions, read-only or full disk, a directory).

    Exit 1: the input was fine, the run failed.
    """


class SameFileError(InsegError):
    """An output path that is the input file (after resolving links): never overwritten."""

    exit_code = 2


class RecordFailedError(InsegError):
    """A recording stopped by an error; what was recorded so far is kept (see ``kept``)."""

    def __init__(self, message: str, kept: str | None = None, exit_code: int = 1) -> None:
        super().__init__(message)
        self.kept = kept
        self.exit_code = exit_code


class FrameSkipped(InsegError):
    """A stage could not process one frame (no valid depth, no segments): the frame is recorded
    as skipped with this reason, the recording goes on."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"{stage}: {reason}")
        self.stage = stage
        self.reason = reason


def os_error_line(exc: OSError, what: str = "") -> str:
    """One line for an OSError: ``what: PATH: strerror`` (no errno tuple, no traceback)."""
    reason = exc.strerror or type(exc).__name__
    name = exc.filename
    parts = [p for p in (what, str(name) if name else "", reason) if p]
    return ": ".join(parts)
