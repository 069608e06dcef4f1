"""The viewer's threads: a debouncer for slider previews, and :class:`LiveSession`, which streams
an optimisation to the view at a bounded rate."""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from .server import Viewer

log = logging.getLogger("sfl.web")


class Debouncer:
    """Runs a keyed call in its own thread once ``delay`` seconds have passed without a new trigger
    of the same key (one thread for every view's slider preview)."""

    def __init__(self, delay: float) -> None:
        self.delay = delay
        self._cond = threading.Condition()
        self._due: dict[str, tuple[float, Callable[[], None]]] = {}
        self._stopped = False
        self._thread = threading.Thread(target=self._loop, name="sfl-viewer-debounce", daemon=True)
        self._thread.start()

    def trigger(self, key: str, fn: Callable[[], None]) -> None:
        """Call ``fn`` once key ``key`` has been quiet for the delay (a later trigger replaces it)."""
        with self._cond:
            self._due[key] = (time.monotonic() + self.delay, fn)
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=2.0)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._stopped:
                    now = time.monotonic()
                    ready = [k for k, (due, _) in self._due.items() if due <= now]
                    if ready:
                        break
                    first = min((due for due, _ in self._due.values()), default=None)
                    self._cond.wait(None if first is None else max(0.0, first - now))
                if self._stopped:
                    return
                calls = [self._due.pop(k)[1] for k in ready]
            for fn in calls:
                try:
                    fn()
                except Exception:  # a failed redraw must not stop later ones
                    log.exception("viewer preview failed")


class LiveSession:
    """Streams an optimisation of pair ``pair`` (project, pair id) to every view of that pair:
    :meth:`push` takes every optimiser step (cheap, in the optimiser's thread); a drawing thread
    sends the latest one at most ``rate_hz`` times a second (boxes, P_M colours, warped sample,
    loss curve, progress). A view opened while the optimisation runs joins the stream."""

    def __init__(self, viewer: "Viewer", rate_hz: float, total: int | None, pair: tuple[str, int]) -> None:
        self.viewer = viewer
        self.pair = pair
        self.period = 1.0 / rate_hz
        self.total = total
        self.iterations: list[float] = []
        self.losses: list[float] = []
        self.draws: list[float] = []
        self._latest: dict | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="sfl-viewer-live", daemon=True)
        self._thread.start()

    def push(self, step: dict) -> None:
        """Record one optimiser step (``iteration, loss, ego_T, boxes (K,7), motion_prob (K,), warped (n,3)``)."""
        with self._cond:
            self.iterations.append(float(step["iteration"]))
            self.losses.append(float(step["loss"]))
            self._latest = step
            self._cond.notify()

    def rate(self) -> float:
        """Scene updates per second so far (0 before the second one)."""
        d = self.draws
        return (len(d) - 1) / (d[-1] - d[0]) if len(d) > 1 and d[-1] > d[0] else 0.0

    def close(self, message: str = "optimisation finished") -> None:
        """Draw the last step, stop, and show ``message`` under the loss curve."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=5.0)
        for view in self.viewer.views_of(*self.pair):
            view.end_live(message)

    def _loop(self) -> None:
        last = 0.0
        while True:
            with self._cond:
                while self._latest is None and not self._closed:
                    self._cond.wait()
                if self._latest is None and self._closed:
                    return
                wait = last + self.period - time.monotonic()
                if wait > 0 and not self._closed:
                    self._cond.wait(wait)
                    continue
                step, self._latest = self._latest, None
                its, losses = np.array(self.iterations), np.array(self.losses)
            try:
                for view in self.viewer.views_of(*self.pair):
                    view.draw_live(step, its, losses, self.total)
            except Exception:
                log.exception("live view update failed")
            last = time.monotonic()
            self.draws.append(last)
