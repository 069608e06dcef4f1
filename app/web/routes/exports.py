"""``/api/projects/{project}/exports``: exports made so far, and exporting reviewed pairs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES
from .schemas import ExportCreate, JobPublic

router = APIRouter(prefix="/api/projects/{project}/exports", tags=["exports"], responses=ERROR_RESPONSES)


@router.get("")
def read_exports(store: StoreDep) -> dict:
    """Every export of the project, newest first."""
    return {"exports": store.exports.select()}


@router.get("/{export_id}")
def read_export(store: StoreDep, export_id: Annotated[int, Path(ge=1, le=2**62)]) -> dict:
    """One export: where, which format and options, how many pairs and samples, manifest checksum."""
    return store.exports.get(export_id)


@router.post("", status_code=202, response_model=JobPublic)
def create_export(state: StateDep, project: str, body: ExportCreate) -> dict:
    """Export the accepted pairs (or every labelled one with ``approved_only: false``) in the
    background into ``PROJECT/exports/NAME``. 409 when there is nothing to export or the folder
    exists (pass ``overwrite`` to replace an earlier export)."""
    from app.export import ExportOptions

    options = ExportOptions(approved_only=body.approved_only, variants=body.variants, augment=body.augment,
                            points=0 if body.points == "all" else body.points, format=body.format, seed=body.seed)
    return state.jobs.start_export(project, body.name, options, overwrite=body.overwrite)
