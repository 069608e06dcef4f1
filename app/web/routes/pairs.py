"""``/api/projects/{project}/pairs``: listing (paging, sorting, filters), one pair, the review
queue, and opening a pair in the 3D view."""

from __future__ import annotations

import time
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from app.store import SORT_KEYS, PairFilter

from .deps import StateDep, StoreDep, UserDep, who
from .errors import ERROR_RESPONSES
from .schemas import FitEdit, NextPair, OpenView, PairPage

router = APIRouter(prefix="/api/projects/{project}/pairs", tags=["pairs"], responses=ERROR_RESPONSES)

EGO_KEYS = ("ego_mode", "ego_dt_m", "ego_drot_deg", "ego_flag")
"""The current fit's ego-motion columns each pair row carries (see :meth:`app.store.FitTable.get`)."""


def _with_ego(store, rows: list[dict]) -> list[dict]:
    """``rows`` (pairs) with their current fit's :data:`EGO_KEYS` (None without a fit)."""
    ego = store.fits.ego_of(r["fit_id"] for r in rows)
    for r in rows:
        r.update({k: ego.get(r["fit_id"], {}).get(k) for k in EGO_KEYS})
    return rows

PairId = Annotated[int, Path(ge=1, le=2**62, description="Pair id.")]
SortKey = Literal[tuple(SORT_KEYS)]  # type: ignore[valid-type]


@router.get("", response_model=PairPage)
def read_pairs(
    store: StoreDep,
    status: Annotated[list[str] | None, Query(description="Keep these statuses (repeatable).")] = None,
    sort: Annotated[SortKey, Query(description="Sort key.")] = "id",
    desc: bool = False,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    has_gt: Annotated[bool | None, Query(description="Only pairs with (true) or without (false) ground truth.")] = None,
    quality_min: float | None = None,
    quality_max: float | None = None,
    epe_min: float | None = None,
    epe_max: float | None = None,
    q: Annotated[str | None, Query(max_length=200, description="Substring of the pair name.")] = None,
) -> dict:
    """One page of pairs. Quality is a mean distance in metres (lower is better), so
    ``sort=quality&desc=true`` lists the worst first; rows without a value come last."""
    where = PairFilter(status=status or None, has_gt=has_gt, quality_min=quality_min, quality_max=quality_max,
                       epe_min=epe_min, epe_max=epe_max, name=q)
    rows, total = store.pairs.page(where, sort=sort, descending=desc, limit=limit, offset=offset)
    return {"items": _with_ego(store, rows), "total": total, "limit": limit, "offset": offset, "sort": sort, "desc": desc}


@router.get("/next", response_model=NextPair)
def read_next_pair(store: StoreDep, after: Annotated[int | None, Query(ge=1, le=2**62)] = None) -> dict:
    """The labelled, unreviewed pair with the worst quality score (pairs whose score could not be
    computed first), skipping ``after`` (the pair on screen)."""
    pair = store.pairs.next_to_review(after=after)
    return {"pair": None if pair is None else _with_ego(store, [pair])[0]}


@router.get("/{pair_id}")
def read_pair(store: StoreDep, pair_id: PairId) -> dict:
    """One pair with its two frames, current fit (with GT metrics when the pair has ground truth,
    and where its ego motion came from), latest review, and the current fit's ``ego_mode``,
    ``ego_dt_m``, ``ego_drot_deg`` and ``ego_flag`` (set when the pair needs a look at its poses)."""
    row = store.pairs.get(pair_id)
    fit = row["fit"] or {}
    row.update({k: fit.get(k) for k in EGO_KEYS})
    return row


@router.post("/{pair_id}/view")
def view_pair(state: StateDep, project: str, pair_id: PairId, body: OpenView | None = None) -> dict:
    """Open this pair in a 3D view of its own (a review page's: other pages keep theirs):
    ``{"view", "path", "nodes", "seconds", "preview", "info"}``. The page points viser's
    websocket at ``path``; sending back the ``view`` token of an earlier load of the same pair
    reopens that view with its display settings."""
    viewer = state.need_viewer()
    t0 = time.perf_counter()
    scene = state.load_pair_scene(project, pair_id)
    view = viewer.open_view(project, pair_id, scene=scene, token=None if body is None else body.view)
    return {"view": view.token, "path": view.path, "nodes": view.node_names(),
            "seconds": time.perf_counter() - t0, "preview": view.last_preview, "info": view.info()}


@router.get("/{pair_id}/boxes")
def read_pair_boxes(store: StoreDep, pair_id: PairId) -> dict:
    """The current fit's kept boxes, the worst first (:func:`sfl_core.quality.box_table`):
    ``{"fit_id", "dt_s", "has_gt", "boxes": [{"box", "centre", "size", "yaw", "p_m",
    "speed_m_per_frame", "speed_m_s", "yaw_rate_deg_per_frame", "n_points", "quality",
    "outlier_share", "epe"}]}``; speeds in m/s need the pair's timestamps. 409 without a fit."""
    from app.errors import ConflictError
    from app.web.viewer import load_pair_scene
    from sfl_core.quality import box_table

    scene = load_pair_scene(store, pair_id)
    if scene.fit is None:
        raise ConflictError(f"pair {pair_id} has no fit yet; label it first")
    boxes = box_table(scene.pc1, scene.fit, scene.pc2, ground=scene.ground1, gt_flow=scene.gt_flow, dt=scene.dt)
    return {"fit_id": scene.fit_id, "dt_s": scene.dt, "has_gt": scene.gt_flow is not None, "boxes": boxes}


@router.post("/{pair_id}/edits", status_code=201)
def create_edit(store: StoreDep, state: StateDep, user: UserDep, project: str, pair_id: PairId, body: FitEdit) -> dict:
    """Save a reviewer's corrections of the current fit as a new revision (origin ``edited``, the
    base as its parent, the operations as its edit log; flow, quality and metrics recomputed):
    ``{"fit", "pair"}``. 409 when ``base_fit_id`` is not the current fit any more; 422 for a bad
    operation (nothing saved)."""
    from app.editing import edit_pair

    fit = edit_pair(store, pair_id, base_fit_id=body.base_fit_id, ops=body.ops, author=who(user, body.author, "author"))
    state.refresh_views(project, pair_id)
    return {"fit": fit, "pair": store.pairs.get(pair_id)}
