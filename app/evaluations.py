"""A project's training runs and the evaluations of their networks on its pairs.

Where they live (the web tool lists them, the review page's 3D view shows an evaluation's flow):

    PROJECT/runs/NAME/            a training run folder (``sfl train ... --out PROJECT/runs/NAME``,
                                  :mod:`sfl_core.flownet.run`: run.json, metrics.csv, plot.png, ...)
    PROJECT/evaluations/NAME/     one evaluation (:func:`evaluate_run_on_project`):
        report.json               {"schema": "sfl.evaluation", "schema_version": 1, "name", "run",
                                   "run_name", "checkpoint", "created_at", "seconds", "pairs": [per
                                   pair: "pair_id", "name", "flow_kind", "fit_id", "metrics" (against
                                   the pair's own flow, named by flow_kind; None without one),
                                   "labels" (against the pair's current fit: {"epe", "n"}, the
                                   network's disagreement with the labels; None without a fit),
                                   "seconds", "flow_file"], "summary" (ground-truth pairs pooled as
                                   ``sfl evaluate`` pools them; None without any), "label_summary"
                                   ({"pairs", "mean_epe"} over the pairs with a fit)}
        flows/PAIR.npz            ``flow (N,3) float32``: the network's flow of every source row

An evaluation is written to a hidden folder beside its final place and renamed at the end, so a
stopped one leaves nothing half-written. Importing this module imports neither numpy nor torch.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Callable

from app.errors import ConflictError, InvalidArgument
from app.errors import ResultNotFound as NotFound

RUNS_DIR = "runs"
EVALUATIONS_DIR = "evaluations"
REPORT = "report.json"
EVALUATION_SCHEMA = "sfl.evaluation"
EVALUATION_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def check_name(name: str, what: str = "evaluation") -> str:
    """``name`` when it is a plain folder name (letters, digits, ``._-``, up to 100), else InvalidArgument."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise InvalidArgument(f"{what} name {name!r} must be a folder name: letters, digits, '.', '_' or '-', "
                              "starting with a letter or digit, at most 100 characters")
    return name


def list_runs(root: str | Path) -> list[dict]:
    """The training runs under ``PROJECT/runs``, newest first: each run's ``run.json`` summary with
    ``name``, ``has_plot`` and ``best_val`` (the best epoch's pooled validation figures or None).
    A folder that is not a run (no readable run.json) is passed over."""
    folder = Path(root) / RUNS_DIR
    out = []
    if not folder.is_dir():
        return out
    for run in folder.iterdir():
        summary = _read_json(run / "run.json")
        if not run.is_dir() or summary is None or summary.get("schema") != "sfl.train-run-summary":
            continue
        best = summary.get("best") or {}
        val = best.get("val") or {}
        out.append({
            "name": run.name, "status": summary.get("status"), "epochs_done": summary.get("epochs_done"),
            "epochs": summary.get("epochs"), "best_epoch": summary.get("best_epoch"),
            "n_parameters": summary.get("n_parameters"), "updated_at": summary.get("updated_at"),
            "train_loss": (summary.get("last") or {}).get("train_loss"),
            "samples_per_s": (summary.get("last") or {}).get("samples_per_s"),
            "best_val": val.get("all"), "has_plot": (run / "plot.png").is_file(),
        })
    return sorted(out, key=lambda r: r["updated_at"] or "", reverse=True)


def run_file(root: str | Path, name: str, file: str) -> Path:
    """A file of run ``name`` (``plot.png``, ``metrics.csv``, ``run.json``); NotFound when absent."""
    check_name(name, "run")
    if file not in ("plot.png", "metrics.csv", "run.json"):
        raise NotFound(f"runs have no file {file!r}")
    path = Path(root) / RUNS_DIR / name / file
    if not path.is_file():
        raise NotFound(f"run {name!r} has no {file}")
    return path


def list_evaluations(root: str | Path) -> list[dict]:
    """The evaluations under ``PROJECT/evaluations``, newest first, without their per-pair rows:
    ``name, run_name, checkpoint, created_at, seconds, pairs (count), summary, label_summary``."""
    folder = Path(root) / EVALUATIONS_DIR
    out = []
    if not folder.is_dir():
        return out
    for ev in folder.iterdir():
        if ev.name.startswith("."):
            continue
        report = _read_json(ev / REPORT)
        if report is None or report.get("schema") != EVALUATION_SCHEMA:
            continue
        out.append({k: report.get(k) for k in ("name", "run_name", "checkpoint", "created_at", "seconds",
                                                "summary", "label_summary")} | {"pairs": len(report.get("pairs", []))})
    return sorted(out, key=lambda r: r["created_at"] or "", reverse=True)


def read_evaluation(root: str | Path, name: str) -> dict:
    """The whole report of evaluation ``name`` (NotFound when there is none)."""
    check_name(name)
    report = _read_json(Path(root) / EVALUATIONS_DIR / name / REPORT)
    if report is None or report.get("schema") != EVALUATION_SCHEMA:
        raise NotFound(f"no evaluation {name!r} in this project")
    return report


def evaluation_flow(root: str | Path, name: str, pair_id: int, *, n_rows: int | None = None):
    """``(N,3) float32``: the network flow evaluation ``name`` holds for pair ``pair_id``
    (:func:`evaluation_pair` without the report row)."""
    return evaluation_pair(root, name, pair_id, n_rows=n_rows)[0]


def evaluation_pair(root: str | Path, name: str, pair_id: int, *, n_rows: int | None = None):
    """``(flow (N,3) float32, row)``: the network flow evaluation ``name`` holds for pair
    ``pair_id`` and the report's row of that pair.

    NotFound when the evaluation did not cover the pair; ConflictError when ``n_rows`` (the pair's
    source rows now) differs from the flow's (the scan changed since)."""
    import numpy as np

    report = read_evaluation(root, name)
    row = next((p for p in report["pairs"] if p["pair_id"] == int(pair_id)), None)
    if row is None:
        raise NotFound(f"evaluation {name!r} did not cover pair {pair_id}")
    path = Path(root) / EVALUATIONS_DIR / name / row["flow_file"]
    with np.load(path, allow_pickle=False) as z:
        flow = np.asarray(z["flow"], dtype=np.float32)
    if n_rows is not None and flow.shape != (n_rows, 3):
        raise ConflictError(f"evaluation {name!r} holds {len(flow)} rows for pair {pair_id}, whose source has "
                            f"{n_rows} now; evaluate again")
    return flow, row


def evaluate_run_on_project(store, run: str | Path, *, name: str, ids: list[int] | None = None,
                            checkpoint: str = "best", seed: int = 0, threads: int = 1, overwrite: bool = False,
                            on_pair: Callable[[dict], None] | None = None) -> dict:
    """Run the network of training run ``run`` on the project's pairs (``ids``, default every pair
    with a fit or a flow) and save the evaluation ``name`` (module docstring); return its report.

    Each pair is scored against its own flow (ground truth, or ego-only / pseudo flow named as
    such) with :func:`app.labelling.fit_metrics`, and against its current fit (the network's
    disagreement with the labels, mean end-point distance on the same mask). ConflictError when
    the evaluation exists and ``overwrite`` is False; InvalidArgument when no pair is selected.
    """
    import numpy as np

    from app.labelling import fit_metrics
    from app.pair_io import read_fit_files, read_pair
    from app.store import PairFilter, software_version
    from app.training import predict_with_run
    from sfl_core.flownet.train import load_model, set_threads
    from sfl_core.flownet.validate import pool_metrics
    from sfl_core.metrics import evaluation_mask

    check_name(name)
    run = Path(run).resolve()
    root = store.root / EVALUATIONS_DIR
    final = root / name
    if final.exists() and not overwrite:
        raise ConflictError(f"evaluation {name!r} exists in {root}; pass --overwrite to replace it")
    rows = store.pairs.select(PairFilter(ids=tuple(ids) if ids else None))
    rows = [r for r in rows if r["fit_id"] is not None or r["flow_kind"] != "none"]
    if not rows:
        raise InvalidArgument("no pair to evaluate: the pairs chosen have neither a fit nor a flow")
    set_threads(threads)
    model, config = load_model(run, checkpoint)
    t_all = time.perf_counter()
    tmp = root / f".{name}.tmp-{uuid.uuid4().hex[:8]}"
    (tmp / "flows").mkdir(parents=True)
    try:
        out_rows, gt_metrics, label_epes = [], [], []
        for k, r in enumerate(rows):
            pair = read_pair(store.pairs.source(r["id"]))
            t0 = time.perf_counter()
            pred, _ = predict_with_run(model, config, pair, seed=seed + k, name=r["name"])
            seconds = time.perf_counter() - t0
            flow = np.asarray(pred.flow, dtype=np.float32)
            flow_file = f"flows/{int(r['id'])}.npz"
            np.savez_compressed(tmp / flow_file, flow=flow)
            metrics = fit_metrics(pair, _Flow(flow))
            if metrics is not None and pair.has_gt:
                gt_metrics.append(metrics)
            labels = None
            if r["fit_id"] is not None:
                fit_row = store.fits.get(r["fit_id"])
                ground_file = store.project_file(fit_row["ground_path"]) if fit_row["ground_path"] else None
                fit, ground1 = read_fit_files(store.project_file(fit_row["path"]), ground_file, n_rows=len(pair.pc1),
                                              what=f"the fit of pair {r['id']}")
                mask = evaluation_mask(pair.pc1, ground=ground1 if ground1 is not None else pair.ground1)
                mask &= np.isfinite(fit.flow).all(axis=1) & np.isfinite(flow).all(axis=1)
                d = np.linalg.norm(flow[mask] - fit.flow[mask], axis=1)
                labels = {"epe": float(d.mean()) if len(d) else None, "n": int(mask.sum())}
                if labels["epe"] is not None:
                    label_epes.append(labels["epe"])
            row = {"pair_id": int(r["id"]), "name": r["name"], "flow_kind": r["flow_kind"], "fit_id": r["fit_id"],
                   "metrics": None if metrics is None else {k: v for k, v in metrics.items() if not k.endswith("buckets")},
                   "labels": labels, "seconds": seconds, "flow_file": flow_file}
            out_rows.append(row)
            if on_pair is not None:
                on_pair(row)
        report = {
            "schema": EVALUATION_SCHEMA, "schema_version": EVALUATION_VERSION, "name": name, "run": str(run),
            "run_name": run.name, "checkpoint": checkpoint, "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "seconds": time.perf_counter() - t_all, "software": software_version(), "pairs": out_rows,
            "summary": pool_metrics(gt_metrics) if gt_metrics else None,
            "label_summary": {"pairs": len(label_epes),
                              "mean_epe": float(np.mean(label_epes)) if label_epes else None},
        }
        (tmp / REPORT).write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
        if final.exists():
            old = root / f".{name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return report


def project_evaluation_table(report: dict) -> str:
    """The report of :func:`evaluate_run_on_project` as text: a row per pair (the network against the
    pair's own flow, named by its kind, its mDyn, and against the labels) and the pooled rows."""
    kinds = {"gt": "EPE3D", "ego-only": "ego EPE", "pseudo": "pseudo EPE"}

    def num(v, digits: int = 4) -> str:
        return "-" if v is None else f"{v:.{digits}f}"

    rows = [(f"{p['pair_id']} {p['name']}", kinds.get(p["flow_kind"], "-") if p["metrics"] else "-",
             num((p["metrics"] or {}).get("epe3d")), num((p["metrics"] or {}).get("mdyn"), 3),
             num((p["labels"] or {}).get("epe")), num(p["seconds"], 2)) for p in report["pairs"]]
    head = ("pair", "against", "EPE", "mDyn", "vs labels", "s")
    widths = [max(len(str(r[k])) for r in [head, *rows]) for k in range(len(head))]
    lines = ["  ".join(str(c).ljust(w) if k < 2 else str(c).rjust(w) for k, (c, w) in enumerate(zip(r, widths)))
             for r in [head, *rows]]
    s, ls = report["summary"], report["label_summary"]
    if s is not None:
        lines.append(f"ground truth, {s['pairs']} pairs: EPE3D {num(s.get('epe3d'))} m, AccS {num(s.get('acc3d_strict'))}, "
                     f"AccR {num(s.get('acc3d_relax'))}, Outliers {num(s.get('outliers'))}, dynamic EPE "
                     f"{num(s.get('epe_dynamic'))} m, mDyn {num(s.get('mdyn'), 3)}")
    lines.append(f"against the labels, {ls['pairs']} pairs: mean distance {num(ls['mean_epe'])} m "
                 f"(run {report['run_name']}, {report['checkpoint']}, {report['seconds']:.1f} s)")
    return "\n".join(lines)


class _Flow:
    """What :func:`app.labelling.fit_metrics` reads of a fit: its flow."""

    def __init__(self, flow) -> None:
        self.flow = flow


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
