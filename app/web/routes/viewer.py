"""``/api/viewer``: where the 3D view listens, what it shows, and its display settings."""

from __future__ import annotations

from fastapi import APIRouter

from .deps import StateDep
from .errors import ERROR_RESPONSES
from .schemas import DisplayUpdate, FocusBox

router = APIRouter(prefix="/api/viewer", tags=["viewer"], responses=ERROR_RESPONSES)


@router.get("")
def read_viewer(state: StateDep) -> dict:
    """``{"running": bool, ...}``: port and URL, the pair on screen, scene nodes, display,
    slider values, the last preview's stats and the live stream's update rate."""
    if state.viewer is None:
        return {"running": False}
    return {"running": True, **state.viewer.info()}


@router.put("/display")
def update_display(state: StateDep, body: DisplayUpdate) -> dict:
    """Change point size, source colouring (layer / EPE / dynamic / motion / residual), layer
    visibility or whether static boxes are drawn."""
    return state.need_viewer().set_display(point_size=body.point_size, colour_mode=body.colour_mode,
                                           layers=body.layers, static_boxes=body.static_boxes)


@router.post("/focus")
def focus_box(state: StateDep, body: FocusBox) -> dict:
    """Point the cameras of the open 3D views at one box of the fit on screen, from above and
    behind it: ``{"box", "look_at", "position", "views"}``; 422 without a fit or for a box it lacks."""
    return state.need_viewer().focus_box(body.box)
