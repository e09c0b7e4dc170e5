"""A short soak: ``run_soak``'s two chains (proxy -> vehicle, proxy --egress-queue vaqom -> vehicle --queue hold)
at time_scale 1, bounded by a count of setpoints, not by time; ``gsrc-mav bench soak`` runs the long ones.

(a) Every structure of the proxies that grows with the traffic is at or under its bound at the end (the summary's
``held``), and the ones this traffic fills are full, so the RSS after the warm-up is that of a steady state.

(b) The RSS slope after the warm-up, in bytes per datagram, is under ``SLOPE_BOUND_B``. A leak of one object per
datagram keeps at least ~100 B a datagram (a frame's bytes object: 33 B of header + a 61 B setpoint, in pymalloc's
96 B class, plus the 8 B slot that holds it; a small dataclass or tuple of floats is more). Each datagram a process
reads is at least one setpoint: the proxies read every setpoint the kernel did not drop (``cc_received``), the plain
chain's vehicle every one its proxy delivered, the egress chain's vehicle every setpoint the egress queue sent. The
slope is fitted against the setpoints sent (each sample's ``cc_sent``) and scaled by sent / read, so drops at a
loaded process's socket do not hide a leak. Over the ``SETPOINTS - WARMUP`` = 10 000 setpoints after the warm-up
such a leak adds >= 1.0 MB, a slope >= 100 B; the bound, 40 B, is 400 kB over them. What today's code may still add
is well under it: the egress queue's ``aoi_at_start`` (4096 floats, ~130 kB in all, full by ~12 000 setpoints here)
if it fills late, 13 B; a step of glibc's heap (132 kB), 13 B. Measured (docs/robustness.md): 0-2 B, once 14 B; the
code before the transport read into one buffer, 154 B at the egress proxy; every datagram kept, 113-519 B.
"""

from __future__ import annotations

from gsrc_mav.benchmarks.soak import growth, run_soak
from gsrc_mav.model.receiver import TRACK_KEEP

RATE = 400.0              # setpoints per wall second, to each chain
SETPOINTS = 24_000        # the run: 60 s of streaming at RATE
WARMUP = 14_000           # setpoints before the RSS is fitted: the structures below are full by then
SLOPE_BOUND_B = 40.0      # bytes per datagram (the module's docstring gives the arithmetic)
INTERVAL_S = 2.0          # RSS samples: ~20 after the warm-up
# Structures that 16 000 setpoints (and the telemetry they make) fill: held at their bound at the end.
FILLED = ("duplicates_gcs", "duplicates_vehicle", "recent_snr")
FILLED_EGRESS = ("egress_emitted", "egress_seen")


def test_a_short_soak_holds_every_bounded_structure_at_its_bound_and_rss_flat_after_warmup(tmp_path):
    r = run_soak(tmp_path, None, INTERVAL_S, 0.0, RATE, "realistic", "gsrc", log=lambda *a: None,
                 setpoints=SETPOINTS)
    assert r["stopped_by"] is None, r["stopped_by"]
    assert set(r["exit_codes"].values()) == {143}, r["exit_codes"]          # each stopped by SIGTERM, summary written
    sent = r["samples"][-1]["cc_sent"]
    assert sent == SETPOINTS

    # (a) the bounded structures
    for chain in ("plain", "egress"):
        s = r["summaries"][f"proxy-{chain}"]
        held = s["held"]
        over = {k: v for k, v in held.items() if v["size"] > v["bound"]}
        assert not over, (chain, over)
        full = FILLED + (FILLED_EGRESS if chain == "egress" else ())
        assert {k: held[k]["size"] for k in full} == {k: held[k]["bound"] for k in full}, (chain, held)
        assert held["inflight"]["size"] == s["cc_pending"] and held["release_errors"]["size"] == s["cc_delivered"]
    egress_track = r["summaries"]["proxy-egress"]["held"]["egress_track"]["size"]
    assert TRACK_KEEP <= egress_track, egress_track                         # kept between keep and keep + keep // 4

    # (b) the RSS slope after the warm-up, per datagram read
    px, pe = r["summaries"]["proxy-plain"], r["summaries"]["proxy-egress"]
    read = {"proxy-plain": px["cc_received"], "vehicle-plain": px["cc_delivered"],
            "proxy-egress": pe["cc_received"], "vehicle-egress": pe["egress"]["sent"]}
    after = [s for s in r["samples"] if s["cc_sent"] >= WARMUP]
    assert len(after) >= 5, len(after)
    per_datagram = {}
    for name, n in read.items():
        assert n >= sent // 2, (name, n, sent)     # most setpoints reached each process: the slope is theirs
        g = growth(after, name, 0.0)
        per_datagram[name] = g["slope_b_per_setpoint"] * sent / n
    assert all(b < SLOPE_BOUND_B for b in per_datagram.values()), per_datagram
