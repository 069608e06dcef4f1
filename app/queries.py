"""Store queries the web tool needs beyond :class:`app.store.Store`'s (all through ``store.db``).

- :func:`pair_page`: one page of pairs with the filters of the project page (status, ground truth,
  quality and EPE ranges, name substring) and its total.
- :func:`set_job_done`: progress count of a job whose runner does not count itself (exports).
- :func:`newest_job_id` / :func:`job_started_after`: find the job row a library call created.
"""

from __future__ import annotations

import os
from typing import Iterable

from app.store import Store, utc_now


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
    """``(rows, total)``: one page of pairs (rows as :meth:`Store.list_pairs`, same filters) and
    how many match, read in one transaction."""
    filters = dict(status=list(status) if status else None, has_gt=has_gt, quality_min=quality_min,
                   quality_max=quality_max, epe_min=epe_min, epe_max=epe_max, name=name)
    with store.read():
        rows = store.list_pairs(sort=sort, descending=descending, limit=limit, offset=offset, **filters)
        total = store.count_pairs(**filters)
    return rows, int(total)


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

