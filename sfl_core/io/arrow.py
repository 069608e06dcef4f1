"""Shared checks of Arrow point tables (Argoverse 2 feather sweeps, parquet clouds)."""

from __future__ import annotations

import os

from ..errors import ScanFormatError

XYZ_COLUMNS = ("x", "y", "z")


def is_numeric(schema, name: str) -> bool:
    """True when column ``name`` of the Arrow ``schema`` holds integers or floats."""
    import pyarrow as pa

    t = schema.field(name).type
    return pa.types.is_floating(t) or pa.types.is_integer(t)


def check_xyz_columns(path: str | os.PathLike, schema) -> None:
    """Raise :class:`ScanFormatError` naming ``path`` unless ``schema`` has numeric x, y, z columns."""
    names = schema.names
    missing = [c for c in XYZ_COLUMNS if c not in names]
    if missing:
        raise ScanFormatError(
            path, f"is missing column(s) {', '.join(missing)}; it has {', '.join(names) or 'no columns'}"
        )
    for c in XYZ_COLUMNS:
        if not is_numeric(schema, c):
            raise ScanFormatError(path, f"column {c} has type {schema.field(c).type}, expected numbers")
