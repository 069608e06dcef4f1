"""Every error the project store, the importer, the batch runner and the exporter raise on purpose.

Each carries one sentence for a person (``str(exc)``). The web tool maps them to HTTP statuses by
class: :class:`NotFoundError` -> 404, :class:`InvalidArgument` -> 422, :class:`ProjectBusy` and
:class:`ConflictError` -> 409, :class:`DiskFullError` -> 507, other :class:`StoreError` -> 500.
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


class StoreBusy(StoreError):
    """The database stayed locked by another writer for longer than the busy timeout."""


class SchemaTooNew(StoreError):
    """The project was written by a newer sfl whose schema this version does not know."""


class DiskFullError(StoreError, OSError):
    """A write failed because the disk (or quota) is full."""


class StorePermissionError(StoreError, PermissionError):
    """A write failed because the file or folder is not writable."""


class ExportError(StoreError):
    """An export could not be written; nothing was left half-written."""


class FileChanged(ConflictError):
    """A source file differs from the one registered at import (checksum mismatch)."""


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_NO_PERMISSION = {errno.EACCES, errno.EPERM, errno.EROFS}


def os_error(exc: OSError, doing: str) -> StoreError | None:
    """Turn a disk-full or permission ``OSError`` into a one-sentence :class:`StoreError`.

    doing: what was being done, e.g. ``"writing the export to /data/out"``. Returns None for other
    errors, which the caller re-raises or reports as they are.
    """
    where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
    if exc.errno in _DISK_FULL:
        return DiskFullError(f"disk full while {doing}{where}: free some space or choose another location")
    if exc.errno in _NO_PERMISSION or isinstance(exc, PermissionError):
        return StorePermissionError(f"permission denied while {doing}{where}: check that the folder is writable")
    return None
