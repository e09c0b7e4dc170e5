"""Index-addressed draws (gsrc_mav.model.draws): pure functions of their address, same bits in both forms."""

import math

import numpy as np
import pytest

from gsrc_mav.model.draws import StreamDraws, stream_key, stream_keys, transmission_draws, uniform
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.sim.simulator import run_scheme


def test_scalar_and_array_draws_are_the_same_bits():
    streams = stream_keys(9, 5)
    u, fade = transmission_draws(streams, 40, 4)
    for r in range(5):
        d = StreamDraws(int(streams[r]))
        for i in (1, 2, 17, 40):
            for k in (1, 2, 4):
                assert d.command(i).repetition(k) == (u[r, i - 1, k - 1], fade[r, i - 1, k - 1])


def test_a_draw_depends_only_on_its_address():
    s = stream_key(3, 1)
    assert uniform(s, 5, 2, 0, 0) == uniform(s, 5, 2, 0, 0)
    neighbours = {uniform(s, 5, 2, 0, 0), uniform(s, 5, 2, 0, 1), uniform(s, 5, 3, 0, 0), uniform(s, 6, 2, 0, 0),
                  uniform(s, 5, 2, 1, 0), uniform(stream_key(3, 2), 5, 2, 0, 0), uniform(stream_key(4, 1), 5, 2, 0, 0)}
    assert len(neighbours) == 7


def test_stream_key_is_the_seed_sequence_child_of_the_run():
    # Run r of seed S is SeedSequence(S).spawn(...)[r], the child numpy itself would hand run r.
    for seed, run in ((0, 0), (7, 3), (2**40, 999)):
        child = np.random.SeedSequence(seed).spawn(run + 1)[run]
        assert stream_key(seed, run) == int(child.generate_state(1, np.uint64)[0])


def test_draws_are_uniform_and_exponential_by_their_moments():
    # 3 x 10^5 draws: mean 1/2 and variance 1/12 for the uniform, mean 1 and variance 1 for Exp(1); tolerances
    # are 6 standard errors, and the lag-1 correlation along i is 0 within 6 / sqrt(n).
    u, fade = transmission_draws(stream_keys(1, 1000), 100, 3)
    n = u.size
    assert abs(u.mean() - 0.5) < 6 * math.sqrt(1 / 12 / n)
    assert abs(u.var() - 1 / 12) < 6 * math.sqrt(1 / 180 / n)
    assert abs(fade.mean() - 1.0) < 6 * math.sqrt(1 / n)
    assert abs(fade.var() - 1.0) < 6 * math.sqrt(8 / n)
    a, b = u[:, :-1, 0].ravel() - 0.5, u[:, 1:, 0].ravel() - 0.5
    assert abs(np.mean(a * b) / np.mean(a * a)) < 6 / math.sqrt(a.size)


def test_simulated_runs_do_not_depend_on_how_many_runs_are_asked():
    sc = load_scenario("paper", ["timing.n_tti=20"])
    few = [r.mse for r in run_scheme(sc, "vaqom", 3, 4)]
    more = [r.mse for r in run_scheme(sc, "vaqom", 6, 4)]
    assert few == more[:3]


@pytest.mark.parametrize("k_max", [1, 3])
def test_tucf_loss_rate_is_the_closed_form_over_index_addressed_draws(k_max):
    # A still UAV at p_0: every transmission fails independently with the closed-form probability q (Eq. 5 under
    # Rayleigh fading), so a command is lost with q^K_max when the ACK never stops the repetitions early.
    from gsrc_mav.model.channel import A2GChannel

    sc = load_scenario("paper", ["trajectory.velocity=[0,0,0]", "schemes.tucf.link=proactive",
                                 f"link.k_max={k_max}"])
    q = A2GChannel(sc.channel).failure_probability(sc.trajectory.p0)
    res = run_scheme(sc, "tucf", 300, 0)
    lost = sum(r.lost for r in res)
    n = sum(r.commands for r in res)
    p = q ** k_max
    assert abs(lost / n - p) < 6 * math.sqrt(p * (1 - p) / n)
