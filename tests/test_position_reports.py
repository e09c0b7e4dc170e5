"""Where the proxy draws the channel and the BS reads p_{i-1}: the vehicle's stamped position reports and the
tracker of them (docs/design.md §4, "How the proxy knows the position")."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from emulator import frames as fr  # noqa: E402
from gsrc_mav.mavlink.clock import SharedClock  # noqa: E402
from gsrc_mav.mavlink.frames import mavlink2 as m  # noqa: E402
from gsrc_mav.mavlink.frames import ned_to_paper  # noqa: E402
from gsrc_mav.mavlink.position import PositionTracker  # noqa: E402
from vehicle_sim import telemetry  # noqa: E402

EPOCH = 1_000_000.0
STAMPED = ("time_usec", "x", "y", "z", "vx", "vy", "vz")


def test_a_report_at_t0_gives_p0_plus_v_dt_until_the_next_report():
    tr = PositionTracker((80.0, 80.0, 20.0))
    tr.report(0.010, (100.0, 50.0, 20.0), (3000.0, -2000.0, 0.0))
    # By hand: 25 µs later the UAV is 3000 * 25e-6 = 0.075 m further in x and 0.05 m back in y.
    assert tr.at(0.010025, None) == pytest.approx((100.075, 49.95, 20.0), abs=1e-12)
    # A later breakpoint (hover from 10.1 ms) came in before a draw at 10.05 ms was made: that draw is still on the
    # first segment, 0.15 m on in x; from 10.1 ms on, the UAV stays where the second report put it.
    tr.report(0.0101, (100.3, 49.8, 20.0), (0.0, 0.0, 0.0))
    assert tr.at(0.01005, None) == pytest.approx((100.15, 49.9, 20.0), abs=1e-12)
    assert tr.at(0.0107, None) == (100.3, 49.8, 20.0)
    # covers(t): the report in force at t has come (one stamped at or after t has).
    assert tr.covers(0.0101) and not tr.covers(0.0102)


def test_a_report_that_arrives_out_of_order_takes_its_place_in_time():
    tr = PositionTracker((0.0, 0.0, 0.0))
    tr.report(0.002, (2.0, 0.0, 0.0), (1000.0, 0.0, 0.0))
    tr.report(0.001, (1.0, 0.0, 0.0), (500.0, 0.0, 0.0))
    assert tr.at(0.0015, None)[0] == pytest.approx(1.25)        # 1 + 500 * 0.5e-3
    assert tr.at(0.0030, None)[0] == pytest.approx(3.0)         # 2 + 1000 * 1e-3


def test_unstamped_reports_give_way_to_stamped_ones():
    clock = SharedClock(EPOCH, 100.0)
    tr = PositionTracker((0.0, 0.0, 0.0))
    tr.update(np.array([5.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]), clock.wall(0.001))
    assert tr.covers(0.5)                          # no stamped report: nothing to wait for
    assert tr.at(0.002, clock) == (5.0, 0.0, 0.0)
    tr.report(0.001, (7.0, 0.0, 0.0), (100.0, 0.0, 0.0))
    assert tr.at(0.002, clock) == pytest.approx((7.1, 0.0, 0.0))


def test_the_vehicle_report_is_stamped_to_the_next_us_with_the_position_carried_there():
    # time_scale 100: t = 1.23456789 ms is wall 123456.789 µs after the epoch; the stamp is the next µs, 123457,
    # i.e. t' = 1.23457 ms, and the position is carried on by v (t' - t) = 3000 * 2.11e-9 m in x.
    clock = SharedClock(EPOCH, 100.0)
    t, p, v = 1.23456789e-3, (101.0, -52.0, 20.0), (3000.0, -2000.0, 0.0)
    msg = telemetry.position_report(clock, t, p, v)
    data = msg.pack(m.MAVLink(None, srcSystem=1, srcComponent=1))
    assert fr.single(data) == fr.MSG_ID["LOCAL_POSITION_NED_COV"]
    got = fr.FieldReader(fr.MSG_ID["LOCAL_POSITION_NED_COV"], STAMPED).read(data)
    ref = fr.decode(data)
    assert got == tuple(getattr(ref, n) for n in STAMPED)          # the proxy's reader reads what pymavlink does
    assert got[0] == 123457
    t_stamp = clock.from_boot_us(got[0])
    assert t_stamp == pytest.approx(1.23457e-3, abs=1e-15)
    ahead = 1.23457e-3 - t
    expect = np.array(p) + np.array(v) * ahead
    assert np.array(ned_to_paper(got[1:4])) == pytest.approx(expect.astype(np.float32), abs=0)
    assert ned_to_paper(got[4:]) == pytest.approx(v)
    assert ref.ax == ref.ay == ref.az == 0.0 and np.isnan(ref.covariance[0])


def test_the_vehicle_reports_at_every_instant_the_link_may_draw():
    # t_{i,k} = (i-1) T + (k-1) T_rep for k = 2..K_max (k = 1 is the TTI boundary, reported there).
    seen = []
    d = telemetry.DrawInstants(1e-3, 5e-5, 3, 2, seen.append)
    while (t := d.next_deadline()) is not None:
        d.fire(t)
    assert seen == pytest.approx([5e-5, 1e-4, 1.05e-3, 1.1e-3], abs=1e-15)
    none = telemetry.DrawInstants(1e-3, 0.0, 3, 2, seen.append)    # T_rep = 0: all at the boundary
    assert none.next_deadline() is None


def _on_the_threshold(channel, direction, draws):
    """The distance along ``direction`` at which SNR = gamma_th for ``draws`` (bisection; SNR falls with d)."""
    lo, hi = 1.0, 5000.0
    for _ in range(200):
        mid = (lo + hi) / 2
        if channel.transmit(direction * mid, *draws).decoded:
            lo = mid
        else:
            hi = mid
    return lo


def test_a_flip_that_float32_rounding_alone_causes_is_counted_as_such():
    from gsrc_mav.benchmarks.fidelity import flip_kind
    from gsrc_mav.model.channel import A2GChannel
    from gsrc_mav.model.scenario import load_scenario

    channel = A2GChannel(load_scenario("paper", []).channel)
    draws = (0.999999, 1.0)          # NLoS (u_LoS above P_LoS), |beta|^2 = 1
    # A twin position just inside the decoding edge whose float32 rounding lands outside it: the twin decodes,
    # a report of the same point in float32 does not.
    for seed in range(50):
        direction = np.random.default_rng(seed).normal(size=3)
        direction[2] = abs(direction[2]) + 0.2
        direction /= np.linalg.norm(direction)
        p_twin = direction * _on_the_threshold(channel, direction, draws)
        p32 = p_twin.astype(np.float32).astype(float)
        if channel.transmit(p_twin, *draws).decoded and not channel.transmit(p32, *draws).decoded:
            break
    else:
        raise AssertionError("no direction found whose float32 rounding crosses the edge")
    assert flip_kind(p32, p32, p_twin, channel, draws) == "rounding"
    # The proxy 0.1 m from the vehicle's own position: its fault, whatever the twin.
    assert flip_kind(p32 + [0.1, 0, 0], p32, p_twin, channel, draws) == "position"
    # A twin 5 cm inside the edge, the proxy at the vehicle's own position 5 cm outside it (the vehicle got its
    # commands later than its twin): timing.
    inside, outside = p_twin - direction * 0.05, p_twin + direction * 0.05
    assert channel.transmit(inside, *draws).decoded and not channel.transmit(outside, *draws).decoded
    assert flip_kind(outside, outside, inside, channel, draws) == "timing"


def test_a_bs_command_parted_by_float32_rounding_alone_is_counted_as_such():
    from gsrc_mav.benchmarks.fidelity import command_flip_kind

    p_twin = np.array([312.123456789, -87.654321, 20.000001])
    p32 = p_twin.astype(np.float32).astype(float)          # the vehicle's report of the twin's very point
    assert np.linalg.norm(p32 - p_twin) > 0
    assert command_flip_kind(p32, p_twin, p_twin) == "rounding"
    behind = p_twin - [0.01, 0.0, 0.0]                      # the vehicle 1 cm behind its twin, reported exactly
    assert command_flip_kind(behind.astype(np.float32), behind, p_twin) == "lag"
    # A BS 0.4 m off the vehicle's own position (a report carried on past a breakpoint): stale, whatever the twin.
    assert command_flip_kind(behind + [0.4, 0.0, 0.0], behind, p_twin) == "stale"
    assert command_flip_kind(p_twin, p_twin + [0.4, 0.0, 0.0], p_twin) == "stale"
