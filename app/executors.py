"""Where labelling tasks run: standard ``concurrent.futures`` executors behind one handle.

- ``process``: a local process pool (spawned workers, one torch thread each by default);
- ``dask``: a Dask cluster through ``Client.get_executor()`` (``--scheduler tcp://HOST:8786``, or a
  local cluster of single-threaded workers; scans and the project on a shared filesystem);
- ``inline``: in the calling process, at submit time (debugging, tests).

Importing this module imports neither numpy nor torch.
"""

from __future__ import annotations

import os
from concurrent.futures import Executor, Future
from contextlib import contextmanager
from typing import Any, Iterator

from app.errors import ExecutorError, InvalidArgument

ENGINES: tuple[str, ...] = ("process", "dask", "inline")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else :class:`~app.errors.InvalidArgument`."""
    if engine not in ENGINES:
        raise InvalidArgument(f"unknown engine {engine!r}; choose from {', '.join(ENGINES)}")
    return engine


def _init_worker(threads: int) -> None:
    """Process-pool initializer: one torch thread per worker by default."""
    from app.labelling import set_torch_threads

    for var in _THREAD_VARS:
        os.environ[var] = str(threads)
    set_torch_threads(threads)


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
        check_engine(engine)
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
            for var in _THREAD_VARS:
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
