"""``sfl_core.ops.occlusion.RayIndex`` against a brute-force oracle over every pair of rays."""

from __future__ import annotations

import numpy as np
import pytest

from sfl_core.ops import RayIndex


def _naive_nearer_along(scan, sensor, queries, angle, margin):
    """For each query, whether any scan row lies within ``angle`` of its ray and ``margin`` nearer."""
    out = np.zeros(len(queries), bool)
    a = scan - sensor
    for i, q in enumerate(queries - sensor):
        cos = (a @ q) / (np.linalg.norm(a, axis=1) * np.linalg.norm(q))
        near = np.arccos(np.clip(cos, -1.0, 1.0)) <= angle
        out[i] = bool((np.linalg.norm(a[near], axis=1) < np.linalg.norm(q) - margin).any())
    return out


@pytest.mark.parametrize("sensor", [(0.0, 0.0, 0.0), (0.5, -1.0, 1.8)])
def test_nearer_along_matches_the_naive_oracle(sensor):
    rng = np.random.default_rng(3)
    sensor = np.asarray(sensor)
    scan = sensor + rng.normal(size=(400, 3)) * [10.0, 10.0, 1.0]
    # queries: some straight behind scan rows (hidden), some on fresh rays (free)
    behind = scan[:60] + (scan[:60] - sensor) * rng.uniform(0.05, 0.3, (60, 1))
    fresh = sensor + rng.normal(size=(60, 3)) * [12.0, 12.0, 1.0]
    queries = np.concatenate([behind, fresh])
    index = RayIndex(scan, sensor)
    for angle, margin in ((0.01, 0.5), (0.05, 0.2), (0.002, 0.0)):
        got = index.nearer_along(queries, angle=angle, margin=margin)
        want = _naive_nearer_along(scan, sensor, queries, angle, margin)
        np.testing.assert_array_equal(got, want)
    assert index.nearer_along(queries, angle=0.01, margin=0.5)[:60].mean() > 0.5


def test_a_pole_behind_a_wall_is_hidden_and_one_beside_it_is_not():
    ys, zs = np.meshgrid(np.linspace(-2, 2, 81), np.linspace(-1, 1, 41))
    wall = np.stack([np.full(ys.size, 10.0), ys.ravel(), zs.ravel()], axis=1)  # a wall 10 m ahead
    index = RayIndex(wall)
    behind = np.array([[15.0, 0.0, 0.0], [15.0, 1.0, 0.5]])
    beside = np.array([[15.0, 6.0, 0.0], [9.0, 0.0, 0.0]])  # off the wall's rays; in front of it
    assert index.nearer_along(behind, angle=0.01, margin=0.5).all()
    assert not index.nearer_along(beside, angle=0.01, margin=0.5).any()


def test_bad_shapes_and_empty_scans():
    with pytest.raises(ValueError, match="shape"):
        RayIndex(np.zeros((4, 2)))
    empty = RayIndex(np.zeros((0, 3)))
    assert not empty.nearer_along(np.ones((3, 3)), angle=0.1, margin=0.0).any()
