"""Ground segmentation of a LiDAR scan: which rows are ground.

All points are in a z-up frame (the canonical lidar frame; Argoverse 2 ego-frame sweeps work too,
because no sensor height is assumed by the default method).

Methods
-------
``"sectors"`` (default): a local plane per cell of a polar grid, checked ring by ring::

            sector s (azimuth, n_sectors equal wedges)
               \\   |   /
          ring  \\  |  /     ring k spans ring_edges[k] <= sqrt(x^2+y^2) < ring_edges[k+1];
          k+1 -- \\ | / --   rings widen with range because the scan gets sparser
          ring k  \\|/
                 sensor

  1. In each cell, seeds are the points less than ``seed_height`` above the cell's lowest
     representative height (the median z of its ``seed_count`` lowest points, which ignores a few
     stray low returns).
  2. A plane is fitted to the seeds by PCA (all cells at once, with grouped sums) and refined
     ``n_iter`` times on the points within ``fit_distance`` of the current plane.
  3. A global plane is fitted by RANSAC to the seeds of all cells (upright planes only).
  4. A cell plane is rejected when it has fewer than ``min_points`` supporting points, when they
     spread less than ``min_spread`` across (one scan line), when it tilts more than
     ``max_tilt_deg`` from horizontal or ``max_bend_deg`` from the global plane, or when it lies
     farther than ``global_tol + global_slope * range`` from the global plane. Rings are then
     walked from the sensor outwards: a cell plane is also rejected when its height at its
     centroid differs by more than ``ring_tol + ring_slope * gap`` from the height the final
     planes of the ring inside it predict there (median of the three nearest sectors; the global
     plane plays that role for the first ring). A rejected cell gets a plane with the global
     normal through its own lowest representative height when that lies within ``level_tol`` of
     the predicted height, else through the predicted height, so a cell that only saw a car side
     or roof keeps the road height.
  5. A point is ground when its signed height above its cell's plane is below ``distance``; points
     below the surface (multipath and other stray returns) are therefore ground as well.

``"ransac"``: one global plane (step 3 alone), ground = height above it below ``distance``.

``"height"``: RSF's cut, ground = z <= ``height_cut`` (-1.4 m suits KITTI's HDL-64 at 1.73 m).

``"none"``: nothing is ground.

Rows with a non-finite coordinate are never ground.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .crop import _check_points

GroundMethod = Literal["sectors", "ransac", "height", "none"]
GROUND_METHODS: tuple[str, ...] = ("sectors", "ransac", "height", "none")


@dataclass(frozen=True)
class GroundParams:
    """Tuning of the ``"sectors"`` and ``"ransac"`` ground fits (lengths in metres)."""

    ring_edges: tuple[float, ...] = (
        0.0, 3.0, 5.0, 7.5, 10.0, 13.0, 16.5, 20.5, 25.0, 30.0, 36.0, 43.0, 52.0, 64.0, 80.0, 110.0, 160.0,
    )
    """Increasing horizontal ranges bounding the rings; points beyond the last use the global plane."""
    n_sectors: int = 32
    """Number of equal azimuth wedges per ring."""
    seed_count: int = 10
    """Number of lowest points whose median z is a cell's lowest representative height."""
    seed_height: float = 0.2
    """Points up to this far above the lowest representative height seed a cell's plane."""
    n_iter: int = 2
    """Refinements of each cell plane on the points within ``fit_distance`` of it."""
    fit_distance: float = 0.15
    """Points this close to a cell plane support its next refinement, metres."""
    min_points: int = 8
    """A cell plane needs at least this many supporting points to be trusted."""
    min_spread: float = 0.1
    """A cell plane's support must spread at least this far (standard deviation, metres) along
    its second axis, which rejects points from a single scan line."""
    max_tilt_deg: float = 15.0
    """Steepest accepted plane, degrees from horizontal (a 15 deg slope is a 27 % grade)."""
    max_bend_deg: float = 10.0
    """Largest accepted angle between a cell plane and the global plane: a plane through a road
    scan line and the bottom of a wall bends more than a road does between cells."""
    global_tol: float = 0.6
    """Allowed height gap between a cell plane and the global plane at the sensor, metres."""
    global_slope: float = 0.08
    """Extra allowed gap to the global plane per metre of range (terrain that curves away)."""
    ring_tol: float = 0.3
    """Allowed height gap between a cell plane and the ground predicted by the ring inside it."""
    ring_slope: float = 0.08
    """Extra allowed gap per metre between the cell centroids (an 8 % grade)."""
    level_tol: float = 0.2
    """A rejected cell keeps its own level only within this of the predicted height; the tighter
    bound (no slope term) keeps the bottom of a car side, 0.3 m up, off the ground."""
    ransac_iters: int = 200
    """Number of random plane hypotheses of the global RANSAC fit."""
    ransac_max_points: int = 4000
    """The global fit draws from at most this many seed points."""

    def __post_init__(self) -> None:
        edges = np.asarray(self.ring_edges, dtype=np.float64)
        if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0) or edges[0] < 0:
            raise ValueError(f"ring_edges must be at least two increasing ranges >= 0, got {self.ring_edges!r}")
        for name in ("n_sectors", "seed_count", "min_points", "ransac_iters", "ransac_max_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ground parameter {name} must be a positive int, got {value!r}")
        if self.min_points < 3:
            raise ValueError(
                f"ground parameter min_points must be >= 3 (a plane needs 3 points), got {self.min_points}"
            )
        if not isinstance(self.n_iter, int) or self.n_iter < 0:
            raise ValueError(f"ground parameter n_iter must be an int >= 0, got {self.n_iter!r}")
        for name in ("max_tilt_deg", "max_bend_deg"):
            if not 0 < getattr(self, name) < 90:
                raise ValueError(f"ground parameter {name} must be in (0, 90), got {getattr(self, name)!r}")
        for name in ("seed_height", "fit_distance", "global_tol", "ring_tol", "min_spread", "level_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ground parameter {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("global_slope", "ring_slope"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ground parameter {name} must be >= 0, got {getattr(self, name)!r}")


def ground_mask(
    points: np.ndarray,
    *,
    method: GroundMethod = "sectors",
    distance: float = 0.2,
    height_cut: float = -1.4,
    params: GroundParams | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Return ``(N,) bool``, True for ground rows (see the module docstring for the methods).

    points: (N,3) float, z-up frame, metres; non-finite rows are allowed and are never ground.
    method: ``"sectors"`` | ``"ransac"`` | ``"height"`` | ``"none"``.
    distance: points whose height above the fitted ground surface is below this are ground
        (``"sectors"`` and ``"ransac"``), metres.
    height_cut: ground = z <= height_cut (``"height"`` only), metres.
    params: tuning of the plane fits; ``GroundParams()`` when None.
    seed: seed of the global RANSAC fit; the same inputs and seed give the same mask.
    """
    pts = _check_points("points", points)
    if method not in GROUND_METHODS:
        raise ValueError(f"ground method must be one of {', '.join(GROUND_METHODS)}, got {method!r}")
    if not np.isfinite(distance) or distance <= 0:
        raise ValueError(f"ground distance must be a positive number of metres, got {distance!r}")
    params = GroundParams() if params is None else params
    if not isinstance(params, GroundParams):
        raise ValueError(f"params must be a GroundParams, got {type(params).__name__}")

    finite = np.isfinite(pts).all(axis=1)
    out = np.zeros(pts.shape[0], dtype=bool)
    if method == "none" or not finite.any():
        return out
    if method == "height":
        if not np.isfinite(height_cut):
            raise ValueError(f"height_cut must be a finite number of metres, got {height_cut!r}")
        out[finite] = pts[finite, 2] <= height_cut
        return out

    p = pts[finite].astype(np.float64)
    rng = np.random.Generator(np.random.PCG64(seed))
    grid = _PolarGrid(p, params)
    seeds = grid.seed_mask(p)
    normal, offset = _ransac_plane(p[seeds] if seeds.sum() >= 3 else p, distance, params, rng)
    if method == "ransac":
        out[finite] = p @ normal + offset < distance
        return out

    normals, offsets = _cell_planes(p, grid, seeds, normal, offset, distance, params)
    row_normals = normals[grid.cell_or_outside]  # (M, 3)
    height = np.einsum("ij,ij->i", p, row_normals) + offsets[grid.cell_or_outside]
    out[finite] = height < distance
    return out


class _PolarGrid:
    """Cell index of every point in the ring x sector grid (cell = ring * n_sectors + sector).

    ``cell`` is (M,) int, -1 beyond the last ring; ``cell_or_outside`` maps those rows to the extra
    cell ``n_cells`` (which holds the global plane).
    """

    def __init__(self, p: np.ndarray, params: GroundParams) -> None:
        edges = np.asarray(params.ring_edges, dtype=np.float64)
        self.n_rings = edges.size - 1
        self.n_sectors = params.n_sectors
        self.n_cells = self.n_rings * self.n_sectors
        r = np.hypot(p[:, 0], p[:, 1])
        ring = np.searchsorted(edges, r, side="right") - 1
        inside = (ring >= 0) & (ring < self.n_rings)
        theta = np.arctan2(p[:, 1], p[:, 0])
        sector = np.floor((theta + np.pi) * (self.n_sectors / (2.0 * np.pi))).astype(np.int64)
        sector = np.clip(sector, 0, self.n_sectors - 1)
        self.cell = np.where(inside, ring * self.n_sectors + sector, -1)
        self.cell_or_outside = np.where(inside, self.cell, self.n_cells)
        self.params = params

    def seed_mask(self, p: np.ndarray) -> np.ndarray:
        """Return ``(M,) bool``: the points near the lowest representative height of their cell.

        Also sets ``self.lowest (C,)``, that height per cell (inf for an empty cell).
        """
        inside = self.cell >= 0
        rows = np.flatnonzero(inside)
        cell = self.cell[rows]
        order = np.lexsort((p[rows, 2], cell))
        cell_sorted = cell[order]
        z_sorted = p[rows[order], 2]
        counts = np.bincount(cell_sorted, minlength=self.n_cells)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        # The median of the lowest seed_count points, so that one stray low return cannot drag it down.
        pick = np.minimum(self.params.seed_count, counts) // 2
        lowest = np.full(self.n_cells, np.inf)
        has = counts > 0
        lowest[has] = z_sorted[starts[has] + pick[has]]
        self.lowest = lowest
        seeds = np.zeros(p.shape[0], dtype=bool)
        seeds[rows] = p[rows, 2] < lowest[cell] + self.params.seed_height
        return seeds

    def cell_middles(self) -> np.ndarray:
        """Return ``(C,2)``: the xy of each cell's middle (mid range, mid azimuth)."""
        edges = np.asarray(self.params.ring_edges, dtype=np.float64)
        r_mid = 0.5 * (edges[:-1] + edges[1:])
        th_mid = -np.pi + (np.arange(self.n_sectors) + 0.5) * (2.0 * np.pi / self.n_sectors)
        x = r_mid[:, None] * np.cos(th_mid)[None, :]
        y = r_mid[:, None] * np.sin(th_mid)[None, :]
        return np.stack([x, y], axis=-1).reshape(-1, 2)


def _grouped_planes(p: np.ndarray, group: np.ndarray, member: np.ndarray, n_groups: int):
    """Fit one plane per group by PCA of its member points, all groups at once.

    p: (M,3) float64; group: (M,) int in [0, n_groups); member: (M,) bool, the points to fit.
    Returns normals (G,3) with n_z >= 0, offsets (G,) so that the plane is n.p + d = 0,
    centroids (G,3), counts (G,) and the covariance eigenvalues (G,3), smallest first.
    Groups with fewer than 3 members get NaN planes.
    """
    q = p[member]
    grp = group[member]
    count = np.bincount(grp, minlength=n_groups).astype(np.float64)
    safe = np.maximum(count, 1.0)
    mean = np.empty((n_groups, 3))
    for k in range(3):
        mean[:, k] = np.bincount(grp, weights=q[:, k], minlength=n_groups) / safe
    # Second moments about the group mean, which keeps the sums well conditioned far from the sensor.
    q = q - mean[grp]
    cov = np.empty((n_groups, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s = np.bincount(grp, weights=q[:, a] * q[:, b], minlength=n_groups) / safe
            cov[:, a, b] = s
            cov[:, b, a] = s
    evals, evecs = np.linalg.eigh(cov)
    normal = evecs[:, :, 0]  # (G, 3), eigenvector of the smallest eigenvalue
    normal = np.where(normal[:, 2:3] < 0, -normal, normal)
    offset = -np.einsum("ij,ij->i", normal, mean)
    empty = count < 3
    normal[empty] = np.nan
    offset[empty] = np.nan
    return normal, offset, mean, count, evals


def _ransac_plane(
    cand: np.ndarray, distance: float, params: GroundParams, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """Fit one upright plane to ``cand (K,3) float64`` by RANSAC, refined by PCA on its inliers.

    Returns ``normal (3,)`` with n_z > 0 and ``offset`` with the plane n.p + offset = 0. Falls back
    to the horizontal plane through the 5th percentile of z when no upright hypothesis exists.
    """
    if cand.shape[0] > params.ransac_max_points:
        cand = cand[rng.choice(cand.shape[0], params.ransac_max_points, replace=False)]
    fallback = (np.array([0.0, 0.0, 1.0]), -float(np.percentile(cand[:, 2], 5)))
    if cand.shape[0] < 3:
        return fallback
    triples = rng.integers(0, cand.shape[0], size=(params.ransac_iters, 3))
    a, b, c = cand[triples[:, 0]], cand[triples[:, 1]], cand[triples[:, 2]]
    n = np.cross(b - a, c - a)  # (H, 3)
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-9
    n[ok] /= length[ok, None]
    n = np.where(n[:, 2:3] < 0, -n, n)
    ok &= n[:, 2] >= np.cos(np.radians(params.max_tilt_deg))
    if not ok.any():
        return fallback
    n, a = n[ok], a[ok]
    d = -np.einsum("ij,ij->i", n, a)
    resid = np.abs(cand @ n.T + d)  # (K, H)
    score = (resid < distance).sum(axis=0)
    best = int(np.argmax(score))
    normal, offset = n[best], float(d[best])
    for _ in range(2):
        inl = np.abs(cand @ normal + offset) < distance
        if inl.sum() < 3:
            break
        pn, po, _, _, _ = _grouped_planes(cand, np.zeros(cand.shape[0], dtype=np.int64), inl, 1)
        if not np.isfinite(pn[0]).all() or pn[0, 2] < np.cos(np.radians(params.max_tilt_deg)):
            break
        normal, offset = pn[0], float(po[0])
    return normal, offset


def _height_at(normal: np.ndarray, offset: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Height z of the planes n.p + d = 0 above the points ``xy (...,2)`` (broadcast), NaN if vertical."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return -(normal[..., 0] * xy[..., 0] + normal[..., 1] * xy[..., 1] + offset) / normal[..., 2]


def _cell_planes(
    p: np.ndarray,
    grid: _PolarGrid,
    seeds: np.ndarray,
    g_normal: np.ndarray,
    g_offset: float,
    distance: float,
    params: GroundParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Return the plane of every cell plus the outside cell: normals (C+1,3), offsets (C+1,)."""
    C, R, S = grid.n_cells, grid.n_rings, grid.n_sectors
    group = grid.cell_or_outside
    normal, offset, centroid, count, evals = _grouped_planes(p, group, seeds, C + 1)
    for _ in range(params.n_iter):
        rows = np.isfinite(offset)[group]
        h = np.full(p.shape[0], np.inf)
        h[rows] = np.einsum("ij,ij->i", p[rows], normal[group[rows]]) + offset[group[rows]]
        support = np.abs(h) < params.fit_distance
        normal, offset, centroid, count, evals = _grouped_planes(p, group, support, C + 1)
    normal, offset, centroid, count, evals = normal[:C], offset[:C], centroid[:C], count[:C], evals[:C]

    # Each cell is judged at its centroid: of its plane's support, else of its points, else its middle.
    n_all = np.bincount(group, minlength=C + 1)[:C]
    xy_pts = np.stack([np.bincount(group, weights=p[:, k], minlength=C + 1)[:C] for k in range(2)], axis=1)
    xy_pts /= np.maximum(n_all, 1)[:, None]
    xy = np.where((count >= 3)[:, None], centroid[:, :2], xy_pts)
    xy[n_all == 0] = grid.cell_middles()[n_all == 0]
    z_cell = _height_at(normal, offset, xy)  # (C,)
    r_cell = np.hypot(xy[:, 0], xy[:, 1])

    cos_tilt = np.cos(np.radians(params.max_tilt_deg))
    with np.errstate(invalid="ignore"):
        own_ok = (count >= params.min_points) & np.isfinite(z_cell) & (normal[:, 2] >= cos_tilt)
        own_ok &= normal @ g_normal >= np.cos(np.radians(params.max_bend_deg))
        # Points along one scan line fix a line, not a plane: its tilt across the line is arbitrary.
        own_ok &= np.sqrt(np.maximum(evals[:, 1], 0.0)) >= params.min_spread
        global_gap = np.abs(z_cell - _height_at(g_normal, g_offset, xy))
        own_ok &= global_gap < params.global_tol + params.global_slope * r_cell

    # Rings are checked from the sensor outwards: the ground of ring k must continue the final ground
    # of ring k-1 (median over the three nearest sectors); the ring inside ring 0 is the global plane.
    normal, offset, xy = normal.reshape(R, S, 3), offset.reshape(R, S), xy.reshape(R, S, 2)
    z_cell, own_ok = z_cell.reshape(R, S), own_ok.reshape(R, S)
    level = grid.lowest.reshape(R, S)
    out_normal = np.empty((R, S, 3))
    out_offset = np.empty((R, S))
    prev_normal = np.broadcast_to(g_normal, (S, 3))
    prev_offset = np.full(S, g_offset)
    prev_xy = np.zeros((S, 2))
    for k in range(R):
        z_pred, gap = [], []
        for ds in (-1, 0, 1):
            z_pred.append(_height_at(np.roll(prev_normal, ds, axis=0), np.roll(prev_offset, ds), xy[k]))
            gap.append(np.linalg.norm(xy[k] - np.roll(prev_xy, ds, axis=0), axis=1))
        z_ref = np.median(np.stack(z_pred), axis=0)  # (S,)
        gap_ref = np.median(np.stack(gap), axis=0)
        tol = params.ring_tol + params.ring_slope * gap_ref
        with np.errstate(invalid="ignore"):
            ok = own_ok[k] & (np.abs(z_cell[k] - z_ref) < tol)
            # A rejected cell is level: at its own level when that continues the ground inside it,
            # else at the predicted height (a cell that only saw a car roof keeps the road height).
            z_fb = np.where(np.abs(level[k] - z_ref) < params.level_tol, level[k], z_ref)
        fb_offset = -(xy[k] @ g_normal[:2] + g_normal[2] * z_fb)
        out_normal[k] = np.where(ok[:, None], normal[k], g_normal)
        out_offset[k] = np.where(ok, offset[k], fb_offset)
        prev_normal, prev_offset, prev_xy = out_normal[k], out_offset[k], xy[k]

    all_normal = np.concatenate([out_normal.reshape(C, 3), g_normal[None]], axis=0)
    all_offset = np.concatenate([out_offset.reshape(C), [g_offset]])
    return all_normal, all_offset
