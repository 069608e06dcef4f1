"""``sfl label``: auto-label many pairs in parallel, recording every result in the project store.

    driver (this process, the only SQLite writer)            workers (processes or Dask)
    pairs_to_label -> begin_fit -> submit(run_pair_task) --> read scans, fit, write fit file
    finish_fit (or requeue) <------------ PairResult <------ quality + EPE, small result

:func:`run_pair_task` is the one per-pair task: it reads its scans, verifies their checksums,
fits (:func:`sfl_core.pipeline.estimate`), scores the fit (:func:`sfl_core.quality.label_quality`,
EPE against ground truth when the pair has it), writes the fit file atomically and returns a small
:class:`PairResult`. It never raises: failures come back as results with a one-sentence error.
Running it twice for the same fit id writes the same files in the same place (idempotent).

Executors are standard ``concurrent.futures`` ones: a process pool (one torch thread per process,
the default), a Dask cluster through ``Client.get_executor()`` (``--engine dask --scheduler
tcp://HOST:8786``; scans and the project on a shared filesystem), or ``inline`` (in the driver,
for debugging). At most ``2 x slots`` pairs are in flight, so ``kill -9`` of the driver loses at
most those; the next run puts them back (see :meth:`app.store.Store.start_job`).

Importing this module imports neither numpy nor torch (workers import them when they run a task).
"""

from __future__ import annotations

import errno
import os
import socket
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from app.store import Store
from app.store.errors import DiskFullError, FileChanged, InvalidArgument, StoreError, StorePermissionError

ENGINES: tuple[str, ...] = ("process", "dask", "inline")
HEARTBEAT_S = 30.0
"""How often a waiting driver refreshes its job row, so other hosts see it alive."""


class ExecutorError(StoreError):
    """The executor could not be started (e.g. the Dask scheduler is unreachable)."""


def labeller_preset_names() -> list[str]:
    """Names of the labeller presets (imports the labeller, hence torch)."""
    from sfl_core.labeller.config import LABELLER_PRESETS

    return list(LABELLER_PRESETS)


@dataclass(frozen=True)
class FrameInput:
    """One scan file of a task: absolute ``path``, ``key`` ('' or pc1/pc2 in a pair file), scan or
    pair ``format``, and the ``checksum`` recorded at import."""

    path: str
    key: str
    format: str
    checksum: str


@dataclass(frozen=True)
class PairTask:
    """Everything one labelling task needs (picklable; every path absolute).

    pair_id / fit_id: store ids; name: the pair's name; kind: ``"pair-file"`` (read ``pair_path``
    with adapter ``pair_format``) or ``"frames"`` (read the two scan files of ``frames``);
    preset: labeller preset; fit_path / ground_path: where the fit (``.npz`` + ``.json``) and the
    fitted ground mask of the source scan (``ground1 (N,) bool``) are written; threads: torch
    threads; verify: check the scans' checksums first.
    """

    pair_id: int
    fit_id: int
    name: str
    kind: str
    pair_path: str | None
    pair_format: str | None
    frames: tuple[FrameInput, FrameInput]
    preset: str
    fit_path: str
    ground_path: str
    threads: int = 1
    verify: bool = True


@dataclass(frozen=True)
class PairResult:
    """What a task returns to the driver (small: no arrays).

    ok / error / error_kind: success, or a one-sentence reason and its kind (``input`` unreadable
    or missing scans, ``fit`` the labeller refused the pair, ``disk-full``, ``permission``,
    ``crash`` the worker died, ``internal`` anything else; ``error_detail`` holds the traceback).
    Figures: ``final_loss``, ``quality`` / ``outlier_share`` (:mod:`sfl_core.quality`, metres /
    fraction), ``n_boxes``, ``n_kept``, ``n_dynamic`` (rows moved by a box), ``epe3d`` and
    ``metrics`` (:func:`sfl_core.metrics.scene_flow_metrics` on the evaluation mask) when the pair
    has ground truth, ``config`` (the labeller config dict), ``checksum`` of the fit file,
    ``seconds``, ``worker`` (host:pid), ``software_version``.
    """

    pair_id: int
    fit_id: int
    ok: bool
    error: str | None = None
    error_kind: str | None = None
    error_detail: str | None = None
    config: dict | None = None
    checksum: str | None = None
    final_loss: float | None = None
    quality: float | None = None
    outlier_share: float | None = None
    n_boxes: int | None = None
    n_kept: int | None = None
    n_dynamic: int | None = None
    epe3d: float | None = None
    metrics: dict | None = None
    seconds: float = 0.0
    worker: str = ""
    software_version: str = ""

    def to_dict(self) -> dict:
        """Plain dict of every field (what :meth:`app.store.Store.finish_fit` reads)."""
        return asdict(self)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def set_torch_threads(threads: int) -> None:
    """Limit torch (and the BLAS / OpenMP pools it uses) to ``threads`` threads in this process."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:
        pass  # Only allowed before the first parallel op; later calls keep the current pool.


def _init_worker(threads: int) -> None:
    """Process-pool initializer: one torch thread per worker by default."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    set_torch_threads(threads)


def load_task_pair(task: PairTask):
    """Read the pair of ``task`` as a lidar-frame :class:`sfl_core.types.ScanPair` (see :func:`load_inputs`)."""
    return load_inputs(task.kind, task.name, task.pair_path, task.pair_format, task.frames, verify=task.verify)


def load_inputs(kind: str, name: str, pair_path: str | None, pair_format: str | None,
                frames: tuple[FrameInput, FrameInput], *, verify: bool = True):
    """Read a registered pair: a pair file (``kind="pair-file"``) or two scan files (``"frames"``).

    Raises ``FileNotFoundError`` for a missing file, :class:`FileChanged` when a file's checksum
    differs from the one recorded at import (``verify``), ``ValueError`` for an unreadable one.
    """
    from app.importer import checksum as _checksum
    from sfl_core.errors import ScanFormatError
    from sfl_core.io import load_pair, load_scan
    from sfl_core.types import ScanPair

    paths = [pair_path] if kind == "pair-file" else [f.path for f in frames]
    for path, frame in zip(paths, frames):
        if not os.path.exists(path):
            raise FileNotFoundError(f"scan file {path} is missing (moved or deleted since it was imported)")
        if verify and _checksum(path) != frame.checksum:
            raise FileChanged(f"{path} changed since it was imported (checksum differs); run `sfl import` again")
    def read(path, fn):
        try:
            return fn()
        except (ValueError, OSError):
            raise
        except Exception as exc:  # readers raise zipfile / EOF errors too on truncated files
            raise ScanFormatError(path, f"is unreadable ({type(exc).__name__}: {exc})") from None

    if kind == "pair-file":
        fmt = pair_format if pair_format not in (None, "unknown") else "auto"
        return read(pair_path, lambda: load_pair(pair_path, format=fmt))
    f1, f2 = frames
    scan1 = read(f1.path, lambda: load_scan(f1.path, format=f1.format))
    scan2 = read(f2.path, lambda: load_scan(f2.path, format=f2.format))
    return ScanPair.from_scans(scan1, scan2, name=name)


def inputs_from_store(inputs: dict) -> tuple[FrameInput, FrameInput]:
    """The two :class:`FrameInput` of a :meth:`app.store.Store.pair_inputs` dict."""
    return tuple(FrameInput(f["path"], f["key"], f["format"], f["checksum"]) for f in inputs["frames"])


def write_fit_files(fit, ground1, fit_path, ground_path) -> str:
    """Write a fit (``.npz`` + ``.json``) and its ground mask ``ground1 (N,) bool`` atomically
    (temporary names, then renames); return the fit file's checksum. Safe across processes and
    threads (the temporary names carry both ids). Used by batch labelling and the web jobs."""
    import threading

    import numpy as np

    from app.importer import file_checksum
    from sfl_core.labeller.fit import save_fit

    out, ground_path = Path(fit_path), Path(ground_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tag = f"tmp-{os.getpid()}-{threading.get_ident()}"
    tmp = out.with_name(f"{out.stem}.{tag}.npz")
    tmp_ground = out.with_name(f"{out.stem}.{tag}.ground.npz")
    try:
        save_fit(tmp, fit)
        np.savez_compressed(tmp_ground, ground1=np.asarray(ground1, dtype=bool))
        os.replace(tmp_ground, ground_path)
        os.replace(tmp.with_suffix(".json"), out.with_suffix(".json"))
        os.replace(tmp, out)
    finally:
        for p in (tmp, tmp.with_suffix(".json"), tmp_ground):
            if p.exists():
                p.unlink()
    return file_checksum(out)



def _fit_metrics(pair, fit) -> dict | None:
    """Scene-flow metrics of the fit's flow against the pair's ground truth (None without GT)."""
    if not pair.has_gt:
        return None
    from sfl_core.metrics import evaluation_mask, scene_flow_metrics

    mask = evaluation_mask(pair.pc1, ground=pair.ground1)
    classes = pair.classes if pair.dynamic is not None else None
    return scene_flow_metrics(fit.flow, pair.flow, mask=mask, dynamic=pair.dynamic, classes=classes)


def run_pair_task(task: PairTask) -> PairResult:
    """Label one pair (module docstring); never raises for a bad pair, returns a failed result."""
    t0 = time.perf_counter()
    stage = "input"
    config = None
    try:
        set_torch_threads(task.threads)
        pair = load_task_pair(task)
        stage = "fit"
        from sfl_core.labeller.config import resolve_labeller_config
        from sfl_core.pipeline import estimate
        from sfl_core.preprocess import preprocess
        from sfl_core.quality import label_quality

        cfg = resolve_labeller_config(task.preset)
        config = cfg.to_dict()
        prepared = preprocess(pair, cfg.preprocess)
        fit = estimate(pair, cfg, prepared=prepared)
        report = label_quality(pair.pc1, fit, pair.pc2, ground=prepared.ground1)
        metrics = _fit_metrics(pair, fit)
        stage = "write"
        digest = write_fit_files(fit, prepared.ground1, task.fit_path, task.ground_path)
    except Exception as exc:  # every failure becomes a recorded result; the batch goes on
        kind, message = _classify(exc, stage, task)
        return PairResult(
            pair_id=task.pair_id, fit_id=task.fit_id, ok=False, error=message, error_kind=kind,
            error_detail=traceback.format_exc(limit=8), config=config, seconds=time.perf_counter() - t0,
            worker=_worker_name(), software_version=_version(),
        )
    return PairResult(
        pair_id=task.pair_id, fit_id=task.fit_id, ok=True, config=config, checksum=digest,
        final_loss=_finite(fit.final_loss), quality=_finite(report.quality), outlier_share=_finite(report.outlier_share),
        n_boxes=int(len(fit.boxes)), n_kept=fit.n_kept, n_dynamic=int(fit.dynamic.sum()),
        epe3d=_finite(metrics["epe3d"]) if metrics else None,
        metrics={k: _finite(v) for k, v in metrics.items()} if metrics else None,
        seconds=time.perf_counter() - t0, worker=_worker_name(), software_version=_version(),
    )


def _finite(x) -> float | None:
    import math

    return float(x) if x is not None and math.isfinite(float(x)) else None


def _version() -> str:
    from app.store import software_version

    return software_version()


def _classify(exc: Exception, stage: str, task: PairTask) -> tuple[str, str]:
    """``(error_kind, one-sentence message)`` of a task failure."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
        return "disk-full", f"disk full while writing the fit of pair {task.pair_id} to {Path(task.fit_path).parent}"
    if isinstance(exc, PermissionError) or (isinstance(exc, OSError) and exc.errno in (errno.EACCES, errno.EROFS)):
        where = task.fit_path if stage == "write" else (exc.filename or "a scan file")
        return "permission", f"permission denied {'writing' if stage == 'write' else 'reading'} {where}"
    if stage == "input":
        return "input", str(exc) if isinstance(exc, (ValueError, OSError)) else f"{type(exc).__name__}: {exc}"
    if stage == "fit" and isinstance(exc, ValueError):
        return "fit", f"the labeller refused the pair: {exc}"
    return "internal", f"{type(exc).__name__} while {'fitting' if stage == 'fit' else 'writing'}: {exc}"


class InlineExecutor(Executor):
    """Runs each call at submit time in this process (``--engine inline``: debugging, tests)."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            fut.set_exception(exc)
        return fut


class ExecutorHandle:
    """An executor, how many tasks it runs at once (``slots``), and how to restart and close it."""

    def __init__(self, engine: str, workers: int, *, scheduler: Any = None, threads: int = 1,
                 executor: Executor | None = None) -> None:
        if engine not in ENGINES:
            raise InvalidArgument(f"unknown engine {engine!r}; choose from {', '.join(ENGINES)}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise InvalidArgument(f"-j/--workers must be a positive integer, got {workers!r}")
        self.engine, self.workers, self.scheduler, self.threads = engine, workers, scheduler, threads
        self._client = self._cluster = None
        self._owned = executor is None
        self.executor = executor if executor is not None else self._start()
        self.slots = self._slots()

    def _start(self) -> Executor:
        if self.engine == "inline":
            return InlineExecutor()
        if self.engine == "process":
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # Workers inherit the environment when they start, before numpy or open3d load their
            # thread pools; variables the user set stay as they are.
            for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
                os.environ.setdefault(var, str(self.threads))
            return ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker, initargs=(self.threads,),
            )
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ExecutorError(f"--engine dask needs dask[distributed] installed ({exc})") from None
        try:
            if self.scheduler is None:
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                             dashboard_address=None)
                self._client = Client(self._cluster, set_as_default=False)
            elif isinstance(self.scheduler, Client):
                self._client = self.scheduler
                self._owned = False
            else:
                self._client = Client(self.scheduler, timeout="20s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler at {self.scheduler} ({exc})") from None
        return self._client.get_executor(pure=False)

    def _slots(self) -> int:
        if self.engine == "inline":
            return 1
        if self._client is not None:
            return max(1, sum(self._client.nthreads().values()))
        return self.workers

    def restart(self) -> None:
        """Replace a broken process pool with a fresh one."""
        if self.engine == "process" and self._owned:
            self.executor.shutdown(wait=False, cancel_futures=True)
            self.executor = self._start()

    def close(self, wait: bool = True) -> None:
        """Shut the executor down (pending calls cancelled; ``wait`` for running ones to end) and
        close a cluster this handle started."""
        if not self._owned:
            return
        if self.engine == "dask":
            self._client.close()
            if self._cluster is not None:
                self._cluster.close()
        else:
            self.executor.shutdown(wait=wait, cancel_futures=True)


@contextmanager
def open_executor(engine: str = "process", workers: int = 1, *, scheduler: Any = None,
                  threads: int = 1) -> Iterator[ExecutorHandle]:
    """An :class:`ExecutorHandle` for ``engine``, closed at the end of the block."""
    handle = ExecutorHandle(engine, workers, scheduler=scheduler, threads=threads)
    try:
        yield handle
    finally:
        handle.close()


@dataclass
class LabelReport:
    """What one ``sfl label`` run did (``--json`` prints :meth:`to_dict`).

    total: pairs this run set out to label; done / failed: results recorded; requeued: pairs put
    back untouched (interrupted, disk full); skipped: requested pairs left alone (not pending, no
    ``--redo``); failures: ``[{"pair_id", "error"}]``; state: the job's final state.
    """

    project: str
    job_id: int | None
    engine: str
    workers: int
    total: int = 0
    done: int = 0
    failed: int = 0
    requeued: int = 0
    skipped: list[int] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)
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
) -> LabelReport:
    """Label the pending pairs of ``store`` (or ``pair_ids``; ``redo`` relabels labelled ones too).

    preset: labeller preset for every pair (default: the preset each pair was imported with);
    workers: processes (``engine="process"``) or local Dask workers when no ``scheduler`` is given;
    scheduler: a Dask scheduler address or ``distributed.Client``; threads: torch threads per task;
    executor: use this ``concurrent.futures.Executor`` instead of starting one (not closed here).
    on_progress: called after each recorded result with ``{"total", "done", "failed", "pair_id",
    "ok", "error"}`` and once at the start with ``pair_id`` None.

    A failed pair is recorded and the batch goes on. Disk-full or permission failures stop the
    run (raised as :class:`DiskFullError` / :class:`StorePermissionError` after the pairs in flight
    are put back); so does Ctrl-C (``KeyboardInterrupt`` re-raised). Raises :class:`ProjectBusy`
    when another label run on this project is alive.
    """
    t0 = time.perf_counter()
    if preset is not None and preset not in labeller_preset_names():
        raise InvalidArgument(f"unknown labeller preset {preset!r}; choose from {', '.join(labeller_preset_names())}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InvalidArgument(f"--threads must be a positive integer, got {threads!r}")
    if engine not in ENGINES:
        raise InvalidArgument(f"unknown engine {engine!r}; choose from {', '.join(ENGINES)}")
    params = {"preset": preset, "workers": workers, "pairs": pair_ids, "redo": redo, "engine": engine,
              "scheduler": scheduler if isinstance(scheduler, str) else None, "threads": threads}
    report = LabelReport(project=store.name, job_id=None, engine=engine, workers=workers)
    job = store.start_job("label", params)
    report.job_id = job_id = job["id"]
    try:
        todo, report.skipped = store.pairs_to_label(pair_ids=pair_ids, redo=redo)
        report.total = len(todo)
        store.update_job(job_id, total=report.total)
        if not todo:
            store.finish_job(job_id, "done", "nothing to label")
            return report
        handle = ExecutorHandle(engine, min(workers, len(todo)) if scheduler is None else workers,
                                scheduler=scheduler, threads=threads, executor=executor)
        report.workers = handle.slots
        clean = False
        try:
            _drive(store, handle, job_id, todo, preset, threads, report, on_progress)
            clean = True
        finally:
            handle.close(wait=clean)
    except BaseException as exc:
        if store.get_job(job_id)["state"] == "running":
            state = "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed"
            store.finish_job(job_id, state, f"{type(exc).__name__}: {exc}")
        raise
    finally:
        report.seconds = time.perf_counter() - t0
    return report


def _drive(store: Store, handle: ExecutorHandle, job_id: int, todo: list[int], preset: str | None,
           threads: int, report: LabelReport, on_progress) -> None:
    def progress(pair_id=None, ok=None, error=None):
        if on_progress is not None:
            on_progress({"total": report.total, "done": report.done, "failed": report.failed,
                         "pair_id": pair_id, "ok": ok, "error": error})

    queue = deque(todo)
    inflight: dict[Future, tuple[int, int]] = {}
    stop: StoreError | None = None
    stopping = False
    last_beat = time.monotonic()
    progress()
    try:
        while queue or inflight:
            if not stopping and store.cancel_requested(job_id):
                stopping = True
                report.state = "cancelled"
            while queue and not stopping and len(inflight) < 2 * handle.slots:
                pid = queue.popleft()
                fit = store.begin_fit(pid, job_id=job_id, preset=preset or store.pair_inputs(pid)["preset"])
                inflight[_submit(handle, _task(store, pid, fit, threads))] = (pid, fit["id"])
            if not inflight:
                break
            finished, _ = wait(list(inflight), timeout=HEARTBEAT_S, return_when=FIRST_COMPLETED)
            if time.monotonic() - last_beat > HEARTBEAT_S:
                store.update_job(job_id)
                last_beat = time.monotonic()
            broken = False
            for fut in finished:
                pid, fid = inflight.pop(fut)
                res = _result(fut, pid, fid)
                broken |= res.error_kind == "crash"
                if res.error_kind in ("disk-full", "permission"):
                    store.requeue_fit(fid, f"put back: {res.error}")
                    report.requeued += 1
                    if stop is None:
                        stop = (DiskFullError if res.error_kind == "disk-full" else StorePermissionError)(
                            f"{res.error}; labelling stopped, pairs not done stay pending")
                    stopping = True
                    continue
                store.finish_fit(fid, res.to_dict())
                if res.ok:
                    report.done += 1
                else:
                    report.failed += 1
                    report.failures.append({"pair_id": pid, "error": res.error})
                progress(pid, res.ok, res.error)
            if broken:
                handle.restart()
    except BaseException:
        for fut, (pid, fid) in inflight.items():
            fut.cancel()
            store.requeue_fit(fid, "interrupted: the labelling run was stopped")
            report.requeued += 1
        report.state = "cancelled"
        store.finish_job(job_id, "cancelled", "stopped before the end; rerun `sfl label` to resume")
        raise
    if stop is not None:
        report.state = "failed"
        store.finish_job(job_id, "failed", str(stop))
        raise stop
    store.finish_job(job_id, report.state, f"{report.done} labelled, {report.failed} failed")


def _task(store: Store, pair_id: int, fit: dict, threads: int) -> PairTask:
    inputs = store.pair_inputs(pair_id)
    frames = inputs_from_store(inputs)
    return PairTask(
        pair_id=pair_id, fit_id=fit["id"], name=inputs["name"], kind=inputs["kind"],
        pair_path=inputs["pair_path"], pair_format=inputs["pair_format"], frames=frames, preset=fit["preset"],
        fit_path=str(store.project_file(fit["path"]).resolve()),
        ground_path=str(store.project_file(fit["ground_path"]).resolve()), threads=threads,
    )


def _submit(handle: ExecutorHandle, task: PairTask) -> Future:
    try:
        return handle.executor.submit(run_pair_task, task)
    except BrokenProcessPool:
        handle.restart()
        return handle.executor.submit(run_pair_task, task)


def _result(fut: Future, pair_id: int, fit_id: int) -> PairResult:
    try:
        return fut.result()
    except BrokenProcessPool:
        message = ("a worker process died while this pair was in flight (crash or out of memory); "
                   "rerun `sfl label` to retry")
    except Exception as exc:  # the executor itself failed (e.g. a Dask worker was lost)
        message = f"the executor lost this task ({type(exc).__name__}: {exc}); rerun `sfl label` to retry"
    return PairResult(pair_id=pair_id, fit_id=fit_id, ok=False, error=message, error_kind="crash",
                      worker="", software_version="")


@contextmanager
def progress_bar(what: str = "label", unit: str = "pairs", *, enabled: bool = True) -> Iterator[Callable[[dict], None]]:
    """A rich progress bar (count, ``unit``/s, ETA, failures) fed by ``on_progress`` events.

    Yields the callback to pass as ``on_progress`` to :func:`label_project` (events with
    ``total``, ``done`` and optionally ``failed``). Disabled, it yields a no-op.
    """
    if not enabled:
        yield lambda event: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task) -> Text:
            speed = task.finished_speed or task.speed
            return Text("-- " + unit + "/s" if speed is None else f"{speed:.2f} {unit}/s")

    columns = (TextColumn(f"[bold]{what}"), BarColumn(), MofNCompleteColumn(), RateColumn(),
               TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[failed]} failed"))
    state: dict = {}

    def update(event: dict) -> None:
        # The bar appears with the first event that has work in it, so "nothing to do" prints nothing.
        if "bar" not in state:
            if not event["total"]:
                return
            state["bar"] = Progress(*columns, transient=False)
            state["bar"].start()
            state["task"] = state["bar"].add_task(what, total=event["total"], failed=0)
        state["bar"].update(state["task"], total=event["total"], completed=event["done"] + event.get("failed", 0),
                            failed=event.get("failed", 0))

    try:
        yield update
    finally:
        if "bar" in state:
            state["bar"].stop()
