"""A reviewer's corrections of a fit (sfl_core.labeller.edit) against the synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest
from web_helpers import oracle_fit

from sfl_core.labeller.edit import edit_fit
from sfl_core.labeller.flow import box_motion, box_transforms
from sfl_core.synthetic import simulate_pair


@pytest.fixture(scope="module")
def sim():
    return simulate_pair("benchmark", seed=3)


def _epe(fit, pair, rows):
    return float(np.linalg.norm(fit.flow[rows] - pair.flow[rows], axis=1).mean())


def test_static_then_motion_back_restores_the_truth(sim):
    pair, fit = sim.pair, oracle_fit(sim)
    k = int(np.flatnonzero(fit.kept & (fit.box_points > 100))[0])
    rows = fit.point_box == k
    still = edit_fit(fit, pair.pc1, [{"op": "set_static", "box": k}])
    assert not still.kept[k] and not (still.point_box == k).any() and _epe(still, pair, rows) > 0.05
    assert np.array_equal(fit.point_box == k, rows)  # the input fit is unchanged
    # The ego motion alone for those rows, exactly.
    p = pair.pc1[rows].astype(np.float64)
    ego = p @ fit.ego_T[:3, :3].T + fit.ego_T[:3, 3] - p
    np.testing.assert_allclose(still.flow[rows], ego, atol=1e-5)
    # Typing the box's true motion back (relative to the ego motion) makes it move again.
    c = np.append(sim.boxes1[k, :3], 1.0)
    rel = (sim.box_T[k] @ c)[:3] - (fit.ego_T @ c)[:3]
    turn = sim.box_T[k][:3, :3] @ fit.ego_T[:3, :3].T
    back = edit_fit(still, pair.pc1, [{"op": "set_motion", "box": k, "dx": rel[0], "dy": rel[1],
                                       "dyaw": float(np.arctan2(turn[1, 0], turn[0, 0]))}])
    assert back.kept[k] and _epe(back, pair, back.point_box == k) < 0.03
    assert len(back.info["edits"]) == 2


def test_delete_and_set_dynamic(sim):
    pair, fit = sim.pair, oracle_fit(sim)
    k = int(np.flatnonzero(fit.kept)[0])
    gone = edit_fit(fit, pair.pc1, [{"op": "delete", "box": k}])
    assert gone.motion_prob[k] == 0.0 and not gone.kept[k]
    again = edit_fit(gone, pair.pc1, [{"op": "set_dynamic", "box": k}])
    assert again.kept[k] and (again.point_box == k).sum() > 0
    assert again.box_points[k] == (again.point_box == k).sum()


@pytest.mark.parametrize("ops, match", [
    ([], "at least one"),
    ([{"op": "paint", "box": 0}], "unknown edit"),
    ([{"op": "set_static", "box": 999}], "names box 999"),
    ([{"op": "set_motion", "box": 0, "dx": float("nan")}], "finite number"),
    ([{"op": "set_motion", "box": 0, "dx": "far"}], "finite number"),
    ([{"op": "set_box", "box": 0, "length": -1.0}], "between 0.05 and 30"),
    ([{"op": "set_box", "box": 0, "width": float("inf")}], "finite number"),
    ([{"op": "set_box", "box": 0, "colour": 1}], "unknown field 'colour'"),
    ([{"op": "add_box", "template": "horse", "x": 1.0, "y": 2.0}], "template must be one of"),
    ([{"op": "add_box", "template": "car", "x": 1.0}], "x and y"),
    ([{"op": "add_box", "template": "car", "x": 1.0, "y": 2.0, "height": 0.0}], "between 0.05"),
])
def test_bad_edits_are_refused_with_a_sentence(sim, ops, match):
    with pytest.raises(ValueError, match=match):
        edit_fit(oracle_fit(sim), sim.pair.pc1, ops)


def test_box_motion_inverts_box_transforms(sim):
    fit = oracle_fit(sim)
    motion = np.array([[0.05, 0.7, -0.2]])
    T = box_transforms(fit.ego_T, fit.boxes[:1], motion)[0]
    np.testing.assert_allclose(box_motion(fit.ego_T, fit.boxes[0], T), motion[0], atol=1e-9)


def test_fit_motion_recovers_a_box_whose_motion_was_typed_wrong(sim):
    pair, fit = sim.pair, oracle_fit(sim)
    k = int(np.flatnonzero(fit.kept & (fit.box_points > 300))[0])
    rows = fit.point_box == k
    true = box_motion(fit.ego_T, fit.boxes[k], fit.box_T[k])
    wrong = edit_fit(fit, pair.pc1, [{"op": "set_motion", "box": k, "dx": true[1] + 0.4, "dy": true[2] - 0.2,
                                      "dyaw": true[0]}])
    assert _epe(wrong, pair, rows) > 0.3
    fixed = edit_fit(wrong, pair.pc1, [{"op": "fit_motion", "box": k}], target=pair.pc2)
    assert _epe(fixed, pair, rows) < 0.05
    with pytest.raises(ValueError, match="needs the target scan"):
        edit_fit(wrong, pair.pc1, [{"op": "fit_motion", "box": k}])


def _motion_rows(fit, k):
    return int((fit.point_box == k).sum())


def test_moving_and_resizing_a_box_takes_the_rows_of_its_new_outline(sim):
    from sfl_core.ops.boxes import points_in_boxes

    pair, fit = sim.pair, oracle_fit(sim)
    k = int(np.flatnonzero(fit.kept & (fit.box_points > 300))[0])
    rows = fit.point_box == k
    true = box_motion(fit.ego_T, fit.boxes[k], fit.box_T[k])
    # Shrunk to half its length, the box moves only the rows still inside; the rest go static.
    half = edit_fit(fit, pair.pc1, [{"op": "set_box", "box": k, "length": 0.5 * fit.boxes[k, 3]}])
    assert half.boxes[k, 3] == pytest.approx(0.5 * fit.boxes[k, 3]) and fit.boxes[k, 3] != half.boxes[k, 3]
    assert 0 < _motion_rows(half, k) < rows.sum()
    inside = points_in_boxes(pair.pc1, half.boxes[k:k + 1]) == 0
    assert np.array_equal(half.point_box == k, inside & rows)  # no other box's rows taken here
    np.testing.assert_allclose(box_motion(half.ego_T, half.boxes[k], half.box_T[k]), true, atol=1e-9)
    # Moved 20 m away, it holds none of the object and the object's rows fall back to the ego motion.
    away = edit_fit(fit, pair.pc1, [{"op": "set_box", "box": k, "x": fit.boxes[k, 0] + 20.0}])
    assert not (away.point_box[rows] == k).any() and _epe(away, pair, rows) > 0.05
    # Put back where it was (as a drag back would): the same rows and flow as before.
    back = edit_fit(away, pair.pc1, [{"op": "set_box", "box": k, "x": float(fit.boxes[k, 0])}])
    inside = (points_in_boxes(pair.pc1, fit.boxes[k:k + 1]) == 0) & ~pair.ground1
    assert np.array_equal(back.point_box == k, inside)  # the rows of its outline, as set_dynamic takes them
    assert _epe(back, pair, back.point_box == k) < 0.01


def test_a_box_added_around_a_missed_mover_and_fitted_moves_it(sim):
    pair, fit = sim.pair, oracle_fit(sim)
    k = int(np.flatnonzero(fit.kept & (fit.box_points > 300))[0])
    rows = fit.point_box == k
    missed = edit_fit(fit, pair.pc1, [{"op": "delete", "box": k}])  # the labeller missed it
    assert _epe(missed, pair, rows) > 0.1
    b = fit.boxes[k]
    added = edit_fit(missed, pair.pc1, [{"op": "add_box", "template": "car", "x": float(b[0]) + 0.2,
                                         "y": float(b[1]) - 0.1, "yaw": float(b[6]),
                                         "length": float(b[3]) + 0.4, "width": float(b[4]) + 0.3}])
    new = len(fit.boxes)
    assert len(added.boxes) == new + 1 and added.kept[new] and added.motion_prob[new] == 1.0
    assert added.boxes[new, 5] == 1.6  # the template's height, standing on the ground
    assert abs(added.boxes[new, 2] - 0.8 - np.median(pair.pc1[pair.ground1 & (np.hypot(*(pair.pc1[:, :2] - b[:2]).T) < 3), 2])) < 0.05
    assert (added.point_box[rows] == new).mean() > 0.9
    fitted = edit_fit(added, pair.pc1, [{"op": "fit_motion", "box": new}], target=pair.pc2)
    assert _epe(fitted, pair, fitted.point_box == new) < 0.05 and _epe(fitted, pair, rows) < 0.1


def test_refit_around_finds_a_missed_mover_and_holds_the_reviewers_boxes():
    sim = simulate_pair("benchmark", seed=4)
    pair, fit = sim.pair, oracle_fit(sim)
    # A mover the labels miss (its box deleted), and a box nearby whose motion the reviewer typed.
    lost = int(np.argmin(np.hypot(*(fit.boxes[:, :2] - [17.7, -3.8]).T)))
    rows = fit.point_box == lost
    other = int(next(k for k in np.flatnonzero(fit.kept) if k != lost and np.hypot(*(fit.boxes[k, :2] - fit.boxes[lost, :2])) < 12))
    typed = {"op": "set_motion", "box": other, "dx": 0.3, "dy": 0.1, "dyaw": 0.0}
    missed = edit_fit(fit, pair.pc1, [{"op": "delete", "box": lost}, typed])
    assert _epe(missed, pair, rows) > 0.5 and missed.info["user_boxes"] == sorted({lost, other})
    found = edit_fit(missed, pair.pc1, [{"op": "refit_around", "box": lost, "radius": 12.0}], target=pair.pc2)
    assert len(found.boxes) > len(fit.boxes) and _epe(found, pair, rows) < 0.05
    np.testing.assert_array_equal(found.box_T[other], missed.box_T[other])  # the reviewer's box held
    assert np.array_equal(found.point_box == other, missed.point_box == other)
    with pytest.raises(ValueError, match="1 to 30 m"):
        edit_fit(missed, pair.pc1, [{"op": "refit_around", "box": lost, "radius": 100.0}], target=pair.pc2)
    with pytest.raises(ValueError, match="needs the target scan"):
        edit_fit(missed, pair.pc1, [{"op": "refit_around", "box": lost}])
