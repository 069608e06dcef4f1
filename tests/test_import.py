"""``sfl import``: sequences with gaps, pair files with ground truth, idempotence, changed and corrupt files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app
from app.errors import InvalidArgument
from app.importer import import_source
from app.pair_io import file_checksum
from app.store import PairFilter, Store

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_pairs():
    from sfl_core.synthetic import simulate_pair

    return [simulate_pair("tiny", seed=s).pair for s in (1, 2)]


def _bin(path: Path, points: np.ndarray) -> None:
    np.column_stack([points, np.zeros(len(points), np.float32)]).astype(np.float32).tofile(path)


def _kitti_sequence(root: Path, pairs, numbers=(0, 1, 2, 5, 6)) -> Path:
    velo = root / "velodyne"
    velo.mkdir(parents=True)
    clouds = [pairs[0].pc1, pairs[0].pc2, pairs[1].pc1, pairs[1].pc2, pairs[0].pc1[::2]]
    for n, pts in zip(numbers, clouds):
        _bin(velo / f"{n:06d}.bin", pts)
    return root


def test_sequence_import_pairs_consecutive_frames_and_reports_gaps(tmp_path, tiny_pairs):
    seq = _kitti_sequence(tmp_path / "seq", tiny_pairs)
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, seq, "kitti")
        assert (r.pairs_added, r.frames_added) == (3, 5)
        assert [p["name"] for p in store.pairs.select()] == ["000000-000001", "000001-000002", "000005-000006"]
        assert len(r.skipped) == 1 and "frame 2 has no frame 3" in r.skipped[0]["reason"]
        frame = store.frames.get(store.pairs.select()[0]["frame1_id"])
        assert frame["n_points"] == len(tiny_pairs[0].pc1) and frame["format"] == "kitti"
        assert frame["checksum"] == file_checksum(seq / "velodyne" / "000000.bin")
        assert store.pairs.select()[0]["preset"] == "kitti" and store.pairs.select()[0]["has_gt"] is False

        again = import_source(store, seq, "kitti")
        assert (again.pairs_added, again.pairs_kept, again.frames_added, again.frames_kept) == (0, 3, 0, 5)
        assert store.pairs.count() == 3 and again.pair_ids == r.pair_ids

        limited = import_source(store, seq, "kitti", step=1, limit=1)
        assert limited.pair_ids == r.pair_ids[:1]
        stepped = import_source(store, seq, "kitti", step=2)
        assert stepped.pairs_added == 1 and store.pairs.count() == 4  # 000000-000002 only


def test_a_changed_scan_sends_its_pairs_back_to_new(tmp_path, tiny_pairs):
    seq = _kitti_sequence(tmp_path / "seq", tiny_pairs)
    with Store.create(tmp_path / "p") as store:
        ids = import_source(store, seq, "kitti").pair_ids
        for pid in ids:
            fit = store.fits.begin(pid, job_id=None, preset="kitti")
            store.fits.finish(fit["id"], {"ok": True, "quality": 0.1})
        _bin(seq / "velodyne" / "000001.bin", tiny_pairs[1].pc2)
        r = import_source(store, seq, "kitti")
        assert r.frames_changed == 1 and r.pairs_kept == 3
        status = {p["id"]: (p["status"], p["fit_id"]) for p in store.pairs.select()}
        assert status[ids[0]] == ("new", None) and status[ids[1]] == ("new", None)
        assert status[ids[2]][0] == "labelled"


def test_pairs_folder_with_ground_truth_a_corrupt_file_and_other_files(tmp_path, tiny_pairs):
    from sfl_core.io import save_pair

    src = tmp_path / "pairs"
    src.mkdir()
    save_pair(src / "b_pair.npz", tiny_pairs[1])
    save_pair(src / "a_pair.npz", tiny_pairs[0])
    (src / "c_broken.npz").write_bytes(b"PK\x03\x04 this is not a zip archive")
    (src / "notes.txt").write_text("hello")
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, src, "pairs")
        assert r.pairs_added == 3 and r.frames_added == 6
        rows = store.pairs.select()
        assert [p["name"] for p in rows] == ["a_pair", "b_pair", "c_broken"]
        assert rows[0]["flow_kind"] == "gt" and rows[0]["has_gt"]
        assert store.pairs.get(rows[0]["id"])["pair_format"] == "canonical"
        assert rows[2]["status"] == "failed" and "c_broken.npz" in rows[2]["error"]
        assert r.failed[0]["pair_id"] == rows[2]["id"]
        assert r.skipped == [{"what": "notes.txt", "reason": "not a pair file (pair files are .npz)"}]
        assert store.frames.get(rows[0]["frame2_id"])["n_points"] == len(tiny_pairs[0].pc2)

        again = import_source(store, src, "pairs")
        assert again.pairs_added == 0 and again.pairs_kept == 3 and store.pairs.count() == 3
        save_pair(src / "c_broken.npz", tiny_pairs[0])
        fixed = import_source(store, src, "pairs")
        assert fixed.frames_changed == 2
        assert store.pairs.get(rows[2]["id"])["status"] == "new"

        one = import_source(store, src / "a_pair.npz", "pairs")
        assert one.pair_ids == [rows[0]["id"]]


def test_import_command_json_and_errors(tmp_path, tiny_pairs):
    seq = _kitti_sequence(tmp_path / "seq", tiny_pairs)
    runner.invoke(app, ["init", str(tmp_path / "p")])
    res = runner.invoke(app, ["import", str(tmp_path / "p"), str(seq), "--format", "kitti", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["schema"] == "sfl.import" and r["pairs_added"] == 3 and len(r["skipped"]) == 1
    assert {"frames_added", "frames_kept", "frames_changed", "pairs_kept", "failed", "pair_ids", "seconds"} <= set(r)
    res = runner.invoke(app, ["import", str(tmp_path / "p"), str(seq), "--format", "kitti"])
    assert res.exit_code == 0 and "0 added, 3 already there" in res.output and "skipped 000002" in res.output
    res = runner.invoke(app, ["import", str(tmp_path / "p"), str(seq), "--format", "lidar"])
    assert res.exit_code == 2 and "unknown import format 'lidar'" in res.output
    res = runner.invoke(app, ["import", str(tmp_path / "p"), str(tmp_path / "nope"), "--format", "kitti"])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(app, ["import", str(tmp_path / "q"), str(seq), "--format", "kitti"])
    assert res.exit_code == 2 and "sfl init" in res.output
    with Store.open(tmp_path / "p") as store, pytest.raises(InvalidArgument, match="--step"):
        import_source(store, seq, "kitti", step=0)


@pytest.mark.realdata
def test_real_kitti_sequence_and_derived_pairs(tmp_path, shared_data):
    kitti = shared_data / "kitti-odometry-00"
    with Store.create(tmp_path / "p") as store:
        r = import_source(store, kitti, "kitti")
        assert [p["name"] for p in store.pairs.select()] == ["000094-000095", "000198-000199"]
        assert any("frame 95 has no frame 96" in s["reason"] for s in r.skipped)
        assert store.frames.get(1)["n_points"] == (kitti / "velodyne" / "000094.bin").stat().st_size // 16
        d = import_source(store, kitti / "derived", "pairs")
        assert d.pairs_added == 2 and any(s["what"].endswith(".txt") for s in d.skipped)
        rows = store.pairs.select(PairFilter(ids=d.pair_ids))
        assert {p["flow_kind"] for p in rows} == {"ego-only"} and {p["preset"] for p in rows} == {"kitti"}
