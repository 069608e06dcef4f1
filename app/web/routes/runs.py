"""``/api/projects/{project}/runs`` and ``/evaluations``: the project's training runs (``sfl
train --out PROJECT/runs/NAME``) and the evaluations of their networks on its pairs (``sfl
evaluate RUN --project PROJECT --save NAME``), see :mod:`app.evaluations`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path
from fastapi.responses import FileResponse

from .deps import StoreDep
from .errors import ERROR_RESPONSES

router = APIRouter(prefix="/api/projects/{project}", tags=["training"], responses=ERROR_RESPONSES)

Name = Annotated[str, Path(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$", description="a run or evaluation name")]


@router.get("/runs")
def read_runs(store: StoreDep) -> dict:
    """The project's training runs, newest first: status, epochs, best epoch and its pooled
    validation figures (``best_val``), last training loss and samples/s, whether it has a plot."""
    from app.evaluations import list_runs

    return {"runs": list_runs(store.root)}


@router.get("/runs/{name}/plot.png", response_class=FileResponse)
def read_run_plot(store: StoreDep, name: Name) -> FileResponse:
    """The run's plot: training loss and validation EPE3D per epoch (PNG)."""
    from app.evaluations import run_file

    return FileResponse(run_file(store.root, name, "plot.png"), media_type="image/png")


@router.get("/runs/{name}/metrics.csv", response_class=FileResponse)
def read_run_metrics(store: StoreDep, name: Name) -> FileResponse:
    """The run's figures, one row per epoch (CSV)."""
    from app.evaluations import run_file

    return FileResponse(run_file(store.root, name, "metrics.csv"), media_type="text/csv")


@router.get("/evaluations")
def read_evaluations(store: StoreDep) -> dict:
    """The evaluations of trained networks on the project's pairs, newest first, with their pooled
    figures against ground truth (``summary``) and against the labels (``label_summary``)."""
    from app.evaluations import list_evaluations

    return {"evaluations": list_evaluations(store.root)}


@router.get("/evaluations/{name}")
def read_evaluation(store: StoreDep, name: Name) -> dict:
    """One evaluation with a row per pair: its metrics against the pair's flow and its
    disagreement with the pair's labels (open the pair with ``?evaluation=NAME`` to see it in 3D)."""
    from app.evaluations import read_evaluation as read

    report = read(store.root, name)
    return {k: v for k, v in report.items() if k != "software"}
