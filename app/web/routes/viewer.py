"""``/api/viewer``: where the 3D viewer listens, its open views (one per review page), and each
view's display settings and camera focus."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from .deps import StateDep, UserDep, who
from .errors import ERROR_RESPONSES
from .schemas import DisplayUpdate, DraftOps, DraftSave, FocusBox, NetworkShow, SelectBox

router = APIRouter(prefix="/api/viewer", tags=["viewer"], responses=ERROR_RESPONSES)


ViewToken = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{8,64}$", description="the view's token")]


@router.get("")
def read_viewer(state: StateDep) -> dict:
    """``{"running": bool, ...}``: port and URL, the open views (one per review page: its pair and
    connected tabs) and the number of connected tabs."""
    if state.viewer is None:
        return {"running": False}
    return {"running": True, **state.viewer.info()}


@router.get("/views/{view}")
def read_view(state: StateDep, view: ViewToken) -> dict:
    """One view: its pair, the scene nodes its tabs show, display, slider values, camera focus,
    the last preview's stats and the live stream's update rate."""
    return state.need_viewer().view(view).info()


@router.put("/views/{view}/display")
def update_display(state: StateDep, view: ViewToken, body: DisplayUpdate) -> dict:
    """Change one view's point size, source colouring (layer / EPE / dynamic / motion / residual / disagreement),
    layer visibility or whether static boxes are drawn; its tabs follow, other views do not."""
    return state.need_viewer().view(view).set_display(point_size=body.point_size, colour_mode=body.colour_mode,
                                                      layers=body.layers, static_boxes=body.static_boxes)


@router.put("/views/{view}/network")
def show_network(state: StateDep, view: ViewToken, body: NetworkShow) -> dict:
    """Show a trained network's flow for the view's pair beside the labels (the ``network`` layer
    and the ``disagreement`` colouring), from one of its project's evaluations; ``null`` hides it.
    Returns the view's display. 404 when the evaluation does not exist or did not cover the pair."""
    from app.evaluations import evaluation_pair

    v = state.need_viewer().view(view)
    if body.evaluation is None:
        return v.set_network(None)
    with state.open_store(v.project) as store:
        root = store.root
    n_rows = None if v.scene is None else len(v.scene.pc1)
    flow, row = evaluation_pair(root, body.evaluation, v.pair_id, n_rows=n_rows)
    return v.set_network(body.evaluation, flow, row)


@router.post("/views/{view}/focus")
def focus_box(state: StateDep, view: ViewToken, body: FocusBox) -> dict:
    """Point the cameras of one view's tabs at one box of its fit, from above and behind it:
    ``{"box", "look_at", "position", "tabs"}``; 422 without a fit or for a box it lacks."""
    return state.need_viewer().view(view).focus_box(body.box)


@router.get("/views/{view}/draft")
def read_draft(state: StateDep, view: ViewToken) -> dict:
    """The view's fit as it is being edited: ``{"version", "fit_id", "selected", "draft" (the
    unsaved operations, undo / redo; null when none), "quality", "outlier_share", "epe", "boxes"
    (the box list), "box" (the selected box's place, size, heading and motion)}``."""
    return state.need_viewer().view(view).draft_state()


@router.post("/views/{view}/draft/ops")
def apply_draft_ops(state: StateDep, view: ViewToken, body: DraftOps) -> dict:
    """Apply edit operations to the view's fit (unsaved: every tab of the view redraws the warped
    cloud, flow, boxes and quality): the draft state plus ``seconds``. 422 for a bad operation."""
    return state.need_viewer().view(view).edit(body.ops)


@router.post("/views/{view}/draft/undo")
def undo_draft(state: StateDep, view: ViewToken) -> dict:
    """Undo the last edit operation of the view (422 when there is none)."""
    return state.need_viewer().view(view).undo()


@router.post("/views/{view}/draft/redo")
def redo_draft(state: StateDep, view: ViewToken) -> dict:
    """Redo the last undone edit operation of the view (422 when there is none)."""
    return state.need_viewer().view(view).redo()


@router.delete("/views/{view}/draft")
def discard_draft(state: StateDep, view: ViewToken) -> dict:
    """Drop the view's unsaved edits: it shows the pair's stored fit again."""
    return state.need_viewer().view(view).discard()


@router.post("/views/{view}/draft/save", status_code=201)
def save_draft(state: StateDep, user: UserDep, view: ViewToken, body: DraftSave) -> dict:
    """Save the view's edits as a new revision of its pair (``POST .../pairs/{id}/edits`` with the
    draft's base fit and operations): ``{"fit", "pair"}``; every view of the pair then shows it.
    409 when the pair got another fit since the edits began; 422 without edits."""
    from app.editing import edit_pair

    v = state.need_viewer().view(view)
    with v.lock:
        draft = v.draft
        if draft is None or not draft.summary()["n_ops"]:
            raise ValueError("there are no unsaved edits to save")
        with state.open_store(v.project) as store:
            fit = edit_pair(store, v.pair_id, base_fit_id=draft.base_fit_id, ops=draft.ops,
                            author=who(user, body.author, "author"))
            pair = store.pairs.get(v.pair_id)
        v.draft = None
    state.refresh_views(v.project, v.pair_id)
    return {"fit": fit, "pair": pair}


@router.post("/views/{view}/select")
def select_box(state: StateDep, view: ViewToken, body: SelectBox) -> dict:
    """Select a box of the view's fit for editing (its handles and fields appear in every tab of
    the view); the draft state. 422 for a box the fit does not have."""
    return state.need_viewer().view(view).select(body.box)
