"""The files behind a registered pair: checksums, reading the pair back, and a fit's files.

- :func:`file_checksum`, :func:`folder_fingerprint`, :func:`checksum`: what the importer records
  and every later reader verifies.
- :func:`read_pair`: a :class:`~app.store.PairSource` (what the store knows about a pair) -> the
  lidar-frame :class:`sfl_core.types.ScanPair`, scans checked against their checksums;
  :func:`read_frame` one scan the same way (a pair's next scan).
- :func:`write_fit_files` / :func:`read_fit_files`: a fit (``.npz`` + ``.json``) and its ground
  mask (``.ground.npz``), written atomically and read back checked against the scan.

Importing this module imports neither numpy nor torch (the functions do when they run).
"""

from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path

from app.errors import ConflictError, FileChanged
from app.store import PairSource

_HASH_CHUNK = 1 << 20


def file_checksum(path: str | Path) -> str:
    """``"sha256:<hex>"`` of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_HASH_CHUNK), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


def folder_fingerprint(path: str | Path) -> str:
    """``"listing-sha256:<hex>"`` over every file's relative path, size and modification time.

    Pair folders (an Argoverse 2 log holds a whole drive) are fingerprinted rather than hashed.
    """
    root = Path(path)
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(root).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return "listing-sha256:" + h.hexdigest()


def checksum(path: str | Path) -> str:
    """:func:`file_checksum` for a file, :func:`folder_fingerprint` for a folder."""
    return folder_fingerprint(path) if Path(path).is_dir() else file_checksum(path)


def read_pair(source: PairSource, *, verify: bool = True):
    """Read a registered pair as a lidar-frame :class:`sfl_core.types.ScanPair`: its pair file
    (``source.kind == "pair-file"``) or its two scan files.

    Raises ``FileNotFoundError`` for a missing file, :class:`~app.errors.FileChanged` when a file's
    checksum differs from the one recorded at import (``verify``), ``ValueError`` (a
    :class:`sfl_core.errors.ScanFormatError`) for an unreadable one.
    """
    from sfl_core.errors import ScanFormatError
    from sfl_core.io import load_pair
    from sfl_core.io.sequence import load_frame
    from sfl_core.types import ScanPair

    if source.kind == "pair-file" and all(f.path == source.pair_path for f in source.frames):
        checks = [(source.pair_path, source.frames[0])]  # both frames are inside the one pair file
    else:
        checks = [(f.path, f) for f in source.frames]  # scan files (an AV2 log's pair: its two sweeps)
    for path, frame in checks:
        _check_file(path, frame.checksum, verify)

    def read(path, fn):
        try:
            return fn()
        except (ValueError, OSError):
            raise
        except Exception as exc:  # readers raise zipfile / EOF errors too on truncated files
            raise ScanFormatError(path, f"is unreadable ({type(exc).__name__}: {exc})") from None

    if source.kind == "pair-file":
        fmt = source.pair_format if source.pair_format not in (None, "unknown") else "auto"
        return read(source.pair_path, lambda: load_pair(source.pair_path, format=fmt))
    f1, f2 = source.frames
    scan1 = read(f1.path, lambda: load_frame(f1.path, format=f1.format, key=f1.key or None))
    scan2 = read(f2.path, lambda: load_frame(f2.path, format=f2.format, key=f2.key or None))
    return ScanPair.from_scans(scan1, scan2, name=source.name)


def _check_file(path: str, recorded: str, verify: bool) -> None:
    if not os.path.exists(path):
        raise FileNotFoundError(f"scan file {path} is missing (moved or deleted since it was imported)")
    if verify and checksum(path) != recorded:
        raise FileChanged(f"{path} changed since it was imported (checksum differs); run `sfl import` again")


def read_frame(frame, *, verify: bool = True):
    """Read one registered scan (a :class:`~app.store.FrameSource`) as a lidar-frame
    :class:`sfl_core.types.Scan`, checked as :func:`read_pair` checks a pair's (same errors)."""
    from sfl_core.errors import ScanFormatError
    from sfl_core.io.sequence import load_frame

    _check_file(frame.path, frame.checksum, verify)
    try:
        return load_frame(frame.path, format=frame.format, key=frame.key or None)
    except (ValueError, OSError):
        raise
    except Exception as exc:
        raise ScanFormatError(frame.path, f"is unreadable ({type(exc).__name__}: {exc})") from None


def write_fit_files(fit, fit_path: str | Path, ground_path: str | Path) -> str:
    """Write a fit (``.npz`` + ``.json``) and its ground mask ``fit.ground1 (N,) bool`` atomically
    (temporary names, then renames); return the fit file's checksum. Safe across processes and
    threads (the temporary names carry both ids)."""
    import numpy as np

    from sfl_core.labeller.fit import save_fit

    if fit.ground1 is None:
        raise ValueError("the fit has no ground mask to store beside it (ground1 is None)")
    out, ground_path = Path(fit_path), Path(ground_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tag = f"tmp-{os.getpid()}-{threading.get_ident()}"
    tmp = out.with_name(f"{out.stem}.{tag}.npz")
    tmp_ground = out.with_name(f"{out.stem}.{tag}.ground.npz")
    try:
        save_fit(tmp, fit)
        np.savez_compressed(tmp_ground, ground1=np.asarray(fit.ground1, dtype=bool))
        os.replace(tmp_ground, ground_path)
        os.replace(tmp.with_suffix(".json"), out.with_suffix(".json"))
        os.replace(tmp, out)
    finally:
        for p in (tmp, tmp.with_suffix(".json"), tmp_ground):
            if p.exists():
                p.unlink()
    return file_checksum(out)


def read_fit_files(fit_path: str | Path, ground_path: str | Path | None, *, n_rows: int | None = None,
                   sha256: str | None = None, what: str = "the fit"):
    """``(fit, ground1)``: a fit file and its ground mask (None when ``ground_path`` is None or
    missing).

    n_rows: the source scan's row count, which the fit must match (:class:`~app.errors.ConflictError`
    otherwise: the scan changed or the fit is of another pair). sha256: the checksum recorded for
    the fit file (:class:`~app.errors.FileChanged` when it differs or the file is missing).
    what: how errors name the fit, e.g. ``"the fit of pair 3"``.
    """
    import numpy as np

    from sfl_core.labeller.fit import load_fit

    fit_path = Path(fit_path)
    if sha256 is not None:
        if not fit_path.is_file():
            raise FileChanged(f"fit file {fit_path} of {what} is missing")
        if file_checksum(fit_path) != sha256:
            raise FileChanged(f"fit file {fit_path} of {what} changed since it was recorded (checksum differs)")
    fit = load_fit(fit_path)
    ground1 = None
    if ground_path is not None and Path(ground_path).is_file():
        with np.load(ground_path) as z:
            ground1 = z["ground1"]
    if n_rows is not None and (len(fit.flow) != n_rows or (ground1 is not None and len(ground1) != n_rows)):
        raise ConflictError(f"{what} has {len(fit.flow)} rows but its source scan {n_rows}; relabel the pair")
    return fit, ground1
