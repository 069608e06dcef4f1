"""Poses as evidence in the tool: ``sfl label --ego``, the ego record of every fit (mode,
disagreement with the pair's poses, review flag), ``sfl fits``, the API and the web label job."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner
from web_helpers import TEST_TOKEN, api_client

from app.batch import label_project
from app.cli import app
from app.errors import InvalidArgument
from app.importer import import_source
from app.labelling import EGO_FLAG_DROT_DEG, EGO_FLAG_DT_M, ego_flag
from app.store import Store

runner = CliRunner()
OFF_M, OFF_DEG = 0.3, 2.0
"""How far the KITTI frames' poses are from the true ego motion: 0.3 m forward, 2 degrees of yaw."""


def _kitti_sequence(root: Path, pair, ego_T: np.ndarray | None) -> Path:
    """A KITTI odometry folder of ``pair``'s two scans as frames 10 and 11, with ``poses.txt`` and
    an identity ``calib.txt`` (lidar poses = camera poses) making the frames' ego motion ``ego_T``
    (no poses when None)."""
    from sfl_core.ops.so3 import se3_inverse

    velo = root / "velodyne"
    velo.mkdir(parents=True)
    for name, pts in (("000010.bin", pair.pc1), ("000011.bin", pair.pc2)):
        np.column_stack([pts, np.zeros(len(pts), np.float32)]).astype(np.float32).tofile(velo / name)
    if ego_T is not None:
        (root / "calib.txt").write_text("Tr: " + " ".join(str(float(v)) for v in np.eye(4)[:3].reshape(-1)) + "\n")
        rows = [np.eye(4)] * 11 + [se3_inverse(ego_T)]  # pose1 = I, so inv(pose2) @ pose1 = ego_T
        (root / "poses.txt").write_text("".join(" ".join(repr(float(v)) for v in T[:3].reshape(-1)) + "\n" for T in rows))
    return root


@pytest.fixture(scope="module")
def scene():
    from sfl_core.ops.so3 import make_transform, se3_compose, so3_exp
    from sfl_core.synthetic import simulate_pair

    pair = simulate_pair("tiny", seed=3).pair
    off = make_transform(so3_exp(np.radians([0.0, 0.0, OFF_DEG])), np.array([OFF_M, 0.0, 0.0]))
    return pair, se3_compose(off, pair.ego_T)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, scene):
    """Project ``ego`` labelled in the default mode: pair 1 a canonical pair file (its ego_T the
    truth), pair 2 KITTI frames whose poses are off by 0.3 m and 2 degrees, pair 3 frames without
    poses (another scene: the importer knows scans it has seen). Returns (projects folder,
    {"file" | "posed" | "bare": pair id}, the label report)."""
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    pair, perturbed = scene
    tmp = tmp_path_factory.mktemp("ego")
    (tmp / "files").mkdir()
    save_pair(tmp / "files" / "pair_000.npz", pair)
    store = Store.create(tmp / "projects" / "ego")
    ids = {}
    for key, source, fmt in (("file", tmp / "files", "pairs"),
                             ("posed", _kitti_sequence(tmp / "posed", pair, perturbed), "kitti"),
                             ("bare", _kitti_sequence(tmp / "bare", simulate_pair("tiny", seed=5).pair, None), "kitti")):
        (ids[key],) = import_source(store, source, fmt, preset="fast").pair_ids
    report = label_project(store, engine="inline")
    assert report.done == 3
    store.close()
    return tmp / "projects", ids, report


def _fit(projects: Path, pair_id: int) -> dict:
    with Store.open(projects / "ego") as store:
        return store.pairs.get(pair_id)["fit"]


def test_the_flag_thresholds():
    assert ego_flag(None, None, None) is None
    assert ego_flag(EGO_FLAG_DT_M, EGO_FLAG_DROT_DEG, "frame poses") is None
    assert "0.30 m and 0.00 deg" in ego_flag(0.3, 0.0, "frame poses")
    assert "frame poses" in ego_flag(0.0, 2.0, "frame poses")


def test_default_mode_uses_the_poses_and_flags_the_pair_whose_poses_disagree(labelled):
    projects, ids, report = labelled
    good, posed, bare = (_fit(projects, ids[k]) for k in ("file", "posed", "bare"))
    assert good["ego_mode"] == posed["ego_mode"] == "poses-init"
    assert good["ego_dt_m"] < 0.02 and good["ego_drot_deg"] < 0.05 and good["ego_flag"] is None
    assert posed["ego_dt_m"] == pytest.approx(OFF_M, abs=0.03)
    assert posed["ego_drot_deg"] == pytest.approx(OFF_DEG, abs=0.1)
    assert "frame poses" in posed["ego_flag"]
    assert bare["ego_mode"] == "estimate" and bare["ego_dt_m"] is None and bare["ego_flag"] is None
    assert report.ego_flagged == [ids["posed"]]
    # The fit file records the pose ego motion and where it came from.
    from sfl_core.labeller.fit import load_fit

    info = load_fit(projects / "ego" / posed["path"]).info["ego"]
    assert info["pose_source"] == "frame poses" and np.asarray(info["pose_T"]).shape == (4, 4)
    assert info["dt_m"] == pytest.approx(posed["ego_dt_m"])


def test_sfl_fits_shows_the_mode_and_the_disagreement(labelled):
    projects, ids, _ = labelled
    res = runner.invoke(app, ["fits", str(projects / "ego"), str(ids["posed"]), "--json"])
    assert res.exit_code == 0, res.output
    row = json.loads(res.output)["fits"][0]
    assert row["ego_mode"] == "poses-init" and row["ego_dt_m"] == pytest.approx(OFF_M, abs=0.03)
    assert row["ego_flag"] and row["ego_drot_deg"] == pytest.approx(OFF_DEG, abs=0.1)
    text = runner.invoke(app, ["fits", str(projects / "ego"), str(ids["posed"])]).output
    assert "poses-init" in text and "*" in text and "!" in text and "check the poses" in text


def test_label_ego_option_modes_and_refusals(labelled, tmp_path, scene):
    import shutil

    from sfl_core.io.poses import relative_transform
    from sfl_core.labeller.fit import load_fit

    projects = tmp_path / "projects"
    shutil.copytree(labelled[0], projects)
    ids = labelled[1]
    root = str(projects / "ego")
    res = runner.invoke(app, ["label", root, "--ego", "poses", "--redo", "--pairs", str(ids["posed"]),
                              "--engine", "inline", "--json"])
    assert res.exit_code == 0, res.output
    fit = _fit(projects, ids["posed"])
    assert fit["ego_mode"] == "poses" and fit["ego_dt_m"] < 1e-12 and fit["ego_flag"] is None
    with Store.open(projects / "ego") as store:
        p1, p2 = (np.asarray(p).reshape(4, 4) for p in store.frames.poses_of_pair(ids["posed"]))
    np.testing.assert_array_equal(load_fit(projects / "ego" / fit["path"]).ego_T, relative_transform(p1, p2))
    np.testing.assert_allclose(relative_transform(p1, p2), scene[1], atol=1e-9)

    res = runner.invoke(app, ["label", root, "--ego", "estimate", "--redo", "--pairs", str(ids["posed"]),
                              "--engine", "inline"])
    assert res.exit_code == 0 and "1 pair(s) flagged for review" in res.output, res.output
    fit = _fit(projects, ids["posed"])
    assert fit["ego_mode"] == "estimate" and fit["ego_dt_m"] == pytest.approx(OFF_M, abs=0.03) and fit["ego_flag"]

    res = runner.invoke(app, ["label", root, "--ego", "gps", "--json"])
    assert res.exit_code == 2 and "--ego must be estimate, poses or poses-init" in res.output
    with Store.open(projects / "ego") as store, pytest.raises(InvalidArgument, match="unknown ego mode 'gps'"):
        label_project(store, engine="inline", ego_mode="gps")
    help_text = " ".join(runner.invoke(app, ["label", "--help"]).output.replace("│", " ").split())
    assert "without poses falls back to estimate" in help_text


def test_the_api_shows_the_flag_and_the_label_job_takes_the_mode(labelled, tmp_path):
    import shutil
    import time

    from app.web.main import create_app
    from app.web.settings import Settings

    projects = tmp_path / "projects"
    shutil.copytree(labelled[0], projects)
    ids = labelled[1]
    settings = Settings(projects_dir=projects, viser_port=0, label_engine="inline", label_workers=1,
                        token=TEST_TOKEN, viewer=False)
    with api_client(create_app(settings)) as client:
        items = {r["id"]: r for r in client.get("/api/projects/ego/pairs").json()["items"]}
        assert items[ids["posed"]]["ego_flag"] and items[ids["file"]]["ego_flag"] is None
        assert items[ids["posed"]]["ego_mode"] == "poses-init" and items[ids["bare"]]["ego_dt_m"] is None
        pair = client.get(f"/api/projects/ego/pairs/{ids['posed']}").json()
        assert pair["ego_flag"] == pair["fit"]["ego_flag"] and pair["ego_drot_deg"] > EGO_FLAG_DROT_DEG

        bad = client.post("/api/projects/ego/jobs/label", json={"ego": "gps"})
        assert bad.status_code == 422 and bad.json()["ok"] is False
        res = client.post("/api/projects/ego/jobs/label", json={"ego": "estimate", "redo": True,
                                                                "pair_ids": [ids["file"]]})
        assert res.status_code == 202, res.text
        deadline = time.monotonic() + 120
        while (job := client.get(f"/api/projects/ego/jobs/{res.json()['id']}").json())["state"] == "running":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert job["state"] == "done" and job["params"]["ego_mode"] == "estimate"
        pair = client.get(f"/api/projects/ego/pairs/{ids['file']}").json()
        assert pair["ego_mode"] == "estimate" and pair["ego_dt_m"] < 0.02
