"""The HTML pages (plain files from ``static/``; everything they show comes from ``/api``)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

STATIC_DIR = Path(__file__).resolve().parents[3] / "static"
"""The folder of the pages, scripts and styles."""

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
