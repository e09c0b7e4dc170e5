"""``gsrc-mav bench gcs`` (gsrc_mav/benchmarks/gcs/): the lower bound against a hand computation, the ground
station profiles' give-up logic on an injected clock, and, over loopback sockets, a full parameter download and a
50-item mission upload through ``sik-lossy`` with the proxy's radio accounts adding up exactly per direction.
Count-based: no wall-clock duration is asserted."""

from __future__ import annotations

import json
import math

import pytest

from gsrc_mav.benchmarks.gcs import bound, links, measure, profiles, table, transfers
from gsrc_mav.mavlink.frames import mavlink2 as m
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


def test_qgc_parameter_list_is_asked_five_times_five_seconds_apart_then_given_up():
    tr = transfers.ParamDownload(QGC)
    log = drive(tr, silent, 60.0)
    assert [round(t, 6) for t, msg in log] == [0.0, 5.0, 10.0, 15.0, 20.0]
    assert tr.failed == "no PARAM_VALUE after 5 PARAM_REQUEST_LIST" and tr.retries == 4
    tr = transfers.ParamDownload(MAVSDK)
    assert [round(t, 6) for t, _ in drive(tr, silent, 60.0)] == [0.0, 0.5, 1.0, 1.5]
    assert tr.failed is not None and tr.retries == 3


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


def test_qgc_re_requests_missing_indices_ten_at_a_time_and_gives_up_after_five_tries_each():
    missing = set(range(3, 15))                     # 12 missing: a batch of 10, then one of the 2 left, each 5 times
    tr = transfers.ParamDownload(QGC)
    log = drive(tr, values_except(missing), 100.0)
    reads = [(round(t, 6), msg.param_index) for t, msg in log if msg.get_type() == "PARAM_REQUEST_READ"]
    # every 3 s without a value, the first 10 missing indices again; the 6th round finds index 3 spent
    assert [t for t, _ in reads[::10]] == [3.0, 6.0, 9.0, 12.0, 15.0]
    assert {k for _, k in reads} == set(range(3, 13))
    assert tr.failed == "index 3 missing after 5 re-requests" and tr.retries == 50


def test_missing_indices_answered_complete_the_download():
    tr = transfers.ParamDownload(MAVSDK)
    log = drive(tr, values_except({0, 7, 24}, answer_reads=True), 10.0)
    assert tr.done and tr.failed is None and sorted(tr.values) == list(range(25))
    reads = [round(t, 6) for t, msg in log if msg.get_type() == "PARAM_REQUEST_READ"]
    # one at a time: the first after 0.5 s without a value, each next one as soon as the one before is answered
    assert len(reads) == 3 and reads[0] == 0.5 and reads[-1] < 0.6 and tr.retries == 3


def requests(lose: set, ack: bool = True):
    """A vehicle that requests each item of an upload (ArduPilot: MISSION_REQUEST_INT) but whose requests for the
    items in ``lose`` never arrive (once each), and ACKs after the last."""
    state = {"n": None, "lost": set()}

    def answers(msg, _now):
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
        if seq in lose and seq not in state["lost"]:
            state["lost"].add(seq)
            return []
        return [m.MAVLink_mission_request_int_message(255, 190, seq, 0)]
    return answers


def test_qgc_upload_resends_only_the_count_and_gives_up_at_the_first_stalled_item():
    items = transfers.mission_items(5)
    tr = transfers.MissionUpload(QGC, items)
    log = drive(tr, silent, 60.0)
    assert [round(t, 6) for t, _ in log] == [0.0, 1.5, 3.0, 4.5, 6.0, 7.5]     # 1 + 5 counts
    assert tr.failed == "MISSION_COUNT: no answer after 5 retries"
    # once items flow, the vehicle drives: a request that never comes is QGC's "did not request all items"
    tr = transfers.MissionUpload(QGC, items)
    drive(tr, requests(lose={3}), 60.0)
    assert tr.failed == "vehicle did not request all items (stopped after item 2)" and tr.retries == 0
    # nor does QGC send the last item again when its MISSION_ACK is lost
    tr = transfers.MissionUpload(QGC, items)
    log = drive(tr, requests(lose=set(), ack=False), 60.0)
    assert tr.failed == "no MISSION_ACK after the last item" and [msg.seq for _, msg in log[1:]] == [0, 1, 2, 3, 4]


def test_mavsdk_upload_resends_the_last_item_and_an_invalid_sequence_ack_ends_it():
    items = transfers.mission_items(5)
    tr = transfers.MissionUpload(MAVSDK, items)
    log = drive(tr, requests(lose={3}), 60.0)
    sent = [(round(t, 6), msg.get_type(), getattr(msg, "seq", None)) for t, msg in log]
    assert ("MISSION_ITEM_INT" in {k for _, k, _ in sent}) and tr.done and tr.retries == 1
    resent = [x for x in sent if x[2] == 2]
    assert len(resent) == 2 and resent[1][0] == pytest.approx(resent[0][0] + 0.5, abs=0.011)
    # the vehicle answers an item it already has with INVALID_SEQUENCE (ArduPilot): the transfer ends, failed
    tr = transfers.MissionUpload(MAVSDK, items)
    tr.start(0.0)
    tr.handle(m.MAVLink_mission_request_int_message(255, 190, 0, 0), 0.1)
    tr.handle(m.MAVLink_mission_ack_message(255, 190, m.MAV_MISSION_INVALID_SEQUENCE, 0), 0.7)
    assert tr.failed == f"MISSION_ACK {m.MAV_MISSION_INVALID_SEQUENCE} at item 0"


def test_download_re_requests_a_lost_item_and_checks_what_it_got():
    items = transfers.mission_items(4)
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

    tr = transfers.MissionDownload(QGC, expect=items)
    log = drive(tr, vehicle, 30.0)
    assert tr.done and tr.retries == 1 and [i.seq for i in tr.items] == [0, 1, 2, 3]
    assert log[-1][1].get_type() == "MISSION_ACK"
    tr = transfers.MissionDownload(MAVSDK, expect=transfers.mission_items(5))
    drive(tr, vehicle, 30.0)
    assert tr.failed == "downloaded items differ from those uploaded"


def test_commands_are_tried_three_times_by_qgc_and_four_by_mavsdk_with_the_confirmation_counting():
    tr = transfers.CommandRoundTrip(QGC)
    log = drive(tr, silent, 60.0)
    assert [(round(t, 6), msg.confirmation) for t, msg in log] == [(0.0, 0), (3.0, 1), (6.0, 2)]
    assert tr.failed == "no COMMAND_ACK after 3 tries"
    tr = transfers.CommandRoundTrip(MAVSDK)
    assert [round(t, 6) for t, _ in drive(tr, silent, 60.0)] == [0.0, 0.5, 1.0, 1.5]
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


# ---- the socket test: sik-lossy ---------------------------------------------------------------------
# A ground station patient enough that a lossy radio delays it but does not stop it (the profiles of QGC and MAVSDK
# give up where the bench says): re-requests every 1 s, up to 10 per index; missions 3 s a step (the vehicle
# re-requests every 1 s meanwhile), the last item again if its ACK is lost (the stub ACKs it again).
PATIENT = profiles.Profile("patient", 5.0, 4, 1.0, 10, 10, 3.0, 10, True, 3.0, 2)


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
    assert r["accounts_add_up"] is True and r["gcs_counts_agree"] is True
    # what this GCS sent is what its radio was offered; what it received from the vehicle, what the air delivered
    assert radio["gcs"]["offered"] == r["gcs_sent"]
    assert radio["vehicle"]["delivered"] == r["gcs_received"]
    assert radio["vehicle"]["lost"]["burst"] > 0                 # the lossy air took some of the vehicle's packets
    assert radio["vehicle"]["offered"] > radio["vehicle"]["delivered"]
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
