"""The sfl command line: fast help, the demo, inspect, errors, and the README documenting it all."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _command_names() -> list[str]:
    return [c.name or c.callback.__name__ for c in app.registered_commands]


def heavy_modules_after(code: str, heavy=("torch", "open3d")) -> list[str]:
    """The modules of ``heavy`` that running ``code`` in a fresh interpreter imported."""
    report = f"\nimport sys\nprint(','.join(m for m in {tuple(heavy)!r} if m in sys.modules))\n"
    out = subprocess.run([sys.executable, "-c", code + report], capture_output=True, text=True, cwd=ROOT, check=True)
    return [m for m in out.stdout.strip().split(",") if m]


def test_light_commands_do_not_import_torch_or_open3d():
    code = (
        "from typer.testing import CliRunner\n"
        "from app.cli import app\n"
        "r = CliRunner()\n"
        "for args in (['--help'], ['formats'], ['version'], ['demo', '--help'], ['inspect', '--help']):\n"
        "    res = r.invoke(app, args)\n"
        "    assert res.exit_code == 0, (args, res.output)\n"
    )
    assert heavy_modules_after(code, ("torch", "open3d", "scipy.spatial")) == []


def test_checking_presets_and_importing_the_operations_imports_no_torch():
    code = (
        "import app.batch, app.export, app.importer, app.labelling, app.web.jobs\n"
        "from app.errors import InvalidArgument\n"
        "assert app.labelling.check_preset('kitti') == 'kitti'\n"
        "try:\n"
        "    app.labelling.check_preset('waymo')\n"
        "    raise AssertionError('an unknown preset was accepted')\n"
        "except InvalidArgument as exc:\n"
        "    assert 'choose from argoverse2, kitti, nuscenes, fast' in str(exc), exc\n"
    )
    assert heavy_modules_after(code) == []


def test_demo_creates_a_labelled_project_and_is_idempotent(tmp_path):
    from app.store import Store
    from sfl_core.io import load_pair

    project = tmp_path / "demo"
    args = ["demo", "--project", str(project), "--pairs", "2", "--preset", "tiny", "--seed", "1",
            "--label-preset", "fast", "-j", "1", "--no-serve"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert f"demo project in {project.resolve()}" in res.output and "2 labelled" in res.output
    pair = load_pair(project / "data" / "pair_000.npz")
    assert pair.flow_kind == "gt" and pair.flow.shape == pair.pc1.shape
    assert pair.dynamic.any() and pair.ground1.any() and pair.ego_T is not None
    with Store.open(project) as store:
        assert store.pairs.status_counts()["labelled"] == 2 and all(r["epe3d"] is not None for r in store.pairs.select())
        fits = store.summary()["fits"]
    before = (project / "data" / "pair_000.npz").stat().st_mtime_ns
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "nothing to do" in res.output and "0 pairs imported" in res.output
    assert (project / "data" / "pair_000.npz").stat().st_mtime_ns == before
    with Store.open(project) as store:
        assert store.summary()["fits"] == fits


def test_demo_rejects_unknown_preset(tmp_path):
    res = runner.invoke(app, ["demo", "--project", str(tmp_path / "d"), "--preset", "nope"])
    assert res.exit_code == 2
    assert "unknown scene preset 'nope'" in res.output and not (tmp_path / "d").exists()


def test_inspect_pair_and_scan(tmp_path):
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    pair = simulate_pair("tiny", seed=1).pair
    path = save_pair(tmp_path / "p.npz", pair)
    res = runner.invoke(app, ["inspect", str(path)])
    assert res.exit_code == 0, res.output
    assert f"pc1 rows {len(pair.pc1)}" in res.output and "flow gt" in res.output
    scan = tmp_path / "000001.bin"
    pts = np.column_stack([pair.pc1, np.zeros(len(pair.pc1), np.float32)]).astype(np.float32)
    pts.tofile(scan)
    res = runner.invoke(app, ["inspect", str(scan)])
    assert res.exit_code == 0 and f"rows {len(pts)}" in res.output


def test_inspect_bad_input_names_the_file(tmp_path):
    bad = tmp_path / "broken.bin"
    bad.write_bytes(b"\x00" * 10)
    res = runner.invoke(app, ["inspect", str(bad)])
    assert res.exit_code == 2
    assert "broken.bin" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["inspect", str(tmp_path / "missing.pcd")])
    assert res.exit_code == 2 and "missing.pcd" in res.output
    res = runner.invoke(app, ["inspect", str(tmp_path), "--frame", "sideways"])
    assert res.exit_code == 2 and "--frame" in res.output


def test_every_command_is_documented_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    for name in _command_names():
        assert f"### `sfl {name}" in readme, f"README lacks a section for `sfl {name}`"
    for cmd in app.registered_commands:
        assert cmd.callback.__doc__, f"command {cmd.name or cmd.callback.__name__} has no docstring"


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_run_smoke(tmp_path):
    """`make run` creates and labels the demo project, then serves it: the printed page answers."""
    import time
    import urllib.request

    if not (ROOT / ".venv" / "bin" / "sfl").exists():
        pytest.skip("the project venv is not installed (make run would install it)")
    out = tmp_path / "demo"
    port, viser_port = _free_port(), _free_port()
    env = dict(os.environ, DEMO_ARGS=f"--project {out} --pairs 1 --preset tiny --seed 1 --label-preset fast -j 1 "
                                     f"--port {port} --viser-port {viser_port}")
    proc = subprocess.Popen(["make", "-s", "run"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)
    lines = []
    try:
        deadline = time.monotonic() + 300
        url = None
        while time.monotonic() < deadline and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "sfl web tool:" in line:
                url = line.split("sfl web tool:", 1)[1].strip()
        assert url is not None, "".join(lines)
        assert (out / "data" / "pair_000.npz").is_file() and any("demo project in" in ln for ln in lines)
        browser = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())  # keeps the access cookie
        with browser.open(url, timeout=30) as resp:
            assert resp.status == 200 and b"<html" in resp.read().lower() and "token" not in resp.url
        token = url.rsplit("token=", 1)[1]  # the printed link carries the access token
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/projects/demo",
                                     headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(req, timeout=30) as resp:
            body = json.loads(resp.read())
            assert body["project"] == "demo" and body["pairs"] == 1
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)


def _write_bins(tmp_path, pair):
    paths = []
    for name, pts in (("000010.bin", pair.pc1), ("000011.bin", pair.pc2)):
        rec = np.column_stack([pts, np.zeros(len(pts), np.float32)]).astype(np.float32)
        rec.tofile(tmp_path / name)
        paths.append(tmp_path / name)
    return paths


def test_estimate_writes_a_flow_for_every_source_row(tmp_path):
    from sfl_core.synthetic import simulate_pair

    pair = simulate_pair("tiny", seed=2).pair
    src, tgt = _write_bins(tmp_path, pair)
    out = tmp_path / "fit.npz"
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(out), "--preset", "fast", "--iters", "20"])
    assert res.exit_code == 0, res.output
    assert "boxes kept" in res.output and "final loss" in res.output
    with np.load(out) as z:
        assert z["flow"].shape == (len(pair.pc1), 3) and z["flow"].dtype == np.float32
        assert z["point_box"].shape == (len(pair.pc1),) and z["dynamic"].dtype == np.bool_
        assert z["ego_T"].shape == (4, 4) and z["box_T"].shape[1:] == (4, 4)
        assert len(z["boxes"]) == len(z["motion_prob"]) == len(z["kept"])
        # The ego motion is recovered to within a few centimetres on this scene.
        np.testing.assert_allclose(z["ego_T"][:3, 3], pair.ego_T[:3, 3], atol=0.05)
    assert out.with_suffix(".json").is_file()


def test_estimate_bad_input(tmp_path):
    from sfl_core.synthetic import simulate_pair

    src, tgt = _write_bins(tmp_path, simulate_pair("tiny", seed=2).pair)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x01" * 30)
    res = runner.invoke(app, ["estimate", str(src), str(bad), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2 and "bad.bin" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(tmp_path / "nowhere" / "o.npz")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(app, ["estimate", str(src), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2 and "SOURCE and TARGET" in res.output
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(tmp_path / "o.npz"), "--preset", "moon"])
    assert res.exit_code == 2 and "unknown labeller preset 'moon'" in res.output
    # A missing scan, the next scan included, is named with the problem in one sentence.
    for args in ([str(tmp_path / "gone.bin"), str(tgt)], [str(src), str(tgt), "--next", str(tmp_path / "gone.bin")]):
        res = runner.invoke(app, ["estimate", *args, "--out", str(tmp_path / "o.npz")])
        assert res.exit_code == 2 and f"{tmp_path / 'gone.bin'}: scan file does not exist" in res.output
        assert "Errno" not in res.output
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--next", str(bad), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2 and "bad.bin" in res.output and "Traceback" not in res.output


def test_estimate_picks_its_preset_from_the_input_format(tmp_path):
    from app.estimate import default_preset
    from sfl_core.synthetic import simulate_pair

    assert default_preset(source="scan.bin") == "kitti"
    assert default_preset(source="sweep.pcd.bin") == "nuscenes"
    assert default_preset(source="315966265259836000.feather") == "argoverse2"
    assert default_preset(source="cloud.ply") == "kitti"
    assert default_preset(source="notes.txt") == "kitti"  # the load then fails with the reason
    src, tgt = _write_bins(tmp_path, simulate_pair("tiny", seed=2).pair)
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(tmp_path / "o.npz"), "--iters", "5",
                              "--points", "512"])
    assert res.exit_code == 0, res.output
    assert res.output.strip().endswith("preset kitti, ego estimate")  # two scans have no poses


def test_estimate_points_all_fits_every_non_ground_row(tmp_path):
    from app.cli import parse_point_count
    from sfl_core.synthetic import simulate_pair

    assert parse_point_count("all", minimum=64) == "all" and parse_point_count(" ALL ", minimum=0) == "all"
    assert parse_point_count("512", minimum=64) == 512 and parse_point_count(None, minimum=64) is None
    with pytest.raises(ValueError, match="at least 64"):
        parse_point_count("10", minimum=64)
    src, tgt = _write_bins(tmp_path, simulate_pair("tiny", seed=2).pair)
    out = tmp_path / "all.npz"
    res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(out), "--preset", "fast", "--iters", "5",
                              "--points", "all"])
    assert res.exit_code == 0, res.output
    from sfl_core.labeller.fit import load_fit

    n_src, _ = load_fit(out).info["n_fit_points"]
    assert n_src > 2048  # the fast preset samples 2048 rows per scan; all takes every non-ground one
    for bad, why in (("lots", "a number of points or 'all'"), ("0", "at least 64")):
        res = runner.invoke(app, ["estimate", str(src), str(tgt), "--out", str(out), "--points", bad])
        assert res.exit_code == 2 and why in res.output and "Traceback" not in res.output


def test_numbers_beyond_range_and_bad_options_end_in_one_line_and_json(tmp_path):
    import json as _json

    root = tmp_path / "p"
    assert runner.invoke(app, ["init", str(root)]).exit_code == 0

    def sfl(*args):
        return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, cwd=ROOT)

    for args, says in (
        (["review", str(root), "9223372036854775808", "accept", "--json"], "pair ids go up to"),
        (["review", str(root), "1-99999999999", "accept", "--json"], "at most 1000000 pair ids"),
        (["pairs", str(root), "--limit", "99999999999999999999999", "--json"], "less than or equal"),
        (["label", str(root), "--pairs", "1,9223372036854775808", "--json"], "pair ids go up to"),
        (["fits", str(root), "9223372036854775808", "--json"], "less than or equal"),
    ):
        res = sfl(*args)
        assert res.returncode == 2, (args, res.returncode, res.stderr)
        assert "Traceback" not in res.stderr, res.stderr
        err = _json.loads(res.stdout.strip().splitlines()[-1])
        assert err["ok"] is False and says in err["error"], (args, err)
    res = sfl("init", "nl\n")
    assert res.returncode == 2 and "invalid project name" in res.stderr and not (ROOT / "nl\n").exists()
    assert sfl("nosuch").returncode == 2 and sfl("--help").returncode == 0


def test_estimate_says_what_the_capture_step_did():
    from app.estimate import _capture_words

    assert _capture_words({"boxes": 4, "refitted": 3, "dt_s": 0.1}) == ", 3 of 4 fast boxes refitted with the capture times"
    assert _capture_words({"skipped": "the scans record no per-point capture time"}) == ""
    assert _capture_words({"boxes": 0, "refitted": 0, "dt_s": 0.1}) == ""
