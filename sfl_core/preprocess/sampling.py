"""Deterministic fixed-size sampling of scan rows."""

from __future__ import annotations

import numpy as np


def sample_indices(n_available: int | np.ndarray, n: int, *, seed: int = 0) -> np.ndarray:
    """Draw ``n`` row indices, deterministically, and return them sorted: ``(n,) int64``.

    n_available: either a row count ``N`` (rows ``0..N-1`` may be drawn) or an ``(N,) bool`` mask
        (only rows where it is True may be drawn). Indices always refer to the original rows.
    n: how many indices to return (> 0).
    seed: seed of the ``numpy.random.Generator``; the same inputs and seed give the same indices.

    With at least ``n`` rows to draw from, the indices are distinct (drawn without replacement).
    With fewer, every available row is returned once and the shortfall is drawn from them with
    replacement, as FLOT-style loaders pad small clouds; duplicates then sit next to each other.
    The output is sorted so that the kept rows stay in file order.
    """
    if isinstance(n_available, np.ndarray):
        if n_available.ndim != 1 or n_available.dtype != np.bool_:
            raise ValueError(
                f"n_available must be a row count or an (N,) bool mask, got an array of shape "
                f"{n_available.shape} and dtype {n_available.dtype}"
            )
        rows = np.flatnonzero(n_available)
    elif isinstance(n_available, (int, np.integer)) and not isinstance(n_available, bool):
        if n_available < 0:
            raise ValueError(f"n_available must be >= 0, got {n_available}")
        rows = np.arange(int(n_available))
    else:
        raise ValueError(f"n_available must be an int or an (N,) bool mask, got {type(n_available).__name__}")
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n <= 0:
        raise ValueError(f"n (the number of points to sample) must be a positive int, got {n!r}")
    if rows.size == 0:
        raise ValueError(f"cannot sample {n} points: no rows are available")

    rng = np.random.Generator(np.random.PCG64(seed))
    if rows.size >= n:
        picked = rng.choice(rows.size, size=int(n), replace=False)
    else:
        extra = rng.integers(0, rows.size, size=int(n) - rows.size)
        picked = np.concatenate([np.arange(rows.size), extra])
    picked.sort()
    return rows[picked].astype(np.int64, copy=False)
