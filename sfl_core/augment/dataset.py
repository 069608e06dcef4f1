"""A torch ``Dataset`` of freshly augmented training samples ``(pc1, pc2, flow)``, as the paper trains.

Each item draws a new augmentation (:func:`~sfl_core.augment.labels.augment`) of one source and
samples ``n_points`` of its usable rows (finite, and not ground when the source has a ground mask)
with the same indices for pc1 and pc2, without replacement when there are enough rows (else every
row once plus random repeats). With ``shuffle_pc2`` the rows of pc2 are permuted; ``flow`` stays
aligned with ``pc1`` (``pc1[i] + flow[i]`` is the target of ``pc1[i]``).

Randomness: item ``i`` of epoch ``e`` uses ``SeedSequence(seed, spawn_key=(e, i))``, so a sample
depends only on (seed, epoch, index), never on the worker that loads it or on load order; call
:meth:`AugmentedFlowDataset.set_epoch` before each epoch for fresh draws (with non-persistent
workers). ``seed=None`` draws from fresh OS entropy on every load instead.

Sources (a list, mixed freely):

- a :class:`LabelSource`;
- ``(fit, points)`` or ``(fit, points, ground)``: a :class:`~sfl_core.labeller.fit.MotionFit` and
  its source rows ``(N,3)`` (array, :class:`~sfl_core.types.Scan` or
  :class:`~sfl_core.types.ScanPair`, whose ``ground1`` is used);
- ``(fit_path, pair_path)``: a fit saved by :func:`~sfl_core.labeller.fit.save_fit` and the pair
  file it was made from (read with :func:`~sfl_core.io.load_pair`);
- a path to an exported label-set sample ``.npz`` (:func:`read_label_export`).

Path sources are read on first use and cached by each worker.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import ScanFormatError
from ..io.npz import read_npz
from ..labeller.fit import MotionFit, load_fit
from ..types import ScanPair
from .config import AugmentConfig, resolve_augment_config
from .labels import _source_points, augment, generate_labels, warp_rows

#: Arrays an exported label-set sample must hold.
EXPORT_REQUIRED = ("pc1", "ego_T", "boxes", "box_T", "motion_prob", "point_box")


@dataclass(frozen=True, eq=False)
class LabelSource:
    """One pair ready for augmentation.

    fit: the motions; points: (N,3) float32 source rows, lidar frame (N = len(fit.point_box));
    usable: (N,) bool rows a sample may draw (finite, non-ground when known); name: for messages.
    """

    fit: MotionFit
    points: np.ndarray
    usable: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        n = self.fit.point_box.shape[0]
        if self.points.shape != (n, 3):
            raise ValueError(f"source {self.name!r}: points must have shape ({n}, 3), got {self.points.shape}")
        if self.usable.shape != (n,) or self.usable.dtype != np.bool_:
            raise ValueError(f"source {self.name!r}: usable must be a ({n},) bool array")


def _usable(points: np.ndarray, ground: np.ndarray | None, name: str) -> np.ndarray:
    usable = np.isfinite(points).all(axis=1)
    if ground is not None:
        ground = np.asarray(ground)
        if ground.shape != usable.shape:
            raise ValueError(f"source {name!r}: ground mask has shape {ground.shape}, expected {usable.shape}")
        usable &= ~ground.astype(bool)
    return usable


def from_fit(fit: MotionFit, points, ground: np.ndarray | None = None, *, name: str = "") -> LabelSource:
    """A :class:`LabelSource` from a fit and its source (array, Scan or ScanPair; a pair's ground1 is used)."""
    if isinstance(points, ScanPair):
        if ground is None:
            ground = points.ground1
        name = name or points.name
    pts = np.ascontiguousarray(_source_points(points, name), dtype=np.float32)
    return LabelSource(fit=fit, points=pts, usable=_usable(pts, ground, name), name=name)


def read_label_export(path: str | Path) -> LabelSource:
    """Read an exported label-set sample ``.npz`` as a :class:`LabelSource`.

    Required arrays: ``pc1 (N,3)``, ``ego_T (4,4)``, ``boxes (K,7)``, ``box_T (K,4,4)`` (composed,
    as in a fit), ``motion_prob (K,)``, ``point_box (N,) int`` (the fit's point-to-box assignment,
    -1 = ego only). Optional: ``ground (N,) bool`` (or ``ground1``), ``kept (K,) bool``. An sfl
    export also holds ``box``, the box that moves each row in that sample's own augmented label
    (-1 where the variant made its box static); the source is the fit, so ``box`` is not read.
    Raises :class:`~sfl_core.errors.ScanFormatError` naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such label export file")
    arrays = dict(read_npz(path))
    missing = [k for k in EXPORT_REQUIRED if k not in arrays]
    if missing:
        raise ScanFormatError(path, f"is not a label export: missing {', '.join(missing)}")
    pc1 = arrays["pc1"]
    if pc1.ndim != 2 or pc1.shape[1] < 3:
        raise ScanFormatError(path, f"pc1 must have shape (N, 3), got {pc1.shape}")
    pc1 = np.ascontiguousarray(pc1[:, :3], dtype=np.float32)
    n = pc1.shape[0]
    boxes = np.asarray(arrays["boxes"], dtype=np.float64)
    K = boxes.shape[0] if boxes.ndim == 2 else -1
    box = arrays["point_box"]
    checks = (
        (arrays["ego_T"].shape == (4, 4), f"ego_T must be (4, 4), got {arrays['ego_T'].shape}"),
        (boxes.ndim == 2 and boxes.shape[1] == 7, f"boxes must be (K, 7), got {boxes.shape}"),
        (arrays["box_T"].shape == (K, 4, 4), f"box_T must be ({K}, 4, 4), got {arrays['box_T'].shape}"),
        (arrays["motion_prob"].shape == (K,), f"motion_prob must be ({K},), got {arrays['motion_prob'].shape}"),
        (box.shape == (n,) and np.issubdtype(box.dtype, np.integer),
         f"point_box must be ({n},) int, got {box.dtype} {box.shape}"),
        (n == 0 or box.max(initial=-1) < K, f"point_box refers to a box index >= {K}"),
    )
    for ok, problem in checks:
        if not ok:
            raise ScanFormatError(path, problem)
    ego_T = np.asarray(arrays["ego_T"], dtype=np.float64)
    box_T = np.asarray(arrays["box_T"], dtype=np.float64)
    box = box.astype(np.int64)
    box = np.where(np.isfinite(pc1).all(axis=1), box, -1)
    counts = np.bincount(box[box >= 0], minlength=K)[:K].astype(np.int64)
    kept = counts > 0
    if "kept" in arrays:
        kept |= np.asarray(arrays["kept"], dtype=bool).reshape(K)
    flow = (warp_rows(pc1, ego_T, box_T, box) - pc1).astype(np.float32)
    try:
        fit = MotionFit(ego_T=ego_T, boxes=boxes, box_T=box_T,
                        motion_prob=np.asarray(arrays["motion_prob"], dtype=np.float64), kept=kept,
                        box_points=counts, point_box=box, flow=flow)
    except ValueError as exc:
        raise ScanFormatError(path, f"inconsistent label export ({exc})") from None
    ground = arrays.get("ground", arrays.get("ground1"))
    if ground is not None and ground.shape != (n,):
        raise ScanFormatError(path, f"ground must be ({n},) bool, got {ground.shape}")
    return LabelSource(fit=fit, points=pc1, usable=_usable(pc1, ground, str(path)), name=str(path))


def as_label_source(item) -> LabelSource:
    """Turn one of the source forms listed in the module docstring into a :class:`LabelSource`."""
    if isinstance(item, LabelSource):
        return item
    if isinstance(item, (str, Path)):
        return read_label_export(item)
    if isinstance(item, tuple) and len(item) in (2, 3):
        if isinstance(item[0], MotionFit):
            return from_fit(*item)
        if len(item) == 2 and all(isinstance(x, (str, Path)) for x in item):
            from ..io import load_pair

            fit, pair = load_fit(item[0]), load_pair(item[1])
            return from_fit(fit, pair, name=f"{item[0]} + {item[1]}")
    raise ValueError(
        f"cannot use {type(item).__name__} as a label source; give a LabelSource, (fit, points[, ground]), "
        "(fit_path, pair_path) or the path of an exported label-set .npz"
    )


def sample_rows(usable: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """``n_points`` source rows (int64) drawn from the True rows of ``usable (N,) bool``.

    Without replacement when there are enough rows; otherwise every usable row once, in random
    order, plus random repeats.
    """
    pool = np.flatnonzero(usable)
    if len(pool) == 0:
        raise ValueError("the source has no usable rows (all non-finite or ground)")
    if len(pool) >= n_points:
        return rng.choice(pool, size=n_points, replace=False)
    extra = rng.choice(pool, size=n_points - len(pool), replace=True)
    return rng.permutation(np.concatenate([pool, extra]))


class AugmentedFlowDataset(Dataset):
    """Training samples ``(pc1, pc2, flow)``, each ``(n_points, 3)`` float32 tensors (module docstring).

    sources: the pairs (forms in the module docstring); config: an AugmentConfig or preset name.
    n_points: rows per sample (8192 as in the paper's training); shuffle_pc2: permute pc2's rows.
    seed: base seed (None = fresh entropy on every load); repeats: items per source per epoch
    (default ``config.variants``). Item ``i`` uses source ``i % len(sources)``.
    """

    def __init__(
        self,
        sources,
        config: AugmentConfig | str = "paper",
        *,
        n_points: int = 8192,
        shuffle_pc2: bool = False,
        seed: int | None = 0,
        repeats: int | None = None,
    ) -> None:
        self.items = list(sources)
        if not self.items:
            raise ValueError("AugmentedFlowDataset needs at least one source")
        self.config = resolve_augment_config(config)
        if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 1:
            raise ValueError(f"n_points must be a positive integer, got {n_points!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
        self.repeats = self.config.variants if repeats is None else repeats
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) or self.repeats < 1:
            raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
        self.n_points = n_points
        self.shuffle_pc2 = bool(shuffle_pc2)
        self.seed = seed
        self.epoch = 0
        self._cache: dict[int, LabelSource] = {}

    def __len__(self) -> int:
        return len(self.items) * self.repeats

    def set_epoch(self, epoch: int) -> None:
        """Use the draws of ``epoch`` (a non-negative integer) from now on."""
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative integer, got {epoch!r}")
        self.epoch = epoch

    def source(self, index: int) -> LabelSource:
        """The source of item ``index`` (read and cached on first use)."""
        k = index % len(self.items)
        if k not in self._cache:
            self._cache[k] = as_label_source(self.items[k])
        return self._cache[k]

    def sample(self, index: int) -> dict:
        """Item ``index`` as numpy arrays plus what produced it.

        Returns a dict: ``pc1, pc2, flow`` (n_points, 3) float32 (pc2 shuffled when asked),
        ``rows`` (n_points,) int64 source rows of pc1, ``pc2_order`` (n_points,) int64 with
        ``pc2 == pc1_target[pc2_order]``, ``dynamic`` (n_points,) bool, and ``label`` (the
        :class:`~sfl_core.augment.labels.Label` before shuffling).
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self):
            raise IndexError(f"index {index!r} is out of range for {len(self)} items")
        src = self.source(int(index))
        if self.seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.epoch, int(index))))
        rows_rng, aug_rng, shuffle_rng = rng.spawn(3)
        try:
            rows = sample_rows(src.usable, self.n_points, rows_rng)
        except ValueError as exc:
            raise ValueError(f"source {src.name!r}: {exc}") from None
        label = generate_labels(src.points, src.fit, augment(src.fit, self.config, aug_rng), rows=rows)
        order = shuffle_rng.permutation(self.n_points) if self.shuffle_pc2 else np.arange(self.n_points)
        return {
            "pc1": label.pc1, "pc2": label.pc2[order], "flow": label.flow, "rows": rows,
            "pc2_order": order, "dynamic": label.dynamic, "label": label,
        }

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = self.sample(index)
        return torch.from_numpy(s["pc1"]), torch.from_numpy(np.ascontiguousarray(s["pc2"])), torch.from_numpy(s["flow"])
