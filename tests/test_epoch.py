"""The shared clock's epoch: fixed by the BS after its handshake, announced in SYSTEM_TIME (time_boot_ms = 0,
time_unix_usec = the Unix time of t = 0 in µs), taken exactly by the proxy and the vehicle (docs/design.md §2).

The ``up`` runs here are short (5-10 TTIs at time_scale 100, 0.5-1 wall s after t = 0). No assertion is on a wall
duration: the bounds below follow from the options given (a delay, a lead), whatever the machine's load.
"""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager

import pytest

from emulator import frames as fr
from emulator.proxy import Proxy, ProxyConfig
from gsrc_mav.mavlink.clock import EpochLatch, announced_epoch, epoch_announcement, epoch_in_us
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.scenario import load_scenario

# An epoch with a fractional µs-exact part, as the BS fixes it: 2026-12-15, 12.345678 s past a whole second.
EPOCH = epoch_in_us(1797292812.345678)


def frame(msg, sysid=255, compid=190) -> bytes:
    return msg.pack(m.MAVLink(None, srcSystem=sysid, srcComponent=compid))


def decoded(data: bytes):
    return m.MAVLink(None).parse_buffer(data)[0]


# ---- the announcement itself -------------------------------------------------------------------------------------

def test_announcement_carries_the_epoch_in_whole_microseconds_and_reads_back_exactly():
    msg = decoded(frame(epoch_announcement(EPOCH)))
    assert msg.get_type() == "SYSTEM_TIME" and msg.time_boot_ms == 0
    assert msg.time_unix_usec == 1797292812345678
    assert announced_epoch(msg.time_unix_usec, msg.time_boot_ms) == EPOCH      # the very float, not approx
    # The BS rounds its own epoch to the µs it announces (a double here resolves 0.24 µs): 0.2 µs goes, 0.8 µs
    # rounds up.
    assert epoch_in_us(1797292812.3456782) == EPOCH
    assert epoch_in_us(1797292812.3456788) == epoch_in_us(1797292812.345679) != EPOCH


@pytest.mark.parametrize("usec, boot_ms", [
    (1797292812345678, 1234),      # an autopilot's SYSTEM_TIME: its uptime, not an announcement
    (1797292812345, 0),            # milliseconds by mistake: 1970
    (0, 0),                        # no time at all (a GPS-less autopilot sends 0)
])
def test_a_system_time_that_is_no_announcement_is_not_read_as_one(usec, boot_ms):
    assert announced_epoch(usec, boot_ms) is None


# ---- the latch: one rule for every process -------------------------------------------------------------------------

US = 1797292812345678            # EPOCH in µs, as announced


def test_latch_an_explicit_epoch_wins_over_every_later_offer():
    latch = EpochLatch(100.0, EPOCH + 3.0)
    assert (latch.clock.epoch, latch.clock.time_scale, latch.source) == (EPOCH + 3.0, 100.0, "command line")
    assert not latch.announced(US, 0)
    assert not latch.first_cc(EPOCH + 10.0, 500)
    assert not latch.offer(EPOCH, "handshake")
    assert (latch.clock.epoch, latch.source) == (EPOCH + 3.0, "command line")


def test_latch_the_first_announcement_wins_and_is_never_moved():
    latch = EpochLatch(100.0)
    assert latch.clock is None and latch.source is None
    assert not latch.announced(US, 1234)          # an autopilot's uptime: no announcement, nothing latched
    assert latch.clock is None
    assert latch.announced(US, 0)
    clock = latch.clock
    assert (clock.epoch, latch.source) == (EPOCH, "SYSTEM_TIME")
    assert not latch.announced(US + 5_000_000, 0)  # a second, different announcement: the clock stays
    assert not latch.first_cc(EPOCH + 1.0, 200)
    assert latch.clock is clock and latch.clock.epoch == EPOCH


def test_latch_without_announcement_the_first_cc_fixes_it_from_its_stamp():
    latch = EpochLatch(100.0)
    # Received at EPOCH + 7.5 wall s with time_boot_ms = 7000: t = 0 was 0.5 s before the receive time - 7 s.
    assert latch.first_cc(EPOCH + 7.5, 7000)
    assert latch.clock.epoch == pytest.approx(EPOCH + 0.5, abs=1e-6) and latch.source == "first C&C"
    assert not latch.announced(US, 0)             # a late announcement does not move a running clock
    assert latch.clock.epoch == pytest.approx(EPOCH + 0.5, abs=1e-6)


# ---- the vehicle ---------------------------------------------------------------------------------------------------

@contextmanager
def vehicle(**cfg):
    from gsrc_mav.cli.launcher import free_udp_port
    from vehicle_sim.runtime import Vehicle, VehicleConfig

    sc = load_scenario("paper")
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{free_udp_port()}", **cfg))
    try:
        yield v
    finally:
        v.endpoint.close()


def test_vehicle_takes_the_announced_epoch_exactly_and_a_later_cc_does_not_move_it():
    with vehicle() as v:
        v.dispatch(EPOCH - 0.2, decoded(frame(epoch_announcement(EPOCH))))
        assert v.clock.epoch == EPOCH and v.epoch_source == "SYSTEM_TIME"
        # A second announcement (another epoch) and a C&C whose first-C&C estimate would differ by 70 ms: kept.
        v.dispatch(EPOCH + 1.0, decoded(frame(epoch_announcement(EPOCH + 5.0))))
        v.dispatch(EPOCH + 0.57, decoded(frame(cc_message((3000.0, 2000.0, 0.0), 500))))
        assert v.clock.epoch == EPOCH and v.summary()["epoch_source"] == "SYSTEM_TIME"


def test_vehicle_keeps_its_command_line_epoch_and_falls_back_to_the_first_cc_without_announcement():
    with vehicle(epoch=EPOCH + 3.0) as v:
        v.dispatch(EPOCH - 0.2, decoded(frame(epoch_announcement(EPOCH))))
        assert v.clock.epoch == EPOCH + 3.0 and v.epoch_source == "command line"
    with vehicle() as v:
        v.dispatch(EPOCH - 0.2, decoded(frame(m.MAVLink_system_time_message(1797292812345678, 1234))))
        assert v.clock is None
        v.dispatch(EPOCH + 0.57, decoded(frame(cc_message((3000.0, 2000.0, 0.0), 500))))
        assert v.clock.epoch == pytest.approx(EPOCH + 0.07, abs=1e-9) and v.epoch_source == "first C&C"


# ---- the proxy, over loopback ----------------------------------------------------------------------------------

@contextmanager
def proxy_between(epoch=None):
    """A proxy in a thread between a fake GCS and a fake vehicle socket; all closed on the way out."""
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(5.0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    sc = load_scenario("paper", ["channel.power_dbm=100", "channel.noise_dbm=-200", "channel.bandwidth_hz=1e15"])
    p = Proxy(ProxyConfig(scenario=sc, scheme="tucf", gcs="udpin:127.0.0.1:0",
                          vehicle=f"udpout:127.0.0.1:{veh.getsockname()[1]}", epoch=epoch, radio_status_hz=0))
    p.open()
    th = threading.Thread(target=p.run, daemon=True)
    th.start()
    try:
        yield p, lambda data: gcs.sendto(data, p.gcs.local_address), lambda: veh.recvfrom(65535)[0]
    finally:
        p.request_stop("test", partial=False)
        th.join(5.0)
        p.close()
        gcs.close()
        veh.close()
    assert not th.is_alive()


def test_proxy_reads_the_announcement_on_the_gcs_side_sets_its_clock_and_forwards_it_unchanged():
    epoch = epoch_in_us(time.time() + 0.2)
    announce = frame(epoch_announcement(epoch))
    with proxy_between() as (p, to_proxy, vehicle_recv):
        to_proxy(announce)
        assert vehicle_recv() == announce                     # forwarded byte for byte (the vehicle needs it)
        assert p.clock.epoch == epoch and p.epoch_source == "SYSTEM_TIME"
        # Two frames in one datagram take the proxy's other path: a later announcement there moves nothing.
        to_proxy(frame(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) + frame(epoch_announcement(epoch + 5.0)))
        vehicle_recv()
        cc = frame(cc_message((3000.0, 2000.0, 0.0), 0))
        to_proxy(cc)
        assert vehicle_recv() == cc
        assert p.clock.epoch == epoch and p.summary()["epoch_source"] == "SYSTEM_TIME"


def test_proxy_reads_an_announcement_packed_with_other_frames_and_keeps_a_command_line_epoch():
    epoch = epoch_in_us(time.time() + 0.2)
    with proxy_between() as (p, to_proxy, vehicle_recv):
        to_proxy(frame(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) + frame(epoch_announcement(epoch)))
        assert fr.scan(vehicle_recv())[0][1].msgid == fr.MSG_ID["SYSTEM_TIME"]
        assert p.clock.epoch == epoch and p.epoch_source == "SYSTEM_TIME"
    with proxy_between(epoch=epoch + 3.0) as (p, to_proxy, vehicle_recv):
        to_proxy(frame(epoch_announcement(epoch)))
        vehicle_recv()
        assert p.clock.epoch == epoch + 3.0 and p.epoch_source == "command line"


# ---- gsrc-mav up: t = 0 after a slow handshake -------------------------------------------------------------------

def up_run(tmp_path, n: int, lead: float = 0.0, bs_args=()) -> tuple[float, dict]:
    from gsrc_mav.cli.launcher import Launcher, UpConfig

    sc = load_scenario("paper", [f"timing.n_tti={n}"])
    cfg = UpConfig(overrides=(f"timing.n_tti={n}",), scheme="tucf", seed=2, out=str(tmp_path / "run"), lead=lead,
                   bs_args=tuple(bs_args))
    launched = time.time()
    return launched, Launcher(sc, cfg).run()


def test_up_runs_and_scores_when_the_bs_finishes_its_handshake_long_after_launch(tmp_path):
    # The BS holds its handshake open 4 s past the vehicle's last ACK: with an epoch fixed at launch (the old
    # 3 s lead) it would be late for t = 0 and fail. The epoch now follows the handshake, and all three share it.
    from gsrc_mav.records import read_json

    n = 10
    launched, s = up_run(tmp_path, n, bs_args=("--handshake-delay", "4"))
    assert s["error"] is None and not s["partial"], s["error"]
    assert s["commands_sent"] == n and s["mse_samples"] == n * 9
    assert s["epoch_source"] == {"bs": "handshake", "proxy": "SYSTEM_TIME", "vehicle": "SYSTEM_TIME"}
    d = tmp_path / "run"
    # Scored against its twin episode (same channel draws): the UAV lags the twin's by at most v_max * sum of how
    # much later than its arrival the vehicle got each command (tests/test_fidelity.py), so the RMSEs differ by
    # no more than that.
    import numpy as np

    from gsrc_mav.benchmarks.fidelity import twin
    from gsrc_mav.records import read_jsonl

    trace = {x["i"]: x for x in read_jsonl(d / "trace.jsonl")}
    lag = sum(max(0.0, rec["t"] - trace[rec["i"]]["t_arrival"])
              for rec in read_jsonl(d / "track.jsonl") if rec.get("event") == "arrival")
    tw = twin(load_scenario("paper", [f"timing.n_tti={n}"]), "tucf", 2)
    assert abs(np.sqrt(s["mse"]) - np.sqrt(tw.mse)) <= np.hypot(3000.0, 2000.0) * lag + 1e-6
    bs = read_json(d / "bs.json")
    assert bs["handshake_s"] >= 4.0 and s["epoch"] >= launched + 4.0 + 0.3     # delay + EPOCH_MARGIN
    assert bs["epoch"] == read_json(d / "proxy.json")["epoch"] == read_json(d / "vehicle.json")["epoch"] == \
        s["epoch"]
    assert bs["epoch_announcements"] >= 3


def test_up_lead_is_the_earliest_t0(tmp_path):
    n = 5
    launched, s = up_run(tmp_path, n, lead=3.0)
    assert s["error"] is None and not s["partial"], s["error"]
    assert s["epoch"] >= launched + 3.0 and s["commands_sent"] == n
