"""What a socket process holds stays bounded over many TTIs, and what it reports is what the unbounded computation
on the same input gives: the Uav's track and AoI record (``keep``), the Receiver's track records (streamed to
disk, or only counted without a file), the egress queue's record of what it sent. Counts of entries, not bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emulator import frames as fr
from emulator.egress import EMITTED_KEEP, EgressQueue
from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.model.kinematics import Track, Uav
from gsrc_mav.model.queues import Command, make_queue
from gsrc_mav.model.receiver import TRACK_KEEP, Receiver
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.scheduling import Scheduler, Ticker
from vehicle_sim.track import TrackWriter, read_track


def _stream(n_tti: int, seed: int = 3, per_tti: int = 5, tti: float = 0.1):
    """A 50 Hz-like setpoint stream: ``per_tti`` commands a TTI, each generated a little before it arrives."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n_tti):
        for k in range(per_tti):
            t_gen = j * tti + k * tti / per_tti
            out.append((t_gen, t_gen + rng.uniform(0.001, 0.008), rng.uniform(-6, 6, 3) * [1, 1, 0]))
    return out


def test_a_bounded_track_holds_at_most_keep_and_a_quarter_and_reads_the_window_as_the_full_track():
    keep = 64
    full, kept = Track(0.0, np.zeros(3)), Track(0.0, np.zeros(3), keep)
    rng = np.random.default_rng(0)
    t, p, most = 0.0, np.zeros(3), 0
    for _ in range(20_000):
        t += rng.uniform(0.001, 0.05)
        p = p + rng.normal(size=3)
        full.append(t, p)
        kept.append(t, p)
        most = max(most, len(kept.times))
    assert most <= keep + keep // 4 and len(kept.times) >= keep
    assert kept.count == full.count == len(full.times) == 20_001
    assert kept.dropped == kept.count - len(kept.times)
    # Inside the window: the very floats of the full track; before the start: p0.
    for q in np.linspace(kept.times[0], t + 1.0, 500):
        assert np.array_equal(kept.position_at(q), full.position_at(q))
    assert np.array_equal(kept.position_at(-1.0), np.zeros(3)) and np.array_equal(kept.position_at(0.0), np.zeros(3))
    with pytest.raises(ValueError):
        Track(0.0, np.zeros(3), keep=1)


def _fly(uav: Uav, stream, tti: float, n_tti: int) -> list[np.ndarray]:
    at_tti, s = [], 0
    for j in range(n_tti):
        uav.tti_start(j * tti)
        while s < len(stream) and stream[s][1] < (j + 1) * tti:
            t_gen, t_arr, v = stream[s]
            uav.receive(Command(int(round(t_gen / tti)) + 1, t_gen, v), t_arr)
            s += 1
        at_tti.append(uav.p.copy())
    return at_tti


def test_a_bounded_uav_flies_the_same_path_and_aggregates_the_aoi_of_every_command_in_constant_memory():
    sc = load_scenario("realistic")
    tti, n_tti, keep = sc.timing.tti, 1500, 100
    stream = _stream(n_tti, tti=tti)

    def uav(k):
        return Uav((80.0, 80.0, 20.0), make_queue("vaqom", tti, sc.queue.q_max, True), keep=k)

    full, kept = uav(None), uav(keep)
    assert np.array_equal(np.array(_fly(full, stream, tti, n_tti)), np.array(_fly(kept, stream, tti, n_tti)))
    assert len(kept.track.times) <= keep + keep // 4 and len(kept.aoi_at_start) == keep
    assert len(full.aoi_at_start) > 10 * keep          # the unbounded record, the independent method
    assert list(kept.aoi_at_start) == full.aoi_at_start[-keep:]
    a = np.array(full.aoi_at_start)
    s = kept.aoi_stats.summary()
    assert s["n"] == a.size and s["min"] == a.min() and s["max"] == a.max()
    assert s["mean"] == pytest.approx(a.mean(), rel=1e-12)
    assert full.aoi_stats.summary() == s


def _offboard_run(sc, track: TrackWriter, keep, n_tti: int):
    ob = Receiver(sc, sc.scheme("gsrc"), (80.0, 80.0, 20.0), track, keep=keep)
    ticks = Ticker(sc.timing.tti, lambda j, t: (ob.tti_start(t), ob.mark(t, "tti_end", tti=j)))
    s = Scheduler([ticks, ob])
    for n, (t_gen, t_arr, v) in enumerate(_stream(n_tti, seed=5, tti=sc.timing.tti)):
        s.run_until(t_arr)
        ob.setpoint(v, t_gen, t_arr, key=n)
        if n % 12 == 0:
            ob.mark(t_arr, "report")               # the 4 Hz position report
    s.run_until(n_tti * sc.timing.tti, inclusive=True)
    track.close()
    return ob


def test_offboard_streams_every_record_to_the_track_file_while_holding_a_bounded_window(tmp_path):
    sc = load_scenario("realistic")
    n_tti, keep = 600, 32
    full = _offboard_run(sc, TrackWriter(tmp_path / "full.jsonl"), None, n_tti)
    kept = _offboard_run(sc, TrackWriter(tmp_path / "kept.jsonl"), keep, n_tti)
    blind = _offboard_run(sc, TrackWriter(None), keep, n_tti)
    assert full.uav.track.count > 20 * keep
    assert len(kept.uav.track.times) <= keep + keep // 4 and len(blind.uav.aoi_at_start) <= keep
    rows = read_track(tmp_path / "full.jsonl")
    assert read_track(tmp_path / "kept.jsonl") == rows and len(rows) == full.track.records
    # Without a file nothing is built, but the count (the summary's track_records) is the file's.
    assert blind.track.records == kept.track.records == full.track.records
    assert blind.uav.aoi_stats.summary() == full.uav.aoi_stats.summary()
    assert np.array_equal(blind.position, full.position)


def test_offboard_keeps_the_default_window_on_a_long_run():
    sc = load_scenario("realistic")
    ob = _offboard_run(sc, TrackWriter(None), TRACK_KEEP, 1500)   # 150 s of 100 ms TTIs, 50 Hz setpoints
    assert ob.uav.track.count > 2 * TRACK_KEEP
    assert len(ob.uav.track.times) <= TRACK_KEEP + TRACK_KEEP // 4
    assert len(ob.uav.aoi_at_start) <= TRACK_KEEP


def test_the_egress_queue_holds_a_bounded_record_over_hours_of_ttis():
    sc = load_scenario("realistic")
    clock = SharedClock(1000.0, 1.0)
    eg = EgressQueue(sc, "vaqom", lambda data: True, EpochLatch(1.0, clock.epoch))
    gcs = fr.dialect.MAVLink(None, srcSystem=255, srcComponent=190)
    assert eg.start(clock.wall(0.0))
    n_tti = 4000                                     # 400 s of TTIs at T = 0.1 s, a setpoint in each
    for j in range(n_tti):
        t = j * sc.timing.tti + 0.01
        eg.arrival(cc_message((2.0, 1.0, 0.0), clock.boot_ms(t)).pack(gcs), t, clock.wall(t))
    eg.run_until_wall(clock.wall(n_tti * sc.timing.tti))
    assert eg.ttis.j >= n_tti and eg.counts["arrivals"] == n_tti
    assert eg.counts["sent"] > EMITTED_KEEP and len(eg.emitted) == EMITTED_KEEP
    track = eg.offboard.uav.track
    assert track.dropped > 0 and len(track.times) <= TRACK_KEEP + TRACK_KEEP // 4
    assert eg.offboard.track.records > track.count - 1     # counted, none built: the egress writes no track


def test_the_release_error_ring_holds_the_newest_values_as_a_bounded_deque_would():
    from collections import deque

    from emulator.link import FloatRing
    from gsrc_mav.records import percentiles

    rng = np.random.default_rng(1)
    ring, ref = FloatRing(1000), deque(maxlen=1000)
    assert len(ring) == 0 and percentiles(ring)["n"] == 0
    for n, x in enumerate(rng.normal(50e-6, 20e-6, 5321)):
        ring.append(float(x))
        ref.append(float(x))
        if n in (10, 999, 1000, 5320):                 # part full, just full, wrapped, wrapped many times
            assert len(ring) == len(ref) and list(ring) == list(ref)
            assert percentiles(ring, 1e6) == percentiles(ref, 1e6)
    assert ring.n == 5321 and ring.values().size == 1000


def test_a_bounded_track_reads_p0_before_its_window_even_when_p0_was_replaced_at_t0():
    tr = Track(0.0, np.zeros(3), keep=4)
    tr.append(0.0, np.ones(3))                        # relocated at t0: the start is the new point
    for k in range(1, 50):
        tr.append(float(k), np.full(3, float(k)))
    assert tr.dropped > 0
    assert np.array_equal(tr.position_at(0.0), np.ones(3))
    assert np.array_equal(tr.position_at(0.5), tr.points[0])      # between the start and the window: clamped
    assert np.array_equal(tr.position_at(48.5), np.full(3, 48.5))


def test_bench_soak_reads_rss_and_cpu_from_proc_and_fits_the_growth_after_warmup():
    import os

    from gsrc_mav.benchmarks.soak import cpu_s, growth, rss_mb

    pid = os.getpid()
    # VmRSS against statm's resident pages (the same counter through another file), and 64 MiB touched here moving it
    # by 64 * 2^20 / 1e6 = 67.1 MB (MB: 10^6 bytes), give or take what else this process does meanwhile.
    page = os.sysconf("SC_PAGE_SIZE")
    statm = int(Path("/proc/self/statm").read_text().split()[1]) * page / 1e6
    assert abs(rss_mb(pid) - statm) < 1.0
    before = rss_mb(pid)
    buf = bytearray(64 * 2 ** 20)
    buf[::page] = b"\x01" * len(range(0, len(buf), page))          # every page resident
    assert 64 * 2 ** 20 / 1e6 - 1.0 < rss_mb(pid) - before < 64 * 2 ** 20 / 1e6 + 4.0
    del buf
    # utime + stime against os.times() of this process, to the kernel's 10 ms ticks.
    t = os.times()
    assert abs(cpu_s(pid) - (t.user + t.system)) < 0.05
    assert rss_mb(2 ** 22 + 12345) is None and cpu_s(2 ** 22 + 12345) is None   # above pid_max: gone
    # 3 MB an hour after a warm-up jump: the growth counts from the first sample at or after the warm-up.
    samples = [{"t": t, "procs": {"p": {"rss_mb": 50.0 + (5.0 if t >= 60 else 0.0) + 3.0 * t / 3600}}}
               for t in range(0, 1830, 30)]
    g = growth(samples, "p", 60.0)
    assert g["samples"] == (1800 - 60) // 30 + 1 and g["from_t"] == 60 and g["to_t"] == 1800
    assert g["growth_mb"] == pytest.approx(3.0 * 1740 / 3600, rel=1e-9)
    assert g["slope_mb_per_h"] == pytest.approx(3.0, rel=1e-9)
    assert growth(samples, "p", 5000.0)["growth_mb"] is None
