"""``gsrc-mav bench gcs`` (gsrc_mav/benchmarks/gcs/): the lower bound against a hand computation, the ground
station profiles' give-up logic on an injected clock, and, over loopback sockets, a full parameter download and a
50-item mission upload through ``sik-lossy`` with the proxy's radio accounts adding up exactly per direction.
Count-based: no wall-clock duration is asserted."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest

from gsrc_mav.benchmarks.gcs import bound, links, measure, profiles, table, transfers
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.radio.timing import sik_tdm
from gsrc_mav.model.scenario import load_scenario

QGC, MAVSDK = profiles.PROFILES["qgc"], profiles.PROFILES["mavsdk"]


def radio(*overrides):
    return load_scenario("realistic", list(overrides)).radio


# ---- the lower bound ----------------------------------------------------------------------------------------
def test_sik_one_way_rate_is_the_serial_line_and_its_air_is_744_bytes_a_round():
    # SiK at 64 kbps (tdm.c): 9 ticks a byte, latency 130 ticks, window 3 (130 + 250 * 9) = 7140 ticks. Packets of
    # 250 B take 130 + 252 * 9 = 2398 ticks: two fit (4796), the third gets (7140 - 4796 - 130) // 9 - 2 = 244 B.
    # A round with the other side idle: 7140 + 260 (silence) + 130 + 2 * 9 (its empty packet) + 260 = 7808 ticks.
    air = 744 / (7808 * 16e-6)
    assert sik_tdm(64000.0, 252, 0.131).window_bytes(250) == 744        # the radio model's window, asked directly
    assert bound.one_way_rate(radio("radio.preset=sik", "radio.serial_baud=0")) == pytest.approx(air, rel=1e-12)
    assert air == pytest.approx(5955.4, abs=0.1)
    # 57 600 baud, 10 bits a byte: 5760 B/s, below the air's
    assert bound.one_way_rate(radio("radio.preset=sik")) == 5760.0
    assert bound.one_way_rate(radio("radio.preset=elrs")) == 500.0          # 4000 bps full duplex, no serial limit
    assert bound.one_way_rate(radio()) is None


def test_parameter_download_bound_is_every_param_value_frame_over_the_rate():
    up, down = bound.op_bytes("params")
    # 1059 PARAM_VALUE of MAVLink 2: 10 header + 25 payload (param_type last, never 0: nothing truncated) + 2 CRC
    assert down == 1059 * 37
    assert up == 10 + 2 + 2           # PARAM_REQUEST_LIST: target system and component
    assert bound.lower_bound(up, down, 5760.0) == pytest.approx((14 + 39183) / 5760.0)    # 6.805 s on sik
    assert bound.lower_bound(up, down, 500.0) == pytest.approx(39197 / 500.0)            # 78.4 s on elrs
    assert bound.lower_bound(up, down, None) == 0.0


def test_mission_bound_counts_the_count_items_requests_and_ack():
    items = transfers.mission_items(50)
    up, down = bound.op_bytes("upload", items=items)
    # MISSION_ITEM_INT: 37 B of payload (mission_type 0, the extension, truncated) + 12; MISSION_COUNT: count 50,
    # targets (the zero mission_type truncated) 4 + 12; MISSION_REQUEST_INT k: seq, targets, 4 B + 12 (k = 0: the
    # seq's zero bytes are not last, nothing more truncates); MISSION_ACK ACCEPTED: targets, then type 0: 2 + 12.
    assert up == 16 + 50 * 49
    assert down == 50 * 16 + 14
    d_up, d_down = bound.op_bytes("download", items=items)
    assert (d_up, d_down) == (14 + 50 * 16 + 14, 16 + 50 * 49)


# ---- the profiles' values against their sources -------------------------------------------------------------
SOURCES = json.loads((Path(__file__).parent / "data" / "gcs_sources.json").read_text())


def cited_value(cite: profiles.Cite) -> float:
    """The value a citation's rule gives from the recorded source lines: each constant's number as written there
    (the code before any comment, its last number: ``= 1500;``, ``setInterval(5000);``, ``{0.5}``, ``0.5f``)."""
    record = {(f["repo"], f["path"]): f for f in SOURCES["files"]}
    numbers = []
    for path, name in cite.refs:
        f = record[(cite.repo, path)]
        assert profiles.COMMITS[(cite.repo, path)] == f["commit"], (path, "cited at another commit than recorded")
        line = f["lines"][name]
        code = line.split("//")[0]
        assert name.rsplit(".", 1)[-1] in code, (name, line)
        numbers.append(float(re.findall(r"\d+(?:\.\d+)?", code)[-1]))
    return eval(cite.rule, {}, dict(zip("abcd", numbers)))


def mismatches(profile_set: dict) -> list[str]:
    """Every profile field whose value does not follow from its cited source, or that has no citation."""
    bad = []
    for name, prof in profile_set.items():
        cites = profiles.CITES[name]
        for f in dataclasses.fields(prof):
            if f.name in ("name", "upload_resends_item"):
                continue
            value, cite = getattr(prof, f.name), cites.get(f.name)
            if cite is None:
                bad.append(f"{name}.{f.name}: no citation")
            elif cite.refs and cited_value(cite) != pytest.approx(value):
                bad.append(f"{name}.{f.name} = {value}, its source gives {cited_value(cite)}")
            elif not cite.refs and not cite.why.startswith("no "):
                bad.append(f"{name}.{f.name}: neither a source constant nor a reason there is none")
    return bad


def test_every_profile_value_follows_from_the_source_line_it_cites():
    assert mismatches(profiles.PROFILES) == []
    # the source gives QGC's list 5000 ms, MAVSDK's 0.5 s x 4.0; six PlanManager resends (> _maxRetryCount)
    assert cited_value(profiles.CITES["qgc"]["list_timeout"]) == 5.0
    assert cited_value(profiles.CITES["mavsdk"]["list_timeout"]) == 2.0
    assert cited_value(profiles.CITES["qgc"]["mission_retries"]) == 6


def test_a_profile_value_off_its_source_is_caught():
    # what a wrong constant looks like: QGC's 1.5 s mission step typed as 2 s, MAVSDK's 3 command retries as 2
    wrong = {"qgc": dataclasses.replace(QGC, mission_timeout=2.0), "mavsdk": dataclasses.replace(MAVSDK,
                                                                                                  command_retries=2)}
    assert mismatches(wrong) == ["qgc.mission_timeout = 2.0, its source gives 1.5",
                                 "mavsdk.command_retries = 2, its source gives 3.0"]


# ---- the profiles on an injected clock ----------------------------------------------------------------------
def drive(tr, answers, until: float, step: float = 0.01):
    """Run ``tr`` on a clock of ``step`` s; ``answers(sent, now)`` gives the messages the vehicle sends back.
    Returns every message sent, with its time."""
    log, t = [], 0.0
    pending = [(0.0, msg) for msg in tr.start(0.0)]
    while t <= until and not tr.finished:
        for at, msg in pending:
            log.append((at, msg))
        replies = [r for at, msg in pending for r in answers(msg, t)]
        pending = []
        for r in replies:
            pending += [(t, x) for x in tr.handle(r, t)]
        t = round(t + step, 9)
        pending += [(t, x) for x in tr.poll(t)]
    log += pending
    return log


def silent(_msg, _now):
    return []


def times(log) -> list[float]:
    return [round(t, 6) for t, _ in log]


def test_the_parameter_list_is_asked_again_at_each_profiles_timeout_then_given_up():
    tr = transfers.ParamDownload(QGC)
    assert times(drive(tr, silent, 60.0)) == [0.0, 5.0, 10.0, 15.0, 20.0]       # 1 + 4, 5 s apart
    assert tr.failed == "no PARAM_VALUE after 5 PARAM_REQUEST_LIST" and tr.retries == 4
    tr = transfers.ParamDownload(MAVSDK)
    assert times(drive(tr, silent, 60.0)) == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]   # 1 + 5, 0.5 s x 4 apart
    assert tr.failed == "no PARAM_VALUE after 6 PARAM_REQUEST_LIST" and tr.retries == 5


def values_except(missing: set, n: int = 25, answer_reads: bool = False):
    """A vehicle with ``n`` parameters that streams all but ``missing`` and, with ``answer_reads``, answers each
    PARAM_REQUEST_READ."""
    def answers(msg, _now):
        if msg.get_type() == "PARAM_REQUEST_LIST":
            return [m.MAVLink_param_value_message(b"P", float(k), 9, n, k) for k in range(n) if k not in missing]
        if msg.get_type() == "PARAM_REQUEST_READ" and answer_reads:
            return [m.MAVLink_param_value_message(b"P", 0.0, 9, n, msg.param_index)]
        return []
    return answers


def reads(log) -> list[tuple[float, int]]:
    return [(round(t, 6), msg.param_index) for t, msg in log if msg.get_type() == "PARAM_REQUEST_READ"]


def test_qgc_re_requests_missing_indices_ten_at_a_time_and_gives_up_after_five_tries_each():
    missing = set(range(3, 15))                     # 12 missing: a batch of 10, then one of the 2 left, each 5 times
    tr = transfers.ParamDownload(QGC)
    got = reads(drive(tr, values_except(missing), 100.0))
    # every 3 s without a value, the first 10 missing indices again; the 6th round finds index 3 spent
    assert [t for t, _ in got[::10]] == [3.0, 6.0, 9.0, 12.0, 15.0]
    assert {k for _, k in got} == set(range(3, 13))
    assert tr.failed == "index 3 missing after 5 re-requests" and tr.retries == 50


def test_mavsdk_re_requests_a_chunk_of_ten_after_two_silent_seconds_and_never_gives_up_an_index():
    tr = transfers.ParamDownload(MAVSDK)
    got = reads(drive(tr, values_except(set(range(3, 15))), 30.0))
    # the first round 2 s after the burst (the list's timeout), then every 0.5 s, indices 3..12 each time
    assert [t for t, _ in got[::10]][:4] == [2.0, 2.5, 3.0, 3.5] and {k for _, k in got} == set(range(3, 13))
    assert tr.failed is None and not tr.done and len(got) == 10 * (1 + int((30.0 - 2.0) / 0.5))
    tr = transfers.ParamDownload(MAVSDK)
    log = drive(tr, values_except({0, 7, 24}, answer_reads=True), 10.0)
    assert tr.done and sorted(tr.values) == list(range(25)) and reads(log) == [(2.0, 0), (2.0, 7), (2.0, 24)]


def requests(lose: set, ack: bool = True, again_after: float | None = None):
    """A vehicle that requests each item of an upload (ArduPilot: MISSION_REQUEST_INT) but whose requests for the
    items in ``lose`` never arrive (once each), and ACKs after the last; with ``again_after``, it requests the item
    it waits for again that long after (ArduPilot: every 1 s)."""
    state = {"n": None, "lost": set(), "waiting": None}

    def answers(msg, now):
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            state["n"] = msg.count
            seq = 0
        elif kind == "MISSION_ITEM_INT":
            seq = msg.seq + 1
            if seq == state["n"]:
                return [m.MAVLink_mission_ack_message(255, 190, 0, 0)] if ack else []
        else:
            return []
        state["waiting"] = (seq, now)
        if seq in lose and seq not in state["lost"]:
            state["lost"].add(seq)
            return []
        return [m.MAVLink_mission_request_int_message(255, 190, seq, 0)]

    def again(now):
        if again_after is None or state["waiting"] is None or now - state["waiting"][1] < again_after - 1e-9:
            return []
        seq = state["waiting"][0]
        state["waiting"] = (seq, now)
        return [m.MAVLink_mission_request_int_message(255, 190, seq, 0)]
    answers.again = again
    return answers


def drive_upload(tr, vehicle, until: float, step: float = 0.01):
    """:func:`drive` with the vehicle's own re-requests (``vehicle.again``) fed in on the clock."""
    log, t = [(0.0, x) for x in tr.start(0.0)], 0.0
    queue = [r for _, x in log for r in vehicle(x, 0.0)]
    while t <= until and not tr.finished:
        t = round(t + step, 9)
        out = []
        for r in queue + vehicle.again(t):
            out += tr.handle(r, t)
        out += tr.poll(t)
        log += [(t, x) for x in out]
        queue = [r for x in out for r in vehicle(x, t)]
    return log


def test_qgc_upload_resends_only_the_count_and_gives_up_at_the_first_stalled_item():
    items = transfers.mission_items(5)
    tr = transfers.MissionUpload(QGC, items)
    assert times(drive(tr, silent, 60.0)) == [0.0, 1.5, 3.0, 4.5, 6.0, 7.5, 9.0]     # 1 + 6 counts
    assert tr.failed == "MISSION_COUNT: no answer after 6 retries"
    # once items flow, the vehicle drives: 1.5 s without its next request is QGC's "did not request all items"
    tr = transfers.MissionUpload(QGC, items)
    drive_upload(tr, requests(lose={3}), 60.0)
    assert tr.failed == "vehicle did not request all items (stopped after item 2)" and tr.retries == 0
    # the vehicle's re-request (ArduPilot's comes after 1 s) within the 1.5 s is answered and the upload goes on
    for again, done in ((1.4, True), (1.6, False)):
        tr = transfers.MissionUpload(QGC, items)
        log = drive_upload(tr, requests(lose={3}, again_after=again), 60.0)
        assert tr.done is done and [x.seq for _, x in log[1:]] == [0, 1, 2, 3, 4][:5 if done else 3], again
    # nor does QGC send the last item again when its MISSION_ACK is lost
    tr = transfers.MissionUpload(QGC, items)
    log = drive(tr, requests(lose=set(), ack=False), 60.0)
    assert tr.failed == "no MISSION_ACK after the last item" and [msg.seq for _, msg in log[1:]] == [0, 1, 2, 3, 4]


def test_mavsdk_upload_waits_five_timeouts_for_a_request_and_an_invalid_sequence_ack_ends_it():
    items = transfers.mission_items(5)
    tr = transfers.MissionUpload(MAVSDK, items)
    log = drive_upload(tr, requests(lose={3}), 60.0)
    # nothing is sent again after item 2: the vehicle drives, and the fifth 0.5 s timeout ends the upload
    assert [x.seq for _, x in log[1:]] == [0, 1, 2] and tr.retries == 0
    assert tr.failed == "vehicle did not request all items (stopped after item 2)"
    # the vehicle's re-request within those 2.5 s keeps it going, one after them comes too late
    for again, done in ((2.4, True), (2.6, False)):
        tr = transfers.MissionUpload(MAVSDK, items)
        drive_upload(tr, requests(lose={3}, again_after=again), 60.0)
        assert tr.done is done, again
    # the vehicle answers an item it already has with INVALID_SEQUENCE (ArduPilot): MAVSDK ends, QGC reads on
    for prof, ends in ((MAVSDK, True), (QGC, False)):
        tr = transfers.MissionUpload(prof, items)
        tr.start(0.0)
        tr.handle(m.MAVLink_mission_request_int_message(255, 190, 0, 0), 0.1)
        tr.handle(m.MAVLink_mission_ack_message(255, 190, m.MAV_MISSION_INVALID_SEQUENCE, 0), 0.2)
        assert (tr.failed == f"MISSION_ACK {m.MAV_MISSION_INVALID_SEQUENCE} at item 0") is ends, prof.name


def test_download_re_requests_a_lost_item_at_the_profiles_item_timeout_and_checks_what_it_got():
    items = transfers.mission_items(4)

    def vehicle_losing_item_2_once():
        lost = {"done": False}

        def vehicle(msg, _now):
            kind = msg.get_type()
            if kind == "MISSION_REQUEST_LIST":
                return [m.MAVLink_mission_count_message(255, 190, len(items), 0)]
            if kind == "MISSION_REQUEST_INT":
                if msg.seq == 2 and not lost["done"]:
                    lost["done"] = True
                    return []
                return [items[msg.seq]]
            return []
        return vehicle

    for prof, after in ((QGC, 0.25), (MAVSDK, 0.5)):
        tr = transfers.MissionDownload(prof, expect=items)
        log = drive(tr, vehicle_losing_item_2_once(), 30.0)
        asks = [t for t, x in log if x.get_type() == "MISSION_REQUEST_INT" and x.seq == 2]
        assert tr.done and tr.retries == 1 and [i.seq for i in tr.items] == [0, 1, 2, 3], prof.name
        assert len(asks) == 2 and asks[1] - asks[0] == pytest.approx(after, abs=0.011), prof.name
        assert log[-1][1].get_type() == "MISSION_ACK"
    tr = transfers.MissionDownload(MAVSDK, expect=transfers.mission_items(5))
    drive(tr, vehicle_losing_item_2_once(), 30.0)
    assert tr.failed == "downloaded items differ from those uploaded"


def test_commands_are_tried_three_times_by_qgc_and_four_by_mavsdk_with_the_confirmation_counting():
    tr = transfers.CommandRoundTrip(QGC)
    log = drive(tr, silent, 60.0)
    assert [(round(t, 6), msg.confirmation) for t, msg in log] == [(0.0, 0), (3.0, 1), (6.0, 2)]
    assert tr.failed == "no COMMAND_ACK after 3 tries"
    tr = transfers.CommandRoundTrip(MAVSDK)
    assert times(drive(tr, silent, 60.0)) == [0.0, 0.5, 1.0, 1.5]
    assert tr.failed == "no COMMAND_ACK after 4 tries"
    tr = transfers.CommandRoundTrip(MAVSDK)
    tries = {"n": 0}

    def second_try(msg, _now):
        tries["n"] += 1
        return [m.MAVLink_command_ack_message(msg.command, 0)] if tries["n"] == 2 else []

    drive(tr, second_try, 10.0)
    assert tr.done and tr.retries == 1 and tr.rtt == pytest.approx(0.5) and tr.result == 0


def test_the_summary_takes_medians_of_done_trials_and_counts_every_retry():
    rows = [{"op": "params", "outcome": "done", "seconds": 7.0, "retries": 3},
            {"op": "params", "outcome": "gave_up", "seconds": 2.0, "retries": 9},
            {"op": "params", "outcome": "done", "seconds": 9.0, "retries": 0}]
    s = table.summarise(rows)
    assert (s["done"], s["n"], s["gave_up"], s["retries"], s["median_s"]) == (2, 3, 1, 12, 8.0)
    cmd = [{"op": "command", "outcome": "done", "seconds": 1, "retries": 0, "rtt": r} for r in (0.1, 0.3, 0.2)]
    cmd.append({"op": "command", "outcome": "capped", "seconds": 5, "retries": 2})
    s = table.summarise(cmd)
    assert (s["p50_s"], s["p99_s"], s["done"], s["capped"]) == (0.2, 0.3, 3, 1)


def test_the_accounts_check_fails_on_one_frame_unaccounted_or_miscounted():
    side = {"offered": 10, "delivered": 6, "dropped_full": 1, "dropped_out": 0, "lost": {"burst": 2}, "pending": 1,
            "malformed": 0}
    radio = {"gcs": dict(side), "vehicle": dict(side)}
    assert measure.accounts_check(radio, sent=10, received=6) == {"accounts_add_up": True, "gcs_counts_agree": True}
    leaky = {"gcs": dict(side), "vehicle": {**side, "offered": 11}}        # a frame in, not out in any column
    assert measure.accounts_check(leaky, 10, 6)["accounts_add_up"] is False
    assert measure.accounts_check(radio, 9, 6)["gcs_counts_agree"] is False     # one frame more than it sent
    assert measure.accounts_check(radio, 10, 7)["gcs_counts_agree"] is False    # one received it was not sent
    assert measure.accounts_check(radio, 9, 6, other_peer=True)["gcs_counts_agree"] is True   # MAVSDK's too
    assert measure.accounts_check(None, 0, 0) == {"accounts_add_up": None, "gcs_counts_agree": None}


# ---- the socket test: sik-lossy ---------------------------------------------------------------------
# A ground station patient enough that a lossy radio delays it but does not stop it (the profiles of QGC and MAVSDK
# give up where the bench says): re-requests every 1 s, up to 10 per index; missions 3 s a step (the vehicle
# re-requests every 1 s meanwhile), the last item again if its ACK is lost (the stub ACKs it again).
PATIENT = profiles.Profile("patient", list_timeout=5.0, list_retries=4, stall_timeout=1.0, read_timeout=1.0,
                           read_batch=10, read_retries=10, mission_timeout=3.0, item_timeout=3.0, mission_retries=10,
                           upload_waits=10, ignores_invalid_sequence=False, command_timeout=3.0, command_retries=2,
                           upload_resends_item=True)


@pytest.mark.timeout(120)
def test_sik_lossy_full_parameter_download_and_mission_upload_with_the_accounts_adding_up(tmp_path, monkeypatch):
    monkeypatch.setitem(profiles.PROFILES, "patient", PATIENT)
    r = measure.run_link(links.link_spec("sik-lossy"), tmp_path, ops=("params", "mission50"), profiles=("patient",),
                         trials=1, max_op_s=50.0, param_rate=100.0)
    params, up, down = r["ops"]["params"]["patient"][0], *r["ops"]["mission50"]["patient"]
    assert params["outcome"] == "done", params
    assert up["op"] == "mission50 up" and up["outcome"] == "done", up
    assert down["op"] == "mission50 down" and down["outcome"] == "done", down
    vehicle = json.loads((tmp_path / "vehicle" / "vehicle.json").read_text())
    assert vehicle["mission_uploads"] == 1 and vehicle["mission_uploads_cancelled"] == 0
    # the stream at 100/s (3.7 kB/s, below SiK's 5.76 kB/s with the telemetry) and the answers to re-requests
    assert vehicle["params_sent"] >= 1059
    radio = r["radio"]
    for side in ("gcs", "vehicle"):
        a = radio[side]
        assert a["offered"] == a["delivered"] + a["dropped_full"] + a["dropped_out"] + sum(a["lost"].values()) \
            + a["pending"], (side, a)
        assert a["malformed"] == 0
    # what this GCS sent is what its radio was offered; what it received from the vehicle, what the air delivered
    # (the verdicts the bench prints from these, accounts_check's, are tested on their own above)
    assert radio["gcs"]["offered"] == r["gcs_sent"]
    assert radio["vehicle"]["delivered"] == r["gcs_received"]
    assert radio["vehicle"]["lost"]["burst"] > 0                 # the lossy air took some of the vehicle's packets
    # and what the vehicle's radio was offered, the vehicle itself sent (it counts its own; it sent on a little
    # after the proxy stopped)
    assert 0 < radio["vehicle"]["offered"] <= vehicle["frames_out"]
    assert not math.isnan(r["bounds_s"]["params"]) and r["bounds_s"]["params"] == pytest.approx(39197 / 5760.0)


@pytest.mark.timeout(90)
def test_mavsdk_itself_uploads_and_downloads_the_bench_mission_beside_the_pymavlink_station(tmp_path):
    # MAVSDK's MissionRaw (its own timeouts and retries) on the proxy's GCS port while the bench's station reads on:
    # the items come back as sent, and the vehicle-side frames this station counted are still all it was sent.
    pytest.importorskip("mavsdk", reason="mavsdk (pip install mavsdk) is not installed")
    r = measure.run_link(links.link_spec("sik"), tmp_path, ops=("mission50",), profiles=(profiles.MAVSDK_LIB,),
                          trials=1)
    rows = r["ops"]["mission50"][profiles.MAVSDK_LIB]
    assert [(x["op"], x["outcome"]) for x in rows] == [("mission50 up", "done"), ("mission50 down", "done")], rows
    vehicle = json.loads((tmp_path / "vehicle" / "vehicle.json").read_text())
    assert vehicle["mission_uploads"] == 1 and vehicle["mission_items_received"] >= 50
    assert r["accounts_add_up"] is True and r["gcs_counts_agree"] is True
    assert r["radio"]["gcs"]["offered"] > r["gcs_sent"]            # MAVSDK's frames crossed the same radio
