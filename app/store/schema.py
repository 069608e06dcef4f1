"""The project database schema, built by sqlite-utils migrations (one function per schema version).

Tables (arrays never go in rows: fits and ground masks are ``.npz`` files under the project,
referenced by their path relative to the project root):

``project``     key/value facts: name, created_at, created_with (sfl version).
``sources``     one row per imported source (path, format, step).
``frames``      one row per scan: source file, ``key`` (``pc1``/``pc2`` inside a pair file, ``''``
                for a scan file), scan or pair format, frame number, timestamp, point count,
                checksum, pose (JSON, 16 numbers, row-major ``T_world_sensor``) when known.
``pairs``       two frames, status (new / labelling / labelled / failed / accepted / rejected), the
                labeller preset, the current fit and its quality / EPE / mDyn copied for fast
                listing, the latest error.
``fits``        one row per optimisation run: state (running / ok / failed / interrupted), config
                JSON, fit file, final loss, quality, EPE metrics (JSON, with the challenge
                metric's bucket sums), mDyn, time, software version, error text, and the ego
                motion's source (estimate / poses / poses-init) with its disagreement with the
                pair's poses and a review flag when that is large, and what its next-scan step
                did (in words).
``label_sets``  augmentation config + seed + variant count, tied to a fit.
``reviews``     accept / reject decisions with reviewer, note and time; history kept, latest wins
                (it is also written to ``pairs.status``).
``exports``     what was exported, when, where, and the manifest's checksum.
``jobs``        batch runs (label, export): state, progress counts, process id and host, so a
                crashed run is detected and its in-flight pairs recovered.

The applied migrations are recorded in sqlite-utils' ``_sqlite_migrations`` table and the schema
version (the number of migrations) in ``PRAGMA user_version``, which is what :func:`ensure_schema`
compares to know, without a query on a table, whether anything is pending.
"""

from __future__ import annotations

from sqlite_utils import Database
from sqlite_utils.migrations import Migrations

from .base import sql_in

PAIR_STATUSES: tuple[str, ...] = ("new", "labelling", "labelled", "failed", "accepted", "rejected")
FLOW_KINDS: tuple[str, ...] = ("gt", "ego-only", "pseudo", "none")
"""What a pair's flow is (``sfl_core.types.FLOW_KINDS``): ground truth, ego-motion-only flow,
someone's pseudo-labels, or no flow."""
GT_FLOW_KINDS: tuple[str, ...] = ("gt",)
"""Flow kinds that are ground truth (``sfl_core.types.GT_FLOW_KINDS``). A pair's ``epe3d`` is
against its own flow whatever its kind: ground-truth EPE for ``gt``, "ego EPE" for ``ego-only``,
"pseudo EPE" (agreement with someone's labels) for ``pseudo``; summaries keep the three apart."""
FLOW_KIND_LABELS: dict[str, str] = {"gt": "EPE3D", "ego-only": "ego EPE", "pseudo": "pseudo EPE"}
"""What a pair's ``epe3d`` is called, by its flow kind."""
FIT_STATES: tuple[str, ...] = ("running", "ok", "failed", "interrupted")
DECISIONS: tuple[str, ...] = ("accept", "reject")
JOB_KINDS: tuple[str, ...] = ("label", "export")
JOB_STATES: tuple[str, ...] = ("running", "done", "failed", "cancelled", "interrupted")

migrations = Migrations("sfl")


@migrations(name="0001_initial")
def m0001_initial(db: Database) -> None:
    """Every table of the first schema and the indexes the CLI and web tool query by."""
    statements = [
        """CREATE TABLE project (
            key TEXT PRIMARY KEY,
            value TEXT NOT NULL
        )""",
        """CREATE TABLE sources (
            id INTEGER PRIMARY KEY,
            path TEXT NOT NULL,
            format TEXT NOT NULL,
            step INTEGER NOT NULL DEFAULT 1,
            imported_at TEXT NOT NULL,
            notes TEXT NOT NULL DEFAULT '[]',
            UNIQUE (path, format, step)
        )""",
        """CREATE TABLE frames (
            id INTEGER PRIMARY KEY,
            source_id INTEGER NOT NULL REFERENCES sources(id),
            path TEXT NOT NULL,
            key TEXT NOT NULL DEFAULT '',
            name TEXT NOT NULL,
            format TEXT NOT NULL,
            frame_index INTEGER,
            timestamp REAL,
            n_points INTEGER,
            checksum TEXT NOT NULL,
            pose TEXT,
            UNIQUE (path, key)
        )""",
        f"""CREATE TABLE pairs (
            id INTEGER PRIMARY KEY,
            source_id INTEGER NOT NULL REFERENCES sources(id),
            frame1_id INTEGER NOT NULL REFERENCES frames(id),
            frame2_id INTEGER NOT NULL REFERENCES frames(id),
            name TEXT NOT NULL,
            pair_path TEXT,
            pair_format TEXT,
            flow_kind TEXT NOT NULL DEFAULT 'none' CHECK (flow_kind IN {sql_in(FLOW_KINDS)}),
            status TEXT NOT NULL DEFAULT 'new' CHECK (status IN {sql_in(PAIR_STATUSES)}),
            preset TEXT NOT NULL,
            fit_id INTEGER REFERENCES fits(id),
            quality REAL,
            outlier_share REAL,
            epe3d REAL,
            error TEXT,
            created_at TEXT NOT NULL,
            updated_at TEXT NOT NULL,
            UNIQUE (frame1_id, frame2_id)
        )""",
        f"""CREATE TABLE jobs (
            id INTEGER PRIMARY KEY,
            kind TEXT NOT NULL CHECK (kind IN {sql_in(JOB_KINDS)}),
            state TEXT NOT NULL CHECK (state IN {sql_in(JOB_STATES)}),
            params TEXT NOT NULL DEFAULT '{{}}',
            total INTEGER NOT NULL DEFAULT 0,
            done INTEGER NOT NULL DEFAULT 0,
            failed INTEGER NOT NULL DEFAULT 0,
            cancel_requested INTEGER NOT NULL DEFAULT 0,
            pid INTEGER,
            host TEXT,
            message TEXT,
            started_at TEXT NOT NULL,
            updated_at TEXT NOT NULL,
            finished_at TEXT
        )""",
        f"""CREATE TABLE fits (
            id INTEGER PRIMARY KEY,
            pair_id INTEGER NOT NULL REFERENCES pairs(id),
            job_id INTEGER REFERENCES jobs(id),
            state TEXT NOT NULL CHECK (state IN {sql_in(FIT_STATES)}),
            prev_status TEXT NOT NULL,
            preset TEXT NOT NULL,
            config TEXT,
            path TEXT,
            ground_path TEXT,
            checksum TEXT,
            final_loss REAL,
            quality REAL,
            outlier_share REAL,
            n_boxes INTEGER,
            n_kept INTEGER,
            n_dynamic INTEGER,
            epe3d REAL,
            metrics TEXT,
            seconds REAL,
            software_version TEXT,
            worker TEXT,
            error TEXT,
            error_detail TEXT,
            started_at TEXT NOT NULL,
            finished_at TEXT
        )""",
        """CREATE TABLE label_sets (
            id INTEGER PRIMARY KEY,
            fit_id INTEGER NOT NULL REFERENCES fits(id),
            augment TEXT NOT NULL,
            config TEXT NOT NULL,
            config_hash TEXT NOT NULL,
            seed INTEGER NOT NULL,
            variants INTEGER NOT NULL CHECK (variants >= 1),
            created_at TEXT NOT NULL,
            UNIQUE (fit_id, config_hash, seed, variants)
        )""",
        f"""CREATE TABLE reviews (
            id INTEGER PRIMARY KEY,
            pair_id INTEGER NOT NULL REFERENCES pairs(id),
            fit_id INTEGER REFERENCES fits(id),
            decision TEXT NOT NULL CHECK (decision IN {sql_in(DECISIONS)}),
            reviewer TEXT NOT NULL,
            note TEXT NOT NULL DEFAULT '',
            created_at TEXT NOT NULL
        )""",
        """CREATE TABLE exports (
            id INTEGER PRIMARY KEY,
            path TEXT NOT NULL,
            format TEXT NOT NULL,
            params TEXT NOT NULL,
            n_pairs INTEGER NOT NULL,
            n_samples INTEGER NOT NULL,
            manifest_sha256 TEXT NOT NULL,
            software_version TEXT NOT NULL,
            created_at TEXT NOT NULL
        )""",
        "CREATE INDEX idx_frames_source ON frames (source_id)",
        "CREATE INDEX idx_pairs_status_quality ON pairs (status, quality)",
        "CREATE INDEX idx_pairs_quality ON pairs (quality)",
        "CREATE INDEX idx_pairs_epe ON pairs (epe3d)",
        "CREATE INDEX idx_pairs_source ON pairs (source_id)",
        "CREATE INDEX idx_fits_pair ON fits (pair_id)",
        "CREATE INDEX idx_fits_job_state ON fits (job_id, state)",
        "CREATE INDEX idx_label_sets_fit ON label_sets (fit_id)",
        "CREATE INDEX idx_reviews_pair ON reviews (pair_id, id)",
        "CREATE INDEX idx_jobs_state ON jobs (kind, state)",
    ]
    for sql in statements:
        db.execute(sql)


@migrations(name="0002_challenge_metric")
def m0002_challenge_metric(db: Database) -> None:
    """The Argoverse 2 challenge metric's mean dynamic error (mDyn) of a fit, copied to its pair for
    listing; earlier fits have none (NULL) until they are labelled again."""
    db.execute("ALTER TABLE fits ADD COLUMN mdyn REAL")
    db.execute("ALTER TABLE pairs ADD COLUMN mdyn REAL")
    db.execute("CREATE INDEX idx_pairs_mdyn ON pairs (mdyn)")


FIT_ORIGINS: tuple[str, ...] = ("auto", "edited")
"""Where a fit revision comes from: the labeller, or a reviewer's edit of another revision."""


@migrations(name="0003_fit_revisions")
def m0003_fit_revisions(db: Database) -> None:
    """Fits are revisions of a pair's labels: the revision each one replaced (``parent_fit_id``,
    earlier fits get the pair's previous finished fit), where it comes from (``origin``: auto or
    edited), who made it (``author``, NULL for the labeller) and, for edits, the list of
    operations (``edit_log``, JSON)."""
    db.execute("ALTER TABLE fits ADD COLUMN parent_fit_id INTEGER REFERENCES fits(id)")
    db.execute(f"ALTER TABLE fits ADD COLUMN origin TEXT NOT NULL DEFAULT 'auto' CHECK (origin IN {sql_in(FIT_ORIGINS)})")
    db.execute("ALTER TABLE fits ADD COLUMN author TEXT")
    db.execute("ALTER TABLE fits ADD COLUMN edit_log TEXT")
    db.execute("UPDATE fits SET parent_fit_id = (SELECT max(f.id) FROM fits f WHERE f.pair_id = fits.pair_id "
               "AND f.id < fits.id AND f.state = 'ok')")


EGO_MODES: tuple[str, ...] = ("estimate", "poses", "poses-init")
"""Where a fit's ego motion came from (``sfl_core.labeller.config.EGO_MODES``): the scans alone,
the poses held fixed, or the poses refined by the labeller."""


@migrations(name="0004_fit_ego")
def m0004_fit_ego(db: Database) -> None:
    """Poses as evidence: where each fit's ego motion came from (``ego_mode``; NULL for fits made
    before, and for edits of them), how far it is from the ego motion of the pair's poses
    (``ego_dt_m`` metres, ``ego_drot_deg`` degrees; NULL when the pair has no poses), and
    ``ego_flag``, a sentence when that disagreement is large enough for a reviewer to look
    (``app.labelling.EGO_FLAG_DT_M`` / ``EGO_FLAG_DROT_DEG``), else NULL."""
    db.execute(f"ALTER TABLE fits ADD COLUMN ego_mode TEXT CHECK (ego_mode IN {sql_in(EGO_MODES)})")
    db.execute("ALTER TABLE fits ADD COLUMN ego_dt_m REAL")
    db.execute("ALTER TABLE fits ADD COLUMN ego_drot_deg REAL")
    db.execute("ALTER TABLE fits ADD COLUMN ego_flag TEXT")


@migrations(name="0005_fit_next_scan")
def m0005_fit_next_scan(db: Database) -> None:
    """What each fit's next-scan step did, in a reviewer's words (``next_scan``: the slow movers it
    kept against the scan after the pair, or why it did not run: no next scan, or one that could
    not be read; :func:`app.labelling.next_scan_words`); NULL for fits made before."""
    db.execute("ALTER TABLE fits ADD COLUMN next_scan TEXT")


SCHEMA_VERSION = 5
"""Version of the schema this sfl writes: the number of migrations above (a test checks they agree)."""


def schema_version(db: Database) -> int:
    """The ``PRAGMA user_version`` of ``db`` (0 for a new file)."""
    return int(db.execute("PRAGMA user_version").fetchone()[0])


def ensure_schema(db: Database) -> bool:
    """Apply pending migrations; return True when any ran. Cheap (one PRAGMA) when none is pending.

    The caller checks first that the file is not newer than :data:`SCHEMA_VERSION`.
    """
    if schema_version(db) >= SCHEMA_VERSION:
        return False
    db.execute("BEGIN IMMEDIATE")
    try:
        if schema_version(db) >= SCHEMA_VERSION:  # another process migrated it meanwhile
            db.execute("ROLLBACK")
            return False
        migrations.apply(db)
        db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        db.execute("COMMIT")
    except BaseException:
        db.rollback()
        raise
    return True
