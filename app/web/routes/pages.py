"""The HTML pages (plain files in the package data folder ``app/web/static/``; everything they
show comes from ``/api``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse


def static_dir() -> Path:
    """The folder of the pages, scripts and styles, found through the installed ``app.web`` package
    (the source tree under an editable install, site-packages under a wheel)."""
    folder = resources.files("app.web") / "static"
    if not isinstance(folder, Path) or not folder.is_dir():
        raise RuntimeError(f"the web pages are not installed as a folder ({folder}); reinstall sfl "
                           "from a wheel or with `pip install -e .`")
    return folder


STATIC_DIR = static_dir()
"""The folder of the pages, scripts and styles (package data of ``app.web``)."""

router = APIRouter(include_in_schema=False)


def _page(name: str) -> FileResponse:
    return FileResponse(STATIC_DIR / name, media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/")
def index_page() -> FileResponse:
    """The list of projects."""
    return _page("index.html")


@router.get("/projects/{project}")
def project_page(project: str) -> FileResponse:
    """A project: counts, pairs table, batch jobs."""
    return _page("project.html")


@router.get("/projects/{project}/pairs/{pair_id}")
def review_page(project: str, pair_id: int) -> FileResponse:
    """The review view of one pair."""
    return _page("review.html")
