"""A reviewer's unsaved corrections of the fit a view shows: :class:`Draft`.

Each operation (:mod:`sfl_core.labeller.edit`) is applied to the draft's latest fit at once, so
the view redraws the warped cloud, the flow, the boxes and the quality after every change; undo
and redo step through the operations. Saving sends the whole list, in order, to
:func:`app.editing.edit_pair`, which applies it to the base revision again and records the new
revision: what is saved is exactly what the reviewer saw (the edits are deterministic).
"""

from __future__ import annotations

from typing import Any

import numpy as np

KEEP_FITS = 20
"""Fits kept for undo; stepping back further replays the operations from the base fit."""


class Draft:
    """Operations on fit ``base_fit_id`` of a pair (``base``: that fit) with undo / redo.

    pc1 / pc2: the pair's source and target scans (the edits' ``points`` and ``target``);
    tracker: the pair's :class:`~sfl_core.quality.QualityTracker`; capture: the pair's per-row
    capture times ``(time1, time2, dt)`` or None (the edits' ``capture``).
    """

    def __init__(self, base: Any, base_fit_id: int, pc1: np.ndarray, pc2: np.ndarray, tracker: Any, *,
                 capture: tuple | None = None) -> None:
        self.base, self.base_fit_id = base, int(base_fit_id)
        self.pc1, self.pc2, self.tracker, self.capture = pc1, pc2, tracker, capture
        self._ops: list[dict] = []
        self._fits: list[Any] = []  # fit after each op (None once dropped to bound memory)
        self._undone: list[tuple[dict, Any]] = []
        self.stale: str | None = None
        """Why saving will be refused (the pair got a new fit meanwhile), or None."""

    @property
    def ops(self) -> list[dict]:
        """The operations so far, in order (what saving sends)."""
        return [dict(op) for op in self._ops]

    @property
    def fit(self) -> Any:
        """The fit the operations make (the base fit when there are none)."""
        if not self._ops:
            return self.base
        if self._fits[-1] is None:
            self._fits[-1] = self._replay(len(self._ops))
        return self._fits[-1]

    def _replay(self, n: int) -> Any:
        from sfl_core.labeller.edit import edit_fit

        return edit_fit(self.base, self.pc1, self._ops[:n], target=self.pc2, capture=self.capture) if n else self.base

    def apply(self, op: dict) -> Any:
        """Apply one operation (``ValueError`` for a bad one: nothing changes); the new fit."""
        from sfl_core.labeller.edit import edit_fit

        fit = edit_fit(self.fit, self.pc1, [op], target=self.pc2, capture=self.capture)
        self._ops.append(dict(op))
        self._fits.append(fit)
        if len(self._fits) > KEEP_FITS:
            self._fits[-KEEP_FITS - 1] = None
        self._undone.clear()
        return fit

    def undo(self) -> bool:
        """Step back one operation; False when there is none."""
        if not self._ops:
            return False
        op, fit = self._ops.pop(), self._fits.pop()
        self._undone.append((op, fit))
        return True

    def redo(self) -> bool:
        """Re-apply the last undone operation; False when there is none."""
        if not self._undone:
            return False
        op, fit = self._undone.pop()
        self._ops.append(op)
        self._fits.append(fit if fit is not None else self._replay(len(self._ops)))
        return True

    def summary(self) -> dict:
        """``{"base_fit_id", "ops", "n_ops", "can_undo", "can_redo", "stale"}``."""
        return {"base_fit_id": self.base_fit_id, "ops": self.ops, "n_ops": len(self._ops),
                "can_undo": bool(self._ops), "can_redo": bool(self._undone), "stale": self.stale}
