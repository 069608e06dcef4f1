"""Poses as evidence: the labeller's ego modes (``estimate``, ``poses``, ``poses-init``), the
disagreement it records between the pose ego motion and its own, and the fallback without poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sfl_core.labeller.config import EGO_MODES, LABELLER_PRESETS, LabellerConfig
from sfl_core.labeller.ego import ego_disagreement
from sfl_core.labeller.fit import load_fit, save_fit
from sfl_core.ops.so3 import make_transform, se3_compose, so3_exp
from sfl_core.synthetic import simulate_pair

OFF_M, OFF_DEG = 0.3, 2.0
"""The perturbation of the pose ego motion: 0.3 m forward and 2 degrees of yaw (about the target
sensor), the size of a bad GNSS fix or a poses file one frame out of step at walking speed."""


def _fit(pair, mode: str, pose_ego=None):
    import torch

    from sfl_core.pipeline import estimate

    torch.set_num_threads(1)
    return estimate(pair, dataclasses.replace(LABELLER_PRESETS["fast"], ego_mode=mode), pose_ego=pose_ego)


@pytest.fixture(scope="module")
def scene():
    sim = simulate_pair("tiny", seed=3)
    true = sim.pair.ego_T
    off = make_transform(so3_exp(np.radians([0.0, 0.0, OFF_DEG])), np.array([OFF_M, 0.0, 0.0]))
    return sim.pair, true, se3_compose(off, true)


@pytest.fixture(scope="module")
def estimated(scene):
    pair, _, _ = scene
    return _fit(pair, "estimate")


def test_disagreement_known_answers():
    R = so3_exp(np.radians([0.0, 3.0, 4.0]))  # 5 degrees about (0, 0.6, 0.8)
    a = make_transform(so3_exp(np.radians([1.0, -2.0, 0.5])), np.array([4.0, -1.0, 0.2]))
    b = se3_compose(a, make_transform(R, np.array([0.0, 0.3, 0.4])))
    dt, drot = ego_disagreement(a, b)
    assert dt == pytest.approx(0.5, abs=1e-12) and drot == pytest.approx(5.0, abs=1e-9)
    back = ego_disagreement(b, a)
    assert back[0] == pytest.approx(dt, abs=1e-12) and back[1] == pytest.approx(drot, abs=1e-9)
    assert ego_disagreement(a, a) == (0.0, 0.0)


def test_poses_mode_holds_the_pose_exactly(scene):
    pair, true, _ = scene
    fit = _fit(pair, "poses", true)
    np.testing.assert_array_equal(fit.ego_T, true)
    ego = fit.info["ego"]
    assert ego["mode"] == ego["requested"] == "poses" and ego["note"] is None
    assert ego["dt_m"] == 0.0 and ego["drot_deg"] == 0.0
    np.testing.assert_array_equal(np.array(ego["pose_T"]), true)
    assert fit.info["polish"] == {"skipped": "the ego motion is held at the poses'"}
    # Rows no box moves get exactly the pose's flow.
    still = (fit.point_box < 0) & pair.valid1
    want = (pair.pc1[still].astype(np.float64) @ true[:3, :3].T + true[:3, 3] - pair.pc1[still]).astype(np.float32)
    np.testing.assert_allclose(fit.flow[still], want, atol=1e-5)


def test_poses_init_refines_a_perturbed_pose_and_reports_how_far_it_was(scene):
    pair, true, perturbed = scene
    assert LabellerConfig().ego_mode == "poses-init"
    fit = _fit(pair, "poses-init", perturbed)
    dt, drot = ego_disagreement(true, fit.ego_T)
    assert dt < 0.02 and drot < 0.05, (dt, drot)
    ego = fit.info["ego"]
    assert ego["mode"] == "poses-init" and ego["note"] is None
    assert ego["dt_m"] == pytest.approx(OFF_M, abs=0.03) and ego["drot_deg"] == pytest.approx(OFF_DEG, abs=0.1)
    assert fit.info["ego_init"]["chosen"].endswith("from_prior")


def test_estimate_ignores_the_pose_but_measures_it(scene, estimated):
    pair, true, perturbed = scene
    fit = _fit(pair, "estimate", perturbed)
    np.testing.assert_allclose(fit.ego_T, estimated.ego_T, atol=1e-9)
    np.testing.assert_allclose(fit.flow, estimated.flow, atol=1e-6)
    assert fit.info["ego"]["mode"] == "estimate"
    assert fit.info["ego"]["dt_m"] == pytest.approx(OFF_M, abs=0.03)
    dt, drot = ego_disagreement(true, fit.ego_T)
    assert dt < 0.02 and drot < 0.05


def test_modes_that_need_poses_fall_back_to_estimate_with_a_note(scene, estimated):
    pair, _, _ = scene
    assert estimated.info["ego"] == {"mode": "estimate", "requested": "estimate", "note": None, "pose_T": None,
                                     "dt_m": None, "drot_deg": None}
    fit = _fit(pair, "poses")  # the fallback runs the estimate's steps: the same fit
    np.testing.assert_allclose(fit.ego_T, estimated.ego_T, atol=1e-9)
    ego = fit.info["ego"]
    assert ego["mode"] == "estimate" and ego["requested"] == "poses" and "none was given" in ego["note"]
    assert ego["dt_m"] is None and ego["pose_T"] is None


def test_the_ego_record_survives_the_fit_file(tmp_path, estimated):
    back = load_fit(save_fit(tmp_path / "fit.npz", estimated))
    assert back.info["ego"] == estimated.info["ego"]
    assert back.config["ego_mode"] == "estimate"


def test_bad_modes_and_poses_are_refused(scene):
    from sfl_core.pipeline import estimate

    pair, true, _ = scene
    with pytest.raises(ValueError, match="ego_mode must be one of estimate, poses, poses-init"):
        LabellerConfig(ego_mode="gps")
    with pytest.raises(ValueError, match="pose_ego must be a rigid"):
        estimate(pair, "fast", pose_ego=np.eye(3))
    sheared = true.copy()
    sheared[0, 1] += 0.1
    with pytest.raises(ValueError, match="not a rotation"):
        estimate(pair, "fast", pose_ego=sheared)


def test_config_round_trip_keeps_the_mode_and_older_configs_read():
    for mode in EGO_MODES:
        cfg = dataclasses.replace(LABELLER_PRESETS["kitti"], ego_mode=mode)
        assert LabellerConfig.from_dict(cfg.to_dict()) == cfg
    stored = LABELLER_PRESETS["kitti"].to_dict()
    del stored["ego_mode"]
    assert LabellerConfig.from_dict(stored).ego_mode == "poses-init"
