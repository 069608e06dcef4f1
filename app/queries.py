"""Store queries the web tool needs beyond :class:`app.store.Store`'s (all through ``store.db``).

- :func:`pair_page`: one page of pairs with the filters of the project page (status, ground truth,
  quality and EPE ranges, name substring) and its total, in two indexed queries.
- :func:`set_job_done`: progress count of a job whose runner does not count itself (exports).
- :func:`newest_job_id` / :func:`job_started_after`: find the job row a library call created.
"""

from __future__ import annotations

import math
import os
from typing import Iterable

from app.store import SORT_KEYS, Store, utc_now
from app.store.errors import InvalidArgument
from app.store.schema import PAIR_STATUSES


def _number(name: str, value: float | None) -> float | None:
    if value is None:
        return None
    if not math.isfinite(float(value)):
        raise InvalidArgument(f"{name} must be a finite number of metres, got {value!r}")
    return float(value)


def pair_page(
    store: Store,
    *,
    status: Iterable[str] | None = None,
    sort: str = "id",
    descending: bool = False,
    limit: int = 50,
    offset: int = 0,
    has_gt: bool | None = None,
    quality_min: float | None = None,
    quality_max: float | None = None,
    epe_min: float | None = None,
    epe_max: float | None = None,
    name: str | None = None,
) -> tuple[list[dict], int]:
    """``(rows, total)``: one page of pairs (rows as :meth:`Store.list_pairs`) and how many match.

    sort: a key of :data:`app.store.SORT_KEYS`; rows without a value for it come last either way,
    ties by id. name: case-insensitive substring of the pair name. EPE bounds keep only pairs
    that have an EPE (ground truth and a fit).
    """
    if sort not in SORT_KEYS:
        raise InvalidArgument(f"unknown sort key {sort!r}; choose from {', '.join(SORT_KEYS)}")
    where, params = [], []
    wanted = list(status or [])
    bad = [s for s in wanted if s not in PAIR_STATUSES]
    if bad:
        raise InvalidArgument(f"unknown pair status {bad[0]!r}; choose from {', '.join(PAIR_STATUSES)}")
    if wanted:
        where.append(f"p.status IN ({', '.join('?' * len(wanted))})")
        params += wanted
    if has_gt is not None:
        where.append(("" if has_gt else "NOT ") + "p.flow_kind IN ('gt', 'ego-only')")
    for col, op, label, value in (("quality", ">=", "quality_min", quality_min), ("quality", "<=", "quality_max", quality_max),
                                  ("epe3d", ">=", "epe_min", epe_min), ("epe3d", "<=", "epe_max", epe_max)):
        v = _number(label, value)
        if v is not None:
            where.append(f"p.{col} {op} ?")
            params.append(v)
    if name:
        where.append("p.name LIKE ? ESCAPE '\\'")
        params.append("%" + name.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%")
    clause = (" WHERE " + " AND ".join(where)) if where else ""
    col = SORT_KEYS[sort]
    direction = "DESC" if descending else "ASC"
    order = f"p.id {direction}" if sort == "id" else f"{col} {direction} NULLS LAST, p.id ASC"
    with store.read() as db:
        total = db.execute(f"SELECT count(*) FROM pairs p{clause}", params).fetchone()[0]
        ids = [r[0] for r in db.execute(f"SELECT p.id FROM pairs p{clause} ORDER BY {order} LIMIT ? OFFSET ?",
                                        params + [int(limit), int(offset)])]
        rows = store.list_pairs(ids=ids) if ids else []
    by_id = {r["id"]: r for r in rows}
    return [by_id[i] for i in ids], int(total)


def set_job_done(store: Store, job_id: int, done: int, *, message: str | None = None) -> None:
    """Record ``done`` items of job ``job_id`` (and refresh its heartbeat)."""
    with store.write() as db:
        db.execute("UPDATE jobs SET done = ?, message = coalesce(?, message), updated_at = ? WHERE id = ?",
                   [int(done), message, utc_now(), int(job_id)])


def newest_job_id(store: Store) -> int:
    """The largest job id so far (0 when there is none)."""
    return int(store.db.execute("SELECT coalesce(max(id), 0) FROM jobs").fetchone()[0])


def job_started_after(store: Store, after: int, kind: str) -> int | None:
    """Id of the first job of ``kind`` started by this process with an id above ``after``, or None."""
    row = store.db.execute("SELECT id FROM jobs WHERE id > ? AND kind = ? AND pid = ? ORDER BY id LIMIT 1",
                           [int(after), kind, os.getpid()]).fetchone()
    return None if row is None else int(row[0])

