"""The command line's progress bar, fed by the ``on_progress`` events of long runs."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator


@contextmanager
def progress_bar(what: str = "label", unit: str = "pairs", *, enabled: bool = True) -> Iterator[Callable[[dict], None]]:
    """A rich progress bar (count, ``unit``/s, ETA, failures) fed by ``on_progress`` events.

    Yields the callback to pass as ``on_progress`` to :func:`app.batch.label_project` or
    :func:`app.export.export_project` (events with ``total``, ``done`` and optionally ``failed``,
    ``elapsed`` (the run's clock, which the rate is computed on, so it agrees with the summary),
    and ``pair_id`` with ``seconds``, shown as the last pair's time).
    Disabled, it yields a no-op.
    """
    if not enabled:
        yield lambda event: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class RateColumn(ProgressColumn):
        """Items over the run's own elapsed time when the events carry it (the figure the run's
        summary prints), else rich's own estimate."""

        def render(self, task) -> Text:
            elapsed = task.fields.get("elapsed")
            if elapsed:
                speed = task.completed / elapsed if task.completed else None
            else:
                speed = task.finished_speed or task.speed
            return Text("-- " + unit + "/s" if speed is None else f"{speed:.2f} {unit}/s")

    columns = (TextColumn(f"[bold]{what}"), BarColumn(), MofNCompleteColumn(), RateColumn(),
               TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[failed]} failed"),
               TextColumn("{task.fields[last]}"))
    state: dict = {}

    def update(event: dict) -> None:
        # The bar appears with the first event that has work in it, so "nothing to do" prints nothing.
        if "bar" not in state:
            if not event["total"]:
                return
            state["bar"] = Progress(*columns, transient=False)
            state["bar"].start()
            state["task"] = state["bar"].add_task(what, total=event["total"], failed=0, elapsed=None, last="")
        last = {}
        if event.get("seconds") is not None and event.get("pair_id") is not None:
            last["last"] = f"· pair {event['pair_id']} {event['seconds']:.1f} s"
        state["bar"].update(state["task"], total=event["total"], completed=event["done"] + event.get("failed", 0),
                            failed=event.get("failed", 0), elapsed=event.get("elapsed"), **last)

    try:
        yield update
    finally:
        if "bar" in state:
            state["bar"].stop()
