"""Movers the box optimisation left behind: small, slow and far objects, found on the sample and
verified at full resolution.

The optimiser prices motion per point on an 8192-row sample, so a pedestrian at 20 m (ten sampled
rows moving 0.1 m), a car creeping at 1 m/s or a far car of twenty sampled rows rarely wins a
box, and the keep step's observability test on the same sample drops most of the rest. This
pass looks at every object-sized piece of the scene again:

1. **Candidates**: the connected pieces of the sample between ``min_height`` and the top of
   ``max_size`` above the local ground (trees and awnings over a car no longer join it), of at
   most ``max_size``, not moved by a kept box, whose sampled rows the ego motion leaves at a
   median distance of at least ``residual`` from the target; and the boxes the optimiser held
   moving (P_M at least ``hint_probability``) that the keep step dropped, with their motion.
2. **Screen** (all candidates at once, on the sample): an x-y shift per candidate by robust
   point-to-plane ICP from no motion (and from the hint), kept when it lowers the candidate's
   mean distance by ``screen_gain`` (``small_min_gain`` for pedestrian-sized pieces) and to at
   most ``max_ratio`` of it; a piece of a few rows, or one the ego motion leaves far from every
   target row (a fast far car), goes on to the verification's grid.
3. **Verify** (the survivors, at full resolution): the object's rows inside its rectangle, the
   target's rows around it with their own normals, the same registration from the screen's
   shift, from no motion, from the hint and from a coarse translation grid, with a yaw for
   objects longer than ``yaw_length`` (at most ``max_yaw``), then slid along the object's long
   side to where its end rows fit point to point (the scoring slack leaves that position open
   where the object's faces lie along it); the same verdict with ``min_gain``, then the motion
   keeps only its components along directions the object's surfaces observe (a car side slides
   along itself; a short object whose ends along a direction are its own silhouette in both
   scans, nothing nearer hiding them, shows that direction at its ends) and must still move the
   object at least ``min_motion``; and the target scan must not hide more than ``max_hidden`` of
   the object's old place behind something nearer (what vanished behind a passing van is not
   known to have moved). A single long face (a car seen side-on beside the sensor) moves only
   along itself and only when its ends are its own silhouette in both scans (:func:`_face_moves`);
   a longer one is a wall.
4. **Ground rows** (in :func:`sfl_core.pipeline.estimate`): a found mover's lowest rows that the
   ground fit took (feet, tyres, bumpers) move with it, as a kept box's do.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ..frames import apply_transform
from ..ops.boxes import PointTree, box_point_pairs, grown_box, points_in_boxes
from ..ops.knn import NNIndex
from ..ops.planar_icp import apply_planar_motion, planar_icp
from ..ops.robust import tukey_weights
from ..preprocess.normals import NormalsOnDemand
from .anchors import fit_rectangle, segments
from .config import MoversConfig
from .distance import plane_residual


FAILED, PASSED, FEW_ROWS, SPLIT = 0, 1, 2, 3
"""How a candidate leaves the screen (:func:`_screen`)."""


@dataclass(frozen=True, eq=False)
class Movers:
    """What :func:`find_movers` found: J objects.

    boxes: (J,7) source frame, each object's rectangle; motion: (J,3) [yaw, tx, ty] relative to
    the ego motion (about the box's ego-moved centre, target frame), the labeller's box motion;
    rows: J arrays of the source file's rows each object moves; gains: (J,) how much lower (m)
    the object's mean distance to the target is under its motion than under the ego motion.
    """

    boxes: np.ndarray
    motion: np.ndarray
    rows: tuple[np.ndarray, ...]
    gains: np.ndarray
    refits: tuple[str, ...] = ()
    """For each box given to refit: ``"keep"`` its motion, ``"move"`` to ``refit_motion``, or
    ``"drop"`` it (its motion is one it cannot make)."""
    refit_motion: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(R,3) the new motions of the refitted boxes (NaN where not ``"move"``)."""
    faces: tuple[bool, ...] = ()
    """For each box given as a face (``faces`` of :func:`find_movers`): whether its motion is one
    the scans show (False: a wall or fence slid along itself; the box should stand)."""
    joins: tuple[tuple[int, np.ndarray], ...] = ()
    """``(k, rows)``: rows of ``points1`` that move with moving box k of ``moving`` (its index
    there): a part of that object its box left out (a far car's roof), which its motion fits."""

    @property
    def n(self) -> int:
        """Number of movers found."""
        return len(self.boxes)


def _none(n_refits: int = 0) -> Movers:
    return Movers(np.zeros((0, 7)), np.zeros((0, 3)), (), np.zeros(0), ("keep",) * n_refits,
                  np.full((n_refits, 3), np.nan))


def _distance(pts: np.ndarray, index: NNIndex, normals: np.ndarray, config: MoversConfig, *,
              slack: float | None = None) -> np.ndarray:
    """Each row's distance to the target as this pass scores it, ``(P,)``: :func:`plane_residual`
    with a 1 % point-to-point part, truncated at ``tau``, the tangential ``slack`` (``config.slack``
    unless given). pts: (P,3) target frame; index, normals: the target rows and their normals."""
    return plane_residual(pts, index, normals, mix=0.01, tau=config.tau,
                          slack=config.slack if slack is None else slack)


def find_movers(
    points1: np.ndarray,
    free: np.ndarray,
    ground1: np.ndarray,
    points2: np.ndarray,
    ego_T: np.ndarray,
    config: MoversConfig,
    *,
    sample_rows: np.ndarray,
    index: NNIndex,
    tgt_normals: np.ndarray,
    hints: tuple[np.ndarray, np.ndarray] | None = None,
    refits: tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray] | None = None,
    moving: tuple[np.ndarray, np.ndarray] | None = None,
    faces: tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray] | None = None,
    sensor: tuple[float, float, float] = (0.0, 0.0, 0.0),
    max_length: float | None = None,
) -> Movers:
    """Find movers among the source rows ``free`` (module docstring).

    points1: (N,3) every row of the source file, sensor frame, z up. free: (N,) bool the rows that
    may move (finite, non-ground, inside the crop, not moved by a kept box); ground1: (N,) bool
    the ground rows (the local ground height). points2: (M,3) the target's finite non-ground rows
    inside the crop, target frame. ego_T: (4,4) source -> target. sample_rows: (n,) the rows of
    ``points1`` the optimiser sampled; index, tgt_normals: the KD-tree over the sampled target and
    its normals. hints: optional (boxes (H,7), motions (H,3)) the optimiser held moving.
    refits: optional (rows (R arrays), boxes (R,7), motions (R,3)) of kept boxes to register again
    at full resolution (small ones, whose sampled rows are too few to trust; see :func:`_refit`).
    moving: optional (boxes (K,7), motions (K,3)) of the kept moving boxes, whose motion a
    candidate beside one may share (:func:`_join_moving`).
    faces: optional (rows (F arrays), boxes (F,7), motions (F,3)) of kept moving boxes to check
    as faces (:func:`_face_moves`).
    sensor: (3,) the lidar's position (normals face it).
    max_length: optional, only candidates whose own rows span less than this (m) on both sides
    are looked at (the next-scan step wants pedestrian-sized objects only).
    """
    n_refits = 0 if refits is None else len(refits[1])
    if not config.enabled or len(points2) < 10:
        return _none(n_refits)
    # What each scan saw along its rays; the ray indexes are built on first use, once for the
    # face verdicts and the registrations.
    ends = _Views(points1[np.isfinite(points1).all(axis=1) & ~ground1], points2, sensor, config)
    face_ok = () if faces is None else tuple(_face_moves(points1[rows], box, motion, ego_T, ends, config)
                                             for rows, box, motion in zip(*faces))
    ground = _GroundHeight(points1, ground1)
    groups, hint_of = _candidates(points1, free, ground, sample_rows, ego_T, index, tgt_normals, hints, config)
    rects = [fit_rectangle(points1[grp], pad=0.3) for grp in groups]
    if config.dense:
        dense = _dense_candidates(points1, free, ground, points2, ego_T, rects, config, sensor)
        groups = groups + dense
        rects = rects + [fit_rectangle(points1[grp], pad=0.3) for grp in dense]
    if max_length is not None:
        # The rectangles are padded by 0.3 m a side (and raised to min_size).
        on = [g for g, r in enumerate(rects) if max(r[3], r[4]) < max_length + 0.6]
        hint_of = {k: hint_of[g] for k, g in enumerate(on) if g in hint_of}
        groups, rects = [groups[g] for g in on], [rects[g] for g in on]
    if not groups and not n_refits:
        return replace(_none(), faces=face_ok)
    movable = np.flatnonzero(free)
    tree = PointTree(points1[movable])  # every candidate's full-resolution rows come from it
    b, q = box_point_pairs(tree, np.asarray(rects))  # sorted by box
    cores = np.split(movable[q], np.searchsorted(b, np.arange(1, len(rects))))
    target, normals = _local_target(points2, points1, ego_T, rects + ([] if refits is None else list(refits[1])),
                                    config, sensor)
    if target is None:
        return replace(_none(n_refits), faces=face_ok)
    rng = np.random.default_rng(0)
    actions, new_motion = [], np.full((n_refits, 3), np.nan)
    for r in range(n_refits):
        rows, box, motion = refits[0][r], refits[1][r], refits[2][r]
        action, m = _refit(points1[rows], box, motion, ego_T, target, normals, config, rng, ends)
        actions.append(action)
        if m is not None:
            new_motion[r] = m
    if not groups:
        return Movers(np.zeros((0, 7)), np.zeros((0, 3)), (), np.zeros(0), tuple(actions), new_motion, face_ok)
    claimed = np.zeros(len(points1), bool)
    extent = (points2[:, :2].min(axis=0), points2[:, :2].max(axis=0))  # the target's crop
    joins = _join_moving(points1, cores, moving, ego_T, target, normals, config) if moving is not None else []
    for _, rows in joins:
        claimed[rows] = True
    shifts, how = _screen(points1, cores, rects, hint_of, ego_T, target, normals, config, rng)
    passed = how != FAILED
    boxes, motions, taken_rows, gains = [], [], [], []

    def join_found(pieces) -> None:
        """Pieces beside a mover found here that its motion fits join it."""
        if not boxes:
            return
        for j, rows in _join_moving(points1, [p[~claimed[p]] for p in pieces], (np.asarray(boxes), np.asarray(motions)),
                                    ego_T, target, normals, config):
            claimed[rows] = True
            taken_rows[j] = np.union1d(taken_rows[j], rows)
            boxes[j] = grown_box(boxes[j], points1[rows])

    on = np.flatnonzero(passed)
    for g, rows in zip(on, _object_rows(points1, movable, tree, ground, [rects[g] for g in on],
                                        [cores[g] for g in on], config)):
        rows = rows[~claimed[rows]]
        join_found([rows])
        rows = rows[~claimed[rows]]
        if how[g] == SPLIT:
            rows = _moving_part(points1, rows, ego_T, target, normals, shifts[g], config)
        if len(rows) < config.min_points:
            continue
        box = fit_rectangle(points1[rows], pad=0.1)
        if not _plausible(points1[rows], box, config):
            continue
        if how[g] == FEW_ROWS and max(box[3], box[4]) >= config.small_length > max(rects[g][3], rects[g][4]) - 0.6:
            continue  # let through as a few-row small object, it grew into a part of something larger
        fitted = _verify(points1[rows], box, ego_T, target, normals, shifts[g], hint_of.get(g), config, rng, ends)
        if fitted is None:
            continue
        motion, gain = fitted
        if not _face_moves(points1[rows], box, motion, ego_T, ends, config, across=False, target=target,
                           extent=extent):
            continue
        if how[g] == SPLIT and np.hypot(motion[1], motion[2]) < config.split_min_motion:
            continue  # a part chosen for fitting a shift needs a clearer step than a whole object
        claimed[rows] = True
        boxes.append(box)
        motions.append(motion)
        taken_rows.append(rows)
        gains.append(gain)
    join_found([cores[g] for g in np.flatnonzero(~passed)])
    joined = tuple(joins)
    if not boxes:
        return Movers(np.zeros((0, 7)), np.zeros((0, 3)), (), np.zeros(0), tuple(actions), new_motion, face_ok,
                      joined)
    return Movers(np.asarray(boxes), np.asarray(motions), tuple(taken_rows), np.asarray(gains), tuple(actions),
                  new_motion, face_ok, joined)


def _join_moving(points1, cores, moving, ego_T, index, normals, config) -> list[tuple[int, np.ndarray]]:
    """``[(k, rows)]``: the candidates' rows (``cores``, rows of ``points1``) within ``join_reach``
    of moving box k (``moving`` = (boxes (K,7), motions (K,3)), motion relative to the ego motion
    about the box's ego-moved centre) that its motion brings to the target clearly better than
    the ego motion does (``min_gain``, ``max_ratio``): the rest of an object its box left out."""
    boxes, motions = moving
    if len(boxes) == 0:
        return []
    grown = np.asarray(boxes, dtype=np.float64).copy()
    grown[:, 3:6] += 2 * config.join_reach
    reach = 0.5 * np.hypot(grown[:, 3], grown[:, 4]) * (1 + 1e-9) + 1e-9  # a grown box's x-y circle
    out, taken = [], np.zeros(len(points1), bool)
    for rows in cores:
        rows = rows[~taken[rows]]
        if len(rows) < config.min_points:
            continue
        pts = points1[rows]
        # Only the boxes whose circle meets the rows' x-y bounds can hold one of them.
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        gap = np.maximum(0.0, np.maximum(lo - grown[:, :2], grown[:, :2] - hi))
        near_boxes = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= reach)
        if len(near_boxes) == 0:
            continue
        inside = points_in_boxes(pts, grown[near_boxes])
        inside = np.where(inside >= 0, near_boxes[inside], -1)
        for k in np.unique(inside[inside >= 0]):
            near = rows[inside == k]
            if len(near) < config.min_points:
                continue
            warped = apply_transform(ego_T, points1[near], dtype=np.float64)
            centre = apply_transform(ego_T, boxes[k][None, :3], dtype=np.float64)[0]
            d0 = _distance(warped, index, normals, config).mean()
            d1 = _distance(apply_planar_motion(warped, centre, motions[k]), index, normals, config).mean()
            if d0 - d1 >= config.min_gain and d1 <= config.max_ratio * d0:
                out.append((int(k), near))
                taken[near] = True
    return out


def _moving_part(points1, rows, ego_T, index, normals, shift, config) -> np.ndarray:
    """The rows of an object (``rows`` of ``points1``) that move with it when it is one piece
    with something standing, sorted: those the x-y ``shift (2,)`` brings at least ``split_gain``
    closer to the target than the ego motion leaves them, and every row of the object within
    ``split_eps`` of one of them (the edges of the sides that slide along themselves). Joining
    more of a side, through chains of rows the shift does not hurt, let a distant facade's
    piece through as a mover (measured on the ICP-Flow demo pair): the part stays near its
    evidence."""
    from scipy.spatial import cKDTree

    warped = apply_transform(ego_T, points1[rows], dtype=np.float64)
    d0 = _distance(warped, index, normals, config)
    d1 = _distance(warped + np.array([shift[0], shift[1], 0.0]), index, normals, config)
    core = d0 - d1 >= config.split_gain
    if not core.any():
        return rows[:0]
    near, _ = cKDTree(points1[rows[core]]).query(points1[rows], distance_upper_bound=config.split_eps)
    return rows[np.isfinite(near)]


def _face_axis(pts: np.ndarray, box: np.ndarray, config: MoversConfig) -> tuple[np.ndarray, float] | None:
    """``(u (2,), length)`` when the rows ``pts (P,3)`` of rectangle ``box`` are a single face:
    within ``face_thickness`` of the line along the box's heading ``u`` and longer (m, the rows'
    extent along ``u``) than ``max_face_length``; None otherwise."""
    if len(pts) < 3:
        return None
    u = np.array([np.cos(box[6]), np.sin(box[6])])
    xy = pts[:, :2]
    length = float(np.ptp(xy @ u))
    if float(np.ptp(xy @ np.array([-u[1], u[0]]))) >= config.face_thickness or length <= config.max_face_length:
        return None
    return u, length


def _face_moves(pts, box, motion, ego_T, ends, config, *, across: bool = True, target: NNIndex | None = None,
                extent: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
    """Whether a motion (``motion`` (3,) [yaw, tx, ty] relative to the ego motion) is one the
    rows ``pts (P,3)`` (source frame) of rectangle ``box`` can show. A single face (see
    :func:`_face_axis`) that moves mostly along itself shows that only at its ends: it moves when
    it is at most ``end_length`` long and both ends are its own outline in both scans (a car's
    side), not when it is longer or its ends are cut (a fence, a facade: the scans sample it at
    other places, and the optimiser's slack lets it slide). One that moves mostly across itself
    moves when ``across`` (a kept box's motion, which the optimiser found against the whole
    scene); a face this pass finds moving across itself is the scan pattern (``max_face_length``).
    With ``target`` (the target rows), a face moving along itself must also have left the stretch
    of its old place behind it (:func:`_left_behind`): a piece of a facade or of a row of parked
    cars slid one gap along matches its neighbour, and is still where it was. With ``extent``
    (the x-y corners (2,), (2,) of the target's crop), it must lie, at both places, half a metre
    inside it: a wall that runs out of the crop seems to slide with the sensor."""
    face = _face_axis(pts, box, config)
    if face is None:
        return True
    u, _ = face
    if not _moves_along(u, motion[1:3], config):
        return across
    still = apply_transform(ego_T, pts, dtype=np.float64)
    moved = still + np.array([motion[1], motion[2], 0.0])
    if extent is not None:
        lo, hi = np.asarray(extent[0]) + 0.5, np.asarray(extent[1]) - 0.5
        xy = np.concatenate([still[:, :2], moved[:, :2]])
        if not np.all((xy > lo) & (xy < hi)):
            return False
    if target is not None and _left_behind(still, u, motion[1:3], target) > config.max_left_behind:
        return False
    return ends.ends_free(pts, moved, u, max_length=config.end_length)


def _moves_along(u: np.ndarray, shift: np.ndarray, config: MoversConfig) -> bool:
    """Whether an x-y ``shift (2,)`` runs mostly along the direction ``u (2,)``: longer along it
    than across it, and than ``min_motion``."""
    along, across = abs(float(shift @ u)), abs(float(shift @ np.array([-u[1], u[0]])))
    return along > max(config.min_motion, across)


def _left_behind(still: np.ndarray, u: np.ndarray, shift: np.ndarray, target: NNIndex, near: float = 0.2) -> float:
    """The share of an object's rows ``still (P,3)`` (target frame, ego motion alone) in the
    stretch its x-y ``shift (2,)`` along ``u (2,)`` vacates (the rear ``|shift . u|`` of it, less
    ``near``) that still have a target row within ``near`` (m, about the scan lines' spacing at
    30 m): about 0 for a car that drove on, about 1 for something standing."""
    step = float(shift @ u)
    s = still[:, :2] @ (u if step > 0 else -u)  # along the motion
    rear = s <= s.min() + abs(step) - near
    if rear.sum() < 3:
        return 0.0
    d, _ = target.query(still[rear], distance_upper_bound=near)
    return float(np.isfinite(d).mean())


def _plausible(pts: np.ndarray, box: np.ndarray, config: MoversConfig) -> bool:
    """Whether an object's rows ``pts (P,3)`` in rectangle ``box`` can be a mover: no larger than
    ``max_size``, not a single face longer than ``end_length`` (a wall; a shorter one may be a
    car's side, judged by :func:`_face_moves` once its motion is known), not at the sensor."""
    if np.any(box[3:6] > np.asarray(config.max_size)) or np.hypot(box[0], box[1]) < config.min_range:
        return False
    face = _face_axis(pts, box, config)
    return face is None or face[1] <= config.end_length


def _local_target(points2, points1, ego_T, rects, config, sensor, reach: float = 2.5):
    """``(index, normals)`` of the target rows within reach of any candidate (its rectangle's
    half-diagonal, the grown object, the search and the truncation), normals from those rows."""
    from scipy.spatial import cKDTree

    centres = apply_transform(ego_T, np.array([r[:3] for r in rects]), dtype=np.float64)
    radii = np.array([0.5 * np.hypot(r[3], r[4]) for r in rects]) + reach + config.search + config.tau
    lists = cKDTree(points2[:, :2]).query_ball_point(centres[:, :2], radii, return_sorted=False)
    near = np.unique(np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64))
    if len(near) < 10:
        return None, None
    index = NNIndex(points2[near].astype(np.float64))
    # Normals of the rows a search reaches only (about one in eight of them).
    return index, NormalsOnDemand(index.target, knn=12, sensor_origin=sensor, tree=index.tree)


class _GroundHeight:
    """Each row's height (m) above the median height of its ``k`` nearest ground rows in x-y."""

    def __init__(self, points: np.ndarray, ground: np.ndarray, k: int = 6, most: int = 20000) -> None:
        from scipy.spatial import cKDTree

        g = points[ground & np.isfinite(points).all(axis=1)]
        if len(g) > most:
            g = g[np.linspace(0, len(g) - 1, most).astype(np.int64)]
        self.points, self.k, self.ground = points, k, g
        self.tree = cKDTree(g[:, :2]) if len(g) >= k else None
        finite = np.isfinite(points[:, 2])
        self.lowest = float(points[finite, 2].min()) if finite.any() else 0.0
        self.known = np.full(len(points), np.nan)  # each row's height, once asked for

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        if self.tree is None or len(rows) == 0:
            return self.points[rows, 2].astype(np.float64) - self.lowest
        todo = np.unique(rows[np.isnan(self.known[rows])])
        if len(todo):
            _, idx = self.tree.query(self.points[todo, :2], k=self.k)
            self.known[todo] = self.points[todo, 2].astype(np.float64) - np.median(self.ground[idx, 2], axis=1)
        return self.known[rows]


def _object_rows(points1, movable, tree, ground, rects, cores, config, reach: float = 2.5) -> list[np.ndarray]:
    """Each candidate's full-resolution rows, sorted: the movable rows near its rectangle (one of
    ``rects``, a (K,7) array, grown by ``reach``), below the top of ``max_size`` above the
    ground, in the connected pieces (``segment_eps`` apart at most) that touch the rectangle
    itself (its ``cores``: the movable rows inside it, one array per candidate). One box query
    and one ground lookup serve every candidate; the pieces are each candidate's own, within
    its grown rectangle."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 7)
    if len(rects) == 0:
        return []
    wide = rects.copy()
    wide[:, 3:5] += 2 * reach
    b, q = box_point_pairs(tree, wide)  # sorted by box, then row
    used, inv = np.unique(q, return_inverse=True)
    low = (ground(movable[used]) < config.max_size[2])[inv.reshape(-1)]
    b, near = b[low], movable[q[low]]
    # Rows a few cm apart join anyway: connect one row per small voxel (a car beside the sensor
    # has 20k rows and millions of pairs within ``segment_eps``), then give each row its voxel's
    # piece. Voxels join within ``segment_eps`` plus a voxel's diagonal, so that every pair of
    # rows closer than ``segment_eps`` still joins (a piece only grows, and a grown piece is less
    # often a plausible mover).
    cell = config.segment_eps / 10.0
    keys = np.floor(points1[near] / cell).astype(np.int64)
    radius = config.segment_eps + np.sqrt(3.0) * cell
    cuts = np.searchsorted(b, np.arange(len(rects) + 1))
    out = []
    for k in range(len(rects)):
        at = slice(cuts[k], cuts[k + 1])
        rows, key = near[at], keys[at]
        inside = np.isin(rows, cores[k])
        if not inside.any():
            out.append(rows[:0])
            continue
        _, first, voxel = np.unique(_voxel_ids(key), return_index=True, return_inverse=True)
        centres = (key[first] + 0.5) * cell  # within half a diagonal of each of the voxel's rows
        pairs = cKDTree(centres).query_pairs(radius, output_type="ndarray")
        graph = csr_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(first), len(first)))
        _, labels = connected_components(graph, directed=False)
        labels = labels[voxel.reshape(-1)]
        out.append(rows[np.isin(labels, labels[inside])])
    return out


def _candidates(points1, free, ground, sample_rows, ego_T, index, tgt_normals, hints, config):
    """``(groups, hints)``: the sample rows of every candidate (a list of (S,) row arrays) and the
    hinted motion of some of them ({candidate: (3,)})."""
    rows = np.unique(sample_rows[free[sample_rows]])
    height = ground(rows)
    rows = rows[(height >= config.min_height) & (height < config.max_size[2])]
    groups, hint_of = [], {}
    if len(rows) >= config.min_residual_rows:
        warped = apply_transform(ego_T, points1[rows], dtype=np.float64)
        d = _distance(warped, index, tgt_normals, config, slack=config.detect_slack)
        labels = segments(points1[rows], eps=config.segment_eps)
        for sid in np.unique(labels[labels >= 0]):
            members = np.flatnonzero(labels == sid)
            if len(members) < config.min_residual_rows or np.median(d[members]) < config.residual:
                continue
            ext = points1[rows[members]].max(axis=0) - points1[rows[members]].min(axis=0)
            if np.hypot(ext[0], ext[1]) > np.hypot(*config.max_size[:2]):
                continue
            groups.append(rows[members])
    if hints is not None and len(hints[0]):
        inside = points_in_boxes(points1[rows], hints[0], margin=0.2) if len(rows) else np.zeros(0, np.int64)
        # The segments are disjoint: which one holds each row answers their overlaps at once.
        n_segments = len(groups)
        segment_of = np.full(len(points1), n_segments, dtype=np.int64)
        for g, grp in enumerate(groups):
            segment_of[grp] = g
        for k in range(len(hints[0])):
            members = rows[inside == k]
            if len(members) < config.min_residual_rows:
                continue
            share = np.bincount(segment_of[members], minlength=n_segments + 1)[:n_segments] / len(members)
            overlap = [int(g) for g in np.flatnonzero(share > 0.3)] + [
                g for g in range(n_segments, len(groups)) if np.isin(members, groups[g]).mean() > 0.3]
            if overlap:
                hint_of.setdefault(overlap[0], hints[1][k])
            else:
                hint_of[len(groups)] = hints[1][k]
                groups.append(members)
    order = sorted(range(len(groups)), key=lambda g: -len(groups[g]))[: config.max_candidates]
    return [groups[g] for g in order], {i: hint_of[g] for i, g in enumerate(order) if g in hint_of}


def _voxel_rows(points: np.ndarray, rows: np.ndarray, cell: float) -> np.ndarray:
    """One row of ``rows`` per ``cell``-sized voxel of ``points`` (the first in row order), sorted."""
    if len(rows) == 0:
        return rows
    _, first = np.unique(_voxel_ids(np.floor(points[rows] / cell).astype(np.int64)), return_index=True)
    return np.sort(rows[first])


def _voxel_ids(key: np.ndarray) -> np.ndarray:
    """One int64 per row of integer voxel coordinates ``key (P,3)`` (P >= 1), equal exactly when
    the rows' voxels are."""
    key = key - key.min(axis=0)
    span = key.max(axis=0) + 1
    return (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]


def _dense_candidates(points1, free, ground, points2, ego_T, rects, config, sensor) -> list[np.ndarray]:
    """Candidates the sample cannot show: the connected pieces of every free row (one per
    ``dense_voxel`` voxel) that no sample candidate already covers, scored against the whole
    target scan (one row per half-size voxel, with its normals) as
    :func:`_candidates` scores the sample, and holding at least ``dense_min_rows`` voxels.

    A pedestrian at 20 m has a dozen rows and one or two of them sampled, a far car twenty;
    here every one of their voxels counts. rects: the sample candidates' rectangles (list of
    (7,) boxes); their rows are not looked at twice. Returns at most ``dense_candidates`` row
    arrays (rows of ``points1``), the farthest from the target first."""
    rows = _voxel_rows(points1, np.flatnonzero(free), config.dense_voxel)
    if len(rows) == 0:
        return []
    height = ground(rows)
    rows = rows[(height >= config.min_height) & (height < config.max_size[2])]
    if len(rows) < config.dense_min_rows:
        return []
    if rects:
        rows = rows[points_in_boxes(points1[rows], np.asarray(rects)) < 0]
        if len(rows) < config.dense_min_rows:
            return []
    warped = apply_transform(ego_T, points1[rows], dtype=np.float64)
    target = points2[_voxel_rows(points2, np.arange(len(points2)), config.dense_voxel / 2)].astype(np.float64)
    index = NNIndex(target)
    normals = NormalsOnDemand(target, knn=12, sensor_origin=sensor, tree=index.tree)
    d = _distance(warped, index, normals, config, slack=config.detect_slack)
    labels = segments(points1[rows], eps=config.segment_eps, min_points=1)
    out, score = [], []
    diag = np.hypot(*config.max_size[:2])
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    for members in np.split(order, cuts):
        median = float(np.median(d[members]))
        if len(members) < config.dense_min_rows or median < config.residual:
            continue
        ext = np.ptp(points1[rows[members]], axis=0)
        if np.hypot(ext[0], ext[1]) > diag:
            continue
        out.append(rows[members])
        score.append(median)
    return [out[i] for i in np.argsort(-np.asarray(score), kind="stable")[: config.dense_candidates]]


def _screen(points1, objects, rects, hint_of, ego_T, index, normals, config, rng, per_object: int = 60):
    """``(shifts (G,2), how (G,) int8)``: every candidate object's best x-y shift (by one batched
    translation ICP of at most ``per_object`` of its rows from no motion, and one from the
    hints), and how it goes on: ``FAILED`` (not verified), ``PASSED`` the gain test, ``FEW_ROWS``
    (an object of a few rows, or one the ego motion leaves far from every target row, whose step
    the verification's grid looks for) or ``SPLIT`` (its
    rows the shift brings closer go on alone, see :func:`_moving_part`)."""
    G = len(objects)
    picked = [o if len(o) <= per_object else np.sort(rng.choice(o, per_object, replace=False)) for o in objects]
    group = np.concatenate([np.full(len(o), i) for i, o in enumerate(picked)])
    sizes = np.bincount(group, minlength=G)
    warped = apply_transform(ego_T, points1[np.concatenate(picked)], dtype=np.float64)

    def rows_cost(shift):
        moved = warped + np.column_stack([shift[group], np.zeros(len(group))])
        return _distance(moved, index, normals, config)

    def mean_of(d):
        return np.bincount(group, weights=d, minlength=G) / np.maximum(sizes, 1)

    def cost(shift):
        return mean_of(rows_cost(shift))

    still = rows_cost(np.zeros((G, 2)))  # each row's distance under the ego motion
    base = mean_of(still)
    # Damped and undamped: damping keeps a few rows' unobserved direction from jumping, and slows
    # a long step along a weakly observed one (a cyclist's 0.44 m); the better of the two stays.
    best = _batched_shift_icp(warped, group, np.zeros((G, 2)), index, normals, damping=0.0)
    best_cost = cost(best)
    damped = _batched_shift_icp(warped, group, np.zeros((G, 2)), index, normals)
    c = cost(damped)
    better = c < best_cost
    best[better], best_cost[better] = damped[better], c[better]
    if hint_of:
        # From the hints too, on the hinted candidates' rows only.
        hinted = np.array(sorted(hint_of))
        on = np.isin(group, hinted)
        local = np.searchsorted(hinted, group[on])
        start = np.array([hint_of[g][1:3] for g in hinted], dtype=np.float64)
        shift = np.zeros((G, 2))
        shift[hinted] = _batched_shift_icp(warped[on], local, start, index, normals)
        c = cost(np.where(np.isin(np.arange(G), hinted)[:, None], shift, best))
        better = c < best_cost
        best[better], best_cost[better] = shift[better], c[better]
    gain = np.array([_min_gain(r, config, pad=0.3) for r in rects])
    passed = (sizes >= config.min_points) & (base - best_cost >= np.minimum(gain, config.screen_gain)) \
        & (best_cost <= config.max_ratio * base) & (np.linalg.norm(best, axis=1) >= config.min_motion)
    # An object of a few rows has too few normals for one ICP from no motion to find its step (a
    # far pedestrian's 18 rows): it goes to the verification's grid when the ego motion leaves
    # it far enough from the target.
    n_rows = np.array([len(o) for o in objects])
    few = (n_rows <= per_object) | ((gain == config.small_min_gain) & (n_rows <= config.small_verify_rows))
    # So has an object the ego motion leaves far from every target row (a car at 15 m passing at
    # 8 m/s: its mean distance is most of the truncation), where the ICP found no neighbours to
    # start from.
    far = (base >= config.tau / 2) & (base - best_cost < gain)
    how = np.where(passed, PASSED, FAILED).astype(np.int8)
    how[~passed & (few | far) & (sizes >= config.min_points) & (base >= gain)] = FEW_ROWS
    # A slow mover beside something that stands (a car's corner by a bush) is one candidate whose
    # standing rows hide the moving rows' gain: the rows the shift brings clearly closer make a
    # part of their own, verified alone.
    open_ = (how == FAILED) & (sizes >= config.min_points) & (np.linalg.norm(best, axis=1) >= config.min_motion)
    if open_.any():
        row_gain = still - rows_cost(best)
        part = row_gain >= config.split_gain
        n_part = np.bincount(group, weights=part, minlength=G)
        part_gain = np.bincount(group, weights=np.where(part, row_gain, 0.0), minlength=G) / np.maximum(n_part, 1)
        how[open_ & (n_part >= config.split_share * sizes) & (n_part >= config.min_points / 2)
            & (part_gain >= 2 * gain)] = SPLIT
    return best, how


def _batched_shift_icp(pts, group, start, index, normals, distances=(0.5, 0.2), iterations: int = 6,
                       damping: float = 0.1):
    """One x-y shift per group of ``pts (P,3)``: robust point-to-plane ICP of all groups at once
    (one KD query per step), from ``start (G,2)``."""
    G = len(start)
    shift = start.astype(np.float64).copy()
    tgt = index.target[:, :3]
    for dist in distances:
        for _ in range(iterations):
            y = pts + np.column_stack([shift[group], np.zeros(len(group))])
            _, idx = index.query(y, distance_upper_bound=dist)
            ok = idx < index.n
            if not ok.any():
                break
            g, n = group[ok], normals[idx[ok]]
            r = ((y[ok] - tgt[idx[ok]]) * n).sum(1)
            w = tukey_weights(r, dist / 2.0)
            nx, ny = n[:, 0], n[:, 1]
            # Damped (Levenberg-Marquardt): a direction the group's normals barely observe (a
            # pedestrian's few rows, one face) takes a small step instead of a 0.5 m jump.
            damp = damping * np.bincount(g, w, G) + 1e-6
            hxx = np.bincount(g, w * nx * nx, G) + damp
            hxy = np.bincount(g, w * nx * ny, G)
            hyy = np.bincount(g, w * ny * ny, G) + damp
            gx, gy = np.bincount(g, w * nx * r, G), np.bincount(g, w * ny * r, G)
            det = hxx * hyy - hxy * hxy
            step = -np.column_stack([hyy * gx - hxy * gy, hxx * gy - hxy * gx]) / det[:, None]
            step = np.clip(step, -0.5, 0.5)
            shift += step
            if np.abs(step).max() < 1e-4:
                break
    return shift


@dataclass(frozen=True, eq=False)
class _Fit:
    """An object's registration at full resolution: its mean distance under the ego motion
    (``base``), the best motion found and its mean distance, that motion's observed part, and the
    mean distance of any motion (``cost``)."""

    base: float
    best: np.ndarray
    best_cost: float
    observed: np.ndarray
    cost: object
    min_gain: float
    hidden_of: object = None
    """A function of no arguments giving the share of the object's old place the target scan hides
    (:meth:`_Views.hidden_share`), asked only when the rest of the verdict passes (the ray
    indexes it needs are built on first use); None: nothing hides it."""
    min_step: float = 0.0
    """The least step (m) its observed part must make beyond ``min_motion`` (see ``few_spacing``)."""
    whole: bool = False
    """Give the whole registered shift as the motion, not only its observed part (a small object:
    the verdict still asks its observed part to move; see :func:`_register`)."""

    @property
    def gain(self) -> float:
        return self.base - self.best_cost

    @cached_property
    def hidden(self) -> float:
        """The share of the object's old place the target scan hides (0 without ``hidden_of``)."""
        return 0.0 if self.hidden_of is None else float(self.hidden_of())

    def passes(self, config: MoversConfig) -> bool:
        """The verdict of the module docstring."""
        return (self.gain >= self.min_gain and self.best_cost <= config.max_ratio * self.base
                and float(np.hypot(*self.observed)) >= max(config.min_motion, self.min_step)
                and self.hidden <= config.max_hidden)

    @property
    def motion(self) -> np.ndarray:
        shift = self.best[1:] if self.whole else self.observed
        return np.array([self.best[0], shift[0], shift[1]])


def _verify(pts, box, ego_T, index, normals, shift, hint, config, rng, ends=None):
    """``(motion (3,), gain)`` of an object's full-resolution rows ``pts (P,3)`` (source frame)
    when a motion passes the verdict of the module docstring, else None."""
    fit = _register(pts, box, ego_T, index, normals, shift, hint, config, rng, ends)
    return (fit.motion, fit.gain) if fit is not None and fit.passes(config) else None


def _register(pts, box, ego_T, index, normals, shift, hint, config, rng, ends=None) -> _Fit | None:
    """Register an object's full-resolution rows ``pts (P,3)`` (source frame) onto the target
    (``index``, ``normals``: the full-resolution target rows and their normals) from no motion,
    ``shift`` (2,), ``hint`` (3,) or None and a coarse grid; None when the ego motion already
    explains the rows (mean distance under ``min_gain``). ends: optional :class:`_Views` of
    both scans (see :func:`_observed_shift`)."""
    full = pts
    if len(pts) > config.sample_points:
        pts = pts[rng.choice(len(pts), config.sample_points, replace=False)]
    warped = apply_transform(ego_T, pts, dtype=np.float64)  # (P, 3) target frame
    centre = apply_transform(ego_T, box[None, :3], dtype=np.float64)[0]
    # A small object of a few rows (a far pedestrian) has no faces to slide along, and normals
    # from a dozen neighbours mix its sides: it is scored point to point (no tangential slack)
    # and registered by a robust point-to-point shift.
    few = len(full) < config.few_rows and max(box[3], box[4]) < config.small_length
    slack = 0.0 if few else config.slack

    def cost(m):
        d = _distance(apply_planar_motion(warped, centre, m), index, normals, config, slack=slack)
        return float(d.mean())

    def grid_cost(shifts, rows):
        """Mean distance of ``warped[rows]`` moved by each x-y shift of ``shifts (S,2)``, ``(S,)``."""
        moved = warped[rows][None, :, :] + np.concatenate([shifts, np.zeros((len(shifts), 1))], 1)[:, None, :]
        d = _distance(moved.reshape(-1, 3), index, normals, config, slack=slack)
        return d.reshape(len(shifts), len(rows)).mean(axis=1)

    base = cost(np.zeros(3))
    if base < config.min_gain:
        return None
    fit_yaw = box[3] >= config.yaw_length
    reach = min(_max_motion(box, config), config.few_max_motion) if few else _max_motion(box, config)
    starts = [np.zeros(3), np.array([0.0, *shift])] + _grid_starts(grid_cost, reach, config, rng, len(warped))
    if hint is not None and np.all(np.isfinite(hint)):
        starts.append(np.array([hint[0] if fit_yaw else 0.0, hint[1], hint[2]]))
    best, best_cost = np.zeros(3), base
    paths: list[list[np.ndarray]] = []  # where each registered start stood after each stage
    for m0 in starts:
        if np.hypot(m0[1], m0[2]) > reach:
            continue
        if few:
            m = np.array([0.0, *_point_shift(warped, index, m0[1:])])
        else:
            m = _staged_icp(warped, index, normals, centre, m0, fit_yaw, paths)
            if m is None:
                continue  # on an earlier start's path: it ends where that one did
        if abs(m[0]) > config.max_yaw or np.hypot(m[1], m[2]) > reach:
            continue
        c = cost(m)
        if c < best_cost:
            best, best_cost = m, c
    min_step = 0.0
    if few:
        observed = best[1:].copy()  # a point-to-point fit of a compact object observes every direction
        # Point to point, a few rows of something standing match the target's rows one scan
        # column on (the two scans sample it at different azimuths): a step must be clearly
        # longer than the rows' own spacing.
        from scipy.spatial import cKDTree

        if len(full) >= 2:
            spacing = float(np.median(cKDTree(full).query(full, k=2)[0][:, 1]))
            min_step = config.few_spacing * spacing
    else:
        best, best_cost = _slide(best, best_cost, cost, _end_rows(full, box, config), ego_T, centre, box, reach,
                                 index, normals, config)
        moved = apply_planar_motion(warped, centre, best)
        free = None if ends is None else (lambda u: ends.ends_free(pts, moved, u, max_length=config.end_length))
        observed = _observed_shift(moved, index, normals, best[1:], config, free_ends=free)
    step = float(np.hypot(best[1], best[2]))
    hidden_of = None if ends is None else (lambda: ends.hidden_share(warped, step))
    # A small object has no face longer than itself to slide along: once its observed part shows
    # that it moves, its whole registered step is the motion (projecting a pedestrian's step on
    # the one direction its few normals observe turns it).
    return _Fit(base=base, best=best, best_cost=best_cost, observed=observed, cost=cost,
                min_gain=_min_gain(box, config, face=_face_axis(full, box, config), shift=best[1:]),
                hidden_of=hidden_of, min_step=min_step,
                whole=max(box[3], box[4]) < config.small_length)


def _staged_icp(warped, index, normals, centre, start, fit_yaw, paths, *, distances=(0.5, 0.25, 0.1),
                same_start: float = 0.02, same_stage: float = 1e-3) -> np.ndarray | None:
    """Robust point-to-plane ICP of ``warped (P,3)`` from ``start`` (3,), stage by stage
    (``distances``), as one :func:`planar_icp` call over them would; None when the start lies
    within ``same_start`` (m, same yaw) of an earlier start of ``paths`` or a stage ends within
    ``same_stage`` (m and rad) of where an earlier start's same stage ended: it would end where
    that one did (measured on the real pairs: every start within 2 cm of an earlier one ended
    within 2 mm of it, and a third of the starts are such). paths: the stage ends of the
    earlier starts, one list per start; this start's are added."""
    for path in paths:
        if abs(path[0][0] - start[0]) < 1e-3 and np.hypot(*(path[0][1:] - start[1:])) < same_start:
            return None
    m, path = np.asarray(start, dtype=np.float64), [np.asarray(start, dtype=np.float64)]
    for s, dist in enumerate(distances):
        m = planar_icp(warped, index, normals, centre=centre, init=m, distances=(dist,), iterations=10, tol=1e-4,
                       fit_yaw=fit_yaw)
        if any(np.abs(other[s + 1] - m).max() < same_stage for other in paths):
            return None
        path.append(m)
    paths.append(path)
    return m


def _point_shift(pts: np.ndarray, index: NNIndex, start: np.ndarray, distances=(0.5, 0.25, 0.12),
                 iterations: int = 8) -> np.ndarray:
    """Robust point-to-point x-y shift ``(2,)`` of ``pts (P,3)`` onto the target from ``start (2,)``:
    each step moves by the median offset to the nearest target rows within the stage's distance."""
    shift = np.asarray(start, dtype=np.float64).copy()
    tgt = index.target[:, :3]
    for dist in distances:
        for _ in range(iterations):
            y = pts + np.array([shift[0], shift[1], 0.0])
            _, idx = index.query(y, distance_upper_bound=dist)
            ok = idx < index.n
            if ok.sum() < 3:
                break
            step = np.median(tgt[idx[ok], :2] - y[ok, :2], axis=0)
            shift += step
            if np.abs(step).max() < 1e-4:
                break
    return shift


def _end_rows(pts: np.ndarray, box: np.ndarray, config: MoversConfig) -> np.ndarray:
    """The rows of ``pts (P,3)`` within ``end_reach`` of either end of the object along its long
    side (at most ``sample_points``, evenly spaced in row order), the rows that show a motion
    along it."""
    s = pts[:, :2] @ np.array([np.cos(box[6]), np.sin(box[6])])
    near = pts[(s - s.min() < config.end_reach) | (s.max() - s < config.end_reach)]
    if len(near) > config.sample_points:
        near = near[np.linspace(0, len(near) - 1, config.sample_points).astype(np.int64)]
    return near


def _slide(best, best_cost, cost, ends, ego_T, centre, box, reach, index, normals, config):
    """``(motion, cost)``: ``best`` slid along the object's long side to where its end rows
    ``ends (E,3)`` (source frame, :func:`_end_rows`) fit the target point to point (no
    tangential slack), when the full cost is at most ``slide_tolerance`` higher there.

    Along a side its faces lie in, an object is registered by its ends only, and the scoring
    distance's tangential slack leaves its position there flat over about twice the slack (a car
    passing side-on lands anywhere in a 0.2 m band, or more when few sampled rows are ends); the
    point-to-point distance of the end rows is sharp."""
    u = np.array([np.cos(box[6]), np.sin(box[6])])
    if len(ends) < config.min_points:
        return best, best_cost
    warped = apply_transform(ego_T, ends, dtype=np.float64)
    n = int(round(config.slide_reach / config.slide_step))
    tries = [np.array([best[0], *(best[1:] + t * u)]) for t in np.arange(-n, n + 1) * config.slide_step]
    tries = [m for m in tries if np.hypot(m[1], m[2]) <= reach]
    if not tries:
        return best, best_cost

    def sharp(m):
        moved = apply_planar_motion(warped, centre, m)
        return float(_distance(moved, index, normals, config, slack=config.slide_slack).mean())

    slid = tries[int(np.argmin([sharp(m) for m in tries]))]
    c = cost(slid)
    return (slid, min(c, best_cost)) if c <= best_cost + config.slide_tolerance else (best, best_cost)


def _refit(pts, box, motion, ego_T, index, normals, config, rng, ends=None):
    """What to do with a small kept box: ``("move", new motion (3,))`` when a registration at full
    resolution fits its rows clearly better than its own motion, ``("drop", None)`` when its own
    motion is one the object cannot make (a pedestrian matched to another object) and nothing
    better passes, else ``("keep", None)``."""
    fit = _register(pts, box, ego_T, index, normals, np.asarray(motion[1:3]), motion, config, rng, ends)
    if fit is None:
        return "drop", None  # the ego motion explains the rows already
    own = fit.cost(np.asarray(motion, dtype=np.float64)) if np.hypot(motion[1], motion[2]) <= _max_motion(box, config) \
        else np.inf  # a motion the object cannot make matched it to another one
    if fit.passes(config) and own - fit.best_cost >= config.min_gain:
        return "move", fit.motion
    if not np.isfinite(own):
        return "drop", None
    return "keep", None


def _min_gain(box: np.ndarray, config: MoversConfig, *, pad: float = 0.1, face: tuple | None = None,
              shift: np.ndarray | None = None) -> float:
    """The gain (m) a motion of an object of rectangle ``box`` (its rows padded by ``pad``) must
    bring: ``small_min_gain`` for pedestrian-sized ones, whose slow steps lower a mean distance
    by little, and for a single face (``face``, see :func:`_face_axis`) whose x-y ``shift`` runs
    along itself, whose rows but the ends slide along it at no cost (its ends then decide, see
    :func:`_face_moves`); else ``min_gain``."""
    small = max(box[3], box[4]) - 2 * pad < config.small_length - 0.2
    if face is not None and shift is not None:
        small |= _moves_along(face[0], shift, config)
    return config.small_min_gain if small else config.min_gain


def _max_motion(box: np.ndarray, config: MoversConfig) -> float:
    """The longest motion (m per scan) an object of rectangle ``box`` can make."""
    return config.small_max_motion if max(box[3], box[4]) < config.small_length else config.search + 0.5


def _grid_starts(cost, reach: float, config, rng, n: int, keep: int = 2) -> list[np.ndarray]:
    """The ``keep`` best x-y shifts of a coarse grid over ``reach`` (at most ``config.search``;
    every shift scored in one query, on at most 60 rows)."""
    rows = rng.choice(n, min(n, 60), replace=False)
    half = min(reach, config.search)
    offs = np.arange(-half, half + 1e-9, min(config.search_step, half / 2))
    grid = np.stack(np.meshgrid(offs, offs, indexing="ij"), -1).reshape(-1, 2)
    scores = cost(grid, rows)
    return [np.array([0.0, *grid[i]]) for i in np.argsort(scores, kind="stable")[:keep]]


def _observed_shift(moved, index, normals, shift, config, *, free_ends=None) -> np.ndarray:
    """``shift (2,)`` without its components along directions the object's inliers do not observe.

    The information of a direction u is the mean of ``(n . u)^2`` over the moved rows, counting
    the rows whose point-to-plane residual is an inlier (below half the truncation): about 1 for
    a face across u, 0 for surfaces parallel to it, which slide along u at no cost. A direction
    without that information is still observed when ``free_ends(u)`` says the object is short
    along u and both its ends along u are its own silhouette in both scans: a cyclist seen
    side-on shows its motion along its face at its front and back, a wall piece cut out by a
    passing car does not.
    """
    _, idx = index.query(moved, distance_upper_bound=config.tau)
    ok = idx < index.n
    if ok.sum() < 5:
        return np.zeros(2)
    n = normals[idx[ok]]
    r = ((moved[ok] - index.target[idx[ok], :3]) * n).sum(1)
    inl = np.abs(r) < config.tau / 2
    if inl.sum() < 5:
        return np.zeros(2)
    nxy = n[inl, :2]
    info = nxy.T @ nxy / len(moved)
    val, vec = np.linalg.eigh(info)
    out = np.zeros(2)
    for lam, u in zip(val, vec.T):
        if lam >= config.min_information or (free_ends is not None and abs(float(u @ shift)) >= config.min_motion
                                              and free_ends(u)):
            out += u * float(u @ shift)
    return out


class _Views:
    """What each scan saw along its sensor rays (:mod:`sfl_core.ops.occlusion`), for an object's
    rows: whether its ends are its own outline, whether its old place is hidden. The ray indexes
    of both scans are built on first use."""

    def __init__(self, points1, points2, sensor, config: MoversConfig) -> None:
        self._scans, self._rays, self.sensor, self.config = (points1, points2), None, sensor, config

    @property
    def rays(self):
        from ..ops.occlusion import RayIndex

        if self._rays is None:
            self._rays = tuple(RayIndex(p, self.sensor) for p in self._scans)
        return self._rays

    def ends_free(self, src: np.ndarray, moved: np.ndarray, u: np.ndarray, *, max_length: float | None = None) -> bool:
        """Whether an object (rows ``src (P,3)`` source frame, ``moved (P,3)`` target frame) is at
        most ``max_length`` (default ``max_face_length``) long along the x-y direction ``u`` and
        both its ends along it are its own silhouette in both scans."""
        limit = self.config.max_face_length if max_length is None else max_length
        if float(np.ptp(src[:, :2] @ u)) > limit:
            return False
        return all(_ends_free(p, u, rays, self.config) for p, rays in zip((src, moved), self.rays))

    def hidden_share(self, old: np.ndarray, motion: float) -> float:
        """The share of an object's rows at their old place in the target frame ``old (P,3)`` (the
        ego motion alone) that something in the target scan hides: a return along their ray
        nearer by more than ``end_margin`` plus the object's own ``motion`` (m, so that the
        object at its new place does not count)."""
        return float(self.rays[1].nearer_along(old, angle=self.config.end_angle,
                                               margin=self.config.end_margin + motion).mean())


def _ends_free(pts: np.ndarray, u: np.ndarray, rays, config: MoversConfig, per_end: int = 8) -> bool:
    """Whether nothing nearer hides the space just beyond either end of ``pts (P,3)`` along the
    x-y direction ``u``: at most ``end_occluded`` of the probes a little beyond each end (at a few
    heights) have a return in front of them."""
    s = pts[:, :2] @ u
    step = np.array([u[0], u[1], 0.0])
    for sign, edge in ((-1.0, s.min()), (1.0, s.max())):
        end = pts[np.abs(s - edge) < config.end_band]
        end = end[np.argsort(end[:, 2], kind="stable")]
        end = end[np.unique(np.linspace(0, len(end) - 1, min(len(end), per_end)).astype(np.int64))]
        probes = np.concatenate([end + sign * d * step for d in config.end_probes])
        if rays.nearer_along(probes, angle=config.end_angle, margin=config.end_margin).mean() > config.end_occluded:
            return False
    return True
