"""The project store: one project folder, its ``project.db``, and one object per table on it.

:class:`Store` is what the CLI and the web tool both call. It owns the connection and the
transactions; the queries live with their table (``store.frames``, ``store.pairs``,
``store.fits``, ``store.label_sets``, ``store.reviews``, ``store.jobs``, ``store.exports``,
one module each). Reads return plain JSON-ready dicts (keys documented on each method), so the
``--json`` outputs and the HTTP API are the same rows.

Concurrency: the database is in WAL mode, so readers (the web tool, ``sfl status``) never wait for
the writer, and every write is one short ``BEGIN IMMEDIATE`` transaction (:meth:`Store.write`),
so concurrent writers queue on the busy timeout instead of deadlocking. Batch runs take a row in
``jobs``; a second ``sfl label`` on the same project is refused while the first is alive, and the
pairs of a run that died (``kill -9``, power cut) are put back where they were by the next run.

Durability: ``PRAGMA synchronous = FULL`` in WAL mode, so every commit is fsynced to the WAL before
it returns: a review, edit or fit the tool has acknowledged survives a power cut, not only a
crash of the process (``NORMAL`` would keep it through a crash but may lose the last commits when
the machine loses power). Writes are small and few (one transaction per review or pair), so the
fsync per commit costs little. The WAL is checkpointed into ``project.db`` automatically once it
holds :data:`WAL_AUTOCHECKPOINT` pages (4 KiB each), and truncated when a store is closed after a
checkpoint, so it stays a few megabytes. Times recorded by a write are taken inside its
transaction, so their order is the commit order (``latest wins`` is one order).
"""

from __future__ import annotations

import sqlite3
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from sqlite_utils import Database

from app import projects as _projects
from app.errors import (
    DiskFullError,
    InvalidProjectPath,
    ProjectExists,
    ProjectNotFound,
    SchemaTooNew,
    StoreError,
    os_error,
)

from .base import disk_nearly_full, software_version, sqlite_error, utc_now
from .exports import ExportTable
from .fits import FITS_DIR, FitTable
from .frames import FrameTable
from .jobs import JobTable
from .label_sets import LabelSetTable
from .pairs import PairTable
from .reviews import ReviewTable
from .schema import SCHEMA_VERSION, ensure_schema, schema_version


WAL_AUTOCHECKPOINT = 1000
"""Pages (4 KiB) the WAL may hold before SQLite checkpoints it into the database."""

DB_NAME = "project.db"


class Store:
    """An open project: ``root`` (the folder), ``db`` (a sqlite-utils Database on project.db) and
    its tables (``frames``, ``pairs``, ``fits``, ``label_sets``, ``reviews``, ``jobs``, ``exports``).

    Open with :meth:`Store.create` or :meth:`Store.open`; close with :meth:`close` or a ``with``
    block. One Store is used by one thread at a time; open one per thread or request.
    """

    def __init__(self, root: Path, db: Database, *, read_only: bool = False) -> None:
        self.root = Path(root)
        self.db = db
        self.read_only = read_only
        """Opened read-only because its disk is full (:meth:`write` refuses, saying so)."""
        self.frames = FrameTable(self)
        self.pairs = PairTable(self)
        self.fits = FitTable(self)
        self.label_sets = LabelSetTable(self)
        self.reviews = ReviewTable(self)
        self.jobs = JobTable(self)
        self.exports = ExportTable(self)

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
            db.execute("PRAGMA synchronous = FULL")
            db.execute(f"PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT}")
            ensure_schema(db)
        except sqlite3.Error as exc:
            if not create and disk_nearly_full(root):
                return cls._open_on_full_disk(root, exc)
            raise (sqlite_error(exc, "opening the project", db_path)
                   or StoreError(f"{db_path} is not a readable sfl project database ({exc})")) from None
        return cls(root, db)

    @classmethod
    def _open_on_full_disk(cls, root: Path, exc: sqlite3.Error) -> "Store":
        """Open for reading only on a full disk (SQLite cannot create the WAL's shared-memory
        file there): ``immutable`` reads the database file as it is, which is the whole database
        when no WAL is left over. Otherwise :class:`DiskFullError`."""
        db_path = root / DB_NAME
        full = DiskFullError(f"the disk holding {root} is full, so {db_path} cannot be opened ({exc}); the "
                             "database is not damaged: free some space and run the command again")
        wal = root / f"{DB_NAME}-wal"
        if wal.exists() and wal.stat().st_size > 0:
            raise full from None
        try:
            conn = sqlite3.connect(db_path.resolve().as_uri() + "?mode=ro&immutable=1", uri=True,
                                   check_same_thread=False)
            db = Database(conn, execute_plugins=False)
            if schema_version(db) != SCHEMA_VERSION:
                conn.close()
                raise full
        except sqlite3.Error:
            raise full from None
        return cls(root, db, read_only=True)

    def close(self) -> None:
        """Close the database connection."""
        self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # Transactions and queries.

    @contextmanager
    def write(self) -> Iterator[Database]:
        """One write transaction; yields the Database. Commits at the end, rolls back on error.

        Lock, disk-full and permission failures become :class:`StoreBusy`,
        :class:`DiskFullError` and :class:`StorePermissionError`.
        """
        assert not self.db.conn.in_transaction, "Store.write() blocks do not nest"
        if self.read_only:
            raise DiskFullError(f"the disk holding {self.root} is full: this project can be read but not changed; "
                                "free some space and run the command again")
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise (sqlite_error(exc, "starting a write", self.db_path) or exc) from None
        try:
            yield self.db
            self.db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            self.db.rollback()
            raise (sqlite_error(exc, "writing", self.db_path) or exc) from None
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

    def query(self, sql: str, params: Iterable | dict | None = None) -> list[dict]:
        """Rows of a read query as dicts (the plain cursor: listings of 50,000 rows stay fast)."""
        try:
            cur = self.db.conn.execute(sql, () if params is None else params if isinstance(params, dict) else list(params))
            keys = [d[0] for d in cur.description]
            return [dict(zip(keys, row)) for row in cur]
        except sqlite3.OperationalError as exc:
            raise (sqlite_error(exc, "reading", self.db_path) or exc) from None

    def query_one(self, sql: str, params: Iterable | dict | None = None) -> dict | None:
        """The first row of :meth:`query`, or None."""
        rows = self.query(sql, params)
        return rows[0] if rows else None

    def project_file(self, relative: str | Path) -> Path:
        """Absolute path of a file recorded relative to the project (refuses paths leaving it)."""
        return _projects.inside_project(self.root, relative)

    # The project as a whole.

    def info(self) -> dict:
        """``{"name", "path", "created_at", "created_with", "schema_version"}``."""
        facts = {r["key"]: r["value"] for r in self.query("SELECT key, value FROM project")}
        return {
            "name": self.name, "path": str(self.root.resolve()), "created_at": facts.get("created_at"),
            "created_with": facts.get("created_with"), "schema_version": schema_version(self.db),
        }

    def summary(self, *, failures: int = 20) -> dict:
        """What ``sfl status --json`` prints (see the README's JSON contract).

        Keys: ``project``, ``path``, ``db_schema_version``, ``pairs`` (total), ``frames``, ``counts``
        (by status), ``with_gt`` / ``with_ego`` / ``with_pseudo`` (pairs by the kind of their flow),
        ``mean_quality``, ``mean_epe3d`` (ground truth only), ``mean_ego_epe3d`` (against ego-only
        flow) and ``mean_pseudo_epe3d`` (against pseudo-labels), each over the ``scored_gt`` /
        ``scored_ego`` / ``scored_pseudo`` pairs with a current fit, None when none; ``edited`` (pairs whose current fit is a reviewer's edit), ``challenge``
        (the Argoverse 2 challenge metric pooled over the pairs
        that have it, :meth:`PairTable.challenge`, or None), ``mdyn`` (its mean dynamic error, or
        None), ``fits``, ``label_sets``, ``reviews``, ``exports``, ``failed`` (count),
        ``failures`` (up to ``failures`` rows ``{"pair_id", "name", "error"}``), ``next_review``
        (pair id or None) and ``jobs_running`` (rows as :meth:`JobTable.get`).
        """
        with self.read():
            counts = self.pairs.status_counts()
            agg = self.pairs.aggregate()
            n = {t: self.query_one(f"SELECT count(*) AS n FROM {t}")["n"]
                 for t in ("frames", "fits", "label_sets", "reviews", "exports")}
            fails = self.query(
                "SELECT id AS pair_id, name, error FROM pairs WHERE status = 'failed' ORDER BY id LIMIT ?", [failures]
            )
            nxt = self.pairs.next_to_review()
            running = self.jobs.running()
            info = self.info()
            challenge = self.pairs.challenge() if agg["with_mdyn"] else None
        return {
            "project": info["name"], "path": info["path"], "db_schema_version": info["schema_version"],
            "pairs": agg["pairs"], "frames": n["frames"], "counts": counts, "with_gt": agg["with_gt"],
            "with_ego": agg["with_ego"], "with_pseudo": agg["with_pseudo"],
            "mean_quality": agg["mean_quality"], "mean_epe3d": agg["mean_epe3d"],
            "mean_ego_epe3d": agg["mean_ego_epe3d"], "mean_pseudo_epe3d": agg["mean_pseudo_epe3d"],
            "scored_gt": agg["scored_gt"], "scored_ego": agg["scored_ego"], "scored_pseudo": agg["scored_pseudo"],
            "edited": agg["edited"],
            "mdyn": None if challenge is None else challenge["mdyn"], "challenge": challenge,
            "fits": n["fits"],
            "label_sets": n["label_sets"], "reviews": n["reviews"], "exports": n["exports"],
            "failed": counts["failed"], "failures": fails, "next_review": nxt["id"] if nxt else None,
            "jobs_running": running,
        }

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check`` joined into one string (``"ok"`` for a sound database)."""
        return "; ".join(str(r[0]) for r in self.db.execute("PRAGMA integrity_check").fetchall())
