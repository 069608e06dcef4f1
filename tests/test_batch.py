"""``sfl label``: the per-pair task, failures, disk full, process pool, Dask, kill -9 and resume."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.batch import label_project
from app.cli import app
from app.errors import DiskFullError, InvalidArgument, ProjectBusy
from app.importer import import_source
from app.labelling import LabelTask, label_pair
from app.store import PairFilter, Store

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def pair_dir(tmp_path_factory):
    """Four tiny synthetic pairs with exact ground truth, as canonical pair files."""
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    root = tmp_path_factory.mktemp("pairs")
    for k, seed in enumerate((1, 2, 3, 5)):
        save_pair(root / f"pair_{k:03d}.npz", simulate_pair("tiny", seed=seed).pair)
    return root


def _project(tmp_path, pair_dir, n: int = 2, name: str = "p") -> Store:
    store = Store.create(tmp_path / name)
    import_source(store, pair_dir, "pairs", preset="fast", limit=n)
    return store


def _kitti_frames(root: Path, pair) -> Path:
    velo = root / "velodyne"
    velo.mkdir(parents=True)
    for name, pts in (("000010.bin", pair.pc1), ("000011.bin", pair.pc2)):
        np.column_stack([pts, np.zeros(len(pts), np.float32)]).astype(np.float32).tofile(velo / name)
    return root


def test_labelling_records_quality_epe_and_fit_files(tmp_path, pair_dir):
    from sfl_core.io import load_pair
    from sfl_core.labeller.fit import load_fit
    from sfl_core.metrics import BucketTable, bucketed_epe, evaluation_mask, mean_dynamic, scene_flow_metrics
    from sfl_core.quality import label_quality

    store = _project(tmp_path, pair_dir, n=2)
    seq_pair = load_pair(pair_dir / "pair_002.npz")
    import_source(store, _kitti_frames(tmp_path / "seq", seq_pair), "kitti", preset="fast")
    events = []
    report = label_project(store, engine="inline", on_progress=events.append)
    assert (report.total, report.done, report.failed, report.state) == (3, 3, 0, "done")
    assert events[0]["pair_id"] is None and events[-1]["done"] == 3 and len(events) == 5
    # One rate: the last event carries the run's own clock, the one the summary's pairs/s uses.
    assert events[-1]["elapsed"] == report.seconds and events[-1]["pair_id"] is None
    assert all(e["seconds"] > 0 for e in events[1:4]) and [e["elapsed"] for e in events] == sorted(e["elapsed"] for e in events)

    rows = store.pairs.select()
    assert [r["status"] for r in rows] == ["labelled"] * 3
    gt_row, frames_row = rows[0], rows[2]
    fit = store.fits.get(gt_row["fit_id"])
    fit_file = store.project_file(fit["path"])
    assert fit_file.is_file() and fit_file.with_suffix(".json").is_file()
    saved = load_fit(fit_file)
    pair = load_pair(pair_dir / "pair_000.npz")
    with np.load(store.project_file(fit["ground_path"])) as z:
        ground1 = z["ground1"]
    q = label_quality(pair.pc1, saved, pair.pc2, ground=ground1)
    assert fit["quality"] == pytest.approx(q.quality) and gt_row["quality"] == pytest.approx(q.quality)
    m = scene_flow_metrics(saved.flow, pair.flow, mask=evaluation_mask(pair.pc1, ground=pair.ground1),
                           dynamic=pair.dynamic, classes=pair.classes, ego_flow=pair.ego_flow)
    assert gt_row["epe3d"] == pytest.approx(m["epe3d"]) and fit["metrics"]["epe_threeway"] == pytest.approx(m["epe_threeway"])
    assert gt_row["mdyn"] == pytest.approx(m["mdyn"]) and fit["mdyn"] == gt_row["mdyn"] and 0 <= m["mdyn"] < 2
    # The project's challenge metric pools the two pairs with ground truth point by point.
    pooled = BucketTable.empty()
    for row, name in ((rows[0], "pair_000"), (rows[1], "pair_001")):
        p = load_pair(pair_dir / f"{name}.npz")
        f = load_fit(store.project_file(store.fits.get(row["fit_id"])["path"]))
        pooled = pooled + bucketed_epe(f.flow, p.flow, p.classes, ego_flow=p.ego_flow,
                                       mask=evaluation_mask(p.pc1, ground=p.ground1))
    summary = store.summary()
    assert summary["challenge"]["pairs"] == 2 and summary["mdyn"] == pytest.approx(mean_dynamic(pooled))
    assert summary["challenge"]["classes"]["CAR"]["dynamic"] == pytest.approx(pooled.scores()["CAR"][1], nan_ok=True)
    assert gt_row["epe3d"] < 0.5  # the fit explains the synthetic scene
    assert frames_row["has_gt"] is False and frames_row["epe3d"] is None and frames_row["quality"] is not None
    assert fit["state"] == "ok" and fit["config"]["optimize"]["iterations"] == 60 and fit["worker"]

    again = label_project(store, engine="inline")
    assert again.total == 0 and store.summary()["fits"] == 3

    before = {r["id"]: r["fit_id"] for r in rows}
    redo = label_project(store, engine="inline", pair_ids=[rows[1]["id"]], redo=True)
    assert redo.done == 1
    after = {r["id"]: r["fit_id"] for r in store.pairs.select()}
    assert after[rows[1]["id"]] != before[rows[1]["id"]]
    assert after[rows[0]["id"]] == before[rows[0]["id"]] and after[rows[2]["id"]] == before[rows[2]["id"]]
    assert len(store.fits.select(rows[1]["id"])) == 2


def test_the_task_is_idempotent(tmp_path, pair_dir):
    store = _project(tmp_path, pair_dir, n=1)
    pid = store.pairs.ids()[0]
    fit = store.fits.begin(pid, job_id=None, preset="fast")
    task = LabelTask(source=store.pairs.source(pid), fit_id=fit["id"], preset="fast",
                     fit_path=str(store.project_file(fit["path"])), ground_path=str(store.project_file(fit["ground_path"])))
    first = label_pair(task)
    files = sorted(p.name for p in store.project_file(fit["path"]).parent.iterdir())
    with np.load(task.fit_path) as z:
        flow = z["flow"]
    second = label_pair(task)
    assert first.ok and second.ok
    assert sorted(p.name for p in store.project_file(fit["path"]).parent.iterdir()) == files
    assert files == ["fit_000001.ground.npz", "fit_000001.json", "fit_000001.npz"]
    with np.load(task.fit_path) as z:
        np.testing.assert_array_equal(z["flow"], flow)
    assert second.quality == pytest.approx(first.quality)


def test_failures_are_recorded_and_the_batch_goes_on(tmp_path, pair_dir):
    from sfl_core.io import load_pair

    pair = load_pair(pair_dir / "pair_000.npz")
    seq = _kitti_frames(tmp_path / "seq", pair)
    velo = seq / "velodyne"
    for n in (12, 13):
        (velo / f"0000{n}.bin").write_bytes(b"\x00" * 10)  # 10 bytes: not whole KITTI records
    store = Store.create(tmp_path / "p")
    import_source(store, seq, "kitti", preset="fast")
    import_source(store, pair_dir, "pairs", preset="fast", limit=1)
    names = {r["name"]: r["id"] for r in store.pairs.select()}
    os.remove(velo / "000011.bin")  # 000010-000011 loses a scan; 000011-000012 too
    report = label_project(store, engine="inline")
    assert (report.total, report.done, report.failed) == (4, 1, 3)
    errors = {r["name"]: r["error"] for r in store.pairs.select(PairFilter(status="failed"))}
    assert "000011.bin is missing" in errors["000010-000011"]
    assert "000012.bin" in errors["000012-000013"] and "Traceback" not in errors["000012-000013"]
    assert store.pairs.get(names["pair_000"])["status"] == "labelled"
    s = store.summary()
    assert s["failed"] == 3 and {f["pair_id"] for f in s["failures"]} == {names[n] for n in errors}
    fit = store.fits.get(store.fits.select(names["000012-000013"])[0]["id"])
    assert fit["state"] == "failed" and fit["error_detail"]


def test_disk_full_and_permission_errors_stop_the_run_and_put_pairs_back(tmp_path, pair_dir, monkeypatch):
    import app.labelling as labelling

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(labelling, "write_fit_files", full)
    store = _project(tmp_path, pair_dir, n=3)
    with pytest.raises(DiskFullError, match="disk full while writing the fit"):
        label_project(store, engine="inline")
    assert store.pairs.status_counts()["new"] == 3 and store.pairs.status_counts()["failed"] == 0
    assert store.jobs.select()[0]["state"] == "failed"
    assert {f["state"] for pid in store.pairs.ids() for f in store.fits.select(pid)} <= {"interrupted"}

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(labelling, "write_fit_files", denied)
    res = runner.invoke(app, ["label", str(store.root), "--engine", "inline", "--pairs", "1"])
    assert res.exit_code == 1 and "permission denied writing" in res.output and "Traceback" not in res.output
    assert store.pairs.status_counts()["new"] == 3


def test_a_second_run_is_refused_while_the_first_is_alive(tmp_path, pair_dir):
    store = _project(tmp_path, pair_dir, n=1)
    store.jobs.start("label", {})
    with pytest.raises(ProjectBusy):
        label_project(store, engine="inline")
    res = runner.invoke(app, ["label", str(store.root), "--engine", "inline"])
    assert res.exit_code == 1 and "already running a label job" in res.output


def test_process_pool_with_two_workers(tmp_path, pair_dir):
    store = _project(tmp_path, pair_dir, n=3)
    res = runner.invoke(app, ["label", str(store.root), "-j", "2", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["schema"] == "sfl.label" and r["done"] == 3 and r["failed"] == 0 and r["workers"] == 2
    assert r["engine"] == "process" and r["pairs_per_s"] > 0
    pids = {store.fits.get(p["fit_id"])["worker"].split(":")[1] for p in store.pairs.select()}
    assert str(os.getpid()) not in pids


def test_dask_local_cluster_with_two_workers(tmp_path, pair_dir):
    distributed = pytest.importorskip("distributed")
    store = _project(tmp_path, pair_dir, n=3)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        res = runner.invoke(app, ["label", str(store.root), "--engine", "dask", "--scheduler",
                                  cluster.scheduler_address, "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["engine"] == "dask" and r["workers"] == 2 and r["done"] == 3
    assert store.pairs.status_counts()["labelled"] == 3
    res = runner.invoke(app, ["label", str(store.root), "--scheduler", "tcp://127.0.0.1:1"])
    assert res.exit_code == 2 and "--scheduler needs --engine dask" in res.output


def test_kill_9_mid_batch_loses_only_pairs_in_flight(tmp_path, pair_dir):
    store = _project(tmp_path, pair_dir, n=4)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "label", str(store.root), "-j", "1", "--json"],
        cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 90
    try:
        while store.pairs.status_counts()["labelled"] < 1:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the labelling subprocess made no progress"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker process
        proc.wait()
    assert store.integrity_check() == "ok"
    counts = store.pairs.status_counts()
    assert 1 <= counts["labelled"] < 4, counts
    done_before = {p["id"]: p["fit_id"] for p in store.pairs.select(PairFilter(status="labelled"))}
    assert counts["labelling"] >= 1  # the pairs in flight when the driver died

    report = label_project(store, engine="inline")
    assert report.total == 4 - len(done_before) and report.done == report.total
    after = {p["id"]: p["fit_id"] for p in store.pairs.select()}
    assert all(after[i] == f for i, f in done_before.items())  # finished pairs were not redone
    assert store.pairs.status_counts()["labelled"] == 4
    jobs = store.jobs.select()
    assert jobs[-1]["state"] == "interrupted" and jobs[0]["state"] == "done"
    assert store.integrity_check() == "ok"


def test_limit_labels_the_first_n_and_leaves_the_rest_for_later(tmp_path, pair_dir):
    store = _project(tmp_path, pair_dir, n=3)
    res = runner.invoke(app, ["label", str(store.root), "--engine", "inline", "--limit", "2"])
    assert res.exit_code == 0 and "labelled 2 of 2 pairs" in res.output and "1 left for a later run" in res.output
    assert store.pairs.status_counts()["labelled"] == 2 and store.pairs.get(3)["status"] == "new"
    report = label_project(store, engine="inline", limit=5)
    assert report.total == 1 and report.left == 0 and store.pairs.status_counts()["labelled"] == 3
    with pytest.raises(InvalidArgument, match="--limit"):
        label_project(store, engine="inline", limit=0)
    import shutil

    long_dir = tmp_path / "long"
    long_dir.mkdir()
    long_name = "drive_2026_12_17_rear_left_lidar_sweep_000123_to_000124"
    shutil.copy(sorted(pair_dir.glob("*.npz"))[3], long_dir / f"{long_name}.npz")  # not imported yet
    import_source(store, long_dir, "pairs", preset="fast")
    res = runner.invoke(app, ["pairs", str(store.root)])
    assert res.exit_code == 0 and long_name in res.output  # names are never cut
