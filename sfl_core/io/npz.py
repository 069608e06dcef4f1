"""Reading every array of an ``.npz`` archive, with one clear error for a file that is not one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ScanFormatError


class _NpzArrays(dict):
    """Every array of an .npz file, read eagerly (so a corrupt member fails here, with the path)."""

    @property
    def files(self) -> list[str]:
        return list(self.keys())

    def __enter__(self) -> "_NpzArrays":
        return self

    def __exit__(self, *exc) -> None:
        return None


def read_npz(path: str | Path) -> "_NpzArrays":
    """Every array of the ``.npz`` file ``path``, read eagerly (a dict, usable in a ``with`` block);
    :class:`~sfl_core.errors.ScanFormatError` naming the file when it is not a readable archive."""
    import zipfile
    import zlib

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise ScanFormatError(path, "is a single .npy array, not an .npz archive")
            return _NpzArrays((k, z[k]) for k in z.files)
    except ScanFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as exc:
        raise ScanFormatError(path, f"is not a readable .npz file: {exc}") from None
