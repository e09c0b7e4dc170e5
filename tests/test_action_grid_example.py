"""examples/action_grid.py: the commands rounded to the action grid, and what they reach."""

import numpy as np

from gsrc_mav.model.generators import PlannedGenerator
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory

from .conftest import load_example


class Fixed:
    uses_position = False

    def __init__(self, rows):
        self.rows = np.asarray(rows, float)

    def reset(self):
        pass

    def commands(self, i, t_gen, p_prev, targets=None):
        return self.rows


def test_commands_are_rounded_per_axis_to_the_nearest_velocity_of_the_grid():
    example = load_example("action_grid")
    sc = load_scenario("paper")     # V^X = V^Y = -5000..5000 in steps of 1000, V^Z = {0}: 121 actions
    on_grid = example.OnTheGrid(Fixed([[2400.0, -2600.0, 700.0], [-9000.0, 4999.0, -499.0]]), sc)
    assert on_grid.uses_position is False
    assert on_grid.commands(1, 0.0, None).tolist() == [[2000.0, -3000.0, 0.0], [-5000.0, 5000.0, 0.0]]


def test_the_lines_planned_commands_lie_on_the_grid_and_the_closed_loop_beats_them():
    example = load_example("action_grid")
    sc = load_scenario("paper")
    v = PlannedGenerator(build_trajectory(sc)).command(1, 0.0, None)
    a = sc.actions
    assert v[0] in a.vx and v[1] in a.vy and v[2] in a.vz     # so rounding them changes nothing
    got = example.reach(sc, ["tucf"], runs=30)
    assert got[("tucf", "TUCF's planned commands on the grid")] == got[("tucf", "TUCF's planned commands")]
    assert got[("tucf", "closed loop on the grid")] < got[("tucf", "TUCF's planned commands")]


def test_the_queue_closed_loop_subtracts_what_the_queue_still_flies():
    # The line's g_1 - g_0 = (3, 2, 0) m; with D = (1, -1, 0.5) m still queued the command is (2, 3, -0.5) m over
    # T = 1 ms, on the grid (2000, 3000, 0) m/s (V^Z = {0}).
    example = load_example("action_grid")
    sc = load_scenario("paper")
    target = build_trajectory(sc)
    p0, d = target.g(0)[None], np.array([[1.0, -1.0, 0.5]])
    exact = example.QueueClosedLoop(target, np.full(3, -np.inf), np.full(3, np.inf))
    assert np.allclose(exact.commands(1, 0.0, p0, queue=d), [[2000.0, 3000.0, -500.0]], rtol=1e-9)
    on_grid = example.OnTheGrid(exact, sc)
    assert on_grid.uses_queue and on_grid.commands(1, 0.0, p0, queue=d).tolist() == [[2000.0, 3000.0, 0.0]]
