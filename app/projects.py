"""Project names and paths: where a project lives, and keeping every project file inside it.

A project is a folder; its name is the folder's name. On the command line a project is given as a
bare name (``demo`` -> ``projects/demo``) or as any path (``./runs/drive7``, ``/data/sfl/drive7``).
Through the web tool it is always a bare name under the configured projects folder, so a request
can never reach outside it (:func:`project_dir_for_name`).

Files the store writes or reads back (fit files, ground masks) are recorded relative to the
project root and resolved with :func:`inside_project`, which refuses anything that would land
outside the project once ``..`` and symbolic links are resolved.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from app.errors import InvalidProjectPath

DEFAULT_PROJECTS_DIR = Path("projects")
"""Where bare project names live, relative to the working directory."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")


def check_project_name(name: str) -> str:
    """Return ``name`` if it is a valid project name, else raise :class:`InvalidProjectPath`.

    Valid: 1-100 characters, letters, digits, ``.``, ``_``, ``-``, starting with a letter or digit
    (so never ``.``, ``..``, a hidden folder, or anything with a path separator).
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name):  # fullmatch: "$" would let a final newline in
        raise InvalidProjectPath(
            f"invalid project name {name!r}: use 1-100 letters, digits, '.', '_' or '-', starting with a letter or digit"
        )
    return name


def project_dir_for_name(projects_dir: str | Path, name: str) -> Path:
    """The folder of project ``name`` directly under ``projects_dir`` (for names from the web or API).

    Raises :class:`InvalidProjectPath` for a name that is not a plain folder name.
    """
    root = Path(projects_dir)
    path = root / check_project_name(name)
    if path.resolve().parent != root.resolve():
        raise InvalidProjectPath(f"project {name!r} would resolve outside {root}")
    return path


def resolve_project_arg(spec: str | Path, *, projects_dir: str | Path = DEFAULT_PROJECTS_DIR) -> Path:
    """The project folder a command-line argument names.

    spec: a bare name (no path separator) -> ``projects_dir / name``; anything else is a path, used
    as given. The folder's own name must be a valid project name either way.
    """
    text = os.fspath(spec)
    if not text.strip():
        raise InvalidProjectPath("the project path is empty")
    if os.sep not in text and (os.altsep is None or os.altsep not in text) and text not in (".", ".."):
        return project_dir_for_name(projects_dir, text)
    path = Path(text)
    name = path.resolve().name
    check_project_name(name)
    return path


def inside_project(root: str | Path, relative: str | Path) -> Path:
    """``root / relative`` after checking it stays inside ``root`` (``..`` and symlinks resolved).

    relative: a path recorded in the store, relative to the project root; absolute paths are refused.
    """
    rel = Path(relative)
    if rel.is_absolute():
        raise InvalidProjectPath(f"{relative} is an absolute path; project files are recorded relative to the project")
    base = Path(root).resolve()
    target = (base / rel).resolve()
    if target != base and base not in target.parents:
        raise InvalidProjectPath(f"{relative} points outside the project {base}")
    return base / rel
