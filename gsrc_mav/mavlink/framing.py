"""Where MAVLink frames start and end in bytes: the one framer of every process (docs/design.md §4).

A frame starts at its magic byte (0xFE MAVLink 1, 0xFD MAVLink 2) and its extent follows from its header alone:
header, payload (the length byte), CRC, and a 13-byte signature where a MAVLink 2 frame's SIGNED flag is set. Bytes
before the next magic byte are a stray run, as pymavlink's robust parser reads them. Whether a frame is valid (its
CRC, flags, signature) is not the framer's question: the endpoint asks pymavlink of each whole frame, and the proxy
checks CRCs itself (``emulator.frames.scan``).

A datagram is a unit as it is; a TCP stream is cut into units of whole frames by :class:`StreamJoiner`, so both
transports hand the layers above the same thing.
"""

from __future__ import annotations

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1 = 6
HEADER_V2 = 10
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01

# The kinds of piece a unit is cut into (:func:`pieces`).
FRAME = 0        # a whole frame, valid or not
STRAY = 1        # a run of bytes up to the next magic byte: noise, or the tail of a frame whose start was lost
PARTIAL = 2      # a frame whose tail has not come (at the end only)

# The framer's reasons for rejecting bytes (counted under these names by the endpoint and the proxy).
STRAY_BYTES = "stray_bytes"
TRUNCATED = "truncated"          # a frame cut off by the end of its datagram (or of its TCP connection)


def frame_size(buf, i: int) -> int:
    """Bytes of the frame whose magic byte is ``buf[i]`` (its first three bytes must be in ``buf``)."""
    if buf[i] == MAGIC_V2:
        return HEADER_V2 + buf[i + 1] + 2 + (SIGNATURE_LEN if buf[i + 2] & IFLAG_SIGNED else 0)
    return HEADER_V1 + buf[i + 1] + 2


def pieces(buf) -> list[tuple[int, int, int]]:
    """``buf`` cut into (kind, start, end) pieces, in order and covering it: FRAME, STRAY, and a PARTIAL last piece
    where the last frame is cut off (fewer than three bytes of it included)."""
    out = []
    n = len(buf)
    i = 0
    while i < n:
        b = buf[i]
        if b != MAGIC_V2 and b != MAGIC_V1:
            j = i + 1
            while j < n and buf[j] != MAGIC_V2 and buf[j] != MAGIC_V1:
                j += 1
            out.append((STRAY, i, j))
            i = j
            continue
        if n - i < 3:
            break
        end = i + frame_size(buf, i)
        if end > n:
            break
        out.append((FRAME, i, end))
        i = end
    if i < n:
        out.append((PARTIAL, i, n))
    return out


def whole(buf) -> int:
    """How many bytes at the front of a stream buffer are whole frames or stray runs: all but a PARTIAL tail."""
    cut = pieces(buf)
    return cut[-1][1] if cut and cut[-1][0] == PARTIAL else len(buf)


class StreamJoiner:
    """A TCP connection's reads as units of whole frames: a frame cut across reads waits for its tail (at most one
    frame, < 300 bytes, is ever held); a read of many frames is one unit. ``None`` in the reads marks the end of a
    connection: the partial frame held then is handed on alone (a unit that is one PARTIAL piece, counted as
    truncated), and is never joined to the next connection's bytes."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray()

    def units(self, reads) -> list[bytes]:
        out = []
        buf = self.buf
        for data in reads:
            if data is None:
                if buf:
                    out.append(bytes(buf))
                    buf.clear()
                continue
            if buf:
                buf += data
                data = bytes(buf)
                buf.clear()
            n = whole(data)
            if n:
                out.append(data if n == len(data) else data[:n])    # a read of whole frames goes on uncopied
            if n < len(data):
                buf += data[n:]
        return out
