"""Settings of the web tool, read from keyword arguments or ``SFL_*`` environment variables.

``SFL_PROJECTS_DIR=/data/sfl SFL_PORT=9000 sfl serve`` and ``Settings(projects_dir=..., port=9000)``
are the same thing. Tuples (``SFL_PROJECT_PATHS``) are given as JSON lists.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def _default_workers() -> int:
    try:
        return max(1, min(4, len(os.sched_getaffinity(0))))
    except AttributeError:
        return max(1, min(4, os.cpu_count() or 1))


class Settings(BaseSettings):
    """Where the web tool finds projects, where it listens, and how it runs jobs."""

    model_config = SettingsConfigDict(env_prefix="SFL_", frozen=True, extra="ignore")

    projects_dir: Path = Path("projects")
    """Folder of the projects served by bare name (``/api/projects/NAME`` is ``projects_dir/NAME``)."""
    project_paths: tuple[Path, ...] = ()
    """Project folders served besides those under ``projects_dir`` (``sfl serve PATH...``); each is
    addressed by its folder name, which must be unique."""
    host: str = "127.0.0.1"
    """Interface the web server and the 3D viewer bind to (``0.0.0.0`` exposes them to the network)."""
    port: int = Field(8000, ge=0, le=65535)
    """Port of the web pages and the JSON API."""
    viser_port: int = Field(8080, ge=0, le=65535)
    """Port of the viser 3D viewer (0 = any free port; a busy port moves to the next free one, the
    API reports the port actually used)."""
    viewer: bool = True
    """Start the 3D viewer. Off, the API still answers; the routes that draw return 409."""
    label_engine: Literal["process", "inline"] = "process"
    """How "auto-label pending" runs pairs: a process pool, or inline in the server process."""
    label_workers: int = Field(default_factory=_default_workers, ge=1, le=256)
    """Processes of an "auto-label pending" run."""
    preview_points: int = Field(8192, ge=64, le=200_000)
    """Source rows of the augmented label preview (sampled from the scoring region, as exports do)."""
    max_cloud_points: int = Field(150_000, ge=1_000, le=2_000_000)
    """Most points drawn per cloud layer (larger scans are subsampled evenly for display only)."""
    flow_vectors: int = Field(1500, ge=0, le=50_000)
    """Most flow vectors drawn (moving rows first)."""
    live_rate_hz: float = Field(10.0, gt=0.5, le=60.0)
    """Most scene updates per second while an optimisation streams to the viewer."""
    token: str | None = Field(None, min_length=16, max_length=200, pattern=r"^[A-Za-z0-9._~-]+$")
    """The secret every request must carry (:mod:`app.web.access`); None: a fresh one is made at
    start, which only a loopback ``host`` allows (unless ``users_file`` gives reviewer accounts)."""
    users_file: Path | None = None
    """Reviewer accounts: a file of ``TOKEN NAME`` lines; a request with one of those tokens is that
    reviewer's, and their decisions and edits carry that name."""
