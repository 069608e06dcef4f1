"""Label sets: the augmentation preview of a pair (``.../pairs/{pair_id}/label-sets/preview``),
saving the slider values as a label set of its current fit, and reading one back."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from app.errors import ConflictError

from .deps import StateDep, StoreDep
from .errors import ERROR_RESPONSES
from .schemas import LabelSetPublic, PreviewRequest, PreviewResult, Sliders

router = APIRouter(prefix="/api/projects/{project}", tags=["label sets"], responses=ERROR_RESPONSES)

PairId = Annotated[int, Path(ge=1, le=2**62)]


@router.post("/pairs/{pair_id}/label-sets/preview", response_model=PreviewResult)
def preview_label_set(state: StateDep, project: str, pair_id: PairId, body: PreviewRequest) -> dict:
    """The augmented label of these slider values: its stats. With ``view`` (a view of this pair),
    that view's sliders move and it draws the label; without, nothing is drawn. Values outside the
    sliders' ranges get 422; a view of another pair 409."""
    values = body.model_dump(exclude={"view"})
    if body.view is None:
        from app.web.viewer import View

        view = View(state.need_viewer(), "preview", project, pair_id)  # a view no tab draws
        view.show(state.load_pair_scene(project, pair_id))
        return view.preview(values)
    view = state.need_viewer().view(body.view)
    if not view.shows(project, pair_id):
        raise ConflictError(f"view {body.view} shows pair {view.pair_id} of {view.project}, not pair {pair_id}")
    return view.preview(values)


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
