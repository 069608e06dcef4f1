"""Labelling throughput of ``sfl label`` on the same pairs: -j 1 vs -j 2 process pools, and a Dask
LocalCluster of 2 single-threaded worker processes (overhead per pair vs the pool).

Each run labels a fresh copy of one imported project (synthetic pairs, ``--scene`` preset, labeller
``--preset``), so every run does the same work. Wall times include starting the workers (each
imports torch); the Dask cluster is started before its clock starts and reported apart.

    .venv/bin/python benchmarks/store_label_throughput.py [--pairs 8] [--scene default] [--preset argoverse2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from app.batch import label_project
from app.importer import import_source
from app.store import Store


def synthetic_project(root: Path, src: Path, n_pairs: int, scene: str, preset: str) -> Store:
    """A new project at ``root`` with ``n_pairs`` synthetic pairs (written to ``src``) imported; open."""
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    src.mkdir(parents=True)
    for k in range(n_pairs):
        save_pair(src / f"pair_{k:03d}.npz", simulate_pair(scene, seed=k).pair)
    store = Store.create(root)
    import_source(store, src, "pairs", preset=preset)
    return store


def run(template: Path, dest: Path, preset: str, **kwargs) -> tuple[float, dict]:
    shutil.copytree(template, dest)
    with Store.open(dest) as store:
        t = time.perf_counter()
        report = label_project(store, preset=preset, **kwargs)
        wall = time.perf_counter() - t
        fits = [store.fits.get(p["fit_id"]) for p in store.pairs.select() if p["fit_id"]]
    assert report.done + report.failed == report.total, report
    task_s = sum(f["seconds"] or 0.0 for f in fits)
    return wall, {"done": report.done, "failed": report.failed, "task_s": task_s, "workers": report.workers}


def _spin(n: int) -> float:
    t = time.perf_counter()
    s = 0
    for i in range(n):
        s += i
    return time.perf_counter() - t


def machine_scaling(n: int = 20_000_000) -> float:
    """How much faster two processes finish two equal CPU-bound loops than one process does
    (2.0 on two real cores; about 1.0 where the two vCPUs share one core)."""
    import multiprocessing

    one = _spin(n)
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        t = time.perf_counter()
        pool.map(_spin, [n, n])
        two = time.perf_counter() - t
    return 2 * one / two


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--scene", default="default")
    ap.add_argument("--preset", default="argoverse2")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthetic_project(tmp / "template", tmp / "src", args.pairs, args.scene, args.preset).close()

        results = {}
        for j in (1, 2):
            results[f"process -j {j}"] = run(tmp / "template", tmp / f"pool{j}", args.preset, workers=j)

        from distributed import Client, LocalCluster

        t = time.perf_counter()
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
        start_s = time.perf_counter() - t
        try:
            results["dask LocalCluster 2 workers"] = run(tmp / "template", tmp / "dask", args.preset,
                                                         engine="dask", scheduler=client)
        finally:
            client.close()
            cluster.close()

    n = args.pairs
    print(f"machine: {os.cpu_count()} CPUs; two CPU-bound processes run {machine_scaling():.2f}x as fast as one")
    print(f"labelling {n} synthetic '{args.scene}' pairs with preset {args.preset!r} (one torch thread per worker)")
    for name, (wall, info) in results.items():
        print(f"  {name:<28} {wall:6.1f} s wall, {n / wall:5.2f} pairs/s, {info['task_s'] / n:5.2f} s per task, "
              f"{info['done']} done / {info['failed']} failed")
    w1, w2 = results["process -j 1"][0], results["process -j 2"][0]
    wd = results["dask LocalCluster 2 workers"][0]
    print(f"  speed-up -j 2 / -j 1: {w1 / w2:.2f}x")
    print(f"  Dask vs process pool (-j 2): {(wd - w2) / n * 1000:+.0f} ms per pair "
          f"(cluster start {start_s:.1f} s, not included)")


if __name__ == "__main__":
    main()
