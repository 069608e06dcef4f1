"""The preprocess stage: crop, ground removal, fixed-size sampling and normals for a scan pair.

``preprocess(pair, config)`` turns a :class:`~sfl_core.types.ScanPair` (every row of both files,
lidar frame) into a :class:`PreparedPair`: the sampled, in-crop, non-ground points of each scan,
their oriented normals, and the index map back to the original rows, so that anything computed on
the prepared points can be written back row by row.

Order of the steps, per scan: ground (fitted on the whole finite scan, where the fit sees the most
road), crop, sampling, normals. Rows with a non-finite coordinate, or marked invalid in the pair,
never enter any output.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..types import ScanPair
from .crop import CROP_MODES, CropMode, crop_mask
from .ground import GROUND_METHODS, GroundMethod, GroundParams, ground_mask
from .normals import estimate_normals
from .sampling import sample_indices


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of the preprocess stage (lengths in metres, lidar frame)."""

    crop_mode: CropMode = "box"
    """``"box"``: max(|x|,|y|) < crop_limit; ``"radius"``: sqrt(x^2+y^2) < crop_limit."""
    crop_limit: float = 35.0
    """Half-width of the crop box or radius of the crop disc (RSF: 35; newer scripts: 52)."""
    crop_z_limit: float | None = None
    """Also keep only |z| < crop_z_limit when set (RSF's cube: crop_z_limit = crop_limit)."""
    front_only: bool = False
    """Keep only the forward wedge x > 0, |azimuth| < front_fov_deg / 2 (camera-view benchmarks)."""
    front_fov_deg: float = 90.0
    """Full opening of the forward wedge, degrees."""
    ground_method: GroundMethod = "sectors"
    """``"sectors"`` (local planes on a polar grid), ``"ransac"`` (one plane), ``"height"`` or ``"none"``."""
    ground_distance: float = 0.2
    """Points less than this above the fitted ground surface are ground (sectors, ransac)."""
    height_cut: float = -1.4
    """Ground = z <= height_cut for ``ground_method="height"`` (RSF's KITTI value)."""
    ground_params: GroundParams = field(default_factory=GroundParams)
    """Tuning of the sector and RANSAC fits, see :class:`~sfl_core.preprocess.ground.GroundParams`."""
    n_points: int | None = 8192
    """Points sampled per scan; 0 or None keeps every non-ground point in the crop."""
    normals_knn: int = 30
    """Neighbours per normal (Open3D KNN; the max_nn of the hybrid search when a radius is set)."""
    normals_radius: float | None = None
    """Neighbourhood radius of the normals; None = plain KNN."""
    normals_before_sampling: bool = True
    """Estimate the sampled rows' normals from their neighbourhoods among all kept points (denser);
    False estimates them on the sampled points only (faster, noisier)."""
    sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where normals point towards: the sensor in the points' frame."""
    seed: int = 0
    """Seed of the sampling (scan 1 uses seed, scan 2 seed + 1) and of the RANSAC fit."""
    use_file_ground: bool = False
    """False: fit the ground here (what the labeller does). True: use ``pair.ground1/ground2`` when
    the pair has them (evaluation protocols), fitting only the scans that lack them."""

    def __post_init__(self) -> None:
        if self.crop_mode not in CROP_MODES:
            raise ValueError(f"crop_mode must be one of {', '.join(CROP_MODES)}, got {self.crop_mode!r}")
        if not self.crop_limit > 0:
            raise ValueError(f"crop_limit must be > 0 metres, got {self.crop_limit!r}")
        if self.crop_z_limit is not None and not self.crop_z_limit > 0:
            raise ValueError(f"crop_z_limit must be None or > 0 metres, got {self.crop_z_limit!r}")
        if not 0 < self.front_fov_deg <= 360:
            raise ValueError(f"front_fov_deg must be in (0, 360], got {self.front_fov_deg!r}")
        if self.ground_method not in GROUND_METHODS:
            raise ValueError(f"ground_method must be one of {', '.join(GROUND_METHODS)}, got {self.ground_method!r}")
        if not self.ground_distance > 0:
            raise ValueError(f"ground_distance must be > 0 metres, got {self.ground_distance!r}")
        if not isinstance(self.ground_params, GroundParams):
            raise ValueError(f"ground_params must be a GroundParams, got {type(self.ground_params).__name__}")
        if self.n_points is not None and (not isinstance(self.n_points, int) or self.n_points < 0):
            raise ValueError(f"n_points must be None or an int >= 0, got {self.n_points!r}")
        if not isinstance(self.normals_knn, int) or self.normals_knn < 3:
            raise ValueError(f"normals_knn must be an int >= 3, got {self.normals_knn!r}")
        if self.normals_radius is not None and not self.normals_radius > 0:
            raise ValueError(f"normals_radius must be None or > 0 metres, got {self.normals_radius!r}")
        if len(self.sensor_origin) != 3:
            raise ValueError(f"sensor_origin must be 3 numbers, got {self.sensor_origin!r}")


#: Named presets. Differences, all in the canonical lidar frame (z up):
#:
#: ``kitti``: Velodyne HDL-64E at 1.73 m, about 120k points per scan; RSF's cube crop
#: max(|x|,|y|,|z|) < 35 and its height cut -1.4 m when ``ground_method="height"`` is chosen.
#: ``argoverse2``: two VLP-32C stacked on the roof, sweeps in the ego frame, whose origin is the
#: rear axle about 0.33 m above the road, so the road is near z = -0.3 and the height cut is 0.0 m;
#: the sensors sit at (1.35, 0, 1.64) and (1.35, 0, 1.53) in that frame (the AV2 calibration), so
#: normals are oriented towards (1.35, 0, 1.58) (measured on the AV2 pair: EPE 0.0281 -> 0.0263).
#: ``nuscenes``: one HDL-32E at about 1.84 m, about 34k points per sweep: sparser rings, so wider
#: sectors, fewer supporting points per cell plane and fewer neighbours per normal.
#: ``fast``: the argoverse2 settings at 2048 points, normals from 16 neighbours among the sampled
#: points only, for tests and previews.
PREPROCESS_PRESETS: dict[str, PreprocessConfig] = {
    "kitti": PreprocessConfig(crop_z_limit=35.0, height_cut=-1.4),
    "argoverse2": PreprocessConfig(height_cut=0.0, sensor_origin=(1.35, 0.0, 1.58)),
    "nuscenes": PreprocessConfig(
        height_cut=-1.4,
        normals_knn=20,
        ground_params=GroundParams(n_sectors=24, min_points=5),
    ),
    "fast": PreprocessConfig(height_cut=0.0, n_points=2048, normals_knn=16, normals_before_sampling=False),
}


@dataclass(frozen=True, eq=False)
class PreparedPair:
    """A scan pair after preprocessing, with the index map back to the original rows.

    pc1: (n,3) float32, sampled in-crop non-ground points of scan 1, lidar frame.
    pc2: (m,3) float32, the same for scan 2 (its own frame, as in the pair).
    normals1 / normals2: (n,3) / (m,3) float32 unit normals, oriented towards the sensor.
    idx1 / idx2: (n,) / (m,) int64 rows of ``pair.pc1`` / ``pair.pc2``: pc1 == pair.pc1[idx1].
        Sorted; a row repeats only when the scan had fewer kept points than ``n_points``.
    ground1 / ground2: (N,) / (M,) bool over every row of the original scans (False for invalid rows).
    crop1 / crop2: (N,) / (M,) bool, rows inside the crop volume (False for invalid rows).
    flow: (n,3) float32 or None, the pair's flow at idx1 (whatever ``flow_kind`` the pair has).
    flow_kind: the pair's ``flow_kind`` ("none" when there is no flow).
    config: the settings used.
    timings: seconds per step, both scans together: keys ground, crop, sample, normals.
    notes: human-readable remarks (e.g. a file ground mask that was asked for but missing).
    """

    pc1: np.ndarray
    pc2: np.ndarray
    normals1: np.ndarray
    normals2: np.ndarray
    idx1: np.ndarray
    idx2: np.ndarray
    ground1: np.ndarray
    ground2: np.ndarray
    crop1: np.ndarray
    crop2: np.ndarray
    flow: np.ndarray | None
    config: PreprocessConfig
    timings: dict[str, float]
    flow_kind: str = "none"
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for k in ("1", "2"):
            pc, nrm, idx = getattr(self, "pc" + k), getattr(self, "normals" + k), getattr(self, "idx" + k)
            ground, crop = getattr(self, "ground" + k), getattr(self, "crop" + k)
            if not isinstance(pc, np.ndarray) or pc.ndim != 2 or pc.shape[1] != 3 or pc.dtype != np.float32:
                raise ValueError(f"pc{k} must be an (n, 3) float32 array")
            n = pc.shape[0]
            if not isinstance(nrm, np.ndarray) or nrm.shape != pc.shape or nrm.dtype != np.float32:
                raise ValueError(f"normals{k} must be a float32 array of shape {pc.shape}")
            if not isinstance(idx, np.ndarray) or idx.shape != (n,) or idx.dtype != np.int64:
                raise ValueError(f"idx{k} must be an int64 array of shape ({n},)")
            if not isinstance(ground, np.ndarray) or ground.ndim != 1 or ground.dtype != np.bool_:
                raise ValueError(f"ground{k} must be an (N,) bool array")
            if not isinstance(crop, np.ndarray) or crop.shape != ground.shape or crop.dtype != np.bool_:
                raise ValueError(f"crop{k} must be a bool array of shape {ground.shape}")
            if n and (idx.min() < 0 or idx.max() >= ground.shape[0]):
                raise ValueError(f"idx{k} must index rows 0..{ground.shape[0] - 1} of the original scan")
        if self.flow is not None and (
            not isinstance(self.flow, np.ndarray) or self.flow.shape != self.pc1.shape or self.flow.dtype != np.float32
        ):
            raise ValueError(f"flow must be None or a float32 array of shape {self.pc1.shape}")
        if not isinstance(self.config, PreprocessConfig):
            raise ValueError(f"config must be a PreprocessConfig, got {type(self.config).__name__}")

    @property
    def n1(self) -> int:
        """Number of prepared points of scan 1."""
        return int(self.pc1.shape[0])

    @property
    def n2(self) -> int:
        """Number of prepared points of scan 2."""
        return int(self.pc2.shape[0])


def resolve_config(config: PreprocessConfig | str) -> PreprocessConfig:
    """Return ``config`` itself, or the preset it names; unknown names raise ``ValueError``."""
    if isinstance(config, PreprocessConfig):
        return config
    if isinstance(config, str):
        if config not in PREPROCESS_PRESETS:
            raise ValueError(f"unknown preprocess preset {config!r}; expected one of {', '.join(PREPROCESS_PRESETS)}")
        return PREPROCESS_PRESETS[config]
    raise ValueError(f"config must be a PreprocessConfig or a preset name, got {type(config).__name__}")


def preprocess(pair: ScanPair, config: PreprocessConfig | str = "argoverse2") -> PreparedPair:
    """Crop, remove ground, sample and estimate normals for both scans of ``pair``.

    pair: the scans in the lidar frame (z up), every row of their files.
    config: a :class:`PreprocessConfig` or the name of one of :data:`PREPROCESS_PRESETS`.

    Raises ``ValueError`` when the pair is not in the lidar frame, or when no point of a scan
    survives the crop and ground removal (the message gives the count after each step).
    """
    cfg = resolve_config(config)
    if not isinstance(pair, ScanPair):
        raise ValueError(f"pair must be a ScanPair, got {type(pair).__name__}")
    label = f"pair {pair.name!r}" if pair.name else "pair"
    if pair.frame != "lidar":
        raise ValueError(
            f"{label} is in the {pair.frame!r} frame; preprocess works in the lidar frame (z up), "
            "so convert it when loading"
        )

    timings = {"ground": 0.0, "crop": 0.0, "sample": 0.0, "normals": 0.0}
    notes: list[str] = []
    out = {}
    for k, (pts, valid, file_ground) in enumerate(
        ((pair.pc1, pair.valid1, pair.ground1), (pair.pc2, pair.valid2, pair.ground2)), start=1
    ):
        valid = valid & np.isfinite(pts).all(axis=1)

        t = time.perf_counter()
        if cfg.use_file_ground and file_ground is not None:
            ground = file_ground & valid
        else:
            if cfg.use_file_ground:
                notes.append(f"pc{k} has no ground mask in the pair; the ground was fitted instead")
            ground = ground_mask(
                pts, method=cfg.ground_method, distance=cfg.ground_distance, height_cut=cfg.height_cut,
                params=cfg.ground_params, seed=cfg.seed,
            ) & valid
        timings["ground"] += time.perf_counter() - t

        t = time.perf_counter()
        crop = crop_mask(
            pts, mode=cfg.crop_mode, limit=cfg.crop_limit, z_limit=cfg.crop_z_limit,
            front_only=cfg.front_only, front_fov_deg=cfg.front_fov_deg,
        ) & valid
        keep = crop & ~ground
        timings["crop"] += time.perf_counter() - t

        n_keep = int(np.count_nonzero(keep))
        source = "file mask" if cfg.use_file_ground and file_ground is not None else f"method {cfg.ground_method!r}"
        if n_keep == 0:
            raise ValueError(
                f"{label}: no point of pc{k} survives preprocessing: {pts.shape[0]} rows, "
                f"{int(valid.sum())} finite, {int(crop.sum())} inside the crop "
                f"({cfg.crop_mode} {cfg.crop_limit} m), and all {int((ground & crop).sum())} of those are "
                f"ground ({source})"
            )

        t = time.perf_counter()
        kept_rows = np.flatnonzero(keep)
        if cfg.n_points:
            idx = sample_indices(keep, cfg.n_points, seed=cfg.seed + k - 1)
        else:
            idx = kept_rows.astype(np.int64)
        timings["sample"] += time.perf_counter() - t

        t = time.perf_counter()
        sampled = pts[idx]
        if cfg.normals_before_sampling:
            rows = np.searchsorted(kept_rows, idx)
            # Open3D's all-rows estimate is the faster one when most rows are wanted anyway.
            subset = len(idx) < len(kept_rows) // 2
            normals = estimate_normals(
                pts[kept_rows], knn=cfg.normals_knn, radius=cfg.normals_radius, sensor_origin=cfg.sensor_origin,
                at=rows if subset else None,
            )
            if not subset:
                normals = normals[rows]
        else:
            normals = estimate_normals(
                sampled, knn=cfg.normals_knn, radius=cfg.normals_radius, sensor_origin=cfg.sensor_origin
            )
        timings["normals"] += time.perf_counter() - t
        out[k] = (sampled.astype(np.float32, copy=False), normals, idx, ground, crop)

    flow = None
    if pair.flow is not None:
        flow = pair.flow[out[1][2]].astype(np.float32, copy=False)
    return PreparedPair(
        pc1=out[1][0], pc2=out[2][0], normals1=out[1][1], normals2=out[2][1],
        idx1=out[1][2], idx2=out[2][2], ground1=out[1][3], ground2=out[2][3],
        crop1=out[1][4], crop2=out[2][4], flow=flow, config=cfg, timings=timings,
        flow_kind=pair.flow_kind, notes=tuple(notes),
    )
