"""The proxy's release error and highest sustained rate with the channel, beside a plain forwarder's.

Both are measured in the same run, against a plain asyncio UDP forwarder (docs/design.md §4 targets: release error p99
<= 300 µs wall, and >= half the plain forwarder's rate with the channel applied).

Every forwarder runs as its own process (``gsrc-mav proxy``, or the plain forwarder below), fed by this process and
drained by a counting sink process, so none of them shares a GIL with another.

- Release error: C&C frames at a steady pace, each stamped with the emulated time now, through the paper channel;
  the errors (actual release - scheduled arrival time) come from the proxy's own trace.
- Rate: C&C frames offered at rising rates (x1.5, then three bisections) for ``--seconds`` each. A rate is
  sustained when the frames that reach the sink plus the frames the channel lost (the proxy's count) make up >= 99 %
  of those sent, and the proxy wrote every command's trace line (none dropped past its backlog bound); the highest
  sustained rate of each forwarder is reported, and their ratio.
- ``--frames all`` (the scenario's ``emulation.frames: all``): every frame crosses the channel, so the frames offered
  are telemetry as well as C&C (``MIX``: one C&C frame in four), each non-C&C frame drawn once through the channel
  (lost or delayed, :class:`~emulator.link.FrameChannel`); its losses count as handled, as the C&C frames' do.
- ``--radio NAME`` (``radio.preset``, docs/radio.md): every frame through that radio. Its air rate, not the proxy,
  bounds what reaches the sink (SiK: 64 kbps), so a frame the radio dropped (full air queue) or lost on the air
  counts as handled: the rate is how many frames a second the proxy takes in and decides on with the radio's work on
  its path, beside the plain forwarder's.

Both forwarders get the same frames, so the ratio compares the proxy's work per frame with a bare forward's.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..cli.commands.common import add_radio_arg, add_scenario_args, positive_int, print_json, scenario_from_args

SUSTAINED = 0.99
RATES = tuple(int(round(1000 * 1.5 ** k)) for k in range(13))    # 1000 .. ~130k frames/s
REFINE = 3          # bisections after the ladder: the rate is then known to within 1.5 ** (1/8), about 5 %
# --frames all: the frames offered in turn, C&C one in four; the rest a vehicle's usual telemetry (a HEARTBEAT, with
# a radio, also makes it send a RADIO_STATUS, as SiK does).
MIX = ("cc", "ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD", "cc", "SYS_STATUS", "ATTITUDE", "HEARTBEAT",
       "cc", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD")

# A counting sink: binds, says its port, counts datagrams until one reads b"END", prints the count.
_SINK = r"""
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
n = 0
while True:
    d = s.recv(65535)
    if d == b"END":
        break
    n += 1
print(n, flush=True)
"""

# The baseline: a plain asyncio UDP forwarder, GCS side udpin -> vehicle side udpout, nothing else.
_PLAIN = r"""
import asyncio, socket, sys
listen, dest = int(sys.argv[1]), ("127.0.0.1", int(sys.argv[2]))
class Fwd(asyncio.DatagramProtocol):
    def connection_made(self, transport):
        self.t = transport
    def datagram_received(self, data, addr):
        self.t.sendto(data, dest)
async def main():
    loop = asyncio.get_running_loop()
    t, _ = await loop.create_datagram_endpoint(Fwd, local_addr=("127.0.0.1", listen))
    t.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    print("ready", file=sys.stderr, flush=True)
    await asyncio.Event().wait()
asyncio.run(main())
"""


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    add_radio_arg(p)
    p.add_argument("--frames", choices=("cc", "all"), default=None,
                   help="emulation.frames: cc (C&C frames offered, the default scenario's) or all (every frame "
                        "through the channel; telemetry offered beside the C&C)")
    p.add_argument("--scheme", default="gsrc", help="scheme whose link applies (default gsrc: K_max repetitions)")
    p.add_argument("--commands", type=positive_int, default=300, help="C&C frames for the release error")
    p.add_argument("--gap-ms", type=float, default=10.0, help="wall ms between those frames (default 10)")
    p.add_argument("--seconds", type=float, default=1.0, help="wall seconds per offered rate (default 1)")
    p.add_argument("--json", action="store_true")


def _overrides(args) -> list[str]:
    """--set assignments, --frames as emulation.frames ahead of them (an explicit --set wins)."""
    return ([f"emulation.frames={args.frames}"] if args.frames else []) + list(args.overrides)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_line(proc: subprocess.Popen, stream, what: str) -> str:
    line = stream.readline()
    if not line:
        proc.kill()
        raise RuntimeError(f"{what} did not start")
    return line.strip()


class _Sink:
    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", _SINK], stdout=subprocess.PIPE, text=True)
        self.port = int(_wait_line(self.proc, self.proc.stdout, "the sink"))

    def count(self) -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"END", ("127.0.0.1", self.port))
        out, _ = self.proc.communicate(timeout=10)
        return int(out.strip())


class _Forwarder:
    """The proxy (``channel=True``) or the plain forwarder, as a process between our sender and a sink."""

    def __init__(self, args, sc, sink_port: int, channel: bool, epoch: float, out: Path, stop_after=None):
        self.port = _free_port()
        self.summary_path = out / "proxy.json"
        self.trace_path = out / "trace.jsonl"
        self.summary_path.unlink(missing_ok=True)   # an earlier step's summary must not pass for this one's
        if channel:
            argv = [sys.executable, "-m", "gsrc_mav", "proxy", "--scenario", args.scenario]
            if args.radio:
                argv += ["--radio", args.radio]
            for o in args.overrides:
                argv += ["--set", o]
            argv += ["--scheme", args.scheme, "--gcs", f"udpin:127.0.0.1:{self.port}",
                     "--vehicle", f"udpout:127.0.0.1:{sink_port}", "--epoch", repr(epoch),
                     "--summary", str(self.summary_path), "--trace", str(self.trace_path), "--radio-status-hz", "0"]
            if stop_after:
                argv += ["--stop-after", str(stop_after), "--linger", "0.2"]
        else:
            argv = [sys.executable, "-c", _PLAIN, str(self.port), str(sink_port)]
        self.proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        _wait_line(self.proc, self.proc.stderr, "the forwarder")

    def stop(self) -> dict | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        try:
            return json.loads(self.summary_path.read_text())
        except (OSError, json.JSONDecodeError):
            return None


class _Sender:
    """C&C frames stamped with the emulated time now: packed once per wall millisecond (the stamp's unit), then
    each datagram a new frame, its sequence number moved on and its CRC redone, as a MAVLink sender's are (the
    proxy drops byte-identical copies)."""

    def __init__(self, epoch: float, time_scale: float, mix: tuple[str, ...] = ("cc",)):
        from emulator.frames import CRC_EXTRA, crc16  # here, not at the first send: its import takes ~0.1 s

        from ..mavlink.frames import cc_message, mavlink2

        self._crc = (crc16, CRC_EXTRA)
        self.cc_message = cc_message
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.epoch, self.scale = epoch, time_scale
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 21)
        self._ms = None
        self._frame = b""
        # The other frames of the mix, packed once per message: each send moves its sequence number on, as for C&C
        # (one frame per message, so two turns of the same message are never the same bytes).
        packed = {name: bytearray(_telemetry(mavlink2, name).pack(self.mav)) for name in set(mix) - {"cc"}}
        self.mix = tuple(packed.get(name) for name in mix)
        self._k = 0

    def frame(self, wall: float) -> bytes:
        other = self.mix[self._k]
        self._k = (self._k + 1) % len(self.mix)
        if other is not None:
            return _next_seq(other, *self._crc)
        ms = max(0, int((wall - self.epoch) * 1000.0))
        if ms != self._ms:
            self._ms = ms
            self._frame = bytearray(self.cc_message((3000.0, 2000.0, 0.0), ms).pack(self.mav))
        return _next_seq(self._frame, *self._crc)

    def send(self, port: int) -> None:
        try:
            self.sock.sendto(self.frame(time.time()), ("127.0.0.1", port))
        except OSError:
            pass


def _telemetry(mavlink2, name: str):
    """One frame of a vehicle's telemetry, its fields zero (the proxy forwards it without reading them)."""
    cls = getattr(mavlink2, f"MAVLink_{name.lower()}_message")
    return cls(*(([0] * n if n else 0) for n in cls.array_lengths))


def _next_seq(frame: bytearray, crc16, crc_extra) -> bytes:
    """``frame`` (MAVLink 2, unsigned) with its sequence number + 1 and the CRC (CRC_EXTRA included) redone."""
    frame[4] = (frame[4] + 1) & 0xFF
    n = len(frame)
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    frame[n - 2:] = crc16(frame, 1, n - 2, crc_extra[msgid]).to_bytes(2, "little")
    return bytes(frame)


def _kill(*procs) -> None:
    """Whatever a measurement left running (it raised, or a process hung) goes."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()


def release_errors(args, sc, tmp: Path) -> dict:
    epoch = time.time()
    sink = _Sink()
    fwd = None
    try:
        fwd = _Forwarder(args, sc, sink.port, True, epoch, tmp, stop_after=args.commands)
        sender = _Sender(epoch, sc.emulation.time_scale)
        gap = args.gap_ms / 1000.0
        t = time.time()
        for _ in range(args.commands):
            t += gap
            while time.time() < t:
                time.sleep(min(0.002, max(0.0, t - time.time())))
            sender.send(fwd.port)
        try:
            fwd.proc.wait(10 + 2 * gap)
        except subprocess.TimeoutExpired:
            pass
        summary = fwd.stop() or {}
        sink.count()
    finally:
        _kill(sink.proc, fwd.proc if fwd else None)
    return {"commands": args.commands, "delivered": summary.get("cc_delivered"), "lost": summary.get("cc_lost"),
            "release_error_wall_us": summary.get("release_error_wall_us"),
            "release_error_us": summary.get("release_error_us"), "time_scale": sc.emulation.time_scale}


def offered(args, sc, tmp: Path, channel: bool, rate: int) -> dict:
    epoch = time.time()
    sink = _Sink()
    fwd = None
    try:
        fwd = _Forwarder(args, sc, sink.port, channel, epoch, tmp)
        sender = _Sender(epoch, sc.emulation.time_scale, MIX if sc.emulation.frames == "all" else ("cc",))
        n = int(rate * args.seconds)
        period = 1.0 / rate
        start = time.perf_counter()
        for k in range(n):
            due = start + k * period
            while time.perf_counter() < due:   # a busy pace: sleep() cannot do tens of µs
                pass
            sender.send(fwd.port)
        elapsed = time.perf_counter() - start
        time.sleep(0.3)    # the last releases (arrival delays are µs to ms of wall time)
        summary = fwd.stop()          # the plain forwarder writes none
        got = sink.count()
    finally:
        _kill(sink.proc, fwd.proc if fwd else None)
    lost = _decided_lost(summary) if channel else 0
    # A radio's RADIO_STATUS to the vehicle's device (a preset with status_hz) reaches the sink too: not a frame sent.
    got -= (((summary or {}).get("radio") or {}).get("vehicle") or {}).get("radio_status_sent", 0) if channel else 0
    trace_dropped = ((summary or {}).get("trace") or {}).get("lines_dropped") if channel else 0
    return {"rate_offered": rate, "rate_achieved_by_sender": n / elapsed, "sent": n, "at_sink": got,
            "channel_lost": lost, "handled": (got + lost) / n if n else 0.0, "trace_lines_dropped": trace_dropped}


def _decided_lost(summary: dict | None) -> int:
    """The frames the proxy decided not to deliver, from its summary: C&C lost in Alg. 3, frames the channel lost
    (frames: all), and, with a radio, the GCS side's frames its radio dropped or lost (C&C among them, counted once:
    the radio's accounts are of every frame offered to it)."""
    if not summary:
        return 0
    lost = (summary.get("cc_lost") or 0) + ((summary.get("frames_channel_lost") or {}).get("gcs") or 0)
    radio = (summary.get("radio") or {}).get("gcs")
    if radio:
        lost += radio["dropped_full"] + radio["dropped_out"] + sum(radio["lost"].values()) + radio["pending"]
    return lost


def highest_sustained(args, sc, tmp: Path, channel: bool) -> tuple[float, list[dict]]:
    """Rates rise by 1.5x until one is not sustained; then REFINE geometric bisections between the last sustained
    rate and that one, so the figure (and a ratio of two of them) is not stuck on the ladder's 1.5x steps."""
    best, steps = 0.0, []

    def sustained(rate: int) -> bool:
        step = offered(args, sc, tmp, channel, rate)
        steps.append(step)
        return (step["handled"] >= SUSTAINED and step["rate_achieved_by_sender"] >= 0.95 * rate
                and not step["trace_lines_dropped"])

    lo, hi = None, None
    for rate in RATES:
        if not sustained(rate):
            hi = rate
            break
        lo, best = rate, steps[-1]["rate_achieved_by_sender"]
    if lo is not None and hi is not None:
        for _ in range(REFINE):
            mid = int(round((lo * hi) ** 0.5))
            if sustained(mid):
                lo, best = mid, max(best, steps[-1]["rate_achieved_by_sender"])
            else:
                hi = mid
    return best, steps


def run(args: argparse.Namespace) -> int:
    args.overrides = _overrides(args)      # the proxies started below take the same scenario
    sc = scenario_from_args(args)
    sc.scheme(args.scheme)
    with tempfile.TemporaryDirectory(prefix="gsrc-bench-link-") as d:
        tmp = Path(d)
        rel = release_errors(args, sc, tmp)
        plain, plain_steps = highest_sustained(args, sc, tmp, channel=False)
        proxy, proxy_steps = highest_sustained(args, sc, tmp, channel=True)
    try:
        import os
        load = os.getloadavg()
    except OSError:
        load = None
    result = {"scheme": args.scheme, "frames": sc.emulation.frames, "radio": sc.radio.preset, "release": rel,
              "plain_forwarder_fps": plain, "proxy_with_channel_fps": proxy,
              "ratio": proxy / plain if plain else None, "load_average": load,
              "steps": {"plain": plain_steps, "proxy": proxy_steps}}
    if args.json:
        print_json(result)
        return 0
    from rich.console import Console
    from rich.table import Table

    w, e = rel["release_error_wall_us"] or {}, rel["release_error_us"] or {}
    what = f"scheme {args.scheme}, frames {sc.emulation.frames}, radio {sc.radio.preset}"
    t = Table(title=f"bench link: {what}, load average {load[0]:.2f}" if load else f"bench link: {what}")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_row(f"release error p50 / p99 / max, wall µs ({w.get('n')} releases)",
              f"{_f(w.get('p50'))} / {_f(w.get('p99'))} / {_f(w.get('max'))}")
    t.add_row(f"release error p50 / p99, emulated µs (time_scale {rel['time_scale']:g})",
              f"{_f(e.get('p50'), '.2f')} / {_f(e.get('p99'), '.2f')}")
    t.add_row("plain asyncio forwarder, highest sustained frames/s", f"{plain:.0f}")
    t.add_row("proxy with the channel, highest sustained frames/s", f"{proxy:.0f}")
    t.add_row("ratio proxy / plain", _f(result["ratio"], ".2f"))
    Console().print(t)
    return 0


def _f(x, spec=".0f") -> str:
    return "—" if x is None else format(x, spec)
