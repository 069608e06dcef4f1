"""The ``sfl`` command line: a thin client of ``sfl_core`` and of the project store (``app.store``).

Heavy libraries (torch, open3d, scipy) are imported inside the commands that need them, so that
``sfl --help``, ``sfl status`` and ``sfl pairs`` answer in well under a second. Commands with
``--json`` print one JSON object whose shape is a documented contract (README, "JSON output").
"""

from __future__ import annotations

import json
import os
import signal
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, List, Optional

import typer

if TYPE_CHECKING:
    from app.store import Store

app = typer.Typer(
    name="sfl",
    help="sfl: scene flow auto-labelling studio (3DSFLabelling for real LiDAR pairs).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

DEFAULT_DEMO_PROJECT = Path("projects") / "demo"
JSON_VERSION = 1
"""Version of every ``--json`` output shape (bumped only on incompatible changes)."""


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _fail(message: str, code: int = 2, *, as_json: bool = False) -> None:
    """Print a one-line error and exit: user errors never end in a traceback.

    With ``as_json`` the error is also printed to stdout as ``{"ok": false, "error", "status"}``.
    """
    if as_json:
        typer.echo(json.dumps({"ok": False, "error": message, "status": code}))
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _emit(kind: str, payload: dict) -> None:
    """Print a ``--json`` payload with its schema header, as one compact line."""
    assert not {"schema", "schema_version", "ok"} & set(payload), "payload keys clash with the JSON header"
    typer.echo(json.dumps({"schema": f"sfl.{kind}", "schema_version": JSON_VERSION, "ok": True, **payload},
                          separators=(",", ":"), allow_nan=False))


@contextmanager
def _errors_end_in_one_line(*, as_json: bool = False) -> Iterator[None]:
    """Turn the errors raised on purpose (:data:`app.errors.USER_ERRORS`) into :func:`_fail` with
    the exit code of :data:`app.errors.ERROR_TABLE`."""
    from app.errors import USER_ERRORS, exit_code

    try:
        yield
    except USER_ERRORS as exc:
        _fail(str(exc), exit_code(exc), as_json=as_json)


@contextmanager
def _project(project: str, *, as_json: bool = False) -> Iterator["Store"]:
    """The open store of PROJECT for the block (closed afterwards); every error raised on purpose
    inside, opening included, ends in one line (and the JSON error object with ``as_json``)."""
    from app.projects import resolve_project_arg
    from app.store import Store

    with _errors_end_in_one_line(as_json=as_json):
        with Store.open(resolve_project_arg(project)) as store:
            yield store


USERS_HELP = "Reviewer accounts: a file of 'TOKEN NAME' lines; decisions and edits carry the logged-in reviewer's name."
TOKEN_HELP = ("Access secret every visitor must present (16+ URL-safe characters; default: a fresh one, printed in "
              "the URL; required with a --host other than loopback).")


MAX_ID = 2**62
"""The largest row id a command takes (SQLite integers are 64-bit)."""
MAX_COUNT = 10**12
"""The largest count (``--limit``, ``--offset``) a command takes."""
MAX_WORKERS = 1024
"""The most processes or threads a command starts."""
MAX_IDS = 1_000_000
"""The most pair ids one command names (ranges included)."""


def parse_ids(tokens: List[str] | str) -> list[int]:
    """Pair ids from ``"3"``, ``"3-7"``, ``"1,4,9-12"`` tokens (``ValueError`` naming a bad one,
    an id above :data:`MAX_ID` or more than :data:`MAX_IDS` ids)."""
    if isinstance(tokens, str):
        tokens = [tokens]
    out: list[int] = []
    for token in tokens:
        for part in str(token).split(","):
            part = part.strip()
            if not part:
                continue
            lo, sep, hi = part.partition("-")
            try:
                a = int(lo)
                b = int(hi) if sep else a
            except ValueError:
                raise ValueError(f"{part!r} is not a pair id or range (use 3, 3-7 or 1,4,9-12)") from None
            if a < 1 or b < a:
                raise ValueError(f"{part!r} is not a valid pair id range (ids start at 1, ranges go up)")
            if b > MAX_ID:
                raise ValueError(f"{part[:40]!r}: pair ids go up to {MAX_ID}")
            if len(out) + (b - a + 1) > MAX_IDS:
                raise ValueError(f"{part[:40]!r}: name at most {MAX_IDS} pair ids in one command")
            out.extend(range(a, b + 1))
    return list(dict.fromkeys(out))


def parse_point_count(text: str | int | None, *, minimum: int) -> int | str | None:
    """A ``--points`` value: None (the default), ``"all"`` or an integer >= ``minimum``
    (``ValueError`` with a sentence otherwise)."""
    if text is None or isinstance(text, int):
        value = text
    elif str(text).strip().lower() == "all":
        return "all"
    else:
        try:
            value = int(str(text).strip())
        except ValueError:
            raise ValueError(f"--points must be a number of points or 'all', got {text!r}") from None
    if value is not None and value < minimum:
        raise ValueError(f"--points must be at least {minimum} (or 'all' for every point), got {value}")
    return value


def _user_name(getpass) -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no USER variable and no passwd entry (some containers)
        return "cli"


def _fmt(x, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


@app.command()
def demo(
    project: Path = typer.Option(DEFAULT_DEMO_PROJECT, "--project", help="Project folder of the demo."),
    pairs: int = typer.Option(5, "--pairs", min=1, max=100, help="Number of synthetic pairs."),
    preset: str = typer.Option("default", "--preset", help="Synthetic scene preset (tiny, default, benchmark)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the first pair; pair k uses seed + k."),
    label_preset: Optional[str] = typer.Option(None, "--label-preset", help="Labeller preset (kitti, argoverse2, nuscenes, "
                                                "fast); default: by the data's frame (kitti for the synthetic pairs)."),
    workers: int = typer.Option(min(_default_workers(), 5), "-j", "--workers", min=1, max=MAX_WORKERS, help="Labelling processes."),
    force: bool = typer.Option(False, "--force", help="Rewrite the demo pairs (and so label them again)."),
    no_serve: bool = typer.Option(False, "--no-serve", help="Only create and label the project; do not start the web tool."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address the web tool binds to."),
    port: int = typer.Option(8000, "--port", min=1, max=65535, help="Port of the web pages and the JSON API."),
    viser_port: int = typer.Option(8080, "--viser-port", min=0, max=65535, help="Port of the 3D viewer (0 = any free port)."),
    token: Optional[str] = typer.Option(None, "--token", envvar="SFL_TOKEN", help=TOKEN_HELP),
    users: Optional[Path] = typer.Option(None, "--users", help=USERS_HELP),
) -> None:
    """Create the demo project (synthetic pairs with exact ground truth, imported and auto-labelled)
    and serve it in the web tool, printing the URL of its project page."""
    from app.demo import run_demo

    with _errors_end_in_one_line():
        summary = run_demo(project, n_pairs=pairs, preset=preset, seed=seed, label_preset=label_preset,
                           workers=workers, force=force)
    typer.echo(summary)
    if no_serve:
        return
    _serve([project], host=host, port=port, viser_port=viser_port, open_browser=False, token=token, users=users)


def _serve(paths, *, host: str, port: int, viser_port: int, open_browser: bool, token: str | None = None,
           users: Path | None = None) -> None:
    from app.projects import resolve_project_arg
    from app.web.serve import serve as run_server

    with _errors_end_in_one_line():
        roots = [resolve_project_arg(str(p)) for p in paths]
        run_server(roots, host=host, port=port, viser_port=viser_port, open_browser=open_browser, token=token,
                   users_file=users)


@app.command()
def serve(
    projects: List[str] = typer.Argument(None, help="Project folders or names to serve (all under projects/ when none)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind (127.0.0.1 keeps it on this machine)."),
    port: int = typer.Option(8000, "--port", min=1, max=65535, help="Port of the web pages and the JSON API."),
    viser_port: int = typer.Option(8080, "--viser-port", min=0, max=65535, help="Port of the 3D viewer (0 = any free port)."),
    open_browser: bool = typer.Option(False, "--open", help="Open the project page in a browser."),
    token: Optional[str] = typer.Option(None, "--token", envvar="SFL_TOKEN", help=TOKEN_HELP),
    users: Optional[Path] = typer.Option(None, "--users", help=USERS_HELP),
) -> None:
    """Serve projects in the web labelling and inspection tool (pages, JSON API under /api, 3D
    viewer), every request checked for the access token in the printed URL."""
    _serve(projects or [], host=host, port=port, viser_port=viser_port, open_browser=open_browser, token=token,
           users=users)


@app.command()
def init(
    path: str = typer.Argument(..., help="Project folder, or a bare name for projects/NAME."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Create an empty project (a folder with project.db); an existing project is left as it is."""
    from app.projects import resolve_project_arg
    from app.store import Store

    with _errors_end_in_one_line(as_json=as_json):
        root = resolve_project_arg(path)
        existed = (root / "project.db").is_file()
        with Store.create(root, exist_ok=True) as store:
            info = store.info()
    if as_json:
        _emit("init", {"project": info["name"], "path": info["path"], "created": not existed,
                       "db_schema_version": info["schema_version"]})
    else:
        typer.echo(f"{'project already exists' if existed else 'created project'} {info['name']} at {info['path']}")


@app.command("import")
def import_(
    project: str = typer.Argument(..., help="Project folder or name."),
    source: Path = typer.Argument(..., help="Sequence folder or file, pair file or folder, or a dataset root holding them."),
    format: str = typer.Option(
        "auto", "--format",
        help="auto (from the content; a dataset root is searched), kitti, argoverse2, nuscenes, folder, "
             "frames-npz (multi-frame .npz, or a folder of them: one sequence each) or pairs.",
    ),
    step: int = typer.Option(1, "--step", min=1, max=100_000, help="Frame distance of a pair (sequences)."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, max=MAX_COUNT, help="Import at most N pairs."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Labeller preset recorded for the new pairs "
                                         "(default: by the data's frame, see `sfl formats`)."),
    key: Optional[str] = typer.Option(None, "--key", help="The points array in each .npz scan of a folder "
                                      "(for files holding several clouds)."),
    poses: Optional[Path] = typer.Option(None, "--poses", help="Pose file for the sequence (KITTI poses .txt, "
                                         "AV2 city_SE3_egovehicle.feather); default: the one in the folder."),
    calib: Optional[Path] = typer.Option(None, "--calib", help="KITTI calibration (Tr velo-to-cam) for KITTI poses."),
    as_json: bool = typer.Option(False, "--json", help="Print the import report as JSON."),
) -> None:
    """Register consecutive scans (or pair files) of SOURCE as pairs of PROJECT; idempotent."""
    from app.importer import import_source

    with _project(project, as_json=as_json) as store:
        report = import_source(store, source, format, step=step, limit=limit, preset=preset, key=key,
                               poses=poses, calib=calib)
    if as_json:
        _emit("import", report.to_dict())
        return
    r = report
    typer.echo(f"{r.source} ({r.format}) into {r.project}: pairs {r.pairs_added} added, {r.pairs_kept} already there; "
               f"frames {r.frames_added} added, {r.frames_kept} kept, {r.frames_changed} changed; {r.seconds:.2f} s")
    if len(r.sources) > 1:
        for u in r.sources:
            typer.echo(f"  source {u['path']} ({u['format']}): {u['pairs']} pairs, {u['pairs_added']} new")
    for n in r.notes:
        typer.echo(f"  note: {n}")
    for f in r.failed:
        typer.echo(f"  failed pair {f['pair_id']} {f['name']}: {f['error']}")
    for s in r.skipped[:20]:
        typer.echo(f"  skipped {s['what']}: {s['reason']}")
    if len(r.skipped) > 20:
        typer.echo(f"  ... and {len(r.skipped) - 20} more skipped")


@app.command()
def label(
    project: str = typer.Argument(..., help="Project folder or name."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Labeller preset for every pair (default: each pair's own)."),
    workers: int = typer.Option(_default_workers(), "-j", "--workers", min=1, max=MAX_WORKERS, help="Worker processes (or local Dask workers)."),
    pairs: Optional[str] = typer.Option(None, "--pairs", help="Only these pair ids, e.g. 3,5,10-20."),
    redo: bool = typer.Option(False, "--redo", help="Label again pairs that already have a fit."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, max=MAX_COUNT, help="Label at most N pairs (lowest ids first); a later run does the rest."),
    engine: str = typer.Option("process", "--engine", help="process (local pool), dask, or inline (this process)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://HOST:8786."),
    threads: int = typer.Option(1, "--threads", min=1, max=MAX_WORKERS, help="torch threads per task."),
    ego: str = typer.Option("poses-init", "--ego", help="Ego motion: estimate (from the scans alone), poses (the "
                            "poses' ego motion, held fixed) or poses-init (the poses' refined by the labeller); "
                            "a pair without poses falls back to estimate."),
    next_scan: bool = typer.Option(True, "--next-scan/--no-next-scan", help="Give each pair of a sequence the scan "
                                   "after its target, against which slow pedestrians are looked for (about 2 s more per pair)."),
    as_json: bool = typer.Option(False, "--json", help="Print the run report as JSON (no progress bar)."),
) -> None:
    """Auto-label the pending pairs of PROJECT in parallel; failures are recorded, the batch goes on."""
    from app.batch import label_project
    from app.executors import ENGINES
    from app.progress import progress_bar

    if engine not in ENGINES:
        _fail(f"--engine must be process, dask or inline, not {engine!r}", as_json=as_json)
    if scheduler is not None and engine != "dask":
        _fail("--scheduler needs --engine dask", as_json=as_json)
    from app.store.schema import EGO_MODES

    if ego not in EGO_MODES:
        _fail(f"--ego must be estimate, poses or poses-init, not {ego!r}", as_json=as_json)
    try:
        ids = parse_ids(pairs) if pairs is not None else None
    except ValueError as exc:
        _fail(f"--pairs: {exc}", as_json=as_json)
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        fit_times: list[float] = []
        with _project(project, as_json=as_json) as store, progress_bar("label", enabled=not as_json) as bar:
            def on_progress(event: dict) -> None:
                if event.get("seconds") is not None:
                    fit_times.append(float(event["seconds"]))
                bar(event)

            report = label_project(store, preset=preset, workers=workers, pair_ids=ids, redo=redo, engine=engine,
                                   scheduler=scheduler, threads=threads, on_progress=on_progress, limit=limit,
                                   ego_mode=ego, next_scan=next_scan)
    except KeyboardInterrupt:
        _fail("interrupted; finished pairs are kept, rerun `sfl label` to resume", 130, as_json=as_json)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if as_json:
        _emit("label", report.to_dict())
        return
    r = report
    if r.recovered:
        typer.echo(f"put back {r.recovered} pair(s) an earlier run left in flight when its process stopped")
    if r.total == 0:
        typer.echo(f"nothing to label in {r.project}" + (f" ({len(r.skipped)} requested pairs already labelled; "
                                                          "use --redo)" if r.skipped else ""))
        return
    typer.echo(f"labelled {r.done} of {r.total} pairs in {r.seconds:.1f} s ({r.pairs_per_s:.2f} pairs/s, "
               f"{r.workers} {r.engine} worker{'s' if r.workers != 1 else ''}); {r.failed} failed"
               + (f"; {r.left} left for a later run (--limit)" if r.left else ""))
    if fit_times:
        ordered = sorted(fit_times)
        typer.echo(f"fit time per pair: median {ordered[len(ordered) // 2]:.1f} s, max {ordered[-1]:.1f} s "
                   f"(each in its worker; `sfl pairs` lists every pair's)")
    for f in r.failures[:20]:
        typer.echo(f"  pair {f['pair_id']}: {f['error']}")
    if r.ego_flagged:
        shown = ", ".join(str(i) for i in r.ego_flagged[:20]) + (" ..." if len(r.ego_flagged) > 20 else "")
        typer.echo(f"{len(r.ego_flagged)} pair(s) flagged for review, their ego motion far from their poses': "
                   f"{shown} (see `sfl fits PROJECT PAIR`)")


@app.command()
def review(
    project: str = typer.Argument(..., help="Project folder or name."),
    args: List[str] = typer.Argument(..., metavar="PAIR... accept|reject", help="Pair ids (3, 3-7, 1,4) then the decision."),
    note: str = typer.Option("", "--note", help="A note kept with the decision."),
    reviewer: Optional[str] = typer.Option(None, "--reviewer", help="Reviewer name (default: your user name)."),
    fit: Optional[int] = typer.Option(None, "--fit", min=1, max=MAX_ID, help="The fit you judged (one pair): refused when the pair's current fit is another."),
    as_json: bool = typer.Option(False, "--json", help="Print the recorded reviews as JSON."),
) -> None:
    """Accept or reject pairs without the web tool (several ids at once; the latest decision wins)."""
    import getpass

    if len(args) < 2 or args[-1] not in ("accept", "reject"):
        _fail("give one or more pair ids followed by accept or reject, e.g. `sfl review demo 1 2 accept`",
              as_json=as_json)
    try:
        ids = parse_ids(args[:-1])
    except ValueError as exc:
        _fail(str(exc), as_json=as_json)
    with _project(project, as_json=as_json) as store:
        rows = store.reviews.add(ids, args[-1], reviewer=reviewer or _user_name(getpass), note=note, fit_id=fit)
    if as_json:
        _emit("review", {"reviews": rows})
    else:
        typer.echo(f"{args[-1]}ed {len(rows)} pair{'s' if len(rows) != 1 else ''}: {', '.join(str(r['pair_id']) for r in rows)}")


@app.command()
def export(
    project: str = typer.Argument(..., help="Project folder or name."),
    out: Path = typer.Argument(..., help="Folder to create with the samples and manifest.json."),
    approved_only: bool = typer.Option(True, "--approved-only/--all", help="Only accepted pairs (default), or every labelled one."),
    variants: int = typer.Option(1, "--variants", min=1, max=100, help="Augmented samples per pair."),
    augment: str = typer.Option("paper", "--augment", help="Augmentation preset: paper, none or traditional."),
    points: str = typer.Option("8192", "--points", help="Points per sample, or 'all' for every row of the scoring region (0 means all too)."),
    format: str = typer.Option("npz", "--format", help="npz, kitti-sf (FLOT / HPLFlowNet folders), opensceneflow (OpenSceneFlow HDF5) or av2 (AV2 scene flow feather files)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Base seed of the augmentation and sampling."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT when it holds an earlier sfl export."),
    from_manifest: Optional[Path] = typer.Option(None, "--from-manifest", help="Regenerate the export a manifest.json describes."),
    as_json: bool = typer.Option(False, "--json", help="Print the export report as JSON."),
) -> None:
    """Write the label sets of reviewed pairs as training samples (atomic, reproducible from its manifest)."""
    from app.export import ExportOptions, export_from_manifest, export_project
    from app.progress import progress_bar

    with _project(project, as_json=as_json) as store:
        if from_manifest is not None:
            report = export_from_manifest(from_manifest, out, project=store.root, overwrite=overwrite)
        else:
            n = parse_point_count(points, minimum=0)
            options = ExportOptions(approved_only=approved_only, variants=variants, augment=augment,
                                    points=0 if n == "all" else n, format=format, seed=seed)
            with progress_bar("export", unit="pairs", enabled=not as_json) as bar:
                report = export_project(store, out, options, overwrite=overwrite, on_progress=bar)
    if as_json:
        _emit("export", report.to_dict())
        return
    r = report
    typer.echo(f"exported {r.n_samples} samples of {r.n_pairs} pairs ({r.format}) to {r.path} in {r.seconds:.1f} s "
               f"({r.samples_per_s:.1f} samples/s); manifest {r.manifest_sha256[:19]}")


@app.command()
def status(
    project: str = typer.Argument(..., help="Project folder or name."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Counts by status, mean quality and EPE, failures, and the next pair to review."""
    from app.export import stale_partials

    with _project(project, as_json=as_json) as store:
        s = store.summary()
        s["stale_exports"] = [str(p) for p in stale_partials(store.root / "exports")]
    if as_json:
        _emit("status", s)
        return
    lines = [f"project {s['project']} ({s['path']})",
             f"pairs {s['pairs']}: " + ", ".join(f"{k} {v}" for k, v in s["counts"].items()),
             f"frames {s['frames']}, fits {s['fits']} ({s['edited']} pairs on an edited revision), "
             f"label sets {s['label_sets']}, reviews {s['reviews']}, exports {s['exports']}"]
    if s["mean_quality"] is not None:
        lines.append(f"mean quality {s['mean_quality']:.3f} m (mean distance of the warped source to the target; lower is better)")
    if s["mean_epe3d"] is not None:
        lines.append(f"mean EPE3D {s['mean_epe3d']:.3f} m (ground truth; {s['scored_gt']} scored of "
                     f"{s['with_gt']} pairs with it)")
    if s["mean_ego_epe3d"] is not None:
        lines.append(f"mean ego EPE {s['mean_ego_epe3d']:.3f} m (against ego-motion-only flow, {s['scored_ego']} scored "
                     f"of {s['with_ego']} pairs; moving objects are wrong in that flow, so this is not ground-truth EPE)")
    if s["mean_pseudo_epe3d"] is not None:
        lines.append(f"mean pseudo EPE {s['mean_pseudo_epe3d']:.3f} m (agreement with someone's pseudo-labels, "
                     f"{s['scored_pseudo']} scored of {s['with_pseudo']} pairs; not ground truth)")
    if s["challenge"] is not None:
        c = s["challenge"]
        per_class = ", ".join(f"{k} {_fmt(v['dynamic'])}" for k, v in c["classes"].items() if k != "BACKGROUND")
        t = c["threeway"]
        lines.append(f"Argoverse 2 challenge metric over {c['pairs']} pairs: mean dynamic normalised EPE "
                     f"{_fmt(c['mdyn'])} ({per_class}); three-way EPE {_fmt(t['mean'])} "
                     f"(FD {_fmt(t['fd'])}, FS {_fmt(t['fs'])}, BS {_fmt(t['bs'])})")
    if s["next_review"] is not None:
        lines.append(f"next to review: pair {s['next_review']} (worst quality first)")
    for job in s["jobs_running"]:
        lines.append(f"running: {job['kind']} job {job['id']}, {job['done'] + job['failed']} of {job['total']} done "
                     f"(process {job['pid']} on {job['host']})")
    for stale in s["stale_exports"]:
        lines.append(f"left by an export that stopped: {stale} (removed by the next export)")
    if s["failed"]:
        lines.append(f"failed pairs ({s['failed']}):")
        lines += [f"  {f['pair_id']} {f['name']}: {f['error']}" for f in s["failures"]]
    typer.echo("\n".join(lines))


@app.command()
def pairs(
    project: str = typer.Argument(..., help="Project folder or name."),
    status: Optional[List[str]] = typer.Option(None, "--status", help="Only pairs with this status (repeatable)."),
    sort: str = typer.Option("id", "--sort", help="id, name, status, quality, epe, mdyn or updated."),
    desc: bool = typer.Option(False, "--desc", help="Descending (with --sort quality: worst first)."),
    limit: Optional[int] = typer.Option(None, "--limit", min=0, max=MAX_COUNT, help="At most N rows."),
    offset: int = typer.Option(0, "--offset", min=0, max=MAX_COUNT, help="Skip the first N rows."),
    wide: bool = typer.Option(False, "--wide", help="Also show each pair's two frames."),
    as_json: bool = typer.Option(False, "--json", help="Print the rows as JSON."),
) -> None:
    """One row per pair: id, name, status, preset, flow kind, quality, EPE against its flow, mDyn, fit time.

    The EPE column is against the pair's own flow, named by the flow column: gt (ground truth),
    ego (ego-motion-only flow: "ego EPE") or pseudo (someone's pseudo-labels: "pseudo EPE")."""
    from app.store import PairFilter

    with _project(project, as_json=as_json) as store:
        where = PairFilter(status=status or None)
        rows = store.pairs.select(where, sort=sort, descending=desc, limit=limit, offset=offset)
        total = store.pairs.count(where)
    if as_json:
        _emit("pairs", {"project": store.name, "total": total, "offset": offset, "limit": limit, "pairs": rows})
        return
    # Columns as wide as their longest entry: names (and, with --wide, frames) are never cut.
    flow_names = {"gt": "gt", "ego-only": "ego", "pseudo": "pseudo", "none": "-"}
    wn = max([4] + [len(r["name"]) for r in rows])
    wf = max([6] + [len(f"{r['frame1']} -> {r['frame2']}") for r in rows]) if wide else 0
    wp = max([6] + [len(r["preset"] or "") for r in rows])
    head_frames = f" {'frames':<{wf}}" if wide else ""
    out = [f"{'id':>6}  {'name':<{wn}}{head_frames} {'status':<10} {'preset':<{wp}} {'flow':<6} {'quality':>8} "
           f"{'EPE':>8} {'mDyn':>7} {'fit s':>6}  error"]
    for r in rows:
        frames = f" {r['frame1'] + ' -> ' + r['frame2']:<{wf}}" if wide else ""
        secs = "-" if r["fit_seconds"] is None else f"{r['fit_seconds']:.1f}"
        out.append(f"{r['id']:>6}  {r['name']:<{wn}}{frames} {r['status']:<10} {(r['preset'] or ''):<{wp}} "
                   f"{flow_names.get(r['flow_kind'], r['flow_kind']):<6} {_fmt(r['quality']):>8} {_fmt(r['epe3d']):>8} "
                   f"{_fmt(r['mdyn']):>7} {secs:>6}  {(r['error'] or '')[:80]}")
    out.append(f"{len(rows)} of {total} pairs" + (f" (status {', '.join(status)})" if status else ""))
    typer.echo("\n".join(out))


@app.command()
def inspect(
    path: Path = typer.Argument(..., help="A scan file, a pair file/folder, or a sequence folder."),
    kind: str = typer.Option("auto", "--kind", help="What PATH is: auto, scan, pair or sequence."),
    frame: str = typer.Option(
        "auto", "--frame",
        help="Frame the file is in: lidar (z up), camera (y down, z forward), or auto (the format's own: "
             "camera for the DDF-loss triple, lidar otherwise).",
    ),
    key: Optional[str] = typer.Option(None, "--key", help="The array of an .npz to read as the scan "
                                      "(a file holding several clouds, or frame xyz_K of a recording)."),
) -> None:
    """Read a scan, pair or sequence with sfl's readers and print what was found."""
    from app.inspect import describe

    if kind not in ("auto", "scan", "pair", "sequence"):
        _fail(f"--kind must be auto, scan, pair or sequence, not {kind!r}")
    if frame not in ("auto", "lidar", "camera"):
        _fail(f"--frame must be auto, lidar or camera, not {frame!r}")
    with _errors_end_in_one_line():
        typer.echo(describe(path, kind=kind, frame=None if frame == "auto" else frame, key=key))


@app.command()
def fits(
    project: str = typer.Argument(..., help="Project folder or name."),
    pair: int = typer.Argument(..., min=1, max=MAX_ID, help="Pair id."),
    as_json: bool = typer.Option(False, "--json", help="Print the revisions as JSON."),
) -> None:
    """A pair's fit revisions, newest first: which is current and which a reviewer accepted."""
    with _project(project, as_json=as_json) as store:
        rows = store.fits.select(pair)
        current = store.pairs.get(pair)["fit_id"]
        accepted = {r["fit_id"] for r in store.reviews.select(pair) if r["decision"] == "accept"}
    out = [{"id": r["id"], "state": r["state"], "origin": r["origin"], "author": r["author"],
            "parent_fit_id": r["parent_fit_id"], "started_at": r["started_at"], "quality": r["quality"],
            "epe3d": r["epe3d"], "mdyn": r["mdyn"], "n_kept": r["n_kept"], "edit_log": r["edit_log"],
            "current": r["id"] == current, "accepted": r["id"] in accepted, "ego_mode": r["ego_mode"],
            "ego_dt_m": r["ego_dt_m"], "ego_drot_deg": r["ego_drot_deg"], "ego_flag": r["ego_flag"],
            "next_scan": r["next_scan"]} for r in rows]
    if as_json:
        _emit("fits", {"pair_id": pair, "fits": out})
        return
    typer.echo(f"{'fit':>5} {'state':<11} {'origin':<7} {'parent':>6} {'author':<10} {'quality':>8} {'EPE3D':>8} "
               f"{'mDyn':>7} {'kept':>5} {'ego':<10} {'ego dt m':>8} {'deg':>6}  started")
    for r in out:
        mark = ("*" if r["current"] else " ") + ("A" if r["accepted"] else " ") + ("!" if r["ego_flag"] else " ")
        typer.echo(f"{r['id']:>5} {r['state']:<11} {r['origin']:<7} {_fmt(r['parent_fit_id'], 'd'):>6} "
                   f"{(r['author'] or '-')[:10]:<10} {_fmt(r['quality']):>8} {_fmt(r['epe3d']):>8} {_fmt(r['mdyn']):>7} "
                   f"{_fmt(r['n_kept'], 'd'):>5} {r['ego_mode'] or '-':<10} {_fmt(r['ego_dt_m']):>8} "
                   f"{_fmt(r['ego_drot_deg'], '.2f'):>6}  {(r['started_at'] or '')[:19]} {mark}")
    typer.echo("* current revision, A accepted by a reviewer, ! ego motion far from the poses' (review)")
    for r in out:
        if r["ego_flag"]:
            typer.echo(f"  fit {r['id']}: {r['ego_flag']}")
        if r["next_scan"] and r["next_scan"] != "not used: no next scan given":
            typer.echo(f"  fit {r['id']}: next scan: {r['next_scan']}")


@app.command()
def estimate(
    source: Optional[Path] = typer.Argument(None, help="Source scan (any supported scan format)."),
    target: Optional[Path] = typer.Argument(None, help="Target scan, the next frame."),
    out: Path = typer.Option(..., "--out", help="Output .npz (flow, ego_T, boxes, box_T, motion_prob, kept, point_box, dynamic)."),
    pair: Optional[Path] = typer.Option(None, "--pair", help="A pair file or folder instead of SOURCE TARGET."),
    preset: Optional[str] = typer.Option(
        None, "--preset",
        help="Labeller preset: kitti, argoverse2, nuscenes or fast (default: from the input's format)."),
    frame: str = typer.Option("lidar", "--frame", help="Frame of the input AND output: lidar (z up) or camera (y down, z forward)."),
    points: Optional[str] = typer.Option(
        None, "--points", help="Points sampled per scan for the fit (preset default 8192), or 'all' for every non-ground row."),
    iters: Optional[int] = typer.Option(None, "--iters", min=0, max=1_000_000, help="Maximum optimiser iterations."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, max=2**32 - 1, help="Seed of the point sampling."),
    threads: int = typer.Option(1, "--threads", min=1, max=MAX_WORKERS, help="torch threads (batch runs use one per process)."),
    ego: Optional[str] = typer.Option(None, "--ego", help="estimate, poses or poses-init (default): what a pair "
                                      "file's ego motion (its poses) is worth; two scans are always estimated."),
    next_scan: Optional[Path] = typer.Option(
        None, "--next", help="The scan after the target (same sensor, any scan format): movers too slow for one "
        "interval to show are looked for against it, over two."),
    log_next: bool = typer.Option(
        True, "--next-scan/--no-next-scan", help="With --pair an Argoverse 2 log: use its sweep after the pair "
        "as the next scan (with its pose) when it has one."),
) -> None:
    """Fit boxes and motions to one pair and write a flow for every row of the source file."""
    from app.estimate import run_estimate
    from app.store.schema import EGO_MODES

    if ego is not None and ego not in EGO_MODES:
        _fail(f"--ego must be estimate, poses or poses-init, not {ego!r}")
    if frame not in ("lidar", "camera"):
        _fail(f"--frame must be lidar or camera, not {frame!r}")
    if pair is None and (source is None or target is None):
        _fail("give SOURCE and TARGET scans, or --pair FILE")
    if pair is not None and (source is not None or target is not None):
        _fail("give either SOURCE TARGET or --pair, not both")
    if next_scan is not None and not log_next:
        _fail("give --next SCAN or --no-next-scan, not both")
    with _errors_end_in_one_line():
        line = run_estimate(
            source=source, target=target, pair=pair, out=out, preset=preset, frame=frame,
            points=parse_point_count(points, minimum=64), iters=iters, seed=seed, threads=threads, ego=ego,
            next_scan=next_scan, log_next=log_next,
        )
    typer.echo(line)


@app.command()
def formats() -> None:
    """List the scan, pair and sequence formats sfl reads."""
    from app.inspect import formats_table

    typer.echo(formats_table())


@app.command()
def version() -> None:
    """Print the installed sfl version."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _version

    try:
        typer.echo(_version("sfl"))
    except PackageNotFoundError:
        typer.echo("unknown (not installed)")


__import__("app.cli_train", fromlist=["register"]).register(app)  # sfl train, predict, evaluate


def main() -> None:
    """Console-script entry point. A bad option or argument ends in click's one-line usage error;
    under ``--json`` the JSON error object is printed on stdout too."""
    import sys

    try:
        rc = app(standalone_mode=False)
    except typer.Abort:
        typer.secho("Aborted.", fg=typer.colors.RED, err=True)
        sys.exit(1)
    except typer.TyperException as exc:  # a bad option, argument or value (click's usage errors)
        if "--json" in sys.argv[1:]:
            typer.echo(json.dumps({"ok": False, "error": exc.format_message(), "status": exc.exit_code}))
        exc.show()
        sys.exit(exc.exit_code)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
