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

An ``sfl export`` folder (format ``npz``) is read with :meth:`AugmentedFlowDataset.from_export`,
either serving its samples as written (``mode="exported"``) or drawing fresh augmentations of each
pair's fit (``mode="augment"``, one source per pair: every variant file of a pair holds the same
fit on the same rows). Of the export's ``manifest.json`` only these keys are read:
``schema`` (``"sfl.export"``), ``schema_version`` (1), ``options.format`` (``"npz"``),
``options.variants``, ``options.points``, ``augment_config`` (an :class:`AugmentConfig` dict),
``pairs`` (its length) and ``samples[*].files``, ``.pair_id``, ``.fit_id``, ``.variant``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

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
#: The manifest of an ``sfl export`` folder, its schema name and the version this module reads.
EXPORT_MANIFEST = "manifest.json"
EXPORT_SCHEMA = "sfl.export"
EXPORT_SCHEMA_VERSION = 1
#: Export formats :meth:`AugmentedFlowDataset.from_export` reads.
DATASET_FORMATS = ("npz",)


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


@dataclass(frozen=True)
class ExportIndex:
    """What :func:`read_export_manifest` found in an ``sfl export`` folder.

    manifest: the manifest's path; files: every sample file, by pair id, then variant;
    file_pair: (len(files),) the position in ``pair_ids`` of each file's pair; pair_ids: the
    exported pairs, ascending; variants: samples per pair; points: source
    rows per sample the export asked for (0 = every row of the scoring region); augment_config:
    the export's augmentation config (a dict for :meth:`AugmentConfig.from_dict`).
    """

    manifest: Path
    files: tuple[Path, ...]
    file_pair: tuple[int, ...]
    pair_ids: tuple[int, ...]
    variants: int
    points: int
    augment_config: dict

    def pair_files(self, k: int) -> list[Path]:
        """The sample files of pair ``pair_ids[k]``, by variant."""
        return [f for f, j in zip(self.files, self.file_pair) if j == k]


def read_export_manifest(folder: str | Path) -> ExportIndex:
    """Read and check the manifest of the ``sfl export`` folder ``folder`` (keys read: module docstring).

    Raises ``FileNotFoundError`` naming the folder, manifest or sample file that is missing, and
    ``ValueError`` naming the manifest when it is not an sfl export manifest of a version this
    module reads, was written in a format other than ``npz``, or is inconsistent.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such export folder")
    path = folder / EXPORT_MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; {folder} is not an sfl export folder "
                                "(write one with `sfl export`)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable JSON manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != EXPORT_SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{path}: not an sfl export manifest (schema {found!r}, expected {EXPORT_SCHEMA!r})")
    if manifest.get("schema_version") != EXPORT_SCHEMA_VERSION:
        raise ValueError(f"{path}: export manifest version {manifest.get('schema_version')!r} is not supported "
                         f"(this sfl reads version {EXPORT_SCHEMA_VERSION})")
    try:
        options, samples, n_pairs = manifest["options"], manifest["samples"], len(manifest["pairs"])
        fmt, variants, points = options["format"], int(options["variants"]), int(options["points"])
        config = dict(manifest["augment_config"])
        entries = [(s["files"], int(s["pair_id"]), s.get("fit_id"), int(s["variant"])) for s in samples]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: malformed export manifest ({type(exc).__name__}: {exc})") from None
    if fmt not in DATASET_FORMATS:
        raise ValueError(f"{path}: the export was written in format {fmt!r}; AugmentedFlowDataset reads "
                         f"{' or '.join(map(repr, DATASET_FORMATS))} exports only (sfl export --format npz)")
    if len(entries) != n_pairs * variants or not entries:
        raise ValueError(f"{path}: lists {len(entries)} samples, expected {n_pairs} pairs x {variants} variants"
                         + (" (an empty export)" if not entries else ""))
    root = folder.resolve()
    files, file_pair, pair_ids, fits = [], [], [], {}
    for names, pid, fit_id, _ in sorted(entries, key=lambda e: (e[1], e[3])):
        if not isinstance(names, list) or len(names) != 1 or not str(names[0]).endswith(".npz"):
            raise ValueError(f"{path}: sample of pair {pid} should list one .npz file, got {names!r}")
        file = folder / names[0]
        if not file.resolve().is_relative_to(root):
            raise ValueError(f"{path}: sample file {names[0]!r} is outside the export folder")
        if not file.is_file():
            raise FileNotFoundError(f"{file}: sample file listed in {path} is missing")
        if pid not in fits:
            fits[pid] = fit_id
            pair_ids.append(pid)
        elif fits[pid] != fit_id:
            raise ValueError(f"{path}: the samples of pair {pid} come from different fits ({fits[pid]}, {fit_id})")
        files.append(file)
        file_pair.append(len(pair_ids) - 1)
    if len(pair_ids) != n_pairs:
        raise ValueError(f"{path}: samples of {len(pair_ids)} pairs, but {n_pairs} pairs listed")
    return ExportIndex(manifest=path, files=tuple(files), file_pair=tuple(file_pair), pair_ids=tuple(pair_ids),
                       variants=variants, points=points, augment_config=config)


def read_exported_sample(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one exported ``.npz`` sample as written (``pc1, pc2, flow`` (S,3) float32 checked;
    every other array passed through); :class:`~sfl_core.errors.ScanFormatError` naming the file."""
    arrays = dict(read_npz(path))
    missing = [k for k in ("pc1", "pc2", "flow") if k not in arrays]
    if missing:
        raise ScanFormatError(path, f"is not an exported sample: missing {', '.join(missing)}")
    shape = arrays["pc1"].shape
    for k in ("pc1", "pc2", "flow"):
        a = arrays[k]
        if a.ndim != 2 or a.shape[1] != 3 or a.shape != shape or a.dtype != np.float32:
            raise ScanFormatError(path, f"{k} must be (S, 3) float32 like pc1 {shape}, got {a.dtype} {a.shape}")
    return arrays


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


def _check_count(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


class AugmentedFlowDataset(Dataset):
    """Training samples ``(pc1, pc2, flow)``, each ``(n_points, 3)`` float32 tensors (module docstring).

    sources: the pairs (forms in the module docstring); config: an AugmentConfig or preset name.
    n_points: rows per sample (8192 as in the paper's training); shuffle_pc2: permute pc2's rows.
    seed: base seed (None = fresh entropy on every load); repeats: items per source per epoch
    (default ``config.variants``). Item ``i`` uses source ``i % len(sources)``.
    :meth:`from_export` reads an ``sfl export`` folder instead.

    Attributes besides the arguments: ``mode`` (``"augment"``: every item a fresh draw;
    ``"exported"``: an export's sample files as written), ``length`` (items per epoch) and, in
    exported mode, ``files`` (the sample file of each item).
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
        _check_count("n_points", n_points)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
        self.repeats = self.config.variants if repeats is None else repeats
        _check_count("repeats", self.repeats)
        self.n_points: int | None = n_points
        self.shuffle_pc2 = bool(shuffle_pc2)
        self.seed = seed
        self.epoch = 0
        self.mode: Literal["augment", "exported"] = "augment"
        self.length = len(self.items) * self.repeats
        self.files: tuple[Path, ...] = ()
        self._file_item: tuple[int, ...] = ()
        self._cache: dict[int, LabelSource] = {}

    @classmethod
    def from_export(
        cls,
        folder: str | Path,
        *,
        mode: Literal["exported", "augment"] = "exported",
        config: AugmentConfig | str | None = None,
        n_points: int | None = None,
        length: int | None = None,
        shuffle_pc2: bool = False,
        seed: int | None = 0,
    ) -> "AugmentedFlowDataset":
        """The samples of the ``sfl export`` folder ``folder`` (format ``npz``; checked by
        :func:`read_export_manifest`, whose errors name the missing or bad file).

        ``mode="exported"``: item ``i`` is the ``i``-th sample file (by pair id, then variant)
        as written: ``pc1, pc2, flow`` from the file, pc2's rows permuted only with
        ``shuffle_pc2``; ``len`` = pairs x variants. config, n_points and length do not apply.

        ``mode="augment"``: one source per pair, the fit its variant files share on the rows they
        were sampled on; every item draws a fresh augmentation with ``config`` (default: the
        export's own) on ``n_points`` rows (default: the export's ``points``); ``len`` = ``length``
        (default pairs x variants) and item ``i`` uses pair ``i % pairs``.

        seed, :meth:`set_epoch`: as in the constructor (item ``i`` of epoch ``e`` draws from
        ``(seed, e, i)``; in exported mode only pc2's permutation is drawn).
        """
        if mode not in ("exported", "augment"):
            raise ValueError(f"mode must be 'exported' or 'augment', got {mode!r}")
        export = read_export_manifest(folder)
        sources = [export.pair_files(k)[0] for k in range(len(export.pair_ids))]
        if mode == "exported":
            given = [name for name, value in (("config", config), ("n_points", n_points), ("length", length))
                     if value is not None]
            if given:
                raise ValueError(f"{', '.join(given)} only apply to mode='augment'; mode='exported' serves the "
                                 f"samples listed in {export.manifest} as written")
        if config is None:
            try:
                config = AugmentConfig.from_dict(export.augment_config)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{export.manifest}: bad augment_config ({exc})") from None
        if mode == "exported":
            ds = cls(sources, config, shuffle_pc2=shuffle_pc2, seed=seed, repeats=export.variants)
            ds.mode, ds.n_points = "exported", export.points or None
            ds.files, ds._file_item = export.files, export.file_pair
            return ds
        if n_points is None:
            if export.points == 0:
                raise ValueError(f"{export.manifest}: the export kept every row of each pair (points 0), so its "
                                 "pairs differ in size; pass n_points")
            n_points = export.points
        ds = cls(sources, config, n_points=n_points, shuffle_pc2=shuffle_pc2, seed=seed, repeats=export.variants)
        if length is not None:
            _check_count("length", length)
            ds.length = length
        return ds

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:
        """Use the draws of ``epoch`` (a non-negative integer) from now on."""
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative integer, got {epoch!r}")
        self.epoch = epoch

    def source(self, index: int) -> LabelSource:
        """The source of item ``index`` (read and cached on first use); from an export, the fit of
        the item's pair."""
        k = self._file_item[index] if self.mode == "exported" else index % len(self.items)
        if k not in self._cache:
            self._cache[k] = as_label_source(self.items[k])
        return self._cache[k]

    def sample(self, index: int) -> dict:
        """Item ``index`` as numpy arrays plus what produced it.

        Returns a dict: ``pc1, pc2, flow`` (n_points, 3) float32 (pc2 shuffled when asked),
        ``rows`` (n_points,) int64 source rows of pc1, ``pc2_order`` (n_points,) int64 with
        ``pc2 == pc1_target[pc2_order]``, ``dynamic`` (n_points,) bool, and ``label`` (the
        :class:`~sfl_core.augment.labels.Label` before shuffling). From an export, ``rows`` index
        the pair's exported sample (its own ``rows`` map them to the scan's rows). In exported mode
        the arrays are the file's: ``rows`` and ``dynamic`` as written, ``label`` None, and
        ``path`` the sample file.
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self):
            raise IndexError(f"index {index!r} is out of range for {len(self)} items")
        if self.seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.epoch, int(index))))
        rows_rng, aug_rng, shuffle_rng = rng.spawn(3)
        if self.mode == "exported":
            return self._exported_sample(int(index), shuffle_rng)
        src = self.source(int(index))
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

    def _exported_sample(self, index: int, shuffle_rng: np.random.Generator) -> dict:
        path = self.files[index]
        arrays = read_exported_sample(path)
        n = len(arrays["pc1"])
        order = shuffle_rng.permutation(n) if self.shuffle_pc2 else np.arange(n)
        pc2 = arrays["pc2"][order] if self.shuffle_pc2 else arrays["pc2"]
        return {
            "pc1": arrays["pc1"], "pc2": pc2, "flow": arrays["flow"], "rows": arrays.get("rows"),
            "pc2_order": order, "dynamic": arrays.get("dynamic"), "label": None, "path": path,
        }

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = self.sample(index)
        return torch.from_numpy(s["pc1"]), torch.from_numpy(np.ascontiguousarray(s["pc2"])), torch.from_numpy(s["flow"])
