"""The proxy over real loopback sockets: a fake GCS and a fake vehicle on free ports around it.

No test asserts a wall-clock duration (these machines are shared and loaded): a release is checked never to come
early and to be recorded as it happened, and every wait is for a condition, with a timeout only against a hang.
How late releases come is ``gsrc-mav bench link``'s to measure.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from emulator import frames as fr
from emulator.proxy import Proxy, ProxyConfig
from gsrc_mav.mavlink.clock import SharedClock
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.model.scenario import load_scenario

dialect = fr.dialect
WAIT = 10.0          # wall seconds a test waits for something that must happen (a hang, not a slow machine)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)      # Linux's value; Python does not export it


def wait_until(predicate, timeout: float = WAIT) -> bool:
    deadline = time.time() + timeout
    while not predicate():
        if time.time() > deadline:
            return False
        time.sleep(0.01)
    return True


def udp_socket(timeout=WAIT) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(timeout)
    # The kernel stamps each datagram on arrival, so the test reads the true arrival time even when this thread
    # wakes late (the proxy thread shares the GIL with it).
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    return s


def recv_stamped(s: socket.socket):
    data, anc, _, addr = s.recvmsg(65535, 1024)
    for level, kind, blob in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq", blob[:16])
            return data, sec + nsec * 1e-9, addr
    return data, time.time(), addr


class Harness:
    def __init__(self, proxy: Proxy, gcs: socket.socket, vehicle: socket.socket, trace: Path):
        self.proxy, self.gcs, self.vehicle, self.trace = proxy, gcs, vehicle, trace
        self.gcs_mav = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
        self.veh_mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
        self.vehicle_peer = None

    @property
    def clock(self) -> SharedClock:
        return self.proxy.clock

    def to_proxy(self, data: bytes) -> None:
        self.gcs.sendto(data, self.proxy.gcs.local_address)

    def cc_now(self, velocity=(3000.0, 2000.0, 0.0)) -> bytes:
        """A C&C frame stamped with the emulated time now, sent from the GCS side."""
        data = cc_message(velocity, self.clock.boot_ms(self.clock.now())).pack(self.gcs_mav)
        self.gcs_mav.seq = (self.gcs_mav.seq + 1) % 256    # as MAVLink.send does: a new frame, not a copy
        self.to_proxy(data)
        return data

    def vehicle_recv(self, timeout=WAIT):
        """(bytes, wall time) of the next datagram the vehicle gets, or None."""
        self.vehicle.settimeout(timeout)
        try:
            data, wall, addr = recv_stamped(self.vehicle)
        except TimeoutError:
            return None
        self.vehicle_peer = addr
        return data, wall

    def gcs_recv(self, timeout=WAIT):
        self.gcs.settimeout(timeout)
        try:
            return self.gcs.recvfrom(65535)[0]
        except TimeoutError:
            return None

    def trace_lines(self) -> list[dict]:
        return [json.loads(line) for line in self.trace.read_text().splitlines()] if self.trace.exists() else []


@contextmanager
def running_proxy(tmp_path, overrides=(), scheme="tucf", **kw):
    vehicle = udp_socket()
    gcs = udp_socket()
    sc = load_scenario("paper", list(overrides))
    cfg = ProxyConfig(scenario=sc, scheme=scheme, gcs="udpin:127.0.0.1:0",
                      vehicle=f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", seed=1, epoch=time.time(),
                      trace=str(tmp_path / "trace.jsonl"), **kw)
    proxy = Proxy(cfg)
    proxy.open()
    thread = threading.Thread(target=proxy.run, name="proxy", daemon=True)
    thread.start()
    try:
        yield Harness(proxy, gcs, vehicle, tmp_path / "trace.jsonl")
    finally:
        proxy.request_stop("test", partial=False)
        thread.join(5.0)
        proxy.close()
        gcs.close()
        vehicle.close()
        assert not thread.is_alive()


def test_cc_frame_reaches_vehicle_byte_identical_at_its_scheduled_time(tmp_path):
    with running_proxy(tmp_path, ["channel.power_dbm=40"], radio_status_hz=0) as h:
        sent, got = [], []
        for j in range(3):
            sent.append(h.cc_now((1000.0 * j, 0.0, 0.0)))
            got.append(h.vehicle_recv())        # the kernel's receive stamp is the arrival time
        wait_until(lambda: len(h.trace_lines()) == 3)
        lines = h.trace_lines()
    assert all(g is not None for g in got)
    assert [g[0] for g in got] == sent                      # unchanged bytes, in order, once each
    assert len(lines) == 3 and all(line["delivered"] for line in lines)
    for (_data, wall_rx), line in zip(got, lines):
        # Alg. 3 with K_max = 1: arrival = t_gen + t_CC of the single repetition, on the shared clock.
        rep = line["repetitions"][0]
        assert line["t_arrival"] == pytest.approx(line["t_gen"] + rep["t_cc"])
        scheduled = h.clock.wall(line["t_arrival"])
        assert line["wall_scheduled"] == pytest.approx(scheduled, abs=1e-6)
        # Never early (0.1 ms: the kernel's stamp against the proxy's clock reading), and the trace's release
        # error is the release as it happened: stamped after sendto returned, so after the kernel's receive stamp.
        assert wall_rx >= scheduled - 1e-4, line
        assert line["wall_release"] >= wall_rx - 1e-4, line
        assert line["release_error_wall_us"] == pytest.approx(1e6 * (line["wall_release"] - scheduled), abs=1e-3)
        assert line["release_error_wall_us"] >= 0


def test_lost_commands_never_arrive_and_radio_status_counts_them(tmp_path):
    with running_proxy(tmp_path, ["channel.power_dbm=-100"], scheme="gsrc", radio_status_hz=20) as h:
        for _ in range(5):
            h.cc_now()
        time.sleep(0.1)          # all 3 repetitions of each are drawn within 2 T_rep = 10 ms wall
        hb = dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(h.gcs_mav)
        h.to_proxy(hb)
        first = h.vehicle_recv()
        nothing = h.vehicle_recv(timeout=0.3)              # a lost command never comes, however long one waits
        radio = None
        deadline = time.time() + WAIT
        while time.time() < deadline:
            data = h.gcs_recv(timeout=0.5)
            if data is None:
                continue
            msgs = dialect.MAVLink(None).parse_buffer(data) or []
            rs = [m for m in msgs if m.get_type() == "RADIO_STATUS"]
            if rs and rs[-1].rxerrors == 5:
                radio = rs[-1]
                break
        lines = h.trace_lines()
    assert first is not None and first[0] == hb          # only the heartbeat got through
    assert nothing is None
    assert len(lines) == 5 and not any(line["delivered"] for line in lines)
    assert all(line["transmissions"] == 3 and line["t_arrival"] is None for line in lines)
    assert radio is not None
    assert radio.get_srcSystem() == 51 and radio.get_srcComponent() == 68
    assert radio.fixed == 10                              # repetitions beyond the first: 5 x (3 - 1)
    assert radio.rssi == 0                                # SNR ~ -85 dB: below the SiK scale


def test_repeated_command_is_delivered_once(tmp_path):
    # B = 100 kHz: t_CC ~ 450 µs > 2 T_rep, so all K_max = 3 repetitions go out and are decoded.
    with running_proxy(tmp_path, ["channel.bandwidth_hz=1.0e5", "channel.power_dbm=40"], scheme="gsrc",
                       radio_status_hz=0) as h:
        sent = []
        for _ in range(3):
            sent.append(h.cc_now())
            time.sleep(0.1)
        got = [g[0] for g in (h.vehicle_recv() for _ in range(3)) if g is not None]
        extra = h.vehicle_recv(timeout=0.4)                 # no second copy of any of them
        wait_until(lambda: len(h.trace_lines()) == 3)
        lines = h.trace_lines()
        summary = h.proxy.summary()
    assert got == sent and extra is None
    assert [line["transmissions"] for line in lines] == [3, 3, 3]
    assert all(sum(r["decoded"] for r in line["repetitions"]) == 3 for line in lines)
    assert summary["cc_delivered"] == 3 and summary["repetitions"] == 9


def test_other_traffic_passes_both_ways_unchanged(tmp_path):
    with running_proxy(tmp_path, radio_status_hz=0) as h:
        hb = dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(h.gcs_mav)
        prl = dialect.MAVLink_param_request_list_message(1, 1).pack(h.gcs_mav, force_mavlink1=True)
        h.to_proxy(hb + prl)
        down = h.vehicle_recv()
        lpn = dialect.MAVLink_local_position_ned_message(500, 81.0, 79.0, -20.0, 3000.0, 2000.0, 0.0)
        up = lpn.pack(h.veh_mav) + dialect.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3).pack(h.veh_mav)
        h.vehicle.sendto(up, h.vehicle_peer)
        back = h.gcs_recv()
        # The counters trail the frames they count (a frame is counted once sendto returned).
        wait_until(lambda: h.proxy.summary()["frames_vehicle_to_gcs"] == 2)
        summary = h.proxy.summary()
        tracked = h.proxy.link.positions.p.copy()
    assert down is not None and down[0] == hb + prl
    assert back == up
    assert summary["frames_gcs_to_vehicle"] == 2 and summary["frames_vehicle_to_gcs"] == 2
    assert summary["position_reports"] == 1
    assert tracked.tolist() == [81.0, 79.0, 20.0]            # NED z = -20 is paper z = +20


def test_malformed_datagrams_are_counted_and_dropped_while_traffic_continues(tmp_path):
    with running_proxy(tmp_path, radio_status_hz=0) as h:
        hb = dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(h.gcs_mav)
        broken = bytearray(hb)
        broken[-1] ^= 0xFF
        h.to_proxy(b"\x00\x01not mavlink at all")
        h.to_proxy(bytes(broken))
        h.to_proxy(b"")
        h.to_proxy(hb)
        got = h.vehicle_recv()
        h.vehicle.sendto(b"\xfd\x09garbage", h.vehicle_peer)
        h.vehicle.sendto(hb, h.vehicle_peer)
        back = h.gcs_recv()
        wait_until(lambda: h.proxy.summary()["malformed_dropped_vehicle"] == 1)
        summary = h.proxy.summary()
    assert got is not None and got[0] == hb
    assert back == hb
    assert summary["malformed_dropped_gcs"] == 2
    assert summary["malformed_dropped_vehicle"] == 1
    assert summary["frames_gcs_to_vehicle"] == 1


def _mavlogdump(path: Path) -> str:
    exe = Path(sys.executable).with_name("mavlogdump.py")
    out = subprocess.run([sys.executable, str(exe), str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_cli_proxy_takes_epoch_from_first_cc_writes_files_and_marks_sigterm_partial(tmp_path):
    vehicle = udp_socket()
    gcs = udp_socket()
    cmd = [sys.executable, "-m", "gsrc_mav", "proxy", "--scheme", "tucf", "--set", "channel.power_dbm=40",
           "--gcs", "udpin:127.0.0.1:0", "--vehicle", f"udpout:127.0.0.1:{vehicle.getsockname()[1]}",
           "--seed", "3", "--trace", str(tmp_path / "trace.jsonl"), "--summary", str(tmp_path / "summary.json"),
           "--tlog-dir", str(tmp_path), "--radio-status-hz", "5"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = proc.stderr.readline()
        assert "ready" in line, line
        port = int(line.split("(bound 127.0.0.1:")[1].split(")")[0])
        mav = dialect.MAVLink(None, srcSystem=255, srcComponent=190)
        cc = cc_message((3000.0, 2000.0, 0.0), 400).pack(mav)    # generated 400 wall ms after the epoch
        gcs.sendto(cc, ("127.0.0.1", port))
        got = vehicle.recvfrom(65535)[0]
        time.sleep(0.3)                                           # at least one RADIO_STATUS
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        gcs.close()
        vehicle.close()
    assert got == cc
    assert proc.returncode == 143                   # 128 + SIGTERM, as a shell reports it
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["partial"] is True and summary["stopped_by"] == "SIGTERM"
    assert summary["cc_received"] == summary["cc_delivered"] == 1
    trace = [json.loads(x) for x in (tmp_path / "trace.jsonl").read_text().splitlines()]
    assert len(trace) == 1 and trace[0]["delivered"] and trace[0]["i"] == 5      # t_gen = 4 ms -> i = 5
    assert trace[0]["t_gen"] == pytest.approx(0.004)
    assert "SET_POSITION_TARGET_LOCAL_NED" in _mavlogdump(tmp_path / "proxy-vehicle.tlog")
    gcs_dump = _mavlogdump(tmp_path / "proxy-gcs.tlog")
    assert "SET_POSITION_TARGET_LOCAL_NED" in gcs_dump and "RADIO_STATUS" in gcs_dump


def _trace_writer(tmp_path, wall, backlog_max=None):
    from emulator.trace import TraceWriter

    kw = {} if backlog_max is None else {"backlog_max": backlog_max}
    return TraceWriter(tmp_path / "t.jsonl", lambda cmd: f'{{"n": {cmd.n}}}', lambda: wall[0], **kw)


class _Final:
    def __init__(self, n, delivered=True):
        self.n, self.delivered = n, delivered


def test_trace_lines_wait_for_a_clear_moment_but_never_longer_than_the_flush_interval(tmp_path):
    # Releases first: with a deadline nearer than TRACE_MARGIN_S no trace line is written, unless the flush is
    # overdue, and then TRACE_FORCED lines; on close every line is written. Driven by an injected clock.
    from emulator import trace as tr

    wall = [1e9]
    w = _trace_writer(tmp_path, wall)
    for k in range(40):
        w.add(_Final(k))
    w.slack(wall[0], next_deadline=wall[0])            # a deadline now: nothing written
    assert w.lines_written == 0 and len(w.backlog) == 40
    wall[0] += tr.TRACE_FLUSH_S
    w.slack(wall[0], next_deadline=wall[0])            # the flush is overdue: TRACE_FORCED lines regardless
    assert w.lines_written == tr.TRACE_FORCED
    w.slack(wall[0], next_deadline=None)               # nothing due: the rest goes out
    assert w.lines_written == 40 and not w.backlog
    w.close()
    assert [json.loads(line)["n"] for line in (tmp_path / "t.jsonl").read_text().splitlines()] == list(range(40))


def test_trace_backlog_is_bounded_and_counts_the_lines_it_drops(tmp_path):
    # A flood makes commands final faster than lines are written: past the bound the newest lines are dropped
    # and counted (how many were delivered too); the lines kept are the oldest, in order.
    wall = [1e9]
    w = _trace_writer(tmp_path, wall, backlog_max=10)
    for k in range(25):
        w.add(_Final(k, delivered=k % 3 == 0))
    assert len(w.backlog) == 10
    w.close()
    assert [json.loads(line)["n"] for line in (tmp_path / "t.jsonl").read_text().splitlines()] == list(range(10))
    # dropped: 10..24, of which 12, 15, 18, 21, 24 delivered
    assert w.summary() == {"lines_written": 10, "lines_dropped": 15, "lines_dropped_delivered": 5, "backlog_max": 10}


def test_a_datagram_the_dead_vehicle_left_queued_does_not_close_the_gap_its_restart_does():
    # The race a loaded proxy ran into: the vehicle dies with a datagram of its own still queued at the proxy, the
    # next C&C is refused (the gap opens), and only then is the queue read. Its kernel stamp is older than the gap,
    # so it does not close it; the restarted vehicle's first datagram does.
    from emulator.gaps import GapTracker
    from gsrc_mav.benchmarks.harness import free_port
    from gsrc_mav.mavlink.endpoint import Endpoint

    port = free_port()
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", port))
    ep = Endpoint(f"udpout:127.0.0.1:{port}", 255, 190)
    gaps = GapTracker()
    try:
        assert ep.send(b"hello") is not None
        _, proxy_addr = veh.recvfrom(64)
        # Linux turns arrival stamping on for the whole host a moment after the first socket asks for it (deferred
        # work); until then a datagram is stamped when read. Wait until a probe read 20 ms late carries its arrival.
        for _ in range(100):
            veh.sendto(b"probe", proxy_addr)
            time.sleep(0.02)
            probe = ep.recv_stamped()
            if probe and time.time() - probe[0][0] >= 0.015:
                break
        else:
            raise AssertionError("no kernel arrival stamps on this host")
        veh.sendto(b"last words", proxy_addr)
        time.sleep(0.05)            # queued at the proxy's socket, not read
        veh.close()
        for _ in range(500):        # the kernel's port-unreachable comes back to a later send (ICMP is rate-limited)
            ep.send(b"into the gap")
            if ep.refused:
                break
            time.sleep(0.01)
        assert ep.refused >= 1, (ep.send_errors, ep.last_error)
        gaps.refused(time.time(), ep.refused)
        stale = ep.recv_stamped()
        assert [d for _, d in stale] == [b"last words"], stale
        assert ep.kernel_stamps and stale[0][0] < gaps.opened_kernel_time, (stale, gaps.opened_kernel_time)
        assert not gaps.heard(time.time(), stale[0][0]) and gaps.open is not None
        veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        veh.bind(("127.0.0.1", port))
        veh.sendto(b"back", proxy_addr)
        fresh = []
        for _ in range(500):
            fresh = ep.recv_stamped()
            if fresh:
                break
            time.sleep(0.01)
        assert [d for _, d in fresh] == [b"back"], fresh
        assert gaps.heard(time.time(), fresh[0][0])
        assert gaps.open is None and gaps.gaps[0]["duration_s"] > 0
    finally:
        veh.close()
        ep.close()
