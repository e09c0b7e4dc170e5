"""The proxy replaying a logged link (``link.trace``, emulator/tracelink.py): the GCS -> vehicle frames are lost as
the trace's chain says, C&C repetitions included, and the vehicle side's own log put through ``linktrace`` gives the
trace back (gsrc-mav bench linktrace): the frames lost exactly as the link counted them, each bin's loss rate
within its sampling error."""

from __future__ import annotations

import numpy as np

from gsrc_mav.benchmarks import linktrace as ex


def test_the_vehicle_sides_log_gives_the_trace_back(tmp_path):
    want, bins, s, received = ex.round_trip(tmp_path)
    assert s["link"] == "trace"
    sent = int(len(ex.BINS) * ex.RATE)
    # Exact: every frame the link lost is a gap in the BS's sequence (the first frame is the log's first record).
    assert sum(b.lost for b in bins) == s["frames_trace_lost"]["gcs"] == sent - received > 0
    for j, b in enumerate(bins[:len(ex.BINS)]):
        assert ex.within(want, j, b)[1], (j, b.lost, b.expected, want.pi[j])
    # Past the trace's end (trace_end: clean) nothing is lost.
    assert all(b.lost == 0 for b in bins[len(ex.BINS):])
def test_a_trace_that_loses_everything_loses_every_command(tmp_path):
    trace = ex.write_trace_file(tmp_path / "all.trace", bins=((1000, 1000),))
    p, veh = ex.drive([f"link.trace={trace}", "link.trace_end=lost"], seconds=0.2, cc_every=2)
    s = p.summary()
    assert s["cc_received"] == 50 and s["cc_lost"] == 50 and s["cc_delivered"] == 0
    assert veh.sent == []


def test_a_lossless_trace_changes_no_count_of_the_clean_link(tmp_path):
    trace = ex.write_trace_file(tmp_path / "none.trace", bins=((0, 1),))
    traced, veh_t = ex.drive([f"link.trace={trace}", "channel.power_dbm=3"], seconds=0.4, cc_every=2)
    clean, veh_c = ex.drive(["channel.power_dbm=3"], seconds=0.4, cc_every=2)
    a, b = traced.summary(), clean.summary()
    assert a["link"] == "trace" and b["link"] == "clean"
    for key in ("cc_received", "cc_delivered", "cc_lost", "repetitions"):
        assert a[key] == b[key], key
    assert 0 < a["cc_lost"] < a["cc_received"]
    assert [d for _, d in veh_t.sent] == [d for _, d in veh_c.sent]
    assert np.isclose(a["avg_transmissions"], b["avg_transmissions"])
