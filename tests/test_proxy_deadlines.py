"""The loop's deadline structure (emulator/deadlines.py): after any sequence of datagrams, reports and events it
gives the earliest deadline and release a scan over the links gives, and a proxy driven by it sends exactly what a
proxy that asks and fires every link sends (the proxy's way before the structure), frame for frame and time for
time. Driven without sockets: fake sides on a fake clock, random events from a seeded generator."""

from __future__ import annotations

import math
import random

import pytest

from emulator.deadlines import Deadlines, Earliest
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from tests.test_proxy_router import Fleet
from vehicle_sim.telemetry import position_report

SET_MODE = 176


def _earliest(times):
    return min((t for t in times if t is not None), default=None)


class Scan:
    """The proxy's times as it read them before the structure: every link asked, every link fired."""

    def __init__(self, links):
        self.links = links

    def touch(self, link):
        pass

    def touch_all(self):
        pass

    def next_deadline(self):
        return _earliest(link.next_deadline() for link in self.links)

    def next_release(self):
        return _earliest(link.next_release() for link in self.links)

    def fire(self, t):
        for link in self.links:
            link.fire(t)


class Run(Fleet):
    """A proxy of ``n`` vehicles on a fake clock, its times from the structure or (``scan``) from :class:`Scan`."""

    def __init__(self, n, overrides, scan=False):
        super().__init__(n, overrides, scheme="gsrc", seed=5)
        if scan:
            self.p.deadlines = Scan(self.p.links)

    def event(self, rng: random.Random) -> None:
        """One random thing happens now: a datagram from the GCS or a vehicle, the clock moving on, a step to the
        next deadline, or the links fired."""
        n = len(self.veh_eps)
        clock = self.p.clock
        kind = rng.choice(("setpoint", "setpoint", "command", "telemetry", "report", "wait", "step", "fire"))
        if kind == "setpoint":
            target = rng.randint(0, n)          # 0: to every vehicle
            self.gcs_ep.batch = [self.pack(self.gcs_mav, cc_message(
                (3000.0, 2000.0, 0.0), clock.boot_ms(clock.emulated(self.wall[0])), target_system=target))]
            self.p.ingress.forward(self.p.side_gcs)
        elif kind == "command":
            msg = mavlink2.MAVLink_command_long_message(rng.randint(0, n), 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
            self.gcs_ep.batch = [self.pack(self.gcs_mav, msg)]
            self.p.ingress.forward(self.p.side_gcs)
        elif kind in ("telemetry", "report"):
            k = rng.randrange(n)
            mav = self.veh_mavs[k]
            if kind == "telemetry":
                msg = mavlink2.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
            else:     # stamped: from then on a draw past the latest report waits for the next one
                msg = position_report(clock, clock.emulated(self.wall[0]), (3000.0 + k, 2000.0, 100.0),
                                      (1.0, 0.0, 0.0))
            self.veh_eps[k].batch = [self.pack(mav, msg)]
            self.p.ingress.forward(self.p.vehicle_sides[k])
        elif kind == "wait":
            self.wall[0] += rng.choice((1e-6, 3e-5, 2e-4, 1e-3))
        elif kind == "step":
            dl = self.p.next_wall()
            if dl is not None:
                self.wall[0] = max(self.wall[0], dl if dl > self.wall[0] else math.nextafter(self.wall[0], math.inf))
            self.p._release_due()
        else:
            self.p._release_due()

    def sent(self):
        return [ep.sent for ep in (self.gcs_ep, *self.veh_eps)]


def _run(n, overrides, events, check):
    rng, twin_rng = random.Random(n), random.Random(n)
    run, twin = Run(n, overrides), Run(n, overrides, scan=True)
    links = run.p.links
    for _ in range(events):
        run.event(rng)
        twin.event(twin_rng)
        assert run.wall == twin.wall
        if check:
            assert run.p.next_wall() == _earliest(link.next_deadline() for link in links)
            assert run.p.next_release() == _earliest(link.next_release() for link in links)
    return run, twin


@pytest.mark.parametrize("n", [1, 3, 16])
def test_the_earliest_deadline_and_release_are_a_scan_s_and_the_links_send_the_same(n):
    run, twin = _run(n, ("channel.power_dbm=20",), 600, check=True)
    assert run.sent() == twin.sent()
    s, t = run.p.summary(), twin.p.summary()
    assert s["cc_received"] > 20 and s["cc_delivered"] > 0 and s["cc_lost"] > 0     # the events did something
    assert s["draws_waited_for_position"] > 0 and s["frames_vehicle_to_gcs"] > 0
    for key in ("cpu_s", "wall_duration_s", "max_rss_mb"):
        s.pop(key), t.pop(key)
    assert s == t


def test_a_fleet_on_one_radio_network_is_timed_and_fired_as_one():
    run, twin = _run(3, ("radio.preset=sik", "emulation.time_scale=1"), 300, check=True)
    assert len(run.p.deadlines.groups) == 1 and len(run.p.deadlines.groups[0]) == 3
    assert run.sent() == twin.sent()
    assert run.p.summary()["radio"] == twin.p.summary()["radio"]


def test_earliest_keeps_the_least_value_and_stays_bounded():
    rng = random.Random(7)
    e = Earliest(5)
    values = [math.inf] * 5
    for _ in range(2000):
        i = rng.randrange(5)
        v = rng.choice((None, rng.random()))
        e.set(i, v)
        values[i] = math.inf if v is None else v
        assert e.first() == min(values)
        assert len(e.heap) <= 4 * 5 + 16 + 1
    values[3] = 0.5
    e.set(3, 0.5)
    t = sorted(values)[1]
    due = e.pop_due(t)
    assert sorted(due) == sorted(k for k, v in enumerate(values) if v <= t) and len(due) == 2
    assert e.first() == min((v for v in values if v > t), default=math.inf)


def test_radio_status_times_come_from_every_link_and_are_set_again_when_due():
    class L:
        medium = None

        def __init__(self, nxt):
            self.status = type("S", (), {"next": nxt})()

    links = [L(3.0), L(1.0), L(2.0)]
    d = Deadlines(links)
    for link in links:
        d.set_status(link)
    assert d.next_status() == 1.0
    assert d.status_due(2.5) == [links[1], links[2]]       # in the links' order
    links[1].status.next = 4.0
    for link in (links[1], links[2]):
        d.set_status(link)
    assert d.next_status() == 2.0 and d.status_due(1.5) == []
