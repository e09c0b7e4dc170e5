"""The vehicle's parameters as a GCS meets them: a list of an autopilot's size, streamed a few at a tick, complete
by count and index; a missing index re-requested while the list streams; PARAM_SET echoed and in effect; a
parameter file served instead, and a bad one refused with its line number. Loopback, free ports, counts only."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from gsrc_mav.benchmarks.harness import free_port  # noqa: E402
from gsrc_mav.mavlink.frames import mavlink2 as m  # noqa: E402
from gsrc_mav.model import limits  # noqa: E402
from gsrc_mav.model.scenario import load_scenario  # noqa: E402
from tests.vehicle_thread import running  # noqa: E402
from vehicle_sim.params import (  # noqa: E402
    FAMILIES,
    ParamFileError,
    Params,
    ParamStream,
    default_params,
    own_params,
    read_param_file,
)
from vehicle_sim.runtime import Vehicle, VehicleConfig  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
WAIT = 60.0          # wall seconds before a test gives up on what must come (a hang, not a slow machine)




def values(master, until) -> list:
    """PARAM_VALUEs received until ``until(received)`` holds (or WAIT runs out)."""
    got: list = []
    end = time.time() + WAIT
    while time.time() < end and not until(got):
        msg = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if msg is not None:
            got.append(msg)
    return got


def test_the_default_set_is_an_autopilots_size_and_holds_the_stubs_own_settings():
    for flavour in ("ardupilot", "px4"):
        own = own_params(flavour, 1, 3.0, 14.0)
        full = default_params(flavour, 1, 3.0, 14.0)
        # The placeholders never shadow one of the stub's settings: the sizes add up.
        assert len(full) == sum(n for _, n in FAMILIES[flavour]) + len(own)
        assert 900 <= len(full) <= 1200
        assert {k: full[k] for k in own} == own
        assert list(full) == sorted(full)                    # the index order
        # The limits flown are read from the full set as from the stub's own.
        assert limits.from_params(flavour, full) == limits.from_params(flavour, own)
    assert len(default_params("ardupilot", 1, 3.0, 14.0)) == 1059
    assert len(default_params("px4", 1, 3.0, 14.0)) == 974     # the sizes docs/autopilots.md gives


def test_the_stream_sends_a_burst_a_tick_and_never_catches_up():
    p = Params(default_params("ardupilot", 1, None, 14.0))
    s = ParamStream(p, burst=5, period=0.025)
    assert s.next_wall() is None and s.fire(100.0) == []
    assert s.start(100.0) and s.next_wall() == 100.0
    assert [v.param_index for v in s.fire(100.0)] == [0, 1, 2, 3, 4]
    assert s.next_wall() == pytest.approx(100.025)
    assert not s.start(100.1)                                # within PARAM_LIST_GAP of the start: coalesced
    # A tick 1 s late sends 5, not 40: the rate is bounded however late the runtime wakes.
    assert [v.param_index for v in s.fire(101.0)] == [5, 6, 7, 8, 9] and s.next_wall() == 101.0
    assert s.start(101.3) and s.fire(101.3)[0].param_index == 0   # later: restarts from 0
    n, k, sent = len(p.names), 1, 5
    while s.next_wall() is not None:
        sent += len(s.fire(101.3 + k * 0.025))
        k += 1
    assert sent == n and k == math.ceil(n / 5)               # 1059 in 212 ticks, 5.3 s at 200 per second


@pytest.mark.timeout(120)
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_pymavlink_downloads_every_parameter_by_count_and_index(autopilot):
    with running(autopilot) as (v, master):
        n = len(v.params.names)
        master.param_fetch_all()
        got = values(master, lambda got: len({g.param_index for g in got}) >= n)
    assert {g.param_count for g in got} == {n}
    assert sorted({g.param_index for g in got}) == list(range(n))
    assert len(got) == n                                     # each once: one request, one stream
    for g in got:
        name = v.params.names[g.param_index]
        assert g.param_id == name
        assert g.param_value == pytest.approx(v.params.values[name], rel=1e-7)   # REAL32
        assert g.param_type == m.MAV_PARAM_TYPE_REAL32
    assert v.counts["params_sent"] == n


@pytest.mark.timeout(120)
def test_a_missing_index_is_re_requested_and_answered_while_the_list_streams():
    with running() as (v, master):
        n = len(v.params.names)
        # A GCS that missed index n - 1 of an earlier list asks for it again, just as a new list starts: it is
        # answered at once, ahead of the stream's own copy (sent last, 5 s later at 200 per second).
        master.param_fetch_all()
        master.mav.param_request_read_send(1, 1, b"", n - 1)
        got = values(master, lambda got: len(got) >= n + 1)
        # ... and by name, for one the stream has not sent yet either.
        master.mav.param_request_read_send(1, 1, v.params.names[n - 2].encode(), -1)
        extra = values(master, lambda got: len(got) >= 1)
    indices = [g.param_index for g in got]
    assert sorted(set(indices)) == list(range(n)) and indices.count(n - 1) == 2
    assert indices.index(n - 1) < indices.index(n - 2)       # the re-request did not wait for the stream
    assert [(e.param_id, e.param_index) for e in extra] == [(v.params.names[n - 2], n - 2)]


@pytest.mark.timeout(60)
def test_param_set_is_echoed_with_its_index_read_back_and_flown():
    with running() as (v, master):
        n = len(v.params.names)
        k = v.params.index["WPNAV_SPEED"]
        master.mav.param_set_send(1, 1, b"WPNAV_SPEED", 500.0, m.MAV_PARAM_TYPE_REAL32)
        (echo,) = values(master, lambda got: len(got) >= 1)
        master.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
        (read,) = values(master, lambda got: len(got) >= 1)
        limit = v.offboard.limits.speed_xy
    assert (echo.param_id, echo.param_value, echo.param_index, echo.param_count) == ("WPNAV_SPEED", 500.0, k, n)
    assert (read.param_value, read.param_index) == (500.0, k)
    assert limit == 5.0                                      # 500 cm/s


def test_a_parameter_file_is_served_in_its_order_with_the_stubs_own_settings_added(tmp_path):
    f = tmp_path / "copter.parm"
    f.write_text("# saved by MAVProxy\n"
                 "\n"
                 "ATC_RAT_RLL_P    0.135\n"
                 "WPNAV_SPEED 500   # cm/s\n"
                 "SYSID_THISMAV 7\n"
                 "BATT_CAPACITY,5200\n"                        # Mission Planner's comma
                 "1\t1\tINS_GYRO_FILTER\t20\t9\n"               # QGC .params: sysid compid name value type
                 "ATC_RAT_RLL_P 0.15\n")                        # again: the later value wins
    assert read_param_file(f) == {"ATC_RAT_RLL_P": 0.15, "WPNAV_SPEED": 500.0, "SYSID_THISMAV": 7.0,
                                  "BATT_CAPACITY": 5200.0, "INS_GYRO_FILTER": 20.0}
    sc = load_scenario("realistic")
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{free_port()}", params_file=str(f)))
    try:
        own = own_params("ardupilot", 1, 3.0, *limits.default_speeds("ardupilot", sc.actions.vx, sc.actions.vy,
                                                                     sc.actions.vz))
        names = v.params.names
        assert names[:5] == ["ATC_RAT_RLL_P", "WPNAV_SPEED", "SYSID_THISMAV", "BATT_CAPACITY", "INS_GYRO_FILTER"]
        assert len(names) == 5 + len(own) - 2                 # WPNAV_SPEED and SYSID_THISMAV were in the file
        assert v.params.values["WPNAV_SPEED"] == 500.0 and v.offboard.limits.speed_xy == 5.0   # the file's, flown
        assert v.params.values["SYSID_THISMAV"] == 1          # the stub's system id, whatever the file says
        assert v.params.values["FENCE_RADIUS"] == own["FENCE_RADIUS"]
    finally:
        v.endpoint.close()


@pytest.mark.parametrize("text, line, what", [
    ("WPNAV_SPEED 500\nRTL_ALT\n", 2, "expected NAME VALUE"),
    ("# x\nRTL_ALT 1500 extra\n", 2, "expected NAME VALUE"),
    ("RTL_ALT nan\n", 1, "no finite value"),
    ("RTL_ALT 1500\n\nRTL_ALT 1e999\n", 3, "no finite value"),
    ("THIS_NAME_IS_TOO_LONG 1\n", 1, "no parameter name"),
    ("RTL-ALT 1\n", 1, "no parameter name"),
])
def test_a_bad_parameter_file_is_refused_with_its_line_number(tmp_path, text, line, what):
    f = tmp_path / "bad.parm"
    f.write_text(text)
    with pytest.raises(ParamFileError, match=f"line {line}: .*{what}"):
        read_param_file(f)


def test_an_empty_or_unreadable_parameter_file_is_refused(tmp_path):
    (tmp_path / "empty.parm").write_text("# nothing\n\n")
    with pytest.raises(ParamFileError, match="holds no parameters"):
        read_param_file(tmp_path / "empty.parm")
    with pytest.raises(ParamFileError, match="cannot read"):
        read_param_file(tmp_path / "missing.parm")
    (tmp_path / "binary.parm").write_bytes(b"\xff\xfe\x00RTL")
    with pytest.raises(ParamFileError, match="not a text file"):
        read_param_file(tmp_path / "binary.parm")


def test_the_cli_refuses_a_bad_parameter_file_on_one_line(tmp_path):
    f = tmp_path / "bad.parm"
    f.write_text("WPNAV_SPEED 500\nRTL_ALT fast\n")
    res = subprocess.run([sys.executable, "-m", "gsrc_mav", "vehicle", "--params", str(f),
                          "--listen", f"udpin:127.0.0.1:{free_port()}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--params" in lines[0] and "line 2" in lines[0] and "RTL_ALT" in lines[0]
