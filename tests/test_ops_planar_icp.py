"""Tests for sfl_core.ops.planar_icp: the planar motion against a 4x4 oracle, and recovery of known motions."""

from __future__ import annotations

import numpy as np
import pytest

from sfl_core.ops import NNIndex, apply_planar_motion, planar_icp, rotation_about_point, tukey_weights
from sfl_core.preprocess import estimate_normals


def car_cloud(rng, n=1500):
    """An L of two faces of a box-shaped vehicle plus its roof, source frame, z up."""
    rear = np.c_[np.full(n // 3, 10.0), rng.uniform(-0.9, 0.9, n // 3), rng.uniform(-1.4, 0.0, n // 3)]
    side = np.c_[rng.uniform(10.0, 14.5, n // 3), np.full(n // 3, -0.9), rng.uniform(-1.4, 0.0, n // 3)]
    roof = np.c_[rng.uniform(10.0, 14.5, n // 3), rng.uniform(-0.9, 0.9, n // 3), np.full(n // 3, 0.0)]
    return np.vstack([rear, side, roof])


def test_apply_planar_motion_matches_a_4x4_oracle():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)) * 3
    centre = np.array([2.0, -1.0, 0.5])
    m = np.array([0.3, 1.2, -0.4])
    T = rotation_about_point(np.array([[np.cos(m[0]), -np.sin(m[0]), 0], [np.sin(m[0]), np.cos(m[0]), 0], [0, 0, 1]]),
                             centre)
    T[:2, 3] += m[1:]
    want = pts @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(apply_planar_motion(pts, centre, m), want, atol=1e-12)


@pytest.mark.parametrize("motion", [(0.0, 0.8, 0.0), (0.04, -0.5, 0.3), (-0.03, 1.1, -0.2)])
def test_planar_icp_recovers_a_known_motion(motion):
    rng = np.random.default_rng(1)
    src = car_cloud(rng)
    centre = src.mean(0)
    # The target is a fresh sampling of the same surfaces, moved: no point has an exact twin.
    tgt = apply_planar_motion(car_cloud(rng), centre, np.array(motion))
    index = NNIndex(tgt)
    nrm = estimate_normals(tgt.astype(np.float32), knn=20, sensor_origin=(0.0, 0.0, 0.0))
    start = np.array([0.0, motion[1] + 0.15, motion[2] - 0.1])  # what a coarse search would give
    got = planar_icp(src, index, nrm, centre=centre, init=start)
    assert abs(got[0] - motion[0]) < 0.005
    assert np.abs(got[1:] - np.array(motion[1:])).max() < 0.03


def test_planar_icp_edge_cases_and_bad_input():
    rng = np.random.default_rng(2)
    tgt = car_cloud(rng, 300)
    index = NNIndex(tgt)
    nrm = estimate_normals(tgt.astype(np.float32), knn=10)
    init = np.array([0.01, 0.2, 0.0])
    # Nothing within reach: the start is returned unchanged.
    far = tgt + np.array([100.0, 0.0, 0.0])
    np.testing.assert_allclose(planar_icp(far, index, nrm, centre=far.mean(0), init=init), init)
    np.testing.assert_allclose(planar_icp(np.zeros((0, 3)), index, nrm, centre=np.zeros(3), init=init), init)
    with pytest.raises(ValueError, match="points"):
        planar_icp(np.zeros((4, 2)), index, nrm, centre=np.zeros(3))
    with pytest.raises(ValueError, match="tgt_normals"):
        planar_icp(tgt, index, nrm[:10], centre=np.zeros(3))


def test_tukey_weights_fall_from_one_to_zero_at_the_width():
    r = np.array([0.0, 0.05, -0.05, 0.1, -0.2, 0.3])
    w = tukey_weights(r, 0.1)
    np.testing.assert_allclose(w, [1.0, 0.5625, 0.5625, 0.0, 0.0, 0.0])
