"""``/api/projects/{project}/pairs/{pair_id}/fits``: a pair's fits, and re-optimising it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

from app.errors import FitNotFound

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES
from .schemas import JobPublic, OptimiseCreate

router = APIRouter(prefix="/api/projects/{project}/pairs/{pair_id}/fits", tags=["fits"], responses=ERROR_RESPONSES)

PairId = Annotated[int, Path(ge=1, le=2**62)]
FitId = Annotated[int, Path(ge=1, le=2**62)]


@router.get("")
def read_fits(store: StoreDep, pair_id: PairId) -> dict:
    """Every fit of the pair, newest first: ``{"fits": [...]}``."""
    return {"fits": store.fits.select(pair_id)}


@router.get("/{fit_id}")
def read_fit(store: StoreDep, pair_id: PairId, fit_id: FitId,
             arrays: Annotated[bool, Query(description="Include boxes, P_M, ego_T and the loss history.")] = True) -> dict:
    """One fit row; with ``arrays``, ``summary`` holds its boxes ``(K,7)``, ``motion_prob``,
    ``kept``, ``box_points``, ``ego_T`` and ``loss_history`` read from the fit file."""
    fit = store.fits.get(fit_id)
    if fit["pair_id"] != pair_id:
        raise FitNotFound(fit_id, f"pair {pair_id}")
    fit["summary"] = None
    if arrays and fit["state"] == "ok" and fit["path"]:
        from sfl_core.labeller.fit import load_fit

        f = load_fit(store.project_file(fit["path"]))
        fit["summary"] = {
            "boxes": f.boxes.tolist(), "motion_prob": f.motion_prob.tolist(), "kept": f.kept.tolist(),
            "box_points": f.box_points.tolist(), "ego_T": f.ego_T.tolist(),
            "loss_history": [float(x) for x in f.loss_history], "timings": f.timings,
        }
    return fit


@router.post("", status_code=202, response_model=JobPublic)
def create_fit(state: StateDep, project: str, pair_id: PairId, body: OptimiseCreate | None = None) -> dict:
    """Re-optimise the pair in the background (a job; streamed live to the 3D view when it shows
    this pair). 409 while another labelling run on the project is alive."""
    body = body or OptimiseCreate()
    return state.jobs.start_optimise(project, pair_id, preset=body.preset, iterations=body.iterations, ego_mode=body.ego)
