"""The ``sfl`` command line: a thin client of ``sfl_core`` (and, in later versions, the project store).

Heavy libraries (torch, open3d, scipy) are imported inside the commands that need them, so that
``sfl --help`` and listing commands answer in well under a second.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    name="sfl",
    help="sfl: scene flow auto-labelling studio (3DSFLabelling for real LiDAR pairs).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

DEFAULT_DEMO_DIR = Path("projects") / "demo-data"


def _fail(message: str, code: int = 2) -> None:
    """Print a one-line error to stderr and exit: user errors never end in a traceback."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


@app.command()
def demo(
    out: Path = typer.Option(DEFAULT_DEMO_DIR, "--out", help="Folder the demo pairs are written to."),
    pairs: int = typer.Option(5, "--pairs", min=1, max=100, help="Number of synthetic pairs."),
    preset: str = typer.Option("default", "--preset", help="Synthetic scene preset (tiny, default, benchmark)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first pair; pair k uses seed + k."),
    force: bool = typer.Option(False, "--force", help="Rewrite pairs that already exist."),
) -> None:
    """Write the built-in demo data: synthetic LiDAR scan pairs with exact ground-truth flow."""
    from app.demo import write_demo_pairs

    try:
        summary = write_demo_pairs(out, n_pairs=pairs, preset=preset, seed=seed, force=force)
    except ValueError as exc:
        _fail(str(exc))
    typer.echo(summary)


@app.command()
def inspect(
    path: Path = typer.Argument(..., help="A scan file, a pair file/folder, or a sequence folder."),
    kind: str = typer.Option("auto", "--kind", help="What PATH is: auto, scan, pair or sequence."),
    frame: str = typer.Option(
        "auto", "--frame",
        help="Frame the file is in: lidar (z up), camera (y down, z forward), or auto (the format's own: "
             "camera for the DDF-loss triple, lidar otherwise).",
    ),
) -> None:
    """Read a scan, pair or sequence with sfl's readers and print what was found."""
    from app.inspect import describe

    if kind not in ("auto", "scan", "pair", "sequence"):
        _fail(f"--kind must be auto, scan, pair or sequence, not {kind!r}")
    if frame not in ("auto", "lidar", "camera"):
        _fail(f"--frame must be auto, lidar or camera, not {frame!r}")
    try:
        typer.echo(describe(path, kind=kind, frame=None if frame == "auto" else frame))
    except FileNotFoundError as exc:
        _fail(str(exc))
    except ValueError as exc:
        _fail(str(exc))


@app.command()
def estimate(
    source: Optional[Path] = typer.Argument(None, help="Source scan (any supported scan format)."),
    target: Optional[Path] = typer.Argument(None, help="Target scan, the next frame."),
    out: Path = typer.Option(..., "--out", help="Output .npz (flow, ego_T, boxes, box_T, motion_prob, kept, point_box, dynamic)."),
    pair: Optional[Path] = typer.Option(None, "--pair", help="A pair file or folder instead of SOURCE TARGET."),
    preset: str = typer.Option("argoverse2", "--preset", help="Labeller preset: kitti, argoverse2, nuscenes or fast."),
    frame: str = typer.Option("lidar", "--frame", help="Frame of the input AND output: lidar (z up) or camera (y down, z forward)."),
    points: Optional[int] = typer.Option(None, "--points", min=64, help="Points sampled per scan for the fit (preset default 8192)."),
    iters: Optional[int] = typer.Option(None, "--iters", min=0, help="Maximum optimiser iterations."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the point sampling."),
    threads: int = typer.Option(1, "--threads", min=1, help="torch threads (batch runs use one per process)."),
) -> None:
    """Fit boxes and motions to one pair and write a flow for every row of the source file."""
    from app.estimate import run_estimate

    if frame not in ("lidar", "camera"):
        _fail(f"--frame must be lidar or camera, not {frame!r}")
    if pair is None and (source is None or target is None):
        _fail("give SOURCE and TARGET scans, or --pair FILE")
    if pair is not None and (source is not None or target is not None):
        _fail("give either SOURCE TARGET or --pair, not both")
    try:
        line = run_estimate(
            source=source, target=target, pair=pair, out=out, preset=preset, frame=frame,
            points=points, iters=iters, seed=seed, threads=threads,
        )
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(line)


@app.command()
def formats() -> None:
    """List the scan, pair and sequence formats sfl reads."""
    from app.inspect import formats_table

    typer.echo(formats_table())


@app.command()
def version() -> None:
    """Print the installed sfl version."""
    from importlib.metadata import PackageNotFoundError, version as _version

    try:
        typer.echo(_version("sfl"))
    except PackageNotFoundError:
        typer.echo("unknown (not installed)")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
