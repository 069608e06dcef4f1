"""``sfl label``: auto-label many pairs in parallel, recording every result in the project store.

    driver (this process, the only SQLite writer)              workers (processes or Dask)
    store.pairs.to_label -> store.fits.begin -> submit(label_pair) --> read scans, fit, write files
    store.fits.finish (or requeue) <----------- PairResult <--------- quality + EPE, small result

The per-pair step is :func:`app.labelling.label_pair`; the executors are in :mod:`app.executors`.
At most ``2 x slots`` pairs are in flight, so ``kill -9`` of the driver loses at most those; the
next run puts them back (see :meth:`app.store.JobTable.start`).

Importing this module imports neither numpy nor torch (workers import them when they run a task).
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from app.errors import DiskFullError, InvalidArgument, StoreError, StorePermissionError
from app.executors import ExecutorHandle, check_engine
from app.labelling import (
    LabelTask,
    PairResult,
    check_ego_mode,
    check_preset,
    crashed_result,
    label_pair,
)
from app.store import Store

HEARTBEAT_S = 30.0
"""How often a waiting driver refreshes its job row, so other hosts see it alive."""


@dataclass
class LabelReport:
    """What one ``sfl label`` run did (``--json`` prints :meth:`to_dict`).

    total: pairs this run set out to label; done / failed: results recorded; requeued: pairs put
    back untouched (interrupted, disk full); recovered: pairs an earlier run left in flight when its
    process died, put back before this one started; left: pairs to do that ``limit`` left for a
    later run; skipped: requested pairs left alone (not
    pending, no ``--redo``); failures: ``[{"pair_id", "error"}]``; ego_flagged: pairs whose fit's
    ego motion is far from their poses' (:func:`app.labelling.ego_flag`: for review); state: the
    job's final state.
    """

    project: str
    job_id: int | None
    engine: str
    workers: int
    total: int = 0
    done: int = 0
    failed: int = 0
    requeued: int = 0
    recovered: int = 0
    left: int = 0
    skipped: list[int] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)
    ego_flagged: list[int] = field(default_factory=list)
    state: str = "done"
    seconds: float = 0.0

    @property
    def pairs_per_s(self) -> float:
        """Finished pairs (done + failed) per second of wall time."""
        return (self.done + self.failed) / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict of every field plus ``pairs_per_s``."""
        return dict(asdict(self), pairs_per_s=self.pairs_per_s)


def label_project(
    store: Store,
    *,
    preset: str | None = None,
    workers: int = 1,
    pair_ids: list[int] | None = None,
    redo: bool = False,
    engine: str = "process",
    scheduler: Any = None,
    threads: int = 1,
    executor: Executor | None = None,
    on_progress: Callable[[dict], None] | None = None,
    limit: int | None = None,
    ego_mode: str | None = None,
    next_scan: bool = True,
) -> LabelReport:
    """Label the pending pairs of ``store`` (or ``pair_ids``; ``redo`` relabels labelled ones too).

    preset: labeller preset for every pair (default: the preset each pair was imported with);
    workers: processes (``engine="process"``) or local Dask workers when no ``scheduler`` is given;
    scheduler: a Dask scheduler address or ``distributed.Client``; threads: torch threads per task;
    executor: use this ``concurrent.futures.Executor`` instead of starting one (not closed here).
    on_progress: called after each recorded result with ``{"total", "done", "failed", "pair_id",
    "ok", "error", "seconds", "elapsed"}`` (seconds: the pair's fit time; elapsed: since the run
    started, the clock of the report's ``seconds``) and once at the start with ``pair_id`` None. limit: label at most this many of
    them (the lowest ids first); the report's ``left`` counts the rest. ego_mode: ``estimate``,
    ``poses`` or ``poses-init`` (None: the preset's, ``poses-init``); a pair without poses is
    estimated whatever the mode (:func:`app.labelling.label_pair`). next_scan: give each pair the
    scan after its target when the store has it (a sequence's next frame), against which slow
    movers are looked for (about 2 s more per pair); False labels from the pair alone.

    A failed pair is recorded and the batch goes on. Disk-full or permission failures stop the
    run (raised as :class:`DiskFullError` / :class:`StorePermissionError` after the pairs in flight
    are put back); so does Ctrl-C (``KeyboardInterrupt`` re-raised). Raises :class:`ProjectBusy`
    when another label run on this project is alive.
    """
    t0 = time.perf_counter()
    if preset is not None:
        check_preset(preset)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InvalidArgument(f"--threads must be a positive integer, got {threads!r}")
    check_engine(engine)
    check_ego_mode(ego_mode)
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise InvalidArgument(f"--limit must be a positive integer, got {limit!r}")
    params = {"preset": preset, "workers": workers, "pairs": pair_ids, "redo": redo, "engine": engine, "limit": limit,
              "ego_mode": ego_mode, "next_scan": bool(next_scan), "scheduler": scheduler if isinstance(scheduler, str) else None, "threads": threads}
    report = LabelReport(project=store.name, job_id=None, engine=engine, workers=workers)
    job = store.jobs.start("label", params)
    report.job_id = job_id = job["id"]
    report.recovered = int(job.get("recovered", 0))
    try:
        todo, report.skipped = store.pairs.to_label(pair_ids=pair_ids, redo=redo)
        if limit is not None:
            todo, report.left = todo[:max(0, int(limit))], max(0, len(todo) - int(limit))
        report.total = len(todo)
        store.jobs.update(job_id, total=report.total)
        if not todo:
            store.jobs.finish(job_id, "done", "nothing to label")
            return report
        handle = ExecutorHandle(engine, min(workers, len(todo)) if scheduler is None else workers,
                                scheduler=scheduler, threads=threads, executor=executor)
        report.workers = handle.slots
        clean = False
        try:
            _drive(store, handle, job_id, todo, preset, threads, report, on_progress, ego_mode, t0=t0,
                   next_scan=next_scan)
            clean = True
        finally:
            handle.close(wait=clean)
    except BaseException as exc:
        if store.jobs.get(job_id)["state"] == "running":
            state = "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed"
            store.jobs.finish(job_id, state, f"{type(exc).__name__}: {exc}")
        raise
    finally:
        report.seconds = time.perf_counter() - t0
    if on_progress is not None:
        # The last word on the clock the summary uses (after the workers are shut down).
        on_progress({"total": report.total, "done": report.done, "failed": report.failed, "pair_id": None,
                     "ok": None, "error": None, "seconds": None, "elapsed": report.seconds})
    return report


def _drive(store: Store, handle: ExecutorHandle, job_id: int, todo: list[int], preset: str | None,
           threads: int, report: LabelReport, on_progress, ego_mode: str | None = None, *,
           t0: float | None = None, next_scan: bool = True) -> None:
    t0 = time.perf_counter() if t0 is None else t0

    def progress(pair_id=None, ok=None, error=None, seconds=None):
        if on_progress is not None:
            # elapsed: the run's own clock (the report's ``seconds`` when it ends), so a progress bar's
            # rate and the summary's pairs/s are one figure; seconds: the pair's fit time.
            on_progress({"total": report.total, "done": report.done, "failed": report.failed,
                         "pair_id": pair_id, "ok": ok, "error": error, "seconds": seconds,
                         "elapsed": time.perf_counter() - t0})

    queue = deque(todo)
    inflight: dict[Future, tuple[int, int]] = {}
    stop: StoreError | None = None
    stopping = False
    last_beat = time.monotonic()
    progress()
    try:
        while queue or inflight:
            if not stopping and store.jobs.cancel_requested(job_id):
                stopping = True
                report.state = "cancelled"
            while queue and not stopping and len(inflight) < 2 * handle.slots:
                pid = queue.popleft()
                source = store.pairs.source(pid)
                fit = store.fits.begin(pid, job_id=job_id, preset=preset or source.preset)
                task = LabelTask.for_fit(store, fit, source, threads=threads, ego_mode=ego_mode, next_scan=next_scan)
                inflight[_submit(handle, task)] = (pid, fit["id"])
            if not inflight:
                break
            finished, _ = wait(list(inflight), timeout=HEARTBEAT_S, return_when=FIRST_COMPLETED)
            if time.monotonic() - last_beat > HEARTBEAT_S:
                store.jobs.update(job_id)
                last_beat = time.monotonic()
            broken = False
            for fut in finished:
                pid, fid = inflight.pop(fut)
                res = _result(fut, pid, fid)
                broken |= res.error_kind == "crash"
                if res.error_kind in ("disk-full", "permission"):
                    store.fits.requeue(fid, f"put back: {res.error}")
                    report.requeued += 1
                    if stop is None:
                        stop = (DiskFullError if res.error_kind == "disk-full" else StorePermissionError)(
                            f"{res.error}; labelling stopped, pairs not done stay pending")
                    stopping = True
                    continue
                store.fits.finish(fid, res.to_dict())
                if res.ok:
                    report.done += 1
                    if res.ego_flag:
                        report.ego_flagged.append(pid)
                else:
                    report.failed += 1
                    report.failures.append({"pair_id": pid, "error": res.error})
                progress(pid, res.ok, res.error, res.seconds)
            if broken:
                handle.restart()
    except BaseException:
        for fut, (pid, fid) in inflight.items():
            fut.cancel()
            store.fits.requeue(fid, "interrupted: the labelling run was stopped")
            report.requeued += 1
        report.state = "cancelled"
        store.jobs.finish(job_id, "cancelled", "stopped before the end; rerun `sfl label` to resume")
        raise
    if stop is not None:
        report.state = "failed"
        store.jobs.finish(job_id, "failed", str(stop))
        raise stop
    store.jobs.finish(job_id, report.state, f"{report.done} labelled, {report.failed} failed")


def _submit(handle: ExecutorHandle, task: LabelTask) -> Future:
    try:
        return handle.executor.submit(label_pair, task)
    except BrokenProcessPool:
        handle.restart()
        return handle.executor.submit(label_pair, task)


def _result(fut: Future, pair_id: int, fit_id: int) -> PairResult:
    try:
        return fut.result()
    except BrokenProcessPool:
        message = ("a worker process died while this pair was in flight (crash or out of memory); "
                   "rerun `sfl label` to retry")
    except Exception as exc:  # the executor itself failed (e.g. a Dask worker was lost)
        message = f"the executor lost this task ({type(exc).__name__}: {exc}); rerun `sfl label` to retry"
    return crashed_result(pair_id, fit_id, message)
