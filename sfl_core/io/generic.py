"""Generic point-cloud files: ``.npy``, ``.npz``, ``.pcd``, ``.ply`` and text ``.xyz`` / ``.txt``.

None of these formats names a coordinate frame; :func:`sfl_core.io.scan.load_scan` takes the
frame from its caller. Column conventions:

- ``.npy``: a plain ``(N, C>=3)`` numeric array (x, y, z, then intensity when ``C >= 4``), or a
  structured ``(N,)`` array with fields ``x, y, z`` and optionally ``intensity`` and ``ring``.
- ``.npz``: the array under ``key``, or under the first of :data:`NPZ_POINT_KEYS` present, or the
  only ``(N, >=3)`` array; intensity from an ``intensity`` array of shape ``(N,)``.
- ``.pcd`` / ``.ply``: read with open3d's tensor API, which keeps extra attributes such as
  ``intensity`` and ``ring``; NaN rows are kept. The header is checked here first, because open3d
  returns an empty or partly filled cloud, without raising, for garbage or truncated files.
- ``.xyz`` / ``.txt``: one point per line, >=3 numeric columns separated by whitespace or commas,
  an optional 4th column of intensity, ``#`` comment lines.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ScanFormatError
from ..types import Scan
from .scan import check_scan_file, scan_from_arrays

#: Keys tried, in order, when an ``.npz`` is read without ``key``.
NPZ_POINT_KEYS: tuple[str, ...] = ("points", "xyz", "pc", "pointcloud", "lidar", "pc1")

# A plain array with more columns than this, and fewer rows than columns, is almost surely (C, N).
_MAX_COLUMNS = 16


# Arrays (.npy / .npz) ---------------------------------------------------------------------------

def _columns_from_array(
    path: Path, arr: np.ndarray, what: str
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, list[str]]:
    """Split a decoded array into ``(xyz (N,3), intensity (N,) | None, ring (N,) | None, notes)``.

    ``what`` names the array in messages (e.g. ``"array"`` or ``"array 'pc1'"``).
    """
    if arr.dtype.names is not None:
        return _columns_from_structured(path, arr, what)
    if arr.dtype.kind not in "fiu":
        raise ScanFormatError(
            path, f"{what} has dtype {arr.dtype}, expected real numbers (float or integer)"
        )
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ScanFormatError(
            path, f"{what} has shape {arr.shape}, expected (N, >=3) rows of x, y, z[, intensity]"
        )
    n, c = arr.shape
    if c > _MAX_COLUMNS and n < c:
        raise ScanFormatError(
            path, f"{what} has shape {arr.shape}, which looks like (columns, points); "
            "save it transposed as (N, >=3)"
        )
    notes = []
    if c > 4:
        notes.append(f"{what} has {c} columns; columns 5-{c} were ignored")
    intensity = arr[:, 3] if c >= 4 else None
    return arr[:, :3], intensity, None, notes


def _columns_from_structured(
    path: Path, arr: np.ndarray, what: str
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, list[str]]:
    names = arr.dtype.names or ()
    if arr.ndim != 1:
        raise ScanFormatError(path, f"{what} is a structured array of shape {arr.shape}, expected (N,)")
    missing = [f for f in ("x", "y", "z") if f not in names]
    if missing:
        raise ScanFormatError(
            path, f"{what} is a structured array without field(s) {', '.join(missing)}; "
            f"it has {', '.join(names)}"
        )

    def is_number(field: str) -> bool:
        dt = arr.dtype.fields[field][0]
        return dt.shape == () and dt.kind in "fiu"

    for f in ("x", "y", "z"):
        if not is_number(f):
            raise ScanFormatError(
                path, f"{what} field {f!r} has dtype {arr.dtype.fields[f][0]}, expected numbers"
            )
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
    intensity = arr["intensity"] if "intensity" in names and is_number("intensity") else None
    ring = arr["ring"] if "ring" in names and is_number("ring") else None
    return xyz, intensity, ring, []


def read_npy(path: str | os.PathLike) -> Scan:
    """Read a ``.npy`` array into a Scan (points (N,3) float32; column 3 or field ``intensity`` -> intensity).

    Accepts ``(N, >=3)`` float or integer arrays and structured ``(N,)`` arrays with fields x, y, z.
    Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` for other shapes, for
    strings, objects (pickles are never loaded) or booleans, and for files numpy cannot read.
    """
    p = check_scan_file(path)
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ScanFormatError(p, f"could not be read as a .npy array ({e})") from None
    if not isinstance(arr, np.ndarray):
        arr.close()
        raise ScanFormatError(p, "is an .npz archive, not a single .npy array; read it with format='npz'")
    xyz, intensity, ring, notes = _columns_from_array(p, arr, "array")
    return scan_from_arrays(p, xyz, intensity=intensity, ring=ring, notes=notes)


def _npz_shape(npz: np.lib.npyio.NpzFile, key: str) -> tuple[int, ...] | None:
    """Shape of ``npz[key]`` read from its header without loading the data (None if unreadable)."""
    members = set(npz.zip.namelist())
    member = f"{key}.npy" if f"{key}.npy" in members else key
    try:
        with npz.zip.open(member) as fp:
            version = np.lib.format.read_magic(fp)
            if version == (1, 0):
                shape, _, _ = np.lib.format.read_array_header_1_0(fp)
            else:
                shape, _, _ = np.lib.format.read_array_header_2_0(fp)
    except (ValueError, OSError, KeyError, EOFError):
        return None
    return tuple(shape)


def _pick_npz_key(p: Path, npz: np.lib.npyio.NpzFile) -> str:
    keys = list(npz.files)
    for k in NPZ_POINT_KEYS:
        if k in keys:
            return k
    shaped = [k for k in keys if (s := _npz_shape(npz, k)) is not None and len(s) == 2 and s[1] >= 3]
    if len(shaped) == 1:
        return shaped[0]
    why = "several (N, >=3) arrays" if shaped else "no (N, >=3) array"
    raise ScanFormatError(
        p, f"has {why} and none of the keys {', '.join(NPZ_POINT_KEYS)}; pass key= one of "
        f"{', '.join(keys) or '(the archive is empty)'}"
    )


def read_npz(path: str | os.PathLike, *, key: str | None = None) -> Scan:
    """Read one array of an ``.npz`` archive into a Scan (points (N,3) float32).

    key: the array to read. Without it, the first of :data:`NPZ_POINT_KEYS` present is used, else
        the only array of shape (N, >=3).
    Intensity comes from ``intensity<d>`` when ``key`` ends in digits ``<d>`` (``pc1`` ->
    ``intensity1``), else from ``intensity``, else from column 3 of the array. A note records
    which key was read. Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` for
    an unreadable archive, a missing or ambiguous key (listing the keys) or a bad array.
    """
    p = check_scan_file(path)
    try:
        npz = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ScanFormatError(p, f"could not be read as an .npz archive ({e})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ScanFormatError(p, "is a single .npy array, not an .npz archive; read it with format='npy'")
    with npz:
        keys = list(npz.files)
        if key is None:
            key = _pick_npz_key(p, npz)
        elif key not in keys:
            raise ScanFormatError(
                p, f"has no array {key!r}; available keys are {', '.join(keys) or '(none)'}"
            )
        what = f"array {key!r}"
        try:
            arr = npz[key]
            digits = re.search(r"\d+$", key)
            intensity_keys = ([f"intensity{digits.group()}"] if digits else []) + ["intensity"]
            intensity_key = next((k for k in intensity_keys if k in keys and k != key), None)
            extra = npz[intensity_key] if intensity_key else None
        except (ValueError, OSError, EOFError) as e:
            raise ScanFormatError(p, f"{what} could not be read ({e})") from None

    xyz, intensity, ring, notes = _columns_from_array(p, arr, what)
    notes.insert(0, f"points read from npz key {key!r}")
    if extra is not None:
        if extra.shape != (xyz.shape[0],) or extra.dtype.kind not in "fiu":
            raise ScanFormatError(
                p, f"array {intensity_key!r} has shape {extra.shape} and dtype {extra.dtype}, "
                f"expected ({xyz.shape[0]},) numbers to match {what}"
            )
        intensity = extra
        notes.append(f"intensity read from npz key {intensity_key!r}")
    return scan_from_arrays(p, xyz, intensity=intensity, ring=ring, notes=notes)


# PCD / PLY (open3d) ------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Header:
    """What the PCD / PLY header of a file declares.

    n_points: declared number of points (vertices).
    ascii: True when the body is text.
    body: byte offset where the body starts.
    body_bytes: bytes the declared points need in a binary body, or None when unknown
        (compressed data, list properties, or other elements before the vertices).
    """

    n_points: int
    ascii: bool
    body: int
    body_bytes: int | None


_HEADER_LIMIT = 1 << 16
_PLY_TYPE_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}


def _header_lines(p: Path, kind: str, end: str) -> tuple[list[str], int]:
    """Header lines of ``p`` up to and including the one starting with ``end``, and the body offset."""
    with open(p, "rb") as f:
        head = f.read(_HEADER_LIMIT)
    lines, pos = [], 0
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            break
        line = head[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        lines.append(line)
        if line.split(" ", 1)[0].lower() == end.lower():
            return lines, pos
    raise ScanFormatError(p, f"could not be parsed as {kind}: no {end!r} line ends the header")


def _pcd_header(p: Path) -> _Header:
    lines, body = _header_lines(p, "PCD", "DATA")
    fields: dict[str, list[str]] = {}
    for line in lines:
        if line and not line.startswith("#"):
            word, *rest = line.split()
            fields[word.upper()] = rest
    try:
        if "POINTS" in fields:
            n = int(fields["POINTS"][0])
        else:
            n = int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        data = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise ScanFormatError(p, "could not be parsed as PCD: the header lacks POINTS (or WIDTH/HEIGHT) or DATA") from None
    body_bytes = None
    if data == "binary":
        try:
            sizes = [int(s) for s in fields["SIZE"]]
            counts = [int(c) for c in fields.get("COUNT", ["1"] * len(sizes))]
            body_bytes = n * sum(s * c for s, c in zip(sizes, counts))
        except (KeyError, ValueError):
            raise ScanFormatError(p, "could not be parsed as PCD: bad SIZE or COUNT line") from None
    return _Header(n_points=n, ascii=data == "ascii", body=body, body_bytes=body_bytes)


def _ply_header(p: Path) -> _Header:
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic.rstrip(b"\r\n") != b"ply":
        raise ScanFormatError(p, "could not be parsed as PLY: it does not start with 'ply'")
    lines, body = _header_lines(p, "PLY", "end_header")
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format ") and len(ln.split()) > 1), None)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ScanFormatError(p, f"could not be parsed as PLY: unknown format {fmt!r}")
    elements: list[tuple[str, int, int | None]] = []  # (name, count, row bytes or None)
    for line in lines:
        words = line.split()
        if words[:1] == ["element"] and len(words) == 3:
            try:
                elements.append((words[1], int(words[2]), 0))
            except ValueError:
                raise ScanFormatError(p, f"could not be parsed as PLY: bad line {line!r}") from None
        elif words[:1] == ["property"] and elements:
            name, count, row = elements[-1]
            size = _PLY_TYPE_SIZES.get(words[1]) if len(words) == 3 else None
            elements[-1] = (name, count, None if row is None or size is None else row + size)
    vertex = [i for i, e in enumerate(elements) if e[0] == "vertex"]
    if not vertex:
        raise ScanFormatError(p, "could not be parsed as PLY point cloud: the header has no 'vertex' element")
    _, n, row = elements[vertex[0]]
    body_bytes = n * row if vertex[0] == 0 and row is not None and fmt != "ascii" else None
    return _Header(n_points=n, ascii=fmt == "ascii", body=body, body_bytes=body_bytes)


# Characters that may appear in an ASCII PCD/PLY body: numbers, nan, inf, whitespace.
_ASCII_BODY_JUNK = re.compile(rb"[^0-9eE.+\-naifNAIF \t\r\n]")


def _check_body(p: Path, kind: str, header: _Header) -> None:
    """Raise if the body is shorter than the header declares or, for text bodies, holds non-numbers."""
    size = p.stat().st_size
    if header.body_bytes is not None and size - header.body < header.body_bytes:
        raise ScanFormatError(
            p, f"is truncated: its {kind} header declares {header.n_points} points "
            f"({header.body_bytes} bytes) but only {size - header.body} bytes follow"
        )
    if header.ascii:
        body = p.read_bytes()[header.body:]
        lines = body.count(b"\n") + (0 if body.endswith(b"\n") or not body else 1)
        if lines < header.n_points:
            raise ScanFormatError(
                p, f"is truncated: its {kind} header declares {header.n_points} points "
                f"but only {lines} lines of data follow"
            )
        junk = _ASCII_BODY_JUNK.search(body)
        if junk:
            line_no = p.read_bytes()[: header.body].count(b"\n") + body.count(b"\n", 0, junk.start()) + 1
            raise ScanFormatError(p, f"could not be parsed as {kind}: line {line_no} holds non-numeric text")


def _read_open3d(path: str | os.PathLike, kind: str) -> Scan:
    p = check_scan_file(path)
    header = _pcd_header(p) if kind == "PCD" else _ply_header(p)
    if header.n_points == 0:
        raise ScanFormatError(p, "contains no points")
    _check_body(p, kind, header)

    import open3d as o3d

    # open3d reports its own failures as warnings and returns an empty cloud; we raise instead.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(
            str(p), format=kind.lower(), remove_nan_points=False, remove_infinite_points=False
        )
    attrs = {name: cloud.point[name].numpy() for name in cloud.point}
    positions = attrs.get("positions")
    if positions is None or positions.shape[0] == 0:
        raise ScanFormatError(p, f"could not be parsed as {kind} (open3d read no points)")
    n = positions.shape[0]
    if n != header.n_points:
        raise ScanFormatError(
            p, f"could not be parsed as {kind}: the header declares {header.n_points} points "
            f"but open3d read {n}"
        )
    intensity, ring = attrs.get("intensity"), attrs.get("ring")
    if intensity is not None:
        intensity = intensity.reshape(n, -1)[:, 0] if intensity.shape[0] == n else None
    if ring is not None:
        ring = ring.reshape(n, -1)[:, 0] if ring.shape[0] == n and ring.dtype.kind in "iu" else None
    return scan_from_arrays(p, positions, intensity=intensity, ring=ring)


def read_pcd(path: str | os.PathLike) -> Scan:
    """Read a PCL ``.pcd`` file (ascii, binary or binary_compressed) into a Scan via open3d.

    Returns points (N,3) float32 in file order with NaN rows kept and masked, intensity (N,)
    float32 when the file has an ``intensity`` field and ring (N,) int32 for an integer ``ring``
    field. Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` when the header
    cannot be parsed, declares no points, or the body is truncated or not numeric.
    """
    return _read_open3d(path, "PCD")


def read_ply(path: str | os.PathLike) -> Scan:
    """Read the vertices of a ``.ply`` file into a Scan via open3d (same outputs and errors as :func:`read_pcd`)."""
    return _read_open3d(path, "PLY")


# Text (.xyz / .txt) --------------------------------------------------------------------------------

def _first_data_line(text: str) -> str | None:
    for line in io.StringIO(text):
        s = line.strip()
        if s and not s.startswith("#"):
            return s
    return None


def _find_bad_line(text: str, delimiter: str | None) -> tuple[int, str, str] | None:
    """First line (1-based number, text, reason) that is not a row of numbers like the first row."""
    n_cols = None
    for number, line in enumerate(io.StringIO(text), start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        tokens = s.split(delimiter)
        try:
            [float(t) for t in tokens]
        except ValueError:
            return number, s, "is not numeric"
        if n_cols is None:
            n_cols = len(tokens)
        elif len(tokens) != n_cols:
            return number, s, f"has {len(tokens)} columns where the first row has {n_cols}"
    return None


def read_xyz(path: str | os.PathLike) -> Scan:
    """Read a text point file (``.xyz`` / ``.txt``) into a Scan (points (N,3) float32).

    One point per line: >=3 numbers separated by whitespace or commas, x y z then an optional
    intensity; extra columns are ignored with a note; lines starting with ``#`` are comments.
    Raises ``FileNotFoundError`` when missing and :class:`ScanFormatError` naming the first bad
    line for non-numeric or ragged content, and for binary, empty or too-narrow files.
    """
    p = check_scan_file(path)
    raw = p.read_bytes()
    if b"\x00" in raw[:4096]:
        raise ScanFormatError(p, "is a binary file, not whitespace- or comma-separated text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScanFormatError(p, f"is not UTF-8 text (byte {e.start} cannot be decoded)") from None
    first = _first_data_line(text)
    if first is None:
        raise ScanFormatError(p, "contains no points")
    delimiter = "," if "," in first else None
    try:
        arr = np.loadtxt(io.StringIO(text), comments="#", delimiter=delimiter, ndmin=2, dtype=np.float64)
    except ValueError as e:
        bad = _find_bad_line(text, delimiter)
        if bad is None:
            raise ScanFormatError(p, f"could not be read as columns of numbers ({e})") from None
        number, line, reason = bad
        shown = line if len(line) <= 60 else line[:57] + "..."
        raise ScanFormatError(p, f"line {number} {reason}: {shown!r}") from None
    if arr.shape[1] < 3:
        raise ScanFormatError(p, f"has {arr.shape[1]} column(s) per line, expected at least 3 (x y z)")
    xyz, intensity, _, notes = _columns_from_array(p, arr, "the file")
    return scan_from_arrays(p, xyz, intensity=intensity, notes=notes)
