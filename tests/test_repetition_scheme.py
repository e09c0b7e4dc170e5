"""Alg. 3: how many repetitions go out, and when they stop."""

import math

import numpy as np
import pytest

from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import RngDraws
from gsrc_mav.model.repetition import RepetitionState
from gsrc_mav.model.scenario import load_scenario

from .conftest import DEAD, PERFECT


def send_all(state, channel, position, rng):
    while (t := state.next_send_time()) is not None:
        state.transmit(t, position, channel, RngDraws(rng))
    return state


def test_perfect_channel_sends_exactly_one_transmission_per_command(rng):
    # With t_CC ~ 1e-15 s the ACK is back long before t_rep = 50 us.
    ch = A2GChannel(load_scenario("paper", PERFECT).channel)
    for i in range(200):
        s = send_all(RepetitionState(i * 1e-3, 3, 5e-5), ch, (80, 80, 20), rng)
        assert s.transmissions == 1 and s.delivered


def test_dead_channel_sends_k_max_and_delivers_nothing(rng):
    ch = A2GChannel(load_scenario("paper", DEAD).channel)
    for k_max in (1, 3, 5):
        s = send_all(RepetitionState(0.0, k_max, 5e-5), ch, (80, 80, 20), rng)
        assert s.transmissions == k_max
        assert not s.delivered and s.t_arrival == math.inf
        assert [r.t_send for r in s.sent] == pytest.approx([k * 5e-5 for k in range(k_max)])


@pytest.mark.parametrize("k_max", [1, 2, 3])
def test_residual_loss_is_product_of_per_repetition_failures(paper, k_max):
    # At a fixed position every repetition fails independently with q, and a repetition is only skipped once one
    # has been decoded, so P(command lost) = q^K_max.
    ch = A2GChannel(paper.channel)
    pos = (80, 80, 20)
    q = ch.failure_probability(pos)
    rng = np.random.default_rng(k_max)
    n = 60_000
    lost = sum(not send_all(RepetitionState(0.0, k_max, 5e-5), ch, pos, rng).delivered for _ in range(n))
    expected = q ** k_max
    sigma = math.sqrt(expected * (1 - expected) / n)
    assert abs(lost / n - expected) < 4 * sigma + 1e-4


def test_no_repetition_is_sent_at_or_after_the_first_decoded_arrival(paper):
    ch = A2GChannel(paper.channel)
    rng = np.random.default_rng(3)
    stopped_early = 0
    for _ in range(5000):
        # t_rep = 200 us is comparable with t_CC (75-380 us), so the ACK often stops the scheme early.
        s = send_all(RepetitionState(0.0, 5, 2e-4), ch, (80, 80, 20), rng)
        for rep in s.sent:
            earlier = [r.t_arrival for r in s.sent if r.k < rep.k]
            assert rep.t_send < min(earlier, default=math.inf)
        # And a repetition that could have gone out was not withheld.
        if s.transmissions < 5:
            stopped_early += 1
            assert s.t_arrival <= s.t_gen + s.transmissions * s.t_rep
    assert stopped_early > 0


def test_arrival_is_the_earliest_decoded_copy(paper):
    ch = A2GChannel(paper.channel)
    rng = np.random.default_rng(11)
    for _ in range(2000):
        s = send_all(RepetitionState(0.0, 3, 5e-5), ch, (80, 80, 20), rng)
        decoded = [r.t_send + r.transmission.t_cc for r in s.sent if r.transmission.decoded]
        assert s.t_arrival == (min(decoded) if decoded else math.inf)
