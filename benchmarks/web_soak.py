"""Soak: concurrent reviewers, a label run and exports against one project, then the store checked.

A project of synthetic ``tiny`` pairs (half labelled with oracle fits, half pending) is served by
the web tool (its access token, one uvicorn worker, labelling in a process pool). For
``--minutes``, ``--reviewers`` threads each loop like a reviewer: the next pair to review, that
pair, a decision (accept or reject) naming the fit it saw, now and then the box list. Meanwhile a
label run starts on the pending pairs and two exports start, at a third and two thirds of the run.
At the end: ``PRAGMA integrity_check``, every acknowledged review in the store, the jobs' final
states, and the figures (requests, latency p50 / p95 / max, answers by status; 409 is the
expected answer for a pair that changed or is being labelled).

    .venv/bin/python benchmarks/web_soak.py [--minutes 10] [--reviewers 8] [--pairs 40]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
from web_common import TOKEN, served


def _call(base: str, method: str, path: str, body: dict | None = None) -> tuple[int, dict, float]:
    req = urllib.request.Request(base + path, method=method, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=60) as res:
            out = json.loads(res.read() or b"{}")
            return res.status, out, time.perf_counter() - t
    except urllib.error.HTTPError as exc:
        try:
            out = json.loads(exc.read() or b"{}")
        except ValueError:
            out = {}
        return exc.code, out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--reviewers", type=int, default=8)
    ap.add_argument("--pairs", type=int, default=40)
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from web_helpers import make_project

    from app.store import Store
    from app.web.main import create_app
    from app.web.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        projects = Path(tmp) / "projects"
        t = time.perf_counter()
        root = make_project(projects, "soak", n_pairs=args.pairs, labelled=args.pairs // 2)
        print(f"project of {args.pairs} pairs ({args.pairs // 2} labelled) built in {time.perf_counter() - t:.1f} s")
        app = create_app(Settings(projects_dir=projects, viser_port=0, token=TOKEN, label_workers=1))
        with served(app) as base:
            stop = time.monotonic() + 60.0 * args.minutes
            lock = threading.Lock()
            latencies: list[float] = []
            statuses: Counter = Counter()
            acknowledged: list[int] = []

            def record(status: int, seconds: float) -> None:
                with lock:
                    latencies.append(seconds)
                    statuses[status] += 1

            def reviewer(k: int) -> None:
                rng = random.Random(k)
                while time.monotonic() < stop:
                    status, nxt, dt = _call(base, "GET", "/api/projects/soak/pairs/next")
                    record(status, dt)
                    pid = (nxt.get("pair") or {}).get("id") or rng.randint(1, args.pairs)
                    status, pair, dt = _call(base, "GET", f"/api/projects/soak/pairs/{pid}")
                    record(status, dt)
                    if rng.random() < 0.2:
                        record(*_call(base, "GET", f"/api/projects/soak/pairs/{pid}/boxes")[::2])
                    body = {"decision": rng.choice(["accept", "reject"]), "reviewer": f"soak{k}",
                            "fit_id": pair.get("fit_id")}
                    status, out, dt = _call(base, "POST", f"/api/projects/soak/pairs/{pid}/reviews", body)
                    record(status, dt)
                    if status == 201:
                        with lock:
                            acknowledged.append(int(out["review"]["id"]))

            threads = [threading.Thread(target=reviewer, args=(k,), daemon=True) for k in range(args.reviewers)]
            t0 = time.monotonic()
            for th in threads:
                th.start()
            jobs = []
            status, job, _ = _call(base, "POST", "/api/projects/soak/jobs/label", {})
            jobs.append(("label", status, job.get("id")))
            for k, at in enumerate((1 / 3, 2 / 3)):
                while time.monotonic() < t0 + at * 60.0 * args.minutes:
                    time.sleep(0.5)
                status, job, _ = _call(base, "POST", "/api/projects/soak/exports",
                                       {"name": f"soak{k}", "approved_only": False, "points": 2048})
                jobs.append((f"export {k}", status, job.get("id")))
            for th in threads:
                th.join()
            wall = time.monotonic() - t0
            finals = []
            for name, status, job_id in jobs:
                state = None
                deadline = time.monotonic() + 300
                while job_id is not None and time.monotonic() < deadline:
                    state = _call(base, "GET", f"/api/projects/soak/jobs/{job_id}")[1].get("state")
                    if state != "running":
                        break
                    time.sleep(1.0)
                finals.append(f"{name}: {status} -> {state}")
        with Store.open(root) as store:
            integrity = store.integrity_check()
            kept = {r["id"] for r in store.reviews.select()}
            reviews = store.reviews.select()
    lat = 1000 * np.array(latencies)
    missing = [i for i in acknowledged if i not in kept]
    order_ok = [r["created_at"] for r in reviews] == sorted((r["created_at"] for r in reviews), reverse=True)
    n = sum(statuses.values())
    print(f"{args.reviewers} reviewers for {wall / 60:.1f} min, a label run and two exports:")
    print(f"  requests {n} ({n / wall:.1f}/s); latency p50 {np.percentile(lat, 50):.0f} ms, p95 "
          f"{np.percentile(lat, 95):.0f} ms, max {lat.max():.0f} ms")
    print(f"  answers by status: {dict(sorted(statuses.items()))}; server errors (5xx): "
          f"{sum(v for k, v in statuses.items() if k >= 500)}")
    print(f"  reviews acknowledged {len(acknowledged)}, missing from the store {len(missing)}; id order = time order: "
          f"{order_ok}; integrity_check: {integrity}")
    print("  jobs: " + "; ".join(finals))


if __name__ == "__main__":
    main()
