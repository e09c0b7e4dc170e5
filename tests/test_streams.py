"""TCP endpoints are byte streams: frames split across reads arrive, many frames in one read all arrive, garbage
between frames is counted and skipped, a peer that disconnects and comes back is served again, and every process
on TCP exits cleanly (summary written, 130 on SIGINT). In-process tests drive ``Endpoint`` and the framer's
``StreamJoiner`` directly; the rest start ``gsrc-mav`` processes on free loopback ports, and MAVProxy and MAVSDK
connect to the vehicle stub over TCP. Every process started is stopped, however a test ends. No wall-clock
duration is asserted: each wait is a generous bound on something that must happen, never a measurement.
"""

from __future__ import annotations

import contextlib
import json
import random
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from emulator import frames as fr
from gsrc_mav.mavlink import framing, fuzz
from gsrc_mav.mavlink import transport as transport_mod
from gsrc_mav.mavlink.endpoint import Endpoint
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.mavlink.fuzz import Corpus, expected
from gsrc_mav.mavlink.transport import ACCEPT_BACKOFF_FIRST, RECONNECT_FIRST, RECONNECT_MAX
from vehicle_sim.params import default_params

from .conftest import PERFECT


def waiting(end: float, what: str) -> None:
    """A wait loop's guard against a hang, not a timing assertion: past ``end``, fail naming what never came."""
    if time.time() >= end:
        pytest.fail(f"gave up waiting: {what}")


ROOT = Path(__file__).resolve().parent.parent
PY = [sys.executable, "-m", "gsrc_mav"]
N_PARAMS_ARDUPILOT = len(default_params("ardupilot", 1, 3.0, 1.0))


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def packer(sysid=255, compid=190):
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def pack(msg) -> bytes:
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return bytes(data)
    return pack


def param_read(pack, name: str) -> bytes:
    return pack(m.MAVLink_param_request_read_message(1, 1, name.encode(), -1))


def heartbeats(n: int) -> list[bytes]:
    pack = packer()
    return [pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, i, 0, 3)) for i in range(n)]


def drain(ep: Endpoint, until, timeout: float = 10.0) -> list:
    """Frames ``ep`` receives until ``until(frames)`` holds (or ``timeout`` passes: the caller's assert fails)."""
    got = []
    end = time.time() + timeout
    while time.time() < end and not until(got):
        ep.wait(min(end, time.time() + 0.05))
        got += [msg for _, msg in ep.receive()]
    return got


# ---- the framer: StreamJoiner ----------------------------------------------------------------------------

def test_whole_consumes_what_a_stream_scan_consumes():
    rng = random.Random(5)
    good = b"".join(heartbeats(6))
    for _ in range(300):
        buf = bytearray(good)
        for _ in range(rng.randrange(4)):            # garbage, false magic bytes, bit flips
            at = rng.randrange(len(buf) + 1)
            buf[at:at] = bytes(rng.choice([0xFD, 0xFE, rng.randrange(256)]) for _ in range(rng.randrange(1, 9)))
        cut = rng.randrange(len(buf) + 1)
        part = bytes(buf[:cut])
        assert framing.whole(part) == fr.scan(part, stream=True)[2]


def test_a_stream_cut_anywhere_gives_the_frames_of_the_stream_scanned_whole():
    """Every frame arrives whatever the read boundaries, garbage between frames is counted as stray bytes, and the
    joined units scanned as datagrams find exactly what one scan of the whole stream finds."""
    frames = heartbeats(5)
    garbage = b"\x00\x01junk\x02"
    stream = frames[0] + frames[1] + garbage + frames[2] + frames[3] + garbage + frames[4]
    expect, bad_whole, _ = fr.scan(stream)
    assert [stream[f.start:f.end] for f in expect] == frames and bad_whole == 2     # hand count: two garbage runs
    rng = random.Random(1)
    cuts_list = [[k] for k in range(1, len(stream))]                        # every split in two reads
    cuts_list += [sorted(rng.sample(range(1, len(stream)), 12)) for _ in range(200)]   # many small reads
    cuts_list.append(list(range(1, len(stream))))                           # one byte per read
    for cuts in cuts_list:
        reads = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
        joiner = framing.StreamJoiner()
        units = joiner.units(reads)
        got, reasons = [], {}
        for u in units:
            found, _, _ = fr.scan(u, reasons=reasons)
            got += [u[f.start:f.end] for f in found]
        assert got == frames, cuts
        assert reasons.get(fr.TRUNCATED, 0) == 0 and reasons.get(fr.STRAY_BYTES, 0) >= 2, cuts
        assert not joiner.buf


def noisy_stream(rng: random.Random, n_frames: int = 30) -> bytes:
    """Valid frames with random garbage between some of them, magic bytes (false frame starts) included."""
    out = bytearray()
    for f in heartbeats(n_frames):
        if rng.random() < 0.4:
            out += bytes(rng.choice([0xFD, 0xFE, rng.randrange(256)]) for _ in range(rng.randrange(1, 40)))
        out += f
    return bytes(out)


def random_reads(rng: random.Random, data: bytes) -> list[bytes]:
    cuts = sorted(rng.sample(range(1, len(data)), rng.randrange(1, 40)))
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)])]


def test_joined_reads_of_a_noisy_stream_find_what_one_scan_of_the_whole_stream_finds():
    rng = random.Random(11)
    for _ in range(100):
        stream = noisy_stream(rng)
        expect = [stream[f.start:f.end] for f in fr.scan(stream)[0]]
        units = framing.StreamJoiner().units(random_reads(rng, stream))
        assert b"".join(units) == stream[:framing.whole(stream)]
        assert [u[f.start:f.end] for u in units for f in fr.scan(u)[0]] == expect


def test_the_endpoint_parses_a_noisy_stream_as_pymavlink_parses_it_whole():
    """Over a real TCP connection, written in random pieces: the frames the endpoint gives are those of one
    pymavlink parse of the whole stream (the reference), whatever the read boundaries."""
    rng = random.Random(3)
    stream = b"".join(noisy_stream(rng) for _ in range(5)) + heartbeats(1)[0] * 2  # the last frames settle any
    ref = m.MAVLink(None)                                                      # false frame start before them
    ref.robust_parsing = True
    expect = [(x.get_seq(), x.custom_mode) for x in ref.parse_buffer(stream) if x.get_type() == "HEARTBEAT"]
    with tcpin_endpoint() as (ep, port), connect(port) as c:
        for piece in random_reads(rng, stream):
            c.sendall(piece)
        got = drain(ep, lambda g: len(g) >= len(expect))
        seen = [(x.get_seq(), x.custom_mode) for x in got]
        assert seen == expect and ep.bad_frames >= 1
        assert "truncated" not in ep.bad_reasons and "undecodable" not in ep.bad_reasons and ep.mav.buf_len() == 0


def test_each_datagram_parsed_frame_by_frame_gives_what_a_fresh_pymavlink_parser_of_it_gives():
    """The fuzz corpus (garbage, cut-off frames, bad CRC, length and flags, MAVLink 1 and 2 mixed, unknown ids, up
    to 64 KB): the endpoint parses each whole frame alone, and finds the frames and rejections that a fresh
    pymavlink parser of the whole datagram finds (gsrc_mav.mavlink.fuzz.expected); its parser holds nothing after
    any datagram."""
    corpus = Corpus(np.random.default_rng(17), side="vehicle")
    ep = Endpoint("udpin:127.0.0.1:0", 255, 190)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    kinds = set()
    try:
        for _ in range(300):
            kind, data = corpus.datagram()
            kinds.add(kind)
            want = expected(data)
            before = (ep.bad_frames, ep.unknown_frames)
            tx.sendto(data, ep.local_address)
            assert ep.wait(time.time() + 5)
            got = [bytes(msg.get_msgbuf()) for _, msg in ep.receive()]
            assert got == [f for f, mid in want.frames if mid in m.mavlink_map], kind     # the rest: unknown ids
            assert ep.bad_frames - before[0] == want.bad, kind
            assert ep.unknown_frames - before[1] == len(want.frames) - len(got), kind
            assert ep.mav.buf_len() == 0
        assert kinds == set(fuzz.KINDS)
    finally:
        tx.close()
        ep.close()


def test_a_frame_cut_off_by_the_connection_end_is_truncated_not_joined_to_the_next_connection():
    a, b = heartbeats(2)
    joiner = framing.StreamJoiner()
    units = joiner.units([a + b[:7], None, b])
    reasons = {}
    found = [u[f.start:f.end] for u in units for f in fr.scan(u, reasons=reasons)[0]]
    assert found == [a, b] and reasons == {fr.TRUNCATED: 1}


def test_a_datagram_is_still_a_unit():
    """UDP keeps its rule: a frame cut at a datagram's end is counted and dropped there."""
    a, b = heartbeats(2)
    reasons = {}
    found, bad, _ = fr.scan(a + b[:7], reasons=reasons)
    assert [f.end - f.start for f in found] == [len(a)] and bad == 1 and reasons == {fr.TRUNCATED: 1}


# ---- messages over TCP, in process ------------------------------------------------------------------------

@contextlib.contextmanager
def tcpin_endpoint():
    port = free_tcp_port()
    ep = Endpoint(f"tcpin:127.0.0.1:{port}", 1, 1)
    try:
        yield ep, port
    finally:
        ep.close()


def connect(port: int) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", port), timeout=5)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def test_frames_split_across_reads_many_in_one_read_and_garbage_between_all_handled():
    frames = heartbeats(40)
    with tcpin_endpoint() as (ep, port), connect(port) as c:
        # byte by byte, each byte read before the next is written
        got = []
        for k, byte in enumerate(frames[0], 1):
            c.sendall(bytes([byte]))
            got += drain(ep, lambda g, k=k: ep.transport.bytes_read >= k)
        assert ep.transport.bytes_read == len(frames[0])
        assert len(got) == 1 and got[0].custom_mode == 0
        # 20 frames in one write, then garbage between frames
        c.sendall(b"".join(frames[1:21]))
        got += drain(ep, lambda g: len(g) >= 20)
        c.sendall(b"".join(f + b"\x00garbage" for f in frames[21:40]))
        got += drain(ep, lambda g: len(g) >= 19)
        assert ep.frames_in == 40
        assert [msg.custom_mode for msg in got] == list(range(40))
        assert ep.bad_reasons == {"stray_bytes": 19} and ep.bad_frames == 19


def test_a_peer_that_disconnects_mid_frame_and_reconnects_is_served_again():
    a, b, c_ = heartbeats(3)
    with tcpin_endpoint() as (ep, port):
        with connect(port) as c:
            c.sendall(a + b[:9])
            assert len(drain(ep, lambda g: len(g) >= 1)) == 1
            assert ep.peer is not None
            pack = packer(1, 1)
            assert ep.send(pack(m.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3)))
        drain(ep, lambda g: ep.transport.ended >= 1)
        assert ep.transport.ended == 1 and ep.peer is None
        assert ep.bad_reasons == {"truncated": 1}          # b's head, never joined to the next connection's bytes
        with connect(port) as c:
            c.sendall(c_)
            got = drain(ep, lambda g: len(g) >= 1)
            assert [msg.get_seq() for msg in got] == [2]
            assert ep.send(pack(m.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3)))
            c.settimeout(5)
            assert c.recv(100)[0] == framing.MAGIC_V2          # the new peer is answered
        assert ep.stream_counts()["connections"] == 2


def test_a_newer_connection_replaces_the_current_one():
    a, b = heartbeats(2)
    with tcpin_endpoint() as (ep, port), connect(port) as first:
        first.sendall(a)
        assert len(drain(ep, lambda g: len(g) >= 1)) == 1
        with connect(port) as second:
            second.sendall(b)
            got = drain(ep, lambda g: len(g) >= 1)
            assert [msg.get_seq() for msg in got] == [1]
            assert ep.stream_counts() == {"connections": 2, "connections_ended": 1, "connects_refused": 0,
                                          "accept_errors": 0, "flush_errors": 0, "connected": True}


def test_a_replaced_connection_ends_before_the_new_peers_first_bytes():
    """Waits and keep_up (what the proxy's loop and the runtimes call between reads) replace nothing: the newer
    connection is taken in a read, after the current one, and the old connection's end comes before the new peer's
    first bytes. Its first read is a frame's head, which the end must not cut off as truncated (a peer that
    reconnected and split its first request went unanswered)."""
    a, b = heartbeats(2)
    with tcpin_endpoint() as (ep, port), connect(port) as first:
        first.sendall(a)
        assert len(drain(ep, lambda g: len(g) >= 1)) == 1
        with connect(port) as second:
            second.sendall(b[:7])
            for _ in range(3):
                assert ep.wait(time.time() + 5)          # readable: the listener holds the new connection
                ep.keep_up()
            assert ep.stream_counts()["connections"] == 1
            got = drain(ep, lambda g: ep.transport.bytes_read >= len(a) + 7)
            assert got == [] and ep.stream_counts()["connections"] == 2     # the head alone: no frame yet
            second.sendall(b[7:])
            got = drain(ep, lambda g: len(g) >= 1)
            assert [msg.get_seq() for msg in got] == [1] and "truncated" not in ep.bad_reasons


RECONNECT_TRIES = 30


def last_words(pack, value: float) -> bytes:
    """A peer's last write before it closes: HEARTBEAT + PARAM_SET(RTL_ALT = value)."""
    return (pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            + pack(m.MAVLink_param_set_message(1, 1, b"RTL_ALT", value, m.MAV_PARAM_TYPE_REAL32)))


def test_a_closed_peers_last_frame_comes_before_the_next_peers_whatever_the_call_order():
    """A peer writes its last frame and closes, a new peer connects and writes at once; the endpoint is then waited
    on and kept up (the proxy's order: keep_up before the read) before it is read. Every time, both frames come, the
    old peer's first, on the message layer and on the proxy's byte path."""
    pack = packer()
    for k in range(RECONNECT_TRIES):
        with tcpin_endpoint() as (ep, port):
            with connect(port) as c:
                c.sendall(heartbeats(1)[0])
                drain(ep, lambda g: len(g) >= 1)
            with connect(port) as old:
                old.sendall(last_words(pack, 2000.0 + k))
            with connect(port) as new:
                new.sendall(param_read(pack, "RTL_ALT"))
                assert ep.wait(time.time() + 5)
                ep.keep_up()
                if k % 2:
                    got = drain(ep, lambda g: len(g) >= 3)
                    assert [x.get_type() for x in got] == ["HEARTBEAT", "PARAM_SET", "PARAM_REQUEST_READ"], k
                    assert got[1].param_value == 2000.0 + k and ep.bad_frames == 0
                else:
                    units = []
                    end = time.time() + 10
                    while sum(len(fr.scan(u)[0]) for u in units) < 3:
                        waiting(end, "the three frames on the byte path")
                        ep.wait(time.time() + 0.05)
                        units += ep.recv()
                    ids = [f.msgid for u in units for f in fr.scan(u)[0]]
                    assert ids == [fr.MSG_ID["HEARTBEAT"], fr.MSG_ID["PARAM_SET"], fr.MSG_ID["PARAM_REQUEST_READ"]]


def test_a_write_to_a_reset_peer_is_counted_once_as_a_flush_error():
    """A peer that reads nothing fills the kernel's buffers (the rest waits in the backlog), then resets: the
    backlog's write fails, is counted once (not at every pass), and the backlog is dropped; its end is read next."""
    frame = heartbeats(1)[0]
    with tcpin_endpoint() as (ep, port), connect(port) as c:
        c.sendall(frame)
        drain(ep, lambda g: len(g) >= 1)
        sent = 0
        while not ep.transport.backlog:
            assert ep.send(frame) is not None
            sent += 1
            assert sent < 1_000_000, "the kernel took everything"
        c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        c.close()                                  # an RST: the unread bytes are thrown away
        end = time.time() + 10
        while ep.transport.flush_errors == 0:
            waiting(end, "the backlog's write to fail")
            ep.keep_up()
        for _ in range(5):
            ep.keep_up()
        assert ep.stream_counts()["flush_errors"] == 1 and not ep.transport.backlog
        drain(ep, lambda g: ep.transport.ended >= 1)
        assert ep.stream_counts()["connected"] is False and ep.send(frame) is None and ep.send_errors == 0


def test_a_failed_accept_is_counted_and_rests_instead_of_spinning(tmp_path):
    """With no descriptor left (RLIMIT_NOFILE lowered, in a child process so this one keeps its limit) a waiting
    connection cannot be accepted: each failure is counted, the listener rests (ACCEPT_BACKOFF_FIRST, doubling),
    so a loop of waits makes a bounded number of attempts and passes per second of wall instead of spinning; once
    a descriptor is free again, the peer is served."""
    script = tmp_path / "emfile.py"
    script.write_text(textwrap.dedent("""
        import json, os, resource, sys, time
        from gsrc_mav.mavlink.endpoint import Endpoint
        ep = Endpoint(sys.argv[1], 1, 1)
        spare = []
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 8, hard))
        try:
            while True:
                spare.append(os.open(os.devnull, os.O_RDONLY))
        except OSError:
            pass
        print("ready", flush=True)
        sys.stdin.readline()                      # the peer has connected
        passes, start = 0, time.time()
        while time.time() - start < 1.5:
            ep.wait(time.time() + 0.5)
            ep.receive()
            passes += 1
        wall = time.time() - start
        failed = ep.stream_counts()["accept_errors"]
        os.close(spare.pop())
        got, end = [], time.time() + 10
        while not got and time.time() < end:
            ep.wait(time.time() + 0.1)
            got += ep.receive()
        print(json.dumps({"wall": wall, "passes": passes, "failed": failed, "counts": ep.stream_counts(),
                          "got": [x.get_type() for _, x in got], "last_error": ep.last_error}), flush=True)
    """))
    port = free_tcp_port()
    child = subprocess.Popen([sys.executable, str(script), f"tcpin:127.0.0.1:{port}"], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        with connect(port) as c:                  # completes in the kernel's backlog: accept() is what fails
            c.sendall(heartbeats(1)[0])
            child.stdin.write("go\n")
            child.stdin.flush()
            out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert out.strip(), err
    r = json.loads(out.strip().splitlines()[-1])
    bound = 1 + r["wall"] / ACCEPT_BACKOFF_FIRST     # attempts ACCEPT_BACKOFF_FIRST apart at the closest
    assert 1 <= r["failed"] <= bound and r["last_error"] == "EMFILE", r
    assert r["passes"] <= 2 * bound + r["wall"] / 0.5 + 2, r        # a wait returns on an attempt or its timeout
    assert r["got"] == ["HEARTBEAT"] and r["counts"]["connections"] == 1, (r, err)


def test_an_outgoing_connection_reconnects_with_a_bounded_back_off(monkeypatch):
    port = free_tcp_port()
    # The endpoint's clock stands still, so each scheduled wait is read exactly: retry_at - NOW.
    NOW = 1000.0
    monkeypatch.setattr(transport_mod, "time", SimpleNamespace(time=lambda: NOW))
    ep = Endpoint(f"tcp:127.0.0.1:{port}")          # nobody listens yet: refused, never raised
    try:
        assert ep.stream_counts()["connected"] is False
        assert ep.send(heartbeats(1)[0]) is None and ep.last_error == "not connected" and ep.send_errors == 0
        waits = []
        for _ in range(7):
            end = time.time() + 5
            while ep.transport.sock is not None:             # the attempt in progress: settled as refused
                waiting(end, "the connection attempt to be refused")
                ep.keep_up()
            waits.append(ep.transport.retry_at - NOW)
            ep.transport.retry_at = 0.0                      # the next attempt due now
            ep.keep_up()
        # Each refusal doubles the wait, up to RECONNECT_MAX.
        expect = [min(RECONNECT_FIRST * 2 ** k, RECONNECT_MAX) for k in range(7)]
        assert waits == pytest.approx(expect) and expect[-1] == RECONNECT_MAX
        assert ep.transport.connects_refused >= 7 and ep.refused == ep.transport.connects_refused
        monkeypatch.undo()
        srv = socket.create_server(("127.0.0.1", port))
        try:
            ep.transport.retry_at = 0.0
            drain(ep, lambda g: ep.transport.up, timeout=10.0)
            conn, _ = srv.accept()
            assert ep.transport.backoff == RECONNECT_FIRST            # reset once connected
            assert ep.send(heartbeats(1)[0])
            conn.settimeout(5)
            assert conn.recv(100)[0] == framing.MAGIC_V2
            conn.close()                                          # the peer goes: connect again, unasked,
            drain(ep, lambda g: ep.transport.ended >= 1)
            # RECONNECT_FIRST after the loss
            assert ep.transport.sock is None and ep.transport.backoff == 2 * RECONNECT_FIRST
            drain(ep, lambda g: ep.stream_counts()["connections"] >= 2, timeout=10.0)
            conn2, _ = srv.accept()
            conn2.sendall(heartbeats(1)[0])
            assert len(drain(ep, lambda g: len(g) >= 1)) == 1
            conn2.close()
        finally:
            srv.close()
    finally:
        ep.close()


def test_kernel_drop_counters_only_where_the_socket_kind_has_them():
    with tcpin_endpoint() as (ep, _):
        assert ep.kernel_drops() is None and ep.stream_counts()["connections"] == 0
    udp = Endpoint(f"udpin:127.0.0.1:{free_tcp_port()}")
    try:
        assert udp.kernel_drops() == transport_mod.udp_kernel_drops(udp.transport.sock) and udp.stream_counts() is None
    finally:
        udp.close()


# ---- processes ----------------------------------------------------------------------------------------------

class Procs:
    """Processes a test starts; every one is stopped on the way out (SIGINT, then SIGKILL)."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, args, **kw) -> subprocess.Popen:
        p = subprocess.Popen(args, cwd=ROOT, stdout=kw.pop("stdout", subprocess.DEVNULL),
                             stderr=kw.pop("stderr", subprocess.PIPE), **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str]:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        err = p.stderr.read().decode("utf-8", "replace") if p.stderr else ""
        return p.returncode, err

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.kill()
                p.wait()
            for f in (p.stdout, p.stderr, p.stdin):
                if f is not None:
                    f.close()


@pytest.fixture
def procs():
    ps = Procs()
    try:
        yield ps
    finally:
        ps.close()


def wait_listening(port: int, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        assert proc.poll() is None, proc.stderr.read().decode()
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return          # (the vehicle counts this probe as a connection that ended)
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listening on {port}")


def vehicle(procs, port: int, out: Path, *extra) -> subprocess.Popen:
    v = procs.start(PY + ["vehicle", "--listen", f"tcpin:127.0.0.1:{port}", "--out", str(out), *extra])
    wait_listening(port, v)
    return v


def ask(c: socket.socket, frame: bytes, split: bool) -> bool:
    """PARAM_REQUEST_READ sent whole or in two writes 0.1 s apart; True if a PARAM_VALUE answered it."""
    if split:
        c.sendall(frame[:7])
        time.sleep(0.1)
        c.sendall(frame[7:])
    else:
        c.sendall(frame)
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    c.settimeout(0.1)
    end = time.time() + 5.0
    while time.time() < end:
        try:
            data = c.recv(4096)
        except TimeoutError:
            continue
        if not data:
            return False
        if any(msg.get_type() == "PARAM_VALUE" for msg in parser.parse_buffer(data) or []):
            return True
    return False


def assert_clean_exit(rc: int, err: str, summary: Path) -> dict:
    assert rc == 130, err
    assert "Traceback" not in err, err
    s = json.loads(summary.read_text())
    assert s["partial"] is True and s["stopped_by"] == "SIGINT"
    return s


@pytest.mark.timeout(120)
def test_vehicle_on_tcp_answers_split_and_batched_requests_serves_a_reconnect_and_exits_130(tmp_path, procs):
    port = free_tcp_port()
    v = vehicle(procs, port, tmp_path)
    pack = packer()
    with connect(port) as c:
        assert sum(ask(c, param_read(pack, "SYSID_THISMAV"), split=False) for _ in range(5)) == 5
        assert sum(ask(c, param_read(pack, "SYSID_THISMAV"), split=True) for _ in range(5)) == 5
        # 20 requests in one write: 20 answers
        names = [p for p in default_params("ardupilot", 1, 3.0, 1.0)][:5] * 4
        c.sendall(b"".join(param_read(pack, n) for n in names))
        parser = m.MAVLink(None)
        values = []
        c.settimeout(0.2)
        end = time.time() + 10
        while len(values) < 20 and time.time() < end:
            with contextlib.suppress(TimeoutError):
                values += [x for x in parser.parse_buffer(c.recv(65536)) or [] if x.get_type() == "PARAM_VALUE"]
        assert [x.param_id for x in values] == names
    with connect(port) as c:           # the peer comes back on a new connection: served again
        assert ask(c, param_read(pack, "SYSID_THISMAV"), split=True)
    rc, err = procs.stop(v)
    s = assert_clean_exit(rc, err, tmp_path / "vehicle.json")
    assert s["kernel_drops"] is None
    assert s["stream"]["connections"] >= 3      # the probe and the two sessions
    assert s["params_sent"] >= 5 + 5 + 20 + 1 and s["bad_frames"] == 0


def first_param_value(c: socket.socket, name: str, timeout: float = 5.0) -> float | None:
    """The value of the first PARAM_VALUE named ``name`` that ``c`` reads (None: none came in ``timeout``)."""
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    c.settimeout(0.1)
    end = time.time() + timeout
    while time.time() < end:
        with contextlib.suppress(TimeoutError):
            data = c.recv(65536)
            if not data:
                return None
            for x in parser.parse_buffer(data) or []:
                if x.get_type() == "PARAM_VALUE" and x.param_id == name:
                    return x.param_value
    return None


@pytest.mark.timeout(180)
def test_a_peers_last_frame_before_it_closed_is_answered_before_the_next_peer_reads(tmp_path, procs):
    """The vehicle on tcpin: a peer sends HEARTBEAT + PARAM_SET(RTL_ALT = v) and closes, a new peer connects at
    once and reads RTL_ALT back, RECONNECT_TRIES times with a new v each: every try reads its own v (the old code
    dropped the old socket unread when a wait accepted the new peer first: 4 and 5 tries in 30 read theirs)."""
    port = free_tcp_port()
    v = vehicle(procs, port, tmp_path)
    pack = packer()
    got = []
    for k in range(RECONNECT_TRIES):
        value = 2000.0 + 10 * k
        with connect(port) as old:
            old.sendall(last_words(pack, value))
        with connect(port) as new:
            new.sendall(param_read(pack, "RTL_ALT"))
            got.append((value, first_param_value(new, "RTL_ALT")))
    rc, err = procs.stop(v)
    s = assert_clean_exit(rc, err, tmp_path / "vehicle.json")
    assert [read for _, read in got] == [value for value, _ in got]
    assert s["stream"]["connections"] == 1 + 2 * RECONNECT_TRIES and s["stream"]["accept_errors"] == 0
    assert s["bad_frames"] == 0 and s["param_sets_unknown"] == 0


@pytest.mark.timeout(180)
def test_bs_proxy_vehicle_all_on_tcp_fly_every_command_and_survive_a_vehicle_restart(tmp_path, procs):
    """BS --connect tcp: -> proxy (--gcs tcpin:, --vehicle tcp:) -> vehicle tcpin:, on a channel that never loses:
    every command is delivered and accepted. The vehicle is then stopped and started again on its port: the proxy
    connects to it again unasked, and a new GCS connection to the proxy is answered by it. Every process exits 0
    or, on SIGINT, 130 with its summary."""
    gcs_port, veh_port = free_tcp_port(), free_tcp_port()
    n = 10
    common = ["--scenario", "realistic", "--scheme", "tucf", "--set", f"timing.n_tti={n}",
              *[f"--set={o}" for o in PERFECT]]
    v = vehicle(procs, veh_port, tmp_path / "v1", *common)
    proxy = procs.start(PY + ["proxy", *common, "--gcs", f"tcpin:127.0.0.1:{gcs_port}",
                              "--vehicle", f"tcp:127.0.0.1:{veh_port}", "--summary", str(tmp_path / "proxy.json"),
                              "--trace", str(tmp_path / "trace.jsonl")])
    wait_listening(gcs_port, proxy)
    out = tmp_path / "bs"
    out.mkdir()
    bs = subprocess.run(PY + ["bs", *common, "--connect", f"tcp:127.0.0.1:{gcs_port}", "--out", str(out)],
                        cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert bs.returncode == 0 and "Traceback" not in bs.stderr, bs.stderr[-2000:]
    r = json.loads((out / "bs.json").read_text())
    assert r["complete"] is True and r["commands_sent"] == n and r["bad_frames"] == 0
    assert r["stream"]["connections"] == 1 and r["stream"]["accept_errors"] == r["stream"]["flush_errors"] == 0
    end = time.time() + 30
    while len((tmp_path / "trace.jsonl").read_text().splitlines()) < n:   # every command settled
        waiting(end, "every command in the trace")
        time.sleep(0.1)
    time.sleep(0.2)
    rc, err = procs.stop(v)
    s1 = assert_clean_exit(rc, err, tmp_path / "v1" / "vehicle.json")
    assert s1["setpoints_received"] == n and s1["setpoints_accepted"] == n and s1["bad_frames"] == 0
    v2 = vehicle(procs, veh_port, tmp_path / "v2", *common)
    pack = packer()
    with connect(gcs_port) as c:        # a new GCS connection, answered by the new vehicle through the proxy
        end = time.time() + 30
        while not ask(c, param_read(pack, "SYSID_THISMAV"), split=True):
            waiting(end, "the new vehicle's answer")
    rc, err = procs.stop(v2)
    s2 = assert_clean_exit(rc, err, tmp_path / "v2" / "vehicle.json")
    assert s2["params_sent"] >= 1 and s2["bad_frames"] == 0
    rc, err = procs.stop(proxy)
    p = assert_clean_exit(rc, err, tmp_path / "proxy.json")
    assert p["cc_received"] == p["cc_delivered"] == n
    assert p["malformed_dropped_gcs"] == 0 and p["malformed_dropped_vehicle"] == 0
    assert p["streams"]["vehicle"]["connections"] >= 2 and p["streams"]["gcs"]["connections"] >= 3
    assert all(p["streams"][side][k] == 0 for side in ("gcs", "vehicle") for k in ("accept_errors", "flush_errors"))
    assert p["vehicle_gaps_total"] >= 1 and p["kernel_drops"] == {"gcs": None, "vehicle": None}


@pytest.mark.timeout(120)
def test_proxy_on_tcp_joins_frames_split_across_reads_on_its_byte_path(tmp_path, procs):
    """A GCS on the proxy's TCP side writes each frame in two pieces 0.1 s apart: every one crosses to the vehicle
    (UDP behind the proxy) and is answered back over TCP."""
    gcs_port, veh_port = free_tcp_port(), free_tcp_port()
    v = procs.start(PY + ["vehicle", "--listen", f"udpin:127.0.0.1:{veh_port}", "--out", str(tmp_path)])
    proxy = procs.start(PY + ["proxy", "--scheme", "tucf", "--gcs", f"tcpin:127.0.0.1:{gcs_port}",
                              "--vehicle", f"udpout:127.0.0.1:{veh_port}", "--summary", str(tmp_path / "proxy.json")])
    wait_listening(gcs_port, proxy)
    pack = packer()
    with connect(port=gcs_port) as c:
        end = time.time() + 30
        while not ask(c, param_read(pack, "SYSID_THISMAV"), split=False):   # until the vehicle is up
            waiting(end, "the vehicle's answer")
        assert sum(ask(c, param_read(pack, "SYSID_THISMAV"), split=True) for _ in range(5)) == 5
    rc, err = procs.stop(proxy)
    p = assert_clean_exit(rc, err, tmp_path / "proxy.json")
    assert p["malformed_dropped_gcs"] == 0 and p["frames_dropped_malformed"]["gcs"][fr.TRUNCATED] == 0
    assert p["streams"]["gcs"]["connections"] >= 2 and p["streams"]["vehicle"] is None
    rc, err = procs.stop(v)
    s = assert_clean_exit(rc, err, tmp_path / "vehicle.json")
    assert s["stream"] is None and s["params_sent"] >= 6


@pytest.mark.timeout(90)
def test_mavproxy_over_tcp_sets_guided_arms_and_fetches_the_parameters(tmp_path, procs):
    from .test_peers import _Lines, mavproxy_script

    mavproxy = mavproxy_script()
    port = free_tcp_port()
    v = vehicle(procs, port, tmp_path, "--autopilot", "ardupilot")
    state = tmp_path / "mavproxy"
    state.mkdir()
    mp = procs.start([sys.executable, mavproxy, f"--master=tcp:127.0.0.1:{port}", f"--state-basedir={state}",
                      "--default-modules=mode,arm,param,cmdlong", "--streamrate=4"], stdin=subprocess.PIPE,
                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = _Lines(mp)
    try:
        assert lines.wait("online system"), "".join(lines.seen)
        for command, expect in [("mode GUIDED", "DO_SET_MODE: ACCEPTED"), ("arm throttle", "ARMED"),
                                ("param fetch", f"Received {N_PARAMS_ARDUPILOT} parameters")]:
            mp.stdin.write(command + "\n")
            mp.stdin.flush()
            assert lines.wait(expect), f"{command!r}: no {expect!r} in " + "".join(lines.seen)
    finally:
        procs.stop(mp)
    rc, err = procs.stop(v)
    s = assert_clean_exit(rc, err, tmp_path / "vehicle.json")
    assert s["armed"] is True and s["mode"] == "GUIDED" and s["params_sent"] >= N_PARAMS_ARDUPILOT
    assert s["bad_frames"] == 0


MAVSDK_SCRIPT = textwrap.dedent("""
    import json, sys
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(sys.argv[1])
        system = sdk.first_autopilot(20.0)
        if system is None:
            raise SystemExit("MAVSDK found no autopilot over TCP")
        Action(system).arm()
        print(json.dumps({"autopilot_type": int(system.autopilot_type()), "armed": bool(Telemetry(system).armed())}))
    finally:
        sdk.destroy()
""")


@pytest.mark.timeout(90)
def test_mavsdk_over_tcp_finds_the_stub_and_arms_it(tmp_path, procs):
    pytest.importorskip("mavsdk", reason="mavsdk (pip install mavsdk) is not installed")
    port = free_tcp_port()
    v = vehicle(procs, port, tmp_path, "--autopilot", "px4")
    # MAVSDK 4.x: tcpout:// connects to a TCP server (tcp:// is its deprecated spelling); in a process of its own,
    # so MAVSDK's C++ threads stay out of pytest's.
    res = subprocess.run([sys.executable, "-c", MAVSDK_SCRIPT, f"tcpout://127.0.0.1:{port}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert seen["autopilot_type"] == 1            # mavsdk.Autopilot.PX4, from our HEARTBEAT over TCP
    rc, err = procs.stop(v)
    s = assert_clean_exit(rc, err, tmp_path / "vehicle.json")
    assert s["armed"] is True and s["stream"]["connections"] >= 2
