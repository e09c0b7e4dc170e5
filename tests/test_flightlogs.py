"""Trajectory kinds tlog and ulog: a logged flight's track, resampled to the TTIs (docs/scenarios.md, "Logged
tracks"). The logs are written here with examples/flight_logs.py's writers: pymavlink's frames for a tlog, a small
ULog writer read back through pyulog."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.model.trajectories import EARTH_RADIUS, build_trajectory, tangent_plane

from .conftest import load_example

pytest.importorskip("pyulog")
fl = load_example("flight_logs")
EXAMPLES = Path(__file__).parents[1] / "examples"
BOOT = 5.0     # the autopilot's clock at the first sample, seconds

# Three samples by hand: NED (10, 20, -5) then (13, 14, -6.5) then (18, 24, -9), at 0, 0.15 and 0.4 s. In the paper
# frame about the first: (0, 0, 0), (3, -6, 1.5), (8, 4, 4).
TIMES = [0.0, 0.15, 0.4]
NED = [(10.0, 20.0, -5.0), (13.0, 14.0, -6.5), (18.0, 24.0, -9.0)]
# T = 0.1 s, N_TTI = 4: g at 0, 0.1, 0.2, 0.3, 0.4 s. g(0.1) = 2/3 of the way to the second sample; g(0.2), g(0.3)
# = 0.2 and 0.6 of the way from the second to the third.
BY_HAND = [[0, 0, 0], [2, -4, 1], [4, -4, 2], [6, 0, 3], [8, 4, 4]]
TIMING = ["timing.tti=0.1", "timing.n_tti=4"]


def local_msg(t: float, ned) -> object:
    return fl.mavlink2.MAVLink_local_position_ned_message(round((BOOT + t) * 1e3), *ned, 0.0, 0.0, 0.0)


def global_msg(t: float, lat_e7: int, lon_e7: int, alt_mm: int) -> object:
    return fl.mavlink2.MAVLink_global_position_int_message(round((BOOT + t) * 1e3), lat_e7, lon_e7, alt_mm, 0,
                                                           0, 0, 0, 0)


def tlog(tmp_path: Path, records, name: str = "t.tlog") -> Path:
    """records: (t, system, component, message); each stamped at its own time plus a 20 ms link delay."""
    path = tmp_path / name
    fl.write_tlog(path, [(1e9 + t + 0.02, s, c, m) for t, s, c, m in records])
    return path


def local_tlog(tmp_path: Path, times=TIMES, ned=NED, system: int = 1, name: str = "t.tlog") -> Path:
    return tlog(tmp_path, [(t, system, 1, local_msg(t, p)) for t, p in zip(times, ned)], name)


def local_ulog(tmp_path: Path, instances: dict[int, list], name: str = "t.ulg", dropouts=()) -> Path:
    """instances: multi_id -> rows (t, n, e, d, valid)."""
    topics = [("vehicle_local_position", i, fl.LOCAL_FIELDS,
               [(round((BOOT + t) * 1e6), n, e, d, v, v) for t, n, e, d, v in rows]) for i, rows in instances.items()]
    path = tmp_path / name
    fl.write_ulog(path, topics, dropouts)
    return path


def scenario(kind: str, path: Path, *overrides: str):
    return load_scenario("paper", [f"trajectory.kind={kind}", f"trajectory.file={path}", *overrides])


def waypoints(kind: str, path: Path, *overrides: str) -> np.ndarray:
    return build_trajectory(scenario(kind, path, *overrides)).waypoints


def refusal(kind: str, path: Path, *overrides: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as e:
        build_trajectory(scenario(kind, path, *overrides))
    assert "\n" not in str(e.value)
    return e.value


# ---- the resampling, by hand ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["tlog", "ulog"])
def test_resampling_at_the_tti_matches_the_hand_computed_points(tmp_path, kind):
    path = local_tlog(tmp_path) if kind == "tlog" else \
        local_ulog(tmp_path, {0: [(t, *p, True) for t, p in zip(TIMES, NED)]})
    np.testing.assert_allclose(waypoints(kind, path, *TIMING), BY_HAND, atol=1e-12)


def test_a_window_is_spread_over_the_episode(tmp_path):
    # start 0.1, end 0.3 over N_TTI = 4: g at 0.1, 0.15, 0.2, 0.25, 0.3 s of the log.
    wp = waypoints("tlog", local_tlog(tmp_path), *TIMING, "trajectory.start=0.1", "trajectory.end=0.3")
    np.testing.assert_allclose(wp, [[2, -4, 1], [3, -6, 1.5], [4, -4, 2], [5, -2, 2.5], [6, 0, 3]], atol=1e-12)
    # start alone: the window is N_TTI T long, log time as emulated time.
    wp = waypoints("tlog", local_tlog(tmp_path), "timing.tti=0.05", "timing.n_tti=2", "trajectory.start=0.1")
    np.testing.assert_allclose(wp, [[2, -4, 1], [3, -6, 1.5], [4, -4, 2]], atol=1e-12)


def test_global_positions_through_the_tangent_plane_by_hand(tmp_path):
    lat0, lon0 = 470_000_000, 85_000_000                     # 47 deg N, 8.5 deg E in degE7
    recs = [(0.0, 1, 1, global_msg(0.0, lat0, lon0, 500_000)),
            (0.1, 1, 1, global_msg(0.1, lat0 + 1000, lon0 + 2000, 503_500))]
    wp = waypoints("tlog", tlog(tmp_path, recs), "timing.tti=0.05", "timing.n_tti=2")
    # 1e-4 deg of latitude is R pi / 180 1e-4 = 11.1195 m north; 2e-4 deg of longitude is cos(47 deg) times twice
    # that east (15.1669 m); the altitude rises 3.5 m.
    north = 6_371_000.0 * math.pi / 180 * 1e-4
    east = 2 * north * math.cos(math.radians(47.0))
    np.testing.assert_allclose(wp[2], [north, east, 3.5], rtol=1e-9)
    assert north == pytest.approx(11.1195, abs=1e-4) and east == pytest.approx(15.1669, abs=1e-4)
    np.testing.assert_allclose(wp[1], [north / 2, east / 2, 1.75], rtol=1e-9)


def test_tangent_plane_distances_agree_with_the_great_circle_within_a_centimetre_at_500_m():
    lat0, lon0 = 47.397742, 8.545594
    for bearing in range(0, 360, 30):
        b = math.radians(bearing)
        # The point 500 m away along the great circle of this bearing (the sphere's direct problem).
        d = 500.0 / EARTH_RADIUS
        p0 = math.radians(lat0)
        lat = math.asin(math.sin(p0) * math.cos(d) + math.cos(p0) * math.sin(d) * math.cos(b))
        lon = math.radians(lon0) + math.atan2(math.sin(b) * math.sin(d) * math.cos(p0),
                                              math.cos(d) - math.sin(p0) * math.sin(lat))
        north, east = tangent_plane(math.degrees(lat), math.degrees(lon), lat0, lon0)
        assert math.hypot(north, east) == pytest.approx(500.0, abs=0.01)


# ---- quirks of real logs -------------------------------------------------------------------------------------

def test_several_systems_in_one_tlog_need_a_choice(tmp_path):
    recs = [(t, 1, 1, local_msg(t, p)) for t, p in zip(TIMES, NED)]
    recs += [(t, 2, 1, local_msg(t, (p[0] + 100, p[1], p[2] * 2))) for t, p in zip(TIMES, NED)]
    recs += [(0.0, 255, 190, fl.heartbeat(gcs=True))]       # the GCS sends no position: not a candidate
    path = tlog(tmp_path, sorted(recs, key=lambda r: r[0]))
    e = refusal("tlog", path, *TIMING)
    assert e.field_path == "trajectory.system" and "systems 1, 2: pick one" in str(e)
    np.testing.assert_allclose(waypoints("tlog", path, *TIMING, "trajectory.system=1"), BY_HAND, atol=1e-12)
    wp2 = waypoints("tlog", path, *TIMING, "trajectory.system=2")
    np.testing.assert_allclose(wp2, np.array(BY_HAND) * [1, 1, 2], atol=1e-12)
    assert "no positions of system 3 (it holds systems 1, 2)" in str(refusal("tlog", path, "trajectory.system=3"))


def test_a_system_relaying_through_two_components_is_read_from_the_lowest(tmp_path):
    # A companion computer (component 191) relaying positions on its own clock, 3 s ahead: never interleaved.
    recs = [(t, 1, 191, fl.mavlink2.MAVLink_local_position_ned_message(round((BOOT + 3 + t) * 1e3), 0, 0, 0,
                                                                       0, 0, 0)) for t in TIMES]
    recs += [(t, 1, 1, local_msg(t, p)) for t, p in zip(TIMES, NED)]
    np.testing.assert_allclose(waypoints("tlog", tlog(tmp_path, recs), *TIMING), BY_HAND, atol=1e-12)


def test_several_instances_of_a_ulog_topic_need_a_choice(tmp_path):
    rows0 = [(t, *p, True) for t, p in zip(TIMES, NED)]
    rows1 = [(t, -n, e, d, True) for t, (n, e, d) in zip(TIMES, NED)]
    path = local_ulog(tmp_path, {0: rows0, 1: rows1})
    e = refusal("ulog", path, *TIMING)
    assert e.field_path == "trajectory.instance" and "instances 0, 1: pick one" in str(e)
    np.testing.assert_allclose(waypoints("ulog", path, *TIMING, "trajectory.instance=0"), BY_HAND, atol=1e-12)
    np.testing.assert_allclose(waypoints("ulog", path, *TIMING, "trajectory.instance=1"),
                               np.array(BY_HAND) * [-1, 1, 1], atol=1e-12)
    assert "no vehicle_local_position instance 2" in str(refusal("ulog", path, "trajectory.instance=2"))


def test_dropped_samples_are_interpolated_over_up_to_the_gap_limit(tmp_path):
    # A straight line at (1, 2, -0.5) m/s NED, logged at 10 Hz with 0.2..0.5 s missing (a dropout).
    times = [0.0, 0.1, 0.2, 0.6, 0.7, 0.8]
    ned = [(t, 2 * t, -0.5 * t) for t in times]
    path = local_ulog(tmp_path, {0: [(t, *p, True) for t, p in zip(times, ned)]},
                      dropouts=[(round((BOOT + 0.25) * 1e6), 300)])
    wp = waypoints("ulog", path, "timing.tti=0.1", "timing.n_tti=8")
    np.testing.assert_allclose(wp, [[t, 2 * t, 0.5 * t] for t in np.arange(9) / 10], atol=1e-6)
    e = refusal("ulog", path, "timing.tti=0.1", "timing.n_tti=8", "trajectory.max_gap=0.3")
    assert e.field_path == "trajectory.max_gap"
    assert str(e).endswith("has no position for 0.4 s after 0.2 s, more than 0.3 s")
    # A gap outside the window is no matter.
    assert len(waypoints("ulog", path, "timing.tti=0.1", "timing.n_tti=2", "trajectory.start=0.6",
                         "trajectory.max_gap=0.3")) == 3


def test_the_default_gap_limit_is_one_second(tmp_path):
    path = local_tlog(tmp_path, [0.0, 0.5, 1.6, 2.0], [(0, 0, 0)] * 4)
    e = refusal("tlog", path, "timing.tti=0.5", "timing.n_tti=4")
    assert e.field_path == "trajectory.max_gap" and "1.1 s after 0.5 s, more than 1 s" in str(e)
    assert len(waypoints("tlog", path, "timing.tti=0.5", "timing.n_tti=4", "trajectory.max_gap=1.2")) == 5


@pytest.mark.parametrize("kind", ["tlog", "ulog"])
def test_timestamps_that_go_back_are_dropped_and_counted(tmp_path, capsys, kind):
    # The second sample logged twice (a duplicate frame), then one from 0.05 s before it (reordered): both dropped.
    times = [0.0, 0.15, 0.15, 0.1, 0.4]
    ned = [NED[0], NED[1], NED[1], (99.0, 99.0, 99.0), NED[2]]
    path = local_tlog(tmp_path, times, ned) if kind == "tlog" else \
        local_ulog(tmp_path, {0: [(t, *p, True) for t, p in zip(times, ned)]})
    np.testing.assert_allclose(waypoints(kind, path, *TIMING), BY_HAND, atol=1e-12)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "dropped 2 time not increasing" in err


def test_invalid_ulog_estimates_are_dropped_and_counted(tmp_path, capsys):
    rows = [(0.0, *NED[0], True), (0.1, 50.0, 50.0, 50.0, False), (0.15, *NED[1], True),
            (0.3, math.nan, 0.0, 0.0, True), (0.4, *NED[2], True)]
    np.testing.assert_allclose(waypoints("ulog", local_ulog(tmp_path, {0: rows}), *TIMING), BY_HAND, atol=1e-6)
    assert "dropped 2 invalid" in capsys.readouterr().err
    # vehicle_global_position's flags (PX4 1.14 on): the sample at 0.1 s, 1 km off, is marked invalid.
    fields = (*fl.GLOBAL_FIELDS, ("bool", "lat_lon_valid"), ("bool", "alt_valid"))
    rows = [(round((BOOT + t) * 1e6), 47.0 + dlat, 8.5, 500.0, ok, True)
            for t, dlat, ok in ((0.0, 0.0, True), (0.1, 0.01, False), (0.2, 1e-4, True))]
    path = tmp_path / "g.ulg"
    fl.write_ulog(path, [("vehicle_global_position", 0, fields, rows)])
    wp = waypoints("ulog", path, "timing.tti=0.1", "timing.n_tti=2")
    north = EARTH_RADIUS * math.radians(1e-4)                                     # 11.1195 m
    np.testing.assert_allclose(wp[:, 0], [0.0, north / 2, north], rtol=1e-7)
    assert "dropped 1 invalid" in capsys.readouterr().err


# ---- refusals ------------------------------------------------------------------------------------------------

def test_a_log_without_positions_is_refused(tmp_path):
    path = tlog(tmp_path, [(0.0, 1, 1, fl.heartbeat()), (1.0, 1, 1, fl.heartbeat())])
    assert str(refusal("tlog", path)).endswith("holds no LOCAL_POSITION_NED or GLOBAL_POSITION_INT")
    garbage = tmp_path / "noise.tlog"
    garbage.write_bytes(np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    assert refusal("tlog", garbage).field_path == "trajectory.file"
    ulog = tmp_path / "no.ulg"
    fl.write_ulog(ulog, [("vehicle_status", 0, (("uint64_t", "timestamp"), ("uint8_t", "arming_state")),
                          [(1000, 2)])])
    assert str(refusal("ulog", ulog)).endswith("holds no vehicle_local_position or vehicle_global_position")
    assert "cannot be read as a ULog" in str(refusal("ulog", garbage))
    assert "cannot read" in str(refusal("ulog", tmp_path / "missing.ulg"))


@pytest.mark.parametrize("kind,name", [("tlog", "flight.tlog"), ("ulog", "flight.ulg")])
def test_damaged_logs_give_a_track_or_a_one_line_refusal(tmp_path, kind, name):
    data = (EXAMPLES / name).read_bytes()
    rng = np.random.default_rng(11)
    for n in range(20):
        b = bytearray(data[: int(rng.integers(0, len(data)))] if n % 2 else data)   # cut short, or
        for k in rng.integers(0, len(b), 40) if len(b) else ():                     # bytes overwritten
            b[k] = int(rng.integers(0, 256))
        path = tmp_path / f"{n}-{name}"
        path.write_bytes(bytes(b))
        try:
            wp = waypoints(kind, path, "trajectory.start=10", "trajectory.end=20")
        except ScenarioError as e:
            assert "\n" not in str(e)
        else:
            assert wp.shape == (100, 3) and np.all(np.isfinite(wp))


def test_the_other_position_kind_is_refused_when_absent(tmp_path):
    e = refusal("tlog", local_tlog(tmp_path), "trajectory.position=global")
    assert e.field_path == "trajectory.position" and "holds no GLOBAL_POSITION_INT of system 1" in str(e)


def test_too_few_points_are_refused(tmp_path, capsys):
    e = refusal("tlog", local_tlog(tmp_path, [0.0], [NED[0]]))
    assert "holds 1 usable position sample (1 logged); a track needs at least 2" in str(e)
    # Two logged, one of them going back in time.
    e = refusal("tlog", local_tlog(tmp_path, [0.2, 0.1], NED[:2], name="b.tlog"))
    assert "holds 1 usable position sample (2 logged)" in str(e)


def test_a_window_past_the_log_is_refused(tmp_path):
    path = local_tlog(tmp_path)
    e = refusal("tlog", path, "timing.tti=0.1", "timing.n_tti=5")
    assert e.field_path == "trajectory.end" and "the window 0..0.5 s ends after" in str(e) and "(0.4 s after" in str(e)
    assert refusal("tlog", path, *TIMING, "trajectory.start=0.5").field_path == "trajectory.start"
    with pytest.raises(ScenarioError) as e:
        scenario("tlog", path, "trajectory.start=0.3", "trajectory.end=0.2")
    assert e.value.field_path == "trajectory.end"
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", ["trajectory.kind=ulog"])
    assert e.value.field_path == "trajectory.file"


def test_a_track_that_leaves_the_disk_is_refused_or_scaled_into_it(tmp_path):
    # North at 600 m in 0.4 s, climbing 40 m: R = 300 m holds the first half only.
    path = local_tlog(tmp_path, [0.0, 0.4], [(0, 0, 0), (600, 0, -40)])
    e = refusal("tlog", path, *TIMING, "trajectory.radius=300")
    assert e.field_path == "trajectory.radius"
    assert "leaves the disk R = 300 m around the BS (600.0 m at g_4); set trajectory.fit: true" in str(e)
    wp = waypoints("tlog", path, *TIMING, "trajectory.radius=300", "trajectory.fit=true")
    np.testing.assert_allclose(wp, [[75 * i, 0, 10 * i] for i in range(5)], atol=1e-9)   # x halved, z kept
    # About a BS elsewhere: x, y scaled about it, the farthest point on the rim.
    wp = waypoints("tlog", path, *TIMING, "trajectory.radius=300", "trajectory.fit=true",
                   "channel.bs_position=[0,400,0]")
    r = np.linalg.norm(wp[:, :2] - [0, 400], axis=1)
    assert r.max() == pytest.approx(300.0)
    np.testing.assert_allclose(wp[0, :2], [0, 400 - 400 * 300 / math.hypot(600, 400)])


def test_a_missing_pyulog_is_a_one_line_error_naming_the_extra(tmp_path, monkeypatch):
    path = local_ulog(tmp_path, {0: [(t, *p, True) for t, p in zip(TIMES, NED)]})
    monkeypatch.setitem(sys.modules, "pyulog", None)
    e = refusal("ulog", path)
    assert str(e) == "trajectory.kind: ulog needs pyulog: pip install 'gsrc-mav[logs]'"


def test_the_cli_refuses_a_bad_log_in_one_line(tmp_path, capsys):
    path = local_tlog(tmp_path, [0.0], [NED[0]])
    assert main(["simulate", "--scheme", "tucf", "--runs", "1", "--set", "trajectory.kind=tlog", "--set",
                 f"trajectory.file={path}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a track needs at least 2" in err and "Traceback" not in err


# ---- the shipped flight --------------------------------------------------------------------------------------

def test_the_generator_writes_the_shipped_logs_byte_for_byte(tmp_path):
    fl.main(tmp_path)
    for name in ("flight.tlog", "flight.ulg"):
        assert (tmp_path / name).read_bytes() == (EXAMPLES / name).read_bytes(), name


@pytest.mark.parametrize("over", [[], ["trajectory.position=global"], ["trajectory.kind=ulog",
                                                                       "trajectory.file=flight.ulg"],
                                  ["trajectory.kind=ulog", "trajectory.file=flight.ulg", "trajectory.position=global"]])
def test_the_shipped_flight_resamples_onto_the_flight_it_logs(over):
    sc = load_scenario(str(EXAMPLES / "logged_flight.yaml"), over)
    wp = build_trajectory(sc).waypoints
    # g_i is the flight at 10 + i 10/99 s; chords of a 120 m circle 1.2 m long sag 1.5 mm; GLOBAL_POSITION_INT's
    # degE7 rounds to 1.1 cm.
    truth = fl.flight(10.0 + np.arange(100) * 10.0 / 99)
    assert np.abs(wp - truth).max() < 0.02
    assert np.linalg.norm(wp[0] - [120 - 120 * math.cos(0.2), 120 * math.sin(0.2), 20]) < 0.02


def test_simulate_runs_on_the_shipped_flight(capsys):
    assert main(["simulate", "--scenario", str(EXAMPLES / "logged_flight.yaml"), "--scheme", "tucf,gsrc",
                 "--runs", "20", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    assert all(math.isfinite(res[s]["mse_mean"]) and res[s]["mse_mean"] > 0 for s in ("tucf", "gsrc"))
    assert res["tucf"]["avg_transmissions"] == 1.0 and res["gsrc"]["avg_transmissions"] > 1.0


def test_the_dqn_trains_on_the_shipped_flight(tmp_path, capsys):
    out = tmp_path / "flight.pt"
    flight = str(EXAMPLES / "logged_flight.yaml")
    assert main(["train", "--scenario", flight, "--scheme", "gsrc", "--episodes", "3", "--seed", "2", "--hidden",
                 "8", "--eval-runs", "2", "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["checkpoint"] == str(out)
    meta = json.loads(out.with_suffix(".json").read_text())
    # the default preset trains on the relative state with the command in flight (relative-last)
    assert meta["hyperparameters"]["observation"] == "relative-last" and meta["eval"]["runs"] == 2
    assert main(["simulate", "--scenario", flight, "--scheme", "gsrc", "--runs", "2", "--checkpoint", str(out),
                 "--json"]) == 0
    assert math.isfinite(json.loads(capsys.readouterr().out)["results"]["gsrc"]["mse_mean"])


def test_up_flies_the_shipped_flight(tmp_path):
    from tests.test_up_launcher import up

    rc, s, err = up(tmp_path, "--scenario", str(EXAMPLES / "logged_flight.yaml"), "--scheme", "tucf", "--seed", "1",
                    "--set", "timing.n_tti=20")
    assert rc == 0, err
    assert s["valid"] and s["n_tti"] == 20 and s["commands_sent"] == 20 and math.isfinite(s["mse"])
