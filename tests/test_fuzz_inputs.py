"""Malformed and hostile datagrams at the proxy's two sides and at the vehicle's port, interleaved with valid
traffic (gsrc_mav/fuzz.py's kinds): each rejection counted (the independent parser's count), nothing crashes, every
valid frame and command accounted for, SIGTERM still gives a partial summary and exit 143.

400 datagrams per target, seed 0, a few seconds each; ``--fuzz-long`` (20000) or GSRC_FUZZ_N for a longer run,
and ``gsrc-mav bench fuzz`` for the same as a report. No duration is asserted: every sync must be answered (the
wait is 30 s, for a loaded 2-core machine); ``bench fuzz`` prints the measured round trips.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsrc_mav.benchmarks.fuzz import check, run_target
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.mavlink.fuzz import KINDS, Corpus, expected
from vehicle_sim.action import Action
from vehicle_sim.modes import ARDUPILOT
from vehicle_sim.telemetry import MAX_STREAM_HZ


def test_corpus_is_seeded_and_covers_every_kind():
    c1, c2 = Corpus(np.random.default_rng(3)), Corpus(np.random.default_rng(3))
    first = [c1.datagram() for _ in range(300)]
    assert first == [c2.datagram() for _ in range(300)]
    assert {k for k, _ in first} == set(KINDS)
    assert max(len(d) for _, d in first) <= 65507


@pytest.mark.parametrize("kind, bad", [("truncated", 1), ("bad_crc", 1), ("bad_flags", 1)])
def test_each_broken_kind_is_one_rejection_and_no_frame(kind, bad):
    corpus = Corpus(np.random.default_rng(11))
    for _ in range(20):
        e = expected(getattr(corpus, kind)())
        assert e.bad == bad and e.frames == ()


def test_mixed_and_unknown_kinds_are_all_valid_frames():
    corpus = Corpus(np.random.default_rng(5))
    mixed = corpus.mixed_v1_v2()
    e = expected(mixed)
    assert e.bad == 0 and len(e.frames) >= 2 and {f[0] for f, _ in e.frames} == {0xFE, 0xFD}
    e = expected(corpus.unknown_msgid())
    assert e.bad == 0 and [mid for _, mid in e.frames] == [60001]


@pytest.mark.parametrize("param1, param2", [(math.nan, 4.0), (1.0, math.inf), (-math.inf, 4.0)])
def test_set_mode_with_non_finite_parameters_is_denied_not_a_crash(param1, param2):
    # Found by the fuzz test (and by issue 5's helper): int(inf) raised OverflowError and took the vehicle down.
    act = Action(ARDUPILOT)
    msg = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, param1, param2, 0, 0, 0, 0, 0)
    assert act.command_long(msg).result == m.MAV_RESULT_DENIED
    assert act.mode_name == "STABILIZE"


def test_message_interval_of_one_microsecond_is_clamped():
    # 1 µs asks for 1 MHz: the fuzz's hostile SET_MESSAGE_INTERVAL must not turn the vehicle into a flood.
    msg = m.MAVLink_command_long_message(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1.0, 0, 0, 0, 0, 0)
    out = Action(ARDUPILOT).command_long(msg)
    assert out.result == m.MAV_RESULT_ACCEPTED
    assert out.interval == (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAX_STREAM_HZ) and MAX_STREAM_HZ <= 1000


@pytest.mark.parametrize("target", ["vehicle", "proxy-gcs", "proxy-vehicle"])
def test_fuzzed_process_counts_every_rejection_and_handles_every_valid_frame(target, tmp_path, fuzz_n):
    # Every sync must be answered; how fast is the benchmark's to report (gsrc-mav bench fuzz), so the wait is long
    # enough for a loaded machine and a miss means a sync lost, not a slow one.
    r = run_target(target, tmp_path, fuzz_n, seed=0, sync_timeout=30.0)
    assert r["alive"] and r["syncs_missed"] == 0
    assert r["counted_bad"] == r["expected_bad"] > 0
    assert sum(r["counted_by_reason"].values()) == r["counted_bad"]
    assert r["exit_code"] == 143 and r["partial"] is True
    if target == "vehicle":
        assert r["handler_errors"] == 0, r["first_handler_error"]
        assert r["counted_unknown"] == r["expected_unknown"] > 0
        assert r["counted_setpoints"] == r["expected_setpoints"] and r["setpoints_accounted"]
        assert r["valid_cc_flown"] == r["valid_cc_sent"] == fuzz_n // 5
    else:
        assert r["frames_out_equal_frames_in"] and r["valid_frames_out"] > 0
        # What MAVLink's routing drops (frames to a system the far side does not have), by pymavlink's reading of
        # each frame's target, is what the proxy's router counted.
        assert r["routed_away"] == r["expected_routed_away"]
    if target == "proxy-gcs":
        assert r["cc_received"] == r["cc_delivered"] == r["trace_delivered"] == r["expected_cc"] >= fuzz_n // 5
    if target == "proxy-vehicle":
        assert r["position_reports"] == r["expected_positions"] >= fuzz_n // 5
    assert check(r) == []
