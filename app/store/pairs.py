"""The ``pairs`` table: listing with :class:`PairFilter`, one pair, the review queue, what a label
run should do, and where a pair's scans are (:class:`PairSource`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from app.errors import InvalidArgument, PairNotFound, some_ids

from .base import Table, finite_or_none, from_json, json_ready, placeholders, sql_in, utc_now
from .schema import GT_FLOW_KINDS, PAIR_STATUSES

PENDING_STATUSES: tuple[str, ...] = ("new", "failed")
"""Statuses ``sfl label`` picks up without ``--redo``: never labelled, or the last try failed."""
LABELLED_STATUSES: tuple[str, ...] = ("labelled", "accepted", "rejected")
"""Statuses of pairs that have a current fit."""
SORT_KEYS: dict[str, str] = {
    "id": "p.id", "name": "p.name", "status": "p.status", "quality": "p.quality",
    "epe": "p.epe3d", "mdyn": "p.mdyn", "updated": "p.updated_at",
}
"""Sort keys of :meth:`PairTable.select` and the SQL column each sorts by."""

_HAS_GT = f"p.flow_kind IN {sql_in(GT_FLOW_KINDS)}"
_COLUMNS = (
    f"p.id, p.name, p.status, p.preset, p.flow_kind, {_HAS_GT} AS has_gt, "
    "p.frame1_id, p.frame2_id, f1.name AS frame1, f2.name AS frame2, p.fit_id, p.quality, "
    "p.outlier_share, p.epe3d, p.mdyn, p.error, p.updated_at, "
    "(SELECT f.seconds FROM fits f WHERE f.id = p.fit_id) AS fit_seconds"
)
_DETAIL_COLUMNS = _COLUMNS + ", p.source_id, p.pair_path, p.pair_format, p.created_at"
_FROM = "pairs p JOIN frames f1 ON f1.id = p.frame1_id JOIN frames f2 ON f2.id = p.frame2_id"


@dataclass(frozen=True)
class PairFilter:
    """Which pairs a listing shows (the CLI's ``sfl pairs``, the API's ``GET .../pairs`` and the
    project page use this one record). Every field None keeps every pair."""

    status: tuple[str, ...] | None = None
    """Keep these statuses (a single status string is accepted too)."""
    has_gt: bool | None = None
    """Keep pairs with (True) or without (False) ground truth."""
    quality_min: float | None = None
    """Keep pairs whose quality (m, lower is better) is at least this."""
    quality_max: float | None = None
    """... and at most this."""
    epe_min: float | None = None
    """Keep pairs whose EPE3D (m) is at least this."""
    epe_max: float | None = None
    """... and at most this."""
    name: str | None = None
    """A case-insensitive substring of the pair name."""
    ids: tuple[int, ...] | None = None
    """Keep only these pair ids."""

    def __post_init__(self) -> None:
        if self.status is not None:
            wanted = (self.status,) if isinstance(self.status, str) else tuple(self.status)
            bad = [s for s in wanted if s not in PAIR_STATUSES]
            if bad:
                raise InvalidArgument(f"unknown pair status {bad[0]!r}; choose from {', '.join(PAIR_STATUSES)}")
            object.__setattr__(self, "status", wanted)
        for label in ("quality_min", "quality_max", "epe_min", "epe_max"):
            value = getattr(self, label)
            if value is not None and finite_or_none(value) is None:
                raise InvalidArgument(f"{label} must be a finite number of metres, got {value!r}")
        if self.ids is not None:
            object.__setattr__(self, "ids", tuple(int(i) for i in self.ids))

    def where(self) -> tuple[str, list]:
        """``(" WHERE ...", params)`` over ``pairs p`` (an empty string when nothing is filtered)."""
        where, params = [], []
        if self.status:
            where.append(f"p.status IN ({placeholders(len(self.status))})")
            params += list(self.status)
        if self.has_gt is not None:
            where.append(_HAS_GT if self.has_gt else f"NOT ({_HAS_GT})")
        for col, value, op in (("quality", self.quality_min, ">="), ("quality", self.quality_max, "<="),
                               ("epe3d", self.epe_min, ">="), ("epe3d", self.epe_max, "<=")):
            if value is not None:
                where.append(f"p.{col} {op} ?")
                params.append(float(value))
        if self.name:
            where.append("p.name LIKE ? ESCAPE '\\'")
            params.append("%" + self.name.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%")
        if self.ids is not None:
            where.append(f"p.id IN ({placeholders(len(self.ids))})" if self.ids else "0")
            params += list(self.ids)
        return (" WHERE " + " AND ".join(where)) if where else "", params


@dataclass(frozen=True)
class FrameSource:
    """One scan of a registered pair: absolute ``path``, ``key`` (``''`` for a scan file, ``pc1`` /
    ``pc2`` inside a pair file), scan or pair ``format``, and the ``checksum`` recorded at import."""

    path: str
    key: str
    format: str
    checksum: str


@dataclass(frozen=True)
class PairSource:
    """Where a registered pair's data is: everything needed to read it again (picklable, so a
    labelling worker process or a Dask worker gets it as it is).

    ``pair_path`` / ``pair_format``: the pair file or folder and its adapter, or None when the pair
    is two scan files (``frames``). ``preset``: the labeller preset recorded for the pair.
    """

    pair_id: int
    name: str
    preset: str
    flow_kind: str
    pair_path: str | None
    pair_format: str | None
    frames: tuple[FrameSource, FrameSource]

    @property
    def kind(self) -> str:
        """``"pair-file"`` (read ``pair_path``) or ``"frames"`` (read the two scan files)."""
        return "pair-file" if self.pair_path else "frames"

    def to_dict(self) -> dict:
        """JSON-ready dict (the ``inputs`` of an export manifest)."""
        return {
            "pair_id": self.pair_id, "name": self.name, "preset": self.preset, "kind": self.kind,
            "pair_path": self.pair_path, "pair_format": self.pair_format, "flow_kind": self.flow_kind,
            "frames": [{"path": f.path, "key": f.key, "format": f.format, "checksum": f.checksum} for f in self.frames],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "PairSource":
        """Inverse of :meth:`to_dict`."""
        f1, f2 = (FrameSource(f["path"], f["key"], f["format"], f["checksum"]) for f in d["frames"])
        return cls(pair_id=int(d["pair_id"]), name=d["name"], preset=d["preset"], flow_kind=d["flow_kind"],
                   pair_path=d["pair_path"], pair_format=d["pair_format"], frames=(f1, f2))


def _pair_row(row: dict) -> dict:
    row["has_gt"] = bool(row["has_gt"])
    return row


class PairTable(Table):
    """``store.pairs``: the pairs of a project."""

    def status_counts(self) -> dict[str, int]:
        """Pairs per status, every status present (0 when none): ``{"new": 3, "labelling": 0, ...}``."""
        counts = dict.fromkeys(PAIR_STATUSES, 0)
        for row in self._q("SELECT status, count(*) AS n FROM pairs GROUP BY status"):
            counts[row["status"]] = row["n"]
        return counts

    def aggregate(self) -> dict:
        """``{"pairs", "with_gt", "with_ego", "with_pseudo", "mean_quality", "mean_epe3d",
        "mean_ego_epe3d", "mean_pseudo_epe3d", "scored_gt", "scored_ego", "scored_pseudo",
        "with_mdyn", "edited"}`` over every pair (scored_*: the pairs each mean is over). The three
        flow kinds are kept apart: ``mean_epe3d`` is over ground-truth pairs only, ``mean_ego_epe3d``
        over pairs with ego-only flow, ``mean_pseudo_epe3d`` over pairs with someone's pseudo-labels
        (means over the pairs that have the figure; None when none has; with_mdyn: pairs whose
        current fit has the challenge metric; edited: pairs whose current fit is a reviewer's edit)."""
        row = self._one("SELECT count(*) AS pairs, sum(p.flow_kind = 'gt') AS g, sum(p.flow_kind = 'ego-only') AS eg, "
                        "sum(p.flow_kind = 'pseudo') AS ps, avg(p.quality) AS q, "
                        "sum(p.flow_kind = 'gt' AND p.epe3d IS NOT NULL) AS sg, "
                        "sum(p.flow_kind = 'ego-only' AND p.epe3d IS NOT NULL) AS se, "
                        "sum(p.flow_kind = 'pseudo' AND p.epe3d IS NOT NULL) AS sp, "
                        "avg(CASE WHEN p.flow_kind = 'gt' THEN p.epe3d END) AS e, "
                        "avg(CASE WHEN p.flow_kind = 'ego-only' THEN p.epe3d END) AS ee, "
                        "avg(CASE WHEN p.flow_kind = 'pseudo' THEN p.epe3d END) AS pe, count(p.mdyn) AS m, "
                        "(SELECT count(*) FROM pairs p2 JOIN fits f ON f.id = p2.fit_id WHERE f.origin = 'edited') AS ed "
                        "FROM pairs p")
        return {"pairs": row["pairs"], "with_gt": row["g"] or 0, "with_ego": row["eg"] or 0,
                "with_pseudo": row["ps"] or 0, "mean_quality": row["q"], "mean_epe3d": row["e"],
                "mean_ego_epe3d": row["ee"], "mean_pseudo_epe3d": row["pe"], "scored_gt": row["sg"] or 0,
                "scored_ego": row["se"] or 0, "scored_pseudo": row["sp"] or 0, "with_mdyn": row["m"],
                "edited": row["ed"] or 0}

    def challenge_sums(self, key: str = "buckets") -> list[dict]:
        """The challenge metric's bucket sums pooled over the current fits of every pair (what the
        challenge reports for the project as one set of frames): ``[{"g", "b", "epe", "speed",
        "n"}]`` per non-empty (group, bucket) cell of :class:`sfl_core.metrics.BucketTable`, and
        ``key`` ``"buckets"`` (meta-classes x speed buckets) or ``"threeway_buckets"``."""
        if key not in ("buckets", "threeway_buckets"):
            raise InvalidArgument(f"unknown bucket table {key!r}")
        return self._q(
            "SELECT json_extract(c.value, '$[0]') AS g, json_extract(c.value, '$[1]') AS b, "
            "sum(json_extract(c.value, '$[2]')) AS epe, sum(json_extract(c.value, '$[3]')) AS speed, "
            "sum(json_extract(c.value, '$[4]')) AS n "
            f"FROM pairs p JOIN fits f ON f.id = p.fit_id, json_each(f.metrics, '$.{key}.cells') c "
            "WHERE p.mdyn IS NOT NULL GROUP BY g, b ORDER BY g, b")

    def challenge(self) -> dict | None:
        """The Argoverse 2 challenge metric of the project, its pairs pooled point by point as the
        challenge pools frames: ``{"pairs", "mdyn", "classes": {meta-class: {"static", "dynamic"}},
        "threeway": {"fd", "fs", "bs", "mean"}}``, or None when no current fit has it. Imports
        ``sfl_core.metrics`` (numpy) only when there is something to pool."""
        n = self._one("SELECT count(mdyn) AS n FROM pairs")["n"]
        if not n:
            return None
        from sfl_core.metrics import BucketTable, summarise
        from sfl_core.metrics.bucketed import THREEWAY_EDGES
        from sfl_core.metrics.classes import THREEWAY_META

        def table(cells, empty):
            for c in cells:
                empty.epe[c["g"], c["b"]] = c["epe"]
                empty.speed[c["g"], c["b"]] = c["speed"]
                empty.count[c["g"], c["b"]] = c["n"]
            return empty

        buckets = table(self.challenge_sums("buckets"), BucketTable.empty())
        three = table(self.challenge_sums("threeway_buckets"), BucketTable.empty(tuple(THREEWAY_META), THREEWAY_EDGES))
        report = summarise(buckets, three)
        return json_ready({"pairs": int(n), "mdyn": report["mdyn"], "classes": report["classes"],
                           "threeway": report["threeway"]})

    def select(
        self,
        where: PairFilter | None = None,
        *,
        sort: str = "id",
        descending: bool = False,
        limit: int | None = None,
        offset: int = 0,
    ) -> list[dict]:
        """One page of pairs, filtered and sorted; each row a dict (the ``sfl pairs --json`` rows).

        sort: a key of :data:`SORT_KEYS` (``quality`` is a mean distance in metres, lower is
        better, so ``descending=True`` lists the worst first); rows without a value for the sort
        key come last either way, ties are broken by id. limit None = every row from ``offset``.

        Row keys: ``id, name, status, preset, flow_kind, has_gt, frame1_id, frame2_id, frame1, frame2``
        (frame names), ``fit_id, quality, outlier_share, epe3d, mdyn, error, updated_at`` (mdyn: the
        Argoverse 2 challenge's mean dynamic normalised EPE, for pairs whose ground truth has classes).
        """
        if sort not in SORT_KEYS:
            raise InvalidArgument(f"unknown sort key {sort!r}; choose from {', '.join(SORT_KEYS)}")
        if limit is not None and (int(limit) < 0):
            raise InvalidArgument(f"limit must be >= 0, got {limit}")
        if int(offset) < 0:
            raise InvalidArgument(f"offset must be >= 0, got {offset}")
        sql_where, params = (where or PairFilter()).where()
        col = SORT_KEYS[sort]
        direction = "DESC" if descending else "ASC"
        order = f"p.id {direction}" if sort == "id" else f"{col} {direction} NULLS LAST, p.id ASC"
        sql = f"SELECT {_COLUMNS} FROM {_FROM}{sql_where} ORDER BY {order} LIMIT ? OFFSET ?"
        rows = self._q(sql, params + [-1 if limit is None else int(limit), int(offset)])
        return [_pair_row(r) for r in rows]

    def count(self, where: PairFilter | None = None) -> int:
        """Number of pairs matching ``where`` (for paging)."""
        sql_where, params = (where or PairFilter()).where()
        return self._one(f"SELECT count(*) AS n FROM pairs p{sql_where}", params)["n"]

    def page(self, where: PairFilter | None = None, *, sort: str = "id", descending: bool = False,
             limit: int = 50, offset: int = 0) -> tuple[list[dict], int]:
        """``(rows, total)``: one page of pairs (as :meth:`select`) and how many match, read in one
        transaction (what the project page shows)."""
        with self.store.read():
            rows = self.select(where, sort=sort, descending=descending, limit=limit, offset=offset)
            total = self.count(where)
        return rows, int(total)

    def get(self, pair_id: int) -> dict:
        """One pair as in :meth:`select`, plus ``source_id, pair_path, pair_format, created_at``,
        ``frames`` (two frame rows), ``fit`` (current fit row or None) and ``review`` (latest review
        or None). :class:`PairNotFound` when absent."""
        store = self.store
        with store.read():
            row = self._one(f"SELECT {_DETAIL_COLUMNS} FROM {_FROM} WHERE p.id = ?", [int(pair_id)])
            if row is None:
                raise PairNotFound(pair_id)
            row = _pair_row(row)
            row["frames"] = [store.frames.get(row["frame1_id"]), store.frames.get(row["frame2_id"])]
            row["fit"] = store.fits.get(row["fit_id"]) if row["fit_id"] is not None else None
            reviews = store.reviews.select(pair_id, limit=1)
            row["review"] = reviews[0] if reviews else None
        return row

    def next_to_review(self, *, after: int | None = None) -> dict | None:
        """The labelled pair a reviewer should look at next: worst quality first (largest mean
        distance; pairs whose quality could not be computed come first of all), then by id.

        after: skip this pair id (the one on screen). Returns a :meth:`select` row or None.
        """
        where = "p.status = 'labelled'" + (" AND p.id != ?" if after is not None else "")
        params = [int(after)] if after is not None else []
        row = self._one(f"SELECT {_COLUMNS} FROM {_FROM} WHERE {where} "
                        "ORDER BY p.quality DESC NULLS FIRST, p.id LIMIT 1", params)
        return _pair_row(row) if row else None

    def ids(self) -> list[int]:
        """Every pair id, ascending."""
        return [r["id"] for r in self._q("SELECT id FROM pairs ORDER BY id")]

    def to_label(self, *, pair_ids: Iterable[int] | None = None, redo: bool = False) -> tuple[list[int], list[int]]:
        """``(todo, skipped)``: pair ids a label run should do, and requested ones it leaves alone.

        Without ``redo`` only pending pairs (status ``new`` or ``failed``) are done; with it, every
        requested pair that is not being labelled. pair_ids None = the whole project. Unknown ids
        raise :class:`PairNotFound`.
        """
        if pair_ids is None:
            cond = "status != 'labelling'" if redo else f"status IN {sql_in(PENDING_STATUSES)}"
            return [r["id"] for r in self._q(f"SELECT id FROM pairs WHERE {cond} ORDER BY id")], []
        wanted = sorted({int(i) for i in pair_ids})
        if len(wanted) > 500:  # beyond what an IN (...) list should carry: read every status once
            rows = {r["id"]: r["status"] for r in self._q("SELECT id, status FROM pairs")}
        else:
            rows = {r["id"]: r["status"] for r in self._q(
                f"SELECT id, status FROM pairs WHERE id IN ({placeholders(len(wanted))})", wanted)} if wanted else {}
        missing = [i for i in wanted if i not in rows]
        if missing:
            raise PairNotFound(some_ids(missing), self.store.name)
        ok = PENDING_STATUSES + LABELLED_STATUSES if redo else PENDING_STATUSES
        todo = [i for i in wanted if rows[i] in ok]
        return todo, [i for i in wanted if i not in todo]

    def source(self, pair_id: int) -> PairSource:
        """Where pair ``pair_id``'s scans are (:class:`PairSource`); :class:`PairNotFound` when absent."""
        row = self._one("SELECT id, name, preset, pair_path, pair_format, flow_kind, frame1_id, frame2_id FROM pairs "
                        "WHERE id = ?", [int(pair_id)])
        if row is None:
            raise PairNotFound(pair_id)
        frames = [self._one("SELECT path, key, format, checksum FROM frames WHERE id = ?", [row[k]])
                  for k in ("frame1_id", "frame2_id")]
        return PairSource(
            pair_id=row["id"], name=row["name"], preset=row["preset"], flow_kind=row["flow_kind"],
            pair_path=row["pair_path"], pair_format=row["pair_format"],
            frames=tuple(FrameSource(f["path"], f["key"], f["format"], f["checksum"]) for f in frames),
        )

    def next_frame(self, pair_id: int) -> tuple[FrameSource, list[float] | None] | None:
        """``(frame, pose)`` of the scan after pair ``pair_id``'s target in its sequence (the frame
        of the same import one step of the pair on: frame index ``2 * i2 - i1``), its pose (16
        numbers row-major ``T_world_sensor``) or None; None when the pair is a pair file, its
        frames have no index, or the sequence has no such frame in the store."""
        row = self._one(
            "SELECT f3.path, f3.key, f3.format, f3.checksum, f3.pose FROM pairs p "
            "JOIN frames f1 ON f1.id = p.frame1_id JOIN frames f2 ON f2.id = p.frame2_id "
            "JOIN frames f3 ON f3.source_id = f2.source_id AND f3.frame_index = 2 * f2.frame_index - f1.frame_index "
            "WHERE p.id = ? AND p.pair_path IS NULL AND f2.frame_index > f1.frame_index "
            "ORDER BY f3.id LIMIT 1", [int(pair_id)])
        if row is None:
            return None
        return FrameSource(row["path"], row["key"], row["format"], row["checksum"]), from_json(row["pose"])

    def find(self, frame1_id: int, frame2_id: int) -> dict | None:
        """``{"id", "name", "status", "preset", "flow_kind", "pair_format", "error"}`` of the pair of these frames, or None."""
        return self._one("SELECT id, name, status, preset, flow_kind, pair_format, error FROM pairs "
                         "WHERE frame1_id = ? AND frame2_id = ?",
                         [int(frame1_id), int(frame2_id)])

    def register(
        self, *, source_id: int, frame1_id: int, frame2_id: int, name: str, preset: str,
        flow_kind: str = "none", pair_path: str | None = None, pair_format: str | None = None,
        error: str | None = None,
    ) -> tuple[int, str]:
        """Insert a pair (status ``new``, or ``failed`` with ``error``) unless it exists; ``(id, outcome)``
        with outcome ``"added"`` or ``"kept"``. A kept pair that failed at import is re-checked:
        ``error`` None puts it back to ``new``. Called inside ``with store.write():``."""
        self._need_tx()
        old = self._one("SELECT id, status, error, pair_path FROM pairs WHERE frame1_id = ? AND frame2_id = ?",
                        [frame1_id, frame2_id])
        now = utc_now()
        if old is None:
            cur = self.db.execute(
                "INSERT INTO pairs (source_id, frame1_id, frame2_id, name, pair_path, pair_format, flow_kind, status, "
                "preset, error, created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [source_id, frame1_id, frame2_id, name, pair_path, pair_format, flow_kind,
                 "failed" if error else "new", preset, error, now, now],
            )
            return int(cur.lastrowid), "added"
        if pair_path is not None and old["pair_path"] is None and error is None:
            # The same two scans reached through a pair format (an AV2 log with its flow labels):
            # the pair gains the pair file and its flow.
            self.db.execute("UPDATE pairs SET pair_path = ?, pair_format = ?, flow_kind = ?, updated_at = ? WHERE id = ?",
                            [pair_path, pair_format, flow_kind, now, old["id"]])
        if old["status"] == "failed" and old["error"] and error is None:
            self.db.execute("UPDATE pairs SET status = 'new', error = NULL, pair_format = ?, flow_kind = ?, "
                            "updated_at = ? WHERE id = ?", [pair_format, flow_kind, now, old["id"]])
        elif error is not None and old["status"] == "new":
            self.db.execute("UPDATE pairs SET status = 'failed', error = ?, updated_at = ? WHERE id = ?",
                            [error, now, old["id"]])
        return int(old["id"]), "kept"

    def reset_for_frame(self, frame_id: int) -> None:
        """A frame's file changed: its pairs go back to ``new`` without a current fit (except those
        being labelled right now). Called inside ``with store.write():``."""
        self._need_tx()
        self.db.execute(
            "UPDATE pairs SET status = 'new', fit_id = NULL, quality = NULL, outlier_share = NULL, epe3d = NULL, "
            "mdyn = NULL, error = NULL, updated_at = ? WHERE (frame1_id = ? OR frame2_id = ?) AND status != 'labelling'",
            [utc_now(), int(frame_id), int(frame_id)],
        )
