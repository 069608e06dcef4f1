"""``sfl train`` / ``sfl predict`` / ``sfl evaluate``: a tiny export trained on end to end, resume,
determinism, every training preset, and the evaluation's figures against the metrics computed
directly and against the official Argoverse 2 evaluator."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from app.cli import app
from sfl_core.flownet import TRAIN_PRESETS, PairSamples, ValidationSet, train
from sfl_core.flownet.run import read_metrics
from sfl_core.io import save_pair
from sfl_core.labeller.fit import MotionFit, load_fit, save_fit
from sfl_core.metrics import evaluation_mask, scene_flow_metrics
from sfl_core.synthetic import simulate_pair

runner = CliRunner()


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """An ``sfl export`` (npz) of two accepted tiny pairs with oracle fits (2 variants x 512 rows),
    and a folder of two other tiny pairs with ground truth (seeds 50, 51) to validate on."""
    from web_helpers import make_project

    from app.export import ExportOptions, export_project
    from app.store import Store

    base = tmp_path_factory.mktemp("train")
    root = make_project(base / "projects", n_pairs=2, labelled=2, noise=(0.0,))
    with Store.open(root) as store:
        store.reviews.add(store.pairs.ids(), "accept", reviewer="ana")
        export_project(store, base / "export", ExportOptions(variants=2, points=512, seed=7))
    (base / "val").mkdir()
    for s in (50, 51):
        save_pair(base / "val" / f"val_{s}.npz", simulate_pair("tiny", seed=s).pair)
    return base


def _json(res) -> dict:
    assert res.exit_code == 0, res.output
    return json.loads(res.output.strip().splitlines()[-1])


def test_train_predict_evaluate_on_a_tiny_export(export, tmp_path):
    run = tmp_path / "run"
    res = runner.invoke(app, ["train", str(export / "export"), "--out", str(run), "--preset", "tiny",
                              "--val", str(export / "val"), "--val", "synthetic:tiny:60", "--json"])
    out = _json(res)
    assert out["schema"] == "sfl.train" and out["epochs_done"] == 2 and out["n_parameters"] > 1000
    for name in ("config.json", "metrics.jsonl", "metrics.csv", "last.pt", "best.pt", "plot.png", "run.json"):
        assert (run / name).is_file(), name
    assert (run / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = read_metrics(run)
    assert [r["epoch"] for r in rows] == [1, 2] and all(math.isfinite(r["train_loss"]) for r in rows)
    val = rows[-1]["val"]
    assert set(val["sets"]) == {str(export / "val"), "synthetic:tiny:60"}
    assert set(val["pairs"]) == {"val_50", "val_51", "synthetic tiny s60"} and val["all"]["pairs"] == 3
    csv_lines = (run / "metrics.csv").read_text().splitlines()
    assert csv_lines[0].startswith("epoch,train_loss") and len(csv_lines) == 3
    summary = json.loads((run / "run.json").read_text())
    assert summary["status"] == "done" and summary["epochs_done"] == 2 and summary["best_epoch"] in (1, 2)
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["name"] == "tiny" and config["sources"][0]["kind"] == "export"
    assert config["sources"][0]["augment"] == "paper"  # the export's own augmentation, in augment mode

    pair_file = export / "val" / "val_50.npz"
    res = runner.invoke(app, ["predict", str(run), "--pair", str(pair_file), "--out", str(tmp_path / "p.npz")])
    assert res.exit_code == 0, res.output
    assert "predicted by the network" in res.output and "against the ground truth: EPE3D" in res.output
    fit = load_fit(tmp_path / "p.npz")
    pair = simulate_pair("tiny", seed=50).pair
    assert fit.flow.shape == pair.pc1.shape and (fit.point_box == -1).all() and len(fit.boxes) == 0
    assert fit.ground1 is not None and fit.info["method"] == "sfl.flownet"

    # The run and its own prediction file score the same pair identically.
    by_run = _json(runner.invoke(app, ["evaluate", str(run), "--pairs", str(pair_file), "--json"]))
    by_file = _json(runner.invoke(app, ["evaluate", str(tmp_path / "p.npz"), "--json"]))
    assert by_run["kind"] == "run" and by_file["kind"] == "estimate-file"
    assert by_run["pairs"][0]["metrics"] == by_file["pairs"][0]["metrics"]
    assert by_run["summary"]["epe3d"] == pytest.approx(fit.info["metrics"]["epe3d"])
    res = runner.invoke(app, ["evaluate", str(run), "--pairs", str(export / "val")])
    assert res.exit_code == 0 and "val_50" in res.output and "all (2 pairs)" in res.output


def test_the_command_resumes_a_run_with_its_own_settings(export, tmp_path):
    run = tmp_path / "run"
    first = _json(runner.invoke(app, ["train", str(export / "export"), "--out", str(run), "--preset", "tiny",
                                      "--epochs", "1", "--json"]))
    assert first["epochs_done"] == 1
    more = _json(runner.invoke(app, ["train", str(export / "export"), "--out", str(run), "--resume", "--epochs", "2",
                                     "--json"]))
    assert more["epochs_done"] == 2 and [r["epoch"] for r in read_metrics(run)] == [1, 2]
    assert json.loads((run / "config.json").read_text())["train"]["name"] == "tiny"
    res = runner.invoke(app, ["train", str(export / "export"), "--out", str(run), "--resume", "--preset", "default"])
    assert res.exit_code == 2 and "cannot resume with different" in res.output


def test_evaluate_equals_the_metrics_computed_directly(export, tmp_path):
    """A known flow (ground truth plus noise, half the moving rows left static) through `sfl evaluate` gives exactly
    `sfl_core.metrics` on the benchmark mask, pair by pair, and their mean over the pairs."""
    direct = []
    (tmp_path / "flows").mkdir()
    specs = []
    for s in (50, 51):
        pair = simulate_pair("tiny", seed=s).pair
        rng = np.random.default_rng(s)
        flow = (pair.flow + rng.normal(0, 0.05, pair.flow.shape)).astype(np.float32)
        missed = pair.dynamic & (rng.random(len(flow)) < 0.5)
        flow[missed] = pair.ego_flow[missed]
        n = len(flow)
        save_fit(tmp_path / "flows" / f"val_{s}.npz", MotionFit(
            ego_T=np.eye(4), boxes=np.zeros((0, 7)), box_T=np.zeros((0, 4, 4)), motion_prob=np.zeros(0),
            kept=np.zeros(0, bool), box_points=np.zeros(0, np.int64), point_box=np.full(n, -1), flow=flow))
        mask = evaluation_mask(pair.pc1, ground=pair.ground1)
        direct.append(scene_flow_metrics(flow, pair.flow, mask=mask, dynamic=pair.dynamic, classes=pair.classes,
                                         ego_flow=pair.ego_flow))
        specs += ["--pairs", str(export / "val" / f"val_{s}.npz")]
    report = _json(runner.invoke(app, ["evaluate", str(tmp_path / "flows"), *specs, "--json"]))
    assert report["kind"] == "estimate-folder" and [p["name"] for p in report["pairs"]] == ["val_50", "val_51"]
    for got, want in zip(report["pairs"], direct):
        for key, value in want.items():
            if math.isnan(value):
                assert got["metrics"][key] is None, key
            else:
                assert got["metrics"][key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    for key in ("epe3d", "acc3d_strict", "acc3d_relax", "outliers", "epe_dynamic"):
        assert report["summary"][key] == pytest.approx(np.mean([d[key] for d in direct]), rel=1e-12)


def test_evaluate_scores_the_argoverse_2_metric_as_the_official_evaluator(tmp_path):
    """The mDyn `sfl evaluate` prints for two urban scenes (pedestrians, cyclists, cars; pooled point
    by point) is what `bucketed_scene_flow_eval` computes from the same flows."""
    av2 = pytest.importorskip("test_metrics_av2")
    frames, specs = [], []
    (tmp_path / "flows").mkdir()
    for s in (3, 4):
        pair = simulate_pair("urban", seed=s).pair
        rng = np.random.default_rng(s)
        ego = pair.ego_flow.astype(np.float32)
        flow = (pair.flow + rng.normal(0, 0.08, pair.flow.shape) * (rng.random((len(ego), 1)) < 0.7)).astype(np.float32)
        still = rng.random(len(flow)) < 0.2
        flow[still] = ego[still]
        save_pair(tmp_path / f"urban_{s}.npz", pair)
        n = len(flow)
        save_fit(tmp_path / "flows" / f"urban_{s}.npz", MotionFit(
            ego_T=np.eye(4), boxes=np.zeros((0, 7)), box_T=np.zeros((0, 4, 4)), motion_prob=np.zeros(0),
            kept=np.zeros(0, bool), box_points=np.zeros(0, np.int64), point_box=np.full(n, -1), flow=flow))
        specs += ["--pairs", str(tmp_path / f"urban_{s}.npz")]
        keep = evaluation_mask(pair.pc1, ground=pair.ground1)
        # The official evaluator applies the 35 m box itself; give it the non-ground rows.
        rows = ~pair.ground1 & np.isfinite(pair.pc1).all(1)
        assert (keep == (rows & (np.abs(pair.pc1[:, :2]) < 35).all(1))).all()
        frames.append((pair.pc1[rows], pair.classes[rows], pair.flow[rows].astype(np.float64) - ego[rows],
                       flow[rows].astype(np.float64) - ego[rows]))
    report = _json(runner.invoke(app, ["evaluate", str(tmp_path / "flows"), *specs, "--json"]))
    ref = av2.official_scores(frames, tmp_path)
    fg = [ref[m][1] for m in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU") if math.isfinite(ref[m][1])]
    assert len(fg) >= 3
    assert report["summary"]["mdyn"] == pytest.approx(np.mean(fg), abs=1e-9)
    for meta in ("CAR", "PEDESTRIAN", "WHEELED_VRU"):
        assert report["summary"][f"dyn_{meta.lower()}"] == pytest.approx(ref[meta][1], abs=1e-9)


def _tiny(seed: int = 0, **changes):
    return replace(TRAIN_PRESETS["tiny"], points=128, seed=seed, **changes)


@pytest.fixture(scope="module")
def gt_pairs():
    return [simulate_pair("tiny", seed=s).pair for s in (1, 2)], ValidationSet("val", (simulate_pair("tiny", seed=9).pair,))


def _comparable(rows):
    return [{k: v for k, v in r.items() if k not in ("seconds", "samples_per_s")} for r in rows]


def test_same_seed_same_metrics_and_resume_continues_from_the_last_epoch(gt_pairs, tmp_path):
    pairs, val = gt_pairs
    src = lambda: [PairSamples(pairs, supervised=True)]  # noqa: E731
    a = train(src(), _tiny(epochs=3), tmp_path / "a", validation=[val])
    b = train(src(), _tiny(epochs=3), tmp_path / "b", validation=[val])
    assert _comparable(a.rows) == _comparable(b.rows)
    other = train(src(), _tiny(seed=1, epochs=1), tmp_path / "other", validation=[val])
    assert other.rows[0]["train_loss"] != a.rows[0]["train_loss"]

    # A run stopped after its first epoch, then resumed: the same rows and weights as running through.
    def stop_after_first_epoch(event):
        if event["kind"] == "epoch":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(src(), _tiny(epochs=3), tmp_path / "c", validation=[val], on_progress=stop_after_first_epoch)
    assert len(read_metrics(tmp_path / "c")) == 1
    assert json.loads((tmp_path / "c" / "run.json").read_text())["status"] == "running"
    resumed = train(src(), _tiny(epochs=3), tmp_path / "c", validation=[val], resume=True)
    assert [r["epoch"] for r in resumed.rows] == [1, 2, 3]
    assert _comparable(resumed.rows) == _comparable(a.rows)
    wa = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    wc = torch.load(tmp_path / "c" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(wa[k], wc[k]) for k in wa)
    assert json.loads((tmp_path / "c" / "run.json").read_text())["epochs_done"] == 3
    assert len(read_metrics(tmp_path / "c")) == 3

    with pytest.raises(ValueError, match=r"cannot resume with different lr"):
        train(src(), _tiny(epochs=4, lr=0.5), tmp_path / "c", resume=True)
    with pytest.raises(ValueError, match="already exists and is not empty"):
        train(src(), _tiny(), tmp_path / "c")


def test_every_training_preset_runs_tiny(gt_pairs, tmp_path):
    pairs, val = gt_pairs
    for name, preset in TRAIN_PRESETS.items():
        cfg = replace(preset, points=128, batch_size=2, epochs=1, samples_per_epoch=2, val_max_rows=256)
        result = train([PairSamples(pairs, supervised=not cfg.self_supervised)], cfg, tmp_path / name, validation=[val])
        assert len(result.rows) == 1 and math.isfinite(result.rows[0]["train_loss"]), name
        assert result.rows[0]["val"]["all"]["epe3d"] is not None, name


def test_self_supervised_training_takes_real_pairs_and_refuses_an_export(export, tmp_path):
    res = runner.invoke(app, ["train", str(export / "val"), "--out", str(tmp_path / "ss"), "--preset", "tiny",
                              "--self-supervised", "--json"])
    out = _json(res)
    assert set(out["last"]["loss_parts"]) == {"chamfer", "smooth", "rigid"}
    res = runner.invoke(app, ["train", str(export / "export"), "--out", str(tmp_path / "bad"), "--preset", "tiny",
                              "--self-supervised"])
    assert res.exit_code == 2 and "self-supervised training needs real pairs" in res.output
    assert str(export / "export") in res.output and "Traceback" not in res.output


def test_errors_end_in_one_line_naming_the_file(export, tmp_path):
    cases = [
        (["train", str(tmp_path / "missing"), "--out", str(tmp_path / "r")], "missing"),
        (["train", str(export / "export"), "--out", str(tmp_path / "r2"), "--preset", "huge"], "unknown training preset"),
        (["train", str(export / "export"), "--out", str(tmp_path / "r3"), "--mode", "exported", "--augment", "paper"],
         "--augment applies to --mode augment only"),
        (["predict", str(tmp_path), "--pair", str(export / "val" / "val_50.npz"), "--out", str(tmp_path / "o.npz")],
         "config.json: no such file"),
        (["evaluate", str(tmp_path / "nope"), "--pairs", "x"], "nope: no such run folder"),
        (["evaluate", "zero", "--pairs", "synthetic:moon:1"], "synthetic:PRESET:SEEDS"),
        (["evaluate", "zero", "--pairs", str(export / "export" / "manifest.json")], "manifest.json"),
    ]
    for args, needle in cases:
        res = runner.invoke(app, args)
        assert res.exit_code in (1, 2), (args, res.output)
        lines = [line for line in res.output.strip().splitlines() if line]
        assert len(lines) == 1 and needle in lines[0] and lines[0].startswith("error:"), (args, res.output)


def test_pair_metrics_are_the_labellers_fit_metrics():
    from types import SimpleNamespace

    from app.labelling import fit_metrics
    from sfl_core.flownet.validate import pair_metrics

    pair = simulate_pair("urban", seed=2).pair
    flow = (pair.flow * 0.9).astype(np.float32)
    assert pair_metrics(pair, flow) == fit_metrics(pair, SimpleNamespace(flow=flow))


def test_evaluate_zero_flow_and_a_project_s_own_fits(export):
    zero = _json(runner.invoke(app, ["evaluate", "zero", "--pairs", str(export / "val"), "--json"]))
    assert zero["summary"]["acc3d_strict"] < 0.1 and zero["summary"]["epe3d"] > 0.3
    project = _json(runner.invoke(app, ["evaluate", str(export / "projects" / "demo"), "--json"]))
    assert project["kind"] == "project" and project["summary"]["pairs"] == 2
    assert project["summary"]["epe3d"] == pytest.approx(0.0, abs=1e-6)  # oracle fits
    res = runner.invoke(app, ["evaluate", str(export / "projects" / "demo"), "--pairs", "x"])
    assert res.exit_code == 2 and "use --ids" in res.output


def test_the_commands_are_documented_in_the_readme():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for name in ("train", "predict", "evaluate"):
        assert f"### `sfl {name}" in readme
