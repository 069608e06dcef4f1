"""The built-in demo: a project of synthetic scan pairs with exact ground truth, auto-labelled.

``sfl demo`` calls :func:`run_demo`, which writes the pairs with :func:`write_demo_pairs` into the
project's ``data/`` folder, imports them and labels them. Each pair is a canonical pair file (see
``sfl_core.io.save_pair``) produced by the synthetic LiDAR generator, deterministic by seed, so the
demo is the same on every machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)


def demo_pair_path(out: Path, k: int) -> Path:
    """Path of demo pair ``k`` inside ``out``."""
    return Path(out) / f"pair_{k:03d}.npz"


def write_demo_pairs(
    out: str | Path,
    *,
    n_pairs: int = 5,
    preset: str = "default",
    seed: int = 0,
    force: bool = False,
    show_progress: bool = True,
) -> str:
    """Write ``n_pairs`` synthetic pairs into ``out`` and return a printable summary.

    Pair k is simulated with ``seed + k``. Files that already exist are kept (and reported as
    such) unless ``force`` is set, so running the demo twice does no work the second time.
    A ``manifest.json`` records the preset, the seeds and what each pair holds.
    """
    from sfl_core.io import load_pair, save_pair
    from sfl_core.synthetic import SCENE_PRESETS, simulate_pair

    if preset not in SCENE_PRESETS:
        raise ValueError(f"unknown scene preset {preset!r}; choose one of {', '.join(sorted(SCENE_PRESETS))}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    rows = []
    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]demo pairs"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        disable=not show_progress, transient=True,
    ) as progress:
        task = progress.add_task("demo", total=n_pairs)
        for k in range(n_pairs):
            path = demo_pair_path(out, k)
            if path.exists() and not force:
                pair = load_pair(path)
                status = "kept"
                n_moving = int(len(set(pair.instances[pair.dynamic].tolist()))) if pair.dynamic is not None else 0
            else:
                sim = simulate_pair(preset, seed=seed + k)
                pair = sim.pair
                tmp = path.with_name(path.name + ".tmp.npz")
                save_pair(tmp, pair)
                tmp.replace(path)
                status = "written"
                n_moving = int(sim.moving.sum())
            dyn = int(pair.dynamic.sum()) if pair.dynamic is not None else 0
            rows.append({
                "file": path.name, "seed": seed + k, "status": status,
                "points1": int(pair.pc1.shape[0]), "points2": int(pair.pc2.shape[0]),
                "dynamic_points": dyn, "moving_objects": n_moving,
                "ego_translation_m": float(((pair.ego_T[:3, 3] ** 2).sum()) ** 0.5) if pair.ego_T is not None else None,
            })
            progress.advance(task)
    manifest = {"generator": "sfl_core.synthetic", "preset": preset, "first_seed": seed, "pairs": rows}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))

    lines = [f"demo data in {out.resolve()} ({preset} preset, {n_pairs} pairs, {time.perf_counter() - t0:.1f} s)"]
    lines.append(f"{'file':<14}{'seed':>5}{'points1':>9}{'points2':>9}{'dynamic':>9}{'movers':>8}{'ego m':>7}  status")
    for r in rows:
        ego = f"{r['ego_translation_m']:.2f}" if r["ego_translation_m"] is not None else "-"
        lines.append(
            f"{r['file']:<14}{r['seed']:>5}{r['points1']:>9}{r['points2']:>9}{r['dynamic_points']:>9}"
            f"{r['moving_objects']:>8}{ego:>7}  {r['status']}"
        )
    lines.append("each file is a canonical pair (pc1, pc2, flow = exact ground truth incl. ego motion, "
                 "ground/dynamic masks, classes, ego_T); read it with `sfl inspect FILE`.")
    return "\n".join(lines)


def run_demo(
    project: str | Path,
    *,
    n_pairs: int = 5,
    preset: str = "default",
    seed: int = 0,
    label_preset: str | None = None,
    workers: int = 2,
    force: bool = False,
    show_progress: bool = True,
) -> str:
    """Create (or bring up to date) the demo project and return a printable summary.

    The synthetic pairs are written to ``PROJECT/data`` (:func:`write_demo_pairs`), imported with
    the ``pairs`` format and labelled with ``label_preset`` (default: the preset the importer records,
    :func:`sfl_core.io.preset_for`: ``kitti`` for sfl's sensor-frame pairs) behind a progress bar. Everything is
    idempotent: a second run finds the files, the pairs and the fits in place and does no work.
    """
    from app.batch import label_project
    from app.importer import import_source
    from app.labelling import check_preset
    from app.progress import progress_bar
    from app.store import PairFilter, Store
    from sfl_core.synthetic import SCENE_PRESETS

    if preset not in SCENE_PRESETS:
        raise ValueError(f"unknown scene preset {preset!r}; choose one of {', '.join(sorted(SCENE_PRESETS))}")
    if label_preset is not None:
        check_preset(label_preset)
    root = Path(project)
    with Store.create(root, exist_ok=True) as store:
        data_summary = write_demo_pairs(root / "data", n_pairs=n_pairs, preset=preset, seed=seed, force=force,
                                        show_progress=show_progress)
        imported = import_source(store, root / "data", "pairs", preset=label_preset, limit=None)
        with progress_bar("label", enabled=show_progress) as bar:
            report = label_project(store, preset=label_preset, workers=workers, on_progress=bar)
        summary = store.summary()
        rows = store.pairs.select(PairFilter(ids=imported.pair_ids))
    path = summary["path"]
    lines = [data_summary.splitlines()[0].replace("demo data in", "demo pairs in"),
             f"demo project in {path}: {summary['pairs']} pairs, "
             + ", ".join(f"{k} {v}" for k, v in summary["counts"].items() if v),
             f"this run: {imported.pairs_added} pairs imported, {report.done} labelled, {report.failed} failed"
             + (f" in {report.seconds:.1f} s" if report.total else " (nothing to do)")]
    lines.append(f"{'id':>4}  {'name':<10} {'status':<10} {'quality m':>10} {'EPE3D m':>8}")
    for r in rows:
        q = "-" if r["quality"] is None else f"{r['quality']:.3f}"
        e = "-" if r["epe3d"] is None else f"{r['epe3d']:.3f}"
        lines.append(f"{r['id']:>4}  {r['name']:<10} {r['status']:<10} {q:>10} {e:>8}")
    lines.append(f"next: sfl status {root} | sfl pairs {root} --sort quality --desc | "
                 f"sfl review {root} 1 accept | sfl export {root} OUT")
    return "\n".join(lines)
