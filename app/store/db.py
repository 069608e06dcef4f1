"""The project store: one project folder, its ``project.db`` and the query functions on it.

:class:`Store` is what the CLI and the web tool both call. Reads return plain JSON-ready dicts
(keys documented on each method), so the ``--json`` outputs and the HTTP API are the same rows.

Concurrency: the database is in WAL mode, so readers (the web tool, ``sfl status``) never wait for
the writer, and every write is one short ``BEGIN IMMEDIATE`` transaction (:meth:`Store.write`),
so concurrent writers queue on the busy timeout instead of deadlocking. Batch runs take a row in
``jobs``; a second ``sfl label`` on the same project is refused while the first is alive, and the
pairs of a run that died (``kill -9``, power cut) are put back where they were by the next run.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sqlite3
from contextlib import contextmanager
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

from sqlite_utils import Database

from app import projects as _projects

from .errors import (
    ConflictError,
    DiskFullError,
    ExportNotFound,
    FitNotFound,
    FrameNotFound,
    InvalidArgument,
    InvalidProjectPath,
    JobNotFound,
    LabelSetNotFound,
    PairNotFound,
    ProjectBusy,
    ProjectExists,
    ProjectNotFound,
    SchemaTooNew,
    StoreBusy,
    StoreError,
    StorePermissionError,
    os_error,
)
from .schema import DECISIONS, JOB_KINDS, PAIR_STATUSES, SCHEMA_VERSION, ensure_schema, schema_version

DB_NAME = "project.db"
FITS_DIR = "fits"
PENDING_STATUSES: tuple[str, ...] = ("new", "failed")
"""Statuses ``sfl label`` picks up without ``--redo``: never labelled, or the last try failed."""
LABELLED_STATUSES: tuple[str, ...] = ("labelled", "accepted", "rejected")
"""Statuses of pairs that have a current fit."""
GT_FLOW_KINDS: tuple[str, ...] = ("gt", "ego-only")
"""Flow kinds scored as ground truth (EPE is computed for these)."""
SORT_KEYS: dict[str, str] = {
    "id": "p.id", "name": "p.name", "status": "p.status", "quality": "p.quality",
    "epe": "p.epe3d", "updated": "p.updated_at",
}
"""Sort keys of :meth:`Store.list_pairs` and the SQL column each sorts by."""
STALE_JOB_S = 900.0
"""A running job on another host that has not reported for this long is taken as dead."""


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


def finite_or_none(x: Any) -> float | None:
    """``float(x)``, or None for None, NaN and infinities (SQLite and JSON have no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def to_json(obj: Any) -> str:
    """Compact, key-sorted JSON; NaN and infinities become null."""

    def clean(v):
        if isinstance(v, float):
            return finite_or_none(v)
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _sqlite_error(exc: sqlite3.Error, doing: str, db_path: Path) -> StoreError | None:
    """A one-sentence store error for lock, disk-full and permission failures of SQLite."""
    name = getattr(exc, "sqlite_errorname", "") or ""
    text = str(exc).lower()
    if name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in text:
        return StoreBusy(f"{db_path} stayed locked by another writer while {doing}; try again in a moment")
    if name.startswith("SQLITE_FULL") or "disk is full" in text:
        return DiskFullError(f"disk full while {doing} ({db_path}): free some space and run the command again")
    if name.startswith(("SQLITE_READONLY", "SQLITE_PERM", "SQLITE_CANTOPEN")) or "readonly" in text:
        return StorePermissionError(f"cannot write {db_path} while {doing}: the project folder is not writable")
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _age_s(iso: str) -> float:
    t = datetime.fromisoformat(iso.replace("Z", "+00:00"))
    return (datetime.now(timezone.utc) - t).total_seconds()


class Store:
    """An open project: ``root`` (the folder) and ``db`` (a sqlite-utils Database on project.db).

    Open with :meth:`Store.create` or :meth:`Store.open`; close with :meth:`close` or a ``with``
    block. One Store is used by one thread at a time; open one per thread or request.
    """

    def __init__(self, root: Path, db: Database) -> None:
        self.root = Path(root)
        self.db = db

    # Opening and closing.

    @property
    def name(self) -> str:
        """The project name (the folder's name)."""
        return self.root.resolve().name

    @property
    def db_path(self) -> Path:
        """Path of ``project.db``."""
        return self.root / DB_NAME

    @classmethod
    def create(cls, path: str | Path, *, exist_ok: bool = False, busy_timeout: float = 30.0) -> "Store":
        """Create the project folder ``path`` (parents included) with an empty store, and open it.

        An existing project is opened when ``exist_ok`` (else :class:`ProjectExists`); an existing
        folder that has content but no project is refused, so nothing is mixed into other data.
        """
        root = Path(path)
        _projects.check_project_name(root.resolve().name)
        if root.exists() and not root.is_dir():
            raise InvalidProjectPath(f"{root} exists and is not a folder")
        if (root / DB_NAME).is_file():
            if not exist_ok:
                raise ProjectExists(f"{root} is already an sfl project")
            return cls.open(root, busy_timeout=busy_timeout)
        if root.is_dir() and any(root.iterdir()):
            raise ProjectExists(f"{root} is a folder with other content; choose an empty or new folder for the project")
        try:
            (root / FITS_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise (os_error(exc, f"creating the project folder {root}") or exc) from None
        store = cls._connect(root, create=True, busy_timeout=busy_timeout)
        try:
            with store.write() as db:
                for key, value in (("name", store.name), ("created_at", utc_now()),
                                   ("created_with", software_version())):
                    db.execute("INSERT OR IGNORE INTO project (key, value) VALUES (?, ?)", [key, value])
        except BaseException:
            store.close()
            raise
        return store

    @classmethod
    def open(cls, path: str | Path, *, busy_timeout: float = 30.0) -> "Store":
        """Open the existing project at ``path`` (:class:`ProjectNotFound` when there is none)."""
        root = Path(path)
        if not (root / DB_NAME).is_file():
            raise ProjectNotFound(root)
        return cls._connect(root, create=False, busy_timeout=busy_timeout)

    @classmethod
    def _connect(cls, root: Path, *, create: bool, busy_timeout: float) -> "Store":
        db_path = root / DB_NAME
        uri = db_path.resolve().as_uri() + ("?mode=rwc" if create else "?mode=rw")
        try:
            conn = sqlite3.connect(uri, uri=True, timeout=busy_timeout, check_same_thread=False)
            db = Database(conn, execute_plugins=False)
            db.execute("PRAGMA foreign_keys = ON")
            version = schema_version(db)
            if version > SCHEMA_VERSION:
                conn.close()
                raise SchemaTooNew(
                    f"{db_path} has schema version {version}, newer than this sfl's {SCHEMA_VERSION}; upgrade sfl"
                )
            if db.journal_mode != "wal":
                db.enable_wal()
            db.execute("PRAGMA synchronous = NORMAL")
            ensure_schema(db)
        except sqlite3.Error as exc:
            raise (_sqlite_error(exc, "opening the project", db_path)
                   or StoreError(f"{db_path} is not a readable sfl project database ({exc})")) from None
        return cls(root, db)

    def close(self) -> None:
        """Close the database connection."""
        self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # Transactions.

    @contextmanager
    def write(self) -> Iterator[Database]:
        """One write transaction; yields the Database. Commits at the end, rolls back on error.

        Lock, disk-full and permission failures become :class:`StoreBusy`,
        :class:`DiskFullError` and :class:`StorePermissionError`.
        """
        assert not self.db.conn.in_transaction, "Store.write() blocks do not nest"
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise (_sqlite_error(exc, "starting a write", self.db_path) or exc) from None
        try:
            yield self.db
            self.db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            self.db.rollback()
            raise (_sqlite_error(exc, "writing", self.db_path) or exc) from None
        except BaseException:
            self.db.rollback()
            raise

    @contextmanager
    def read(self) -> Iterator[Database]:
        """A read transaction: every query inside sees the same snapshot of the project."""
        if self.db.conn.in_transaction:
            yield self.db
            return
        self.db.execute("BEGIN")
        try:
            yield self.db
        finally:
            self.db.rollback()

    def _q(self, sql: str, params: Iterable | dict | None = None) -> list[dict]:
        """Rows of a read query as dicts (the plain cursor: listings of 50,000 rows stay fast)."""
        try:
            cur = self.db.conn.execute(sql, () if params is None else params if isinstance(params, dict) else list(params))
            keys = [d[0] for d in cur.description]
            return [dict(zip(keys, row)) for row in cur]
        except sqlite3.OperationalError as exc:
            raise (_sqlite_error(exc, "reading", self.db_path) or exc) from None

    def _one(self, sql: str, params: Iterable | dict | None = None) -> dict | None:
        rows = self._q(sql, params)
        return rows[0] if rows else None

    def project_file(self, relative: str | Path) -> Path:
        """Absolute path of a file recorded relative to the project (refuses paths leaving it)."""
        return _projects.inside_project(self.root, relative)

    # Project facts and summary.

    def info(self) -> dict:
        """``{"name", "path", "created_at", "created_with", "schema_version"}``."""
        facts = {r["key"]: r["value"] for r in self._q("SELECT key, value FROM project")}
        return {
            "name": self.name, "path": str(self.root.resolve()), "created_at": facts.get("created_at"),
            "created_with": facts.get("created_with"), "schema_version": schema_version(self.db),
        }

    def status_counts(self) -> dict[str, int]:
        """Pairs per status, every status present (0 when none): ``{"new": 3, "labelling": 0, ...}``."""
        counts = dict.fromkeys(PAIR_STATUSES, 0)
        for row in self._q("SELECT status, count(*) AS n FROM pairs GROUP BY status"):
            counts[row["status"]] = row["n"]
        return counts

    def summary(self, *, failures: int = 20) -> dict:
        """What ``sfl status --json`` prints (see the README's JSON contract).

        Keys: ``project``, ``path``, ``db_schema_version``, ``pairs`` (total), ``frames``, ``counts``
        (by status), ``with_gt``, ``mean_quality`` and ``mean_epe3d`` (over pairs with a current fit;
        None when none), ``fits``, ``label_sets``, ``reviews``, ``exports``, ``failed`` (count),
        ``failures`` (up to ``failures`` rows ``{"pair_id", "name", "error"}``), ``next_review``
        (pair id or None) and ``jobs_running`` (rows as :meth:`get_job`).
        """
        with self.read():
            counts = self.status_counts()
            agg = self._one(
                "SELECT count(*) AS pairs, sum(flow_kind IN ('gt', 'ego-only')) AS with_gt, avg(quality) AS q, "
                "avg(epe3d) AS e FROM pairs"
            )
            n = {t: self._one(f"SELECT count(*) AS n FROM {t}")["n"]
                 for t in ("frames", "fits", "label_sets", "reviews", "exports")}
            fails = self._q(
                "SELECT id AS pair_id, name, error FROM pairs WHERE status = 'failed' ORDER BY id LIMIT ?", [failures]
            )
            nxt = self.next_pair_to_review()
            running = [self._job_row(r) for r in self._q("SELECT * FROM jobs WHERE state = 'running' ORDER BY id")]
            info = self.info()
        return {
            "project": info["name"], "path": info["path"], "db_schema_version": info["schema_version"],
            "pairs": agg["pairs"], "frames": n["frames"], "counts": counts, "with_gt": agg["with_gt"] or 0,
            "mean_quality": agg["q"], "mean_epe3d": agg["e"], "fits": n["fits"], "label_sets": n["label_sets"],
            "reviews": n["reviews"], "exports": n["exports"], "failed": counts["failed"], "failures": fails,
            "next_review": nxt["id"] if nxt else None, "jobs_running": running,
        }

    # Pairs.

    _PAIR_COLUMNS = (
        "p.id, p.name, p.status, p.preset, p.flow_kind, p.flow_kind IN ('gt', 'ego-only') AS has_gt, "
        "p.frame1_id, p.frame2_id, f1.name AS frame1, f2.name AS frame2, p.fit_id, p.quality, "
        "p.outlier_share, p.epe3d, p.error, p.updated_at"
    )
    _PAIR_DETAIL_COLUMNS = _PAIR_COLUMNS + ", p.source_id, p.pair_path, p.pair_format, p.created_at"
    _PAIR_FROM = "pairs p JOIN frames f1 ON f1.id = p.frame1_id JOIN frames f2 ON f2.id = p.frame2_id"

    @staticmethod
    def _pair_row(row: dict) -> dict:
        row["has_gt"] = bool(row["has_gt"])
        return row

    def _pair_filter(
        self, status, has_gt, quality_min, quality_max, ids, epe_min=None, epe_max=None, name=None
    ) -> tuple[str, list]:
        where, params = [], []
        if status is not None:
            wanted = [status] if isinstance(status, str) else list(status)
            bad = [s for s in wanted if s not in PAIR_STATUSES]
            if bad:
                raise InvalidArgument(f"unknown pair status {bad[0]!r}; choose from {', '.join(PAIR_STATUSES)}")
            if wanted:
                where.append(f"p.status IN ({', '.join('?' * len(wanted))})")
                params += wanted
        if has_gt is not None:
            where.append("p.flow_kind IN ('gt', 'ego-only')" if has_gt else "p.flow_kind NOT IN ('gt', 'ego-only')")
        for col, value, op, label in (("quality", quality_min, ">=", "quality_min"),
                                      ("quality", quality_max, "<=", "quality_max"),
                                      ("epe3d", epe_min, ">=", "epe_min"), ("epe3d", epe_max, "<=", "epe_max")):
            if value is not None:
                if finite_or_none(value) is None:
                    raise InvalidArgument(f"{label} must be a finite number of metres, got {value!r}")
                where.append(f"p.{col} {op} ?")
                params.append(float(value))
        if name:
            where.append("p.name LIKE ? ESCAPE '\\'")
            params.append("%" + name.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%")
        if ids is not None:
            ids = [int(i) for i in ids]
            where.append(f"p.id IN ({', '.join('?' * len(ids))})" if ids else "0")
            params += ids
        return (" WHERE " + " AND ".join(where)) if where else "", params

    def list_pairs(
        self,
        *,
        status: str | Iterable[str] | None = None,
        sort: str = "id",
        descending: bool = False,
        limit: int | None = None,
        offset: int = 0,
        has_gt: bool | None = None,
        quality_min: float | None = None,
        quality_max: float | None = None,
        ids: Iterable[int] | None = None,
        epe_min: float | None = None,
        epe_max: float | None = None,
        name: str | None = None,
    ) -> list[dict]:
        """One page of pairs, filtered and sorted; each row a dict (the ``sfl pairs --json`` rows).

        status: one status or several; epe_min/epe_max keep pairs with an EPE in range; name: a
        case-insensitive substring of the pair name; sort: a key of :data:`SORT_KEYS` (``quality`` is a mean
        distance in metres, lower is better, so ``descending=True`` lists the worst first); rows
        without a value for the sort key come last either way, ties are broken by id. limit None =
        every row from ``offset``.

        Row keys: ``id, name, status, preset, flow_kind, has_gt, frame1_id, frame2_id, frame1, frame2``
        (frame names), ``fit_id, quality, outlier_share, epe3d, error, updated_at``.
        """
        if sort not in SORT_KEYS:
            raise InvalidArgument(f"unknown sort key {sort!r}; choose from {', '.join(SORT_KEYS)}")
        if limit is not None and (int(limit) < 0):
            raise InvalidArgument(f"limit must be >= 0, got {limit}")
        if int(offset) < 0:
            raise InvalidArgument(f"offset must be >= 0, got {offset}")
        where, params = self._pair_filter(status, has_gt, quality_min, quality_max, ids, epe_min, epe_max, name)
        col = SORT_KEYS[sort]
        direction = "DESC" if descending else "ASC"
        order = f"p.id {direction}" if sort == "id" else f"{col} {direction} NULLS LAST, p.id ASC"
        sql = f"SELECT {self._PAIR_COLUMNS} FROM {self._PAIR_FROM}{where} ORDER BY {order} LIMIT ? OFFSET ?"
        rows = self._q(sql, params + [-1 if limit is None else int(limit), int(offset)])
        return [self._pair_row(r) for r in rows]

    def count_pairs(
        self,
        *,
        status: str | Iterable[str] | None = None,
        has_gt: bool | None = None,
        quality_min: float | None = None,
        quality_max: float | None = None,
        epe_min: float | None = None,
        epe_max: float | None = None,
        name: str | None = None,
    ) -> int:
        """Number of pairs matching the same filters as :meth:`list_pairs` (for paging)."""
        where, params = self._pair_filter(status, has_gt, quality_min, quality_max, None, epe_min, epe_max, name)
        return self._one(f"SELECT count(*) AS n FROM pairs p{where}", params)["n"]

    def get_pair(self, pair_id: int) -> dict:
        """One pair as in :meth:`list_pairs`, plus ``source_id, pair_path, pair_format, created_at``,
        ``frames`` (two frame rows), ``fit`` (current fit row or None) and ``review`` (latest review
        or None). :class:`PairNotFound` when absent."""
        with self.read():
            row = self._one(f"SELECT {self._PAIR_DETAIL_COLUMNS} FROM {self._PAIR_FROM} WHERE p.id = ?", [int(pair_id)])
            if row is None:
                raise PairNotFound(pair_id)
            row = self._pair_row(row)
            row["frames"] = [self.get_frame(row["frame1_id"]), self.get_frame(row["frame2_id"])]
            row["fit"] = self.get_fit(row["fit_id"]) if row["fit_id"] is not None else None
            reviews = self.list_reviews(pair_id, limit=1)
            row["review"] = reviews[0] if reviews else None
        return row

    def next_pair_to_review(self, *, after: int | None = None) -> dict | None:
        """The labelled pair a reviewer should look at next: worst quality first (largest mean
        distance; pairs whose quality could not be computed come first of all), then by id.

        after: skip this pair id (the one on screen). Returns a :meth:`list_pairs` row or None.
        """
        where = "p.status = 'labelled'" + (" AND p.id != ?" if after is not None else "")
        params = [int(after)] if after is not None else []
        row = self._one(
            f"SELECT {self._PAIR_COLUMNS} FROM {self._PAIR_FROM} WHERE {where} "
            "ORDER BY p.quality DESC NULLS FIRST, p.id LIMIT 1", params,
        )
        return self._pair_row(row) if row else None

    def pair_ids(self) -> list[int]:
        """Every pair id, ascending."""
        return [r["id"] for r in self._q("SELECT id FROM pairs ORDER BY id")]

    def pairs_to_label(self, *, pair_ids: Iterable[int] | None = None, redo: bool = False) -> tuple[list[int], list[int]]:
        """``(todo, skipped)``: pair ids a label run should do, and requested ones it leaves alone.

        Without ``redo`` only pending pairs (status ``new`` or ``failed``) are done; with it, every
        requested pair that is not being labelled. pair_ids None = the whole project. Unknown ids
        raise :class:`PairNotFound`.
        """
        if pair_ids is None:
            cond = "status != 'labelling'" if redo else "status IN ('new', 'failed')"
            return [r["id"] for r in self._q(f"SELECT id FROM pairs WHERE {cond} ORDER BY id")], []
        wanted = sorted({int(i) for i in pair_ids})
        if len(wanted) > 500:  # beyond what an IN (...) list should carry: read every status once
            rows = {r["id"]: r["status"] for r in self._q("SELECT id, status FROM pairs")}
        else:
            rows = {r["id"]: r["status"] for r in self._q(
                f"SELECT id, status FROM pairs WHERE id IN ({', '.join('?' * len(wanted))})", wanted)} if wanted else {}
        missing = [i for i in wanted if i not in rows]
        if missing:
            raise PairNotFound(missing[0] if len(missing) == 1 else ", ".join(map(str, missing)), self.name)
        ok = ("new", "failed", "labelled", "accepted", "rejected") if redo else PENDING_STATUSES
        todo = [i for i in wanted if rows[i] in ok]
        return todo, [i for i in wanted if i not in todo]

    def pair_inputs(self, pair_id: int) -> dict:
        """What a labelling task needs to read pair ``pair_id``.

        ``{"pair_id", "name", "preset", "kind": "pair-file" | "frames", "pair_path", "pair_format",
        "flow_kind", "frames": [{"path", "key", "format", "checksum"}, ...two]}``.
        """
        row = self._one("SELECT id, name, preset, pair_path, pair_format, flow_kind, frame1_id, frame2_id FROM pairs "
                        "WHERE id = ?", [int(pair_id)])
        if row is None:
            raise PairNotFound(pair_id)
        frames = [self._one("SELECT path, key, format, checksum FROM frames WHERE id = ?", [row[k]])
                  for k in ("frame1_id", "frame2_id")]
        return {
            "pair_id": row["id"], "name": row["name"], "preset": row["preset"], "kind": "pair-file" if row["pair_path"] else "frames",
            "pair_path": row["pair_path"], "pair_format": row["pair_format"], "flow_kind": row["flow_kind"],
            "frames": frames,
        }

    # Frames.

    def get_frame(self, frame_id: int) -> dict:
        """Frame row: ``id, source_id, path, key, name, format, frame_index, timestamp, n_points,
        checksum, pose`` (pose: 16 numbers row-major or None)."""
        row = self._one("SELECT * FROM frames WHERE id = ?", [int(frame_id)])
        if row is None:
            raise FrameNotFound(frame_id)
        row["pose"] = _loads(row["pose"])
        return row

    def find_frame(self, path: str, key: str = "") -> dict | None:
        """The frame registered for ``(path, key)``, or None (rows as :meth:`get_frame`)."""
        row = self._one("SELECT * FROM frames WHERE path = ? AND key = ?", [str(path), key])
        if row is not None:
            row["pose"] = _loads(row["pose"])
        return row

    def find_pair(self, frame1_id: int, frame2_id: int) -> dict | None:
        """``{"id", "status", "flow_kind", "pair_format", "error"}`` of the pair of these frames, or None."""
        return self._one("SELECT id, status, flow_kind, pair_format, error FROM pairs WHERE frame1_id = ? AND frame2_id = ?",
                         [int(frame1_id), int(frame2_id)])

    # Import (called by app.importer inside one ``with store.write():`` block).

    def _need_tx(self) -> None:
        assert self.db.conn.in_transaction, "call this inside `with store.write():`"

    def register_source(self, path: str, format: str, step: int, notes: list[str]) -> int:
        """Insert or refresh a source row; return its id."""
        self._need_tx()
        cur = self.db.execute(
            "INSERT INTO sources (path, format, step, imported_at, notes) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT (path, format, step) DO UPDATE SET imported_at = excluded.imported_at, notes = excluded.notes "
            "RETURNING id", [path, format, int(step), utc_now(), to_json(notes)],
        )
        return int(cur.fetchone()[0])

    def register_frame(
        self, *, source_id: int, path: str, key: str, name: str, format: str, checksum: str,
        frame_index: int | None = None, timestamp: float | None = None, n_points: int | None = None,
        pose: list[float] | None = None,
    ) -> tuple[int, str]:
        """Insert a frame, or find the existing one for ``(path, key)``; return ``(id, outcome)``.

        outcome: ``"added"``, ``"kept"`` (same checksum) or ``"changed"`` (the file differs from the
        one registered; its row is updated and the pairs using it go back to ``new``).
        """
        self._need_tx()
        old = self._one("SELECT id, checksum FROM frames WHERE path = ? AND key = ?", [path, key])
        pose_json = None if pose is None else to_json(pose)
        if old is None:
            cur = self.db.execute(
                "INSERT INTO frames (source_id, path, key, name, format, frame_index, timestamp, n_points, checksum, pose) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [source_id, path, key, name, format, frame_index, finite_or_none(timestamp), n_points, checksum, pose_json],
            )
            return int(cur.lastrowid), "added"
        if old["checksum"] == checksum:
            return int(old["id"]), "kept"
        self.db.execute(
            "UPDATE frames SET format = ?, frame_index = ?, timestamp = ?, n_points = ?, checksum = ?, pose = ? WHERE id = ?",
            [format, frame_index, finite_or_none(timestamp), n_points, checksum, pose_json, old["id"]],
        )
        self.db.execute(
            "UPDATE pairs SET status = 'new', fit_id = NULL, quality = NULL, outlier_share = NULL, epe3d = NULL, "
            "error = NULL, updated_at = ? WHERE (frame1_id = ? OR frame2_id = ?) AND status != 'labelling'",
            [utc_now(), old["id"], old["id"]],
        )
        return int(old["id"]), "changed"

    def register_pair(
        self, *, source_id: int, frame1_id: int, frame2_id: int, name: str, preset: str,
        flow_kind: str = "none", pair_path: str | None = None, pair_format: str | None = None,
        error: str | None = None,
    ) -> tuple[int, str]:
        """Insert a pair (status ``new``, or ``failed`` with ``error``) unless it exists; ``(id, outcome)``
        with outcome ``"added"`` or ``"kept"``. A kept pair that failed at import is re-checked:
        ``error`` None puts it back to ``new``."""
        self._need_tx()
        old = self._one("SELECT id, status, error FROM pairs WHERE frame1_id = ? AND frame2_id = ?", [frame1_id, frame2_id])
        now = utc_now()
        if old is None:
            cur = self.db.execute(
                "INSERT INTO pairs (source_id, frame1_id, frame2_id, name, pair_path, pair_format, flow_kind, status, "
                "preset, error, created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [source_id, frame1_id, frame2_id, name, pair_path, pair_format, flow_kind,
                 "failed" if error else "new", preset, error, now, now],
            )
            return int(cur.lastrowid), "added"
        if old["status"] == "failed" and old["error"] and error is None:
            self.db.execute("UPDATE pairs SET status = 'new', error = NULL, pair_format = ?, flow_kind = ?, "
                            "updated_at = ? WHERE id = ?", [pair_format, flow_kind, now, old["id"]])
        elif error is not None and old["status"] == "new":
            self.db.execute("UPDATE pairs SET status = 'failed', error = ?, updated_at = ? WHERE id = ?",
                            [error, now, old["id"]])
        return int(old["id"]), "kept"

    # Fits.

    def _fit_row(self, row: dict) -> dict:
        row["config"] = _loads(row["config"])
        row["metrics"] = _loads(row["metrics"])
        return row

    def get_fit(self, fit_id: int) -> dict:
        """Fit row: ``id, pair_id, job_id, state, prev_status, preset, config`` (dict), ``path,
        ground_path`` (relative to the project), ``checksum, final_loss, quality, outlier_share,
        n_boxes, n_kept, n_dynamic, epe3d, metrics`` (dict or None), ``seconds, software_version,
        worker, error, error_detail, started_at, finished_at``."""
        row = self._one("SELECT * FROM fits WHERE id = ?", [int(fit_id)])
        if row is None:
            raise FitNotFound(fit_id)
        return self._fit_row(row)

    def list_fits(self, pair_id: int) -> list[dict]:
        """Every fit of a pair, newest first (rows as :meth:`get_fit`)."""
        if self._one("SELECT id FROM pairs WHERE id = ?", [int(pair_id)]) is None:
            raise PairNotFound(pair_id)
        return [self._fit_row(r) for r in self._q("SELECT * FROM fits WHERE pair_id = ? ORDER BY id DESC", [int(pair_id)])]

    def begin_fit(self, pair_id: int, *, job_id: int | None, preset: str) -> dict:
        """Record that pair ``pair_id`` is being fitted: a ``running`` fit row, pair status
        ``labelling``. Returns the fit row (its ``path`` / ``ground_path`` say where the files go)."""
        now = utc_now()
        with self.write() as db:
            pair = self._one("SELECT status FROM pairs WHERE id = ?", [int(pair_id)])
            if pair is None:
                raise PairNotFound(pair_id)
            if pair["status"] == "labelling":
                raise ConflictError(f"pair {pair_id} is already being labelled")
            cur = db.execute(
                "INSERT INTO fits (pair_id, job_id, state, prev_status, preset, started_at, software_version) "
                "VALUES (?, ?, 'running', ?, ?, ?, ?)",
                [int(pair_id), job_id, pair["status"], preset, now, software_version()],
            )
            fit_id = int(cur.lastrowid)
            stem = f"{FITS_DIR}/{int(pair_id):06d}/fit_{fit_id:06d}"
            db.execute("UPDATE fits SET path = ?, ground_path = ? WHERE id = ?",
                       [stem + ".npz", stem + ".ground.npz", fit_id])
            db.execute("UPDATE pairs SET status = 'labelling', updated_at = ? WHERE id = ?", [now, int(pair_id)])
        return self.get_fit(fit_id)

    def finish_fit(self, fit_id: int, result: dict) -> bool:
        """Record a task's result (``app.batch.PairResult.to_dict()``): the fit row, the pair's status,
        current fit and copied figures, and the job's progress counts.

        result keys used: ``ok``, ``error``, ``error_detail``, ``config``, ``checksum``,
        ``final_loss``, ``quality``, ``outlier_share``, ``n_boxes``, ``n_kept``, ``n_dynamic``,
        ``epe3d``, ``metrics``, ``seconds``, ``worker``, ``software_version``.

        Returns False, recording nothing, when the fit is no longer running (a late result of a
        task whose run was already recovered as interrupted).
        """
        now = utc_now()
        with self.write() as db:
            fit = self._one("SELECT pair_id, job_id, state FROM fits WHERE id = ?", [int(fit_id)])
            if fit is None:
                raise FitNotFound(fit_id)
            if fit["state"] != "running":
                return False
            r = result
            if r["ok"]:
                db.execute(
                    "UPDATE fits SET state = 'ok', config = ?, checksum = ?, final_loss = ?, quality = ?, "
                    "outlier_share = ?, n_boxes = ?, n_kept = ?, n_dynamic = ?, epe3d = ?, metrics = ?, seconds = ?, "
                    "worker = ?, software_version = ?, error = NULL, finished_at = ? WHERE id = ?",
                    [to_json(r.get("config")), r.get("checksum"), finite_or_none(r.get("final_loss")),
                     finite_or_none(r.get("quality")), finite_or_none(r.get("outlier_share")), r.get("n_boxes"),
                     r.get("n_kept"), r.get("n_dynamic"), finite_or_none(r.get("epe3d")),
                     None if r.get("metrics") is None else to_json(r["metrics"]), finite_or_none(r.get("seconds")),
                     r.get("worker"), r.get("software_version") or software_version(), now, int(fit_id)],
                )
                db.execute(
                    "UPDATE pairs SET status = 'labelled', fit_id = ?, preset = (SELECT preset FROM fits WHERE id = ?), "
                    "quality = ?, outlier_share = ?, epe3d = ?, error = NULL, updated_at = ? WHERE id = ?",
                    [int(fit_id), int(fit_id), finite_or_none(r.get("quality")), finite_or_none(r.get("outlier_share")),
                     finite_or_none(r.get("epe3d")), now, fit["pair_id"]],
                )
            else:
                db.execute(
                    "UPDATE fits SET state = 'failed', config = ?, error = ?, error_detail = ?, seconds = ?, worker = ?, "
                    "finished_at = ? WHERE id = ?",
                    [None if r.get("config") is None else to_json(r["config"]), r.get("error") or "unknown error",
                     r.get("error_detail"), finite_or_none(r.get("seconds")), r.get("worker"), now, int(fit_id)],
                )
                db.execute("UPDATE pairs SET status = 'failed', error = ?, updated_at = ? WHERE id = ?",
                           [r.get("error") or "unknown error", now, fit["pair_id"]])
            if fit["job_id"] is not None:
                col = "done" if r["ok"] else "failed"
                db.execute(f"UPDATE jobs SET {col} = {col} + 1, updated_at = ? WHERE id = ?", [now, fit["job_id"]])
        return True

    def requeue_fit(self, fit_id: int, reason: str) -> None:
        """Mark a running fit ``interrupted`` and put its pair back to the status it had before."""
        with self.write():
            self._requeue(fit_id, reason)

    def _requeue(self, fit_id: int, reason: str) -> None:
        fit = self._one("SELECT pair_id, prev_status, state FROM fits WHERE id = ?", [int(fit_id)])
        if fit is None or fit["state"] != "running":
            return
        now = utc_now()
        self.db.execute("UPDATE fits SET state = 'interrupted', error = ?, finished_at = ? WHERE id = ?",
                        [reason, now, int(fit_id)])
        self.db.execute("UPDATE pairs SET status = ?, updated_at = ? WHERE id = ? AND status = 'labelling'",
                        [fit["prev_status"], now, fit["pair_id"]])

    # Jobs.

    @staticmethod
    def _job_row(row: dict) -> dict:
        row["params"] = _loads(row["params"])
        row["cancel_requested"] = bool(row["cancel_requested"])
        return row

    def get_job(self, job_id: int) -> dict:
        """Job row: ``id, kind, state, params`` (dict), ``total, done, failed, cancel_requested, pid,
        host, message, started_at, updated_at, finished_at``."""
        row = self._one("SELECT * FROM jobs WHERE id = ?", [int(job_id)])
        if row is None:
            raise JobNotFound(job_id)
        return self._job_row(row)

    def list_jobs(self, *, limit: int = 50) -> list[dict]:
        """The latest jobs, newest first."""
        return [self._job_row(r) for r in self._q("SELECT * FROM jobs ORDER BY id DESC LIMIT ?", [int(limit)])]

    def _job_alive(self, job: dict) -> bool:
        if job["host"] == socket.gethostname() and job["pid"] is not None:
            return _pid_alive(int(job["pid"]))
        return _age_s(job["updated_at"]) < STALE_JOB_S

    def start_job(self, kind: str, params: dict, *, exclusive: bool = True) -> dict:
        """Register a running job of ``kind`` for this process and return its row.

        Jobs of the same kind left ``running`` by a process that is gone are recovered first
        (marked ``interrupted``, their running fits too, their pairs back to their earlier status).
        With ``exclusive``, a live job of the same kind raises :class:`ProjectBusy`.
        """
        if kind not in JOB_KINDS:
            raise InvalidArgument(f"unknown job kind {kind!r}; choose from {', '.join(JOB_KINDS)}")
        now = utc_now()
        with self.write() as db:
            for job in self._q("SELECT * FROM jobs WHERE kind = ? AND state = 'running'", [kind]):
                if self._job_alive(job):
                    if exclusive:
                        raise ProjectBusy(
                            f"project {self.name} is already running a {kind} job (job {job['id']}, process "
                            f"{job['pid']} on {job['host']}, started {job['started_at']}); wait for it to finish"
                        )
                    continue
                self._recover_job(job["id"], "the process running this job stopped before it finished")
            cur = db.execute(
                "INSERT INTO jobs (kind, state, params, pid, host, started_at, updated_at) VALUES (?, 'running', ?, ?, ?, ?, ?)",
                [kind, to_json(params), os.getpid(), socket.gethostname(), now, now],
            )
            job_id = int(cur.lastrowid)
        return self.get_job(job_id)

    def _recover_job(self, job_id: int, reason: str) -> int:
        fits = self._q("SELECT id FROM fits WHERE job_id = ? AND state = 'running'", [int(job_id)])
        for f in fits:
            self._requeue(f["id"], f"interrupted: {reason}")
        self.db.execute(
            "UPDATE jobs SET state = 'interrupted', message = ?, finished_at = ?, updated_at = ? WHERE id = ?",
            [f"{reason}; {len(fits)} pair(s) in flight were put back", utc_now(), utc_now(), int(job_id)],
        )
        return len(fits)

    def update_job(self, job_id: int, *, total: int | None = None, message: str | None = None) -> None:
        """Heartbeat: refresh ``updated_at`` and optionally ``total`` / ``message``."""
        with self.write() as db:
            db.execute(
                "UPDATE jobs SET total = coalesce(?, total), message = coalesce(?, message), updated_at = ? WHERE id = ?",
                [total, message, utc_now(), int(job_id)],
            )

    def finish_job(self, job_id: int, state: str, message: str | None = None) -> None:
        """Close a job: ``state`` one of done / failed / cancelled; its still-running fits are requeued."""
        if state not in ("done", "failed", "cancelled"):
            raise InvalidArgument(f"a job finishes as done, failed or cancelled, not {state!r}")
        with self.write() as db:
            for f in self._q("SELECT id FROM fits WHERE job_id = ? AND state = 'running'", [int(job_id)]):
                self._requeue(f["id"], f"interrupted: the job was {state}")
            db.execute("UPDATE jobs SET state = ?, message = coalesce(?, message), finished_at = ?, updated_at = ? "
                       "WHERE id = ?", [state, message, utc_now(), utc_now(), int(job_id)])

    def request_cancel(self, job_id: int) -> None:
        """Ask a running job to stop after the pairs in flight (the job polls it)."""
        self.get_job(job_id)
        with self.write() as db:
            db.execute("UPDATE jobs SET cancel_requested = 1, updated_at = ? WHERE id = ?", [utc_now(), int(job_id)])

    def cancel_requested(self, job_id: int) -> bool:
        """Whether :meth:`request_cancel` was called for this job."""
        row = self._one("SELECT cancel_requested FROM jobs WHERE id = ?", [int(job_id)])
        return bool(row and row["cancel_requested"])

    # Reviews.

    def add_reviews(self, pair_ids: Iterable[int], decision: str, *, reviewer: str, note: str = "") -> list[dict]:
        """Record one decision for several pairs at once (all or none) and set their status.

        decision: ``accept`` or ``reject``. Accepting needs a current fit; a pair being labelled
        cannot be reviewed. Returns the new review rows (as :meth:`list_reviews`).
        """
        if decision not in DECISIONS:
            raise InvalidArgument(f"decision must be accept or reject, not {decision!r}")
        reviewer = (reviewer or "").strip()
        if not reviewer:
            raise InvalidArgument("a review needs a reviewer name")
        ids = list(dict.fromkeys(int(i) for i in pair_ids))
        if not ids:
            raise InvalidArgument("give at least one pair id to review")
        now = utc_now()
        out = []
        with self.write() as db:
            rows = {r["id"]: r for r in self._q(
                f"SELECT id, status, fit_id FROM pairs WHERE id IN ({', '.join('?' * len(ids))})", ids)}
            missing = [i for i in ids if i not in rows]
            if missing:
                raise PairNotFound(", ".join(map(str, missing)), self.name)
            for i in ids:
                if rows[i]["status"] == "labelling":
                    raise ConflictError(f"pair {i} is being labelled right now; review it when the run has finished")
                if decision == "accept" and rows[i]["fit_id"] is None:
                    raise ConflictError(f"pair {i} has no fit to accept (status {rows[i]['status']}); label it first")
            for i in ids:
                cur = db.execute(
                    "INSERT INTO reviews (pair_id, fit_id, decision, reviewer, note, created_at) VALUES (?, ?, ?, ?, ?, ?)",
                    [i, rows[i]["fit_id"], decision, reviewer, note or "", now],
                )
                db.execute("UPDATE pairs SET status = ?, updated_at = ? WHERE id = ?",
                           ["accepted" if decision == "accept" else "rejected", now, i])
                out.append(cur.lastrowid)
        return [self._one("SELECT * FROM reviews WHERE id = ?", [r]) for r in out]

    def list_reviews(self, pair_id: int | None = None, *, limit: int | None = None) -> list[dict]:
        """Reviews newest first (of one pair, or all): ``id, pair_id, fit_id, decision, reviewer,
        note, created_at``."""
        where, params = ("WHERE pair_id = ?", [int(pair_id)]) if pair_id is not None else ("", [])
        return self._q(f"SELECT * FROM reviews {where} ORDER BY id DESC LIMIT ?", params + [-1 if limit is None else int(limit)])

    # Label sets.

    def label_set(self, *, fit_id: int, augment: str, config: dict, seed: int, variants: int) -> dict:
        """The label set of ``fit_id`` with this augmentation config, seed and variant count
        (created when new): ``id, fit_id, augment, config`` (dict), ``config_hash, seed, variants,
        created_at``."""
        import hashlib

        text = to_json(config)
        digest = hashlib.sha256(text.encode()).hexdigest()
        if int(variants) < 1:
            raise InvalidArgument(f"variants must be >= 1, got {variants}")
        self.get_fit(fit_id)
        with self.write() as db:
            db.execute(
                "INSERT INTO label_sets (fit_id, augment, config, config_hash, seed, variants, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (fit_id, config_hash, seed, variants) DO NOTHING",
                [int(fit_id), augment, text, digest, int(seed), int(variants), utc_now()],
            )
        row = self._one("SELECT * FROM label_sets WHERE fit_id = ? AND config_hash = ? AND seed = ? AND variants = ?",
                        [int(fit_id), digest, int(seed), int(variants)])
        row["config"] = json.loads(row["config"])
        return row

    def get_label_set(self, label_set_id: int) -> dict:
        """A label set row (as :meth:`label_set`)."""
        row = self._one("SELECT * FROM label_sets WHERE id = ?", [int(label_set_id)])
        if row is None:
            raise LabelSetNotFound(label_set_id)
        row["config"] = json.loads(row["config"])
        return row

    # Exports.

    def add_export(self, *, path: str, format: str, params: dict, n_pairs: int, n_samples: int,
                   manifest_sha256: str) -> dict:
        """Record a finished export; returns its row (as :meth:`get_export`)."""
        with self.write() as db:
            cur = db.execute(
                "INSERT INTO exports (path, format, params, n_pairs, n_samples, manifest_sha256, software_version, "
                "created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [path, format, to_json(params), int(n_pairs), int(n_samples), manifest_sha256, software_version(),
                 utc_now()],
            )
        return self.get_export(int(cur.lastrowid))

    def get_export(self, export_id: int) -> dict:
        """Export row: ``id, path, format, params`` (dict), ``n_pairs, n_samples, manifest_sha256,
        software_version, created_at``."""
        row = self._one("SELECT * FROM exports WHERE id = ?", [int(export_id)])
        if row is None:
            raise ExportNotFound(export_id)
        row["params"] = json.loads(row["params"])
        return row

    def list_exports(self) -> list[dict]:
        """Every export, newest first."""
        rows = self._q("SELECT * FROM exports ORDER BY id DESC")
        for r in rows:
            r["params"] = json.loads(r["params"])
        return rows

    # Health.

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check`` joined into one string (``"ok"`` for a sound database)."""
        return "; ".join(str(r[0]) for r in self.db.execute("PRAGMA integrity_check").fetchall())
