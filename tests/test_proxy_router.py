"""The proxy as a composition (docs/design.md §4): a router of MAVLink's rules between the GCS side and N vehicle
sides, one link per vehicle system id. Driven without sockets: N = 3 in-process fake vehicle sides on a fake clock,
so every count asserted is a computed one."""

from __future__ import annotations

import math

import pytest

from emulator.forward import Side
from emulator.proxy import Proxy, ProxyConfig
from emulator.router import TARGETS, target
from gsrc_mav.mavlink.endpoint import MemoryEndpoint
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.scenario import load_scenario
from tests.test_proxy_order import EPOCH

SET_MODE = 176


class Fleet:
    """A proxy of ``n`` vehicles (system ids 1..n), each its own fake side, on a fake clock."""

    def __init__(self, n=3, overrides=("channel.power_dbm=40",), scheme="tucf", seed=3):
        self.sc = load_scenario("paper", list(overrides))
        self.wall = [EPOCH]
        now = lambda: self.wall[0]     # noqa: E731
        self.p = Proxy(ProxyConfig(scenario=self.sc, scheme=scheme, epoch=EPOCH, seed=seed, guard=0.0,
                                   radio_status_hz=0, vehicles=tuple(range(1, n + 1))), clock_fn=now)
        self.gcs_ep = MemoryEndpoint(now)
        self.veh_eps = [MemoryEndpoint(now) for _ in range(n)]
        self.p.attach(Side("gcs", self.gcs_ep), [Side(f"vehicle{k + 1}", ep) for k, ep in enumerate(self.veh_eps)])
        self.gcs_mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.veh_mavs = [mavlink2.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in range(n)]

    @staticmethod
    def pack(mav, msg) -> bytes:
        data = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return data

    def from_gcs(self, *frames: bytes) -> None:
        self.gcs_ep.batch = [b"".join(frames)]
        self.p.ingress.forward(self.p.side_gcs)

    def from_vehicle(self, k: int, data: bytes) -> None:
        self.veh_eps[k - 1].batch = [data]
        self.p.ingress.forward(self.p.vehicle_sides[k - 1])

    def command(self, target_system: int) -> bytes:
        return self.pack(self.gcs_mav, mavlink2.MAVLink_command_long_message(target_system, 1, SET_MODE, 0, 1, 6,
                                                                               0, 0, 0, 0, 0))

    def setpoint(self, target_system: int) -> bytes:
        clock = self.p.clock
        return self.pack(self.gcs_mav, cc_message((3000.0, 2000.0, 0.0), clock.boot_ms(clock.emulated(self.wall[0])),
                                                  target_system=target_system))

    def step(self) -> None:
        """To the next deadline and what is due then (a radio's deadline, wall(t) on the float grid, may fall an
        ulp short of t: then the next float)."""
        dl = self.p.next_wall()
        self.wall[0] = max(self.wall[0], dl if dl > self.wall[0] else math.nextafter(self.wall[0], math.inf))
        self.p._release_due()

    def until(self, t_end: float) -> None:
        while (dl := self.p.next_wall()) is not None and dl <= t_end:
            self.step()
        self.wall[0] = max(self.wall[0], t_end)
        self.p._release_due()

    def received(self, k: int) -> list[bytes]:
        return [data for _, data in self.veh_eps[k - 1].sent]


def test_the_target_is_read_where_the_dialect_puts_it_and_a_truncated_one_is_zero():
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = mavlink2.MAVLink_command_long_message(7, 3, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0).pack(mav)
    assert target(frame, frame[7]) == (7, 3)
    # MAVLink 2 drops trailing zero bytes: PARAM_REQUEST_LIST to (0, 0) is two bytes short of its target fields
    pr = mavlink2.MAVLink_param_request_list_message(0, 0).pack(mav)
    assert pr[1] < 2 and target(pr, pr[7]) == (0, 0)
    assert 0 not in TARGETS                     # HEARTBEAT has no target: a broadcast


def test_a_frame_addressed_to_a_vehicle_goes_to_that_vehicle_alone():
    f = Fleet()
    cmd = f.command(2)
    f.from_gcs(cmd)
    assert f.received(2) == [cmd] and f.received(1) == f.received(3) == []


def test_a_broadcast_goes_to_every_vehicle_and_a_frame_to_an_unknown_system_to_none():
    f = Fleet()
    hb = f.pack(f.gcs_mav, mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    f.from_gcs(hb)
    assert all(f.received(k) == [hb] for k in (1, 2, 3))
    f.from_gcs(f.command(7))
    assert all(len(f.received(k)) == 1 for k in (1, 2, 3))
    assert f.p.summary()["router"]["to_unknown"] == 1


def test_one_datagram_of_frames_for_two_vehicles_is_split_between_their_links():
    f = Fleet()
    a, b, c = f.command(1), f.command(2), f.command(1)
    f.from_gcs(a, b, c)
    assert f.received(1) == [a + c] and f.received(2) == [b] and f.received(3) == []
    s = f.p.summary()
    assert s["frames_gcs_to_vehicle"] == 3


def test_each_vehicle_s_setpoint_crosses_its_own_link_at_its_own_draws():
    f = Fleet()
    sp3 = f.setpoint(3)
    f.from_gcs(sp3)
    ccs = [link.cc for link in f.p.links]
    assert [c.received for c in ccs] == [0, 0, 1]
    f.until(EPOCH + 1.0)
    assert f.received(3) == [sp3] and f.received(1) == f.received(2) == []
    # A broadcast setpoint (target 0) enters every link; each link draws its own stream (run k of the seed).
    sp0 = f.setpoint(0)
    f.from_gcs(sp0)
    assert [c.received for c in ccs] == [1, 1, 2]
    draws = [c.draws.command(1, 0).repetition(1) for c in ccs]
    assert len(set(draws)) == 3
    f.until(EPOCH + 2.0)
    assert all(sp0 in f.received(k) for k in (1, 2, 3))
    assert f.p.summary()["cc_received"] == 4


def test_a_vehicle_s_frames_reach_the_gcs_only_where_their_target_was_heard():
    f = Fleet()
    f.from_gcs(f.command(2))                     # the GCS (255, 190) is heard
    m2 = f.veh_mavs[1]
    hb = f.pack(m2, mavlink2.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3))
    ack = f.pack(m2, mavlink2.MAVLink_command_ack_message(SET_MODE, 0, 0, 0, 255, 190))
    stray = f.pack(m2, mavlink2.MAVLink_command_ack_message(SET_MODE, 0, 0, 0, 200, 1))
    to_peer = f.pack(m2, mavlink2.MAVLink_command_long_message(3, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
    for data in (hb, ack, stray, to_peer):
        f.from_vehicle(2, data)
    assert [data for _, data in f.gcs_ep.sent] == [hb, ack]
    router = f.p.summary()["router"]
    assert router["to_unknown"] == 1 and router["vehicle_to_vehicle"] == 1
    assert router["vehicle_sources"] == [(2, 1)]


def test_a_vehicle_s_position_report_moves_its_own_link_s_vehicle_only():
    f = Fleet()
    lpn = f.pack(f.veh_mavs[1], mavlink2.MAVLink_local_position_ned_message(500, 81.0, 79.0, -20.0, 3.0, 2.0, 0.0))
    f.from_vehicle(2, lpn)
    assert [link.positions.reports for link in f.p.links] == [0, 1, 0]
    assert f.p.links[1].positions.p == pytest.approx((81.0, 79.0, 20.0))      # NED (81, 79, -20): z up


def test_vehicle_ids_must_be_distinct_system_ids():
    sc = load_scenario("paper")
    for bad in ((), (1, 1), (0,), (256,)):
        with pytest.raises(ValueError, match="vehicles"):
            Proxy(ProxyConfig(scenario=sc, scheme="tucf", vehicles=bad))


def test_a_radio_s_hand_over_of_a_setpoint_is_a_release_the_loop_spins_for():
    # With a radio the far radio hands a C&C frame over at its own time: that moment is in next_release (the loop
    # polls up to it, as for a clean link's release), and the release error is measured from it.
    f = Fleet(n=1, overrides=("channel.power_dbm=40", "radio.preset=sik", "emulation.time_scale=1"))
    sp = f.setpoint(1)
    f.from_gcs(sp)
    air = f.p.link.air
    while air.link.next_delivery() is None:
        f.step()
    hand_over = air.wall(air.link.next_delivery())
    assert f.p.next_release() == hand_over
    f.until(hand_over + 1.0)
    assert f.received(1) == [sp]
    assert f.p.summary()["release_error_wall_us"]["max"] <= 0.2      # µs: a float step of the wall clock at 1e9 s


def test_several_vehicles_with_a_radio_share_one_radio_network():
    # The proxy builds its links through air_links: one vehicle a radio pair of its own, several one multipoint
    # network (docs/radio.md, "A fleet on one radio network"), whose ports are the links' radios.
    one = Fleet(n=1, overrides=("radio.preset=sik", "emulation.time_scale=1"))
    three = Fleet(n=3, overrides=("radio.preset=sik", "emulation.time_scale=1"))
    assert one.p.link.air.summary()["network"] == "pair"
    assert [link.air.summary()["network"] for link in three.p.links] == ["multipoint"] * 3
    networks = {id(link.air.link.net) for link in three.p.links}
    assert len(networks) == 1


def test_a_fleet_s_radio_accounts_in_the_summary_are_the_network_s_totals_and_each_vehicle_s():
    # Three vehicles on one multipoint network, some traffic each way: the summary's radio holds each vehicle's
    # accounts and their totals, and the identity offered = delivered + dropped + lost + pending holds in both.
    f = Fleet(n=3, overrides=("radio.preset=sik", "emulation.time_scale=1", "channel.power_dbm=40"))
    for k in (1, 2, 3):
        f.from_gcs(f.setpoint(k))
        f.from_vehicle(k, f.pack(mavlink2.MAVLink(None, srcSystem=k, srcComponent=1),
                                 mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))
    f.until(f.wall[0] + 2.0)
    radio = f.p.summary()["radio"]
    assert radio["network"] == "multipoint" and len(radio["vehicles"]) == 3
    for name in ("gcs", "vehicle"):
        rows = [v[name] for v in radio["vehicles"]]
        assert radio[name]["offered"] == sum(r["offered"] for r in rows) > 0
        for acc in (radio[name], *rows):
            lost = sum(acc["lost"].values())
            assert acc["offered"] == acc["delivered"] + acc["dropped_full"] + acc["dropped_out"] + lost + acc["pending"]
