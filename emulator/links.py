"""A vehicle's link through the proxy, one interface for every kind (docs/design.md §4, "The proxy as a composition").

A link joins the GCS side and one vehicle's side, both ways (``UP``: GCS -> vehicle, ``DOWN``: vehicle -> GCS). It
holds what is that vehicle's: Alg. 3's C&C state (:class:`~emulator.link.CcLink`), the vehicle's position reports
(the channel is drawn where it is), each direction's FIFO (:class:`~emulator.forward.OrderedOut`: a direction keeps
its order) and the draw's wait for a position report. Its kind is chosen when the proxy is built:

- :class:`CleanLink`: the link of docs/design.md §4: C&C through Alg. 3, the rest at once (in order) or through
  the per-frame channel (``emulation.frames: all``); the proxy's own RADIO_STATUS;
- :class:`~emulator.airlink.AirLink`: the same Alg. 3, then a telemetry radio for every frame (docs/radio.md).

The interface: ``submit_cc`` and ``offer`` take frames in, ``next_deadline()`` / ``next_action()`` /
``next_release()`` / ``fire(wall)`` move them on the wall clock, ``accounts()`` reports. What leaves goes out of its
sides (``attach``) or, for C&C, through ``release_cc(link, cmd, due)``, the proxy's (vehicle gaps, the egress
queue).
"""

from __future__ import annotations

import math

from gsrc_mav.mavlink.position import PositionTracker
from gsrc_mav.model import fleet
from gsrc_mav.model.channel import A2GChannel

from .forward import OrderedOut, earliest_ready
from .gaps import GapTracker
from .link import CcLink, FrameChannel
from .radio import RadioStatus

UP, DOWN = 0, 1
DIRECTIONS = ("gcs", "vehicle")      # a direction by the side that sent


class Link:
    """What both kinds share: Alg. 3, the FIFOs, the draw's wait for a position report, the way out."""

    kind = ""
    medium = None       # what this link's events share with other links' (a radio network), None: its own alone

    def __init__(self, cfg, sysid: int, run: int, channel: A2GChannel, epoch, now, release_cc, on_final):
        sc = cfg.scenario
        self.cfg = cfg
        self.sysid = sysid
        self.run = run
        self.now = now
        self.release_cc = release_cc           # (link, cmd, due): a C&C frame out of the link, to the vehicle
        # Until its first report, the vehicle is where its trajectory starts (the fleet's offset for it).
        p0 = sc.trajectory.p0 if run >= sc.fleet.vehicles else sc.trajectory.p0 + fleet.offsets(sc)[run]
        self.positions = PositionTracker(p0)
        scheme = sc.scheme(cfg.scheme)
        many = len(cfg.vehicles) > 1
        self.cc = CcLink(channel, sc.k_max_of(scheme), sc.link.t_rep, sc.timing.tti, cfg.seed, self.positions,
                         epoch.clock, cfg.max_inflight, on_final=on_final, run=run, sysid=sysid if many else None)
        self.gaps = GapTracker()               # the vehicle side's gaps (emulator/gaps.py)
        self.fifo = (OrderedOut(), OrderedOut())
        self.sides = (None, None)              # (the GCS side, this vehicle's side), from attach()
        self.status = RadioStatus(0.0, sc.channel.noise_dbm)
        self.cc_order_drops = 0                # C&C frames refused because the UP FIFO was full
        self.draws_waited = 0                  # draws that waited for the vehicle's report of their instant
        self._hold: list | None = None         # [heap tie, wall until which that draw waits, counted]

    def attach(self, gcs, vehicle) -> None:
        self.sides = (gcs, vehicle)

    # ---- in ---------------------------------------------------------------------------------------
    def submit_cc(self, frame: bytes, msgid: int, time_boot_ms: int, wall: float) -> None:
        out = self.fifo[UP]
        if out.full():
            self.cc_order_drops += 1
            return
        cmd = self.cc.submit(frame, msgid, time_boot_ms, wall)
        if cmd is not None:
            out.push_cc(cmd)

    def offer(self, d: int, data: bytes, spans, wall: float) -> None:
        """A frame (or the passing frames of one datagram) needing no repetition: at once if nothing of its
        direction waits ahead of it, else into its direction's FIFO."""
        out = self.fifo[d]
        if not out.q:
            self._out(d, data, spans, wall)
        else:
            out.push_frame(data, spans, wall)

    def _out(self, d: int, data, spans, wall: float) -> None:
        """A frame whose turn has come, onto the link's medium."""
        raise NotImplementedError

    def _release(self, cmd, due: float) -> None:
        """A C&C frame whose arrival and turn have come."""
        raise NotImplementedError

    def send(self, d: int, data, spans, wall: float) -> bool:
        """Out of the far side's endpoint, counted on the side that sent it."""
        src, dst = (self.sides[0], self.sides[1]) if d == UP else (self.sides[1], self.sides[0])
        return src.counted_send(dst, data, spans, wall)

    # ---- the scheduling contract on the wall clock --------------------------------------------------
    def next_deadline(self) -> float | None:
        """The earliest of Alg. 3's draws and arrivals (a draw held for its position report: until then) and the
        frames waiting in either direction."""
        cc = self.cc
        dl = cc.next_deadline()
        if dl is not None:
            hold = self._draw_hold(dl)
            dl = cc.clock.wall(dl) if hold is None else max(hold, cc.clock.wall(dl))
        up, down = self.fifo
        return earliest_ready(dl, up, down) if up.q or down.q else dl

    def next_action(self) -> float | None:
        """The earliest wall time ``fire`` does anything: ``next_deadline()`` but for a draw's wait for its position
        report, so a waiting draw is fired (and counted as waiting) from its own time on, as when every link was
        fired on every pass of the loop (emulator/deadlines.py)."""
        cc = self.cc
        dl = cc.next_deadline()
        if dl is not None:
            dl = cc.clock.wall(dl)
        up, down = self.fifo
        return earliest_ready(dl, up, down) if up.q or down.q else dl

    def next_release(self) -> float | None:
        """The earliest moment a frame leaves (a C&C release, a frame waiting in a direction), not a draw."""
        r = self.cc.next_release()
        up, down = self.fifo
        return earliest_ready(r, up, down) if up.q or down.q else r

    def fire(self, t: float) -> None:
        """Alg. 3's events due by wall ``t``, each at its own emulated time (a draw waiting for its position report,
        and what follows it, waits), then each direction's frames whose turn has come, in order."""
        cc = self.cc
        dl = cc.next_deadline()
        if dl is not None:
            fire, wall = cc.fire, cc.clock.wall
            while dl is not None and wall(dl) <= t:
                hold = self._draw_hold(dl)
                if hold is not None and t < hold:
                    if not self._hold[2]:
                        self._hold[2] = True
                        self.draws_waited += 1
                    break
                fire(dl)
                dl = cc.next_deadline()
        up, down = self.fifo
        if up.q:
            up.fire(t, self._fifo_up, self._release)
        if down.q:
            down.fire(t, self._fifo_down, None)

    def _fifo_up(self, data, spans, _due: float) -> None:
        self._out(UP, data, spans, self.now())

    def _fifo_down(self, data, spans, _due: float) -> None:
        self._out(DOWN, data, spans, self.now())

    def _draw_hold(self, t: float) -> float | None:
        """The wall time until which Alg. 3's next event, a repetition's draw at ``t``, waits for the vehicle's
        stamped report of ``t``; None when it need not (not a draw, the report has come, or the vehicle sends no
        stamped reports). The wait ends ``2 spin`` before the arrival the draw would have if made now and before
        the next release due, so it never makes a release late, and after ``position_wait`` (docs/design.md §4)."""
        positions = self.positions
        if not positions.stamped or positions.covers(t):
            return None
        cc = self.cc
        ahead = cc.draw_ahead()
        if ahead is None:
            return None
        tie = ahead[0]
        if self._hold is None or self._hold[0] != tie:
            _, t_draw, t_arrival = ahead
            clock, margin = cc.clock, 2 * self.cfg.spin
            end = clock.wall(t_draw + self.cfg.position_wait)
            if t_arrival != math.inf:
                end = min(end, clock.wall(t_arrival) - margin)
            release = cc.next_release()
            if release is not None:
                end = min(end, release - margin)
            self._hold = [tie, end, False]
        return self._hold[1]

    # ---- reporting --------------------------------------------------------------------------------
    def held(self) -> dict[str, dict[str, int]]:
        """The size and bound of each structure of this link that grows with the traffic (the summary's ``held``):
        Alg. 3's, and each direction's FIFO."""
        out = self.cc.held()
        for name, q in zip(DIRECTIONS, self.fifo):
            out[f"order_{name}"] = {"size": len(q.q), "bound": q.limit}
        return out

    def accounts(self) -> dict:
        """Per direction (by the side that sent): frames that waited behind an earlier one, and refused with the
        FIFO full; the kind's own (``channel_lost``; ``trace_lost``; ``radio``)."""
        return {"order_held": {n: q.held for n, q in zip(DIRECTIONS, self.fifo)},
                "order_drops": {n: q.dropped for n, q in zip(DIRECTIONS, self.fifo)},
                "channel_lost": {n: 0 for n in DIRECTIONS}, "trace_lost": {n: 0 for n in DIRECTIONS}, "radio": None}


class CleanLink(Link):
    """Alg. 3 over the A2G channel; with ``emulation.frames: all`` every other frame crosses the channel once
    (:class:`~emulator.link.FrameChannel`); RADIO_STATUS from the link's state towards the GCS."""

    kind = "clean"

    def __init__(self, cfg, sysid: int, run: int, channel: A2GChannel, epoch, now, release_cc, on_final):
        super().__init__(cfg, sysid, run, channel, epoch, now, release_cc, on_final)
        sc = cfg.scenario
        self.status = RadioStatus(cfg.radio_status_hz, sc.channel.noise_dbm)
        self.frame_channels = tuple(FrameChannel(channel, cfg.seed, d, self.positions, sc.emulation.time_scale, run)
                                    for d in (UP, DOWN)) if sc.emulation.frames == "all" else None
        self.channel_lost = [0, 0]            # frames: all -- frames the channel lost, per direction (C&C aside)

    def offer(self, d: int, data: bytes, spans, wall: float) -> None:
        channels = self.frame_channels
        if channels is None:
            super().offer(d, data, spans, wall)
            return
        ready = channels[d].arrival(len(data), wall, self.cc.clock)
        if ready is None:
            self.channel_lost[d] += 1 if spans is None else len(spans)
            return
        self.fifo[d].push_frame(data, spans, ready)

    def _out(self, d: int, data, spans, wall: float) -> None:
        self.send(d, data, spans, wall)

    def _release(self, cmd, due: float) -> None:
        self.release_cc(self, cmd, due)

    def accounts(self) -> dict:
        out = super().accounts()
        out["channel_lost"] = dict(zip(DIRECTIONS, self.channel_lost))
        return out
