"""The one scheduling contract: processes report next_deadline() and fire(t); one Scheduler runs them in time
order on simulated or wall time, and the model's processes (the UAV's budget, Alg. 3 per command, the vehicle's
failsafe) fire where a hand computation puts them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsrc_mav.mavlink.clock import SharedClock
from gsrc_mav.model.channel import Transmission
from gsrc_mav.model.generators import make_generator
from gsrc_mav.model.kinematics import Uav
from gsrc_mav.model.metrics import mse
from gsrc_mav.model.queues import Command, LatestQueue, VaqomQueue
from gsrc_mav.model.receiver import Receiver
from gsrc_mav.model.repetition import ProactiveTransmission, RepetitionState
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.scheduling import Scheduler, SchedulerError, Ticker
from gsrc_mav.sim.simulator import Episode


class Timer:
    """A test process: due at each of ``times`` in turn, logging (name, t) when fired."""

    def __init__(self, name, times, log):
        self.name, self.times, self.log = name, list(times), log

    def next_deadline(self):
        return self.times[0] if self.times else None

    def fire(self, t):
        self.times.pop(0)
        self.log.append((self.name, t))


def test_scheduler_fires_in_time_order_and_ties_in_the_order_processes_were_added():
    log = []
    s = Scheduler([Timer("a", [0.3, 0.5], log), Timer("b", [0.1, 0.3], log)])
    assert s.next_deadline() == 0.1
    assert s.run_until(0.3) == 1                      # strictly before 0.3
    assert log == [("b", 0.1)]
    assert s.run_until(0.3, inclusive=True) == 2      # both at 0.3: a was added first
    assert log[1:] == [("a", 0.3), ("b", 0.3)]
    s.run_until(math.inf)
    assert log[3:] == [("a", 0.5)] and s.next_deadline() is None and s.fired == 4


def test_a_fire_that_moves_another_process_is_seen_before_the_next_step():
    log = []
    late = Timer("late", [0.9], log)

    class Mover(Timer):
        def fire(self, t):
            super().fire(t)
            late.times[0] = 0.2                       # an input to another object moves its deadline earlier

    s = Scheduler([Mover("mover", [0.1], log), late])
    s.run_until(1.0)
    assert log == [("mover", 0.1), ("late", 0.2)]


def test_transient_process_is_dropped_once_idle_and_a_stuck_one_is_an_error():
    log = []
    s = Scheduler()
    one = Timer("one", [0.1], log)
    s.add(one, transient=True)
    s.run_until(1.0)
    assert s.processes == ()

    class Stuck:
        def next_deadline(self):
            return 0.5

        def fire(self, t):
            pass

    s.add(Stuck())
    with pytest.raises(SchedulerError, match="Stuck stays due at t = 0.5"):
        s.run_until(1.0)


def test_ticker_is_due_at_j_times_period_through_last():
    ticks = []
    tk = Ticker(1e-3, lambda j, t: ticks.append((j, t)), first=2, last=4)
    s = Scheduler([tk])
    s.run_until(math.inf)
    assert ticks == [(2, 2 * 1e-3), (3, 3 * 1e-3), (4, 4 * 1e-3)]
    assert tk.next_deadline() is None
    with pytest.raises(ValueError):
        Ticker(0.0, lambda j, t: None)


def test_on_the_wall_clock_a_late_wakeup_still_fires_each_event_at_its_own_emulated_time():
    clock = SharedClock(1000.0, 100.0)                # 100 wall s per emulated s
    log = []
    s = Scheduler([Timer("a", [0.001, 0.002], log)])
    assert s.next_wall(None) == math.inf
    assert s.next_wall(clock) == pytest.approx(1000.1)
    assert s.run_until_wall(clock, 1000.0 + 0.35) == 2     # woke 150 ms late for the second
    assert log == [("a", 0.001), ("a", 0.002)]


def test_uav_budget_is_a_deadline_and_its_observer_hears_the_spend():
    # T = 1: m = (2, 0, 0) arrives at 0.25 and runs for T, so its budget is spent at 1.25 at x = 2.
    heard = []
    uav = Uav((0.0, 0.0, 0.0), LatestQueue(1.0), observer=lambda event, u: heard.append((event, u.t)))
    assert uav.next_deadline() is None
    uav.receive(Command(1, 0.0, np.array([2.0, 0.0, 0.0])), 0.25)
    assert uav.next_deadline() == 1.25
    Scheduler([uav]).run_until(10.0)
    assert heard == [("spent", 1.25)]
    assert list(uav.p) == [2.0, 0.0, 0.0] and uav.next_deadline() is None


def test_vaqom_uav_spends_the_fresher_command_then_the_older_ones_rest():
    # T = 1, t = 0.2: m_a = (1,0,0) gen 0.1 arrives; at 0.4 m_b = (0,1,0) gen 0.3 arrives. Both AoI < T: SI = 1,
    # the smaller AoI heads: m_b runs 0.4-1.4 (re-ranked at 1.0: AoI 0.7 < 0.9); then m_a's 0.8 left, to 2.2.
    uav = Uav((0.0, 0.0, 0.0), VaqomQueue(1.0))
    s = Scheduler([uav])
    uav.receive(Command(1, 0.1, np.array([1.0, 0.0, 0.0])), 0.2)
    s.run_until(0.4, inclusive=True)
    uav.receive(Command(2, 0.3, np.array([0.0, 1.0, 0.0])), 0.4)
    s.run_until(1.0)
    uav.tti_start(1.0)
    assert uav.next_deadline() == pytest.approx(1.4)
    s.run_until(10.0)
    assert uav.t == pytest.approx(2.2) and list(uav.p) == pytest.approx([1.0, 1.0, 0.0])


class ScriptedChannel:
    """Outcomes in send order: (decoded, t_cc)."""

    def __init__(self, outcomes):
        self.outcomes = list(outcomes)

    def transmit(self, position, u_los, fading):
        decoded, t_cc = self.outcomes.pop(0)
        return Transmission(True, 10.0, decoded, t_cc)


class NoDraws:
    def repetition(self, k):
        return 0.0, 1.0


def test_proactive_transmission_sends_until_the_ack_and_delivers_the_earliest_copy_once():
    # K_max 3, T_rep 0.1: rep 1 at 0 lost; rep 2 at 0.1 decoded, t_CC 0.15 -> arrival 0.25; rep 3 at 0.2 < 0.25 is
    # still sent and decoded with t_CC 0.01 -> arrival 0.21, which Alg. 3 keeps. Delivered once, at 0.21.
    delivered, sends = [], []
    st = RepetitionState(0.0, 3, 0.1)
    pt = ProactiveTransmission(st, ScriptedChannel([(False, 0.0), (True, 0.15), (True, 0.01)]), NoDraws(),
                               position=lambda t: np.zeros(3), deliver=delivered.append,
                               on_transmit=lambda rep, p: sends.append(rep.t_send))
    deadlines = []
    s = Scheduler()
    s.add(pt, transient=True)
    while (d := s.next_deadline()) is not None:
        deadlines.append(d)
        s.run_until(d, inclusive=True)
    assert deadlines == pytest.approx([0.0, 0.1, 0.2, 0.21])
    assert sends == pytest.approx([0.0, 0.1, 0.2]) and delivered == pytest.approx([0.21])
    assert st.transmissions == 3 and pt.finished and s.processes == ()


def test_proactive_transmission_reports_a_loss_once_after_the_last_repetition():
    lost = []
    st = RepetitionState(0.0, 2, 0.1)
    pt = ProactiveTransmission(st, ScriptedChannel([(False, 0.0), (False, 0.0)]), NoDraws(),
                               position=lambda t: np.zeros(3), deliver=lambda t: pytest.fail("delivered"),
                               on_lost=lambda: lost.append(st.transmissions))
    Scheduler([pt]).run_until(1.0)
    assert lost == [2] and pt.finished


def test_vehicle_offboard_on_the_scheduler_flies_the_simulators_track_from_the_same_arrivals():
    """One model, two runtimes: the arrivals of a simulated GSRC-queue episode, fed to the vehicle's Receiver with
    the vehicle's TTI ticker, give the same positions at every TTI end and the same MSE (Eq. 9)."""
    sc = load_scenario("paper", ["timing.n_tti=40", "link.k_max=3", "queue.budget=true"])
    scheme = sc.scheme("vaqom")
    ep = Episode(sc, scheme, 11)
    gen = make_generator("feedback", sc, ep.target)
    sim_p = []
    while not ep.done:
        i = ep.i + 1
        sim_p.append(ep.run_tti(gen.command(i, (i - 1) * ep.tti, ep.position)).copy())
    res = ep.finish()
    arrivals = sorted((r.link.t_arrival, r.command) for r in res.records if r.delivered)
    assert 10 < len(arrivals) <= 40

    ob = Receiver(sc, scheme, ep.target.g(0))
    veh_p = []

    def boundary(j, t):
        if j < sc.timing.n_tti:
            ob.tti_start(t)
        if j > 0:
            ob.advance(t)
            veh_p.append(ob.position.copy())

    s = Scheduler([Ticker(sc.timing.tti, boundary, first=0, last=sc.timing.n_tti), ob])
    for t_a, cmd in arrivals:
        s.run_until(t_a)          # at a TTI start the queue re-ranks before the arrival, as in the simulator
        ob.setpoint(cmd.velocity, cmd.t_gen, t_a, key=cmd.i)
    s.run_until(sc.timing.n_tti * sc.timing.tti, inclusive=True)
    assert np.allclose(veh_p, sim_p, rtol=0, atol=1e-9)
    times, points = ob.uav.track.arrays()
    assert mse(times, points, ep.target, sc.timing.n_m) == pytest.approx(res.mse, rel=1e-9)


def test_offboard_fires_failsafe_fence_and_spend_where_they_fall():
    """One Receiver process on the Scheduler: a budget-free setpoint at 1000 m/s from the origin stops at the 200 m
    fence at 0.2 s; the failsafe (0.5 s of silence) fires after it; the listener hears each."""
    from gsrc_mav.model.limits import Limits

    sc = load_scenario("paper", ["queue.budget=false"])
    heard = []
    ob = Receiver(sc, sc.scheme("vaqom"), (0.0, 0.0, 20.0), failsafe_after=0.5,
                  limits=Limits(speed_xy=1e4, speed_up=3.0, speed_down=3.0, radius=200.0),
                  listener=lambda event, t: heard.append((event, t)))
    s = Scheduler([ob])
    ob.setpoint((1000.0, 0.0, 0.0), 0.0, 0.0)
    assert ob.next_deadline() == pytest.approx(0.2)
    s.run_until(1.0)
    assert [(e, round(t, 9)) for e, t in heard[1:]] == [("arrival", 0.0), ("fence", 0.2), ("failsafe", 0.5)]
    assert ob.position.tolist() == pytest.approx([200.0, 0.0, 20.0]) and ob.next_deadline() is None
