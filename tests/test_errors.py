"""The one error table: every error raised on purpose gets one exit code and one HTTP status."""

from __future__ import annotations

import errno

import pytest

from app.errors import (
    ERROR_TABLE,
    USER_ERRORS,
    ConflictError,
    DiskFullError,
    ExportError,
    FileChanged,
    InvalidArgument,
    PairNotFound,
    ProjectBusy,
    ProjectNotFound,
    StoreBusy,
    StoreError,
    StorePermissionError,
    ViewerOff,
    exit_code,
    http_status,
    is_disk_full,
    is_permission_denied,
    os_error,
)
from sfl_core.errors import ScanFormatError


def test_no_row_of_the_table_is_hidden_by_an_earlier_one():
    for i, (cls, _, _) in enumerate(ERROR_TABLE):
        for earlier, _, _ in ERROR_TABLE[:i]:
            assert not issubclass(cls, earlier), f"{cls.__name__} is shadowed by {earlier.__name__}"


@pytest.mark.parametrize("exc, code, status", [
    (ProjectNotFound("p"), 2, 404),
    (PairNotFound(3), 2, 404),
    (FileNotFoundError("x"), 2, 404),
    (InvalidArgument("bad"), 2, 422),
    (ScanFormatError("a.bin", "is truncated"), 2, 422),
    (ValueError("bad"), 2, 422),
    (ConflictError("no"), 1, 409),
    (ProjectBusy("busy"), 1, 409),
    (FileChanged("changed"), 1, 409),
    (ViewerOff("off"), 1, 409),
    (ExportError("no"), 1, 409),
    (DiskFullError("full"), 1, 507),
    (StoreBusy("locked"), 1, 503),
    (StorePermissionError("read-only"), 1, 403),
    (StoreError("other"), 1, 500),
    (RuntimeError("a bug"), 1, 500),
])
def test_exit_codes_and_http_statuses_come_from_the_table(exc, code, status):
    assert (exit_code(exc), http_status(exc)) == (code, status)


def test_os_errors_become_one_sentence():
    full = OSError(errno.ENOSPC, "No space left on device", "/data/out/x.npz")
    assert is_disk_full(full) and not is_permission_denied(full)
    mapped = os_error(full, "writing the export")
    assert isinstance(mapped, DiskFullError) and "disk full while writing the export (/data/out/x.npz)" in str(mapped)
    denied = PermissionError(errno.EACCES, "Permission denied")
    assert is_permission_denied(denied) and isinstance(os_error(denied, "writing"), StorePermissionError)
    assert is_permission_denied(OSError(errno.EROFS, "Read-only file system"))
    assert os_error(OSError(errno.EIO, "I/O error"), "reading") is None
    assert all(issubclass(cls, BaseException) for cls in USER_ERRORS)
