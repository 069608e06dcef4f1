"""``/api/projects``: the projects this server serves and each one's summary."""

from __future__ import annotations

from fastapi import APIRouter

from app.store import Store

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES

router = APIRouter(prefix="/api/projects", tags=["projects"], responses=ERROR_RESPONSES)


@router.get("")
def read_projects(state: StateDep) -> dict:
    """Every project served: ``{"projects": [{"name", "path", "pairs", "counts"}]}``."""
    out = []
    for name in state.projects.names():
        with Store.open(state.projects.path(name)) as store:
            counts = store.pairs.status_counts()
            out.append({"name": name, "path": str(store.root.resolve()), "pairs": sum(counts.values()), "counts": counts})
    return {"projects": out}


@router.get("/{project}")
def read_project(store: StoreDep, state: StateDep) -> dict:
    """The project's summary (as ``sfl status --json``: counts by status, means, failures, next
    pair to review, running jobs) plus ``viewer`` (port and URL of the 3D view, or None)."""
    summary = store.summary()
    summary["jobs_running"] = [state.jobs.describe(store, j) for j in summary["jobs_running"]]
    viewer = state.viewer
    summary["viewer"] = None if viewer is None else {"port": viewer.port, "url": viewer.url}
    return summary
