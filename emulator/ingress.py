"""The per-frame path, written once for every side (docs/design.md §4): a side's datagrams read, copies dropped
before any parsing, frames validated (malformed ones counted per side and dropped, the valid frames of the same
datagram still going through), routed (:mod:`emulator.router`), the frames the proxy reads read
(:mod:`emulator.reports`), C&C frames from the GCS side into their links' Alg. 3 and every other frame into its
links' direction (:mod:`emulator.links`).

The hot path reads no more than it needs: a datagram that is one valid frame is recognised from its header and CRC
(:func:`~emulator.frames.single`) and, unless it is C&C, offered on unchanged; C&C frames give only their
time_boot_ms (:class:`~emulator.frames.FieldReader`), not a pymavlink message object.
"""

from __future__ import annotations

from . import frames as fr
from .forward import Side
from .links import DOWN, UP


class Ingress:
    """``forward(side)`` takes in every datagram waiting at ``side``. ``release_first()`` / ``release_if_due()``
    are the proxy's: releases go before (and between) the datagrams; ``latched()`` hears the first C&C set the
    shared clock; ``touch(link)`` (a fleet's, emulator/deadlines.py; None with one link) hears of every link a
    datagram changed, before the next release is asked for."""

    def __init__(self, cc_types, router, reports, epoch, latched, now, release_first, release_if_due, touch=None):
        self.cc_ids = frozenset(fr.msgid_of(name) for name in cc_types)
        self.router, self.reports, self.epoch, self.latched = router, reports, epoch, latched
        self.now, self.release_first, self.release_if_due = now, release_first, release_if_due
        self.touch = touch
        self.cc_decode_errors = 0
        # The fields read of a C&C frame. A C&C type without time_boot_ms (or with arrays) is decoded by pymavlink
        # and fails there the same way: counted in cc_decode_errors.
        self._cc_readers: dict[int, fr.FieldReader | None] = {}
        for msgid in self.cc_ids:
            try:
                self._cc_readers[msgid] = fr.FieldReader(msgid, ("time_boot_ms",))
            except ValueError:
                self._cc_readers[msgid] = None

    def read(self, src: Side) -> list[bytes]:
        """A side's datagrams (a TCP side's reads come as units of whole frames, gsrc_mav.mavlink.framing). On a
        vehicle side its link's gap closes with the first datagram the kernel took in after it opened (those before
        are the dead vehicle's last words); a connection's end is counted in the endpoint's ``refused``, which opens
        one."""
        gaps = src.link.gaps if src.link is not None else None
        if gaps is None or gaps.open is None:
            return src.ep.recv()
        stamped = src.ep.recv_stamped()
        for stamp, _ in stamped:
            if gaps.heard(self.now(), stamp):
                break
        return [data for _, data in stamped]

    def forward(self, src: Side) -> None:
        """Every datagram waiting at ``src``: copies dropped, frames validated and routed, C&C into its links'
        Alg. 3, reports read, the rest into its links' direction in order."""
        now = self.now
        single = fr.single
        is_copy = src.copies.is_copy
        link = src.link
        from_gcs = link is None
        d = UP if from_gcs else DOWN
        cc_ids = self.cc_ids if from_gcs else ()
        readers = self.reports.gcs if from_gcs else self.reports.vehicle
        router = self.router
        tlog_in = src.tlog
        touch = self.touch
        for data in self.read(src):
            self.release_first()
            if is_copy(data):
                continue
            msgid = single(data)
            t = now()
            if msgid is not None:
                # One valid frame, the common datagram: no Frame objects, no copies.
                if tlog_in is not None:
                    tlog_in.write(t, data)
                dests = router.from_gcs(data, msgid) if from_gcs else \
                    (link,) if router.from_vehicle(link, data, msgid) else ()
                if msgid in cc_ids:
                    self.submit_cc(dests, data, msgid, t)
                else:
                    if msgid in readers:
                        readers[msgid](data, t, link)
                    for dest in dests:
                        dest.offer(d, data, None, t)
                    if touch is not None:
                        self._touch(link, dests)
                self.release_if_due()
                continue
            found, bad, _ = fr.scan(data, reasons=src.reasons)
            if bad:
                src.malformed += bad
            if tlog_in is not None and found:
                tlog_in.write(t, data, [(f.start, f.end) for f in found])
            passing: dict = {}
            for f in found:
                frame = data[f.start:f.end]
                if len(found) > 1 and is_copy(frame):
                    continue        # a frame repeated in (or across) datagrams: a copy as well
                dests = router.from_gcs(data, f.msgid, f.start) if from_gcs else \
                    (link,) if router.from_vehicle(link, data, f.msgid, f.start) else ()
                if f.msgid in cc_ids:
                    self.submit_cc(dests, frame, f.msgid, t)
                    continue
                if f.msgid in readers:
                    readers[f.msgid](frame, t, link)
                for dest in dests:
                    passing.setdefault(dest, []).append(f)
            for dest, fs in passing.items():
                if len(fs) == len(found) and not bad:
                    out, spans = data, [(f.start, f.end) for f in fs]     # the datagram unchanged
                else:
                    out = b"".join(data[f.start:f.end] for f in fs)
                    spans, at = [], 0
                    for f in fs:
                        spans.append((at, at + f.end - f.start))
                        at += f.end - f.start
                dest.offer(d, out, spans, t)
            if touch is not None:
                self._touch(link, passing)
            # A burst must not hold back a release that has come due.
            self.release_if_due()

    def _touch(self, link, dests) -> None:
        """The links a datagram's frames went into, and a vehicle side's own (its position reports)."""
        touch = self.touch
        if link is not None:
            touch(link)
        for dest in dests:
            touch(dest)

    def submit_cc(self, links, frame: bytes, msgid: int, wall: float) -> None:
        try:
            reader = self._cc_readers[msgid]
            time_boot_ms = int(reader.read(frame)[0] if reader is not None else fr.decode(frame).time_boot_ms)
        except Exception:
            self.cc_decode_errors += 1
            return
        if links and self.epoch.clock is None and self.epoch.first_cc(wall, time_boot_ms):
            self.latched()      # no --epoch and no announcement: the first C&C fixes it (design.md §2)
        for link in links:
            link.submit_cc(frame, msgid, time_boot_ms, wall)
            if self.touch is not None:
                self.touch(link)
        self.release_if_due()     # repetition 1 is due at t_gen, which has passed: draw it now
