"""Receiver queues in hand-built situations whose order is computed by hand (Alg. 4, Eqs. 15-23)."""

import math

import numpy as np
import pytest

from gsrc_mav.model.kinematics import Uav
from gsrc_mav.model.queues import Command, LatestQueue, VaqomQueue, semantic_information, tti_index

T = 1e-3
ORIGIN = np.zeros(3)


def hovering_at_origin(t):
    return ORIGIN


def cmd(i, vx):
    return Command(i, (i - 1) * T, np.array([vx, 0.0, 0.0]))


def test_tti_index_is_robust_at_boundaries():
    assert tti_index(0.0, T) == 1
    assert tti_index(0.003, T) == 4        # 0.003 / 0.001 = 2.9999999999999996 in floats
    assert tti_index(0.0029999, T) == 3


def test_fresh_command_beats_every_stale_one():
    q = VaqomQueue(T, q_max=10)
    # m_1 (v = 3000) would land exactly on g_hat; m_2 is fresh (AoI = 0.3 T) but points the wrong way.
    q.receive(cmd(1, 3000.0), 0.0005, ORIGIN, hovering_at_origin)
    q.receive(cmd(2, -5000.0), 0.0013, ORIGIN, hovering_at_origin)
    assert [e.command.i for e in q.entries] == [2, 1]
    assert q.entries[0].si == 1.0
    assert q.entries[1].si < 1.0


def test_among_stale_commands_the_one_landing_nearest_g_hat_wins():
    # t = 2.5 T: i^E = 3, horizon 0.5 T. l* = m_2 (gen T, v 3000): g_hat = p(T) + T (3000, 0, 0) = (3, 0, 0).
    # p_hat(m_1, v 5000) = (2.5, 0, 0): VoI = -0.5; p_hat(m_2) = (1.5, 0, 0): VoI = -1.5.
    q = VaqomQueue(T, q_max=10)
    q.entries = []
    for c in (cmd(1, 5000.0), cmd(2, 3000.0)):
        q.entries.append(q._entry(c, 0.0))
    q.rerank(0.0025, ORIGIN, hovering_at_origin)
    assert [e.command.i for e in q.entries] == [1, 2]
    assert q.entries[0].voi == pytest.approx(-0.5)
    assert q.entries[1].voi == pytest.approx(-1.5)
    assert q.entries[0].si == pytest.approx(math.exp(-0.5))
    assert q.entries[1].si == pytest.approx(math.exp(-1.5))
    assert q.entries[0].aoi == pytest.approx(0.0025)


def test_g_hat_uses_the_uav_position_at_the_freshest_generation_time():
    # The UAV was at (10, 0, 0) at t = T (m_2's generation): g_hat = (13, 0, 0). Now at (12, 0, 0), horizon 0.5 T:
    # p_hat(v 2000) = (13, 0, 0) is exact, p_hat(v 3000) = (13.5, 0, 0) overshoots.
    track = {0.001: np.array([10.0, 0, 0])}
    q = VaqomQueue(T)
    for c in (Command(1, 0.0, np.array([2000.0, 0, 0])), Command(2, 0.001, np.array([3000.0, 0, 0]))):
        q.entries.append(q._entry(c, 0.0))
    q.rerank(0.0025, np.array([12.0, 0, 0]), lambda t: track.get(t, np.zeros(3)))
    assert [e.command.i for e in q.entries] == [1, 2]
    assert q.entries[0].voi == pytest.approx(0.0)
    assert q.entries[1].voi == pytest.approx(-0.5)


def test_overflow_drops_the_lowest_semantic_information():
    q = VaqomQueue(T, q_max=2)
    for c in (cmd(1, 5000.0), cmd(2, 3000.0), cmd(3, -5000.0)):
        q.entries.append(q._entry(c, 0.0))
    # t = 3.5 T, l* = m_3: g_hat = (-5, 0, 0); p_hat = 0.5 T v: m_1 +2.5 (VoI -7.5), m_2 +1.5 (-6.5), m_3 -2.5 (-2.5).
    q.rerank(0.0035, ORIGIN, hovering_at_origin)
    assert [e.command.i for e in q.entries] == [3, 2]
    assert q.dropped == 1


def test_spent_budget_removes_the_command():
    uav = Uav(ORIGIN, VaqomQueue(T))
    uav.receive(cmd(1, 3000.0), 0.0002)
    uav.advance(0.0030)
    assert uav.queue.head is None
    # It flew for exactly T at 3000 m/s, then hovered.
    np.testing.assert_allclose(uav.p, [3.0, 0, 0], atol=1e-9)


def test_without_budget_the_head_keeps_flying():
    uav = Uav(ORIGIN, VaqomQueue(T, budget=False))
    uav.receive(cmd(1, 3000.0), 0.0002)
    uav.advance(0.0030)
    np.testing.assert_allclose(uav.p, [3000.0 * 0.0028, 0, 0], atol=1e-9)


def test_latest_lets_an_older_command_that_arrives_later_replace_a_newer_one():
    uav = Uav(ORIGIN, LatestQueue(T))
    uav.receive(cmd(2, 3000.0), 0.0012)
    uav.receive(cmd(1, -1000.0), 0.0015)
    assert uav.queue.head.command.i == 1
    uav.advance(0.0040)
    # m_2 for 0.3 ms at +3000, then m_1 for its full T at -1000: 0.9 - 1.0 = -0.1 m.
    np.testing.assert_allclose(uav.p, [-0.1, 0, 0], atol=1e-9)
    assert uav.aoi_at_start == pytest.approx([0.0002, 0.0015])


def test_semantic_information_is_one_when_fresh_and_exp_voi_when_stale():
    assert semantic_information(0.5 * T, -100.0, T) == 1.0
    assert semantic_information(T, -2.0, T) == pytest.approx(math.exp(-2.0))
    assert semantic_information(2 * T, 0.0, T) == 1.0  # a stale command landing exactly on g_hat


@pytest.mark.parametrize("left", [1.5e-12, 1.1e-12])
def test_a_budget_left_below_the_clocks_resolution_is_spent_not_flown_forever(left):
    # The vehicle takes its epoch from the first C&C, so with MAVSDK (time_boot_ms = the host's uptime) its clock
    # reads ~16 600 s, where one float step is 3.6e-12 s: a budget of 1.1-1.5e-12 s left (above TIME_EPS, below
    # half a step) could not move the clock, and advance() spun on it for good (seen once under load).
    t0 = 16604.845540285110
    assert t0 + left == t0
    uav = Uav(ORIGIN, LatestQueue(0.1), t0=t0)
    uav.receive(cmd(1, 2.0), t0)
    uav.queue.head.remaining = left
    assert uav.next_deadline() == t0
    uav.fire(t0)                                   # the scheduler fires it at its deadline: spent there
    assert uav.queue.head is None and uav.next_deadline() is None
    uav.receive(cmd(2, 2.0), t0)
    uav.queue.head.remaining = left
    uav.advance(t0 + 0.05)                          # or a later advance passes through it
    assert uav.queue.head is None and uav.t == t0 + 0.05
