"""The canonical pair file, and adapters that read published scene-flow pairs into a ScanPair.

Canonical file (``save_pair`` / ``load_pair``): one ``.npz`` with the arrays of
:class:`~sfl_core.types.ScanPair` under their field names (``pc1, pc2, valid1, valid2`` always;
``flow, ground1, ground2, dynamic, classes, instances, ego_T, intensity1, intensity2`` when set)
and ``meta``, a JSON string: ``{"schema": "sfl-pair", "version": 1, "flow_kind", "frame", "name",
"source", "timestamps", "notes"}``. It loads without pickle and round-trips exactly.

Adapters (``format=``), all returning a pair in the lidar frame (z up, x forward):

====================== ======================================================================
``canonical``          the file above, or any npz with ``pc1``/``pc2`` and canonical keys
``av2-log``            Argoverse 2 log folder with ``flow_labels.feather`` (official GT)
``av2-pair-npz``       a repacked AV2 pair: pc1, pc2, flow, classes, dynamic, is_ground_0, ego_motion
``icpflow-npz``        ICP-Flow / ZeroFlow export: NaN-padded pc1/pc2, ``pc1_flows_valid_idx``, gt_flow_0_1
``kitti-egoflow-npz``  pc1/pc2 (N,4), ``flow_ego``, ``T_velo1_to_velo2`` (ego-motion-only flow)
``ddf-xyz``            folder with pc1.xyz, pc2.xyz, gt_flow.xyz in the camera frame (stereo KITTI_s)
``3dsfl-folder``       3DSFLabelling output folder: pc1.npy, pc2.npy, pc3.npy (pseudo-labels)
``scans``              two scan files, given as ``(path1, path2)``
====================== ======================================================================

Label conventions: ``flow`` takes pc1 into pc2's frame (ego motion included unless a note says
pc1 is already ego-compensated); ``classes`` are the Argoverse 2 challenge ids
(:data:`sfl_core.metrics.AV2_CATEGORIES`: -1 background, 0..29 the categories), so Argoverse 2
label files, which count from 1 with 0 for none, are shifted by one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from ..errors import ScanFormatError
from ..frames import Frame, apply_transform, camera_to_lidar, check_frame, transform_camera_to_lidar
from ..types import ScanPair
from ..metrics.classes import from_av2_label_ids
from .npz import read_npz
from .poses import read_av2_poses, relative_transform
from .scan import ScanFormat, load_scan

PairFormat = Literal[
    "auto", "canonical", "av2-log", "av2-pair-npz", "icpflow-npz", "kitti-egoflow-npz",
    "ddf-xyz", "3dsfl-folder", "scans",
]
PAIR_FORMATS: tuple[str, ...] = (
    "auto", "canonical", "av2-log", "av2-pair-npz", "icpflow-npz", "kitti-egoflow-npz",
    "ddf-xyz", "3dsfl-folder", "scans",
)

SCHEMA_NAME = "sfl-pair"
SCHEMA_VERSION = 1

#: Optional arrays of the canonical file, in the order they are written.
OPTIONAL_KEYS: tuple[str, ...] = (
    "flow", "ground1", "ground2", "dynamic", "classes", "instances", "ego_T", "intensity1", "intensity2", "time1", "time2",
)
_ARRAY_KEYS = ("pc1", "pc2", "valid1", "valid2") + OPTIONAL_KEYS

#: AV2 motion threshold: 0.5 m/s over a 0.1 s sweep interval.
AV2_DYNAMIC_THRESHOLD_M = 0.05

PathLike = str | os.PathLike


def save_pair(path: PathLike, pair: ScanPair, *, compress: bool = False) -> Path:
    """Write ``pair`` as a canonical pair ``.npz`` (suffix added when missing); return the path written.

    Every array is stored with its exact dtype, so :func:`load_pair` gives back equal arrays.
    """
    if not isinstance(pair, ScanPair):
        raise ValueError(f"save_pair needs a ScanPair, got {type(pair).__name__}")
    p = Path(path)
    if p.suffix.lower() != ".npz":
        p = p.with_name(p.name + ".npz")
    arrays = {k: getattr(pair, k) for k in _ARRAY_KEYS if getattr(pair, k) is not None}
    meta = {
        "schema": SCHEMA_NAME,
        "version": SCHEMA_VERSION,
        "flow_kind": pair.flow_kind,
        "frame": pair.frame,
        "name": pair.name,
        "source": list(pair.source),
        "timestamps": None if pair.timestamps is None else [float(t) for t in pair.timestamps],
        "notes": list(pair.notes),
    }
    arrays["meta"] = np.array(json.dumps(meta))
    (np.savez_compressed if compress else np.savez)(p, **arrays)
    return p


def _read_meta(path: Path, z: Any) -> dict | None:
    """The parsed ``meta`` of a canonical file, or None when the npz has no sfl meta."""
    if "meta" not in z.files:
        return None
    raw = z["meta"]
    try:
        meta = json.loads(str(raw[()] if raw.shape == () else raw.reshape(-1)[0]))
    except (ValueError, IndexError):
        return None
    if not isinstance(meta, dict) or meta.get("schema") != SCHEMA_NAME:
        return None
    return meta


def _load_canonical(path: Path, frame: Frame | None) -> ScanPair:
    z = read_npz(path)
    with z:
        meta = _read_meta(path, z)
        if meta is not None:
            version = meta.get("version")
            if version != SCHEMA_VERSION:
                raise ScanFormatError(path, f"pair schema version {version!r} is not the supported version {SCHEMA_VERSION}")
            missing = [k for k in ("pc1", "pc2", "valid1", "valid2") if k not in z.files]
            if missing:
                raise ScanFormatError(path, f"canonical pair file lacks array(s) {', '.join(missing)}")
            fields = {k: z[k] for k in _ARRAY_KEYS if k in z.files}
            ts = meta.get("timestamps")
            file_frame = meta.get("frame", "lidar")
            if file_frame not in ("lidar", "camera"):
                raise ScanFormatError(path, f"meta names an unknown frame {file_frame!r}")
            pair = _build(
                path, **fields, flow_kind=meta.get("flow_kind", "none"), frame=file_frame,
                name=meta.get("name", ""), source=tuple(meta.get("source", ())),
                timestamps=None if ts is None else (float(ts[0]), float(ts[1])),
                notes=tuple(meta.get("notes", ())),
            )
            if frame is not None and frame != file_frame:
                raise ScanFormatError(path, f"the file says its frame is {file_frame!r}, but frame={frame!r} was given")
            return _to_lidar(pair, "the file's meta")
        return _load_generic_npz(path, z, frame or "lidar")


def _load_generic_npz(path: Path, z: Any, frame: Frame) -> ScanPair:
    """An npz with at least pc1/pc2 and any canonical keys, no meta; dtypes are coerced."""
    for k in ("pc1", "pc2"):
        if k not in z.files:
            raise ScanFormatError(path, f"a pair .npz needs arrays pc1 and pc2; it has {', '.join(z.files) or 'none'}")
    notes: list[str] = []
    pc1, i1 = _xyz_and_intensity(path, z["pc1"], "pc1")
    pc2, i2 = _xyz_and_intensity(path, z["pc2"], "pc2")
    n, m = len(pc1), len(pc2)
    kw: dict[str, Any] = {"pc1": pc1, "pc2": pc2}
    kw["intensity1"] = _float_vector(path, z["intensity1"], "intensity1", n) if "intensity1" in z.files else i1
    kw["intensity2"] = _float_vector(path, z["intensity2"], "intensity2", m) if "intensity2" in z.files else i2
    for k, rows in (("valid1", n), ("valid2", m), ("ground1", n), ("ground2", m), ("dynamic", n)):
        if k in z.files:
            kw[k] = _bool_vector(path, z[k], k, rows)
    for k in ("classes", "instances"):
        if k in z.files:
            kw[k] = _int_vector(path, z[k], k, n)
    if "flow" in z.files:
        kw["flow"] = _points(path, z["flow"], "flow", rows=n)
        kw["flow_kind"] = "gt"
        notes.append("generic pair npz without meta: its flow is taken as ground truth")
    if "ego_T" in z.files:
        kw["ego_T"] = _transform(path, z["ego_T"], "ego_T")
    ignored = sorted(set(z.files) - set(_ARRAY_KEYS))
    if ignored:
        notes.append(f"arrays not in the pair schema were ignored: {', '.join(ignored)}")
    pair = _build(path, **kw, frame=frame, name=path.stem, source=(str(path),), notes=tuple(notes))
    return _to_lidar(pair, "frame= argument")


def av2_labelled_sweeps(root: str | Path) -> tuple[Path, Path]:
    """The two sweeps ``(source, target)`` of an Argoverse 2 log that its ``flow_labels.feather``
    labels: the sweep with as many points as the label file has rows, and the next one. Reads only
    the files' row counts. Raises :class:`ScanFormatError` naming the file when it cannot tell."""
    import pyarrow.feather as feather

    label_file = Path(root) / "flow_labels.feather"
    try:
        n = feather.read_table(label_file, columns=["flow_tx_m"], memory_map=True).num_rows
    except (OSError, ValueError, KeyError) as exc:
        raise ScanFormatError(label_file, f"could not be read as an AV2 flow label table: {exc}") from None
    return _labelled_sweeps(Path(root), n)


def av2_sweep_after(source: str | Path, target: str | Path) -> tuple[Path, np.ndarray | None] | None:
    """The sweep after ``target`` in its Argoverse 2 log (``sensors/lidar/<timestamp_ns>.feather``),
    the scan that shows a slow mover of the pair ``source`` -> ``target`` moving on, and the ego
    motion (4,4) from ``source`` to it from the log's ``city_SE3_egovehicle.feather`` (None when
    the log has no poses or they lack either timestamp). None when ``target`` is the last sweep."""
    source, target = Path(source), Path(target)
    later = sorted((f for f in target.parent.glob("*.feather") if f.stem.isdigit() and int(f.stem) > int(target.stem)),
                   key=lambda f: int(f.stem))
    if not later:
        return None
    pose_file = target.parent.parent.parent / "city_SE3_egovehicle.feather"
    ego = _pose_motion(pose_file, source, later[0]) if pose_file.is_file() else None
    return later[0], ego


def _pose_motion(pose_file: Path, first: Path, second: Path) -> np.ndarray | None:
    """The ego motion (4,4) from sweep ``first`` to sweep ``second`` (files named by their
    timestamp in ns) by the log's poses; None when the poses lack either timestamp."""
    ts, T = read_av2_poses(pose_file)
    want = np.array([int(first.stem), int(second.stem)], dtype=np.int64)
    at = np.clip(np.searchsorted(ts, want), 0, len(ts) - 1)
    return relative_transform(T[at[0]], T[at[1]]) if np.all(ts[at] == want) else None


def _labelled_sweeps(root: Path, n: int) -> tuple[Path, Path]:
    label_file = root / "flow_labels.feather"
    lidar = root / "sensors" / "lidar"
    sweeps = sorted((f for f in lidar.glob("*.feather") if f.stem.isdigit()), key=lambda f: int(f.stem))
    if not sweeps:
        raise ScanFormatError(root, "is an AV2 log with flow labels but sensors/lidar/ holds no <timestamp_ns>.feather sweeps")
    counts = [_feather_rows(f) for f in sweeps]
    match = [k for k, c in enumerate(counts) if c == n]
    if not match:
        raise ScanFormatError(label_file, f"has {n} rows but no sweep in {lidar} has that many points ({sorted(set(counts))})")
    if len(match) > 1:
        names = ", ".join(sweeps[k].name for k in match)
        raise ScanFormatError(label_file, f"has {n} rows, which matches several sweeps ({names}); the source sweep is ambiguous")
    k = match[0]
    if k + 1 >= len(sweeps):
        raise ScanFormatError(label_file, f"labels the last sweep {sweeps[k].name}, which has no next sweep to pair with")
    return sweeps[k], sweeps[k + 1]


def _load_av2_log(root: Path) -> ScanPair:
    """Argoverse 2 log: ``flow_labels.feather`` rows belong to the sweep with the same row count."""
    import pyarrow.feather as feather

    label_file = root / "flow_labels.feather"
    try:
        labels = feather.read_table(label_file)
    except (OSError, ValueError) as exc:
        raise ScanFormatError(label_file, f"could not be read as a feather table: {exc}") from None
    need = ("flow_tx_m", "flow_ty_m", "flow_tz_m")
    missing = [c for c in need if c not in labels.column_names]
    if missing:
        raise ScanFormatError(label_file, f"lacks column(s) {', '.join(missing)} of an AV2 flow label file")
    n = labels.num_rows
    f1, f2 = _labelled_sweeps(root, n)
    scan1, scan2 = load_scan(f1, format="argoverse2"), load_scan(f2, format="argoverse2")
    cols = {c: labels.column(c).to_numpy(zero_copy_only=False) for c in labels.column_names}
    flow = np.stack([cols[c] for c in need], axis=1).astype(np.float32)
    notes = [f"flow rows matched to sweep {f1.name} by row count ({n})",
             "flow includes ego motion (pc1 + flow is in sweep 2's frame)"]
    ego_T = None
    ego_file = root / "ego_motion.npz"
    if ego_file.is_file():
        with read_npz(ego_file) as z:
            if "ego_motion" not in z.files:
                raise ScanFormatError(ego_file, "lacks the array 'ego_motion' (1, 4, 4)")
            ego_T = _transform(ego_file, z["ego_motion"], "ego_motion")
        notes.append("ego_T from ego_motion.npz")
    elif (root / "city_SE3_egovehicle.feather").is_file():
        ego_T = _pose_motion(root / "city_SE3_egovehicle.feather", f1, f2)
        notes.append("ego_T from city_SE3_egovehicle poses" if ego_T is not None
                     else "city_SE3_egovehicle has no pose at the sweep timestamps, so ego_T is unknown")
    return _build(
        label_file,
        pc1=scan1.points, pc2=scan2.points, valid1=scan1.valid, valid2=scan2.valid, flow=flow,
        classes=_av2_classes(cols["classes"]) if "classes" in cols else None,
        dynamic=cols["dynamic"].astype(bool) if "dynamic" in cols else None,
        ground1=cols["is_ground_0"].astype(bool) if "is_ground_0" in cols else None,
        ground2=cols["is_ground_1"].astype(bool) if "is_ground_1" in cols and len(cols["is_ground_1"]) == scan2.n_points else None,
        ego_T=ego_T, flow_kind="gt", frame="lidar", name=f"{root.name[:8]}_{f1.stem}",
        source=(str(f1), str(f2), str(label_file)), intensity1=scan1.intensity, intensity2=scan2.intensity,
        timestamps=(int(f1.stem) * 1e-9, int(f2.stem) * 1e-9), time1=scan1.time, time2=scan2.time,
        notes=tuple(notes),
    )


def _load_av2_pair_npz(path: Path) -> ScanPair:
    with read_npz(path) as z:
        _require(path, z, ("pc1", "pc2", "flow"))
        pc1 = _points(path, z["pc1"], "pc1")
        pc2 = _points(path, z["pc2"], "pc2")
        n, m = len(pc1), len(pc2)
        kw: dict[str, Any] = {}
        if "intensity1" in z.files:
            kw["intensity1"] = _float_vector(path, z["intensity1"], "intensity1", n)
        if "intensity2" in z.files:
            kw["intensity2"] = _float_vector(path, z["intensity2"], "intensity2", m)
        if "classes" in z.files:
            kw["classes"] = _av2_classes(_int_vector(path, z["classes"], "classes", n))
        if "dynamic" in z.files:
            kw["dynamic"] = _bool_vector(path, z["dynamic"], "dynamic", n)
        if "is_ground_0" in z.files:
            kw["ground1"] = _bool_vector(path, z["is_ground_0"], "is_ground_0", n)
        if "is_ground_1" in z.files:
            kw["ground2"] = _bool_vector(path, z["is_ground_1"], "is_ground_1", m)
        if "ego_motion" in z.files:
            kw["ego_T"] = _transform(path, z["ego_motion"], "ego_motion")
        flow = _points(path, z["flow"], "flow", rows=n)
    return _build(path, pc1=pc1, pc2=pc2, flow=flow, flow_kind="gt", frame="lidar", name=_pair_stem(path),
                  source=(str(path),), notes=("Argoverse 2 pair: flow includes ego motion",), **kw)


def _load_icpflow_npz(path: Path) -> ScanPair:
    """ICP-Flow / ZeroFlow demo export; all padded rows are kept and marked invalid."""
    with read_npz(path) as z:
        _require(path, z, ("pc1", "pc2", "gt_flow_0_1", "pc1_flows_valid_idx", "pc2_flows_valid_idx"))
        pc1 = _points(path, z["pc1"], "pc1")
        pc2 = _points(path, z["pc2"], "pc2")
        n, m = len(pc1), len(pc2)
        valid1 = _mask_from_index(path, z["pc1_flows_valid_idx"], "pc1_flows_valid_idx", n)
        valid2 = _mask_from_index(path, z["pc2_flows_valid_idx"], "pc2_flows_valid_idx", m)
        flow = _points(path, z["gt_flow_0_1"], "gt_flow_0_1", rows=n)
        kw: dict[str, Any] = {}
        if "pc1_classes" in z.files:
            kw["classes"] = _float_classes(path, z["pc1_classes"], "pc1_classes", n, valid1)
        if "ground1" in z.files:
            kw["ground1"] = _float_vector(path, z["ground1"], "ground1", n) > 0.5
        if "ground2" in z.files:
            kw["ground2"] = _float_vector(path, z["ground2"], "ground2", m) > 0.5
        has_peer = "est_flow" in z.files
    notes = ["pc1 is already ego-motion compensated (ICP-Flow demo), so ego_T is the identity "
             "and flow is object motion only"]
    bad = valid1 & ~np.isfinite(pc1).all(axis=1)
    if bad.any():
        valid1 = valid1 & ~bad
        notes.append(f"{int(bad.sum())} rows listed as valid have non-finite coordinates and are masked")
    bad_flow = valid1 & ~np.isfinite(flow).all(axis=1)
    if bad_flow.any():
        raise ScanFormatError(path, f"gt_flow_0_1 is not finite on {int(bad_flow.sum())} valid rows")
    speed = np.linalg.norm(np.where(valid1[:, None], flow, 0.0), axis=1)
    kw["dynamic"] = valid1 & (speed > AV2_DYNAMIC_THRESHOLD_M)
    notes.append(f"dynamic derived as |gt_flow| > {AV2_DYNAMIC_THRESHOLD_M} m (AV2's 0.5 m/s at 10 Hz) on valid rows")
    if has_peer:
        notes.append("the file's est_flow (ICP-Flow's estimate) is read by load_peer_flow()")
    return _build(path, pc1=pc1, pc2=pc2, valid1=valid1, valid2=valid2, flow=flow, flow_kind="gt",
                  ego_T=np.eye(4), frame="lidar", name=_pair_stem(path), source=(str(path),),
                  notes=tuple(notes), **kw)


def load_peer_flow(path: PathLike) -> np.ndarray:
    """Another method's flow estimate shipped beside a pair, aligned row by row with ``load_pair(path).pc1``.

    Supported: an ICP-Flow / ZeroFlow npz (``est_flow``, one row per ``pc1_flows_valid_idx``).
    Returns ``(N,3) float32`` with N = rows of pc1 (padding included) and NaN on rows that have
    no estimate. A 3DSFLabelling folder's pseudo-labels are not here: they are the ``flow`` of
    its pair (``flow_kind="pseudo"``).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pair file {p} does not exist")
    with read_npz(p) as z:
        if "est_flow" not in z.files:
            raise ScanFormatError(p, "holds no peer flow estimate (an ICP-Flow npz has 'est_flow')")
        _require(p, z, ("pc1", "pc1_flows_valid_idx"))
        n = z["pc1"].shape[0]
        idx = _index_array(p, z["pc1_flows_valid_idx"], "pc1_flows_valid_idx", n)
        est = np.asarray(z["est_flow"])
    if est.ndim != 2 or est.shape != (idx.size, 3):
        raise ScanFormatError(p, f"est_flow has shape {est.shape}, expected ({idx.size}, 3): one row per valid pc1 row")
    out = np.full((n, 3), np.nan, dtype=np.float32)
    out[idx] = est.astype(np.float32)
    return out


def _load_kitti_egoflow_npz(path: Path) -> ScanPair:
    with read_npz(path) as z:
        _require(path, z, ("pc1", "pc2", "flow_ego"))
        pc1, i1 = _xyz_and_intensity(path, z["pc1"], "pc1")
        pc2, i2 = _xyz_and_intensity(path, z["pc2"], "pc2")
        flow = _points(path, z["flow_ego"], "flow_ego", rows=len(pc1))
        ego_T = _transform(path, z["T_velo1_to_velo2"], "T_velo1_to_velo2") if "T_velo1_to_velo2" in z.files else None
    notes = ("flow_ego is static-world flow from the GT poses: wrong on moving objects",)
    return _build(path, pc1=pc1, pc2=pc2, intensity1=i1, intensity2=i2, flow=flow, flow_kind="ego-only",
                  ego_T=ego_T, frame="lidar", name=_pair_stem(path), source=(str(path),), notes=notes)


def _load_ddf_xyz(root: Path, frame: Frame | None) -> ScanPair:
    """pc1.xyz, pc2.xyz, gt_flow.xyz text files; camera frame (y down, z forward) unless told otherwise."""
    arrays = {}
    for name in ("pc1", "pc2", "gt_flow"):
        f = root / f"{name}.xyz"
        if not f.is_file():
            if name == "gt_flow":
                continue
            raise ScanFormatError(root, f"a DDF-loss pair folder needs {name}.xyz")
        try:
            arr = np.loadtxt(f, dtype=np.float64, ndmin=2, comments="#")
        except ValueError as exc:
            raise ScanFormatError(f, f"is not a text table of numbers: {exc}") from None
        arrays[name] = _points(f, arr, name)
    flow = arrays.get("gt_flow")
    if flow is not None and len(flow) != len(arrays["pc1"]):
        raise ScanFormatError(root / "gt_flow.xyz", f"has {len(flow)} rows but pc1.xyz has {len(arrays['pc1'])}")
    notes = ("pc2 is sampled independently of pc1 (rows are not aligned)",)
    pair = _build(root, pc1=arrays["pc1"], pc2=arrays["pc2"], flow=flow, flow_kind="gt" if flow is not None else "none",
                  frame=frame or "camera", name=root.name, source=tuple(str(root / f"{k}.xyz") for k in arrays),
                  notes=notes)
    return _to_lidar(pair, "the DDF-loss / KITTI_s convention")


_SWAP_XY = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _load_3dsfl_folder(root: Path, frame: Frame | None) -> ScanPair:
    """3DSFLabelling output: flow = pc3 - pc1 (pseudo-labels); ego_T from pose.npy only when its convention is confirmed."""
    arrays = {}
    for name in ("pc1", "pc2", "pc3"):
        f = root / f"{name}.npy"
        if not f.is_file():
            if name == "pc3":
                continue
            raise ScanFormatError(root, f"a 3DSFLabelling pair folder needs {name}.npy")
        arrays[name] = _points(f, _load_npy(f), name)
    pc1, pc2 = arrays["pc1"], arrays["pc2"]
    notes = ["flow = pc3 - pc1: 3DSFLabelling pseudo-labels, not ground truth"]
    flow = None
    if "pc3" in arrays:
        if len(arrays["pc3"]) != len(pc1):
            raise ScanFormatError(root / "pc3.npy", f"has {len(arrays['pc3'])} rows but pc1.npy has {len(pc1)}; "
                                  "pc3 must be pc1 moved by the labelled flow")
        flow = arrays["pc3"] - pc1
    ego_T, pose_note = _3dsfl_ego(root, pc1, pc2)
    notes.append(pose_note)
    if _3dsfl_xy_swapped(root, pc1):
        pc1, pc2 = pc1[:, [1, 0, 2]], pc2[:, [1, 0, 2]]
        flow = None if flow is None else flow[:, [1, 0, 2]]
        ego_T = None if ego_T is None else _SWAP_XY @ ego_T @ _SWAP_XY
        notes.append("pc1/pc2/pc3 have x and y swapped relative to pc1_raw.npy (a left-handed frame); "
                     "swapped back to the lidar frame")
    pair = _build(root, pc1=pc1, pc2=pc2, flow=flow, flow_kind="pseudo" if flow is not None else "none",
                  ego_T=ego_T, frame=frame or "lidar", name=root.name,
                  source=tuple(str(root / f"{k}.npy") for k in arrays), notes=tuple(notes))
    return _to_lidar(pair, "frame= argument")


def _3dsfl_ego(root: Path, pc1: np.ndarray, pc2: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Read pose.npy as ``ego_T`` when its vector convention can be confirmed, else None.

    The official code writes ``p' = p @ R + t`` (row vectors, translation in the last column).
    That is confirmed against ``pc1_ego.npy`` (pc1 moved by the pose, stored at float16 precision)
    when present, else by which reading brings pc1 closer to pc2 (median nearest-neighbour distance).
    """
    f = root / "pose.npy"
    if not f.is_file():
        return None, "no pose.npy, so ego_T is unknown"
    T = np.asarray(_load_npy(f), dtype=np.float64)
    if T.shape == (1, 4, 4):
        T = T[0]
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None, f"pose.npy has shape {T.shape} or non-finite entries, so ego_T is unknown"
    R, t = T[:3, :3], T[:3, 3]
    candidates = {"row": _rigid(R.T, t), "column": _rigid(R, t)}
    p1 = pc1.astype(np.float64)
    chosen = None
    ego_file = root / "pc1_ego.npy"
    if ego_file.is_file():
        ego = np.asarray(_load_npy(ego_file), dtype=np.float64)
        if ego.shape == pc1.shape:
            # float16-level rounding of pc1_ego: relative error up to 2^-11; allow 4x that.
            tol = 2.0**-9 * np.maximum(np.abs(ego), 1.0)
            fits = [c for c, Tc in candidates.items() if np.all(np.abs(apply_transform(Tc, p1) - ego) <= tol)]
            if fits:
                chosen = fits[0]
                how = "pc1_ego.npy"
    if chosen is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(pc2)
        sample = p1[np.linspace(0, len(p1) - 1, min(len(p1), 4000)).astype(np.int64)]
        med = {c: float(np.median(tree.query(apply_transform(Tc, sample), workers=-1)[0]))
               for c, Tc in candidates.items()}
        best, other = sorted(med, key=med.get)
        if med[best] < 0.8 * med[other]:
            chosen, how = best, f"nearest-neighbour medians {med['row']:.3f} (row) vs {med['column']:.3f} m (column)"
    if chosen is None:
        return None, "pose.npy's vector convention could not be confirmed, so ego_T is left unknown"
    sv = np.linalg.svd(R, compute_uv=False)
    ego_T = _nearest_rigid(candidates[chosen])
    return ego_T, (f"ego_T from pose.npy read as {chosen} vectors (confirmed by {how}); it is the labeller's "
                   f"estimate, not ground truth, and its rotation (singular values {sv.min():.5f}-{sv.max():.5f}) "
                   "is replaced by the nearest rotation")


def _3dsfl_xy_swapped(root: Path, pc1: np.ndarray) -> bool:
    """True when pc1 rows are pc1_raw rows with x and y exchanged (the official KITTI example)."""
    f = root / "pc1_raw.npy"
    if not f.is_file():
        return False
    from scipy.spatial import cKDTree

    raw = np.asarray(_load_npy(f))
    if raw.ndim != 2 or raw.shape[1] < 3:
        return False
    tree = cKDTree(raw[:, :3])
    sample = pc1[np.linspace(0, len(pc1) - 1, min(len(pc1), 500)).astype(np.int64)]
    direct = np.median(tree.query(sample)[0])
    swapped = np.median(tree.query(sample[:, [1, 0, 2]])[0])
    return bool(swapped < 1e-4 and direct > 1e-2)


def load_pair_from_scans(
    path1: PathLike, path2: PathLike, *, frame: Frame = "lidar", format: ScanFormat | None = None
) -> ScanPair:
    """Two scan files as a pair with no labels; ``frame`` is the convention the files are in."""
    scan1 = load_scan(path1, format=format, frame=frame)
    scan2 = load_scan(path2, format=format, frame=frame)
    name = f"{_scan_stem(Path(path1).name)}-{_scan_stem(Path(path2).name)}"
    return ScanPair.from_scans(scan1, scan2, name=name)


def detect_pair_format(path: PathLike | Sequence[PathLike]) -> str:
    """Return the pair format of ``path`` (one of :data:`PAIR_FORMATS` but ``"auto"``) from its content."""
    if isinstance(path, (list, tuple)):
        if len(path) != 2:
            raise ValueError(f"a pair of scan files needs two paths, got {len(path)}")
        return "scans"
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"pair path {p} does not exist")
    if p.is_dir():
        if (p / "flow_labels.feather").is_file():
            return "av2-log"
        if (p / "pc1.xyz").is_file() and (p / "pc2.xyz").is_file():
            return "ddf-xyz"
        if (p / "pc1.npy").is_file() and (p / "pc2.npy").is_file():
            return "3dsfl-folder"
        raise ScanFormatError(
            p, "is not a known pair folder; expected an Argoverse 2 log with flow_labels.feather, "
            "pc1.xyz + pc2.xyz (+ gt_flow.xyz), or pc1.npy + pc2.npy (+ pc3.npy)"
        )
    if p.name.lower().endswith(".npz"):
        with read_npz(p) as z:
            keys = set(z.files)
            if _read_meta(p, z) is not None:
                return "canonical"
        if "pc1_flows_valid_idx" in keys or "gt_flow_0_1" in keys:
            return "icpflow-npz"
        if "flow_ego" in keys:
            return "kitti-egoflow-npz"
        if "is_ground_0" in keys or "ego_motion" in keys:
            return "av2-pair-npz"
        if {"pc1", "pc2"} <= keys:
            return "canonical"
        raise ScanFormatError(p, f"is an .npz without the arrays pc1 and pc2 of a pair (it has {', '.join(sorted(keys)) or 'none'})")
    raise ScanFormatError(
        p, "is not a pair file; expected a pair .npz or a pair folder (for two scan files pass (path1, path2))"
    )


def load_pair(
    path: PathLike | Sequence[PathLike], *, format: PairFormat = "auto", frame: Frame | None = None
) -> ScanPair:
    """Read a scene-flow pair in any supported layout (module docstring) as a lidar-frame ScanPair.

    path: a pair file or folder, or ``(path1, path2)`` for ``format="scans"``.
    format: the layout; ``"auto"`` detects it (:func:`detect_pair_format`).
    frame: the convention the input is in, for layouts that do not fix it (``canonical`` without
        meta, ``3dsfl-folder``, ``scans``: default ``"lidar"``; ``ddf-xyz``: default ``"camera"``).
        Camera-frame input is converted (points, flow and ego_T) and a note says so.

    Raises :class:`ScanFormatError` naming the file and the problem for unknown or malformed input.
    """
    if format not in PAIR_FORMATS:
        raise ValueError(f"unknown pair format {format!r}; expected one of {', '.join(PAIR_FORMATS)}")
    if frame is not None:
        frame = check_frame(frame)
    fmt = detect_pair_format(path) if format == "auto" else format
    if fmt == "scans":
        if not isinstance(path, (list, tuple)) or len(path) != 2:
            raise ValueError("format='scans' needs path=(path1, path2)")
        return load_pair_from_scans(path[0], path[1], frame=frame or "lidar")
    if isinstance(path, (list, tuple)):
        raise ValueError(f"format={fmt!r} reads one file or folder, not {len(path)} paths")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"pair path {p} does not exist")
    folder_formats = ("av2-log", "ddf-xyz", "3dsfl-folder")
    if (fmt in folder_formats) != p.is_dir():
        raise ScanFormatError(p, f"format {fmt!r} reads a {'folder' if fmt in folder_formats else 'file'}")
    fixed_lidar = ("av2-log", "av2-pair-npz", "icpflow-npz", "kitti-egoflow-npz")
    if fmt in fixed_lidar and frame not in (None, "lidar"):
        raise ValueError(f"format {fmt!r} is always in the lidar frame; frame={frame!r} does not apply")
    if fmt == "canonical":
        return _load_canonical(p, frame)
    if fmt == "av2-log":
        return _load_av2_log(p)
    if fmt == "av2-pair-npz":
        return _load_av2_pair_npz(p)
    if fmt == "icpflow-npz":
        return _load_icpflow_npz(p)
    if fmt == "kitti-egoflow-npz":
        return _load_kitti_egoflow_npz(p)
    if fmt == "ddf-xyz":
        return _load_ddf_xyz(p, frame)
    return _load_3dsfl_folder(p, frame)


def _build(path: PathLike, **kwargs: Any) -> ScanPair:
    """ScanPair(**kwargs), with its shape and dtype checks reported against ``path``."""
    try:
        return ScanPair(**kwargs)
    except ValueError as exc:
        raise ScanFormatError(path, str(exc)) from None


def _to_lidar(pair: ScanPair, why: str) -> ScanPair:
    """Convert a camera-frame pair (points, flow, ego_T) to the lidar frame; lidar pairs pass through."""
    if pair.frame == "lidar":
        return pair
    with np.errstate(invalid="ignore"):
        return dataclasses.replace(
            pair,
            pc1=camera_to_lidar(pair.pc1), pc2=camera_to_lidar(pair.pc2),
            flow=None if pair.flow is None else camera_to_lidar(pair.flow),
            ego_T=None if pair.ego_T is None else transform_camera_to_lidar(pair.ego_T),
            frame="lidar",
            notes=pair.notes + (f"converted from the camera frame (x right, y down, z forward; per {why}) "
                                "to the lidar frame",),
        )


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ScanFormatError(path, f"is not a readable .npy array: {exc}") from None


def _require(path: Path, z: Any, keys: Sequence[str]) -> None:
    missing = [k for k in keys if k not in z.files]
    if missing:
        raise ScanFormatError(path, f"lacks array(s) {', '.join(missing)}")


def _points(path: PathLike, arr: Any, name: str, rows: int | None = None) -> np.ndarray:
    """(N,3) real array as float32, else ScanFormatError naming the array and its shape."""
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != 3:
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected (N, 3) numbers")
    if rows is not None and arr.shape[0] != rows:
        raise ScanFormatError(path, f"{name} has {arr.shape[0]} rows but pc1 has {rows}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _xyz_and_intensity(path: Path, arr: Any, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,3) or (N,>=4) array: xyz float32 and, with 4+ columns, column 4 as intensity."""
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] < 3:
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected (N, 3) or (N, 4) numbers")
    intensity = np.ascontiguousarray(arr[:, 3], dtype=np.float32) if arr.shape[1] >= 4 else None
    return np.ascontiguousarray(arr[:, :3], dtype=np.float32), intensity


def _float_vector(path: PathLike, arr: Any, name: str, n: int) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != (n,) or arr.dtype.kind not in "fiub":
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected ({n},) numbers")
    return arr.astype(np.float32)


def _bool_vector(path: PathLike, arr: Any, name: str, n: int) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != (n,) or arr.dtype.kind not in "fiub":
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected ({n},) booleans")
    return arr > 0.5 if arr.dtype.kind == "f" else arr.astype(bool)


def _int_vector(path: PathLike, arr: Any, name: str, n: int) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != (n,) or arr.dtype.kind not in "fiu":
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected ({n},) integers")
    if arr.dtype.kind == "f" and not np.all(arr == np.round(arr)):
        raise ScanFormatError(path, f"{name} holds non-integer values")
    return arr.astype(np.int32)


def _float_classes(path: Path, arr: Any, name: str, n: int, valid: np.ndarray) -> np.ndarray:
    """Float class ids (-1 = background, NaN on padding rows) as int32 with -1 for background and padding."""
    arr = np.asarray(arr)
    if arr.shape != (n,) or arr.dtype.kind not in "fiu":
        raise ScanFormatError(path, f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected ({n},) numbers")
    vals = np.where(valid & np.isfinite(arr), arr, -1)
    if not np.all(vals == np.round(vals)):
        raise ScanFormatError(path, f"{name} holds non-integer class ids")
    return vals.astype(np.int32)


def _av2_classes(arr: np.ndarray) -> np.ndarray:
    """Argoverse 2 label-file class ids (0 = none, 1..30) as sfl's challenge ids (-1 = background, 0..29), int32."""
    return from_av2_label_ids(arr)


def _transform(path: PathLike, arr: Any, name: str) -> np.ndarray:
    T = np.asarray(arr, dtype=np.float64)
    if T.shape == (1, 4, 4):
        T = T[0]
    if T.shape != (4, 4):
        raise ScanFormatError(path, f"{name} has shape {np.shape(arr)}, expected (4, 4) or (1, 4, 4)")
    return T


def _index_array(path: Path, arr: Any, name: str, n: int) -> np.ndarray:
    idx = np.asarray(arr)
    if idx.ndim != 1 or idx.dtype.kind not in "iu":
        raise ScanFormatError(path, f"{name} has shape {idx.shape} and dtype {idx.dtype}, expected a 1-D integer index")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ScanFormatError(path, f"{name} holds rows outside 0..{n - 1}")
    return idx.astype(np.int64)


def _mask_from_index(path: Path, arr: Any, name: str, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[_index_array(path, arr, name, n)] = True
    return mask


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _nearest_rigid(T: np.ndarray) -> np.ndarray:
    """T with its 3x3 part replaced by the nearest rotation (SVD)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return _rigid(R, T[:3, 3])


def _feather_rows(path: Path) -> int:
    """Row count of a feather (Arrow IPC) file without decoding its columns."""
    import pyarrow as pa
    import pyarrow.ipc as ipc

    try:
        with pa.memory_map(str(path)) as source:
            reader = ipc.open_file(source)
            return sum(reader.get_batch(i).num_rows for i in range(reader.num_record_batches))
    except (pa.ArrowException, OSError) as exc:
        raise ScanFormatError(path, f"could not be read as a feather (Arrow IPC) file: {exc}") from None


def _scan_stem(name: str) -> str:
    low = name.lower()
    for ext in (".pcd.bin", ".feather", ".bin", ".npy", ".npz", ".pcd", ".ply", ".xyz", ".txt"):
        if low.endswith(ext):
            return name[: -len(ext)]
    return Path(name).stem


def _pair_stem(path: Path) -> str:
    return re.sub(r"_(egoflow|pair)$", "", path.stem)
