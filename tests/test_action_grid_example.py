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
