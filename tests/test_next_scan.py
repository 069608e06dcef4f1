"""Slow movers found against the scan after the pair (sfl_core.labeller.next_scan), and the
synthetic scenes' third scan that measures them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import sfl_core.labeller.next_scan as next_scan
from sfl_core.labeller.config import resolve_labeller_config
from sfl_core.labeller.movers import Movers
from sfl_core.types import Scan, ScanPair


def _box_surface(rng, centre, size, n):
    """``n`` points on the four sides of an upright box, (n,3) float32."""
    l, w, h = size
    side = rng.integers(0, 4, n)
    u, z = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, h, n)
    x = np.where(side < 2, u * l, np.where(side == 2, l / 2, -l / 2))
    y = np.where(side >= 2, u * w, np.where(side == 0, w / 2, -w / 2))
    return (np.column_stack([x, y, z]) + [centre[0], centre[1], -1.7]).astype(np.float32)


def _scene(rng, shift):
    """A scan of a street (ground, two walls, a few posts) and a 0.6 m object at (8, 2) moved by ``shift`` (x, m)."""
    ground = np.column_stack([rng.uniform(-30, 30, 20000), rng.uniform(-12, 12, 20000), np.full(20000, -1.7)])
    walls = np.concatenate([_box_surface(rng, (0, y), (60, 0.3, 4), 8000) for y in (-12, 12)])
    posts = np.concatenate([_box_surface(rng, (x, -6), (0.3, 0.3, 3), 300) for x in range(-25, 26, 5)])
    obj = _box_surface(rng, (8 + shift, 2), (0.6, 0.6, 1.7), 400)
    pts = np.concatenate([ground.astype(np.float32), walls, posts, obj])
    return pts, np.arange(len(pts) - 400, len(pts))


def _run(monkeypatch, *, pair_step, found_motion, size=(0.6, 0.6, 1.7)):
    """next_scan_movers on a pair whose object moved ``pair_step`` (m) when the movers pass
    against the next scan reports it moving by ``found_motion`` over the two intervals."""
    rng = np.random.default_rng(5)
    pc1, rows = _scene(rng, 0.0)
    pc2, _ = _scene(rng, pair_step)
    pc3, _ = _scene(rng, 2 * pair_step)
    box = np.array([8.0, 2.0, -0.85, *size, 0.0])

    def found(*args, **kwargs):
        return Movers(box[None], np.array([found_motion]), (rows,), np.array([0.05]))

    monkeypatch.setattr(next_scan, "find_movers", found)
    cfg = resolve_labeller_config("kitti")
    pair = ScanPair(pc1=pc1, pc2=pc2)
    ground1 = pc1[:, 2] <= -1.65
    free = ~ground1
    out = next_scan.next_scan_movers(pair, Scan(points=pc3, valid=np.ones(len(pc3), bool)), cfg, ego_T=np.eye(4),
                                     free=free, static=free, ground1=ground1, points2=pc2[pc2[:, 2] > -1.65])
    return out


def test_a_mover_the_pair_agrees_with_is_kept_at_half_its_motion(monkeypatch):
    out = _run(monkeypatch, pair_step=0.1, found_motion=[0.0, 0.2, 0.0])
    assert out.report["found"] == 1 and out.report["kept"] == 1
    assert out.n == 1 and np.allclose(out.motion[0], [0.0, 0.1, 0.0])
    assert np.abs(out.ego_T[:2, 3]).max() < 0.02  # the ego stands (x-y: the walls have no tops to fix z)


def test_a_mover_the_pair_contradicts_is_not_kept(monkeypatch):
    # The object stands in the pair; the next scan's pass says it moved 0.3 m: half of that puts
    # it 0.15 m off its rows in the target.
    out = _run(monkeypatch, pair_step=0.0, found_motion=[0.0, 0.3, 0.0])
    assert out.n == 0 and out.report["contradicted"] == 1


def test_an_object_longer_than_max_length_is_not_taken_from_the_next_scan(monkeypatch):
    out = _run(monkeypatch, pair_step=0.1, found_motion=[0.0, 0.2, 0.0], size=(2.0, 0.6, 1.7))
    assert out.n == 0 and out.report["too_long"] == 1


def test_the_step_is_skipped_when_disabled(monkeypatch):
    cfg = resolve_labeller_config("kitti")
    off = dataclasses.replace(cfg, next_scan=dataclasses.replace(cfg.next_scan, enabled=False))
    pc = np.zeros((20, 3), np.float32)
    out = next_scan.next_scan_movers(ScanPair(pc1=pc, pc2=pc), Scan(points=pc, valid=np.ones(20, bool)), off,
                                     ego_T=np.eye(4), free=np.ones(20, bool), static=np.ones(20, bool),
                                     ground1=np.zeros(20, bool), points2=pc)
    assert out.n == 0 and "disabled" in out.report["skipped"]


def test_the_synthetic_next_scan_continues_the_scene():
    from sfl_core.synthetic import simulate_pair

    sim = simulate_pair("tiny", seed=3)
    lay = sim.layout
    nxt = sim.next_scan()
    assert nxt.timestamp == pytest.approx(2 * sim.config.dt) and nxt.valid.all()
    # Its rows lie on the scene's surfaces one interval after scan 2, not on scan 2's.
    d3 = sim.surface_distance(nxt.points, time=3)
    assert np.median(d3) < 0.02
    # Ego and objects keep their speed: scan 3's pose is one more step of the same size.
    step12 = np.linalg.norm(lay.pose2[:3, 3] - lay.pose1[:3, 3])
    step23 = np.linalg.norm(lay.pose3[:3, 3] - lay.pose2[:3, 3])
    assert step23 == pytest.approx(step12, rel=1e-6) and np.allclose(lay.pose(3), lay.pose3)
    moving = np.flatnonzero(lay.moving)
    if len(moving):
        a = np.linalg.norm(lay.boxes2[moving, :2] - lay.boxes1[moving, :2], axis=1)
        b = np.linalg.norm(lay.boxes3[moving, :2] - lay.boxes2[moving, :2], axis=1)
        assert np.allclose(a, b, rtol=1e-6)
    with pytest.raises(ValueError, match="time must be"):
        lay.pose(4)
    # Deterministic, and scan 2 is unchanged by its existence.
    assert np.array_equal(sim.next_scan().points, nxt.points)
    assert np.array_equal(simulate_pair("tiny", seed=3).pair.pc2, sim.pair.pc2)


@pytest.mark.slow
def test_a_slow_pedestrian_beside_the_sensor_is_found_with_the_next_scan(monkeypatch):
    import torch

    import sfl_core.labeller.movers as movers
    from sfl_core.pipeline import estimate
    from sfl_core.synthetic import simulate_pair

    screened = []  # the longest side of each pass's candidate rectangles
    screen = movers._screen

    def spy(points1, objects, rects, *args, **kwargs):
        screened.append(max(max(r[3], r[4]) for r in rects))
        return screen(points1, objects, rects, *args, **kwargs)

    monkeypatch.setattr(movers, "_screen", spy)

    torch.set_num_threads(1)
    cfg = resolve_labeller_config("kitti")
    # Urban seed 6, pedestrian 13: 2.4k rows 2.8 m from the sensor walking 0.089 m per scan, mostly
    # across the ray; the pair alone leaves it standing (its step hides in the tangential slack).
    sim = simulate_pair("urban", seed=6)
    assert sim.object_classes[13] == 16 and sim.moving[13]
    rows = (sim.pair.instances == 13) & ~sim.pair.ground1
    whole = float(np.linalg.norm(sim.pair.flow[rows] - sim.pair.ego_flow[rows], axis=1).mean())
    alone = estimate(sim.pair, cfg)
    assert alone.info["next_scan"] == {"skipped": "no next scan given"}
    err_alone = float(np.linalg.norm(alone.flow[rows] - sim.pair.flow[rows], axis=1).mean())
    assert err_alone > 0.8 * whole
    screened.clear()
    fit = estimate(sim.pair, cfg, next_scan=sim.next_scan())
    err = float(np.linalg.norm(fit.flow[rows] - sim.pair.flow[rows], axis=1).mean())
    assert fit.info["next_scan"]["kept"] >= 1 and err < 0.3 * whole
    # The pair's pass screens cars too; the next scan's screens pedestrian-sized pieces only
    # (their rectangles are padded by 0.3 m a side).
    assert len(screened) == 2 and screened[0] > 3.0 and screened[1] < cfg.next_scan.max_length + 0.6


@pytest.fixture(scope="module")
def three_frames(tmp_path_factory):
    """A KITTI-style sequence folder of three consecutive synthetic scans (frames 10, 11, 12)."""
    from sfl_core.synthetic import simulate_pair

    sim = simulate_pair("tiny", seed=2)
    root = tmp_path_factory.mktemp("seq")
    velo = root / "velodyne"
    velo.mkdir()
    for name, pts in (("000010.bin", sim.pair.pc1), ("000011.bin", sim.pair.pc2), ("000012.bin", sim.next_scan().points)):
        np.column_stack([pts, np.zeros(len(pts), np.float32)]).astype(np.float32).tofile(velo / name)
    return root


def _store(tmp_path, three_frames):
    from app.importer import import_source
    from app.store import Store

    store = Store.create(tmp_path / "p")
    import_source(store, three_frames, "kitti", preset="fast")
    return store


def test_the_store_knows_each_pairs_next_scan(tmp_path, three_frames):
    store = _store(tmp_path, three_frames)
    first, last = (r["id"] for r in store.pairs.select())
    frame, pose = store.pairs.next_frame(first)
    assert frame.path.endswith("000012.bin") and frame.key == "" and frame.checksum.startswith("sha256:")
    assert pose is None  # the folder has no poses
    assert store.pairs.next_frame(last) is None  # the sequence ends there
    store.close()


def test_labelling_a_sequence_uses_the_next_scan_and_survives_losing_it(tmp_path, three_frames):
    import shutil

    from app.labelling import LabelTask, label_pair, next_scan_words
    from sfl_core.labeller.fit import load_fit

    three_frames = Path(shutil.copytree(three_frames, tmp_path / "seq"))  # this test changes a scan
    store = _store(tmp_path, three_frames)
    first = store.pairs.select()[0]["id"]

    def run(**options):
        fit = store.fits.begin(first, job_id=None, preset="fast")
        task = LabelTask.for_fit(store, fit, store.pairs.source(first), **options)
        result = label_pair(task)
        store.fits.finish(fit["id"], result.to_dict())
        assert result.ok, result.error
        # The fit row keeps what the step did in words, for the review page and sfl fits.
        assert store.fits.get(fit["id"])["next_scan"] == result.next_scan == next_scan_words(
            load_fit(task.fit_path).info["next_scan"])
        return task, load_fit(task.fit_path).info["next_scan"]

    task, report = run()
    assert task.next_frame is not None and "found" in report and "kept" in report
    _, report = run(next_scan=False)
    assert report == {"skipped": "no next scan given"}
    # The next scan changed on disk: the pair is still labelled, from itself alone, and the fit says why.
    (three_frames / "velodyne" / "000012.bin").write_bytes(b"\x00" * 32)
    _, report = run()
    assert "next scan could not be read" in report["skipped"] and "changed since it was imported" in report["skipped"]
    assert store.fits.get(store.pairs.get(first)["fit_id"])["next_scan"].startswith("not used: the next scan could not")
    store.close()


def test_next_scan_words_say_what_the_step_did():
    from app.labelling import next_scan_words

    assert next_scan_words(None) is None
    assert next_scan_words({"skipped": "no next scan given"}) == "not used: no next scan given"
    assert next_scan_words({"ego": "icp", "found": 0, "kept": 0, "contradicted": 0, "too_long": 0}) == "no slow mover"
    assert next_scan_words({"ego": "icp", "found": 1, "kept": 1, "contradicted": 0, "too_long": 0}) == "1 slow mover"
    assert next_scan_words({"ego": "icp", "found": 4, "kept": 2, "contradicted": 1, "too_long": 1}) == (
        "2 slow movers (4 found against it, 1 contradicted by the pair, 1 too long to confirm)")


def test_sfl_label_gives_a_sequence_its_next_scan_unless_told_not_to(tmp_path, three_frames):
    from typer.testing import CliRunner

    from app.cli import app
    from sfl_core.labeller.fit import load_fit

    store = _store(tmp_path, three_frames)
    root = store.root
    store.close()
    runner = CliRunner()
    res = runner.invoke(app, ["label", str(root), "--engine", "inline", "--no-next-scan", "--json"])
    assert res.exit_code == 0, res.output
    from app.store import Store

    with Store.open(root) as store:
        fits = [store.fits.get(r["fit_id"]) for r in store.pairs.select()]
        reports = [load_fit(store.project_file(f["path"])).info["next_scan"] for f in fits]
        job = store.jobs.get(store.fits.get(fits[0]["id"])["job_id"])
    assert reports == [{"skipped": "no next scan given"}] * 2
    assert job["params"]["next_scan"] is False
    res = runner.invoke(app, ["fits", str(root), str(fits[0]["pair_id"]), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["fits"][0]["next_scan"] == "not used: no next scan given"


def test_sfl_estimate_on_an_av2_log_uses_its_next_sweep(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as feather
    from typer.testing import CliRunner

    from app.cli import app
    from sfl_core.labeller.fit import load_fit
    from sfl_core.synthetic import simulate_pair

    sim = simulate_pair("tiny", seed=2)
    lidar = tmp_path / "log" / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    stamps = (315966265259836000, 315966265360032000, 315966265459836000)
    for ns, pts in zip(stamps, (sim.pair.pc1, sim.pair.pc2, sim.next_scan().points)):
        feather.write_feather(pa.table({c: pts[:, k].astype(np.float32) for k, c in enumerate("xyz")}),
                              lidar / f"{ns}.feather")
    f = sim.pair.flow.astype(np.float32)
    feather.write_feather(pa.table({"flow_tx_m": f[:, 0], "flow_ty_m": f[:, 1], "flow_tz_m": f[:, 2]}),
                          tmp_path / "log" / "flow_labels.feather")
    runner = CliRunner()
    out = tmp_path / "fit.npz"
    res = runner.invoke(app, ["estimate", "--pair", str(tmp_path / "log"), "--out", str(out), "--preset", "fast"])
    assert res.exit_code == 0, res.output
    assert f"next scan (the log's next sweep {stamps[2]}.feather): " in res.output
    report = load_fit(out).info["next_scan"]
    assert "found" in report and report["scan"].endswith(f"{stamps[2]}.feather")
    res = runner.invoke(app, ["estimate", "--pair", str(tmp_path / "log"), "--out", str(out), "--preset", "fast",
                              "--no-next-scan"])
    assert res.exit_code == 0, res.output
    assert "next scan" not in res.output and load_fit(out).info["next_scan"] == {"skipped": "no next scan given"}
    res = runner.invoke(app, ["estimate", "--pair", str(tmp_path / "log"), "--out", str(out), "--next",
                              str(lidar / f"{stamps[2]}.feather"), "--no-next-scan"])
    assert res.exit_code != 0 and "not both" in res.output

