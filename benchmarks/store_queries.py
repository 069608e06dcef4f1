"""``sfl status`` and the pairs listing on a project of 50,000 synthetic pair rows.

The rows are written straight into a fresh project (frames, pairs and one fit per labelled pair,
a mix of statuses, quality and EPE values); no scan is read. Prints the in-process query times
(median of 7; target <= 100 ms) and the whole-command wall times of ``sfl status``, ``sfl pairs``
(one page and the full listing) in a new process (median of 5; target <= 1 s).

    .venv/bin/python benchmarks/store_queries.py [--pairs 50000]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.store import PairFilter, Store, utc_now


def fill(store: Store, n: int, seed: int = 0) -> None:
    """Write ``n`` pairs over ``n + 1`` frames, 80 % of them with a fit, in one transaction."""
    rng = np.random.default_rng(seed)
    now = utc_now()
    status = rng.choice(["new", "labelled", "accepted", "rejected", "failed"], size=n, p=[0.15, 0.55, 0.2, 0.05, 0.05])
    quality = rng.gamma(2.0, 0.03, n)
    epe = np.where(rng.random(n) < 0.5, rng.gamma(2.0, 0.05, n), np.nan)
    with store.write() as db:
        db.execute("INSERT INTO sources (path, format, step, imported_at) VALUES ('/data/drive', 'kitti', 1, ?)", [now])
        db.conn.executemany(
            "INSERT INTO frames (source_id, path, key, name, format, n_points, checksum) VALUES (1, ?, '', ?, 'kitti', 121000, ?)",
            ((f"/data/drive/velodyne/{i:06d}.bin", f"{i:06d}", f"sha256:{i:064x}") for i in range(n + 1)),
        )
        db.conn.executemany(
            "INSERT INTO pairs (id, source_id, frame1_id, frame2_id, name, flow_kind, status, preset, error, "
            "created_at, updated_at) VALUES (?, 1, ?, ?, ?, ?, ?, 'kitti', ?, ?, ?)",
            ((k + 1, k + 1, k + 2, f"{k:06d}-{k + 1:06d}", "gt" if not np.isnan(epe[k]) else "none", status[k],
              "scan file missing" if status[k] == "failed" else None, now, now) for k in range(n)),
        )
        fitted = [k for k in range(n) if status[k] in ("labelled", "accepted", "rejected")]
        db.conn.executemany(
            "INSERT INTO fits (id, pair_id, state, prev_status, preset, path, quality, epe3d, started_at) "
            "VALUES (?, ?, 'ok', 'new', 'kitti', ?, ?, ?, ?)",
            ((k + 1, k + 1, f"fits/{k + 1:06d}/fit_{k + 1:06d}.npz", float(quality[k]),
              None if np.isnan(epe[k]) else float(epe[k]), now) for k in fitted),
        )
        db.execute("UPDATE pairs SET fit_id = id, quality = (SELECT quality FROM fits WHERE fits.id = pairs.id), "
                   "epe3d = (SELECT epe3d FROM fits WHERE fits.id = pairs.id) WHERE status IN ('labelled', 'accepted', 'rejected')")
    store.db.execute("ANALYZE")


def timed(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=50_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "big"
        with Store.create(root) as store:
            t = time.perf_counter()
            fill(store, args.pairs)
            print(f"{args.pairs} synthetic pair rows written in {time.perf_counter() - t:.1f} s")
            print("in-process query times (median of 7):")
            for name, fn in (
                ("summary() = sfl status", store.summary),
                ("pairs.status_counts()", store.pairs.status_counts),
                ("pairs.select(limit=50, sort=quality desc)", lambda: store.pairs.select(limit=50, sort="quality", descending=True)),
                ("pairs.select(status=labelled, limit=50, offset=20000)", lambda: store.pairs.select(PairFilter(status="labelled"), limit=50, offset=20000)),
                ("pairs.count(status=labelled)", lambda: store.pairs.count(PairFilter(status="labelled"))),
                ("pairs.next_to_review()", store.pairs.next_to_review),
                ("pairs.select() all rows", store.pairs.select),
                ("pairs.select(sort=epe desc) all rows", lambda: store.pairs.select(sort="epe", descending=True)),
            ):
                print(f"  {name:<54} {timed(fn, 7) * 1000:8.1f} ms")
        print("whole commands in a new process (median of 5):")
        for argv in (["status", str(root)], ["status", str(root), "--json"],
                     ["pairs", str(root), "--sort", "quality", "--desc", "--limit", "50"],
                     ["pairs", str(root), "--json"], ["pairs", str(root)]):
            cmd = [sys.executable, "-m", "app.cli", *argv]

            def run():
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)

            print(f"  sfl {' '.join(a if a != str(root) else 'BIG' for a in argv):<48} {timed(run, 5):6.2f} s")


if __name__ == "__main__":
    main()
