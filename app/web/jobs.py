"""Background jobs started from the web tool: threads in the server process, state in the store.

Three kinds, each a row in the project's ``jobs`` table (so the browser finds them again after a
reload, and ``sfl status`` sees them):

- ``label`` ("auto-label pending"): :func:`app.batch.label_project` on a process pool (or inline).
- ``optimise`` (one pair, "Re-optimise"): :func:`optimise_pair` in this process (the labelling
  step :func:`app.labelling.label_pair`), streaming boxes, motion probabilities and the warped
  cloud to the 3D viewer through the optimiser's ``on_step`` hook. Recorded as a ``label`` job of one pair with ``params.task = "optimise"``, so it is
  exclusive with batch runs on the same project.
- ``export`` ("export approved"): :func:`app.export.export_project` into ``PROJECT/exports/NAME``.

Cancel sets the store's ``cancel_requested`` flag (batch runs poll it) and this server's own event
(the optimiser and the exporter check it at each step and stop with :class:`JobCancelled`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from app.errors import (
    ConflictError,
    ExportError,
    InvalidArgument,
    JobCancelled,
    StoreError,
)
from app.labelling import LabelTask, check_ego_mode, check_preset, label_pair
from app.store import PairFilter, Store

if TYPE_CHECKING:
    from app.export import ExportOptions

    from .state import WebState

log = logging.getLogger("sfl.web")

EXPORTS_DIR = "exports"
"""Folder inside a project where exports started from the web tool are written."""
HEARTBEAT_S = 1.0
"""How often a live optimisation writes its iteration to the job row."""
LIVE_STEP_EVERY = 2
"""Optimiser iterations between two observer calls of a web optimisation (the viewer draws the
latest at its own rate)."""


def optimise_pair(
    store: Store,
    pair_id: int,
    *,
    preset: str | None = None,
    iterations: int | None = None,
    on_step: Callable[[dict], None] | None = None,
    step_every: int = LIVE_STEP_EVERY,
    on_job: Callable[[dict], None] | None = None,
    ego_mode: str | None = None,
) -> dict:
    """Fit pair ``pair_id`` again in this process and make the result its current fit.

    preset: labeller preset (default: the pair's); iterations: override of the optimiser's
    iteration count; on_step / step_every: the optimiser's observer (see
    :func:`sfl_core.pipeline.estimate`), which may raise :class:`JobCancelled` to stop;
    on_job: called with the job row as soon as it exists. ego_mode: ``estimate``, ``poses`` or
    ``poses-init`` (None: the preset's, ``poses-init``).
    Recorded as a ``label`` job of one pair (``params.task = "optimise"``); raises
    :class:`ProjectBusy` while another label run is alive, :class:`ConflictError` when the pair
    is being labelled. Returns the new fit row (state ``ok`` or ``failed``).
    """
    source = store.pairs.source(pair_id)
    preset = check_preset(preset or source.preset)
    check_ego_mode(ego_mode)
    job = store.jobs.start("label", {"task": "optimise", "pairs": [int(pair_id)], "preset": preset,
                                     "iterations": iterations, "redo": True, "engine": "web", "ego_mode": ego_mode})
    try:
        store.jobs.update(job["id"], total=1, message="starting")
        if on_job is not None:
            on_job(job)
        fit_row = store.fits.begin(pair_id, job_id=job["id"], preset=preset)
        task = LabelTask.for_fit(store, fit_row, source, iterations=iterations, threads=None, ego_mode=ego_mode)
        result = label_pair(task, on_step=on_step, step_every=step_every).to_dict()
        store.fits.finish(fit_row["id"], result)
    except JobCancelled:
        store.jobs.finish(job["id"], "cancelled", "cancelled from the web tool; the pair keeps its earlier fit")
        raise
    except BaseException as exc:
        store.jobs.finish(job["id"], "failed", f"{type(exc).__name__}: {exc}")
        raise
    store.jobs.finish(job["id"], "done" if result["ok"] else "failed",
                      "re-optimised" if result["ok"] else result["error"])
    return store.fits.get(fit_row["id"])


@dataclass
class _Run:
    """One job this server runs: its thread, cancel event and live figures."""

    root: Path
    task: str
    pair_id: int | None = None
    job_id: int | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    finished: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None
    live: dict = field(default_factory=dict)
    thread: threading.Thread | None = None
    before: int = 0


class WebJobs:
    """Starts, describes and cancels the web tool's background jobs (module docstring)."""

    def __init__(self, state: "WebState") -> None:
        self.state = state
        self._lock = threading.Lock()
        self._runs: dict[tuple[str, int], _Run] = {}
        self._pending: list[_Run] = []
        self._spawn_lock = threading.Lock()

    # Starting.

    def _key(self, root: Path, job_id: int) -> tuple[str, int]:
        return (str(Path(root).resolve()), int(job_id))

    def _spawn(self, project: str, task: str, store_kind: str, body: Callable[[_Run], Any], *,
               pair_id: int | None = None) -> dict:
        """Run ``body`` in a thread and return its job row once the job is recorded."""
        root = self.state.projects.path(project)
        with self._spawn_lock:  # one start at a time, so the job row found below is this one's
            return self._spawn_locked(project, root, task, store_kind, body, pair_id)

    def _spawn_locked(self, project: str, root: Path, task: str, store_kind: str, body, pair_id) -> dict:
        with Store.open(root) as store:
            before = store.jobs.newest_id()
        run = _Run(root=root, task=task, pair_id=pair_id, before=before)

        def main() -> None:
            try:
                body(run)
            except JobCancelled:
                pass
            except (StoreError, ValueError, OSError) as exc:
                run.error = exc
                log.warning("%s job on %s stopped: %s", task, project, exc)
            except BaseException as exc:  # a job must never take the server down
                run.error = exc
                log.exception("%s job on %s failed", task, project)
            finally:
                run.finished.set()

        run.thread = threading.Thread(target=main, name=f"sfl-{task}-{project}", daemon=True)
        with self._lock:
            self._pending.append(run)
        run.thread.start()
        try:
            with Store.open(root) as store:
                deadline = time.monotonic() + 30.0
                while True:
                    job_id = run.job_id or store.jobs.started_after(before, store_kind)
                    if job_id is not None:
                        run.job_id = job_id
                        with self._lock:
                            self._runs[self._key(root, job_id)] = run
                        return self.describe(store, store.jobs.get(job_id))
                    if run.finished.is_set():
                        raise run.error or StoreError(f"the {task} job ended before it was recorded")
                    if time.monotonic() > deadline:
                        raise StoreError(f"the {task} job did not start within 30 s")
                    time.sleep(0.01)
        finally:
            with self._lock:
                self._pending.remove(run)

    def start_label(self, project: str, *, preset: str | None = None, pair_ids: list[int] | None = None,
                    redo: bool = False, limit: int | None = None, ego_mode: str | None = None) -> dict:
        """Start "auto-label pending" (or the given pairs) on project ``project``; its job row.
        ego_mode: as ``sfl label --ego`` (None: ``poses-init``)."""
        from app.batch import label_project

        if preset is not None:
            check_preset(preset)
        check_ego_mode(ego_mode)
        s = self.state.settings
        with self.state.open_store(project) as store:
            todo, _ = store.pairs.to_label(pair_ids=pair_ids, redo=redo)
        todo = todo if limit is None else todo[:limit]

        def body(run: _Run) -> None:
            with Store.open(run.root) as store:
                label_project(store, preset=preset, workers=max(1, min(s.label_workers, len(todo) or 1)),
                              pair_ids=pair_ids, redo=redo, engine=s.label_engine, limit=limit, ego_mode=ego_mode)

        return self._spawn(project, "label", "label", body)

    def start_optimise(self, project: str, pair_id: int, *, preset: str | None = None,
                       iterations: int | None = None, stream: bool = True, ego_mode: str | None = None) -> dict:
        """Start re-optimising one pair, streamed to every open 3D view of that pair; its job row.
        ego_mode: as ``sfl label --ego`` (None: ``poses-init``)."""
        check_ego_mode(ego_mode)
        with self.state.open_store(project) as store:
            row = store.pairs.get(pair_id)
            if row["status"] == "labelling":
                raise ConflictError(f"pair {pair_id} is being labelled right now; wait for that run to finish")
        total = iterations or _preset_iterations(preset or row["preset"])
        viewer = self.state.viewer

        def body(run: _Run) -> None:
            with Store.open(run.root) as store:
                session = None
                if stream and viewer is not None:
                    session = viewer.live_session(project, pair_id, total_iterations=total)
                last_beat = [0.0]
                run.live.update(iteration=0, iterations=total, loss=None, updates_per_s=0.0)

                def on_job(job: dict) -> None:
                    run.job_id = job["id"]

                def on_step(step: dict) -> None:
                    it = int(step["iteration"])
                    run.live.update(iteration=it, loss=float(step["loss"]))
                    if session is not None:
                        session.push(step)
                        run.live["updates_per_s"] = session.rate()
                    if run.cancel.is_set():
                        raise JobCancelled()
                    now = time.monotonic()
                    if now - last_beat[0] > HEARTBEAT_S and run.job_id is not None:
                        last_beat[0] = now
                        store.jobs.update(run.job_id, message=f"iteration {it + 1}" + (f"/{total}" if total else "")
                                         + f", loss {float(step['loss']):.4g}")

                message = "optimisation stopped"
                try:
                    fit = optimise_pair(store, pair_id, preset=preset, iterations=iterations, on_step=on_step,
                                        on_job=on_job, ego_mode=ego_mode)
                    run.live["fit_id"] = fit["id"]
                    message = (f"done: fit {fit['id']}, quality {fit['quality']:.3f} m" if fit["state"] == "ok"
                               and fit["quality"] is not None else f"fit {fit['id']} {fit['state']}: {fit['error'] or ''}")
                except JobCancelled:
                    message = "cancelled; the pair keeps its earlier fit"
                    raise
                finally:
                    if session is not None:
                        run.live["updates_per_s"] = session.rate()
                        run.live["updates"] = len(session.draws)
                        session.close(message)
                self.state.refresh_views(project, pair_id, message=message)

        return self._spawn(project, "optimise", "label", body, pair_id=pair_id)

    def reoptimise_from_viewer(self, project: str, pair_id: int) -> dict:
        """The viewer's "Re-optimise" button: :meth:`start_optimise` with the pair's preset."""
        return self.start_optimise(project, pair_id)

    def start_export(self, project: str, name: str, options: "ExportOptions", *, overwrite: bool = False) -> dict:
        """Start exporting into ``PROJECT/exports/NAME``; its job row. The folder name is checked like
        a project name (no path separators, no ``..``)."""
        from app.export import export_project
        from app.projects import check_project_name, inside_project

        try:
            check_project_name(name)
        except InvalidArgument:
            raise InvalidArgument(
                f"invalid export name {name!r}: use 1-100 letters, digits, '.', '_' or '-', starting with a letter or digit"
            ) from None
        root = self.state.projects.path(project)
        out = inside_project(root, Path(EXPORTS_DIR) / name)
        statuses = ["accepted"] if options.approved_only else ["labelled", "accepted"]
        with Store.open(root) as store:
            if store.pairs.count(PairFilter(status=statuses)) == 0:
                which = "accepted" if options.approved_only else "labelled or accepted"
                raise ConflictError(f"project {store.name} has no {which} pairs to export"
                                    + (" (accept some first)" if options.approved_only else ""))
        if out.exists() and not overwrite:
            raise ExportError(f"export {name!r} already exists in {out.parent}; choose another name or overwrite it")
        with self._lock:
            busy = [r for r in list(self._runs.values()) + self._pending
                    if r.task == "export" and r.root.resolve() == root.resolve() and not r.finished.is_set()]
        if busy:
            raise ConflictError(f"an export of project {project} is already running from this server; wait for it")

        def body(run: _Run) -> None:
            with Store.open(run.root) as store:
                def progress(event: dict) -> None:
                    if run.job_id is None:
                        run.job_id = store.jobs.started_after(run.before, "export")
                    run.live.update(done=event["done"], total=event["total"])
                    if run.job_id is not None:
                        store.jobs.update(run.job_id, done=event["done"])
                        if run.cancel.is_set() or store.jobs.cancel_requested(run.job_id):
                            raise JobCancelled()

                report = export_project(store, out, options, overwrite=overwrite, on_progress=progress)
                run.live.update(export_id=report.export_id, path=report.path, n_samples=report.n_samples)
                if run.job_id is not None:
                    store.jobs.update(run.job_id, done=report.n_pairs)

        return self._spawn(project, "export", "export", body)

    # Reading and cancelling.

    def describe(self, store: Store, job: dict) -> dict:
        """A job row with what the page shows: ``task`` (label / optimise / export), ``progress``
        (0-1), ``live`` (figures of a job this server runs: iteration, loss, updates_per_s, ...),
        ``error`` (why this server's thread stopped, if it did). A job whose row is done while this
        server's thread for it still runs (it shows the new fit in the 3D view after the row is
        finished) reads ``running`` until that thread ends."""
        out = dict(job)
        params = job.get("params") or {}
        out["task"] = params.get("task") or job["kind"]
        with self._lock:
            run = self._runs.get(self._key(store.root, job["id"]))
        live = dict(run.live) if run is not None else None
        if run is not None and job["state"] == "done" and not run.finished.is_set():
            # The row is finished but this server's thread still has work to do after it (showing
            # the new fit in the 3D view): the job is not done for whoever polls it until then.
            job = {**job, "state": "running"}
            out["state"] = "running"
        total = job["total"] or 0
        if job["state"] != "running":
            progress = 1.0 if job["state"] == "done" else (job["done"] + job["failed"]) / total if total else 0.0
        elif out["task"] == "optimise" and live and live.get("iterations"):
            progress = min(1.0, (live.get("iteration", 0) + 1) / live["iterations"])
        else:
            progress = (job["done"] + job["failed"]) / total if total else 0.0
        out["progress"] = float(progress)
        out["live"] = live
        out["error"] = None if run is None or run.error is None else str(run.error)
        return out

    def cancel(self, store: Store, job_id: int) -> dict:
        """Ask job ``job_id`` to stop (:class:`ConflictError` when it is not running); its row."""
        job = store.jobs.get(job_id)
        if job["state"] != "running":
            raise ConflictError(f"job {job_id} is not running (it is {job['state']})")
        store.jobs.request_cancel(job_id)
        with self._lock:
            run = self._runs.get(self._key(store.root, job_id))
        if run is not None:
            run.cancel.set()
        return self.describe(store, store.jobs.get(job_id))

    def wait(self, root: Path, job_id: int, timeout: float = 60.0) -> bool:
        """Wait until this server's thread for job ``job_id`` has ended; False on timeout."""
        with self._lock:
            run = self._runs.get(self._key(root, job_id))
        return True if run is None else run.finished.wait(timeout)

    def shutdown(self, timeout: float = 10.0) -> None:
        """Cancel every job this server runs and wait up to ``timeout`` seconds for them."""
        with self._lock:
            runs = list(self._runs.values()) + list(self._pending)
        for run in runs:
            if not run.finished.is_set():
                run.cancel.set()
                if run.job_id is not None:
                    try:
                        with Store.open(run.root) as store:
                            store.jobs.request_cancel(run.job_id)
                    except StoreError:
                        pass
        deadline = time.monotonic() + timeout
        for run in runs:
            run.finished.wait(max(0.0, deadline - time.monotonic()))


def _preset_iterations(preset: str) -> int | None:
    from sfl_core.labeller.config import LABELLER_PRESETS

    cfg = LABELLER_PRESETS.get(preset)
    return None if cfg is None else int(cfg.optimize.iterations)
