"""``sfl export``: write the label sets of reviewed pairs as training samples, atomically and
reproducibly.

For every exported pair (accepted ones by default) the current fit is augmented ``variants``
times (:mod:`sfl_core.augment`, preset ``paper`` / ``none`` / ``traditional``) on ``points``
source rows sampled from the scoring region (finite, non-ground by the fit's own ground mask,
|x| and |y| under 35 m; fewer rows are padded by repetition, FLOT-style). Each variant is one
sample:

``npz`` (one file per sample, ``{pair:06d}_{variant:03d}.npz``, lidar frame, z up):
    ``pc1, pc2, flow`` (S,3) float32 with ``flow == pc2 - pc1`` exactly; ``dynamic`` (S,) bool;
    ``box`` (S,) int64, the dynamic box moving the row, -1 = background; ``rows`` (S,) int64 rows of
    the source file; the fit's motion parameters ``ego_T`` (4,4), ``boxes`` (K,7), ``box_T``
    (K,4,4), ``motion_prob`` (K,), ``kept`` (K,), ``point_box`` (S,) (the fit's own row-to-box
    assignment, so a training Dataset can draw fresh augmentations); the variant's own
    ``label_ego_T``, ``label_box_T``, ``threshold``; and ``pair_id, fit_id, label_set_id, seed,
    variant`` (int64 scalars).
``kitti-sf`` (one folder per sample, ``{pair:06d}_{variant:03d}/pc1.npy`` and ``pc2.npy``):
    the FLOT / HPLFlowNet KITTI layout: (S,3) float32 in the camera frame (x right, y down, z
    forward), ground removed, ``pc2 = pc1 + flow`` row-aligned.
``opensceneflow`` (one HDF5 file per sample, ``{pair:06d}_{variant:03d}.h5``, plus
``index_total.pkl`` and ``index_flow.pkl``):
    the preprocessed layout that OpenSceneFlow's ``HDF5Dataset`` (``src/dataset.py``) reads for
    DeFlow, SeFlow, Flow4D, DeltaFlow, SSF..., written as its ``dataprocess/extract_av2.py`` writes
    it. A file is one scene (the file stem is the scene id) and a group one frame (the key is the
    frame's time in nanoseconds, as a decimal string). Each sample is a scene of two frames: its
    target is synthesised for this variant alone, so samples share no frames and cannot be chained
    into longer scenes. Times are relative to the source scan: group ``"0"`` is the source, group
    ``str(dt)`` the target, dt the pair's own time step (0.1 s when the pair has no timestamps).
    Group ``"0"``: ``lidar`` (S,3) float32 = pc1; ``ground_mask`` (S,) bool, the fit's ground
    mask at the exported rows (all False: the rows are drawn from the non-ground region);
    ``pose`` (4,4) float64 (as the Waymo and nuScenes extractors write it), the identity: the
    source frame is the scene's world frame;
    ``flow`` (S,3) float32 (ego motion included, ``lidar + flow`` lies in the target frame);
    ``flow_is_valid`` (S,) bool (True: every exported row is finite and exactly labelled);
    ``flow_category_indices`` (S,) uint8, Argoverse 2 label ids (0 = none, 1..30 the categories
    in alphabetical order, i.e. the pair's ``classes`` + 1; 0 everywhere when the pair has no
    classes); ``flow_instance_id`` (S,) int16, the dynamic box moving the row + 1 (0 = none);
    ``ego_motion`` (4,4) float32, the variant's ego motion ``label_ego_T`` (source -> target: the
    motion the static rows of this sample follow; the fit's ``ego_T`` when ``--augment none``);
    and two arrays the loader does not read: ``dynamic`` (S,) bool and ``rows`` (S,) int64.
    Group ``str(dt)``: ``lidar`` (S,3) float32 = pc2 (target frame, row-aligned with pc1),
    ``ground_mask`` (S,) bool (the source rows' flags: the target rows are those rows moved),
    ``pose`` (4,4) float64 = inv(label_ego_T), so that ``inv(pose1) @ pose0`` is the ego motion.
    File attributes: ``pair_id, fit_id, label_set_id, seed, variant`` (int64), ``threshold``.
    ``index_total.pkl`` lists ``[scene_id, key]`` for every frame, scene by scene, frames by time;
    ``index_flow.pkl`` the frames holding flow (the source frames). The loader clamps an index on
    a scene's last frame to the frame before, so one epoch over ``index_total.pkl`` visits each
    sample twice. Not written (the loader reads them only when present): ``lidar_id``,
    ``lidar_dt``, ``eval_mask`` and the self-supervised labels (``dufo``...).
``av2`` (Argoverse 2 logs, one per sample, as the ``bucketed-scene-flow-eval`` Argoverse 2
loader and ZeroFlow / SceneFlowZoo read them):
    ``train/{pair:06d}_{variant:03d}/`` is a log: ``sensors/lidar/0.feather`` (pc1) and
    ``sensors/lidar/{dt}.feather`` (pc2), columns ``x, y, z`` float32 (the released sweeps use
    float16; float32 keeps the points exact); ``city_SE3_egovehicle.feather`` with
    ``timestamp_ns`` int64 and ``qw, qx, qy, qz, tx_m, ty_m, tz_m`` float64, the identity at 0
    and inv(label_ego_T) at dt (the source frame is the "city" frame); and ``map/``, which the
    loader needs: a 1x1 NaN ``*_ground_height_surface____sfl.npy`` and an identity
    ``*___img_Sim2_city.json``, so that its map-based ground test finds no ground (the exported
    rows are non-ground). The lidar frame stands in for the ego-vehicle frame (both z up, x
    forward; the sensor-to-vehicle offset is not known here). Times as for ``opensceneflow``.
    ``train_sceneflow_feather/{pair:06d}_{variant:03d}/0.feather`` holds the flow label of the
    source sweep: ``flow_tx_m, flow_ty_m, flow_tz_m`` float32 (ego motion included),
    ``is_valid`` bool, ``classes_0`` int8 (the evaluator's ids, -1 = background, as sfl's own
    ``classes``; -1 everywhere when the pair has no classes), ``is_dynamic`` bool and
    ``is_ground_0`` bool. Intensity, ``laser_number`` and ``offset_ns`` are not written: a
    sample carries no intensity.

``manifest.json`` records the software versions, the options and augmentation config, every
pair's source files with their checksums, fit file and checksum, label set and seed, and per
sample its checksum and figures, so :func:`export_from_manifest` regenerates the export bit for
bit: ``.h5`` files are written with fixed object formats and no timestamps, Feather files
uncompressed, and each file is built in memory and written with one ``write``, so the same content
gives the same bytes under the library versions the manifest records. The export is written to a
hidden temporary folder beside ``OUT`` and renamed into place at the end; a failure (disk full included) removes the temporary folder and leaves ``OUT`` as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from app.errors import ConflictError, ExportError, InvalidArgument, StoreError, os_error
from app.pair_io import file_checksum
from app.store import PairFilter, PairSource, Store, software_version

EXPORT_FORMATS: tuple[str, ...] = ("npz", "kitti-sf", "opensceneflow", "av2")
OSF_INDEX_FILES: tuple[str, ...] = ("index_total.pkl", "index_flow.pkl")
"""The reading indexes of an ``opensceneflow`` export: every frame, and the frames with flow."""
AV2_SPLIT = "train"
"""The folder of an ``av2`` export's logs; the flow labels go to ``{AV2_SPLIT}_sceneflow_feather``."""
DEFAULT_DT_NS = 100_000_000
"""The time step of a sample whose pair has no timestamps: 0.1 s, a 10 Hz LiDAR."""
H5_LIBVER = ("earliest", "v110")
"""HDF5 object formats an ``opensceneflow`` file may use: the oldest able to hold each object,
never newer than HDF5 1.10's, so that any HDF5 from 1.10 on reads it and the bytes stay fixed."""
_PICKLE_PROTOCOL = 4
MANIFEST = "manifest.json"
MANIFEST_SCHEMA = "sfl.export"
MANIFEST_VERSION = 1
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class ExportOptions:
    """What to export."""

    approved_only: bool = True
    """Only accepted pairs (default); False exports every labelled or accepted pair (not rejected)."""
    variants: int = 1
    """Augmented samples per pair, 1-100."""
    augment: str = "paper"
    """Augmentation preset: ``paper``, ``none`` (the fit's own flow) or ``traditional``."""
    points: int = 8192
    """Source rows per sample; 0 = every row of the scoring region."""
    format: str = "npz"
    """``npz`` (lidar frame, everything), ``kitti-sf`` (camera-frame pc1.npy / pc2.npy folders),
    ``opensceneflow`` (OpenSceneFlow's HDF5 scenes) or ``av2`` (Argoverse 2 logs and flow feathers)."""
    seed: int = 0
    """Base seed; pair p draws with :func:`pair_seed` (seed, p)."""

    def __post_init__(self) -> None:
        if self.format not in EXPORT_FORMATS:
            raise InvalidArgument(f"unknown export format {self.format!r}; choose from {', '.join(EXPORT_FORMATS)}")
        if isinstance(self.variants, bool) or not isinstance(self.variants, int) or not 1 <= self.variants <= 100:
            raise InvalidArgument(f"--variants must be an integer in [1, 100], got {self.variants!r}")
        if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 0:
            raise InvalidArgument(f"--points must be an integer >= 0, got {self.points!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidArgument(f"--seed must be a non-negative integer, got {self.seed!r}")
        from sfl_core.augment import AUGMENT_PRESETS

        if self.augment not in AUGMENT_PRESETS:
            raise InvalidArgument(f"unknown augment preset {self.augment!r}; choose from {', '.join(AUGMENT_PRESETS)}")


@dataclass
class ExportReport:
    """What an export wrote (``sfl export --json`` prints :meth:`to_dict`)."""

    project: str
    path: str
    format: str
    export_id: int | None = None
    n_pairs: int = 0
    n_samples: int = 0
    skipped: list[dict] = field(default_factory=list)
    manifest_sha256: str = ""
    seconds: float = 0.0

    @property
    def samples_per_s(self) -> float:
        """Samples written per second of wall time."""
        return self.n_samples / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict of every field plus ``samples_per_s``."""
        return dict(asdict(self), samples_per_s=self.samples_per_s)


def pair_seed(seed: int, pair_id: int) -> int:
    """The label-set seed of pair ``pair_id`` in an export with base ``seed`` (a 32-bit integer)."""
    import numpy as np

    return int(np.random.SeedSequence([int(seed), int(pair_id)]).generate_state(1, dtype=np.uint32)[0])


def write_npz(path: Path, arrays: dict) -> None:
    """Write arrays as an uncompressed ``.npz`` whose bytes depend only on the arrays (fixed zip
    timestamps, fixed order), unlike ``np.savez``, which stamps the current time."""
    import numpy as np

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def write_npy(path: Path, array) -> None:
    """``np.save`` without pickle (the .npy format is deterministic). The bytes are built in memory
    and written with one ``write``: numpy writing straight to a file on a full disk says only
    "N requested and M written", with no errno, where a plain write says ENOSPC."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(array), allow_pickle=False)
    with open(path, "wb") as f:
        f.write(buf.getbuffer())


def write_h5(path: Path, groups: dict[str, dict], attrs: dict | None = None) -> None:
    """Write ``{group: {dataset: array}}`` (and file attributes) as an HDF5 file whose bytes
    depend only on the content and the HDF5 version: object formats fixed by :data:`H5_LIBVER`,
    no modification times, groups and datasets created in the order given. The file is built in
    memory and written with one ``write`` (so a full disk says ENOSPC)."""
    import io

    import h5py
    import numpy as np

    buf = io.BytesIO()
    with h5py.File(buf, "w", libver=H5_LIBVER, track_order=False) as f:
        for name, value in (attrs or {}).items():
            f.attrs[name] = value
        for name, arrays in groups.items():
            group = f.create_group(name, track_order=False)
            for key, value in arrays.items():
                group.create_dataset(key, data=np.ascontiguousarray(value), track_times=False)
    with open(path, "wb") as out:
        out.write(buf.getbuffer())


def write_feather(path: Path, columns: dict) -> None:
    """Write ``{column: (N,) array}`` as an uncompressed Feather (Arrow IPC) file, each column
    with its array's dtype; the bytes depend only on the columns (built in memory, one ``write``)."""
    import io

    import pyarrow as pa
    import pyarrow.feather as feather

    table = pa.table({name: pa.array(value) for name, value in columns.items()})
    buf = io.BytesIO()
    feather.write_feather(table, buf, compression="uncompressed")
    with open(path, "wb") as out:
        out.write(buf.getbuffer())


def _is_sfl_export(path: Path) -> bool:
    try:
        return json.loads((path / MANIFEST).read_text()).get("schema") == MANIFEST_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


def plan_export(store: Store, options: ExportOptions) -> tuple[list[dict], list[dict]]:
    """``(pairs, skipped)``: what :func:`export_project` will write, one entry per pair.

    Each entry: ``pair_id, name, fit_id, label_set_id, seed, fit_file, fit_sha256, ground_file,
    quality, epe3d, inputs`` (the pair's sources, :meth:`app.store.PairSource.to_dict`).
    """
    from sfl_core.augment import resolve_augment_config, with_overrides

    cfg = with_overrides(resolve_augment_config(options.augment), variants=options.variants)
    statuses = ["accepted"] if options.approved_only else ["labelled", "accepted"]
    rows = store.pairs.select(PairFilter(status=statuses), sort="id")
    plan, skipped = [], []
    for row in rows:
        if row["fit_id"] is None:
            skipped.append({"pair_id": row["id"], "reason": "no current fit"})
            continue
        fit = store.fits.get(row["fit_id"])
        seed = pair_seed(options.seed, row["id"])
        ls = store.label_sets.ensure(fit_id=fit["id"], augment=options.augment, config=cfg.to_dict(), seed=seed,
                             variants=options.variants)
        plan.append({
            "pair_id": row["id"], "name": row["name"], "fit_id": fit["id"], "label_set_id": ls["id"], "seed": seed,
            "fit_file": fit["path"], "fit_sha256": fit["checksum"], "ground_file": fit["ground_path"],
            "quality": fit["quality"], "epe3d": fit["epe3d"], "inputs": store.pairs.source(row["id"]).to_dict(),
        })
    return plan, skipped


def export_project(
    store: Store,
    out: str | Path,
    options: ExportOptions = ExportOptions(),
    *,
    overwrite: bool = False,
    on_progress: Callable[[dict], None] | None = None,
) -> ExportReport:
    """Export the project's reviewed label sets to the folder ``out`` (module docstring).

    overwrite: replace ``out`` when it already holds an sfl export (anything else is refused).
    on_progress: called after each pair with ``{"total", "done", "pair_id"}``.
    Raises :class:`ConflictError` when there is nothing to export, :class:`ExportError` (disk full,
    permissions, existing ``out``) with nothing left half-written.
    """
    t0 = time.perf_counter()
    out = Path(out)
    _check_target(out, overwrite)
    job = store.jobs.start("export", {"out": str(out), **asdict(options)}, exclusive=False)
    try:
        plan, skipped = plan_export(store, options)
        if not plan:
            which = "accepted" if options.approved_only else "labelled or accepted"
            raise ConflictError(f"project {store.name} has no {which} pairs to export"
                                + (" (accept some with `sfl review`, or pass --all)" if options.approved_only else ""))
        store.jobs.update(job["id"], total=len(plan))
        manifest = _manifest_head(store.root, options)
        manifest["pairs"] = plan
        n_samples, digest = _write_export(store.root, manifest, out, overwrite, on_progress)
        row = store.exports.add(path=str(out.resolve()), format=options.format, params=asdict(options),
                               n_pairs=len(plan), n_samples=n_samples, manifest_sha256=digest)
    except BaseException as exc:
        store.jobs.finish(job["id"], "cancelled" if isinstance(exc, KeyboardInterrupt) else "failed",
                         f"{type(exc).__name__}: {exc}")
        raise
    store.jobs.finish(job["id"], "done", f"{n_samples} samples to {out}")
    return ExportReport(project=store.name, path=str(out.resolve()), format=options.format, export_id=row["id"],
                        n_pairs=len(plan), n_samples=n_samples, skipped=skipped, manifest_sha256=digest,
                        seconds=time.perf_counter() - t0)


def export_from_manifest(manifest_path: str | Path, out: str | Path, *, project: str | Path | None = None,
                         overwrite: bool = False) -> ExportReport:
    """Write again, bit for bit, the export described by ``manifest_path`` into ``out``.

    project: the project folder (default: the one recorded in the manifest). The recorded fit
    files and sources must be unchanged (checksums are verified; :class:`FileChanged` otherwise).
    """
    t0 = time.perf_counter()
    manifest = json.loads(Path(manifest_path).read_text())
    if manifest.get("schema") != MANIFEST_SCHEMA or manifest.get("schema_version") != MANIFEST_VERSION:
        raise InvalidArgument(f"{manifest_path} is not an sfl export manifest (version {MANIFEST_VERSION})")
    root = Path(project) if project is not None else Path(manifest["project"]["path"])
    out = Path(out)
    _check_target(out, overwrite)
    n_samples, digest = _write_export(root, manifest, out, overwrite, None)
    return ExportReport(project=root.resolve().name, path=str(out.resolve()), format=manifest["options"]["format"],
                        n_pairs=len(manifest["pairs"]), n_samples=n_samples, manifest_sha256=digest,
                        seconds=time.perf_counter() - t0)


def _check_target(out: Path, overwrite: bool) -> None:
    if out.exists():
        if not overwrite:
            raise ExportError(f"{out} already exists; choose a new folder, or pass --overwrite to replace an earlier export")
        if not out.is_dir() or not _is_sfl_export(out):
            raise ExportError(f"{out} is not an sfl export (no {MANIFEST} of schema {MANIFEST_SCHEMA}); refusing to replace it")


def _check_format(fmt: str) -> None:
    """Refuse, with a sentence, a format this sfl does not know or cannot write here."""
    if fmt not in EXPORT_FORMATS:
        raise InvalidArgument(f"unknown export format {fmt!r}; choose from {', '.join(EXPORT_FORMATS)}")
    if fmt == "opensceneflow":
        try:
            import h5py  # noqa: F401
        except ImportError:
            raise ExportError("the opensceneflow format writes HDF5 files with h5py, which is not installed "
                              "(pip install h5py)") from None


def _manifest_head(root: Path, options: ExportOptions) -> dict:
    import numpy as np

    from sfl_core.augment import resolve_augment_config, with_overrides

    _check_format(options.format)
    cfg = with_overrides(resolve_augment_config(options.augment), variants=options.variants)
    software = {"sfl": software_version(), "numpy": np.__version__}
    if options.format == "opensceneflow":
        import h5py

        software.update(h5py=h5py.__version__, hdf5=h5py.version.hdf5_version)
    elif options.format == "av2":
        import pyarrow
        import scipy

        software.update(pyarrow=pyarrow.__version__, scipy=scipy.__version__)
    return {
        "schema": MANIFEST_SCHEMA, "schema_version": MANIFEST_VERSION,
        "software": software,
        "project": {"name": root.resolve().name, "path": str(root.resolve())},
        "options": asdict(options), "augment_config": cfg.to_dict(),
        "sampling": "sfl_core.preprocess.sample_indices(evaluation_mask(pc1, ground=fit ground1), points, seed)",
    }


STALE_PARTIAL_S = 24 * 3600.0
"""A partial export folder of another host untouched this long is taken as abandoned."""


def _host_tag() -> str:
    """This machine's name as partial folders carry it (``-`` separates the parts of the tag)."""
    import socket

    return socket.gethostname().replace("-", "_")


def stale_partials(folder: Path) -> list[Path]:
    """The hidden partial folders in ``folder`` that no running export is writing: those of this
    host whose process is gone, and any untouched for :data:`STALE_PARTIAL_S` (a killed export, a
    crash, a full disk)."""
    import time

    from app.store.base import pid_alive

    out = []
    if not Path(folder).is_dir():
        return out
    host = _host_tag()
    for child in Path(folder).iterdir():
        if not child.name.startswith(".") or (".partial-" not in child.name and ".old-" not in child.name):
            continue
        tag = child.name.split(".partial-", 1)[-1].split("-")
        try:
            age = time.time() - child.stat().st_mtime
        except OSError:
            continue
        ours = len(tag) >= 3 and tag[0] == host
        if ".old-" in child.name or age > STALE_PARTIAL_S or (ours and tag[1].isdigit() and not pid_alive(int(tag[1]))):
            out.append(child)
    return sorted(out)


def _write_export(root: Path, manifest: dict, out: Path, overwrite: bool, on_progress) -> tuple[int, str]:
    """Write every sample and the manifest into a temporary folder, then rename it to ``out``
    (partial folders left by earlier exports that died are removed first)."""
    _check_format(manifest["options"]["format"])
    for stale in stale_partials(out.parent):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.partial-{_host_tag()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    doing = f"writing the export to {out}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
        samples = []
        for k, entry in enumerate(manifest["pairs"]):
            samples += _write_pair(root, entry, manifest, tmp)
            if on_progress is not None:
                on_progress({"total": len(manifest["pairs"]), "done": k + 1, "pair_id": entry["pair_id"]})
        manifest = dict(manifest, samples=samples)
        if manifest["options"]["format"] == "opensceneflow":
            manifest["index_files"] = _write_osf_indexes(tmp, samples)
        text = json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False)
        (tmp / MANIFEST).write_text(text)
        digest = "sha256:" + hashlib.sha256(text.encode()).hexdigest()
        _swap_in(tmp, out, overwrite)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        mapped = os_error(exc, doing)
        if mapped is not None:
            raise ExportError(f"{mapped}; nothing was written") from None
        raise ExportError(f"failed while {doing} ({exc}); nothing was written") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return len(samples), digest


def _swap_in(tmp: Path, out: Path, overwrite: bool) -> None:
    if out.exists() and overwrite:
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)


def _write_pair(root: Path, entry: dict, manifest: dict, tmp: Path) -> list[dict]:
    import numpy as np

    from app.pair_io import read_fit_files, read_pair
    from app.projects import inside_project
    from sfl_core.augment import AugmentConfig, make_label
    from sfl_core.frames import lidar_to_camera
    from sfl_core.metrics import evaluation_mask
    from sfl_core.preprocess import sample_indices

    options = manifest["options"]
    cfg = AugmentConfig.from_dict(manifest["augment_config"])
    pid = entry["pair_id"]
    try:
        pair = read_pair(PairSource.from_dict(entry["inputs"]))
        ground_file = inside_project(root, entry["ground_file"])
        fit, ground1 = read_fit_files(inside_project(root, entry["fit_file"]), ground_file, n_rows=len(pair.pc1),
                                      sha256=entry.get("fit_sha256") or None, what=f"the fit of pair {pid}")
        if ground1 is None:
            raise FileNotFoundError(f"the ground mask {ground_file} of pair {pid} is missing")
    except (FileNotFoundError, ValueError, StoreError) as exc:
        raise ExportError(f"pair {pid} cannot be exported: {exc}") from None
    region = evaluation_mask(pair.pc1, ground=ground1)
    if not region.any():
        raise ExportError(f"pair {entry['pair_id']} has no non-ground point within 35 m to export")
    seed = int(entry["seed"])
    rows = np.flatnonzero(region) if options["points"] == 0 else sample_indices(region, options["points"], seed=seed)
    fmt = options["format"]
    if fmt in ("opensceneflow", "av2"):
        classes = _sample_classes(pair, rows, pid)
        dt_ns = _time_step_ns(pair)
    samples = []
    for v in range(options["variants"]):
        label = make_label(pair.pc1, fit, cfg, seed=seed, variant=v, rows=rows)
        stem = f"{entry['pair_id']:06d}_{v:03d}"
        extra = {}
        if fmt == "npz":
            files = [f"{stem}.npz"]
            write_npz(tmp / files[0], {
                "pc1": label.pc1, "pc2": label.pc2, "flow": label.flow, "dynamic": label.dynamic,
                "box": label.box.astype(np.int64), "rows": label.rows.astype(np.int64),
                "point_box": fit.point_box[rows].astype(np.int64),
                "ego_T": fit.ego_T, "boxes": fit.boxes, "box_T": fit.box_T, "motion_prob": fit.motion_prob,
                "kept": fit.kept, "label_ego_T": label.ego_T, "label_box_T": label.box_T,
                "threshold": np.float64(label.threshold),
                "pair_id": np.int64(entry["pair_id"]), "fit_id": np.int64(entry["fit_id"]),
                "label_set_id": np.int64(entry["label_set_id"]), "seed": np.int64(seed), "variant": np.int64(v),
            })
        elif fmt == "kitti-sf":
            files = [f"{stem}/pc1.npy", f"{stem}/pc2.npy"]
            (tmp / stem).mkdir()
            write_npy(tmp / files[0], lidar_to_camera(label.pc1))
            write_npy(tmp / files[1], lidar_to_camera(label.pc2))
        elif fmt == "opensceneflow":
            files = [f"{stem}.h5"]
            ids = {"pair_id": np.int64(pid), "fit_id": np.int64(entry["fit_id"]),
                   "label_set_id": np.int64(entry["label_set_id"]), "seed": np.int64(seed), "variant": np.int64(v),
                   "threshold": np.float64(label.threshold)}
            write_h5(tmp / files[0], _opensceneflow_groups(label, ground1[label.rows], classes, dt_ns), attrs=ids)
            extra = {"scene_id": stem, "timestamps_ns": [0, dt_ns]}
        elif fmt == "av2":
            files = _write_av2_log(tmp, stem, label, ground1[label.rows], classes, dt_ns)
            extra = {"log_id": stem, "timestamps_ns": [0, dt_ns]}
        else:
            raise InvalidArgument(f"unknown export format {fmt!r}; choose from {', '.join(EXPORT_FORMATS)}")
        speed = np.linalg.norm(label.flow.astype(np.float64), axis=1)
        samples.append({
            "files": files, "sha256": [file_checksum(tmp / f) for f in files],
            "pair_id": entry["pair_id"], "fit_id": entry["fit_id"], "label_set_id": entry["label_set_id"],
            "seed": seed, "variant": v, "n_points": int(label.n_points), "n_dynamic": int(label.dynamic.sum()),
            "n_dynamic_boxes": int(label.dynamic_boxes.sum()), "threshold": float(label.threshold),
            "mean_flow_m": float(speed.mean()), "max_flow_m": float(speed.max()), **extra,
        })
    return samples


def _time_step_ns(pair) -> int:
    """The time from a pair's source scan to its target in integer nanoseconds: the pair's own
    timestamps when it has increasing ones, else :data:`DEFAULT_DT_NS`."""
    import math

    if pair.timestamps is not None:
        dt = float(pair.timestamps[1]) - float(pair.timestamps[0])
        if math.isfinite(dt) and round(dt * 1e9) > 0:
            return int(round(dt * 1e9))
    return DEFAULT_DT_NS


def _sample_classes(pair, rows, pair_id: int):
    """(S,) int32 class ids (:data:`sfl_core.metrics.AV2_CATEGORIES`, -1 = background) of the
    exported rows: the pair's ``classes``, or -1 everywhere when it has none. Ids outside the
    Argoverse 2 table cannot be stored by the formats that take them and raise :class:`ExportError`."""
    import numpy as np

    from sfl_core.metrics import AV2_CATEGORIES

    if pair.classes is None:
        return np.full(len(rows), -1, dtype=np.int32)
    classes = np.asarray(pair.classes)[rows].astype(np.int32)
    odd = np.unique(classes[(classes < min(AV2_CATEGORIES)) | (classes > max(AV2_CATEGORIES))])
    if odd.size:
        raise ExportError(f"pair {pair_id} has class ids {', '.join(str(c) for c in odd[:5])} outside the Argoverse 2 "
                          f"categories ({min(AV2_CATEGORIES)}..{max(AV2_CATEGORIES)}), which this format stores; "
                          "export it as npz or kitti-sf")
    return classes


def _opensceneflow_groups(label, ground, classes, dt_ns: int) -> dict[str, dict]:
    """The two groups of a sample's OpenSceneFlow ``.h5`` (module docstring), keyed ``"0"`` (the
    source) and ``str(dt_ns)`` (the target).

    label: the :class:`sfl_core.augment.Label` (S rows, lidar frame); ground: (S,) bool, the fit's
    ground mask at ``label.rows``; classes: (S,) int32 sfl class ids (-1 = background).
    """
    import numpy as np

    from sfl_core.ops.so3 import se3_inverse

    assert label.box.max(initial=-1) < np.iinfo(np.int16).max, "box ids must fit OpenSceneFlow's int16 instance ids"
    ground = np.asarray(ground, dtype=bool)
    source = {
        "lidar": label.pc1.astype(np.float32), "ground_mask": ground, "pose": np.eye(4, dtype=np.float64),
        "flow": label.flow.astype(np.float32), "flow_is_valid": label.valid.astype(bool),
        "flow_category_indices": (classes + 1).astype(np.uint8), "flow_instance_id": (label.box + 1).astype(np.int16),
        "ego_motion": label.ego_T.astype(np.float32),
        "dynamic": label.dynamic.astype(bool), "rows": label.rows.astype(np.int64),
    }
    target = {"lidar": label.pc2.astype(np.float32), "ground_mask": ground,
              "pose": se3_inverse(label.ego_T).astype(np.float64)}
    return {"0": source, str(int(dt_ns)): target}


def _write_osf_indexes(tmp: Path, samples: list[dict]) -> list[dict]:
    """Write :data:`OSF_INDEX_FILES` for the scenes of ``samples`` (in scene order, frames by time,
    as OpenSceneFlow's ``create_reading_index`` lists them: ``[scene_id, key]`` lists of strings)
    and return their ``{"file", "sha256"}`` records."""
    import pickle

    scenes = sorted((s["scene_id"], s["timestamps_ns"]) for s in samples)
    total = [[scene, str(t)] for scene, times in scenes for t in sorted(times)]
    flow = [[scene, str(min(times))] for scene, times in scenes]
    out = []
    for name, index in zip(OSF_INDEX_FILES, (total, flow)):
        with open(tmp / name, "wb") as f:
            f.write(pickle.dumps(index, protocol=_PICKLE_PROTOCOL))
        out.append({"file": name, "sha256": file_checksum(tmp / name)})
    return out


def _quaternion_rows(T) -> dict:
    """``qw, qx, qy, qz, tx_m, ty_m, tz_m`` (F,) float64 columns of rigid transforms T (F,4,4)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # (F, 4), scalar last
    return {"qw": q[:, 3].copy(), "qx": q[:, 0].copy(), "qy": q[:, 1].copy(), "qz": q[:, 2].copy(),
            "tx_m": np.ascontiguousarray(T[:, 0, 3]), "ty_m": np.ascontiguousarray(T[:, 1, 3]),
            "tz_m": np.ascontiguousarray(T[:, 2, 3])}


def _write_av2_log(tmp: Path, log_id: str, label, ground, classes, dt_ns: int) -> list[str]:
    """Write one sample as an Argoverse 2 log and its flow label (module docstring); returns the
    files written, relative to ``tmp``.

    label: the :class:`sfl_core.augment.Label`; ground: (S,) bool at ``label.rows``; classes: (S,)
    int32 sfl class ids, which are the evaluator's own (-1 = background).
    """
    import numpy as np

    from sfl_core.ops.so3 import se3_inverse

    log = f"{AV2_SPLIT}/{log_id}"
    sweeps = [f"{log}/sensors/lidar/0.feather", f"{log}/sensors/lidar/{int(dt_ns)}.feather"]
    poses = f"{log}/city_SE3_egovehicle.feather"
    raster = f"{log}/map/{log_id}_ground_height_surface____sfl.npy"
    sim2 = f"{log}/map/{log_id}___img_Sim2_city.json"
    flow = f"{AV2_SPLIT}_sceneflow_feather/{log_id}/0.feather"
    for folder in (f"{log}/sensors/lidar", f"{log}/map", f"{AV2_SPLIT}_sceneflow_feather/{log_id}"):
        (tmp / folder).mkdir(parents=True, exist_ok=True)
    for path, pts in zip(sweeps, (label.pc1, label.pc2)):
        pts = np.asarray(pts, dtype=np.float32)
        write_feather(tmp / path, {"x": pts[:, 0].copy(), "y": pts[:, 1].copy(), "z": pts[:, 2].copy()})
    T = np.stack([np.eye(4), se3_inverse(label.ego_T)])  # (2, 4, 4) T_city_ego, city = the source frame
    write_feather(tmp / poses, {"timestamp_ns": np.array([0, int(dt_ns)], dtype=np.int64), **_quaternion_rows(T)})
    write_npy(tmp / raster, np.full((1, 1), np.nan, dtype=np.float32))
    (tmp / sim2).write_text(json.dumps({"R": [1.0, 0.0, 0.0, 1.0], "t": [0.0, 0.0], "s": 1.0}))
    f = np.asarray(label.flow, dtype=np.float32)
    write_feather(tmp / flow, {
        "flow_tx_m": f[:, 0].copy(), "flow_ty_m": f[:, 1].copy(), "flow_tz_m": f[:, 2].copy(),
        "is_valid": label.valid.astype(bool), "classes_0": classes.astype(np.int8),
        "is_dynamic": label.dynamic.astype(bool), "is_ground_0": np.asarray(ground, dtype=bool),
    })
    return sweeps + [poses, raster, sim2, flow]
