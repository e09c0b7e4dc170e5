"""The receiver queue at the proxy's vehicle-side egress (``gsrc-mav proxy --egress-queue``): the autopilot gets
the queue head's velocity as fresh setpoints at every re-rank.

The hand computation (T = 0.1 s, time_scale 1, both commands generated in TTI 3 = [0.2, 0.3)):
F1 = (2, 0, 0) generated and arriving at 0.21, F2 = (0, 3, 0) at 0.25.
- VA-QOM: F1 heads 0.21-0.25 (0.04 of its budget T spent); F2 arrives, both have AoI < T so SI = 1 and the
  smaller AoI wins: F2 heads 0.25-0.35 (still at the re-rank at 0.3: AoI 0.09 vs 0.05); F2 spent at 0.35, F1
  heads again for its remaining 0.06 s until 0.41; then the queue is empty: hover (0, 0, 0).
- latest (TUCF): F2 replaces F1 at 0.25 and runs until 0.35; then hover. F1 never comes back.
"""

from __future__ import annotations

import time

import pytest

from emulator import frames as fr
from emulator.egress import EgressQueue
from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.signing import Signing
from gsrc_mav.model.scenario import load_scenario

from .conftest import PERFECT
from .test_proxy_sockets import running_proxy

V1, V2, HOVER = (2.0, 0.0, 0.0), (0.0, 3.0, 0.0), (0.0, 0.0, 0.0)
EPOCH = 1000.0              # small, so wall <-> emulated round-trips are exact to ~1e-13 s
REALISTIC = ["timing.tti=0.1", "emulation.time_scale=1", "link.t_rep=0.005"]


def _frame(v, t_gen: float, clock: SharedClock, mav) -> bytes:
    return cc_message(v, clock.boot_ms(t_gen)).pack(mav)


def _drive(kind: str):
    sc = load_scenario("realistic")
    sent: list[bytes] = []
    eg = EgressQueue(sc, kind, lambda data: sent.append(data) or True, EpochLatch(1.0, EPOCH),
                     refresh_hz=1e-3)   # no refresh in 1 s
    clock = SharedClock(EPOCH, 1.0)
    gcs = fr.dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    eg.start(clock.wall(0.0))
    eg.run_until_wall(clock.wall(0.2))
    eg.arrival(_frame(V1, 0.21, clock, gcs), 0.21, clock.wall(0.21))
    eg.arrival(_frame(V2, 0.25, clock, gcs), 0.25, clock.wall(0.25))
    eg.run_until_wall(clock.wall(0.6))
    return eg, sent


def test_vaqom_egress_feeds_the_fresher_command_first_then_the_older_one_for_its_remaining_budget():
    eg, sent = _drive("vaqom")
    got = [(round(e.t, 9), e.velocity, e.reason) for e in eg.emitted]
    assert got == [(0.0, HOVER, "tti_start"), (0.1, HOVER, "tti_start"), (0.2, HOVER, "tti_start"),
                   (0.21, V1, "arrival"), (0.25, V2, "arrival"), (0.3, V2, "tti_start"), (0.35, V1, "spent"),
                   (0.4, V1, "tti_start"), (0.41, HOVER, "spent"), (0.5, HOVER, "tti_start"),
                   (0.6, HOVER, "tti_start")]
    # The frames: velocity-only SET_POSITION_TARGET_LOCAL_NED (NED), stamped with the head's generation time.
    msgs = [fr.decode(d) for d in sent]
    assert len(msgs) == len(got)
    assert all(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.type_mask == 3527 for m in msgs)
    assert [(m.vx, m.vy, m.vz) for m in msgs[3:7]] == [V1, V2, V2, V1]
    assert [m.time_boot_ms for m in msgs[3:7]] == [210, 250, 250, 210]
    assert all(m.get_srcSystem() == 255 and m.get_srcComponent() == 240 for m in msgs)
    # The queue's dead-reckoned position: p_0 + 0.04 V1 + 0.1 V2 + 0.06 V1.
    assert list(eg.offboard.position) == pytest.approx([80.2, 80.3, 20.0])


def test_latest_egress_lets_the_newer_command_replace_the_executing_one_for_good():
    eg, _ = _drive("latest")
    got = [(round(e.t, 9), e.velocity, e.reason) for e in eg.emitted if e.t > 0.2]
    assert got == [(0.21, V1, "arrival"), (0.25, V2, "arrival"), (0.3, V2, "tti_start"), (0.35, HOVER, "spent"),
                   (0.4, HOVER, "tti_start"), (0.5, HOVER, "tti_start"), (0.6, HOVER, "tti_start")]


def test_egress_refresh_resends_the_head_between_reranks():
    sc = load_scenario("realistic")
    eg = EgressQueue(sc, "vaqom", lambda data: True, EpochLatch(1.0, EPOCH), refresh_hz=40.0)   # every 25 ms
    clock = SharedClock(EPOCH, 1.0)
    eg.start(clock.wall(0.0))
    for k in range(1, 9):           # the proxy's loop calls run_until_wall at least this often
        eg.run_until_wall(clock.wall(0.0125 * k))
    reasons = [e.reason for e in eg.emitted]
    # 0 ms TTI start; refresh at 25, 50, 75 ms; the TTI start at 100 ms re-ranks and restarts the refresh timer.
    assert reasons == ["tti_start", "refresh", "refresh", "refresh", "tti_start"]


def test_egress_frames_are_signed_with_the_proxys_key_and_verify_at_the_autopilot():
    key = bytes(range(32))
    sc = load_scenario("realistic")
    sent: list[bytes] = []
    eg = EgressQueue(sc, "vaqom", lambda d: sent.append(d) or True, EpochLatch(1.0, EPOCH), refresh_hz=1e-3,
                     signing=Signing(key, 7))
    clock = SharedClock(EPOCH, 1.0)
    eg.start(clock.wall(0.0))
    eg.run_until_wall(clock.wall(0.25))
    autopilot = fr.dialect.MAVLink(None)
    Signing(key).attach(autopilot)
    got = [autopilot.parse_buffer(d)[0] for d in sent]
    assert len(got) == 3 and all(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in got)
    assert autopilot.signing.goodsig_count == 3 and all(d[2] & 0x01 for d in sent)   # IFLAG_SIGNED


def test_proxy_with_vaqom_egress_sends_the_autopilot_the_hand_computed_velocity_order(tmp_path):
    """Over loopback sockets, real time: two commands generated 40 ms apart in one TTI (PERFECT channel)."""
    with running_proxy(tmp_path, [*REALISTIC, *PERFECT], radio_status_hz=0, egress_queue="vaqom",
                       egress_refresh_hz=50.0) as h:
        clock = h.clock
        t_now = clock.now()
        start = (int(t_now / 0.1) + 1) * 0.1 + 0.01        # 10 ms into the next TTI
        time.sleep(max(0.0, clock.wall(start) - time.time()))
        h.cc_now(V1)
        time.sleep(0.04)
        h.cc_now(V2)
        got = []
        end = time.time() + 0.45
        while time.time() < end:
            r = h.vehicle_recv(timeout=0.1)
            if r is not None:
                m = fr.decode(r[0])
                got.append((m.vx, m.vy, m.vz))
    # Read once the proxy's thread has stopped: it counts a setpoint just after sending it, so a summary taken
    # while it runs may trail the frames already received by one.
    summary = h.proxy.summary()
    order = [v for k, v in enumerate(got) if k == 0 or v != got[k - 1]]   # consecutive repeats (refresh) folded
    assert order == [HOVER, V1, V2, V1, HOVER], got        # hover at the TTI starts before F1
    assert summary["cc_delivered"] == 2 and summary["egress"]["arrivals"] == 2
    assert summary["egress"]["sent"] >= len(got) and summary["egress"]["sent_refresh"] > 0


def test_stub_without_a_queue_of_its_own_flies_the_vaqom_order_behind_the_egress(tmp_path):
    """The stub with queue 'hold' (a plain autopilot: the newest setpoint holds) behind a vaqom egress: its track
    shows the hand-computed order F1, F2, F1, hover, and it ends near p_0 + 0.04 V1 + 0.1 V2 + 0.06 V1."""
    import dataclasses
    import socket
    import threading

    from emulator.proxy import Proxy, ProxyConfig
    from vehicle_sim.runtime import Vehicle, VehicleConfig
    from vehicle_sim.track import read_track

    sc = load_scenario("realistic", PERFECT)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    veh_port = probe.getsockname()[1]
    probe.close()
    track = tmp_path / "track.jsonl"
    veh = Vehicle(sc, dataclasses.replace(sc.scheme("tucf"), queue="hold"),
                  VehicleConfig(listen=f"udpin:127.0.0.1:{veh_port}", track=str(track), failsafe_timeout=None))
    epoch = time.time()
    proxy = Proxy(ProxyConfig(scenario=sc, scheme="tucf", gcs="udpin:127.0.0.1:0",
                              vehicle=f"udpout:127.0.0.1:{veh_port}", epoch=epoch, radio_status_hz=0,
                              egress_queue="vaqom", egress_refresh_hz=20.0))
    proxy.open()
    threads = [threading.Thread(target=veh.run, daemon=True), threading.Thread(target=proxy.run, daemon=True)]
    for t in threads:
        t.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = fr.dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    clock = SharedClock(epoch, 1.0)
    d = fr.dialect
    try:
        to_proxy = proxy.gcs.local_address
        for cmd in (d.MAVLink_command_long_message(1, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
                    d.MAVLink_command_long_message(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)):
            gcs.sendto(cmd.pack(mav), to_proxy)
            time.sleep(0.05)
        start = (int(clock.now() / 0.1) + 1) * 0.1 + 0.01
        time.sleep(max(0.0, clock.wall(start) - time.time()))
        gcs.sendto(cc_message(V1, clock.boot_ms(clock.now())).pack(mav), to_proxy)
        time.sleep(0.04)
        gcs.sendto(cc_message(V2, clock.boot_ms(clock.now())).pack(mav), to_proxy)
        time.sleep(0.4)
        p_end = veh.offboard.position.copy()
    finally:
        proxy.request_stop("test", partial=False)
        veh.stop_requested = True
        for t in threads:
            t.join(5)
        proxy.close()
        gcs.close()
    assert not any(t.is_alive() for t in threads)
    flown = [tuple(r["v"]) for r in read_track(track) if r.get("event") == "arrival"]
    order = [v for k, v in enumerate(flown) if k == 0 or v != flown[k - 1]]
    assert order[-4:] == [V1, V2, V1, HOVER], flown
    # The egress's own dead reckoning is exactly p_0 + (0.2, 0.3, 0) (the test above); the stub flies each fresh
    # frame from when it reads it, and in one process the three threads share the GIL, which delays a frame by up
    # to a switch interval or two: 6 cm is 20-30 ms at 2-3 m/s.
    assert list(p_end) == pytest.approx([80.2, 80.3, 20.0], abs=0.06)
