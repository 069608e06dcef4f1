"""A coarse ego-motion guess for the network's rigid stage: bird's-eye-view cross-correlation.

A car moves 0.5-1.5 m between two LiDAR scans, more than the spacing of 2048 sampled points and
far outside the basin of a nearest-neighbour (ICP-like) alignment started at zero motion. So
before the learned matching, each pair gets a coarse guess of the planar ego motion, without
learning and without gradients:

    occupancy grids of pc1 (rotated by each candidate yaw) and pc2 in the x-y plane (cell metres)
      -> their cross-correlation by FFT (zero-padded: no wrap-around)         (Y, H, W)
      -> the best (yaw, shift) with |shift| <= max_shift (yaw every degree to +-6, then every
         quarter degree around the best), the shift refined to sub-cell precision by a parabola
         through the peak and its neighbours
      -> T0 (4, 4): rotation by the yaw about z through the sensor, then the shift

The correlation counts the cells both clouds occupy once aligned, so the static world (walls,
poles, parked cars: most of the points) decides and a few movers do not. Cost: one FFT pair per
candidate yaw (19) on a (2 extent / cell)^2 grid, 20-40 ms per pair at the network's settings.

Frames: lidar (z up), metres; ``T0`` maps pc1's frame into pc2's (``p2 = T0 p1``), like ``ego_T``.
"""

from __future__ import annotations

import numpy as np
from scipy import fft


def _occupancy(xy: np.ndarray, extent: float, cell: float, pad: int) -> np.ndarray:
    n = int(round(2 * extent / cell))
    ij = np.floor((xy + extent) / cell).astype(np.int64)
    keep = (ij >= 0).all(axis=1) & (ij < n).all(axis=1)
    grid = np.zeros((n + 2 * pad, n + 2 * pad), dtype=np.float32)
    grid[ij[keep, 0] + pad, ij[keep, 1] + pad] = 1.0
    return grid


def _subcell(c: np.ndarray, i: int, j: int) -> tuple[float, float]:
    def vertex(a, b, m):
        denom = a - 2 * m + b
        return 0.0 if denom >= 0 else float(np.clip(0.5 * (a - b) / denom, -0.5, 0.5))

    H, W = c.shape
    di = vertex(c[i - 1, j], c[i + 1, j], c[i, j]) if 0 < i < H - 1 else 0.0
    dj = vertex(c[i, j - 1], c[i, j + 1], c[i, j]) if 0 < j < W - 1 else 0.0
    return di, dj


def coarse_ego(pc1: np.ndarray, pc2: np.ndarray, *, cell: float = 0.25, extent: float = 35.0,
               max_shift: float = 2.5, max_yaw_deg: float = 6.0, yaw_step_deg: float = 1.0,
               fine_step_deg: float = 0.25) -> np.ndarray:
    """The coarse planar motion ``T0 (4, 4)`` float64 mapping pc1 onto pc2 (module docstring).

    pc1: (N, 3), pc2: (M, 3) finite points, lidar frame (non-ground points work best). cell: grid
    cell, metres; extent: half-width of the grid, metres; max_shift: the largest translation
    searched, metres. Yaw: every ``yaw_step_deg`` within ``+-max_yaw_deg``, then every
    ``fine_step_deg`` within one coarse step of the best (the global-local augmentation's ego
    noise reaches 5 degrees about z, beyond what a vehicle turns in 0.1 s).
    """
    pad = int(np.ceil(max_shift / cell)) + 1
    g2 = _occupancy(np.asarray(pc2, dtype=np.float64)[:, :2], extent, cell, pad)
    F2 = fft.rfft2(g2)
    shape = g2.shape
    xy1 = np.asarray(pc1, dtype=np.float64)[:, :2]
    reach = int(np.floor(max_shift / cell))

    def peak(yaw_deg: float) -> tuple[float, float, float, float]:
        yaw = np.radians(yaw_deg)
        c, s = np.cos(yaw), np.sin(yaw)
        g1 = _occupancy(xy1 @ np.array([[c, s], [-s, c]]), extent, cell, pad)
        corr = fft.irfft2(F2 * np.conj(fft.rfft2(g1)), s=shape)  # corr[d] = sum_x g2[x + d] g1[x]
        window = np.roll(np.roll(corr, reach, axis=0), reach, axis=1)[: 2 * reach + 1, : 2 * reach + 1]
        i, j = np.unravel_index(int(np.argmax(window)), window.shape)
        di, dj = _subcell(window, i, j)
        return float(window[i, j]), yaw, (i - reach + di) * cell, (j - reach + dj) * cell

    n = int(np.floor(max_yaw_deg / yaw_step_deg))
    best = max((peak(k * yaw_step_deg) for k in range(-n, n + 1)), key=lambda r: r[0])
    centre = np.degrees(best[1])
    m = int(np.floor(yaw_step_deg / fine_step_deg))
    fine = [peak(centre + k * fine_step_deg) for k in range(-m + 1, m) if k != 0]
    _, yaw, tx, ty = max([best] + fine, key=lambda r: r[0])
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[0, 3], T[1, 3] = tx, ty
    return T
