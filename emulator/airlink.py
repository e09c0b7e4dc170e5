"""A vehicle's link through a telemetry radio (docs/radio.md): :class:`AirLink`, Alg. 3 then the radio, and
:class:`ProxyRadio`, :class:`~gsrc_mav.model.radio.RadioLink` on the proxy's wall clock.

With a radio (a preset other than ``clean``) every frame, both ways, goes through it: what a side's FIFO lets go
(:mod:`emulator.forward`; a C&C frame once Alg. 3 has released it) is offered to that side's radio, frame by frame,
and the radio hands it to the other side's socket when it comes out of the far radio, or reports it lost. The radio
replaces the per-frame channel of ``emulation.frames: all``. The radio runs on emulated seconds of its own clock,
t = (wall - start) / time_scale from the proxy's start (so frames before the shared epoch is known have a time
too); the UAV's position and the scripted outages are read on the shared clock once it is set.

Its draws come from two numpy Generators, SeedSequence(seed, spawn_key=(run, 3 + side)) for the proxy's vehicle
``run`` (0-based), apart from the C&C's and the frames' streams, so a radio changes no draw of Alg. 3.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.radio import SIDES, RadioLink
from gsrc_mav.model.radio.network import NetworkPort, RadioNetwork
from gsrc_mav.model.scenario import Radio

from .links import UP, Link
from .radio import SideStatus

HEARTBEAT = 0


def radio_rngs(seed: int, run: int = 0) -> tuple[np.random.Generator, np.random.Generator]:
    return tuple(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(run, 3 + k))) for k in (0, 1))


def msgid_of_frame(frame) -> int:
    """The message id of one valid frame, from its header."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16) if frame[0] == 0xFD else frame[5]


class ProxyRadio:
    """The radio between the sides. ``deliver(side, data, cmd, wall_due)`` sends what side ``side`` sent out of the
    other side's socket; ``lost(side, cmd, cause, wall)`` hears of a lost C&C frame; ``send_status(side, data)``
    writes a RADIO_STATUS to side ``side``'s own device; ``where(wall)`` gives (the shared clock's t or None, the
    UAV's position)."""

    def __init__(self, cfg: Radio, channel: A2GChannel, seed: int, time_scale: float, wall_start: float,
                 deliver: Callable, lost: Callable, send_status: Callable, where: Callable, run: int = 0,
                 network: RadioNetwork | None = None):
        self.scale = time_scale
        self.start = wall_start
        self._deliver, self._lost_cc, self._send_status, self._where_wall = deliver, lost, send_status, where
        self.status = (SideStatus(), SideStatus())
        if network is None:
            self.link = RadioLink(cfg, channel, radio_rngs(seed, run), self._where, self._delivered, self._lost,
                                  self._status)
        else:       # vehicle ``run``'s port of a shared network (its draws: radio_rngs(seed, run), given to it)
            self.link = network.port(run, self._where, self._delivered, self._lost, self._status)

    def t(self, wall: float) -> float:
        return (wall - self.start) / self.scale

    def wall(self, t: float) -> float:
        return self.start + t * self.scale

    # ---- in -------------------------------------------------------------------------------------------
    def offer(self, side: int, data, spans, wall: float, cmd=None) -> None:
        """One frame (``spans`` None) or the frames at ``spans`` of ``data``, from side ``side``'s device."""
        link, t = self.link, (wall - self.start) / self.scale
        if spans is None:         # the common case, on every frame: no list, no copy of bytes
            if type(data) is not bytes:
                data = bytes(data)    # held until delivered: never a view of a buffer read into again
            if not link.offer(side, len(data), t, (data, cmd), msgid_of_frame(data) == HEARTBEAT) and cmd is not None:
                self._lost_cc(side, cmd, "dropped_full", wall)
            return
        for a, b in spans:
            frame = bytes(data[a:b])
            if not link.offer(side, len(frame), t, (frame, cmd), msgid_of_frame(frame) == HEARTBEAT) \
                    and cmd is not None:
                self._lost_cc(side, cmd, "dropped_full", wall)

    # ---- the scheduling contract on the wall clock -------------------------------------------------------
    def next_wall(self) -> float | None:
        d = self.link.next_deadline()
        return None if d is None else self.start + d * self.scale

    def next_delivery_wall(self) -> float | None:
        """When the far radio next hands a frame to its device: a release, which the proxy's loop spins for."""
        d = self.link.next_delivery()
        return None if d is None else self.start + d * self.scale

    def run_until_wall(self, wall: float) -> None:
        """Fire every event due by ``wall``, each at its own time; periodic RADIO_STATUS the loop could not send on
        time (a stall) is sent once, not once per missed period, as the clean path's."""
        link, t = self.link, (wall - self.start) / self.scale
        d = link.next_deadline()
        if d is None or d > t:
            return          # nothing due (a missed RADIO_STATUS is due too): the common case, asked per datagram
        link.skip_missed_status(t)
        d = link.next_deadline()
        while d is not None and d <= t:
            link.fire(d)
            d = link.next_deadline()

    # ---- the model's callbacks ------------------------------------------------------------------------------
    def _where(self, t: float):
        return self._where_wall(self.wall(t))

    def _delivered(self, side: int, token, t: float) -> None:
        frame, cmd = token
        self._deliver(side, frame, cmd, self.wall(t))

    def _lost(self, side: int, token, cause: str, t: float) -> None:
        if token[1] is not None:
            self._lost_cc(side, token[1], cause, self.wall(t))

    def _status(self, side: int, fields, t: float) -> None:
        self._send_status(side, self.status[side].frame(fields))

    def summary(self) -> dict:
        cfg = self.link.cfg
        network = "multipoint" if isinstance(self.link, NetworkPort) else "pair"
        return {"preset": cfg.preset, "tdm": cfg.tdm, "air_rate_bps": cfg.air_rate_bps,
                "serial_baud": cfg.serial_baud, "packet_bytes": cfg.packet_bytes, "network": network,
                **self.link.accounts()}


class AirLink(Link):
    """Alg. 3, then the radio for every frame: what each direction's FIFO lets go (a C&C frame once Alg. 3 has
    released it) is offered to that side's radio, and the far radio hands it to the other side's socket (C&C
    through the proxy's ``release_cc``, its release error measured from the hand-over) or loses it."""

    kind = "radio"

    def __init__(self, cfg, sysid: int, run: int, channel: A2GChannel, epoch, now, release_cc, on_final,
                 network: RadioNetwork | None = None, wall_start: float | None = None):
        super().__init__(cfg, sysid, run, channel, epoch, now, release_cc, on_final)
        sc = cfg.scenario
        self.air = ProxyRadio(sc.radio, channel, cfg.seed, sc.emulation.time_scale,
                              now() if wall_start is None else wall_start, self._air_deliver, self._air_lost,
                              self._air_status, self._air_where, run, network)
        self.medium = network          # a fleet's links on one network: one process (emulator/deadlines.py)

    def _out(self, d: int, data, spans, wall: float) -> None:
        self.air.offer(d, data, spans, wall)

    def _release(self, cmd, _due: float) -> None:
        self.air.offer(UP, cmd.data, None, self.now(), cmd)

    def next_deadline(self) -> float | None:
        a, b = super().next_deadline(), self.air.next_wall()
        return b if a is None else a if b is None else min(a, b)

    def next_action(self) -> float | None:
        a, b = super().next_action(), self.air.next_wall()
        return b if a is None else a if b is None else min(a, b)

    def next_release(self) -> float | None:
        a, b = super().next_release(), self.air.next_delivery_wall()
        return b if a is None else a if b is None else min(a, b)

    def fire(self, t: float) -> None:
        self.air.run_until_wall(t)
        super().fire(t)

    def _air_deliver(self, side: int, frame: bytes, cmd, wall_due: float) -> None:
        """Out of the far radio: to the other side's socket (a C&C frame as Alg. 3's release would go)."""
        if cmd is not None:
            self.release_cc(self, cmd, wall_due)
        else:
            self.send(side, frame, None, self.now())

    def _air_lost(self, _side: int, cmd, cause: str, wall: float) -> None:
        if not cmd.final:
            self.cc.lost_on_radio(cmd, cause, wall)

    def _air_status(self, side: int, data: bytes) -> None:
        """A radio's RADIO_STATUS to its own device: not over the air."""
        s = self.sides[side]
        if s.ep.send(data):
            self.status.sent += 1
            if s.tlog is not None:
                s.tlog.write(self.now(), data)

    def _air_where(self, wall: float):
        clock = self.cc.clock
        t = clock.emulated(wall) if clock is not None else None
        return t, self.positions.at(t, clock)

    def accounts(self) -> dict:
        """The radio's accounts, per direction: every frame offered is delivered, dropped at a full air queue,
        lost on the air (by cause) or still pending."""
        out = super().accounts()
        out["radio"] = {**self.air.summary(), "cc_lost_on_radio": self.cc.radio_lost}
        return out


def air_links(cfg, channel: A2GChannel, epoch, now, release_cc, on_final) -> list[AirLink]:
    """One :class:`AirLink` per vehicle of ``cfg.vehicles`` (system ids, in order: vehicle ``run`` is the run-th).
    One vehicle: its own radio pair, exactly as ever. Several: one radio network, the GCS radio and a radio per
    vehicle on SiK multipoint's slots (:mod:`gsrc_mav.model.radio.network`), shared by the links, on one radio
    clock from now. A full-duplex radio (no TDM) with several vehicles is refused (ValueError, one line)."""
    vehicles = tuple(cfg.vehicles)
    if len(vehicles) == 1:
        return [AirLink(cfg, vehicles[0], 0, channel, epoch, now, release_cc, on_final)]
    network = RadioNetwork(cfg.scenario.radio, channel, [radio_rngs(cfg.seed, run) for run in range(len(vehicles))])
    start = now()
    return [AirLink(cfg, sysid, run, channel, epoch, now, release_cc, on_final, network, start)
            for run, sysid in enumerate(vehicles)]


__all__ = ["AirLink", "ProxyRadio", "SIDES", "air_links", "msgid_of_frame", "radio_rngs"]
