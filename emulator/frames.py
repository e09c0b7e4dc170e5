"""MAVLink frames at wire speed: classify and validate the frames of a datagram (or of a stream's unit).

pymavlink's full parser decodes every payload into a message object, which costs far more than forwarding the
frame. The proxy only needs each frame's extent, message id and validity, so it reads the header itself and checks
the CRC with pymavlink's own CRC-16/MCRF4XX and the dialect's CRC_EXTRA table. What it accepts and rejects is the
same as pymavlink's robust parser (``tests/test_proxy_frames.py`` checks that on a mix of good and bad frames):

- a frame starts with 0xFE (MAVLink 1) or 0xFD (MAVLink 2); other bytes up to the next magic are one bad run;
- a MAVLink 2 frame with an incompatibility flag other than SIGNED is rejected, and its bytes are skipped;
- a frame of a message id the dialect knows is accepted only if its CRC (with CRC_EXTRA) matches;
- a frame of an unknown message id is accepted without a CRC check (pymavlink returns it as ``MAVLink_unknown``),
  so messages of other dialects pass through the link;
- a signature is not checked (the proxy holds no key; the receiver checks it on the unchanged bytes).

Only C&C frames and the position reports (LOCAL_POSITION_NED, LOCAL_POSITION_NED_COV) are read, and only the
fields the proxy uses (:class:`FieldReader`, checked against pymavlink's :func:`decode` in
``tests/test_proxy_frames.py`` and ``tests/test_position_reports.py``).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as dialect  # noqa: E402  (mavutil's default dialect)
from pymavlink.generator import mavcrc  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from gsrc_mav.mavlink.framing import (  # noqa: E402
    FRAME,
    HEADER_V1,
    HEADER_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    STRAY,
    STRAY_BYTES,
    TRUNCATED,
    frame_size,
    pieces,
)

CRC_EXTRA: dict[int, int] = {msgid: cls.crc_extra for msgid, cls in dialect.mavlink_map.items()}
MSG_ID = {cls.msgname: msgid for msgid, cls in dialect.mavlink_map.items()}

_UINT16 = struct.Struct("<H")


@dataclass(frozen=True)
class Frame:
    """One valid frame: its bytes in the buffer are ``buf[start:end]``."""

    start: int
    end: int
    msgid: int
    v2: bool
    signed: bool


def msgid_of(name: str) -> int:
    """The message id of a MAVLink message name (e.g. SET_POSITION_TARGET_LOCAL_NED); ValueError if unknown."""
    try:
        return MSG_ID[name.strip().upper()]
    except KeyError:
        raise ValueError(f"unknown MAVLink message {name!r}") from None


_MCRF4XX = mavcrc.mcrf4xx      # fastcrc's C CRC-16/MCRF4XX when installed (pymavlink uses it too), else None
_EXTRA_BYTE = [bytes((e,)) for e in range(256)]


def crc16(buf, start: int, end: int, extra: int) -> int:
    """MAVLink's CRC of ``buf[start:end]`` (the frame after its magic byte, up to the CRC) with CRC_EXTRA."""
    if _MCRF4XX is not None:     # the same CRC without x25crc's object per call
        return _MCRF4XX(_EXTRA_BYTE[extra], _MCRF4XX(bytes(buf[start:end]), 0xFFFF))
    c = x25crc(bytes(buf[start:end]))
    c.accumulate(_EXTRA_BYTE[extra])
    return c.crc


def _crc_ok(buf, start: int, crc_end: int, extra: int) -> bool:
    return crc16(buf, start + 1, crc_end, extra) == _UINT16.unpack_from(buf, crc_end)[0]


# Why a frame (or run of bytes) was rejected; the keys of ``scan``'s ``reasons`` tally (the framer's STRAY_BYTES
# and TRUNCATED, and these two).
BAD_FLAGS = "bad_flags"          # a MAVLink 2 incompatibility flag other than SIGNED
BAD_CRC = "bad_crc"              # a known message id whose CRC (with CRC_EXTRA) does not match: also a wrong length
REASONS = (STRAY_BYTES, BAD_FLAGS, BAD_CRC, TRUNCATED)


def scan(buf, stream: bool = False, reasons: dict[str, int] | None = None) -> tuple[list[Frame], int, int]:
    """Split ``buf`` into valid frames.

    Returns (frames, bad, consumed): ``bad`` counts rejected frames and runs of stray bytes; ``consumed`` is how far
    the buffer was used. With ``stream`` (TCP), a frame cut off at the end is left unconsumed for the next read;
    without it (a UDP datagram), a cut-off frame is one more bad run. ``reasons``, if given, is a tally that each
    rejection adds one to, under its reason (``REASONS``).
    """
    frames: list[Frame] = []
    bad = 0
    consumed = len(buf)
    for kind, i, end in pieces(buf):
        if kind == FRAME:
            magic = buf[i]
            if magic == MAGIC_V2:
                flags = buf[i + 2]
                if flags & ~IFLAG_SIGNED:
                    reason = BAD_FLAGS
                else:
                    msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                    reason = _crc_reason(buf, i, i + HEADER_V2 + buf[i + 1], msgid)
            else:
                flags = 0
                msgid = buf[i + 5]
                reason = _crc_reason(buf, i, i + HEADER_V1 + buf[i + 1], msgid)
            if reason is None:
                frames.append(Frame(i, end, msgid, magic == MAGIC_V2, bool(flags & IFLAG_SIGNED)))
                continue
        elif kind == STRAY:
            reason = STRAY_BYTES
        elif stream:
            consumed = i          # a frame cut off at the end of a stream buffer: its tail is still to come
            break
        else:
            reason = TRUNCATED    # a frame cut off at the end of a datagram
        bad += 1
        if reasons is not None:
            reasons[reason] = reasons.get(reason, 0) + 1
    return frames, bad, consumed


def _crc_reason(buf, start: int, crc_end: int, msgid: int) -> str | None:
    """BAD_CRC for a known message id whose CRC does not match; None otherwise (an unknown id is not checked)."""
    extra = CRC_EXTRA.get(msgid)
    return BAD_CRC if extra is not None and not _crc_ok(buf, start, crc_end, extra) else None


def single(buf) -> int | None:
    """The message id when ``buf`` is exactly one valid frame (the common datagram), else None.

    The forwarder's fast path: no Frame object, no list. None means "ask :func:`scan`", which finds the frames (or
    counts why not) with the same rules, so the two cannot disagree on what is valid.
    """
    n = len(buf)
    if n < 8:
        return None
    magic = buf[0]
    if (magic != MAGIC_V2 and magic != MAGIC_V1) or n != frame_size(buf, 0):
        return None
    if magic == MAGIC_V2:
        if buf[2] & ~IFLAG_SIGNED:
            return None
        msgid = buf[7] | (buf[8] << 8) | (buf[9] << 16)
        crc_end = HEADER_V2 + buf[1]
    else:
        msgid = buf[5]
        crc_end = HEADER_V1 + buf[1]
    extra = CRC_EXTRA.get(msgid)
    if extra is not None and not _crc_ok(buf, 0, crc_end, extra):
        return None
    return msgid


class FieldReader:
    """Named fields of one message type read straight from a valid frame's bytes, as pymavlink decodes them.

    pymavlink's ``decode`` builds a message object with every field (~10 µs); the proxy needs two to seven numbers.
    This does what it does for those: the payload zero-padded to the message's size (MAVLink 2 drops trailing
    zeros), cut to it, unpacked with the dialect's own struct, fields picked by the dialect's wire order. Only
    scalar fields are read (an array field named is a ``ValueError`` at construction, as is a field the message
    lacks); a message may hold arrays besides them (LOCAL_POSITION_NED_COV's covariance).
    """

    def __init__(self, msgid: int, names: tuple[str, ...]):
        cls = dialect.mavlink_map[msgid]
        missing = [n for n in names if n not in cls.fieldnames]
        if missing:
            raise ValueError(f"{cls.msgname} has no field {missing[0]!r}")
        arrays = [n for n in names if cls.array_lengths[cls.fieldnames.index(n)]]
        if arrays:
            raise ValueError(f"{cls.msgname}.{arrays[0]} is an array field")
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        # The unpacked tuple is flat: a field's place is the sum of the lengths of the fields before it on the wire.
        starts = [sum(cls.lengths[:k]) for k in range(len(cls.lengths))]
        self.index = tuple(starts[cls.orders[cls.fieldnames.index(n)]] for n in names)

    def read(self, frame) -> tuple:
        """The fields of one valid frame (as :func:`scan` or :func:`single` accepted it), in the order named."""
        header = HEADER_V2 if frame[0] == MAGIC_V2 else HEADER_V1
        payload = bytes(frame[header:header + frame[1]])
        if len(payload) < self.size:
            payload += bytes(self.size - len(payload))
        t = self.unpacker.unpack_from(payload)
        return tuple(t[i] for i in self.index)


_decoder = dialect.MAVLink(None)


def decode(frame_bytes: bytes):
    """Decode one valid frame with pymavlink (C&C and LOCAL_POSITION_NED only; the rest is never decoded)."""
    return _decoder.decode(bytearray(frame_bytes))
