"""The ``fits`` table: one row per optimisation run of a pair, and the pair's status as fits begin,
finish or are put back."""

from __future__ import annotations

from app.errors import ConflictError, FitNotFound, PairNotFound

from .base import Table, finite_or_none, from_json, placeholders, software_version, to_json, utc_now

FITS_DIR = "fits"
"""Folder inside a project that holds the fit files (``fits/PAIR/fit_ID.npz``)."""


def _fit_row(row: dict) -> dict:
    row["config"] = from_json(row["config"])
    row["metrics"] = from_json(row["metrics"])
    row["edit_log"] = from_json(row["edit_log"])
    return row


class FitTable(Table):
    """``store.fits``: the fits of a project's pairs."""

    def get(self, fit_id: int) -> dict:
        """Fit row: ``id, pair_id, job_id, state, prev_status, preset, config`` (dict), ``path,
        ground_path`` (relative to the project), ``checksum, final_loss, quality, outlier_share,
        n_boxes, n_kept, n_dynamic, epe3d, mdyn, metrics`` (dict or None), ``seconds, software_version,
        worker, error, error_detail, started_at, finished_at``, the revision's ``parent_fit_id``
        (the pair's fit it replaced), ``origin`` (auto / edited), ``author`` and ``edit_log`` (list
        or None), and where its ego motion came from: ``ego_mode`` (estimate / poses / poses-init),
        ``ego_dt_m`` / ``ego_drot_deg`` (its disagreement with the pair's poses, metres / degrees;
        None without poses), ``ego_flag`` (a sentence when that needs a reviewer's look) and
        ``next_scan`` (what its next-scan step did, in words; None for fits made before)."""
        row = self._one("SELECT * FROM fits WHERE id = ?", [int(fit_id)])
        if row is None:
            raise FitNotFound(fit_id)
        return _fit_row(row)

    def select(self, pair_id: int) -> list[dict]:
        """Every fit of a pair, newest first (rows as :meth:`get`)."""
        if self._one("SELECT id FROM pairs WHERE id = ?", [int(pair_id)]) is None:
            raise PairNotFound(pair_id)
        return [_fit_row(r) for r in self._q("SELECT * FROM fits WHERE pair_id = ? ORDER BY id DESC", [int(pair_id)])]

    def ego_of(self, fit_ids) -> dict[int, dict]:
        """``{fit id: {"ego_mode", "ego_dt_m", "ego_drot_deg", "ego_flag"}}`` of the given fits (a
        listing's current fits; ids that are None or unknown are left out)."""
        ids = sorted({int(i) for i in fit_ids if i is not None})
        out: dict[int, dict] = {}
        for at in range(0, len(ids), 500):  # SQLite's bound-parameter limit
            chunk = ids[at:at + 500]
            for r in self._q(f"SELECT id, ego_mode, ego_dt_m, ego_drot_deg, ego_flag FROM fits "
                             f"WHERE id IN ({placeholders(len(chunk))})", chunk):
                out[int(r.pop("id"))] = r
        return out

    def begin(self, pair_id: int, *, job_id: int | None, preset: str, origin: str = "auto",
              author: str | None = None, edit_log: list | None = None, base_fit_id: int | None = None) -> dict:
        """Record that pair ``pair_id`` is being fitted: a ``running`` fit row, pair status
        ``labelling``. The new revision's parent is the pair's current fit; ``origin``, ``author``
        and ``edit_log`` say where it comes from. base_fit_id: the revision an edit was made on;
        :class:`ConflictError`, nothing recorded, when it is not the pair's current fit (checked in
        the same transaction: two edits of one revision cannot both land). Returns the fit row
        (its ``path`` / ``ground_path`` say where the files go)."""
        from .schema import FIT_ORIGINS

        if origin not in FIT_ORIGINS:
            raise ValueError(f"origin must be one of {', '.join(FIT_ORIGINS)}, got {origin!r}")
        with self.store.write() as db:
            now = utc_now()  # inside the write lock: time order is commit order
            pair = self._one("SELECT status, fit_id FROM pairs WHERE id = ?", [int(pair_id)])
            if pair is None:
                raise PairNotFound(pair_id)
            if pair["status"] == "labelling":
                raise ConflictError(f"pair {pair_id} is already being labelled")
            if base_fit_id is not None and pair["fit_id"] != int(base_fit_id):
                now_fit = "no fit" if pair["fit_id"] is None else f"fit #{pair['fit_id']}"
                raise ConflictError(f"pair {pair_id} changed since you opened it: you edited fit #{int(base_fit_id)}, "
                                    f"its current one is {now_fit}; nothing was saved, reload the pair")
            cur = db.execute(
                "INSERT INTO fits (pair_id, job_id, state, prev_status, preset, started_at, software_version, "
                "parent_fit_id, origin, author, edit_log) VALUES (?, ?, 'running', ?, ?, ?, ?, ?, ?, ?, ?)",
                [int(pair_id), job_id, pair["status"], preset, now, software_version(), pair["fit_id"], origin,
                 author, None if edit_log is None else to_json(edit_log)],
            )
            fit_id = int(cur.lastrowid)
            stem = f"{FITS_DIR}/{int(pair_id):06d}/fit_{fit_id:06d}"
            db.execute("UPDATE fits SET path = ?, ground_path = ? WHERE id = ?",
                       [stem + ".npz", stem + ".ground.npz", fit_id])
            db.execute("UPDATE pairs SET status = 'labelling', updated_at = ? WHERE id = ?", [now, int(pair_id)])
        return self.get(fit_id)

    def finish(self, fit_id: int, result: dict) -> bool:
        """Record a labelling result (:meth:`app.labelling.PairResult.to_dict`): the fit row, the
        pair's status, current fit and copied figures, and the job's progress counts.

        result keys used: ``ok``, ``error``, ``error_detail``, ``config``, ``checksum``,
        ``final_loss``, ``quality``, ``outlier_share``, ``n_boxes``, ``n_kept``, ``n_dynamic``,
        ``epe3d``, ``mdyn``, ``metrics``, ``seconds``, ``worker``, ``software_version``, and the
        optional ``ego_mode``, ``ego_dt_m``, ``ego_drot_deg``, ``ego_flag``, ``next_scan``.

        Returns False, recording nothing, when the fit is no longer running (a late result of a
        task whose run was already recovered as interrupted).
        """
        with self.store.write() as db:
            now = utc_now()  # inside the write lock: time order is commit order
            fit = self._one("SELECT pair_id, job_id, state FROM fits WHERE id = ?", [int(fit_id)])
            if fit is None:
                raise FitNotFound(fit_id)
            if fit["state"] != "running":
                return False
            r = result
            if r["ok"]:
                db.execute(
                    "UPDATE fits SET state = 'ok', config = ?, checksum = ?, final_loss = ?, quality = ?, "
                    "outlier_share = ?, n_boxes = ?, n_kept = ?, n_dynamic = ?, epe3d = ?, mdyn = ?, metrics = ?, "
                    "seconds = ?, worker = ?, software_version = ?, error = NULL, finished_at = ?, ego_mode = ?, "
                    "ego_dt_m = ?, ego_drot_deg = ?, ego_flag = ?, next_scan = ? WHERE id = ?",
                    [to_json(r.get("config")), r.get("checksum"), finite_or_none(r.get("final_loss")),
                     finite_or_none(r.get("quality")), finite_or_none(r.get("outlier_share")), r.get("n_boxes"),
                     r.get("n_kept"), r.get("n_dynamic"), finite_or_none(r.get("epe3d")), finite_or_none(r.get("mdyn")),
                     None if r.get("metrics") is None else to_json(r["metrics"]), finite_or_none(r.get("seconds")),
                     r.get("worker"), r.get("software_version") or software_version(), now, r.get("ego_mode"),
                     finite_or_none(r.get("ego_dt_m")), finite_or_none(r.get("ego_drot_deg")), r.get("ego_flag"),
                     r.get("next_scan"), int(fit_id)],
                )
                db.execute(
                    "UPDATE pairs SET status = 'labelled', fit_id = ?, preset = (SELECT preset FROM fits WHERE id = ?), "
                    "quality = ?, outlier_share = ?, epe3d = ?, mdyn = ?, error = NULL, updated_at = ? WHERE id = ?",
                    [int(fit_id), int(fit_id), finite_or_none(r.get("quality")), finite_or_none(r.get("outlier_share")),
                     finite_or_none(r.get("epe3d")), finite_or_none(r.get("mdyn")), now, fit["pair_id"]],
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

    def requeue(self, fit_id: int, reason: str) -> None:
        """Mark a running fit ``interrupted`` and put its pair back to the status it had before."""
        with self.store.write():
            self.requeue_in_tx(fit_id, reason)

    def requeue_in_tx(self, fit_id: int, reason: str) -> None:
        """:meth:`requeue` inside a write transaction the caller holds."""
        self._need_tx()
        fit = self._one("SELECT pair_id, prev_status, state FROM fits WHERE id = ?", [int(fit_id)])
        if fit is None or fit["state"] != "running":
            return
        now = utc_now()
        self.db.execute("UPDATE fits SET state = 'interrupted', error = ?, finished_at = ? WHERE id = ?",
                        [reason, now, int(fit_id)])
        self.db.execute("UPDATE pairs SET status = ?, updated_at = ? WHERE id = ? AND status = 'labelling'",
                        [fit["prev_status"], now, fit["pair_id"]])

    def requeue_running(self, job_id: int, reason: str) -> int:
        """Requeue every running fit of job ``job_id`` inside the caller's write transaction;
        returns how many there were."""
        fits = self._q("SELECT id FROM fits WHERE job_id = ? AND state = 'running'", [int(job_id)])
        for f in fits:
            self.requeue_in_tx(f["id"], reason)
        return len(fits)
