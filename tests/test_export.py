"""``sfl export``: sample contents, the kitti-sf layout, bit-for-bit reproducibility, atomicity."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.batch import label_project
from app.cli import app
from app.errors import ConflictError, ExportError
from app.export import ExportOptions, export_from_manifest, export_project
from app.importer import import_source
from app.pair_io import file_checksum
from app.store import Store

runner = CliRunner()


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """Three tiny pairs labelled with the fast preset; pairs 1 and 2 accepted, pair 3 only labelled."""
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    base = tmp_path_factory.mktemp("export")
    (base / "src").mkdir()
    for k, seed in enumerate((1, 2, 3)):
        save_pair(base / "src" / f"pair_{k:03d}.npz", simulate_pair("tiny", seed=seed).pair)
    store = Store.create(base / "proj")
    import_source(store, base / "src", "pairs", preset="fast")
    report = label_project(store, engine="inline")
    assert report.done == 3
    store.reviews.add([1, 2], "accept", reviewer="ana")
    yield store
    store.close()


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_npz_samples_hold_exact_labels_and_the_fit(project, tmp_path):
    from sfl_core.io import load_pair
    from sfl_core.labeller.fit import load_fit
    from sfl_core.metrics import evaluation_mask

    out = tmp_path / "out"
    r = export_project(project, out, ExportOptions(variants=2, points=4096))
    assert (r.n_pairs, r.n_samples) == (2, 4)
    assert sorted(p.name for p in out.iterdir()) == ["000001_000.npz", "000001_001.npz", "000002_000.npz",
                                                     "000002_001.npz", "manifest.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["pairs"][0]
    fit_row = project.fits.get(entry["fit_id"])
    fit = load_fit(project.project_file(fit_row["path"]))
    pair = load_pair(entry["inputs"]["pair_path"])
    with np.load(project.project_file(fit_row["ground_path"])) as g:
        region = evaluation_mask(pair.pc1, ground=g["ground1"])
    with np.load(out / "000001_001.npz") as z:
        s = {k: z[k] for k in z.files}
    assert s["pc1"].shape == (4096, 3) and s["pc1"].dtype == np.float32 and s["pc2"].dtype == np.float32
    np.testing.assert_array_equal(s["pc2"] - s["pc1"], s["flow"])
    np.testing.assert_array_equal(s["pc1"], pair.pc1[s["rows"]])
    assert region[s["rows"]].all()  # finite, non-ground, inside 35 m
    assert s["dynamic"].dtype == np.bool_ and np.array_equal(s["dynamic"], s["box"] >= 0)
    np.testing.assert_array_equal(s["ego_T"], fit.ego_T)
    np.testing.assert_array_equal(s["point_box"], fit.point_box[s["rows"]])
    assert s["box_T"].shape == (len(fit.boxes), 4, 4) and s["motion_prob"].shape == (len(fit.boxes),)
    assert int(s["variant"]) == 1 and int(s["pair_id"]) == 1 and int(s["seed"]) == entry["seed"]
    assert not np.allclose(s["label_ego_T"], fit.ego_T)  # the paper preset perturbs the ego motion

    ls = project.label_sets.get(int(s["label_set_id"]))
    assert ls["fit_id"] == entry["fit_id"] and ls["variants"] == 2 and ls["augment"] == "paper"
    assert entry["fit_sha256"] == file_checksum(project.project_file(fit_row["path"]))
    assert entry["inputs"]["frames"][0]["checksum"] == file_checksum(entry["inputs"]["pair_path"])
    sample = manifest["samples"][1]
    assert sample["files"] == ["000001_001.npz"] and sample["sha256"] == [file_checksum(out / "000001_001.npz")]
    assert sample["n_points"] == 4096 and sample["mean_flow_m"] > 0
    assert manifest["software"]["sfl"] and manifest["augment_config"]["name"] == "paper"
    row = project.exports.get(r.export_id)
    assert row["manifest_sha256"] == file_checksum(out / "manifest.json") == r.manifest_sha256

    plain = export_project(project, tmp_path / "plain", ExportOptions(augment="none", points=0))
    with np.load(tmp_path / "plain" / "000002_000.npz") as z:
        np.testing.assert_allclose(z["flow"], fit_flow(project, 2)[z["rows"]], atol=1e-5)
    assert plain.n_samples == 2


def fit_flow(store: Store, pair_id: int) -> np.ndarray:
    from sfl_core.labeller.fit import load_fit

    return load_fit(store.project_file(store.fits.get(store.pairs.get(pair_id)["fit_id"])["path"])).flow


def test_kitti_sf_layout_is_camera_frame_ground_free_and_row_aligned(project, tmp_path):
    from sfl_core.frames import lidar_to_camera

    opts = dict(variants=1, points=2048, seed=3, approved_only=False)
    export_project(project, tmp_path / "npz", ExportOptions(**opts))
    r = export_project(project, tmp_path / "ksf", ExportOptions(format="kitti-sf", **opts))
    assert r.n_samples == 3
    folder = tmp_path / "ksf" / "000003_000"
    assert sorted(p.name for p in folder.iterdir()) == ["pc1.npy", "pc2.npy"]
    pc1, pc2 = np.load(folder / "pc1.npy"), np.load(folder / "pc2.npy")
    with np.load(tmp_path / "npz" / "000003_000.npz") as z:
        lidar1, flow = z["pc1"], z["flow"]
    assert pc1.shape == (2048, 3) and pc1.dtype == np.float32
    np.testing.assert_array_equal(pc1, lidar_to_camera(lidar1))
    np.testing.assert_array_equal(pc2 - pc1, lidar_to_camera(flow))
    # Camera frame: z is the lidar's forward x, y points down (ground, removed, would be near +1.7 m).
    np.testing.assert_array_equal(pc1[:, 2], lidar1[:, 0])
    np.testing.assert_array_equal(pc1[:, 1], -lidar1[:, 2])


def test_exports_are_reproducible_bit_for_bit(project, tmp_path):
    opts = ExportOptions(variants=2, points=1024, seed=7)
    export_project(project, tmp_path / "a", opts)
    export_project(project, tmp_path / "b", opts)
    a = _files(tmp_path / "a")
    assert a == _files(tmp_path / "b") and len(a) == 5
    export_from_manifest(tmp_path / "a" / "manifest.json", tmp_path / "c")
    assert _files(tmp_path / "c") == a
    res = runner.invoke(app, ["export", str(project.root), str(tmp_path / "d"), "--from-manifest",
                              str(tmp_path / "a" / "manifest.json")])
    assert res.exit_code == 0, res.output
    assert _files(tmp_path / "d") == a
    export_project(project, tmp_path / "e", ExportOptions(variants=2, points=1024, seed=8))
    assert _files(tmp_path / "e")["000001_000.npz"] != a["000001_000.npz"]


def test_a_failed_export_leaves_nothing_and_existing_folders_are_protected(project, tmp_path, monkeypatch):
    import app.export as export_mod

    calls = []
    real = export_mod.write_npz

    def fill_up(path, arrays):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, arrays)

    monkeypatch.setattr(export_mod, "write_npz", fill_up)
    out = tmp_path / "full" / "out"
    with pytest.raises(ExportError, match="disk full while writing the export") as err:
        export_project(project, out, ExportOptions(points=512))
    assert "nothing was written" in str(err.value)
    assert not out.exists() and list((tmp_path / "full").iterdir()) == []
    assert project.jobs.select()[0]["state"] == "failed"
    monkeypatch.setattr(export_mod, "write_npz", real)

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ExportError, match="already exists"):
        export_project(project, mine)
    with pytest.raises(ExportError, match="not an sfl export"):
        export_project(project, mine, overwrite=True)
    assert (mine / "notes.txt").read_text() == "keep me"
    first = export_project(project, tmp_path / "again", ExportOptions(points=256, variants=1))
    second = export_project(project, tmp_path / "again", ExportOptions(points=256, variants=3), overwrite=True)
    assert first.n_samples == 2 and second.n_samples == 6
    assert len(list((tmp_path / "again").glob("*.npz"))) == 6
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_export_command_json_and_nothing_to_export(project, tmp_path):
    res = runner.invoke(app, ["export", str(project.root), str(tmp_path / "o"), "--points", "512", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["schema"] == "sfl.export" and r["n_samples"] == 2 and r["format"] == "npz" and r["samples_per_s"] > 0
    res = runner.invoke(app, ["export", str(project.root), str(tmp_path / "k"), "--all", "--format", "kitti-sf",
                              "--points", "256", "--variants", "2"])
    assert res.exit_code == 0 and "exported 6 samples of 3 pairs (kitti-sf)" in res.output
    counts = []
    for word in ("all", "0"):
        res = runner.invoke(app, ["export", str(project.root), str(tmp_path / f"p{word}"), "--points", word, "--json"])
        assert res.exit_code == 0, res.output
        manifest = json.loads((tmp_path / f"p{word}" / "manifest.json").read_text())
        counts.append([s["n_points"] for s in manifest["samples"]])
    assert counts[0] == counts[1] and min(counts[0]) > 512
    res = runner.invoke(app, ["export", str(project.root), str(tmp_path / "x"), "--points", "some"])
    assert res.exit_code == 2 and "'all'" in res.output
    res = runner.invoke(app, ["export", str(project.root), str(tmp_path / "x"), "--augment", "wild"])
    assert res.exit_code == 2 and "unknown augment preset 'wild'" in res.output
    with Store.create(tmp_path / "empty") as empty:
        with pytest.raises(ConflictError, match="no accepted pairs"):
            export_project(empty, tmp_path / "y")
    res = runner.invoke(app, ["export", str(tmp_path / "empty"), str(tmp_path / "y")])
    assert res.exit_code == 1 and "no accepted pairs to export" in res.output and not (tmp_path / "y").exists()


def test_a_real_export_reads_back_into_the_dataset_with_every_dynamic_box(tmp_path):
    """Each sample's ``box`` is its own variant's label (a box the variant demoted to static is -1
    there), ``point_box`` the fit's assignment; the Dataset must rebuild the fit from the latter."""
    from web_helpers import make_project

    from sfl_core.augment.dataset import AugmentedFlowDataset, read_label_export
    from sfl_core.labeller.fit import load_fit

    root = make_project(tmp_path / "projects", n_pairs=2, labelled=2, noise=(0.0,))
    out = tmp_path / "out"
    with Store.open(root) as store:
        store.reviews.add(store.pairs.ids(), "accept", reviewer="ana")
        report = export_project(store, out, ExportOptions(variants=24, points=2048, seed=5))
        fits = {pid: load_fit(store.project_file(store.fits.get(store.pairs.get(pid)["fit_id"])["path"]))
                for pid in store.pairs.ids()}
    files = sorted(out.glob("*.npz"))
    assert report.n_samples == len(files) == 48
    demoted = 0
    for path in files:
        with np.load(path) as z:
            s = {k: z[k] for k in z.files}
        fit = fits[int(s["pair_id"])]
        src = read_label_export(path)
        np.testing.assert_array_equal(src.fit.point_box, s["point_box"])
        np.testing.assert_array_equal(src.fit.point_box, fit.point_box[s["rows"]])
        for k in np.unique(s["point_box"][s["point_box"] >= 0]):
            rows = s["point_box"] == k
            moved = s["pc1"][rows].astype(np.float64) @ fit.box_T[k][:3, :3].T + fit.box_T[k][:3, 3]
            np.testing.assert_allclose(src.fit.flow[rows], moved - s["pc1"][rows], atol=1e-5)
            np.testing.assert_allclose(src.fit.flow[rows], fit.flow[s["rows"][rows]], atol=1e-4)
        demoted += int(((s["box"] < 0) & (s["point_box"] >= 0)).any())
    assert demoted > 0  # some variant made a moving box static: the two arrays differ there
    ds = AugmentedFlowDataset([str(p) for p in files], "none", n_points=512, seed=0, repeats=1)
    for i in range(len(ds)):
        sample = ds.sample(i)
        fit = fits[int(np.load(files[i])["pair_id"])]
        rows = np.load(files[i])["rows"][sample["rows"]]
        np.testing.assert_allclose(sample["flow"], fit.flow[rows], atol=1e-4)


def test_a_killed_exports_partial_folder_is_listed_then_removed_by_the_next(project, tmp_path):
    import os
    import socket
    import subprocess
    import sys
    import time

    from app.export import stale_partials

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname().replace("-", "_")
    out = tmp_path / "exports"
    out.mkdir()
    killed = out / f".run.partial-{host}-{dead.pid}-deadbeef"  # what a kill -9 mid-export leaves
    killed.mkdir()
    (killed / "000001_000.npz").write_bytes(b"x" * 100)
    running = out / f".run2.partial-{host}-{os.getpid()}-cafecafe"  # an export this process is writing
    running.mkdir()
    abandoned = out / ".run3.partial-otherhost-123-0000ffff"
    abandoned.mkdir()
    os.utime(abandoned, (time.time() - 2 * 86400, time.time() - 2 * 86400))
    assert stale_partials(out) == sorted([killed, abandoned])
    export_project(project, out / "fresh", ExportOptions(points=256))
    assert not killed.exists() and not abandoned.exists() and running.exists()
    assert (out / "fresh" / "manifest.json").is_file()
    # sfl status lists what is left by an export that stopped in the project's exports folder.
    exports = project.root / "exports"
    exports.mkdir(exist_ok=True)
    left = exports / f".x.partial-{host}-{dead.pid}-00000000"
    left.mkdir()
    res = CliRunner().invoke(app, ["status", str(project.root)])
    assert res.exit_code == 0 and "left by an export that stopped" in res.output and left.name in res.output
    left.rmdir()


def test_a_full_disk_during_a_kitti_sf_export_says_disk_full(project, small_disk):
    tiny_disk = small_disk(256)
    import numpy as np

    from app.export import write_npy

    with pytest.raises(OSError) as full:  # numpy alone would say "N requested and M written", no errno
        write_npy(tiny_disk / "big.npy", np.zeros((100_000, 3), np.float32))
    assert full.value.errno == errno.ENOSPC
    (tiny_disk / "big.npy").unlink()
    with pytest.raises(ExportError, match="disk full while writing the export"):
        export_project(project, tiny_disk / "kitti", ExportOptions(format="kitti-sf", points=8192, variants=3))
    assert list(tiny_disk.iterdir()) == []  # the partial folder is gone


def test_kill_9_mid_export_leaves_an_interrupted_job_and_a_partial_the_next_export_removes(tmp_path):
    """sfl export killed (SIGKILL) while it writes: its job reads as interrupted at once, sfl status
    lists the partial folder, the next export removes it and finishes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from web_helpers import make_project

    root = make_project(tmp_path / "projects", "demo", n_pairs=3, labelled=3)
    out = root / "exports" / "big"
    cmd = [sys.executable, "-m", "app.cli", "export", str(root), str(out), "--all", "--variants", "100",
           "--points", "all"]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 120
    try:
        while True:  # until it has written some samples into its hidden partial folder
            parts = list(out.parent.glob(".big.partial-*")) if out.parent.is_dir() else []
            if parts and len(list(parts[0].iterdir())) >= 5:
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the export wrote nothing"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not out.exists()
    with Store.open(root) as store:
        job = store.jobs.select(limit=1)[0]
        assert job["kind"] == "export" and job["state"] == "interrupted"
    status = CliRunner().invoke(app, ["status", str(root)])
    assert "left by an export that stopped" in status.output and ".big.partial-" in status.output
    with Store.open(root) as store:
        export_project(store, root / "exports" / "small", ExportOptions(points=256, approved_only=False))
    assert not list(out.parent.glob(".big.partial-*")) and (root / "exports" / "small" / "manifest.json").is_file()
