"""``/api/projects/{project}/jobs``: background runs (auto-label, re-optimise, export), their
progress, and cancelling them. State lives in the store, so a reloaded page finds them again."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES
from .schemas import JobPublic, LabelJobCreate

router = APIRouter(prefix="/api/projects/{project}/jobs", tags=["jobs"], responses=ERROR_RESPONSES)

JobId = Annotated[int, Path(ge=1, le=2**62)]


@router.get("")
def read_jobs(store: StoreDep, state: StateDep,
              job_state: Annotated[Literal["running", "done", "failed", "cancelled", "interrupted"] | None,
                                   Query(alias="state")] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 50) -> dict:
    """The latest jobs, newest first (``state=running`` for the ones in progress)."""
    jobs = [j for j in store.jobs.select(limit=limit) if job_state is None or j["state"] == job_state]
    return {"jobs": [state.jobs.describe(store, j) for j in jobs]}


@router.get("/{job_id}", response_model=JobPublic)
def read_job(store: StoreDep, state: StateDep, job_id: JobId) -> dict:
    """One job with its progress (0-1) and, while this server runs it, live figures."""
    return state.jobs.describe(store, store.jobs.get(job_id))


@router.post("/label", status_code=202, response_model=JobPublic)
def create_label_job(state: StateDep, project: str, body: LabelJobCreate | None = None) -> dict:
    """Auto-label the pending pairs (or ``pair_ids``) in the background. 409 while another
    labelling run on the project is alive."""
    body = body or LabelJobCreate()
    return state.jobs.start_label(project, preset=body.preset, pair_ids=body.pair_ids, redo=body.redo, limit=body.limit,
                                  ego_mode=body.ego)


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_job(store: StoreDep, state: StateDep, job_id: JobId) -> dict:
    """Ask a running job to stop (batch runs finish the pairs in flight first). 409 when the job
    is not running."""
    return state.jobs.cancel(store, job_id)
