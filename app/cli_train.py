"""The ``sfl train``, ``sfl predict`` and ``sfl evaluate`` commands (thin clients of :mod:`app.training`).

:func:`register` adds them to the main ``sfl`` app (``app/cli.py`` calls it). Importing this
module imports typer only; each command imports what it needs when it runs.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import typer

PAIRS_HELP = ("Pairs with ground truth: a pair file or folder, a folder of pair .npz files, or "
              "synthetic:PRESET:SEEDS (e.g. synthetic:benchmark:100-103). Repeatable.")


@contextmanager
def train_progress(*, enabled: bool = True) -> Iterator[Callable[[dict], None]]:
    """A rich progress bar over every optimiser step of the run (epoch, loss, samples/s, ETA), fed
    by the ``on_progress`` events of :func:`sfl_core.flownet.train.train`; one line per epoch."""
    if not enabled:
        yield lambda event: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]train"), TextColumn("epoch {task.fields[epoch]}"), BarColumn(),
                   MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} samples/s"),
                   TextColumn("ETA"), TimeRemainingColumn(), transient=False)
    state: dict = {}

    def update(event: dict) -> None:
        if event["kind"] == "step":
            total = event["epochs"] * event["steps"]
            done = (event["epoch"] - 1) * event["steps"] + event["step"]
            if "task" not in state:
                bar.start()
                state["task"] = bar.add_task("train", total=total, completed=done - 1, epoch="", loss="-", rate="-")
            bar.update(state["task"], total=total, completed=done, epoch=f"{event['epoch']}/{event['epochs']}",
                       loss=f"{event['loss']:.4f}", rate=f"{event['samples_per_s']:.2f}")
        else:
            val = ((event.get("val") or {}).get("all") or {})
            epe = val.get("epe3d")
            loss = event.get("train_loss")
            bar.console.print(f"epoch {event['epoch']}/{event['epochs']}: loss {'-' if loss is None else f'{loss:.4f}'}, "
                              f"{event['samples_per_s']:.2f} samples/s"
                              + ("" if epe is None else f", validation EPE3D {epe:.4f} m"
                                 + ("" if val.get("acc3d_relax") is None else f", AccR {val['acc3d_relax']:.4f}"))
                              + (" (best)" if event.get("best") else ""))

    try:
        yield update
    finally:
        if "task" in state:
            bar.stop()


def register(app: typer.Typer) -> None:
    """Add ``train``, ``predict`` and ``evaluate`` to the ``sfl`` app."""
    app.command("train")(train)
    app.command("predict")(predict)
    app.command("evaluate")(evaluate)


def train(
    exports: List[str] = typer.Argument(..., help="Export folders of `sfl export` (npz), or pair specs (train on their "
                                        "ground truth, or self-supervised with --self-supervised)."),
    out: Path = typer.Option(..., "--out", help="Run folder to create (config.json, metrics, checkpoints, plot.png)."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Training preset: tiny, default or ablation "
                                         "(default: default; with --resume, the run's own settings)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, max=100_000, help="Epochs (default: the preset's)."),
    samples: Optional[int] = typer.Option(None, "--samples-per-epoch", min=1, max=10**9,
                                          help="Items per epoch (default: the preset's; none = one pass)."),
    mode: Optional[str] = typer.Option(None, "--mode", help="augment (fresh labels per item, default) or exported "
                                       "(the export's samples as written)."),
    augment: Optional[str] = typer.Option(None, "--augment", help="Augmentation preset in augment mode: paper, "
                                          "traditional or none (default: the export's own)."),
    self_supervised: bool = typer.Option(False, "--self-supervised", help="Train without labels (Chamfer + "
                                         "smoothness) on real pairs."),
    val: Optional[List[str]] = typer.Option(None, "--val", help="Validation pairs with ground truth, scored each "
                                            "epoch: " + PAIRS_HELP),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**32 - 1, help="Seed (weights, sampling, augmentation)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, max=1024, help="torch threads (default 2)."),
    as_json: bool = typer.Option(False, "--json", help="Print the run summary as JSON (no progress bar)."),
) -> None:
    """Train the scene flow network on exported labels (or pairs), validating on pairs with ground truth each epoch."""
    from app.cli import _emit, _errors_end_in_one_line
    from app.training import train_config, train_run

    with _errors_end_in_one_line(as_json=as_json):
        config = train_config(preset, resume_from=out if resume else None, epochs=epochs, samples_per_epoch=samples,
                              mode=mode, augment=augment, self_supervised=self_supervised or None, seed=seed,
                              threads=threads)
        with train_progress(enabled=not as_json) as bar:
            result = train_run(exports, out, config, val=val or [], resume=resume, on_progress=bar)
    last = result.rows[-1] if result.rows else None
    best = next((r for r in result.rows if r["epoch"] == result.best_epoch), None)
    if as_json:
        _emit("train", {"run": str(result.run), "epochs_done": last["epoch"] if last else 0,
                        "best_epoch": result.best_epoch, "n_parameters": result.n_parameters,
                        "seconds": result.seconds, "last": last, "best": best})
        return
    epe = ((best or {}).get("val") or {}).get("all", {}) or {}
    typer.echo(f"run {result.run}: {last['epoch'] if last else 0} epochs, {result.n_parameters} parameters, "
               f"{result.seconds:.1f} s; best epoch {result.best_epoch}"
               + (f" (validation EPE3D {epe['epe3d']:.4f} m)" if epe.get("epe3d") is not None else ""))


def predict(
    run: Path = typer.Argument(..., help="A run folder of `sfl train`."),
    source: Optional[Path] = typer.Argument(None, help="Source scan."),
    target: Optional[Path] = typer.Argument(None, help="Target scan, the next frame."),
    out: Path = typer.Option(..., "--out", help="Output .npz, as `sfl estimate` writes it (flow, ego_T, ...)."),
    pair: Optional[Path] = typer.Option(None, "--pair", help="A pair file or folder instead of SOURCE TARGET."),
    checkpoint: str = typer.Option("best", "--checkpoint", help="best or last."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the point sampling."),
    threads: int = typer.Option(2, "--threads", min=1, max=1024, help="torch threads."),
) -> None:
    """Run a trained network on one pair and write a flow for every row of the source file."""
    from app.cli import _errors_end_in_one_line, _fail
    from app.training import predict_pair

    if checkpoint not in ("best", "last"):
        _fail(f"--checkpoint must be best or last, not {checkpoint!r}")
    if pair is None and (source is None or target is None):
        _fail("give SOURCE and TARGET scans, or --pair FILE")
    if pair is not None and (source is not None or target is not None):
        _fail("give either SOURCE TARGET or --pair, not both")
    with _errors_end_in_one_line():
        line = predict_pair(run=run, source=source, target=target, pair=pair, out=out, checkpoint=checkpoint,
                            seed=seed, threads=threads)
    typer.echo(line)


def evaluate(
    flows: str = typer.Argument(..., help="What to score: a run folder (its network predicts), an `sfl estimate` "
                                "output file or a folder of them, a project (its current fits), or 'zero'."),
    pairs: Optional[List[str]] = typer.Option(None, "--pairs", help=PAIRS_HELP),
    ids: Optional[str] = typer.Option(None, "--ids", help="A project's pairs to score, e.g. 1,3-5 (default: all with ground truth)."),
    checkpoint: str = typer.Option("best", "--checkpoint", help="A run's checkpoint: best or last."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of a run's point sampling."),
    threads: int = typer.Option(2, "--threads", min=1, max=1024, help="torch threads."),
    project: Optional[str] = typer.Option(None, "--project", help="With a run: evaluate its network on this "
                                          "project's pairs and save the evaluation there for the web tool's 3D view."),
    save: Optional[str] = typer.Option(None, "--save", help="With --project: the evaluation's name "
                                       "(default RUN-CHECKPOINT)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="With --project: replace an evaluation of that name."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Score any flow source on pairs with ground truth with every metric sfl has, as the benchmarks score it.

    With a run and --project, the network runs on every pair of the project that has a fit or a
    flow; each pair is scored against its own flow and against its labels (the current fit), and
    the evaluation is saved in PROJECT/evaluations/NAME, where the web tool lists it and opens its
    network flow beside the labels in a pair's 3D view."""
    from app.cli import _emit, _errors_end_in_one_line, _fail, _project, parse_ids
    from app.training import evaluate as run_evaluate
    from app.training import evaluation_table

    if checkpoint not in ("best", "last"):
        _fail(f"--checkpoint must be best or last, not {checkpoint!r}", as_json=as_json)
    if (save or overwrite) and project is None:
        _fail("--save and --overwrite go with --project", as_json=as_json)
    if project is not None:
        from app.evaluations import evaluate_run_on_project, project_evaluation_table
        from app.training import flow_kind

        with _errors_end_in_one_line(as_json=as_json):
            if flow_kind(flows) != "run":
                _fail(f"--project evaluates a training run's network; {flows} is not a run folder", as_json=as_json)
            if pairs:
                _fail("--project evaluates on the project's own pairs; use --ids, not --pairs", as_json=as_json)
            name = save or f"{Path(flows).resolve().name}-{checkpoint}"
            with _project(project, as_json=as_json) as store:
                report = evaluate_run_on_project(store, flows, name=name, ids=parse_ids(ids) if ids else None,
                                                 checkpoint=checkpoint, seed=seed, threads=threads, overwrite=overwrite)
                where = store.root / "evaluations" / name
        if as_json:
            _emit("evaluation", {k: v for k, v in report.items() if k not in ("software", "schema", "schema_version")}
                  | {"path": str(where)})
        else:
            typer.echo(project_evaluation_table(report) + f"\nsaved in {where}")
        return
    with _errors_end_in_one_line(as_json=as_json):
        report = run_evaluate(flows, list(pairs or []), checkpoint=checkpoint,
                              ids=parse_ids(ids) if ids else None, seed=seed, threads=threads)
    if as_json:
        _emit("evaluate", report)
    else:
        typer.echo(evaluation_table(report))
