"""The discrete-event simulator against cases with known answers."""

import numpy as np
import pytest

from gsrc_mav.model.metrics import mse, sample_times
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import TargetTrajectory
from gsrc_mav.sim.simulator import run_scheme

from .conftest import DEAD, PERFECT


def test_eq9_samples_n_m_points_per_tti_ending_at_each_tti_end():
    t = sample_times(1e-3, 2, 3)
    np.testing.assert_allclose(t, [1e-3 / 3, 2e-3 / 3, 1e-3, 4e-3 / 3, 5e-3 / 3, 2e-3])


def test_mse_of_a_constant_offset_is_its_square():
    target = TargetTrajectory(np.array([[0.0, 0, 0], [3.0, 0, 0], [6.0, 0, 0]]), 1e-3)
    times = np.array([0.0, 2e-3])
    points = np.array([[0.0, 4.0, 0], [6.0, 4.0, 0]])
    assert mse(times, points, target, 9) == pytest.approx(16.0)


def test_mse_of_a_hovering_uav_against_a_line_by_hand():
    # g(t) = 3000 t along x, p = 0: mean over t = jT/N_M of (3000 t)^2 with T = 1 ms, N_TTI = 1, N_M = 2:
    # ((1.5)^2 + 3^2) / 2 = 5.625
    target = TargetTrajectory(np.array([[0.0, 0, 0], [3.0, 0, 0]]), 1e-3)
    assert mse(np.array([0.0, 1e-3]), np.zeros((2, 3)), target, 2) == pytest.approx(5.625)


@pytest.mark.parametrize("scheme", ["tucf", "vaqom", "feedback"])
@pytest.mark.parametrize("kind", ["line", "random"])
def test_perfect_channel_with_zero_delay_tracks_the_target_exactly(scheme, kind):
    sc = load_scenario("paper", PERFECT + [f"trajectory.kind={kind}"])
    results = run_scheme(sc, scheme, 3, 0)
    for r in results:
        assert r.lost == 0 and r.transmissions == r.commands == 99
        assert r.mse == pytest.approx(0.0, abs=1e-12)


def test_dead_channel_leaves_the_uav_at_p0():
    sc = load_scenario("paper", DEAD)
    r = run_scheme(sc, "tucf", 1, 0)[0]
    assert r.lost == 99
    np.testing.assert_allclose(r.track_points[-1], sc.trajectory.p0)
    # Hovering at p_0 against g(t) = p_0 + t (3000, 2000, 0): the MSE is the mean of |v t|^2 at the sample points.
    t = sample_times(1e-3, 99, 9)
    assert r.mse == pytest.approx(np.mean((13e6) * t**2), rel=1e-9)


def test_dead_channel_with_proactive_link_sends_k_max_every_tti():
    sc = load_scenario("paper", DEAD)
    r = run_scheme(sc, "tucf", 1, 0)[0]
    assert r.transmissions == 99
    sc3 = load_scenario("paper", DEAD + ["schemes.tp.link=proactive"])
    r = run_scheme(sc3, "tp", 1, 0)[0]
    assert r.transmissions == 3 * 99


def test_mse_grows_when_bandwidth_shrinks():
    # Smaller B lengthens t_CC (Eq. 4): commands arrive later, the UAV lags further.
    mses = []
    for b in ("4e6", "1e6", "2.5e5"):
        sc = load_scenario("paper", [f"channel.bandwidth_hz={b}"])
        mses.append(np.mean([r.mse for r in run_scheme(sc, "tucf", 150, 1)]))
    assert mses[0] < mses[1] < mses[2]


def test_same_seed_same_numbers_and_schemes_do_not_disturb_each_other(paper):
    a = [r.mse for r in run_scheme(paper, "vaqom", 20, 5)]
    run_scheme(paper, "tucf", 7, 5)
    b = [r.mse for r in run_scheme(paper, "vaqom", 20, 5)]
    assert a == b
    c = [r.mse for r in run_scheme(paper, "vaqom", 20, 6)]
    assert a != c


def test_loss_rate_at_the_start_matches_the_channel(paper):
    # The first command is sent from p_0: its loss probability is the closed form 0.1097.
    results = run_scheme(paper, "tucf", 3000, 2)
    first_lost = np.mean([not r.records[0].delivered for r in results])
    assert first_lost == pytest.approx(0.1097, abs=4 * np.sqrt(0.1097 * 0.89 / 3000))
