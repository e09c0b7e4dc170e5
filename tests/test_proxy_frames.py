"""The proxy's own frame scanner accepts and rejects exactly what pymavlink's robust parser does."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from emulator import frames as fr
from gsrc_mav.mavlink.frames import cc_message

dialect = fr.dialect


def _mav(sysid=1, compid=1, signed=False):
    mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 1234567
    return mav


def good_frames() -> list[bytes]:
    """Valid frames of every shape: v1, v2, signed v2, C&C, zero-trimmed payloads, an unknown message id."""
    m2, m1, ms = _mav(), _mav(2, 1), _mav(3, 1, signed=True)
    hb = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
    lpn = dialect.MAVLink_local_position_ned_message(1000, 1.5, -2.0, -20.0, 3000.0, 2000.0, 0.0)
    out = [hb.pack(m2), hb.pack(m1, force_mavlink1=True), hb.pack(ms), lpn.pack(m2),
           lpn.pack(m1, force_mavlink1=True), cc_message((3000.0, 2000.0, 0.0), 42).pack(m2),
           cc_message((0.0, 0.0, 0.0), 0).pack(ms),   # zeros trimmed from the payload, then signed
           dialect.MAVLink_command_ack_message(400, 0).pack(m2)]
    # A MAVLink 2 frame of a message id the dialect does not know: pymavlink accepts it without a CRC check.
    payload = b"\x01\x02\x03"
    unknown = bytes([0xFD, len(payload), 0, 0, 7, 1, 1]) + (60001).to_bytes(3, "little") + payload + b"\xaa\xbb"
    out.append(unknown)
    return out


def bad_frames(good: list[bytes]) -> list[bytes]:
    hb = good[0]
    crc = bytearray(hb)
    crc[-1] ^= 0xFF                               # wrong CRC
    payload = bytearray(hb)
    payload[12] ^= 0x01                           # a payload bit flipped: CRC no longer matches
    flags = bytearray(hb)
    flags[2] = 0x02                               # an incompatibility flag this MAVLink does not know
    v1crc = bytearray(good[1])
    v1crc[-2] ^= 0x10
    return [bytes(crc), bytes(payload), bytes(flags), bytes(v1crc), b"\x00\x11garbage\x22"]


def pymavlink_accepts(datagram: bytes) -> list[bytes]:
    """What a fresh pymavlink parser (robust parsing, as mavutil sets it) returns as messages for one datagram."""
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    msgs = mav.parse_buffer(datagram) or []
    return [bytes(m.get_msgbuf()) for m in msgs if not isinstance(m, dialect.MAVLink_bad_data)]


def ours_accepts(datagram: bytes) -> list[bytes]:
    found, _, _ = fr.scan(datagram)
    return [datagram[f.start:f.end] for f in found]


def test_scanner_finds_each_good_frame_with_its_id_and_version():
    good = good_frames()
    found, bad, consumed = fr.scan(b"".join(good))
    assert bad == 0 and consumed == sum(map(len, good))
    assert [f.msgid for f in found] == [0, 0, 0, 32, 32, 84, 84, 77, 60001]
    assert [f.v2 for f in found] == [True, False, True, True, False, True, True, True, True]
    assert [f.signed for f in found] == [False, False, True, False, False, False, True, False, False]


@pytest.mark.parametrize("i", range(5))
def test_each_bad_frame_is_rejected_like_pymavlink(i):
    good = good_frames()
    bad = bad_frames(good)[i]
    datagram = good[0] + bad + good[3]
    found, n_bad, _ = fr.scan(datagram)
    assert n_bad == 1
    assert ours_accepts(datagram) == pymavlink_accepts(datagram) == [good[0], good[3]]


def test_cut_off_frame_is_bad_in_a_datagram_and_waits_in_a_stream():
    hb = good_frames()[0]
    data = hb + hb[:7]
    assert fr.scan(data) [1:] == (1, len(data))
    found, bad, consumed = fr.scan(data, stream=True)
    assert len(found) == 1 and bad == 0 and consumed == len(hb)


def test_accepts_the_same_frames_as_pymavlink_on_a_fuzzed_mix():
    """500 datagrams of good and bad frames, with random byte flips, truncations and garbage."""
    rng = np.random.default_rng(20240601)
    good = good_frames()
    pool = good + bad_frames(good)
    mismatches = 0
    accepted_total = 0
    for _ in range(500):
        parts = [pool[j] for j in rng.integers(0, len(pool), size=rng.integers(1, 5))]
        data = bytearray(b"".join(parts))
        for _ in range(rng.integers(0, 3)):
            data[rng.integers(0, len(data))] = int(rng.integers(0, 256))
        if rng.random() < 0.2:
            data = data[: rng.integers(1, len(data) + 1)]
        data = bytes(data)
        ours, theirs = ours_accepts(data), pymavlink_accepts(data)
        accepted_total += len(theirs)
        mismatches += ours != theirs
    assert mismatches == 0
    assert accepted_total > 300      # the mix keeps plenty of valid frames, so the comparison means something


def test_decode_reads_time_boot_ms_of_a_cc_frame():
    data = cc_message((1000.0, -2000.0, 0.0), 123456).pack(_mav())
    m = fr.decode(data)
    assert m.time_boot_ms == 123456 and m.vx == 1000.0 and m.vy == -2000.0
    assert struct.unpack_from("<I", data, 10)[0] == 123456   # the first payload field on the wire


def test_msgid_of_names():
    assert fr.msgid_of("set_position_target_local_ned") == 84
    with pytest.raises(ValueError):
        fr.msgid_of("NO_SUCH_MESSAGE")


def test_single_agrees_with_scan_on_every_datagram_of_a_corrupted_mix():
    # single() is the forwarder's fast path: it must name a msgid exactly when scan() finds one frame spanning the
    # whole datagram and nothing bad, and must never accept what scan() rejects.
    good = good_frames()
    pool = good + bad_frames(good)
    rng = np.random.default_rng(7)
    singles = 0
    for _ in range(600):
        parts = [pool[j] for j in rng.integers(0, len(pool), size=rng.integers(1, 3))]
        data = bytearray(b"".join(parts))
        if rng.random() < 0.3:
            data[rng.integers(0, len(data))] = int(rng.integers(0, 256))
        if rng.random() < 0.1:
            data = data[: rng.integers(1, len(data) + 1)]
        data = bytes(data)
        found, bad, _ = fr.scan(data)
        one = len(found) == 1 and bad == 0 and found[0].start == 0 and found[0].end == len(data)
        assert fr.single(data) == (found[0].msgid if one else None), data.hex()
        singles += one
    assert singles > 100       # plenty of one-frame datagrams, so the agreement is tested both ways


def test_crc_with_fastcrc_equals_pymavlinks_python_crc():
    from pymavlink.generator.mavcrc import x25crc_slow

    rng = np.random.default_rng(3)
    for n in (0, 1, 9, 60, 280):
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        extra = int(rng.integers(0, 256))
        c = x25crc_slow(data)
        c.accumulate(bytes((extra,)))
        buf = b"\xfd" + data + struct.pack("<H", c.crc)
        assert fr._crc_ok(buf, 0, 1 + n, extra)
        assert not fr._crc_ok(buf, 0, 1 + n, (extra + 1) % 256)


@pytest.mark.parametrize("v1", [False, True])
def test_field_reader_reads_what_pymavlink_decodes(v1):
    # The proxy's C&C and position fields, read from the bytes, against pymavlink's full decode of the same frame;
    # an all-zero C&C has its MAVLink 2 payload cut to 1 byte (trailing zeros dropped), the reader must pad it.
    m = _mav()
    zeros = dialect.MAVLink_set_position_target_local_ned_message(0, 0, 0, 0, 0, *([0.0] * 11))
    gi = dialect.MAVLink_set_position_target_global_int_message(987654, 1, 1, 6, 3527, 473977420, 85455940, 20.0,
                                                                 1.5, -2.5, 0.0, 0, 0, 0, 0, 0)
    frames = [cc_message((1000.0, -2000.0, 3.0), 123456).pack(m, force_mavlink1=v1),
              zeros.pack(m, force_mavlink1=v1), gi.pack(m, force_mavlink1=v1),
              dialect.MAVLink_local_position_ned_message(77, 81.0, 79.0, -20.0, 3000.0, -2000.0, 0.5).pack(
                  m, force_mavlink1=v1)]
    if not v1:
        assert frames[1][1] == 1       # the payload really was trimmed
    for data in frames:
        msgid = fr.single(data)
        ref = fr.decode(data)
        names = ("time_boot_ms",) if msgid != 32 else ("x", "y", "z", "vx", "vy", "vz")
        assert fr.FieldReader(msgid, names).read(data) == tuple(getattr(ref, n) for n in names)
    with pytest.raises(ValueError):
        fr.FieldReader(fr.msgid_of("COMMAND_LONG"), ("time_boot_ms",))    # no such field
