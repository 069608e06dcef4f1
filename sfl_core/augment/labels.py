"""Global-local motion augmentation and exact pseudo-labels (paper sections 3.3-3.4, eqs. 5-8).

From a :class:`~sfl_core.labeller.fit.MotionFit` (conventions in its module docstring) and its
source cloud, :func:`augment` draws one noisy set of motions and :func:`generate_labels` warps the
real source with them. Column vectors throughout, ``p' = R p + t``; every transform is ``(4,4)``
float64 and rigid.

Let ``ego_T = [R, t]`` (source -> target) and, for box k, ``L_k = box_T[k] @ inv(ego_T)`` its own
motion in the target frame (the fit's ``box_T`` is the composed transform, ego first).

- Ego noise (eqs. 5-6): ``xi = a u``, ``M = exp(xi^)`` (Rodrigues), ``R* = R M``, ``t* = t +
  delta_t``; ``ego* = [R*, t*]``. ``M`` acts in the source frame (z up) before the ego motion.
- Box noise: with ``c*_k = ego* @ c_k`` the box centre after the noisy ego motion and
  ``N_k = Rz(dyaw_k)`` about the vertical axis through ``c*_k``,
  ``L*_k = Tr(delta_t_k) @ L_k @ N_k`` and the points of box k move by ``T*_k = L*_k @ ego*``.
  ``N_k`` fixes ``c*_k``, so the rotation noise never moves the box centre: its centre lands at
  ``L_k @ c*_k + delta_t_k`` whatever ``dyaw_k``.
- Motion probabilities: ``P*_M = clip(P_M + noise, 0, 1)``; box k is dynamic in the label iff it
  holds points (``fit.point_box == k`` for some row) and ``P*_M >= J``.
- Eq. 7: ``pc2 = PC*_T``: rows of dynamic boxes move by ``T*_k``, every other finite row
  (background, static boxes) by ``ego*``; optional jitter is added after (``traditional``).
- Eq. 8: ``flow = pc2 - pc1`` computed in float32, so it holds exactly, bit for bit.

Rows with non-finite coordinates stay in place with NaN ``pc2`` and ``flow``, so every array lines
up row by row with the source file. With the ``none`` preset the label's flow is the fit's flow
(to float32 rounding).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ..frames import apply_row_transforms, apply_transform
from ..labeller.fit import MotionFit
from ..ops.so3 import make_transform, rotation_about_point, se3_inverse, so3_exp, yaw_rotation
from ..types import Scan, ScanPair
from .config import AugmentConfig, resolve_augment_config
from .noise import NoiseDraw, draw_jitter, draw_noise, variant_rng


@dataclass(frozen=True, eq=False)
class AugmentedMotion:
    """One noisy draw of a fit's motions (see the module docstring for the formulas).

    ego_T: (4,4) float64 ego*, source -> target.
    box_local_T: (K,4,4) float64 L*_k, each box's noisy own motion in the target frame.
    box_T: (K,4,4) float64 T*_k = L*_k @ ego*, the composed transform of box k's points.
    motion_prob: (K,) float64 P*_M, clipped to [0, 1].
    threshold: J.
    has_points: (K,) bool, boxes the fit assigns at least one row to.
    dynamic_boxes: (K,) bool, ``has_points & (motion_prob >= threshold)``.
    noise: the raw draws (:class:`~sfl_core.augment.noise.NoiseDraw`).
    config: the config drawn from; n_rows: rows of the fit's source file.
    seed / variant: what the Generator was derived from (None when a Generator was passed).
    """

    ego_T: np.ndarray
    box_local_T: np.ndarray
    box_T: np.ndarray
    motion_prob: np.ndarray
    threshold: float
    has_points: np.ndarray
    dynamic_boxes: np.ndarray
    noise: NoiseDraw
    config: AugmentConfig
    n_rows: int
    seed: int | None = None
    variant: int | None = None

    @property
    def n_boxes(self) -> int:
        """K, the number of boxes of the fit."""
        return int(self.motion_prob.shape[0])


@dataclass(frozen=True, eq=False)
class Label:
    """One exact scene-flow label: a real source and its synthetic target (eqs. 7-8).

    pc1: (S,3) float32, the labelled source rows as in the file, lidar frame.
    pc2: (S,3) float32, PC*_T row-aligned with pc1, target frame (NaN on non-finite rows).
    flow: (S,3) float32, exactly ``pc2 - pc1``.
    rows: (S,) int64, the source-file row of each label row (``arange(N)`` for a full label).
    valid: (S,) bool, rows with finite coordinates.
    dynamic: (S,) bool, rows moved by a dynamic box; box: (S,) int64 that box, -1 = background
        or a static box (moved by ``ego_T``).
    ego_T: (4,4) float64 ego*; box_T: (K,4,4) float64 T*_k, the transforms used.
    motion_prob: (K,) float64 P*_M; dynamic_boxes: (K,) bool; threshold: J.
    jitter_m: range of the per-point jitter (0 = the flow is rigid per box).
    config_name, seed, variant: what produced the label.
    """

    pc1: np.ndarray
    pc2: np.ndarray
    flow: np.ndarray
    rows: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    box: np.ndarray
    ego_T: np.ndarray
    box_T: np.ndarray
    motion_prob: np.ndarray
    dynamic_boxes: np.ndarray
    threshold: float
    jitter_m: float
    config_name: str
    seed: int | None
    variant: int | None

    def __post_init__(self) -> None:
        s = self.pc1.shape[0]
        for name in ("pc1", "pc2", "flow"):
            arr = getattr(self, name)
            assert arr.shape == (s, 3) and arr.dtype == np.float32, f"label {name} must be ({s}, 3) float32"
        for name in ("rows", "valid", "dynamic", "box"):
            assert getattr(self, name).shape == (s,), f"label {name} must have shape ({s},)"

    @property
    def n_points(self) -> int:
        """S, the number of labelled rows."""
        return int(self.pc1.shape[0])


def _source_points(source, name: str = "") -> np.ndarray:
    """The source rows (N,3) of an array, a :class:`Scan` or a :class:`ScanPair` (its pc1), as
    given; ``ValueError`` (naming the source when ``name`` is given) unless they are (N,3)."""
    if isinstance(source, ScanPair):
        pts = source.pc1
    elif isinstance(source, Scan):
        pts = source.points
    else:
        pts = np.asarray(source)
    if pts.ndim != 2 or pts.shape[1] != 3:
        what = f"source {name!r}: points" if name else "source points"
        raise ValueError(f"{what} must have shape (N, 3), got {pts.shape}")
    return pts


def _check_fit(fit: MotionFit) -> None:
    if not isinstance(fit, MotionFit):
        raise ValueError(f"fit must be a MotionFit, got {type(fit).__name__}")
    if not np.all(np.isfinite(fit.ego_T)):
        raise ValueError("fit.ego_T has non-finite entries")
    if not (np.all(np.isfinite(fit.box_T)) and np.all(np.isfinite(fit.boxes[:, :3]))):
        raise ValueError("fit.box_T or the fit's box centres have non-finite entries")
    if not np.all(np.isfinite(fit.motion_prob)):
        raise ValueError("fit.motion_prob has non-finite entries")


def _resolve_rng(rng, variant: int) -> tuple[np.random.Generator, int | None, int | None]:
    if isinstance(rng, np.random.Generator):
        return rng, None, None
    if isinstance(rng, bool) or not isinstance(rng, (int, np.integer)):
        raise ValueError(f"rng must be a numpy Generator or a non-negative integer seed, got {rng!r}")
    return variant_rng(int(rng), variant), int(rng), int(variant)


def augment(
    fit: MotionFit, config: AugmentConfig | str = "paper", rng: np.random.Generator | int = 0, *, variant: int = 0
) -> AugmentedMotion:
    """Draw one noisy version of ``fit``'s motions (module docstring); vectorised over boxes.

    fit: the fitted motions; config: an :class:`AugmentConfig` or a preset name.
    rng: a Generator, or an integer seed; with a seed, variant ``variant`` uses
        ``variant_rng(seed, variant)``, so each variant is reproducible on its own (``variant`` is
        not used with a Generator, and the result records seed and variant as None).
    """
    _check_fit(fit)
    cfg = resolve_augment_config(config)
    gen, seed, var = _resolve_rng(rng, variant)
    K = fit.boxes.shape[0]
    noise = draw_noise(gen, cfg, K)

    ego = np.asarray(fit.ego_T, dtype=np.float64)
    R, t = ego[:3, :3], ego[:3, 3]
    ego_star = make_transform(R @ so3_exp(noise.ego_rotvec), t + noise.ego_trans)

    box_T = np.asarray(fit.box_T, dtype=np.float64).reshape(K, 4, 4)
    own = box_T @ se3_inverse(ego)  # (K, 4, 4) L_k, target frame
    centres = apply_transform(ego_star, fit.boxes[:, :3], dtype=np.float64)  # (K, 3) c*_k
    spin = rotation_about_point(yaw_rotation(noise.box_yaw), centres) if K else np.zeros((0, 4, 4))
    own_star = own @ spin
    own_star[:, :3, 3] += noise.box_trans
    box_star = own_star @ ego_star
    box_star[:, 3, :] = (0.0, 0.0, 0.0, 1.0)

    prob = np.clip(np.asarray(fit.motion_prob, dtype=np.float64) + noise.prob_noise, 0.0, 1.0)
    pb = fit.point_box
    has_points = np.bincount(pb[pb >= 0], minlength=K)[:K] > 0 if K else np.zeros(0, bool)
    dynamic = has_points & (prob >= noise.threshold)
    return AugmentedMotion(
        ego_T=ego_star, box_local_T=own_star, box_T=box_star, motion_prob=prob, threshold=noise.threshold,
        has_points=has_points, dynamic_boxes=dynamic, noise=noise, config=cfg, n_rows=int(pb.shape[0]),
        seed=seed, variant=var,
    )


def _check_rows(rows, n: int) -> np.ndarray:
    r = np.asarray(rows)
    if r.ndim != 1 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"rows must be a 1-D integer array of source rows, got {r.dtype} {r.shape}")
    if len(r) and (r.min() < 0 or r.max() >= n):
        raise ValueError(f"rows must index the {n} source rows, got values in [{r.min()}, {r.max()}]")
    return r.astype(np.int64, copy=False)


def _finite_rows(p: np.ndarray) -> np.ndarray:
    """(N,) bool rows of a float64 (N,3) array whose three coordinates are finite."""
    return np.isfinite(p[:, 0] + p[:, 1] + p[:, 2])


def _warp(p: np.ndarray, finite: np.ndarray, ego_T: np.ndarray, box_T: np.ndarray, box: np.ndarray) -> np.ndarray:
    # einsum, not matmul: an (N,3) x (3,3) product through threaded BLAS stalls when the cores are
    # busy (data-loader workers), and is no faster when they are not.
    if finite.all():
        out = np.einsum("ij,nj->ni", ego_T[:3, :3], p) + ego_T[:3, 3]
    else:
        out = np.full(p.shape, np.nan)
        out[finite] = np.einsum("ij,nj->ni", ego_T[:3, :3], p[finite]) + ego_T[:3, 3]
    moved = np.flatnonzero(finite & (box >= 0))
    if len(moved):
        out[moved] = apply_row_transforms(box_T[box[moved]], p[moved])
    return out


def warp_rows(points: np.ndarray, ego_T: np.ndarray, box_T: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Move each row by its box's transform or by ``ego_T``: (S,3) float64, NaN on non-finite rows.

    points: (S,3) float, source frame; ego_T: (4,4); box_T: (K,4,4); box: (S,) int, -1 = ego.
    """
    p = np.asarray(points, dtype=np.float64)
    return _warp(p, _finite_rows(p), np.asarray(ego_T, np.float64), np.asarray(box_T, np.float64), np.asarray(box))


def generate_labels(source, fit: MotionFit, augmented: AugmentedMotion, *, rows=None) -> Label:
    """Warp the real source with one augmented motion: the label of eqs. 7-8.

    source: (N,3) float points, a :class:`Scan` or a :class:`ScanPair` (its pc1), the rows the
        fit was made on (N = len(fit.point_box)).
    rows: optional (S,) int source rows to label (default all N rows, in file order); any jitter
        of a row is the same whichever rows are asked for.
    """
    pts = _source_points(source)
    if not np.issubdtype(pts.dtype, np.floating):
        raise ValueError(f"source points must be floating point, got {pts.dtype}")
    n = fit.point_box.shape[0]
    if pts.shape[0] != n or augmented.n_rows != n:
        raise ValueError(f"source has {pts.shape[0]} rows, the fit {n} and the augmentation "
                         f"{augmented.n_rows}; they must be the same scan")
    if augmented.n_boxes != fit.boxes.shape[0]:
        raise ValueError(f"augmentation has {augmented.n_boxes} boxes but the fit has {fit.boxes.shape[0]}")
    r = np.arange(n, dtype=np.int64) if rows is None else _check_rows(rows, n)

    pc1 = np.array(pts if rows is None else pts[r], dtype=np.float32)
    p64 = pc1.astype(np.float64)
    valid = _finite_rows(p64)
    pb = fit.point_box if rows is None else fit.point_box[r]
    box = np.full(len(r), -1, dtype=np.int64)
    hit = np.flatnonzero(pb >= 0)
    hit = hit[valid[hit] & augmented.dynamic_boxes[pb[hit]]]
    box[hit] = pb[hit]
    warped = _warp(p64, valid, augmented.ego_T, augmented.box_T, box)
    cfg = augmented.config
    if cfg.jitter_m > 0:
        warped += draw_jitter(augmented.noise.jitter_seed, n, cfg)[r]
    pc2 = warped.astype(np.float32)
    flow = pc2 - pc1
    return Label(
        pc1=pc1, pc2=pc2, flow=flow, rows=r, valid=valid, dynamic=box >= 0, box=box,
        ego_T=augmented.ego_T, box_T=augmented.box_T, motion_prob=augmented.motion_prob,
        dynamic_boxes=augmented.dynamic_boxes, threshold=augmented.threshold, jitter_m=float(cfg.jitter_m),
        config_name=cfg.name, seed=augmented.seed, variant=augmented.variant,
    )


def make_label(source, fit: MotionFit, config: AugmentConfig | str = "paper", seed: int = 0,
               variant: int = 0, *, rows=None) -> Label:
    """Variant ``variant`` of ``seed``: ``generate_labels(source, fit, augment(fit, config, seed, variant=variant))``."""
    return generate_labels(source, fit, augment(fit, config, seed, variant=variant), rows=rows)


def label_variants(source, fit: MotionFit, config: AugmentConfig | str = "paper", seed: int = 0,
                   variants: int | None = None, *, rows=None) -> Iterator[Label]:
    """Yield variants ``0 .. variants-1`` of ``seed`` (default ``config.variants`` of them)."""
    cfg = resolve_augment_config(config)
    count = cfg.variants if variants is None else variants
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"variants must be a positive integer, got {count!r}")
    for v in range(int(count)):
        yield make_label(source, fit, cfg, seed, v, rows=rows)
