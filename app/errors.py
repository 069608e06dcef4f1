"""Every error ``app`` raises on purpose, and the one table that says how each one ends.

Each error carries one sentence for a person (``str(exc)``). :data:`ERROR_TABLE` maps the classes
to the exit code of the ``sfl`` command line and to the HTTP status of the web tool, so the two
front ends cannot disagree: :func:`exit_code` and :func:`http_status` read it (first matching row
wins, so subclasses come before their bases).

Importing this module imports nothing beyond the standard library.
"""

from __future__ import annotations

import errno


class StoreError(Exception):
    """Base class of the errors raised on purpose by ``app`` (never a bare traceback for users)."""


class NotFoundError(StoreError, LookupError):
    """A lookup by id or name found nothing."""

    what = "record"

    def __init__(self, key: object, where: str = "") -> None:
        self.key = key
        suffix = f" in {where}" if where else ""
        super().__init__(f"no {self.what} {key}{suffix}")


class ResultNotFound(NotFoundError):
    """A training run, an evaluation or one of their files is not in the project (the message says which)."""

    def __init__(self, message: str) -> None:
        self.key = message
        StoreError.__init__(self, message)


class ProjectNotFound(NotFoundError):
    """No project (no ``project.db``) at the given path or name."""

    what = "project"

    def __init__(self, key: object, where: str = "") -> None:
        self.key = key
        StoreError.__init__(self, f"no sfl project at {key} (create one with `sfl init {key}`)")


class PairNotFound(NotFoundError):
    """No pair with that id."""

    what = "pair"


class FrameNotFound(NotFoundError):
    """No frame with that id."""

    what = "frame"


class FitNotFound(NotFoundError):
    """No fit with that id (or the pair has no fit yet)."""

    what = "fit"


class LabelSetNotFound(NotFoundError):
    """No label set with that id."""

    what = "label set"


class ExportNotFound(NotFoundError):
    """No export with that id."""

    what = "export"


class JobNotFound(NotFoundError):
    """No job with that id."""

    what = "job"


class ViewNotFound(NotFoundError):
    """No open 3D view with that token (the review page opens one: ``POST .../pairs/{id}/view``)."""

    what = "3D view"


class InvalidArgument(StoreError, ValueError):
    """A value given by the user is not allowed (bad status, sort key, decision, name, path...)."""


class InvalidProjectPath(InvalidArgument):
    """A project name or a path inside a project is not allowed (traversal, odd characters)."""


class ConflictError(StoreError):
    """The request contradicts the project's state (e.g. accepting a pair that has no fit)."""


class ProjectExists(ConflictError):
    """``init`` was asked to create a project where a non-project folder already has content."""


class ProjectBusy(ConflictError):
    """Another process is labelling (or exporting) this project right now."""


class FileChanged(ConflictError):
    """A source file differs from the one registered at import (checksum mismatch)."""


class ViewerOff(ConflictError):
    """The request needs the 3D viewer, which this server was started without."""


class StoreBusy(StoreError):
    """The database stayed locked by another writer for longer than the busy timeout."""


class SchemaTooNew(StoreError):
    """The project was written by a newer sfl whose schema this version does not know."""


class StoreIOError(StoreError):
    """The project database's files could not be read or written (deleted or moved under a running
    tool, a failing disk)."""


class DiskFullError(StoreError, OSError):
    """A write failed because the disk (or quota) is full."""


class StorePermissionError(StoreError, PermissionError):
    """A write failed because the file or folder is not writable."""


class ExportError(StoreError):
    """An export could not be written; nothing was left half-written."""


class ExecutorError(StoreError):
    """The executor of a label run could not be started (e.g. the Dask scheduler is unreachable)."""


class JobCancelled(KeyboardInterrupt):
    """Raised inside a job's progress hook when the user cancelled it: an interrupt, so library
    calls record the job as cancelled and clean up as they do for Ctrl-C."""


def some_ids(ids, shown: int = 10) -> str:
    """``"3, 5, 9"``, or the first ``shown`` ids and how many more: an error names ids boundedly."""
    ids = list(ids)
    head = ", ".join(str(i) for i in ids[:shown])
    return head if len(ids) <= shown else f"{head} and {len(ids) - shown:,} more"


ERROR_TABLE: tuple[tuple[type[BaseException], int, int], ...] = (
    # (class, exit code of the CLI, HTTP status)
    (NotFoundError, 2, 404),
    (FileNotFoundError, 2, 404),
    (InvalidArgument, 2, 422),
    (ConflictError, 1, 409),
    (ExportError, 1, 409),
    (DiskFullError, 1, 507),
    (StoreBusy, 1, 503),
    (StoreIOError, 1, 503),
    (StorePermissionError, 1, 403),
    (ValueError, 2, 422),
    (OverflowError, 2, 422),
    (StoreError, 1, 500),
)
"""How each error ends: exit code 2 means bad arguments or an unknown project or pair, 1 that
the project's state or the machine refused; the HTTP statuses follow the same split."""

USER_ERRORS: tuple[type[BaseException], ...] = (StoreError, ValueError, FileNotFoundError, OverflowError)
"""The errors a front end shows as one sentence (anything else is a bug and is logged)."""


def _row(exc: BaseException) -> tuple[int, int]:
    for cls, code, status in ERROR_TABLE:
        if isinstance(exc, cls):
            return code, status
    return 1, 500


def exit_code(exc: BaseException) -> int:
    """The ``sfl`` exit code for ``exc`` (:data:`ERROR_TABLE`; 1 for anything not in it)."""
    return _row(exc)[0]


def http_status(exc: BaseException) -> int:
    """The HTTP status for ``exc`` (:data:`ERROR_TABLE`; 500 for anything not in it)."""
    return _row(exc)[1]


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_NO_PERMISSION = {errno.EACCES, errno.EPERM, errno.EROFS}


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is an ``OSError`` saying the disk (or quota) is full."""
    return isinstance(exc, OSError) and exc.errno in _DISK_FULL


def is_permission_denied(exc: BaseException) -> bool:
    """Whether ``exc`` is an ``OSError`` saying a file or folder may not be read or written."""
    return isinstance(exc, PermissionError) or (isinstance(exc, OSError) and exc.errno in _NO_PERMISSION)


def os_error(exc: OSError, doing: str) -> StoreError | None:
    """Turn a disk-full or permission ``OSError`` into a one-sentence :class:`StoreError`.

    doing: what was being done, e.g. ``"writing the export to /data/out"``. Returns None for other
    errors, which the caller re-raises or reports as they are.
    """
    where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
    if is_disk_full(exc):
        return DiskFullError(f"disk full while {doing}{where}: free some space or choose another location")
    if is_permission_denied(exc):
        return StorePermissionError(f"permission denied while {doing}{where}: check that the folder is writable")
    return None
