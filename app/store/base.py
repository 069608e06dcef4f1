"""What every table module of the store shares: value conversions and the :class:`Table` base."""

from __future__ import annotations

import json
import math
import sqlite3
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

from app.errors import DiskFullError, StoreBusy, StoreError, StoreIOError, StorePermissionError

if TYPE_CHECKING:
    from sqlite_utils import Database

    from .db import Store


@lru_cache(maxsize=1)
def software_version() -> str:
    """The installed sfl version (``0+unknown`` when sfl is not installed as a package)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sfl")
    except PackageNotFoundError:
        return "0+unknown"


def utc_now() -> str:
    """Current time as ISO 8601 UTC with milliseconds, e.g. ``2026-12-14T03:00:00.123Z``."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def age_s(iso: str) -> float:
    """Seconds since the ISO 8601 UTC time ``iso`` (as :func:`utc_now` writes it)."""
    t = datetime.fromisoformat(iso.replace("Z", "+00:00"))
    return (datetime.now(timezone.utc) - t).total_seconds()


def finite_or_none(x: Any) -> float | None:
    """``float(x)``, or None for None, NaN and infinities (SQLite and JSON have no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def json_ready(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float, however deep in dicts and lists, made None."""
    if isinstance(obj, float):
        return finite_or_none(obj)
    if isinstance(obj, dict):
        return {str(k): json_ready(x) for k, x in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(x) for x in obj]
    return obj


def to_json(obj: Any) -> str:
    """Compact, key-sorted JSON; NaN and infinities become null."""
    return json.dumps(json_ready(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def from_json(text: str | None) -> Any:
    """Inverse of :func:`to_json` (None stays None)."""
    return None if text is None else json.loads(text)


def sql_in(values: Iterable[str]) -> str:
    """An SQL list literal of fixed strings, ``('a', 'b')``; for constants only, never user input."""
    return "(" + ", ".join(f"'{v}'" for v in values) + ")"


def placeholders(n: int) -> str:
    """``?, ?, ?`` for ``n`` parameters."""
    return ", ".join("?" * n)


def sqlite_error(exc: sqlite3.Error, doing: str, db_path: Path) -> StoreError | None:
    """A one-sentence store error for lock, disk-full and permission failures of SQLite."""
    name = getattr(exc, "sqlite_errorname", "") or ""
    text = str(exc).lower()
    if name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in text:
        return StoreBusy(f"{db_path} stayed locked by another writer while {doing}; try again in a moment")
    if name.startswith("SQLITE_FULL") or "disk is full" in text or (
            name.startswith("SQLITE_IOERR") or "disk i/o error" in text) and disk_nearly_full(Path(db_path).parent):
        return DiskFullError(f"disk full while {doing} ({db_path}): free some space and run the command again")
    if name.startswith(("SQLITE_READONLY", "SQLITE_PERM", "SQLITE_CANTOPEN")) or "readonly" in text:
        return StorePermissionError(f"cannot write {db_path} while {doing}: the project folder is not writable")
    if name.startswith("SQLITE_IOERR") or "disk i/o error" in text:
        return StoreIOError(f"{db_path} could not be read or written while {doing} ({exc}): its files may have been "
                            "deleted or moved under the running tool; nothing more was recorded, restart the tool")
    return None


class Table:
    """The queries on one table (or a few that change together) of an open :class:`Store`.

    A table object shares the store's connection and transactions: ``store.pairs``,
    ``store.fits``, ... Reads return plain JSON-ready dicts.
    """

    def __init__(self, store: "Store") -> None:
        self.store = store

    @property
    def db(self) -> "Database":
        """The store's sqlite-utils Database."""
        return self.store.db

    def _q(self, sql: str, params: Iterable | dict | None = None) -> list[dict]:
        return self.store.query(sql, params)

    def _one(self, sql: str, params: Iterable | dict | None = None) -> dict | None:
        return self.store.query_one(sql, params)

    def _need_tx(self) -> None:
        assert self.db.conn.in_transaction, "call this inside `with store.write():`"


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this machine."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user's
        return True
    return True


FULL_DISK_BYTES = 1 << 20
"""Free space (bytes) under which a failing SQLite call is taken as the disk being full."""


def disk_nearly_full(folder) -> bool:
    """Whether the disk holding ``folder`` has less than :data:`FULL_DISK_BYTES` free."""
    import shutil

    try:
        return shutil.disk_usage(folder).free < FULL_DISK_BYTES
    except OSError:
        return False
