"""Each direction keeps its order, copies are dropped before parsing, and ``emulation.frames: all``: the proxy driven
without sockets, by an injected clock and fake endpoints, so every time asserted is a computed one."""

from __future__ import annotations

import math

import pytest

from emulator.forward import OrderedOut, Side
from emulator.link import FrameChannel, PositionTracker, frame_stream_key
from emulator.proxy import Proxy, ProxyConfig
from gsrc_mav.mavlink.endpoint import MemoryEndpoint
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import StreamDraws
from gsrc_mav.model.scenario import load_scenario

EPOCH = 1e9
SET_MODE = 176     # MAV_CMD_DO_SET_MODE, what MAVSDK's offboard.start() sends right after a setpoint




class Driven:
    """A Proxy on a fake clock: ``gcs(data)`` / ``vehicle(data)`` hand it a datagram at the current time,
    ``until(t)`` steps the clock through every deadline up to ``t``."""

    def __init__(self, overrides=(), scheme="tucf", seed=1):
        self.sc = load_scenario("paper", list(overrides))
        self.wall = [EPOCH]
        now = lambda: self.wall[0]     # noqa: E731
        self.p = Proxy(ProxyConfig(scenario=self.sc, scheme=scheme, epoch=EPOCH, seed=seed, guard=0.0,
                                   radio_status_hz=0), clock_fn=now)
        self.gcs_ep, self.veh_ep = MemoryEndpoint(now), MemoryEndpoint(now)
        self.p.attach(Side("gcs", self.gcs_ep), [Side("vehicle", self.veh_ep)])
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)

    def pack(self, msg) -> bytes:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def setpoint(self) -> bytes:
        clock = self.p.clock
        return self.pack(cc_message((3000.0, 2000.0, 0.0), clock.boot_ms(clock.emulated(self.wall[0]))))

    def command_long(self) -> bytes:
        return self.pack(mavlink2.MAVLink_command_long_message(1, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))

    def gcs(self, data: bytes) -> None:
        self.gcs_ep.batch = [data]
        self.p.ingress.forward(self.p.side_gcs)

    def vehicle(self, data: bytes) -> None:
        self.veh_ep.batch = [data]
        self.p.ingress.forward(self.p.side_vehicle)

    def until(self, t_end: float) -> None:
        while (dl := self.p.next_wall()) is not None and dl <= t_end:
            self.wall[0] = max(self.wall[0], dl)
            self.p._release_due()
        self.wall[0] = max(self.wall[0], t_end)
        self.p._release_due()


def test_a_command_long_right_after_a_setpoint_reaches_the_vehicle_after_it():
    d = Driven(["channel.power_dbm=40"])
    sp, cl = d.setpoint(), d.command_long()
    d.gcs(sp)
    d.wall[0] += 1e-6                         # 1 µs later: the channel still holds the setpoint
    d.gcs(cl)
    assert d.veh_ep.sent == []                # the COMMAND_LONG needs no channel, but it waits its turn
    d.until(EPOCH + 1.0)
    cmd_sent = [data for _, data in d.veh_ep.sent]
    assert cmd_sent == [sp, cl]
    (w_sp, _), (w_cl, _) = d.veh_ep.sent
    # The command leaves right behind the setpoint, at the same (fake) wall time.
    s = d.p.summary()
    assert s["cc_delivered"] == 1 and s["frames_gcs_to_vehicle"] == 2
    assert s["order_held"] == {"gcs": 1, "vehicle": 0}
    assert w_cl == w_sp > EPOCH + 1e-6


def test_the_setpoint_leaves_at_its_channel_arrival_and_the_held_frame_is_not_late_by_the_hold():
    d = Driven(["channel.power_dbm=40"])
    d.gcs(d.setpoint())
    cmd = d.p.link.cc.inflight[0]
    d.gcs(d.command_long())
    d.until(EPOCH + 1.0)
    rep = cmd.state.sent[0]
    clock = d.p.clock
    assert rep.transmission.decoded
    assert cmd.wall_released == pytest.approx(clock.wall(cmd.t_gen + rep.transmission.t_cc), abs=1e-9)
    assert d.p.summary()["release_error_wall_us"]["max"] == pytest.approx(0.0, abs=1e-3)


def test_a_frame_behind_a_lost_setpoint_goes_once_the_loss_is_known_and_not_before():
    # K_max = 3 at -100 dBm: every repetition fails; the loss is known at the third draw, t_gen + 2 T_rep.
    d = Driven(["channel.power_dbm=-100"], scheme="gsrc")
    d.gcs(d.setpoint())
    cmd = d.p.link.cc.inflight[0]
    d.gcs(d.command_long())
    clock = d.p.clock
    decided = clock.wall(cmd.t_gen + 2 * d.sc.link.t_rep)
    d.until(decided - 1e-7)
    assert d.veh_ep.sent == []
    d.until(EPOCH + 1.0)
    assert [data[7] for _, data in d.veh_ep.sent] == [76]          # only the COMMAND_LONG (msgid 76)
    assert d.veh_ep.sent[0][0] == pytest.approx(decided, abs=1e-9)
    assert cmd.state.transmissions == 3
    assert d.p.summary()["cc_lost"] == 1


def test_later_setpoints_never_overtake_an_earlier_one_that_needs_more_repetitions():
    # Three setpoints 10 µs of emulated time apart: whatever each one's repetitions and t_CC, they leave in order.
    d = Driven(["channel.bandwidth_hz=2.0e5"], scheme="gsrc", seed=3)
    sent = []
    for _ in range(30):
        sent.append(d.setpoint())
        d.gcs(sent[-1])
        d.until(d.wall[0] + 1e-5 * d.sc.emulation.time_scale)
    d.until(EPOCH + 10.0)
    got = [data for _, data in d.veh_ep.sent]
    s = d.p.summary()
    assert len(got) == s["cc_delivered"] > 0
    assert got == [f for f in sent if f in got]                       # in the order sent, the lost ones aside
    times = [w for w, _ in d.veh_ep.sent]
    assert times == sorted(times)
    # Some arrived (t_gen + t_CC) before an earlier one: held, or they would have overtaken it.
    assert s["order_held"]["gcs"] > 0


def test_vehicle_to_gcs_keeps_order_and_updates_the_position_in_cc_mode():
    d = Driven()
    lpn = d.pack(mavlink2.MAVLink_local_position_ned_message(500, 81.0, 79.0, -20.0, 3.0, 2.0, 0.0))
    hb = d.pack(mavlink2.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3))
    d.vehicle(lpn)
    d.vehicle(hb)
    assert [data for _, data in d.gcs_ep.sent] == [lpn, hb]      # the ideal uplink: at once, in order
    assert d.p.link.positions.reports == 1


def test_byte_identical_datagrams_are_dropped_before_parsing_and_counted():
    d = Driven(["channel.power_dbm=40"])
    hb = d.pack(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    for _ in range(3):
        d.gcs(hb)
    sp = d.setpoint()
    for _ in range(60):                        # a flood of copies of one valid setpoint: one enters the link
        d.gcs(sp)
    d.until(EPOCH + 1.0)
    s = d.p.summary()
    assert s["duplicates_dropped"] == {"gcs": 2 + 59, "vehicle": 0}
    assert s["cc_received"] == 1 and [data for _, data in d.veh_ep.sent] == [hb, sp]


def test_the_duplicate_window_forgets_after_64_datagrams():
    from emulator.forward import DuplicateWindow

    w = DuplicateWindow()
    frames = [bytes([k]) for k in range(65)]
    assert not any(w.is_copy(f) for f in frames)
    assert w.is_copy(frames[64]) and w.is_copy(frames[1])
    assert not w.is_copy(frames[0])                            # 65 datagrams back: out of the window
    assert w.copies == 2


def test_ordered_out_is_bounded_and_counts_its_drops():
    out = OrderedOut(limit=3)
    assert [out.push_frame(b"x", None, 0.0) for _ in range(5)] == [True, True, True, False, False]
    assert out.dropped == 2 and len(out) == 3


def test_frames_all_delays_a_heartbeat_by_its_own_transmission_time():
    # Eq. 4 with the frame's length L for N_CC: t = t_CC(SNR) L / N_CC, at the draw address (frame 1, k = 1) of
    # the GCS side's frame stream; wall delay = t x time_scale.
    d = Driven(["emulation.frames=all", "channel.power_dbm=40"])
    hb = d.pack(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    d.gcs(hb)
    assert d.veh_ep.sent == []
    d.until(EPOCH + 1.0)
    ch = A2GChannel(d.sc.channel)
    u_los, fade = StreamDraws(frame_stream_key(1, 0)).command(1).repetition(1)
    tr = ch.transmit(d.sc.trajectory.p0, u_los, fade)
    assert tr.decoded
    t = 8.0 * len(hb) / (d.sc.channel.bandwidth_hz * math.log2(1.0 + tr.snr))
    assert d.veh_ep.sent == [(pytest.approx(EPOCH + t * d.sc.emulation.time_scale, abs=1e-9), hb)]


def test_frames_all_loses_what_the_channel_loses_both_ways_and_counts_it():
    d = Driven(["emulation.frames=all", "channel.power_dbm=-100"])
    for _ in range(5):
        d.gcs(d.pack(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
        d.vehicle(d.pack(mavlink2.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)))
    d.until(EPOCH + 1.0)
    s = d.p.summary()
    assert d.veh_ep.sent == [] and d.gcs_ep.sent == []
    assert s["frames_channel_lost"] == {"gcs": 5, "vehicle": 5} and s["frames"] == "all"


def test_frame_stream_is_apart_from_the_command_stream_and_the_other_side():
    from gsrc_mav.model.draws import stream_key

    keys = {stream_key(7, 0), frame_stream_key(7, 0), frame_stream_key(7, 1)}
    assert len(keys) == 3


def test_frame_channel_before_any_clock_uses_the_scenario_time_scale_and_p0():
    sc = load_scenario("paper", ["channel.power_dbm=40"])
    fc = FrameChannel(A2GChannel(sc.channel), 1, 0, PositionTracker(sc.trajectory.p0), sc.emulation.time_scale)
    w = fc.arrival(104, 5.0, None)
    u_los, fade = StreamDraws(frame_stream_key(1, 0)).command(1).repetition(1)
    tr = A2GChannel(sc.channel).transmit(sc.trajectory.p0, u_los, fade)
    assert w == pytest.approx(5.0 + tr.t_cc * sc.emulation.time_scale)      # L = N_CC: exactly t_CC


def test_copies_inside_one_datagram_enter_the_link_once():
    # A datagram of 60 byte-identical setpoint frames (a flood's copies): one command, 59 copies counted.
    d = Driven(["channel.power_dbm=40"])
    sp = d.setpoint()
    d.gcs(sp * 60)
    d.until(EPOCH + 1.0)
    s = d.p.summary()
    assert s["cc_received"] == 1 and s["duplicates_dropped"]["gcs"] == 59
    assert [data for _, data in d.veh_ep.sent] == [sp]
