"""``sfl import``: register recordings and pair files in a project (no point is copied).

Formats:

- ``auto`` (the default): what the source is, from its content (:func:`plan_import`); a folder that
  is no source itself is searched for sources (a dataset root of sequences and pair folders),
  each imported as its own source.
- ``kitti``, ``argoverse2``, ``nuscenes``, ``folder``, ``frames-npz``: a sequence read with
  :func:`sfl_core.io.load_sequence`; consecutive frames ``step`` apart become pairs, gaps are
  detected (:func:`sfl_core.io.consecutive_pairs`) and reported, never paired. ``frames-npz`` is
  one multi-frame ``.npz`` (Ouster / VeloView decodes: ``xyz_0, xyz_1, ...``) or a folder of them,
  each file its own sequence: frames of different files (different sensors) are never paired.
  An Argoverse 2 log's ``flow_labels.feather`` is ground truth for the pair of sweeps it labels.
- ``pairs``: one pair file or folder in the canonical schema or any of its adapters
  (:func:`sfl_core.io.load_pair`), a folder of them, or a folder of such folders (recursively);
  the flow comes along with its kind (``gt``, ``ego-only`` or ``pseudo``).

The labeller preset recorded for a pair follows :func:`sfl_core.io.preset_for` (by the frame the
data is in); ``--preset`` overrides it. Poses (KITTI ``poses.txt`` with its calibration, AV2
``city_SE3_egovehicle.feather``, the poses inside a multi-frame npz) are stored per frame.

Files are recorded by absolute path, symbolic links not resolved (a linked dataset stays linked).
Registration reads only what it must: scans are hashed (sha256) and counted from their size when
the format allows, not parsed; pair files are read once to learn their flow kind and sizes.
Re-importing is idempotent: frames are matched by (path, key) and pairs by their two frames; a file
whose checksum changed is updated and its pairs go back to ``new``. A pair whose two scans are
already in the project under other paths (the same checksums: a copied dataset, or the same
sweeps reached through another format) is skipped with a note.
"""

from __future__ import annotations

import dataclasses
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

from app.errors import InvalidArgument, os_error
from app.labelling import check_preset
from app.pair_io import checksum
from app.store import Store

IMPORT_FORMATS: tuple[str, ...] = ("auto", "kitti", "argoverse2", "nuscenes", "folder", "frames-npz", "pairs")
SEQUENCE_IMPORTS: tuple[str, ...] = ("kitti", "argoverse2", "nuscenes", "folder", "frames-npz")
MAX_DEPTH = 6
"""How deep a folder is searched for sources (``auto``, ``pairs``, ``frames-npz``)."""

# Bytes per point of the scan formats whose point count follows from the file size.
_RECORD_BYTES = {"kitti": 16, "nuscenes": 20}


def _natural_key(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name))


@dataclass
class ImportReport:
    """What one import did (``sfl import --json`` prints :meth:`to_dict`).

    frames_* / pairs_*: counts of rows added, already there (kept) or changed on disk; failed:
    pairs registered as failed with their reason ``[{"pair_id", "name", "error"}]``; skipped:
    candidates not imported ``[{"what", "reason"}]`` (gaps, non-pair files, pairs already in the
    project under other paths); pair_ids: every pair of this source, in order; sources: each
    source found ``[{"path", "format", "pairs", "pairs_added"}]`` (several for a dataset root).
    """

    project: str
    source: str
    format: str
    step: int
    frames_added: int = 0
    frames_kept: int = 0
    frames_changed: int = 0
    pairs_added: int = 0
    pairs_kept: int = 0
    failed: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    pair_ids: list[int] = field(default_factory=list)
    sources: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict of every field."""
        return asdict(self)


@dataclass
class _Frame:
    path: str
    key: str
    name: str
    format: str
    checksum: str = ""
    frame_index: int | None = None
    timestamp: float | None = None
    n_points: int | None = None
    pose: list[float] | None = None


@dataclass
class _Pair:
    frame1: int
    frame2: int
    name: str
    preset: str
    flow_kind: str = "none"
    pair_path: str | None = None
    pair_format: str | None = None
    error: str | None = None


def import_source(
    store: Store,
    source: str | Path,
    format: str = "auto",
    *,
    step: int = 1,
    limit: int | None = None,
    preset: str | None = None,
    key: str | None = None,
    poses: str | Path | None = None,
    calib: str | Path | None = None,
    hash_threads: int = 4,
) -> ImportReport:
    """Register ``source`` in ``store`` (module docstring) and return the report.

    step: frame distance of a pair (sequences only); limit: import at most this many pairs (the
    first ones in recording order, over every source found); preset: labeller preset recorded for
    the new pairs (default :func:`sfl_core.io.preset_for`); key: the array holding the points in
    each ``.npz`` scan of a ``folder`` sequence (files holding several clouds); poses / calib: a pose
    file and KITTI calibration overriding what the sequence folder holds; hash_threads: files
    hashed in parallel. Raises ``FileNotFoundError`` / ``ValueError`` (incl.
    :class:`sfl_core.errors.SequenceError`) naming the source when it cannot be read as ``format``.
    """
    t0 = time.perf_counter()
    if format not in IMPORT_FORMATS:
        raise InvalidArgument(f"unknown import format {format!r}; choose from {', '.join(IMPORT_FORMATS)}")
    if isinstance(step, bool) or not isinstance(step, int) or step < 1:
        raise InvalidArgument(f"--step must be a positive integer, got {step!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise InvalidArgument(f"--limit must be a positive integer, got {limit!r}")
    src = Path(source)
    if not src.exists():
        raise FileNotFoundError(f"import source {src} does not exist")
    for what, extra in (("--poses", poses), ("--calib", calib)):
        if extra is not None and not Path(extra).is_file():
            raise FileNotFoundError(f"{what} file {extra} does not exist")
    if preset is not None:
        check_preset(preset)
    src_abs = os.path.abspath(src)
    report = ImportReport(project=store.name, source=src_abs, format=format, step=step)
    units = plan_import(src, format, report)
    if (key or poses or calib) and not any(u[1] in SEQUENCE_IMPORTS for u in units):
        raise InvalidArgument("--key, --poses and --calib apply to sequences, but "
                              f"{src} holds only pair files")
    if len(units) > 1 and (poses or calib):
        raise InvalidArgument(f"--poses / --calib name one sequence's files, but {src} holds {len(units)} sources; "
                              "import that sequence on its own")
    existing = store.frames.by_checksum()
    for unit_path, unit_format in units:
        left = None if limit is None else limit - len(report.pair_ids)
        if left is not None and left <= 0:
            report.notes.append(f"--limit {limit} reached; {unit_path} and later sources were not imported")
            break
        _import_unit(store, Path(unit_path), unit_format, report, step=step, limit=left, preset=preset, key=key,
                     poses=poses, calib=calib, hash_threads=hash_threads, existing=existing)
    if len(units) == 1:
        report.format = units[0][1]
        report.step = step if units[0][1] != "pairs" else 1
    report.seconds = time.perf_counter() - t0
    return report


def plan_import(src: Path, format: str, report: ImportReport | None = None) -> list[tuple[str, str]]:
    """The sources ``src`` holds as ``[(absolute path, format)]``, in natural name order.

    ``auto``: a file is a multi-frame npz (``frames-npz``) or a pair file; a folder is a KITTI
    sequence (``velodyne/``), an Argoverse 2 log (``sensors/lidar/``), a pair folder, a folder of
    pair files, a folder of multi-frame npz files (each its own sequence), or a folder of scans;
    a folder that is none of these is searched, :data:`MAX_DEPTH` levels deep, and hidden entries
    are passed over. An explicit sequence format on a folder that is not such a sequence searches
    its subfolders the same way; ``pairs`` searches subfolders when the folder holds no pair file.
    Raises :class:`InvalidArgument` naming the source when nothing importable is found.
    """
    src = Path(os.path.abspath(src))
    found: list[tuple[str, str]] = []
    skipped: list[dict] = []
    _plan(src, format, found, skipped, 0)
    if report is not None:
        report.skipped += skipped
    if not found:
        why = "; ".join(f"{s['what']}: {s['reason']}" for s in skipped[:3])
        what = "sources" if format == "auto" else f"{format!r} sources"
        raise InvalidArgument(f"{src} holds no {what} sfl can import (see `sfl formats`)" + (f" ({why})" if why else ""))
    return found


def _classify(path: Path, format: str) -> str | None:
    """The import format ``path`` itself is (for ``format``), or None when it is not one."""
    from sfl_core.errors import SequenceError
    from sfl_core.io import detect_sequence_format

    if path.is_file():
        low = path.name.lower()
        if format in ("auto", "frames-npz") and low.endswith(".npz") and _is_frames_npz(path):
            return "frames-npz"
        if format in ("auto", "pairs") and _pair_format_of(path) is not None:
            return "pairs"
        return None
    if format == "frames-npz":
        return None
    if format == "pairs":
        return "pairs" if _pair_folder(path, av2_log=True) or _pair_files(path) else None
    try:
        seq = detect_sequence_format(path)
    except SequenceError:
        seq = None
    if format in SEQUENCE_IMPORTS:
        if format == "folder":
            return "folder" if seq in ("folder", "nuscenes") else None
        return format if seq == format else None
    # auto
    if seq in ("kitti", "argoverse2"):
        return seq
    if _pair_folder(path) or _pair_files(path):
        return "pairs"
    if seq in ("folder", "nuscenes"):
        if _frames_npz_files(path):
            return None
        # One scan (a pose or calibration text among sensor files) is no sequence: look further down.
        return seq if _scan_count(path) >= 2 or not _subfolders(path) else None
    return None


def _scan_count(path: Path) -> int:
    from sfl_core.io import is_scan_file

    return sum(1 for f in path.iterdir() if f.is_file() and is_scan_file(f) and not f.name.startswith("."))


def _plan(path: Path, format: str, found: list, skipped: list, depth: int) -> None:
    kind = _classify(path, format)
    if kind is not None:
        found.append((str(path), kind))
        if kind == "pairs" and path.is_dir() and not _pair_folder(path, av2_log=True) and depth < MAX_DEPTH:
            # A folder of pair files may also hold folders of more of them (a dataset's examples).
            for child in _subfolders(path):
                if not _pair_folder(child, av2_log=True):
                    _plan(child, format, found, skipped, depth + 1)
        return
    if path.is_file():
        if depth == 0:
            raise InvalidArgument(_not_a_source(path, format))
        return
    if format in ("auto", "frames-npz"):
        multi = _frames_npz_files(path)
        if multi:
            found += [(str(f), "frames-npz") for f in multi]
            return
    if depth == 0 and format in ("kitti", "argoverse2", "nuscenes", "folder"):
        # Say why the folder itself is not one (e.g. it mixes scan types) before searching below it.
        from sfl_core.errors import SequenceError
        from sfl_core.io import load_sequence
        try:
            load_sequence(path, format=format)
        except SequenceError as exc:
            if not _subfolders(path):
                raise
            skipped.append({"what": path.name, "reason": exc.problem})
    if depth >= MAX_DEPTH:
        skipped.append({"what": str(path), "reason": f"not searched: deeper than {MAX_DEPTH} folder levels"})
        return
    for child in _subfolders(path):
        _plan(child, format, found, skipped, depth + 1)


def _not_a_source(path: Path, format: str) -> str:
    from sfl_core.io import is_scan_file

    if format in SEQUENCE_IMPORTS and format != "frames-npz":
        return f"{path} is a file; a {format!r} import reads a sequence folder (use --format pairs for pair files)"
    if format == "frames-npz":
        return f"{path} is not a multi-frame .npz (arrays xyz_0, xyz_1, ...)"
    if is_scan_file(path):
        return f"{path} is a single scan, not a pair; import the folder of its sequence"
    return f"{path} is not a pair file or multi-frame .npz sfl reads (see `sfl formats`)"


def _subfolders(path: Path) -> list[Path]:
    try:
        children = [c for c in path.iterdir() if c.is_dir() and not c.name.startswith(".")]
    except OSError as exc:
        raise (os_error(exc, f"listing {path}") or exc) from None
    return sorted(children, key=lambda p: _natural_key(p.name))


def _is_frames_npz(path: Path) -> bool:
    from sfl_core.errors import SequenceError
    from sfl_core.io.sequence import npz_frame_keys

    try:
        return bool(npz_frame_keys(path))
    except SequenceError:
        return False


def _frames_npz_files(path: Path) -> list[Path]:
    files = [f for f in path.iterdir() if f.is_file() and f.name.lower().endswith(".npz") and not f.name.startswith(".")]
    return sorted((f for f in files if _is_frames_npz(f)), key=lambda p: _natural_key(p.name))


def _pair_format_of(path: Path) -> str | None:
    """The pair format of ``path`` (:func:`sfl_core.io.detect_pair_format`), or None when it is none."""
    from sfl_core.errors import ScanFormatError
    from sfl_core.io import detect_pair_format

    try:
        return detect_pair_format(path)
    except ScanFormatError:
        return None


def _pair_folder(path: Path, *, av2_log: bool = False) -> bool:
    """True when ``path`` is a pair folder (an AV2 log counts only with ``av2_log``: ``auto``
    imports a log as the sequence it is, with its labelled pair's ground truth)."""
    fmt = _pair_format_of(path)
    return fmt is not None and (av2_log or fmt != "av2-log")


def _pair_files(path: Path) -> bool:
    """True when ``path`` directly holds a pair ``.npz`` (not a multi-frame recording)."""
    for child in path.iterdir():
        if (child.is_file() and not child.name.startswith(".") and child.name.lower().endswith(".npz")
                and not _is_frames_npz(child) and _pair_format_of(child) is not None):
            return True
    return False


def _import_unit(store: Store, src: Path, format: str, report: ImportReport, *, step: int, limit: int | None,
                 preset: str | None, key: str | None, poses, calib, hash_threads: int, existing: dict) -> None:
    """Read one source and register its frames and pairs in their own transaction."""
    unit = ImportReport(project=report.project, source=str(src), format=format, step=step if format != "pairs" else 1)
    if format == "pairs":
        frames, pairs = _scan_pairs(store, src, preset, limit, unit)
    else:
        frames, pairs = _scan_sequence(src, format, step, limit, preset, unit, key=key, poses=poses, calib=calib)

    todo = [f for f in frames if not f.checksum]
    try:
        with ThreadPoolExecutor(max(1, hash_threads)) as pool:
            for f, digest in zip(todo, pool.map(lambda fr: checksum(fr.path), todo)):
                f.checksum = digest
    except OSError as exc:
        raise (os_error(exc, f"reading {src}") or exc) from None

    with store.write():
        source_id = store.frames.register_source(str(src), format, unit.step, unit.notes)
        ids: dict[int, int] = {}
        for p in pairs:
            dup = _duplicate_of(store, frames[p.frame1], frames[p.frame2], existing)
            if dup is not None:
                unit.skipped.append({"what": p.name, "reason": (
                    f"the same scans (same checksums) are already pair {dup['id']} {dup['name']} "
                    f"({dup['frame1_path']}); not imported again")})
                continue
            for k in (p.frame1, p.frame2):
                if k not in ids:
                    f = frames[k]
                    ids[k], outcome = store.frames.register(
                        source_id=source_id, path=f.path, key=f.key, name=f.name, format=f.format, checksum=f.checksum,
                        frame_index=f.frame_index, timestamp=f.timestamp, n_points=f.n_points, pose=f.pose,
                    )
                    setattr(unit, f"frames_{outcome}", getattr(unit, f"frames_{outcome}") + 1)
                    existing.setdefault((f.checksum, f.key), ids[k])
            pid, outcome = store.pairs.register(
                source_id=source_id, frame1_id=ids[p.frame1], frame2_id=ids[p.frame2], name=p.name, preset=p.preset,
                flow_kind=p.flow_kind, pair_path=p.pair_path, pair_format=p.pair_format, error=p.error,
            )
            unit.pair_ids.append(pid)
            setattr(unit, f"pairs_{outcome}", getattr(unit, f"pairs_{outcome}") + 1)
            if p.error:
                unit.failed.append({"pair_id": pid, "name": p.name, "error": p.error})
    for name in ("frames_added", "frames_kept", "frames_changed", "pairs_added", "pairs_kept"):
        setattr(report, name, getattr(report, name) + getattr(unit, name))
    report.failed += unit.failed
    report.skipped += unit.skipped
    report.pair_ids += unit.pair_ids
    many = report.source != str(src)
    report.notes += [f"{src.name}: {n}" if many else n for n in unit.notes]
    report.sources.append({"path": str(src), "format": format, "pairs": len(unit.pair_ids),
                           "pairs_added": unit.pairs_added})


def _duplicate_of(store: Store, f1: "_Frame", f2: "_Frame", existing: dict) -> dict | None:
    """The registered pair whose frames have these frames' checksums and keys under other paths, or None."""
    a, b = existing.get((f1.checksum, f1.key)), existing.get((f2.checksum, f2.key))
    if a is None or b is None:
        return None
    if store.frames.find(f1.path, f1.key) is not None and store.frames.find(f2.path, f2.key) is not None:
        return None  # these files are registered already (a re-import, or a file that changed)
    pair = store.pairs.find(a, b)
    if pair is None:
        return None
    return {"id": pair["id"], "name": pair["name"], "frame1_path": store.frames.get(a)["path"]}


def _scan_sequence(src: Path, format: str, step: int, limit: int | None, preset: str | None,
                   report: ImportReport, *, key: str | None = None, poses=None,
                   calib=None) -> tuple[list[_Frame], list[_Pair]]:
    from sfl_core.io import consecutive_pairs, detect_scan_format, load_sequence, preset_for

    if format != "frames-npz" and not src.is_dir():
        raise InvalidArgument(f"{src} is a file; a {format!r} import reads a sequence folder (use --format pairs for pair files)")
    seq = load_sequence(src, format=format, poses=poses, calib=calib)
    if key is not None:
        if seq.format != "folder" or not all(detect_scan_format(f.path) == "npz" for f in seq.frames):
            raise InvalidArgument(f"--key names the points array of .npz scans, but {src} is a {seq.format!r} "
                                  "sequence of other files")
        _check_key(seq.frames[0].path, key)
    pairs, skipped = consecutive_pairs(seq, step=step)
    if limit is not None:
        pairs = pairs[:limit]
    report.notes += list(seq.notes)
    report.skipped += [{"what": f"{seq.frames[s.first].name} -> {seq.frames[s.second].name}", "reason": s.gap_reason}
                       for s in skipped]
    used = sorted({i for p in pairs for i in (p.first, p.second)})
    position = {i: k for k, i in enumerate(used)}
    frames = []
    for i in used:
        ref = seq.frames[i]
        path = Path(os.path.abspath(ref.path))
        fmt = seq.scan_format or detect_scan_format(path)
        n_points = None
        if fmt in _RECORD_BYTES and ref.key is None:
            size = path.stat().st_size
            n_points = size // _RECORD_BYTES[fmt] if size % _RECORD_BYTES[fmt] == 0 else None
        frames.append(_Frame(
            path=str(path), key=ref.key or key or "", name=ref.name, format=fmt, frame_index=ref.index,
            timestamp=ref.timestamp, n_points=n_points,
            pose=None if ref.pose is None else [float(v) for v in ref.pose.reshape(-1)],
        ))
    scan_kind = seq.scan_format or (frames[0].format if frames else None)
    chosen = preset or preset_for(seq.format if seq.format != "folder" else scan_kind)
    out = [
        _Pair(frame1=position[p.first], frame2=position[p.second], name=_pair_name(seq, p), preset=chosen)
        for p in pairs
    ]
    if seq.format == "argoverse2":
        _attach_av2_labels(src, out, frames, report)
    return frames, out


def _pair_name(seq, p) -> str:
    """``a-b`` of the frame names; ``file:xyz_0-xyz_1`` for two frames of one multi-frame file."""
    r1, r2 = seq.frames[p.first], seq.frames[p.second]
    if r1.key and r2.key and r1.path == r2.path:
        return f"{r1.name}-{r2.key}"
    return f"{r1.name}-{r2.name}"


def _check_key(path: str, key: str) -> None:
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            names = list(z.files)
    except (OSError, ValueError) as exc:
        raise InvalidArgument(f"{path} is not a readable .npz file: {exc}") from None
    if key not in names:
        raise InvalidArgument(f"--key {key!r} is not an array of {path}; it holds {', '.join(names[:12])}")


def _attach_av2_labels(root: Path, pairs: list[_Pair], frames: list[_Frame], report: ImportReport) -> None:
    """Make the pair that an AV2 log's ``flow_labels.feather`` labels a ground-truth pair."""
    from sfl_core.errors import ScanFormatError
    from sfl_core.io.pairs import av2_labelled_sweeps

    if not (root / "flow_labels.feather").is_file():
        return
    try:
        first, second = av2_labelled_sweeps(root)
    except ScanFormatError as exc:
        report.notes.append(f"flow_labels.feather is not used: {exc.problem}")
        return
    for p in pairs:
        if (frames[p.frame1].path, frames[p.frame2].path) == (os.path.abspath(first), os.path.abspath(second)):
            p.pair_path, p.pair_format, p.flow_kind = str(root), "av2-log", "gt"
            report.notes.append(f"flow_labels.feather is the ground truth of pair {p.name}")
            return
    report.notes.append(f"flow_labels.feather labels sweep {Path(first).name}, whose pair is not imported")


def _pair_candidates(src: Path, report: ImportReport) -> list[Path]:
    from sfl_core.errors import ScanFormatError
    from sfl_core.io import detect_pair_format

    if src.is_file():
        return [src]
    try:
        detect_pair_format(src)
        return [src]
    except ScanFormatError:
        pass
    out = []
    for child in sorted(src.iterdir(), key=lambda p: _natural_key(p.name)):
        if child.name.startswith("."):
            continue
        if child.is_file() and not child.name.lower().endswith(".npz"):
            report.skipped.append({"what": child.name, "reason": "not a pair file (pair files are .npz)"})
            continue
        if child.is_file() and _is_frames_npz(child):
            report.skipped.append({"what": child.name, "reason": "a multi-frame recording, not a pair file "
                                   "(import it with --format frames-npz)"})
            continue
        if child.is_dir():
            try:
                detect_pair_format(child)
            except ScanFormatError:
                continue  # not a pair folder: plan_import searches it as a source of its own
        out.append(child)
    if not out:
        raise InvalidArgument(f"{src} holds no pair files or pair folders (see `sfl formats`)")
    return out


def _known_pair(store: Store, path: Path, digest: str) -> tuple[list[_Frame], _Pair] | None:
    """The frames and pair already registered for an unchanged pair file (so it is not read again)."""
    rows = [store.frames.find(str(path), key) for key in ("pc1", "pc2")]
    if any(r is None or r["checksum"] != digest for r in rows):
        return None
    pair = store.pairs.find(rows[0]["id"], rows[1]["id"])
    if pair is None or pair["error"]:
        return None
    frames = [_Frame(path=r["path"], key=r["key"], name=r["name"], format=r["format"], checksum=r["checksum"],
                     timestamp=r["timestamp"], n_points=r["n_points"]) for r in rows]
    return frames, _Pair(frame1=0, frame2=1, name="", preset=pair["preset"], flow_kind=pair["flow_kind"],
                         pair_path=str(path), pair_format=pair["pair_format"])


def _scan_pairs(store: Store, src: Path, preset: str | None, limit: int | None,
                report: ImportReport) -> tuple[list[_Frame], list[_Pair]]:
    from sfl_core.io import detect_pair_format, load_pair, preset_for

    frames: list[_Frame] = []
    pairs: list[_Pair] = []
    for path in _pair_candidates(src, report):
        if limit is not None and len(pairs) >= limit:
            break
        path = Path(os.path.abspath(path))
        name = path.name[:-4] if path.name.lower().endswith(".npz") else path.name
        k = len(frames)
        # An AV2 log's frames are its two sweep files, hashed later; the log folder itself (a whole
        # drive) is neither fingerprinted nor looked up as a pair file.
        digest = "" if _pair_format_of(path) == "av2-log" else checksum(path)
        known = _known_pair(store, path, digest) if digest else None
        if known is not None:
            frames += known[0]
            pairs.append(dataclasses.replace(known[1], frame1=k, frame2=k + 1, name=name,
                                             preset=preset or known[1].preset))
            continue
        error = None
        fmt = None
        flow_kind = "none"
        sizes: tuple[int | None, int | None] = (None, None)
        stamps: tuple[float | None, float | None] = (None, None)
        sweeps = None
        try:
            fmt = detect_pair_format(path)
            pair = load_pair(path, format=fmt)
            flow_kind = pair.flow_kind
            sizes = (len(pair.pc1), len(pair.pc2))
            if pair.timestamps is not None:
                stamps = (float(pair.timestamps[0]), float(pair.timestamps[1]))
            if fmt == "av2-log":
                sweeps = pair.source[:2]
        except Exception as exc:  # readers raise zipfile/EOF errors too on truncated files
            error = f"cannot read the pair: {exc}" if str(path) in str(exc) else f"cannot read the pair {path}: {exc}"
        if sweeps is not None:
            # An AV2 log's pair is its two sweep files: the same frames a sequence import of the log
            # registers, so either route finds the other's pair (and its ground truth).
            for sweep, n, t in zip(sweeps, sizes, stamps):
                sweep = os.path.abspath(sweep)
                frames.append(_Frame(path=sweep, key="", name=Path(sweep).stem, format="argoverse2",
                                     timestamp=t, n_points=n))
            name = f"{Path(sweeps[0]).stem}-{Path(sweeps[1]).stem}"
        else:
            for key, n, t in (("pc1", sizes[0], stamps[0]), ("pc2", sizes[1], stamps[1])):
                frames.append(_Frame(path=str(path), key=key, name=f"{name}:{key}", format=fmt or "unknown",
                                     checksum=digest, timestamp=t, n_points=n))
        pairs.append(_Pair(
            frame1=k, frame2=k + 1, name=name, preset=preset or preset_for(fmt),
            flow_kind=flow_kind, pair_path=str(path), pair_format=fmt, error=error,
        ))
    return frames, pairs
