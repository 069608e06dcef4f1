"""Label sets: the augmentation preview of a pair (``.../pairs/{pair_id}/label-sets/preview``),
saving the slider values as a label set of its current fit, and reading one back."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from app.errors import ConflictError

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES
from .schemas import LabelSetPublic, PreviewResult, Sliders

router = APIRouter(prefix="/api/projects/{project}", tags=["label sets"], responses=ERROR_RESPONSES)

PairId = Annotated[int, Path(ge=1, le=2**62)]


@router.post("/pairs/{pair_id}/label-sets/preview", response_model=PreviewResult)
def preview_label_set(store: StoreDep, state: StateDep, project: str, pair_id: PairId, body: Sliders) -> dict:
    """Move the view's sliders to these values and draw the augmented label (opens the pair in
    the 3D view first when another one is shown). Values outside the sliders' ranges get 422."""
    viewer = state.need_viewer()
    if not viewer.shows(project, pair_id):
        from app.web.viewer import load_pair_scene

        viewer.show_pair(load_pair_scene(store, pair_id))
    return viewer.preview(body.model_dump())


@router.post("/pairs/{pair_id}/label-sets", status_code=201, response_model=LabelSetPublic)
def create_label_set(store: StoreDep, pair_id: PairId, body: Sliders) -> dict:
    """Record these slider values as a label set of the pair's current fit (the same values give
    the same row back)."""
    from app.web.viewer import slider_config

    pair = store.pairs.get(pair_id)
    if pair["fit_id"] is None:
        raise ConflictError(f"pair {pair_id} has no fit yet (status {pair['status']}); label it first")
    config = slider_config(body.model_dump())
    return store.label_sets.ensure(fit_id=pair["fit_id"], augment="sliders", config=config.to_dict(), seed=body.seed,
                           variants=body.variants)


@router.get("/label-sets/{label_set_id}", response_model=LabelSetPublic)
def read_label_set(store: StoreDep, label_set_id: Annotated[int, Path(ge=1, le=2**62)]) -> dict:
    """One label set."""
    return store.label_sets.get(label_set_id)
