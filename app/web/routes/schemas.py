"""Request and response models of the JSON API (what /docs shows).

Read models mirror the store's rows (the table modules of :mod:`app.store` document every key);
extra keys the store adds later pass through unchanged.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sfl_core.augment.config import SLIDER_LIMITS


MAX_ROW_ID = 2**62
"""The largest row id the API takes (SQLite integers are 64-bit; larger ids are refused, 422)."""
RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID)]


EgoMode = Literal["estimate", "poses", "poses-init"]
EGO_DESCRIPTION = ("ego motion: estimate (from the scans alone), poses (the poses' ego motion, held fixed) or "
                   "poses-init (the poses' refined by the labeller); a pair without poses falls back to estimate")


class _Row(BaseModel):
    model_config = ConfigDict(extra="allow")


class PairPublic(_Row):
    """One pair in a listing."""

    id: int
    name: str
    status: str
    preset: str
    flow_kind: str
    has_gt: bool
    frame1: str
    frame2: str
    fit_id: int | None = None
    quality: float | None = Field(None, description="mean capped NN distance of the warped source to the target, m (lower is better)")
    outlier_share: float | None = None
    epe3d: float | None = Field(None, description="end-point error against ground truth, m (pairs with GT)")
    mdyn: float | None = Field(None, description="the Argoverse 2 challenge's mean dynamic normalised EPE "
                                                 "(pairs with GT classes and ego motion; lower is better)")
    error: str | None = None
    updated_at: str
    ego_mode: str | None = Field(None, description="where the current fit's ego motion came from: estimate, poses "
                                                   "or poses-init")
    ego_dt_m: float | None = Field(None, description="how far the current fit's ego translation is from the "
                                                     "poses', m (pairs with poses)")
    ego_drot_deg: float | None = Field(None, description="the angle between the current fit's ego rotation and "
                                                         "the poses', degrees (pairs with poses)")
    ego_flag: str | None = Field(None, description="set when that disagreement is large: the pair needs a "
                                                   "reviewer's look at its poses and fit")


class PairPage(BaseModel):
    """One page of pairs and how many match the filters."""

    items: list[PairPublic]
    total: int
    limit: int
    offset: int
    sort: str
    desc: bool


class NextPair(BaseModel):
    """The pair a reviewer should look at next (None when the queue is empty)."""

    pair: PairPublic | None


class JobPublic(_Row):
    """A job row plus what the page shows (see :meth:`app.web.jobs.WebJobs.describe`)."""

    id: int
    kind: str
    task: str
    state: str
    params: dict[str, Any]
    total: int
    done: int
    failed: int
    cancel_requested: bool
    message: str | None = None
    progress: float
    live: dict[str, Any] | None = None
    error: str | None = None
    started_at: str
    updated_at: str
    finished_at: str | None = None


class ReviewCreate(BaseModel):
    """An accept / reject decision on one pair."""

    model_config = ConfigDict(extra="forbid")
    decision: Literal["accept", "reject"]
    reviewer: str | None = Field(None, max_length=100, description="who decided (ignored for a logged-in reviewer, "
                                                                  "whose own name is recorded)")
    note: str = Field("", max_length=4000)
    fit_id: int | None = Field(None, ge=1, le=MAX_ROW_ID, description="the fit the reviewer judged; 409 when the pair's "
                                                       "current fit is another one (re-labelled since)")


class BulkReviewCreate(BaseModel):
    """One decision for several pairs at once (all or none)."""

    model_config = ConfigDict(extra="forbid")
    decision: Literal["accept", "reject"]
    reviewer: str | None = Field(None, max_length=100, description="who decided (ignored for a logged-in reviewer, "
                                                                  "whose own name is recorded)")
    note: str = Field("", max_length=4000)
    pair_ids: list[RowId] = Field(..., min_length=1, max_length=100_000)


class ReviewPublic(_Row):
    """A review row."""

    id: int
    pair_id: int
    fit_id: int | None = None
    decision: str
    reviewer: str
    note: str
    created_at: str


def _limit(key: str) -> float:
    return float(SLIDER_LIMITS[key])


class Sliders(BaseModel):
    """The augmentation controls of the review view, with the review tool's ranges."""

    model_config = ConfigDict(extra="forbid")
    threshold: float = Field(0.8, ge=0.0, le=_limit("threshold"), description="motion threshold J, 0-1")
    ego_rot_deg: float = Field(5.0, ge=0.0, le=_limit("ego_rot_deg"), description="ego rotation noise, degrees")
    ego_trans_m: float = Field(0.2, ge=0.0, le=_limit("ego_trans_m"), description="ego translation noise, metres")
    box_rot_deg: float = Field(5.0, ge=0.0, le=_limit("box_rot_deg"), description="box rotation noise, degrees")
    box_trans_m: float = Field(0.5, ge=0.0, le=_limit("box_trans_m"), description="box translation noise, metres")
    prob_noise: float = Field(0.1, ge=0.0, le=_limit("prob_noise"), description="noise on P_M")
    seed: int = Field(0, ge=0, le=2**32 - 1)
    variants: int = Field(60, ge=1, le=int(_limit("variants")), description="labels per pair")
    variant: int = Field(0, ge=0, le=int(_limit("variants")) - 1, description="which variant the preview shows")

    @model_validator(mode="after")
    def _variant_below_count(self) -> "Sliders":
        if self.variant >= self.variants:
            raise ValueError(f"variant {self.variant} is not below variants ({self.variants}); variants are numbered from 0")
        return self


class PreviewResult(BaseModel):
    """What one preview drew."""

    model_config = ConfigDict(extra="allow")
    n_points: int
    n_dynamic_rows: int
    n_dynamic_boxes: int
    threshold: float
    mean_flow_m: float
    seconds: float
    values: dict[str, Any]


class LabelSetPublic(_Row):
    """A label set row (augmentation config + seed + variant count, tied to a fit)."""

    id: int
    fit_id: int
    augment: str
    config: dict[str, Any]
    seed: int
    variants: int
    created_at: str


class LabelJobCreate(BaseModel):
    """Start auto-labelling: the pending pairs (default) or the given ones."""

    model_config = ConfigDict(extra="forbid")
    preset: str | None = Field(None, description="labeller preset for every pair (default: each pair's own)")
    pair_ids: list[RowId] | None = Field(None, min_length=1, max_length=100_000)
    redo: bool = Field(False, description="also relabel pairs that already have a fit")
    limit: int | None = Field(None, ge=1, le=10**9, description="label at most this many (lowest ids first)")
    ego: EgoMode = Field("poses-init", description=EGO_DESCRIPTION)


class OptimiseCreate(BaseModel):
    """Re-optimise one pair (streamed to the 3D view when it shows the pair)."""

    model_config = ConfigDict(extra="forbid")
    preset: str | None = None
    iterations: int | None = Field(None, ge=1, le=5000, description="override of the optimiser's iteration count")
    ego: EgoMode = Field("poses-init", description=EGO_DESCRIPTION)


class ExportCreate(BaseModel):
    """Export reviewed pairs into ``PROJECT/exports/NAME``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., min_length=1, max_length=100, description="folder name under the project's exports/")
    approved_only: bool = True
    variants: int = Field(1, ge=1, le=100)
    augment: str = "paper"
    points: Union[Annotated[int, Field(ge=0, le=1_000_000)], Literal["all"]] = Field(
        8192, description="source rows per sample, or 'all' for every row of the scoring region (0 means all too)")
    format: Literal["npz", "kitti-sf", "opensceneflow", "av2"] = "npz"
    seed: int = Field(0, ge=0, le=2**32 - 1)
    overwrite: bool = False


class FitEdit(BaseModel):
    """A reviewer's corrections of the pair's current fit (see :mod:`sfl_core.labeller.edit`)."""

    model_config = ConfigDict(extra="forbid")
    base_fit_id: int = Field(..., ge=1, le=MAX_ROW_ID, description="the revision edited; 409 when it is no longer current")
    author: str | None = Field(None, max_length=100, description="who edited (a logged-in reviewer's own name wins)")
    ops: list[dict[str, Any]] = Field(..., min_length=1, max_length=1000, description=(
        "operations in order: {op: set_motion, box, dx, dy, dyaw} (per frame, relative to the ego motion), "
        "{op: set_box, box, x, y, z, length, width, height, yaw} (any subset, source frame), "
        "{op: add_box, template: pedestrian|cyclist|car|truck, x, y, [z, yaw, length, width, height]}, "
        "{op: set_static, box}, {op: set_dynamic, box}, {op: delete, box}, {op: fit_motion, box} (re-fit its motion "
        "to the target with the box held), {op: refit_around, box, [radius]} (the movers pass again around the box, "
        "the reviewer's boxes held)"))


class OpenView(BaseModel):
    """Which 3D view a review page opens: the token it kept from an earlier load of the same pair
    (a reload keeps that view's display), or none for a new view."""

    model_config = ConfigDict(extra="forbid")
    view: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{8,64}$", description="token of the page's earlier view")


class PreviewRequest(Sliders):
    """Slider values to preview, and optionally the 3D view (of this pair) that draws them."""

    view: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{8,64}$",
                             description="token of a view of this pair; without one nothing is drawn")


class DraftOps(BaseModel):
    """Edit operations to apply to a view's fit on screen, one undo step each (the operations of
    ``POST .../pairs/{id}/edits``)."""

    model_config = ConfigDict(extra="forbid")
    ops: list[dict[str, Any]] = Field(..., min_length=1, max_length=100, description="operations in order")


class SelectBox(BaseModel):
    """Which box of the fit on screen the view's edit handles act on (null: none)."""

    model_config = ConfigDict(extra="forbid")
    box: int | None = Field(..., ge=0, le=100_000, description="index into the fit's boxes, or null")


class DraftSave(BaseModel):
    """Who saves a view's edits as a new revision."""

    model_config = ConfigDict(extra="forbid")
    author: str | None = Field(None, max_length=100, description="who edited (a logged-in reviewer's own name wins)")


class FocusBox(BaseModel):
    """Which box of the fit on screen the cameras look at."""

    model_config = ConfigDict(extra="forbid")
    box: int = Field(..., ge=0, le=100_000, description="index into the fit's boxes (the box list's `box`)")


class NetworkShow(BaseModel):
    """Which evaluation's network flow a view shows beside the labels."""

    model_config = ConfigDict(extra="forbid")
    evaluation: str | None = Field(..., min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                                   description="an evaluation of the pair's project (sfl evaluate --save); null hides it")


class DisplayUpdate(BaseModel):
    """Display settings of the 3D view (any subset)."""

    model_config = ConfigDict(extra="forbid")
    point_size: float | None = Field(None, ge=0.01, le=0.5, description="metres")
    colour_mode: Literal["layer", "EPE", "dynamic", "motion", "residual", "disagreement"] | None = None
    layers: dict[Literal["source", "target", "warped", "boxes", "flow", "preview", "network"], bool] | None = None
    static_boxes: bool | None = Field(None, description="also draw the boxes below the threshold J")
