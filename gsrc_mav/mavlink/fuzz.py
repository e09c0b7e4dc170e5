"""Malformed and hostile MAVLink datagrams, drawn from a seeded generator, for the robustness tests and benchmarks.

Each datagram has a kind (``KINDS``): bytes that are not MAVLink, frames broken in one way (cut off, a wrong CRC, a
wrong length byte, an unknown incompatibility flag), valid frames a receiver must still handle (MAVLink 1 and 2
mixed in one datagram, message ids no dialect knows, datagrams up to the UDP maximum of 65507 bytes) and valid
frames with hostile field values (NaN, infinities, huge numbers) in the messages the processes act on.

What a receiver should make of each datagram comes from an independent parser, :func:`expected`: a fresh pymavlink
parser per datagram (robust parsing, as mavutil sets it), so a test compares the processes' counters with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frames import cc_message
from .frames import mavlink2 as m

UDP_MAX_PAYLOAD = 65507          # the largest UDP datagram over IPv4: 65535 - 20 (IP) - 8 (UDP)
UNKNOWN_MSGID = 60001            # in no pymavlink dialect: a frame of it is forwarded without a CRC check

def _pack(msg, mav, v1: bool = False) -> bytes:
    """A new frame, as MAVLink.send makes one: the sender's sequence number moves on (the proxy drops a
    byte-identical copy of a recent frame, docs/design.md §4; a real sender never repeats one so soon)."""
    data = bytes(msg.pack(mav, force_mavlink1=True) if v1 else msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return data


KINDS = ("random_bytes", "truncated", "bad_crc", "wrong_length", "bad_flags", "mixed_v1_v2", "unknown_msgid",
         "oversized", "hostile_fields")

# Values that break naive code: int(nan) raises, int(inf) overflows, 1e38 squares to 1e76. None of them is a valid
# mode number, arm flag or message id once truncated to an integer, so hostile commands are refused, never obeyed.
NASTY = (math.nan, math.inf, -math.inf, 1e38, -1e38, 4294967296.5, -2147483649.0, 1e9 + 0.5)

# Commands whose handlers turn parameters into integers or message ids (vehicle_sim.action).
_COMMANDS = (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_NAV_TAKEOFF, m.MAV_CMD_REQUEST_MESSAGE,
             m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, m.MAV_CMD_SET_MESSAGE_INTERVAL, 31999)


@dataclass(frozen=True)
class Expected:
    """What a correct receiver makes of one datagram: valid frames (bytes, message id) and rejections."""

    frames: tuple[tuple[bytes, int], ...]
    bad: int

    def count(self, msgid: int) -> int:
        return sum(1 for _, mid in self.frames if mid == msgid)


def expected(datagram: bytes, dialect=m) -> Expected:
    """Parse one datagram with a fresh pymavlink parser of ``dialect`` (the receiver's: a message id it does not
    know is accepted unchecked): its valid frames, and how many rejections (a cut-off frame at the end is one)."""
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    try:
        msgs = mav.parse_buffer(bytearray(datagram)) or []
    except Exception:
        return Expected((), 1)
    frames, bad = [], 0
    for msg in msgs:
        if isinstance(msg, dialect.MAVLink_bad_data):
            bad += 1
        else:
            buf = bytes(msg.get_msgbuf())
            # MAVLink_unknown reports id -2; read the real one from the header.
            mid = (buf[7] | buf[8] << 8 | buf[9] << 16) if buf[0] == 0xFD else buf[5]
            frames.append((buf, mid))
    if mav.buf_len() > 0:
        bad += 1
    return Expected(tuple(frames), bad)


class Corpus:
    """Seeded datagrams of every kind. ``side`` chooses the valid frames that the broken ones are made from:
    ``gcs`` (what a ground station sends) or ``vehicle`` (what a vehicle sends)."""

    def __init__(self, rng: np.random.Generator, side: str = "gcs"):
        if side not in ("gcs", "vehicle"):
            raise ValueError(f"side must be gcs or vehicle, got {side!r}")
        self.rng = rng
        self.side = side
        sysid = 255 if side == "gcs" else 1
        self.mav2 = m.MAVLink(None, srcSystem=sysid, srcComponent=190 if side == "gcs" else 1)
        self.mav1 = m.MAVLink(None, srcSystem=sysid, srcComponent=191 if side == "gcs" else 2)

    # ---- valid frames ----------------------------------------------------------------------------------
    def _msg(self):
        r = self.rng
        if self.side == "gcs":
            choices = (
                lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
                lambda: m.MAVLink_param_request_list_message(1, 1),
                lambda: m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
                lambda: cc_message(r.uniform(-5000, 5000, 3) * (1, 1, 0), int(r.integers(0, 10_000))),
                lambda: m.MAVLink_statustext_message(6, b"fuzz " + bytes(r.integers(97, 123, 20).tolist())),
            )
        else:
            choices = (
                lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0x81, 4, 4, 3),
                lambda: m.MAVLink_local_position_ned_message(int(r.integers(0, 10_000)), *r.uniform(-500, 500, 3),
                                                             *r.uniform(-5000, 5000, 3)),
                lambda: m.MAVLink_sys_status_message(0, 0, 0, 100, 12600, 0, 100, 0, 0, 0, 0, 0, 0),
                lambda: m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 255, 190),
            )
        return choices[int(r.integers(len(choices)))]()

    def valid_frame(self, v1: bool | None = None) -> bytes:
        if v1 is None:
            v1 = bool(self.rng.random() < 0.3)
        msg = self._msg()
        return _pack(msg, self.mav1, v1) if v1 else _pack(msg, self.mav2)

    # ---- the kinds -------------------------------------------------------------------------------------
    def datagram(self) -> tuple[str, bytes]:
        kind = KINDS[int(self.rng.integers(len(KINDS)))]
        return kind, getattr(self, kind)()

    def random_bytes(self, n: int | None = None) -> bytes:
        n = int(self.rng.integers(1, 300)) if n is None else n
        return self.rng.bytes(n)

    def truncated(self) -> bytes:
        f = self.valid_frame()
        return f[:int(self.rng.integers(1, len(f)))]

    def bad_crc(self) -> bytes:
        f = bytearray(self.valid_frame())
        crc_at = len(f) - 2 - (13 if f[0] == 0xFD and f[2] & 1 else 0)
        f[crc_at + int(self.rng.integers(2))] ^= int(self.rng.integers(1, 256))
        return bytes(f)

    def wrong_length(self) -> bytes:
        f = bytearray(self.valid_frame())
        f[1] = (f[1] + int(self.rng.integers(1, 256))) % 256      # any other value
        return bytes(f)

    def bad_flags(self) -> bytes:
        f = bytearray(self.valid_frame(v1=False))
        f[2] = int(self.rng.integers(1, 128)) << 1                 # some flag other than SIGNED (bit 0)
        return bytes(f)

    def mixed_v1_v2(self) -> bytes:
        return b"".join(self.valid_frame(v1=bool(k % 2)) for k in range(int(self.rng.integers(2, 6))))

    def unknown_msgid(self) -> bytes:
        payload = self.rng.bytes(int(self.rng.integers(1, 60)))
        header = bytes([0xFD, len(payload), 0, 0, 0, self.mav2.srcSystem, self.mav2.srcComponent])
        return header + UNKNOWN_MSGID.to_bytes(3, "little") + payload + self.rng.bytes(2)

    def oversized(self) -> bytes:
        """Up to 65507 bytes: noise, a run of valid frames, or both interleaved."""
        size = int(self.rng.integers(30_000, UDP_MAX_PAYLOAD + 1))
        how = int(self.rng.integers(3))
        if how == 0:
            return self.random_bytes(size)
        parts, n = [], 0
        while True:
            part = self.valid_frame() if how == 1 or self.rng.random() < 0.5 else self.random_bytes()
            if n + len(part) > size:
                break
            parts.append(part)
            n += len(part)
        return b"".join(parts)

    def hostile_fields(self) -> bytes:
        """A valid frame (good CRC) of a message the receiver acts on, with hostile field values."""
        r = self.rng

        def num():
            # NASTY, or a plain number too large to be a mode, an arm flag or a message id either.
            if r.random() < 0.7:
                return NASTY[int(r.integers(len(NASTY)))]
            return float(r.choice([-1.0, 1.0]) * r.uniform(1e3, 1e6))

        if self.side == "vehicle":
            msg = m.MAVLink_local_position_ned_message(int(r.integers(0, 2**32)), *(num() for _ in range(6)))
        elif r.random() < 0.5:
            msg = m.MAVLink_command_long_message(int(r.choice([0, 1, 2, 255])), int(r.integers(0, 256)),
                                                 _COMMANDS[int(r.integers(len(_COMMANDS)))], int(r.integers(256)),
                                                 *(num() for _ in range(7)))
        elif r.random() < 0.5:
            msg = m.MAVLink_set_mode_message(int(r.choice([0, 1, 2])), int(r.integers(256)) & ~1,
                                             int(r.integers(0, 2**32)))       # base_mode without CUSTOM: refused
        else:
            msg = m.MAVLink_set_position_target_local_ned_message(
                int(r.integers(0, 2**32)), int(r.choice([0, 1, 2])), 1, int(r.integers(0, 256)),
                int(r.integers(0, 65536)), *(num() for _ in range(11)))
        return _pack(msg, self.mav2)
