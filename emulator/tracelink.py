"""A vehicle's link replaying a logged link (``link.trace``; docs/linktrace.md, "Replayed by the proxy").

:class:`TraceLink` is the clean link (:class:`~emulator.links.CleanLink`) with the trace's loss process on the
GCS -> vehicle direction: every frame that direction carries moves the trace's Gilbert–Elliott chain once, at its
emulated time on the shared clock, and is lost while the chain is bad — Alg. 3's repetitions (a repetition the A2G
channel decodes is still lost where the chain is bad, as the simulator replays it) and every other frame alike, so
the vehicle side's tlog, put through ``gsrc-mav linktrace``, gives the trace back. The vehicle -> GCS direction
stays as the clean link leaves it (the paper's ideal uplink). Frames before the shared epoch is known have no
emulated time and pass. The chain's draws come from ``trace_rng`` of the vehicle's draw stream (the simulator's
for that vehicle and run 0), apart from the channel's, so a trace changes no draw of Alg. 3.
"""

from __future__ import annotations

from gsrc_mav.model.linktrace import scenario_trace_loss, trace_rng

from .links import DIRECTIONS, UP, CleanLink


class TraceLink(CleanLink):
    kind = "trace"

    def __init__(self, cfg, sysid: int, run: int, channel, epoch, now, release_cc, on_final):
        super().__init__(cfg, sysid, run, channel, epoch, now, release_cc, on_final)
        self.trace = scenario_trace_loss(cfg.scenario)
        self._rng = trace_rng(self.cc.draws.stream)     # the vehicle's draw stream, as the simulator's
        self.trace_lost = [0, 0]           # non-C&C frames the trace lost, per direction
        self.cc.loss = self._lost_at       # Alg. 3's repetitions: RepetitionState.loss

    def _lost_at(self, t: float) -> bool:
        return self.trace.lost(t, self._rng)

    def offer(self, d: int, data: bytes, spans, wall: float) -> None:
        clock = self.cc.clock
        if d != UP or clock is None:
            super().offer(d, data, spans, wall)
            return
        t = clock.emulated(wall)
        if spans is None:
            if self._lost_at(t):
                self.trace_lost[d] += 1
                return
        else:
            kept = [s for s in spans if not self._lost_at(t)]
            self.trace_lost[d] += len(spans) - len(kept)
            if not kept:
                return
            spans = kept
        super().offer(d, data, spans, wall)

    def accounts(self) -> dict:
        out = super().accounts()
        out["trace_lost"] = dict(zip(DIRECTIONS, self.trace_lost))
        return out
