"""Reviews: ``/api/projects/{project}/pairs/{pair_id}/reviews`` (one pair) and
``/api/projects/{project}/reviews`` (all, and one decision for many pairs)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

from .deps import StoreDep, UserDep, who
from .errors import ERROR_RESPONSES
from .schemas import BulkReviewCreate, ReviewCreate

router = APIRouter(prefix="/api/projects/{project}", tags=["reviews"], responses=ERROR_RESPONSES)

PairId = Annotated[int, Path(ge=1, le=2**62)]


@router.get("/pairs/{pair_id}/reviews")
def read_pair_reviews(store: StoreDep, pair_id: PairId) -> dict:
    """Every review of the pair, newest first (the latest one is the decision in force)."""
    store.pairs.get(pair_id)
    return {"reviews": store.reviews.select(pair_id)}


@router.post("/pairs/{pair_id}/reviews", status_code=201)
def create_review(store: StoreDep, user: UserDep, pair_id: PairId, body: ReviewCreate) -> dict:
    """Accept or reject the pair, saved at once: ``{"review", "pair", "next"}`` where ``next`` is
    the pair to review next (worst quality first) or None. 409 when accepting a pair without a fit,
    one being labelled, or one whose current fit is not the ``fit_id`` the reviewer judged."""
    review = store.reviews.add([pair_id], body.decision, reviewer=who(user, body.reviewer), note=body.note,
                               fit_id=body.fit_id)[0]
    return {"review": review, "pair": store.pairs.get(pair_id), "next": store.pairs.next_to_review(after=pair_id)}


@router.get("/reviews")
def read_reviews(store: StoreDep, limit: Annotated[int, Query(ge=1, le=10_000)] = 100) -> dict:
    """The latest reviews of the project, newest first."""
    return {"reviews": store.reviews.select(limit=limit)}


@router.post("/reviews", status_code=201)
def create_reviews(store: StoreDep, user: UserDep, body: BulkReviewCreate) -> dict:
    """One decision for several pairs at once (all or none): ``{"reviews": [...]}``."""
    return {"reviews": store.reviews.add(body.pair_ids, body.decision, reviewer=who(user, body.reviewer),
                                         note=body.note)}
