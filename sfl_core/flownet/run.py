"""A training run's folder: what :func:`sfl_core.flownet.train.train` writes, and reading it back.

    RUN/config.json     {"schema": "sfl.train-run", "schema_version": 1, "train": TrainConfig,
                         "model": FlowNetConfig, "n_parameters", "sources": [...], "validation": [...],
                         "software": {...}, "created_at"}
    RUN/metrics.jsonl   one JSON object per finished epoch: "epoch" (1-based), "train_loss",
                        "loss_parts", "samples", "skipped_steps", "seconds", "samples_per_s", "lr",
                        "val" (None, or {"all": pooled, "sets": {name: pooled}, "pairs": {name: flat
                        metrics}}, see sfl_core.flownet.validate), "best" (bool)
    RUN/metrics.csv     the same, one flat row per epoch (val_* from "all")
    RUN/last.pt         checkpoint after the last finished epoch (model, optimiser, epoch, best)
    RUN/best.pt         the checkpoint of the best epoch (lowest validation EPE3D; lowest
                        training loss without validation)
    RUN/plot.png        training loss and validation EPE3D per epoch
    RUN/run.json        {"schema": "sfl.train-run-summary", "schema_version": 1, "status"
                        ("running", "done"), "epochs_done", "epochs", "best_epoch", "best" (that
                        epoch's metrics.jsonl object), "last" (the last one), "n_parameters",
                        "updated_at"}: enough for a listing without reading the rest

Every file is written to a temporary name and renamed, so a run killed at any point leaves the
previous version of each file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from pathlib import Path

RUN_SCHEMA = "sfl.train-run"
SUMMARY_SCHEMA = "sfl.train-run-summary"
RUN_SCHEMA_VERSION = 1
CONFIG_FILE, METRICS_FILE, CSV_FILE, SUMMARY_FILE = "config.json", "metrics.jsonl", "metrics.csv", "run.json"
LAST, BEST, PLOT = "last.pt", "best.pt", "plot.png"
CSV_COLUMNS: tuple[str, ...] = (
    "epoch", "train_loss", "samples", "samples_per_s", "seconds", "lr", "val_epe3d", "val_acc3d_strict",
    "val_acc3d_relax", "val_outliers", "val_epe_dynamic", "val_epe_static", "val_mdyn",
)


def now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json(path: Path, obj) -> None:
    write_atomic(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


def is_run_folder(path: str | Path) -> bool:
    """True when ``path`` is a folder with a training run's ``config.json``."""
    p = Path(path) / CONFIG_FILE
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("schema") == RUN_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


def read_run_config(run: str | Path) -> dict:
    """The ``config.json`` of run folder ``run``; ``FileNotFoundError`` / ``ValueError`` naming it."""
    path = Path(run) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; {run} is not a training run folder (make one with `sfl train`)")
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable run config ({exc})") from None
    if not isinstance(cfg, dict) or cfg.get("schema") != RUN_SCHEMA:
        found = cfg.get("schema") if isinstance(cfg, dict) else None
        raise ValueError(f"{path}: not an sfl training run config (schema {found!r})")
    if cfg.get("schema_version") != RUN_SCHEMA_VERSION:
        raise ValueError(f"{path}: run config version {cfg.get('schema_version')!r} is not supported "
                         f"(this sfl reads version {RUN_SCHEMA_VERSION})")
    return cfg


def read_metrics(run: str | Path) -> list[dict]:
    """The epochs of ``metrics.jsonl`` (empty when the run has none yet)."""
    path = Path(run) / METRICS_FILE
    if not path.is_file():
        return []
    rows = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError:
                raise ValueError(f"{path}: line {k} is not JSON") from None
    return rows


def write_metrics(run: Path, rows: list[dict]) -> None:
    """Rewrite ``metrics.jsonl`` and ``metrics.csv`` with ``rows`` (one per epoch)."""
    write_atomic(run / METRICS_FILE, "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows).encode())
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        val = (r.get("val") or {}).get("all") or {}
        flat = dict(r, **{f"val_{k}": v for k, v in val.items() if not isinstance(v, dict)})
        w.writerow(["" if flat.get(c) is None else flat.get(c) for c in CSV_COLUMNS])
    write_atomic(run / CSV_FILE, buf.getvalue().encode())


def write_summary(run: Path, rows: list[dict], *, epochs: int, n_parameters: int, done: bool) -> None:
    """Write ``run.json`` (module docstring)."""
    marked = [r for r in rows if r.get("best")]
    best = marked[-1] if marked else None
    best_epoch = best["epoch"] if best else None
    write_json(run / SUMMARY_FILE, {
        "schema": SUMMARY_SCHEMA, "schema_version": RUN_SCHEMA_VERSION, "status": "done" if done else "running",
        "epochs_done": rows[-1]["epoch"] if rows else 0, "epochs": epochs, "best_epoch": best_epoch,
        "best": best, "last": rows[-1] if rows else None, "n_parameters": n_parameters, "updated_at": now(),
    })


def plot_run(run: Path, rows: list[dict]) -> Path:
    """Draw ``plot.png``: training loss (left axis) and validation EPE3D (right axis) per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    epochs = [r["epoch"] for r in rows]
    ax.plot(epochs, [r["train_loss"] for r in rows], "o-", color="tab:blue", label="training loss")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss", color="tab:blue")
    val = [(r["epoch"], ((r.get("val") or {}).get("all") or {}).get("epe3d")) for r in rows]
    val = [(e, v) for e, v in val if v is not None]
    if val:
        ax2 = ax.twinx()
        ax2.plot([e for e, _ in val], [v for _, v in val], "s-", color="tab:red", label="validation EPE3D")
        ax2.set_ylabel("validation EPE3D (m)", color="tab:red")
    ax.set_title(run.name)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(run / PLOT, buf.getvalue())
    return run / PLOT
