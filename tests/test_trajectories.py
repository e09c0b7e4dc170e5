"""Target trajectories: the formulas, a QGroundControl mission, and their validation."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.model.trajectories import along_polyline, build_trajectory, plan_waypoints

EXAMPLES = Path(__file__).parents[1] / "examples"


def test_line_is_p0_plus_i_t_v(paper):
    wp = build_trajectory(paper).waypoints
    assert wp.shape == (100, 3)
    np.testing.assert_allclose(wp[0], [80, 80, 20])
    np.testing.assert_allclose(wp[99], [80 + 99 * 3.0, 80 + 99 * 2.0, 20])


def test_target_interpolates_between_waypoints(paper):
    tr = build_trajectory(paper)
    np.testing.assert_allclose(tr.at(0.0015), [84.5, 83.0, 20.0])


def test_polyline_is_flown_at_constant_speed_then_held():
    v = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]])
    g = along_polyline(v, 5000.0, 1e-3, 6)
    np.testing.assert_allclose(g[:, :2], [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10], [10, 10], [10, 10]])


def test_plan_waypoints_by_hand():
    wp = plan_waypoints(EXAMPLES / "square.plan")
    r = 6_371_000.0
    north = math.radians(51.51222 - 51.5115) * r
    east = math.radians(-0.11485 + 0.1160) * r * math.cos(math.radians(51.5115))
    np.testing.assert_allclose(wp[0], [north, east, 20.0], atol=1e-6)
    assert len(wp) == 5
    # The square's side is 0.0009 deg of latitude: 100.08 m.
    assert np.linalg.norm(wp[2] - wp[1]) == pytest.approx(math.radians(-0.11341 + 0.11485) * r
                                                          * math.cos(math.radians(51.5115)), rel=1e-9)


def test_plan_scenario_runs_at_the_given_speed():
    sc = load_scenario("paper", ["trajectory.kind=plan", f"trajectory.file={EXAMPLES / 'square.plan'}",
                                 "trajectory.speed=1000"])
    wp = build_trajectory(sc).waypoints
    steps = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert steps[:50] == pytest.approx(np.full(50, 1.0), abs=1e-6)


@pytest.mark.parametrize("content", ["not json", json.dumps({"mission": {"items": []}}), json.dumps([1, 2])])
def test_bad_plan_names_the_field(tmp_path, content):
    f = tmp_path / "bad.plan"
    f.write_text(content)
    sc = load_scenario("paper", ["trajectory.kind=plan", f"trajectory.file={f}"])
    with pytest.raises(ScenarioError) as e:
        build_trajectory(sc)
    assert e.value.field_path == "trajectory.file"


def test_plan_without_file_is_an_error():
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", ["trajectory.kind=plan"])
    assert e.value.field_path == "trajectory.file"
