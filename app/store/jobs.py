"""The ``jobs`` table: batch runs (label, export) with their progress, the process running them,
and recovery of runs whose process died."""

from __future__ import annotations

import os
import socket

from app.errors import InvalidArgument, JobNotFound, ProjectBusy

from .base import Table, age_s, from_json, pid_alive, to_json, utc_now
from .schema import JOB_KINDS

STALE_JOB_S = 900.0
"""A running job on another host that has not reported for this long is taken as dead."""
FINAL_STATES: tuple[str, ...] = ("done", "failed", "cancelled")
"""States a job's own process finishes it with (``interrupted`` is set by recovery)."""


def _job_row(row: dict, alive=None) -> dict:
    row["params"] = from_json(row["params"])
    row["cancel_requested"] = bool(row["cancel_requested"])
    if alive is not None and row["state"] == "running" and not alive(row):
        # Read as what it is: its process is gone (killed, crashed, or its disk filled up before it
        # could say so). The next label run, or a review of one of its pairs, records the recovery.
        row["state"] = "interrupted"
        row["message"] = (f"the process running this job (pid {row['pid']} on {row['host']}) is gone; "
                          "its pairs in flight go back when the project is next labelled or reviewed")
    return row


class JobTable(Table):
    """``store.jobs``: the batch runs of a project."""

    def get(self, job_id: int) -> dict:
        """Job row: ``id, kind, state, params`` (dict), ``total, done, failed, cancel_requested, pid,
        host, message, started_at, updated_at, finished_at``."""
        row = self._one("SELECT * FROM jobs WHERE id = ?", [int(job_id)])
        if row is None:
            raise JobNotFound(job_id)
        return _job_row(row, self._alive)

    def select(self, *, limit: int = 50, state: str | None = None) -> list[dict]:
        """The latest jobs, newest first (only those in ``state`` when given)."""
        if state == "interrupted":  # the recorded ones and those whose process is gone
            rows = [_job_row(r, self._alive) for r in self._q(
                "SELECT * FROM jobs WHERE state IN ('interrupted', 'running') ORDER BY id DESC")]
            return [r for r in rows if r["state"] == "interrupted"][:int(limit)]
        where, params = ("WHERE state = ?", [state]) if state is not None else ("", [])
        rows = [_job_row(r, self._alive) for r in self._q(f"SELECT * FROM jobs {where} ORDER BY id DESC LIMIT ?",
                                                          params + [int(limit)])]
        return [r for r in rows if state is None or r["state"] == state]

    def running(self) -> list[dict]:
        """The jobs running now (state ``running`` and their process alive), oldest first."""
        rows = [_job_row(r, self._alive) for r in self._q("SELECT * FROM jobs WHERE state = 'running' ORDER BY id")]
        return [r for r in rows if r["state"] == "running"]

    def recover_stale(self) -> int:
        """Record every job left ``running`` by a process that is gone as ``interrupted``, its
        running fits requeued and their pairs back to their earlier status, inside the caller's
        write transaction; returns how many fits were put back."""
        n = 0
        for job in self._q("SELECT * FROM jobs WHERE state = 'running'"):
            if not self._alive(job):
                n += self._recover(job["id"], "the process running this job stopped before it finished")
        return n

    def _alive(self, job: dict) -> bool:
        if job["host"] == socket.gethostname() and job["pid"] is not None:
            return pid_alive(int(job["pid"]))
        return age_s(job["updated_at"]) < STALE_JOB_S

    def start(self, kind: str, params: dict, *, exclusive: bool = True) -> dict:
        """Register a running job of ``kind`` for this process and return its row.

        Jobs of the same kind left ``running`` by a process that is gone are recovered first
        (marked ``interrupted``, their running fits too, their pairs back to their earlier status;
        the row's ``recovered`` says how many fits were put back). With ``exclusive``, a live job of
        the same kind raises :class:`ProjectBusy`.
        """
        if kind not in JOB_KINDS:
            raise InvalidArgument(f"unknown job kind {kind!r}; choose from {', '.join(JOB_KINDS)}")
        recovered = 0
        with self.store.write() as db:
            now = utc_now()  # inside the write lock: time order is commit order
            for job in self._q("SELECT * FROM jobs WHERE kind = ? AND state = 'running'", [kind]):
                if self._alive(job):
                    if exclusive:
                        raise ProjectBusy(
                            f"project {self.store.name} is already running a {kind} job (job {job['id']}, process "
                            f"{job['pid']} on {job['host']}, started {job['started_at']}); wait for it to finish"
                        )
                    continue
                recovered += self._recover(job["id"], "the process running this job stopped before it finished")
            cur = db.execute(
                "INSERT INTO jobs (kind, state, params, pid, host, started_at, updated_at) VALUES (?, 'running', ?, ?, ?, ?, ?)",
                [kind, to_json(params), os.getpid(), socket.gethostname(), now, now],
            )
            job_id = int(cur.lastrowid)
        return dict(self.get(job_id), recovered=recovered)

    def _recover(self, job_id: int, reason: str) -> int:
        n = self.store.fits.requeue_running(job_id, f"interrupted: {reason}")
        self.db.execute(
            "UPDATE jobs SET state = 'interrupted', message = ?, finished_at = ?, updated_at = ? WHERE id = ?",
            [f"{reason}; {n} pair(s) in flight were put back", utc_now(), utc_now(), int(job_id)],
        )
        return n

    def update(self, job_id: int, *, total: int | None = None, done: int | None = None,
               message: str | None = None) -> None:
        """Heartbeat: refresh ``updated_at`` and optionally ``total``, ``done`` (for runners that do
        not record a fit per item, e.g. exports) and ``message``."""
        with self.store.write() as db:
            db.execute(
                "UPDATE jobs SET total = coalesce(?, total), done = coalesce(?, done), message = coalesce(?, message), "
                "updated_at = ? WHERE id = ?",
                [total, None if done is None else int(done), message, utc_now(), int(job_id)],
            )

    def finish(self, job_id: int, state: str, message: str | None = None) -> None:
        """Close a job: ``state`` one of done / failed / cancelled; its still-running fits are requeued."""
        if state not in FINAL_STATES:
            raise InvalidArgument(f"a job finishes as done, failed or cancelled, not {state!r}")
        with self.store.write() as db:
            self.store.fits.requeue_running(job_id, f"interrupted: the job was {state}")
            db.execute("UPDATE jobs SET state = ?, message = coalesce(?, message), finished_at = ?, updated_at = ? "
                       "WHERE id = ?", [state, message, utc_now(), utc_now(), int(job_id)])

    def request_cancel(self, job_id: int) -> None:
        """Ask a running job to stop after the pairs in flight (the job polls it)."""
        self.get(job_id)
        with self.store.write() as db:
            db.execute("UPDATE jobs SET cancel_requested = 1, updated_at = ? WHERE id = ?", [utc_now(), int(job_id)])

    def cancel_requested(self, job_id: int) -> bool:
        """Whether :meth:`request_cancel` was called for this job."""
        row = self._one("SELECT cancel_requested FROM jobs WHERE id = ?", [int(job_id)])
        return bool(row and row["cancel_requested"])

    def newest_id(self) -> int:
        """The largest job id so far (0 when there is none)."""
        return int(self._one("SELECT coalesce(max(id), 0) AS n FROM jobs")["n"])

    def started_after(self, after: int, kind: str) -> int | None:
        """Id of the first job of ``kind`` started by this process with an id above ``after``, or None."""
        row = self._one("SELECT id FROM jobs WHERE id > ? AND kind = ? AND pid = ? ORDER BY id LIMIT 1",
                        [int(after), kind, os.getpid()])
        return None if row is None else int(row["id"])
