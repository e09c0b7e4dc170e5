"""Start the socket system's processes (``python -m gsrc_mav vehicle|proxy|bs``) on free loopback ports, talk to
them as a GCS or a vehicle would, and stop every one of them (SIGTERM, then SIGKILL on timeout). Shared by the
robustness benchmarks (``gsrc-mav bench fuzz|load``) and the tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.records import read_json, read_jsonl  # noqa: F401  (re-exported for the benchmarks)

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def free_port() -> int:
    """A UDP port free now on 127.0.0.1 (the OS may hand it out again later; tests bind it at once)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_socket(timeout: float = 2.0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.settimeout(timeout)
    return s


class Proc:
    """One started process: its Popen, the first stderr line (its ready line), and where its files go."""

    def __init__(self, name: str, args: list[str], out: Path, ready: str | None, env: dict | None = None):
        self.name = name
        self.out = out
        self.stderr_path = out / f"{name}.stderr"
        self._err = open(self.stderr_path, "w+")
        self.popen = subprocess.Popen([sys.executable, "-m", "gsrc_mav", *args], stdout=subprocess.PIPE,
                                      stderr=self._err, text=True, env=env or ENV)
        self._ready = ready
        self.ready_line = None

    def wait_ready(self, timeout: float = 30.0) -> Proc:
        """Wait for the ready line on stderr (processes start in parallel; wait for each when it matters)."""
        if self._ready and self.ready_line is None:
            self.ready_line = self._wait_ready(self._ready, timeout)
        return self

    def _wait_ready(self, needle: str, timeout: float = 30.0) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            text = self.stderr_path.read_text()
            for line in text.splitlines():
                if needle in line:
                    return line
            if self.popen.poll() is not None:
                raise AssertionError(f"{self.name} exited {self.popen.returncode}: {text}")
            time.sleep(0.02)
        raise AssertionError(f"{self.name} not ready within {timeout} s: {self.stderr_path.read_text()}")

    def alive(self) -> bool:
        return self.popen.poll() is None

    def send_signal(self, sig: int) -> None:
        if self.alive():
            self.popen.send_signal(sig)

    def wait(self, timeout: float = 15.0) -> int:
        try:
            self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            raise AssertionError(f"{self.name} did not exit within {timeout} s") from None
        return self.popen.returncode

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        self.send_signal(sig)
        return self.wait(timeout)

    def kill(self) -> None:
        if self.alive():
            self.popen.kill()
        self.popen.wait()

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def close(self) -> None:
        self.kill()
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        self._err.close()


@contextmanager
def processes():
    """Yield a list to append Procs to; every one is killed on the way out, whatever happened."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for p in procs:
            p.close()


def start_vehicle(out: Path, port: int, *extra: str, name: str = "vehicle", wait: bool = True) -> Proc:
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    p = Proc(name, ["vehicle", "--listen", f"udpin:127.0.0.1:{port}", "--out", str(d), *extra], out,
             ready="stub sysid 1")
    return p.wait_ready() if wait else p


def start_proxy(out: Path, gcs: str, vehicle: str, *extra: str, name: str = "proxy", wait: bool = True) -> Proc:
    p = Proc(name, ["proxy", "--scheme", "tucf", "--gcs", gcs, "--vehicle", vehicle, "--trace",
                    str(out / f"{name}-trace.jsonl"), "--summary", str(out / f"{name}.json"), *extra], out,
             ready="ready")
    return p.wait_ready() if wait else p


def bound_port(proxy: Proc) -> int:
    """The GCS-side port a proxy started with ``--gcs udpin:127.0.0.1:0`` bound."""
    return int(proxy.ready_line.split("(bound 127.0.0.1:")[1].split(")")[0])


class Gcs:
    """A test ground station on its own socket: packs frames as sysid 255 and reads what comes back."""

    def __init__(self, dest: tuple[str, int]):
        self.sock = udp_socket()
        self.dest = dest
        self.mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.dest)
        except ConnectionRefusedError:
            pass   # ICMP from an earlier datagram to a port nobody held

    def pack(self, msg) -> bytes:
        """A new frame: the sequence number moves on, as MAVLink.send does (the same bytes again are a copy)."""
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def command(self, command: int, *params: float, target: int = 1) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        return self.pack(m.MAVLink_command_long_message(target, 1, command, 0, *p))

    def recv(self, until, timeout: float = 2.0):
        """Messages until ``until(msg)`` is true (returns that message) or the timeout (returns None)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            self.sock.settimeout(max(1e-3, deadline - time.time()))
            try:
                data = self.sock.recvfrom(65535)[0]
            except (TimeoutError, ConnectionRefusedError):
                continue
            for msg in self.parser.parse_buffer(bytearray(data)) or []:
                if msg.get_type() != "BAD_DATA" and until(msg):
                    return msg
        return None

    def ack(self, command: int, *params: float, timeout: float = 2.0):
        """Send a COMMAND_LONG and wait for its COMMAND_ACK; (ack or None, round trip in seconds)."""
        t0 = time.perf_counter()
        self.send(self.command(command, *params))
        msg = self.recv(lambda x: x.get_type() == "COMMAND_ACK" and x.command == command, timeout)
        return msg, time.perf_counter() - t0

    def arm_guided(self) -> None:
        mode, _ = self.ack(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        arm, _ = self.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        assert mode is not None and mode.result == m.MAV_RESULT_ACCEPTED, mode
        assert arm is not None and arm.result == m.MAV_RESULT_ACCEPTED, arm

    def close(self) -> None:
        self.sock.close()


def start_bs(out: Path, connect: str, *extra: str, name: str = "bs") -> Proc:
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    return Proc(name, ["bs", "--connect", connect, "--out", str(d), *extra], out, ready=None)


def wait_for(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def lines(path: Path) -> int:
    """Complete lines in a file being written (0 if it does not exist yet)."""
    try:
        return Path(path).read_text().count("\n")
    except FileNotFoundError:
        return 0


def in_run_dir(out: str | None, prefix: str, fn):
    """``fn(directory)``: in ``out`` (created) when given, the runs kept there, else in a temporary directory."""
    import tempfile

    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        return fn(Path(out))
    with tempfile.TemporaryDirectory(prefix=prefix) as d:
        return fn(Path(d))
