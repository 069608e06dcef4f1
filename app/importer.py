"""``sfl import``: register a recording or a set of pair files in a project (no point is copied).

Formats:

- ``kitti``, ``argoverse2``, ``nuscenes``, ``folder``: a sequence folder read with
  :func:`sfl_core.io.load_sequence`; consecutive frames ``step`` apart become pairs, gaps are
  detected (:func:`sfl_core.io.consecutive_pairs`) and reported, never paired.
- ``pairs``: one pair file or folder in the canonical schema or any of its adapters
  (:func:`sfl_core.io.load_pair`), or a folder of them; ground-truth flow comes along when the
  file has it (``flow_kind`` is recorded, EPE is computed at labelling time).

Files are recorded by absolute path, symbolic links not resolved (a linked dataset stays linked).
Registration reads only what it must: scans are hashed (sha256) and counted from their size when
the format allows, not parsed; pair files are read once to learn their flow kind and sizes.
Re-importing the same source is idempotent: frames are matched by (path, key) and pairs by their
two frames; a file whose checksum changed is updated and its pairs go back to ``new``.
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

IMPORT_FORMATS: tuple[str, ...] = ("kitti", "argoverse2", "nuscenes", "folder", "pairs")

DEFAULT_PRESETS: dict[str, str] = {
    "kitti": "kitti", "argoverse2": "argoverse2", "nuscenes": "nuscenes", "folder": "argoverse2",
    "canonical": "kitti", "av2-log": "argoverse2", "av2-pair-npz": "argoverse2",
    "icpflow-npz": "argoverse2", "kitti-egoflow-npz": "kitti", "ddf-xyz": "kitti", "3dsfl-folder": "argoverse2",
}
"""Labeller preset recorded for the pairs of each source or pair format (``--preset`` overrides).
Pairs in sfl's own schema (``canonical``, e.g. the synthetic demo pairs) are in a sensor frame with
the sensor at the origin, which the ``kitti`` preset assumes (``argoverse2`` expects the AV2 ego
frame, with the sensors 1.35 m ahead of and 1.58 m above its origin)."""

# Bytes per point of the scan formats whose point count follows from the file size.
_RECORD_BYTES = {"kitti": 16, "nuscenes": 20}


def _natural_key(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name))


@dataclass
class ImportReport:
    """What one import did (``sfl import --json`` prints :meth:`to_dict`).

    frames_* / pairs_*: counts of rows added, already there (kept) or changed on disk; failed:
    pairs registered as failed with their reason ``[{"pair_id", "name", "error"}]``; skipped:
    candidates not imported ``[{"what", "reason"}]`` (gaps, non-pair files); pair_ids: every pair
    of this source, in order.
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
    format: str,
    *,
    step: int = 1,
    limit: int | None = None,
    preset: str | None = None,
    hash_threads: int = 4,
) -> ImportReport:
    """Register ``source`` in ``store`` (module docstring) and return the report.

    step: frame distance of a pair (sequences only); limit: import at most this many pairs (the
    first ones in recording order); preset: labeller preset recorded for the new pairs (default
    from :data:`DEFAULT_PRESETS`); hash_threads: files hashed in parallel.
    Raises ``FileNotFoundError`` / ``ValueError`` (incl. :class:`sfl_core.errors.SequenceError`)
    naming the source when it cannot be read as ``format``.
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
    if preset is not None:
        check_preset(preset)
    src_abs = os.path.abspath(src)
    report = ImportReport(project=store.name, source=src_abs, format=format, step=step if format != "pairs" else 1)
    if format == "pairs":
        frames, pairs = _scan_pairs(store, src, preset, limit, report)
    else:
        frames, pairs = _scan_sequence(src, format, step, limit, preset, report)

    todo = [f for f in frames if not f.checksum]
    try:
        with ThreadPoolExecutor(max(1, hash_threads)) as pool:
            for f, digest in zip(todo, pool.map(lambda fr: checksum(fr.path), todo)):
                f.checksum = digest
    except OSError as exc:
        raise (os_error(exc, f"reading {src}") or exc) from None

    with store.write():
        source_id = store.frames.register_source(src_abs, format, report.step, report.notes)
        ids = []
        for f in frames:
            fid, outcome = store.frames.register(
                source_id=source_id, path=f.path, key=f.key, name=f.name, format=f.format, checksum=f.checksum,
                frame_index=f.frame_index, timestamp=f.timestamp, n_points=f.n_points, pose=f.pose,
            )
            ids.append(fid)
            setattr(report, f"frames_{outcome}", getattr(report, f"frames_{outcome}") + 1)
        for p in pairs:
            pid, outcome = store.pairs.register(
                source_id=source_id, frame1_id=ids[p.frame1], frame2_id=ids[p.frame2], name=p.name, preset=p.preset,
                flow_kind=p.flow_kind, pair_path=p.pair_path, pair_format=p.pair_format, error=p.error,
            )
            report.pair_ids.append(pid)
            setattr(report, f"pairs_{outcome}", getattr(report, f"pairs_{outcome}") + 1)
            if p.error:
                report.failed.append({"pair_id": pid, "name": p.name, "error": p.error})
    report.seconds = time.perf_counter() - t0
    return report


def _scan_sequence(src: Path, format: str, step: int, limit: int | None, preset: str | None,
                   report: ImportReport) -> tuple[list[_Frame], list[_Pair]]:
    from sfl_core.io import consecutive_pairs, detect_scan_format, load_sequence

    if not src.is_dir():
        raise InvalidArgument(f"{src} is a file; a {format!r} import reads a sequence folder (use --format pairs for pair files)")
    seq = load_sequence(src, format=format)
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
            path=str(path), key=ref.key or "", name=ref.name, format=fmt, frame_index=ref.index,
            timestamp=ref.timestamp, n_points=n_points,
            pose=None if ref.pose is None else [float(v) for v in ref.pose.reshape(-1)],
        ))
    chosen = preset or DEFAULT_PRESETS[format]
    out = [
        _Pair(frame1=position[p.first], frame2=position[p.second],
              name=f"{seq.frames[p.first].name}-{seq.frames[p.second].name}", preset=chosen)
        for p in pairs
    ]
    return frames, out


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
        if child.is_dir():
            try:
                detect_pair_format(child)
            except ScanFormatError as exc:
                report.skipped.append({"what": child.name, "reason": exc.problem})
                continue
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
    return frames, _Pair(frame1=0, frame2=1, name="", preset="", flow_kind=pair["flow_kind"],
                         pair_path=str(path), pair_format=pair["pair_format"])


def _scan_pairs(store: Store, src: Path, preset: str | None, limit: int | None,
                report: ImportReport) -> tuple[list[_Frame], list[_Pair]]:
    from sfl_core.io import detect_pair_format, load_pair

    frames: list[_Frame] = []
    pairs: list[_Pair] = []
    for path in _pair_candidates(src, report):
        if limit is not None and len(pairs) >= limit:
            break
        path = Path(os.path.abspath(path))
        name = path.name[:-4] if path.name.lower().endswith(".npz") else path.name
        digest = checksum(path)
        k = len(frames)
        known = _known_pair(store, path, digest)
        if known is not None:
            frames += known[0]
            pairs.append(dataclasses.replace(known[1], frame1=k, frame2=k + 1, name=name))
            continue
        error = None
        fmt = None
        flow_kind = "none"
        sizes: tuple[int | None, int | None] = (None, None)
        stamps: tuple[float | None, float | None] = (None, None)
        try:
            fmt = detect_pair_format(path)
            pair = load_pair(path, format=fmt)
            flow_kind = pair.flow_kind
            sizes = (len(pair.pc1), len(pair.pc2))
            if pair.timestamps is not None:
                stamps = (float(pair.timestamps[0]), float(pair.timestamps[1]))
        except Exception as exc:  # readers raise zipfile/EOF errors too on truncated files
            error = f"cannot read the pair: {exc}" if str(path) in str(exc) else f"cannot read the pair {path}: {exc}"
        for key, n, t in (("pc1", sizes[0], stamps[0]), ("pc2", sizes[1], stamps[1])):
            frames.append(_Frame(path=str(path), key=key, name=f"{name}:{key}", format=fmt or "unknown",
                                 checksum=digest, timestamp=t, n_points=n))
        pairs.append(_Pair(
            frame1=k, frame2=k + 1, name=name, preset=preset or DEFAULT_PRESETS.get(fmt or "", "argoverse2"),
            flow_kind=flow_kind, pair_path=str(path), pair_format=fmt, error=error,
        ))
    return frames, pairs

