"""The ``reviews`` table: accept / reject decisions, history kept, the latest one in force (it is
also written to ``pairs.status``)."""

from __future__ import annotations

from typing import Iterable

from app.errors import ConflictError, InvalidArgument, PairNotFound, some_ids

from .base import Table, placeholders, utc_now
from .schema import DECISIONS


class ReviewTable(Table):
    """``store.reviews``: the review decisions of a project."""

    def add(self, pair_ids: Iterable[int], decision: str, *, reviewer: str, note: str = "",
            fit_id: int | None = None) -> list[dict]:
        """Record one decision for several pairs at once (all or none) and set their status.

        decision: ``accept`` or ``reject``. Accepting needs a current fit; a pair being labelled
        cannot be reviewed. fit_id: the fit the reviewer judged (one pair only); when the pair's
        current fit is another one (re-labelled since the page loaded), nothing is recorded and
        :class:`ConflictError` says so. Returns the new review rows (as :meth:`select`).
        """
        if decision not in DECISIONS:
            raise InvalidArgument(f"decision must be accept or reject, not {decision!r}")
        reviewer = (reviewer or "").strip()
        if not reviewer:
            raise InvalidArgument("a review needs a reviewer name")
        ids = list(dict.fromkeys(int(i) for i in pair_ids))
        if not ids:
            raise InvalidArgument("give at least one pair id to review")
        if fit_id is not None and len(ids) != 1:
            raise InvalidArgument("a judged fit id names the fit of one pair; review the pairs one by one")
        out = []
        with self.store.write() as db:
            now = utc_now()  # inside the write lock: time order is commit order
            self.store.jobs.recover_stale()  # a pair "labelling" for a run that died is not being labelled
            rows = {r["id"]: r for r in self._q(
                f"SELECT id, status, fit_id FROM pairs WHERE id IN ({placeholders(len(ids))})", ids)}
            missing = [i for i in ids if i not in rows]
            if missing:
                raise PairNotFound(some_ids(missing), self.store.name)
            for i in ids:
                if rows[i]["status"] == "labelling":
                    raise ConflictError(f"pair {i} is being labelled right now; review it when the run has finished")
                if fit_id is not None and rows[i]["fit_id"] != int(fit_id):
                    now_fit = "no fit" if rows[i]["fit_id"] is None else f"fit #{rows[i]['fit_id']}"
                    raise ConflictError(
                        f"pair {i} changed since you looked at it: you judged fit #{int(fit_id)}, its current one is "
                        f"{now_fit}; nothing was recorded, reload the pair to see what you decide on")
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

    def select(self, pair_id: int | None = None, *, limit: int | None = None) -> list[dict]:
        """Reviews newest first (of one pair, or all): ``id, pair_id, fit_id, decision, reviewer,
        note, created_at``."""
        where, params = ("WHERE pair_id = ?", [int(pair_id)]) if pair_id is not None else ("", [])
        return self._q(f"SELECT * FROM reviews {where} ORDER BY id DESC LIMIT ?",
                       params + [-1 if limit is None else int(limit)])
