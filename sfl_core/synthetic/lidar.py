"""A spinning multi-beam LiDAR and exact, vectorised ray casting against a few solid shapes.

The scan is instantaneous: every ray of a sweep leaves the same origin at the same instant (no
rolling shutter, no motion during the sweep), which is what keeps the synthetic ground truth exact.

Everything in this module is in one sensor frame (the ``"lidar"`` convention of
:mod:`sfl_core.frames`: x forward, y left, z up, origin at the optical centre). Shapes are arrays:

``plane``      (4,) float64 ``[nx, ny, nz, d]``: the points x with ``n . x = d``; n is a unit normal
               pointing to the side the sensor is on (so ``d < 0``).
``boxes``      (B,7) float64 ``[cx, cy, cz, l, w, h, yaw]``: solid boxes, l along the heading, yaw
               about +z, counter-clockwise, 0 = +x (the sfl box layout). Only yaw, no pitch or roll.
``cylinders``  (C,5) float64 ``[cx, cy, z_bottom, z_top, radius]``: solid vertical cylinders.

Ray casting keeps, for every (ring, column), the nearest intersection over all shapes, so a shape
hidden behind another is never returned. Shapes are seen from outside: a ray that starts inside a
solid does not hit it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

#: Values of :attr:`LidarScan.kind`: which kind of shape a return hit.
KIND_NONE, KIND_GROUND, KIND_BOX, KIND_CYLINDER = -1, 0, 1, 2
SURFACE_KINDS: tuple[str, ...] = ("ground", "box", "cylinder")

_TINY = 1e-12


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LiDAR that fires every ray at one instant (no rolling shutter).

    Beams are spread evenly in elevation from ``elevation_max_deg`` (ring 0) down to
    ``elevation_min_deg`` (ring ``beams - 1``). Columns are spread evenly over 360 degrees of
    azimuth, column 0 at azimuth 0 (+x), counter-clockwise about +z.
    """

    beams: int = 64
    """Number of lasers (rings), e.g. 16, 32 or 64."""
    elevation_max_deg: float = 2.0
    """Elevation of the top beam, degrees above the horizontal (HDL-64E: +2.0)."""
    elevation_min_deg: float = -24.8
    """Elevation of the bottom beam, degrees (HDL-64E: -24.8)."""
    azimuth_resolution_deg: float = 0.18
    """Azimuth step in degrees; the scan has round(360 / step) columns (0.18 gives 2000)."""
    min_range: float = 1.0
    """Hits closer than this true range (m) give no return."""
    max_range: float = 80.0
    """Hits farther than this true range (m) give no return."""
    range_noise_std: float = 0.02
    """Standard deviation (m) of the Gaussian range error added along each ray."""
    mount_height: float = 1.73
    """Height (m) of the optical centre above the ground beneath the sensor (KITTI: 1.73)."""
    dropout: float = 0.0
    """Probability that a ray with a valid hit returns nothing (0: every hit returns)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value):
                raise ValueError(f"LidarModel.{f.name} must be a finite number, got {value!r}")
        if not isinstance(self.beams, (int, np.integer)) or isinstance(self.beams, bool) or self.beams < 1:
            raise ValueError(f"LidarModel.beams must be a positive integer, got {self.beams!r}")
        if not -90.0 < self.elevation_min_deg <= self.elevation_max_deg < 90.0:
            raise ValueError(
                "LidarModel elevations must satisfy -90 < elevation_min_deg <= elevation_max_deg < 90, "
                f"got {self.elevation_min_deg} and {self.elevation_max_deg}"
            )
        if not 0.0 < self.azimuth_resolution_deg <= 90.0:
            raise ValueError(
                f"LidarModel.azimuth_resolution_deg must be in (0, 90], got {self.azimuth_resolution_deg}"
            )
        if not 0.0 < self.min_range < self.max_range:
            raise ValueError(
                f"LidarModel ranges must satisfy 0 < min_range < max_range, got {self.min_range} and {self.max_range}"
            )
        if not self.range_noise_std >= 0.0:
            raise ValueError(f"LidarModel.range_noise_std must be >= 0, got {self.range_noise_std}")
        if not self.mount_height > 0.0:
            raise ValueError(f"LidarModel.mount_height must be > 0, got {self.mount_height}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LidarModel.dropout must be in [0, 1), got {self.dropout}")

    @property
    def n_columns(self) -> int:
        """Number of azimuth columns, round(360 / azimuth_resolution_deg)."""
        return max(1, int(round(360.0 / self.azimuth_resolution_deg)))

    def elevations(self) -> np.ndarray:
        """Beam elevations ``(beams,) float64`` in radians, ring 0 first (highest), descending."""
        return np.deg2rad(np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.beams))

    def azimuths(self) -> np.ndarray:
        """Column azimuths ``(n_columns,) float64`` in radians, in [0, 2 pi), counter-clockwise from +x."""
        return np.arange(self.n_columns) * (2.0 * np.pi / self.n_columns)

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions ``(beams, n_columns, 3) float64`` in the sensor frame (read-only)."""
        return _ray_directions(self)


@lru_cache(maxsize=8)
def _ray_directions(model: LidarModel) -> np.ndarray:
    el = model.elevations()[:, None]
    az = model.azimuths()[None, :]
    dirs = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
    dirs.setflags(write=False)
    return dirs


def _as_shape_array(name: str, arr, width: int) -> np.ndarray:
    out = np.asarray(arr, dtype=np.float64)
    if out.size == 0:
        return np.zeros((0, width))
    if out.ndim != 2 or out.shape[1] != width:
        raise ValueError(f"{name} must have shape (K, {width}), got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} has non-finite entries")
    return out


def _check_query_points(points) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"points must be numeric, got dtype {pts.dtype}")
    return pts.astype(np.float64, copy=False)


@dataclass(frozen=True, eq=False)
class Surfaces:
    """The shapes of one scene at one instant, in one sensor frame (layouts in the module docstring).

    plane: (4,) float64 ground plane ``[nx, ny, nz, d]``.
    boxes: (B,7) float64 solid boxes ``[cx, cy, cz, l, w, h, yaw]``.
    cylinders: (C,5) float64 solid vertical cylinders ``[cx, cy, z_bottom, z_top, radius]``.
    """

    plane: np.ndarray
    boxes: np.ndarray
    cylinders: np.ndarray

    def __post_init__(self) -> None:
        plane = np.asarray(self.plane, dtype=np.float64)
        if plane.shape != (4,) or not np.all(np.isfinite(plane)):
            raise ValueError(f"plane must be 4 finite numbers [nx, ny, nz, d], got shape {plane.shape}")
        if not np.isclose(np.linalg.norm(plane[:3]), 1.0, atol=1e-9):
            raise ValueError("plane normal [nx, ny, nz] must have unit length")
        boxes = _as_shape_array("boxes", self.boxes, 7)
        if np.any(boxes[:, 3:6] <= 0):
            raise ValueError("boxes must have positive sizes l, w, h")
        cyl = _as_shape_array("cylinders", self.cylinders, 5)
        if np.any(cyl[:, 4] <= 0) or np.any(cyl[:, 3] <= cyl[:, 2]):
            raise ValueError("cylinders must have radius > 0 and z_top > z_bottom")
        object.__setattr__(self, "plane", plane)
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "cylinders", cyl)

    def distance(self, points, *, kinds: tuple[str, ...] = SURFACE_KINDS) -> np.ndarray:
        """Exact distance ``(P,) float64`` from ``points (P,3)`` to the nearest surface of the chosen kinds.

        ``kinds`` picks among ``"ground"``, ``"box"`` and ``"cylinder"``. Each shape counts on its
        own (the surface of a solid, whether or not another solid covers it); inf where no shape of
        the chosen kinds exists.
        """
        pts = _check_query_points(points)
        unknown = set(kinds) - set(SURFACE_KINDS)
        if unknown:
            raise ValueError(f"unknown surface kinds {sorted(unknown)}; expected some of {SURFACE_KINDS}")
        out = np.full(pts.shape[0], np.inf)
        if "ground" in kinds:
            out = np.minimum(out, plane_distance(pts, self.plane))
        if "box" in kinds:
            out = np.minimum(out, box_surface_distance(pts, self.boxes))
        if "cylinder" in kinds:
            out = np.minimum(out, cylinder_surface_distance(pts, self.cylinders))
        return out


def plane_distance(points, plane) -> np.ndarray:
    """Distance ``(P,) float64`` from ``points (P,3)`` to the plane ``[nx, ny, nz, d]`` (unit normal)."""
    pts = _check_query_points(points)
    plane = np.asarray(plane, dtype=np.float64)
    return np.abs(pts @ plane[:3] - plane[3])


def box_signed_distance(points, box) -> np.ndarray:
    """Signed distance ``(P,) float64`` from ``points (P,3)`` to one solid box (7,): < 0 inside."""
    pts = _check_query_points(points)
    cx, cy, cz, l, w, h, yaw = np.asarray(box, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    q = np.stack([np.abs(c * dx + s * dy) - l / 2, np.abs(-s * dx + c * dy) - w / 2, np.abs(pts[:, 2] - cz) - h / 2], axis=1)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def box_surface_distance(points, boxes) -> np.ndarray:
    """Distance ``(P,) float64`` from ``points (P,3)`` to the nearest box surface, boxes (B,7); inf if B = 0."""
    pts = _check_query_points(points)
    boxes = _as_shape_array("boxes", boxes, 7)
    out = np.full(pts.shape[0], np.inf)
    for box in boxes:
        out = np.minimum(out, np.abs(box_signed_distance(pts, box)))
    return out


def cylinder_surface_distance(points, cylinders) -> np.ndarray:
    """Distance ``(P,) float64`` from ``points (P,3)`` to the nearest vertical cylinder surface (C,5); inf if C = 0."""
    pts = _check_query_points(points)
    cylinders = _as_shape_array("cylinders", cylinders, 5)
    out = np.full(pts.shape[0], np.inf)
    for cx, cy, z0, z1, r in cylinders:
        q_r = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
        q_z = np.abs(pts[:, 2] - (z0 + z1) / 2) - (z1 - z0) / 2
        outside = np.hypot(np.maximum(q_r, 0.0), np.maximum(q_z, 0.0))
        inside = np.minimum(np.maximum(q_r, q_z), 0.0)
        out = np.minimum(out, np.abs(outside + inside))
    return out


def ray_plane(dirs: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Ray parameter ``t (...,)`` where rays from the origin with directions ``dirs (...,3)`` meet the plane; inf on a miss."""
    ndot = dirs @ plane[:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = plane[3] / ndot
    return np.where((ndot < -_TINY) & (t > 0), t, np.inf)


def ray_box(dirs: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Ray parameter ``t (...,)`` of the first entry of origin rays ``dirs (...,3)`` into a solid box (7,); inf on a miss.

    Slab method in the box-local frame. A ray that starts inside the box does not hit it.
    """
    cx, cy, cz, l, w, h, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    origin = (-(c * cx + s * cy), -(-s * cx + c * cy), -cz)  # the sensor origin in box-local coordinates
    local = (c * dirs[..., 0] + s * dirs[..., 1], -s * dirs[..., 0] + c * dirs[..., 1], dirs[..., 2])
    t_near = np.full(dirs.shape[:-1], -np.inf)
    t_far = np.full(dirs.shape[:-1], np.inf)
    for o, u, half in zip(origin, local, (l / 2, w / 2, h / 2)):
        u = np.where(np.abs(u) < _TINY, _TINY, u)
        t1 = (-half - o) / u
        t2 = (half - o) / u
        t_near = np.maximum(t_near, np.minimum(t1, t2))
        t_far = np.minimum(t_far, np.maximum(t1, t2))
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def ray_cylinder(dirs: np.ndarray, cyl: np.ndarray) -> np.ndarray:
    """Ray parameter ``t (...,)`` of the first entry of origin rays ``dirs (...,3)`` into a solid vertical cylinder (5,).

    inf on a miss; a ray that starts inside the cylinder does not hit it.
    """
    cx, cy, z0, z1, r = cyl
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    t = np.full(dirs.shape[:-1], np.inf)
    # Side wall: |t d_xy - c_xy|^2 = r^2, entered from outside only (c_xy farther than r).
    a = dx * dx + dy * dy
    b = -2.0 * (dx * cx + dy * cy)
    cc = cx * cx + cy * cy - r * r
    if cc > 0:
        disc = b * b - 4.0 * a * cc
        ok = (disc >= 0) & (b < 0) & (a > _TINY)
        q = 0.5 * (-b + np.sqrt(np.maximum(disc, 0.0)))
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = np.where(ok, cc / q, np.inf)
        z = t_side * dz
        t = np.where(ok & (z >= z0) & (z <= z1), t_side, t)
    # Caps, entered from above the top or below the bottom.
    for zc, entering in ((z1, z1 < 0), (z0, z0 > 0)):
        if not entering:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = zc / dz
        inside = (t_cap * dx - cx) ** 2 + (t_cap * dy - cy) ** 2 <= r * r
        t = np.where((np.abs(dz) > _TINY) & (t_cap > 0) & inside, np.minimum(t, t_cap), t)
    return t


def _elevation_bounds(z_min: float, z_max: float, d_min: float, d_max: float) -> tuple[float, float]:
    lo = np.arctan2(z_min, d_min if z_min < 0 else d_max)
    hi = np.arctan2(z_max, d_min if z_max > 0 else d_max)
    return float(lo), float(hi)


def _box_window(box: np.ndarray) -> tuple[float, float, float, float] | None:
    """Azimuth and elevation intervals ``(az_lo, az_hi, el_lo, el_hi)`` that hold a box as seen from the origin.

    None when the origin is above or below the footprint (every azimuth is possible).
    """
    cx, cy, cz, l, w, h, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = -(c * cx + s * cy), -(-s * cx + c * cy)
    gap = np.hypot(max(abs(ox) - l / 2, 0.0), max(abs(oy) - w / 2, 0.0))
    if gap <= 0.0:
        return None
    corners_local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * (l / 2, w / 2)
    corners = corners_local @ np.array([[c, s], [-s, c]]) + (cx, cy)
    az_c = np.arctan2(cy, cx)
    delta = np.angle(np.exp(1j * (np.arctan2(corners[:, 1], corners[:, 0]) - az_c)))
    el = _elevation_bounds(cz - h / 2, cz + h / 2, gap, float(np.hypot(corners[:, 0], corners[:, 1]).max()))
    return az_c + delta.min(), az_c + delta.max(), el[0], el[1]


def _cylinder_window(cyl: np.ndarray) -> tuple[float, float, float, float] | None:
    cx, cy, z0, z1, r = cyl
    dist = float(np.hypot(cx, cy))
    if dist <= r:
        return None
    half = np.arcsin(r / dist)
    az_c = np.arctan2(cy, cx)
    el = _elevation_bounds(z0, z1, dist - r, dist + r)
    return az_c - half, az_c + half, el[0], el[1]


def _grid_window(model: LidarModel, window) -> tuple[slice, np.ndarray | slice] | None:
    """Rows (a slice) and columns (indices, or a slice for all) of the rays that can reach a window."""
    n_cols = model.n_columns
    if window is None:
        return slice(0, model.beams), slice(None)
    az_lo, az_hi, el_lo, el_hi = window
    el = model.elevations()
    rows = np.flatnonzero((el >= el_lo - 1e-9) & (el <= el_hi + 1e-9))
    if rows.size == 0:
        return None
    step = 2.0 * np.pi / n_cols
    j0 = int(np.ceil(az_lo / step - 1e-9))
    j1 = int(np.floor(az_hi / step + 1e-9))
    if j1 < j0:
        return None
    if j1 - j0 + 1 >= n_cols:
        cols: np.ndarray | slice = slice(None)
    else:
        cols = np.arange(j0, j1 + 1) % n_cols
    return slice(int(rows[0]), int(rows[-1]) + 1), cols


@dataclass(frozen=True, eq=False)
class RayCast:
    """Nearest hit of every ray of one scan, before range limits, dropout and noise.

    t: (beams, n_columns) float64 true range (m) of the nearest hit, inf where nothing is hit.
    kind: (beams, n_columns) int8, KIND_GROUND / KIND_BOX / KIND_CYLINDER, KIND_NONE on a miss.
    index: (beams, n_columns) int32, row of the hit shape in its array (boxes or cylinders), -1 otherwise.
    """

    t: np.ndarray
    kind: np.ndarray
    index: np.ndarray


def cast_rays(model: LidarModel, surfaces: Surfaces) -> RayCast:
    """Cast every ray of ``model`` from the sensor origin against ``surfaces`` (sensor frame); nearest hit wins.

    Each shape is tested only against the rays of its azimuth and elevation window, so memory stays
    at one window (at most beams x n_columns) per shape and the cost follows the shapes' sizes on
    the image, not their number times the full scan.
    """
    dirs = model.ray_directions()
    shape = dirs.shape[:2]
    best_t = ray_plane(dirs, surfaces.plane)
    kind = np.where(np.isfinite(best_t), KIND_GROUND, KIND_NONE).astype(np.int8)
    index = np.full(shape, -1, dtype=np.int32)

    jobs = [(KIND_BOX, i, box, _box_window(box), ray_box) for i, box in enumerate(surfaces.boxes)]
    jobs += [(KIND_CYLINDER, i, cyl, _cylinder_window(cyl), ray_cylinder) for i, cyl in enumerate(surfaces.cylinders)]
    for k, i, shape_params, window, intersect in jobs:
        grid = _grid_window(model, window)
        if grid is None:
            continue
        rows, cols = grid
        t = intersect(dirs[rows, cols], shape_params)  # (rows, cols)
        current = best_t[rows, cols]
        closer = t < current
        if not closer.any():
            continue
        best_t[rows, cols] = np.where(closer, t, current)
        kind[rows, cols] = np.where(closer, k, kind[rows, cols])
        index[rows, cols] = np.where(closer, i, index[rows, cols])
    return RayCast(t=best_t, kind=kind, index=index)


@dataclass(frozen=True, eq=False)
class LidarScan:
    """The returns of one scan, ring-major (ring 0 first, columns in order within a ring).

    points: (N,3) float32 observed points, sensor frame: ray direction times (true range + noise).
    clean: (N,3) float64 noise-free hit points on the surfaces, sensor frame.
    ranges: (N,) float64 true range (m) of each hit.
    ring: (N,) int32 beam index (0 = highest elevation).
    column: (N,) int32 azimuth column.
    kind: (N,) int8 which kind of shape was hit (KIND_GROUND, KIND_BOX, KIND_CYLINDER).
    index: (N,) int32 row of the hit shape in its array, -1 for the ground.
    """

    points: np.ndarray
    clean: np.ndarray
    ranges: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    kind: np.ndarray
    index: np.ndarray


def scan(model: LidarModel, surfaces: Surfaces, rng: np.random.Generator) -> LidarScan:
    """Simulate one instantaneous scan of ``surfaces`` (sensor frame) with ``model``'s limits, dropout and noise.

    The range error is Gaussian along the ray, so every observed point keeps its beam's elevation
    and its column's azimuth exactly. The random draws cover the whole ray grid, so their number
    does not depend on the scene.
    """
    cast = cast_rays(model, surfaces)
    shape = cast.t.shape
    noise = rng.standard_normal(shape) * model.range_noise_std
    keep = rng.random(shape) >= model.dropout
    ok = np.isfinite(cast.t) & (cast.t >= model.min_range) & (cast.t <= model.max_range) & keep
    ring, column = np.nonzero(ok)
    ranges = cast.t[ring, column]
    dirs = model.ray_directions()[ring, column]
    observed = np.maximum(ranges + noise[ring, column], 1e-3)
    return LidarScan(
        points=(dirs * observed[:, None]).astype(np.float32),
        clean=dirs * ranges[:, None],
        ranges=ranges,
        ring=ring.astype(np.int32),
        column=column.astype(np.int32),
        kind=cast.kind[ring, column],
        index=cast.index[ring, column],
    )
