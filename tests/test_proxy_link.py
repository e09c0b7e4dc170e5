"""The proxy's C&C link (Alg. 3 over the A2G channel) driven by an injected clock: no sockets, no wall time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emulator.link import CcLink, PositionTracker
from emulator.radio import rssi_from_snr_db
from gsrc_mav.mavlink.clock import SharedClock
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.records import percentiles
from gsrc_mav.scheduling import Scheduler

EPOCH = 1_000_000.0


def make_link(overrides=(), k_max=None, seed=0, max_inflight=1024):
    sc = load_scenario("paper", list(overrides))
    clock = SharedClock(EPOCH, sc.emulation.time_scale)
    tracker = PositionTracker(sc.trajectory.p0)
    finals = []
    link = CcLink(A2GChannel(sc.channel), k_max or sc.link.k_max, sc.link.t_rep, sc.timing.tti, seed, tracker,
                  clock, max_inflight, on_final=finals.append)
    return sc, clock, link, finals


def fire_wall(link, wall):
    """What the proxy's driver does at wall time ``wall``: every event whose wall time has come fires, each at its
    own emulated time, on the one Scheduler; returns the commands that arrived and wait to be released."""
    sched = Scheduler([link])
    while (d := link.next_deadline()) is not None and link.clock.wall(d) <= wall:
        sched.run_until(d, inclusive=True)
    return sorted((c for c in link.inflight.values() if c.arrived), key=lambda c: c.wall_scheduled)


def next_wall(link):
    d = link.next_deadline()
    return None if d is None else link.clock.wall(d)


def run_until_idle(link, clock, start_wall):
    """Step the link through its deadlines, as the proxy loop does, releasing each due command at its time."""
    released = []
    while link.next_deadline() is not None:
        now = max(start_wall, next_wall(link))
        for cmd in fire_wall(link, now):
            link.released(cmd, now)
            released.append(cmd)
    return released


def submit_at(link, clock, t_gen, data=b"cc"):
    """A C&C stamped at t_gen, received at wall(t_gen) (no network delay)."""
    return link.submit(data, 84, clock.boot_ms(t_gen), clock.wall(t_gen))


def test_single_transmission_released_at_generation_plus_t_cc():
    # The paper channel loses ~11 % of single transmissions: the first seed whose command is decoded is taken (the
    # draws are fixed by the seed, so this is the same seed on every run, and the test cannot pass by skipping).
    t_gen = 5 * 1e-3
    for seed in range(20):
        sc, clock, link, finals = make_link(k_max=1, seed=seed)
        cmd = submit_at(link, clock, t_gen, b"frame-bytes")
        assert fire_wall(link, clock.wall(t_gen)) == []    # repetition 1 is drawn, nothing arrives yet
        rep = cmd.state.sent[0]
        if rep.transmission.decoded:
            break
    assert rep.transmission.decoded, "20 seeds in a row lost their command (P = 0.11^20)"
    assert cmd.i == 6                                   # round(t_gen / T) + 1
    assert rep.t_send == pytest.approx(t_gen)
    t_arr = t_gen + rep.transmission.t_cc               # Alg. 3: arrival = t_{i,1} + t_CC,1
    assert link.next_deadline() == pytest.approx(t_arr, abs=1e-12)          # emulated seconds (the contract)
    assert next_wall(link) == pytest.approx(clock.wall(t_arr), abs=1e-9)
    assert fire_wall(link, clock.wall(t_arr) - 1e-6) == []
    out = fire_wall(link, clock.wall(t_arr))
    assert out == [cmd] and out[0].data == b"frame-bytes"
    link.released(cmd, clock.wall(t_arr) + 20e-6)
    rec = finals[0].record(clock)
    assert rec["delivered"] and rec["transmissions"] == 1
    assert rec["t_arrival"] == pytest.approx(t_arr)
    # wall times near 1e6 s carry ~0.1 µs of float rounding
    assert rec["release_error_wall_us"] == pytest.approx(20.0, abs=1e-3)
    assert rec["release_error_us"] == pytest.approx(20.0 / sc.emulation.time_scale, abs=1e-5)


def test_lost_command_is_never_released_and_sends_all_repetitions():
    sc, clock, link, finals = make_link(["channel.power_dbm=-100"], k_max=3)
    cmd = submit_at(link, clock, 0.0)
    released = run_until_idle(link, clock, clock.wall(0.0))
    assert released == [] and link.lost == 1 and link.delivered == 0
    sends = [r.t_send for r in cmd.state.sent]
    assert sends == pytest.approx([0.0, sc.link.t_rep, 2 * sc.link.t_rep])    # t_gen + (k-1) T_rep
    rec = finals[0].record(clock)
    assert rec["delivered"] is False and rec["t_arrival"] is None and rec["wall_release"] is None


def test_repeated_command_is_released_once_at_its_earliest_arrival():
    # B = 100 kHz makes t_CC ~ 10x T_rep, so repetitions 2 and 3 go out before the first arrives, all decoded.
    sc, clock, link, finals = make_link(["channel.bandwidth_hz=1.0e5", "channel.power_dbm=40"], k_max=3)
    cmds = [submit_at(link, clock, j * sc.timing.tti, bytes([j])) for j in range(50)]
    released = run_until_idle(link, clock, EPOCH)
    assert sorted(c.n for c in released) == list(range(50))          # each exactly once
    for c in cmds:
        reps = c.state.sent
        assert len(reps) == 3
        earliest = min(r.t_send + r.transmission.t_cc for r in reps)
        assert c.state.t_arrival == pytest.approx(earliest)
        assert c.wall_released == pytest.approx(clock.wall(earliest), abs=1e-9)


def test_repetitions_stop_once_an_ack_is_back():
    """Alg. 3: repetition k goes out only while t_{i,k} < t_i^A."""
    sc, clock, link, _ = make_link(["channel.power_dbm=12"], k_max=5, seed=3)
    cmds = [submit_at(link, clock, j * sc.timing.tti) for j in range(300)]
    run_until_idle(link, clock, EPOCH)
    counts = set()
    for c in cmds:
        reps = c.state.sent
        counts.add(len(reps))
        for k, r in enumerate(reps[1:], start=1):
            earlier = [q.t_send + q.transmission.t_cc for q in reps[:k] if q.transmission.decoded]
            assert r.t_send < min(earlier, default=math.inf)
        if len(reps) < 5:
            assert reps[-1].t_send + sc.link.t_rep >= c.state.t_arrival   # the next would have been too late
    assert len(counts) > 1


def test_single_transmission_loss_rate_matches_the_closed_form_at_p0():
    """With the UAV held at p_0, k_max = 1 loses a fraction P(SNR <= gamma_th) ~ 0.1097 (docs/design.md §3)."""
    n = 3000
    sc, clock, link, _ = make_link(k_max=1, seed=11, max_inflight=n)
    for j in range(n):
        submit_at(link, clock, j * sc.timing.tti)
    run_until_idle(link, clock, EPOCH)
    p = A2GChannel(sc.channel).failure_probability(sc.trajectory.p0)
    assert p == pytest.approx(0.1097, abs=5e-4)
    assert abs(link.lost / n - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_channel_is_drawn_at_the_extrapolated_position():
    sc, clock, link, _ = make_link(k_max=1)
    link.positions.update(np.array([100.0, 50.0, 20.0]), np.array([1000.0, -2000.0, 0.0]), clock.wall(0.0))
    cmd = submit_at(link, clock, 0.002)
    fire_wall(link, clock.wall(0.002))
    assert cmd.positions[0] == pytest.approx((102.0, 46.0, 20.0))   # p + v (t - t_report)


def test_same_seed_same_outcomes():
    def outcomes(seed):
        sc, clock, link, finals = make_link(["channel.power_dbm=10"], k_max=3, seed=seed)
        for j in range(40):
            submit_at(link, clock, j * sc.timing.tti)
        run_until_idle(link, clock, EPOCH)
        return [(f.n, f.state.transmissions, f.state.t_arrival) for f in sorted(finals, key=lambda f: f.n)]

    assert outcomes(5) == outcomes(5)
    assert outcomes(5) != outcomes(6)


def test_full_link_drops_new_commands_and_counts_them():
    sc, clock, link, _ = make_link(k_max=1, max_inflight=2)
    assert submit_at(link, clock, 0.0) is not None
    assert submit_at(link, clock, 0.0) is not None
    assert submit_at(link, clock, 0.0) is None
    assert link.queue_drops == 1 and link.received == 2


def test_generation_time_is_never_after_reception():
    sc, clock, link, _ = make_link(k_max=1)
    cmd = link.submit(b"x", 84, clock.boot_ms(0.010), clock.wall(0.004))
    assert cmd.t_gen == pytest.approx(0.004)


def test_rssi_scale_and_saturation():
    assert rssi_from_snr_db(33.0, -104.0) == 106       # (33 - 104 + 127) * 1.9 = 106.4
    assert rssi_from_snr_db(None, -104.0) == 255       # unknown
    assert rssi_from_snr_db(500.0, -104.0) == 254
    assert rssi_from_snr_db(-80.0, -104.0) == 0


def test_percentiles_in_microseconds():
    errs = [i * 1e-6 for i in range(101)]
    assert percentiles(errs, 1e6) == {"n": 101, "p50": pytest.approx(50.0), "p99": pytest.approx(99.0),
                                      "max": pytest.approx(100.0)}
    assert percentiles(errs, 1e6 / 100.0)["p50"] == pytest.approx(0.5)
    assert percentiles([], 1e6) == {"n": 0, "p50": None, "p99": None, "max": None}


def test_position_tracker_extrapolates_exactly_as_the_vector_formula():
    # at() works on Python floats; per component that is the same IEEE arithmetic as numpy's p + v (t - t_report).
    clock = SharedClock(EPOCH, 100.0)
    tr = PositionTracker((0.0, 0.0, 100.0))
    assert tr.at(0.5, clock) == (0.0, 0.0, 100.0)            # no report yet: p_0
    p, v, wall = np.array([81.3, -79.1, 20.7]), np.array([3000.1, 2000.3, -0.7]), EPOCH + 1.234567
    tr.update(p, v, wall)
    for t in (0.0123457, 0.0124, 0.5, 3.0):
        assert tr.at(t, clock) == tuple((p + v * (t - clock.emulated(wall))).tolist())


def test_frames_with_one_command_index_get_their_own_draws():
    # Two setpoints in one TTI (a GCS sending faster than T) must not share channel draws: copy 0 and copy 1.
    sc, clock, link, finals = make_link(["channel.power_dbm=0"], k_max=1)
    a = submit_at(link, clock, 0.001)
    b = submit_at(link, clock, 0.001)
    c = submit_at(link, clock, 0.002)
    assert (a.i, a.draws.copy) == (b.i, b.draws.copy - 1) == (2, 0)
    assert (c.i, c.draws.copy) == (3, 0)
    assert a.draws.repetition(1) != b.draws.repetition(1)


def test_next_release_names_the_live_release_not_a_draw():
    # The proxy spins only for releases: next_release must name the next live release, neither a draw nor the
    # release of a command already final.
    sc, clock, link, finals = make_link(["channel.power_dbm=40"], k_max=1)
    assert link.next_release() is None
    cmd = submit_at(link, clock, 0.001)
    assert link.next_release() is None and next_wall(link) == pytest.approx(clock.wall(0.001))
    fire_wall(link, clock.wall(0.001))                          # the one draw: decoded (40 dBm), its release scheduled
    assert link.next_release() == cmd.wall_scheduled == pytest.approx(next_wall(link), abs=1e-9)
    link.released(cmd, cmd.wall_scheduled)
    assert link.next_release() is None
