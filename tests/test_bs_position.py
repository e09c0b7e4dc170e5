"""The BS's p_{i-1}: the vehicle's position at t_{i-1}, from its stamped reports, by the rule the proxy draws the
channel with (gsrc_mav/mavlink/position.py), and the fallback when no report covering t_{i-1} came in time."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from gsrc_mav.cli.launcher import free_udp_port  # noqa: E402
from gsrc_mav.mavlink.clock import COMMAND_LINE  # noqa: E402
from gsrc_mav.mavlink.frames import mavlink2 as m  # noqa: E402
from gsrc_mav.model.scenario import load_scenario  # noqa: E402
from gsrc_mav.station import BsConfig, GroundStation  # noqa: E402

EPOCH = 1_000_000.0
SCALE = 100.0        # the paper scenario's time_scale: 1 µs of stamp is 0.01 µs emulated


@pytest.fixture
def bs_of():
    made = []

    def make(scheme="feedback", **cfg):
        sc = load_scenario("paper", [])
        bs = GroundStation(sc, sc.scheme(scheme), BsConfig(connect=f"udpout:127.0.0.1:{free_udp_port()}", **cfg))
        bs.epoch.offer(EPOCH, COMMAND_LINE)
        made.append(bs)
        return bs

    yield make
    for bs in made:
        bs.endpoint.close()


def _report(bs, time_usec, ned, v_ned, wall=None):
    """A LOCAL_POSITION_NED_COV as the vehicle sends it, through pymavlink's packing (float32 fields) and parsing."""
    msg = m.MAVLink_local_position_ned_cov_message(time_usec, m.MAV_ESTIMATOR_TYPE_NAIVE, *ned, *v_ned,
                                                   0.0, 0.0, 0.0, [math.nan] + [0.0] * 44)
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    parsed = m.MAVLink(None).parse_char(msg.pack(mav))
    bs._stamped(EPOCH + time_usec * 1e-6 if wall is None else wall, parsed, bs.vehicles[0])


def test_p_prev_is_the_stamped_report_in_force_at_t_prev_carried_to_it(bs_of):
    bs = bs_of()
    v = bs.vehicles[0]
    # Stamped 90000 µs wall after the epoch: t = 0.9 ms. NED (100.5, 80.25, -20) is paper (100.5, 80.25, 20),
    # flying (4000, -2000, 0) m/s; all exact in float32.
    _report(bs, 90_000, (100.5, 80.25, -20.0), (4000.0, -2000.0, 0.0))
    # A later breakpoint, t = 1.05 ms (hover), came in already: it is not in force at t_{i-1} = 1 ms.
    _report(bs, 105_000, (101.1, 79.95, -20.0), (0.0, 0.0, 0.0))
    p, stale = bs.position_at(1e-3, v)
    # By hand: 0.1 ms on from 0.9 ms, 4000 * 1e-4 = 0.4 m further in x, 2000 * 1e-4 = 0.2 m back in y.
    assert p == pytest.approx((100.9, 80.05, 20.0), abs=1e-9)
    assert stale is False
    # The proxy evaluates the same reports by the same class: one rule, written once.
    from emulator import link, links
    from gsrc_mav.mavlink import position

    assert link.PositionTracker is links.PositionTracker is position.PositionTracker is type(v.positions)
    p2, _ = bs.position_at(1.06e-3, v)
    assert p2 == pytest.approx((np.float32(101.1), np.float32(79.95), 20.0), abs=1e-12)


def test_without_a_report_covering_t_prev_the_latest_is_carried_on_and_the_command_counted(bs_of):
    bs = bs_of(position_wait=0.0)            # no wait: the deadline is t_{i-1} itself, long past
    v = bs.vehicles[0]
    v.generator.reset()
    _report(bs, 90_000, (100.5, 80.25, -20.0), (4000.0, -2000.0, 0.0))
    bs._generate(1, 1e-3)                    # m_2 at t_1 = 1 ms: the report of t_1 has not come
    rec = v.last_sent
    assert rec["p_prev"] == pytest.approx([100.9, 80.05, 20.0], abs=1e-9) and rec["p_prev_stale"] is True
    assert v.commands_from_stale_position == 1
    # The feedback generator's m_2 = (g_2 - p_1) / T, clipped per axis: from the carried-on p_1.
    expect = v.generator.command(2, 1e-3, np.array([100.9, 80.05, 20.0]))
    assert rec["v"] == pytest.approx(list(expect), abs=1e-6)
    _report(bs, 200_000, (104.5, 78.25, -20.0), (0.0, 0.0, 0.0))     # the report of t_2 = 2 ms is in
    bs._generate(2, 2e-3)
    assert v.last_sent["p_prev"] == pytest.approx([104.5, 78.25, 20.0], abs=0) and not v.last_sent["p_prev_stale"]
    summary = bs.summary(None)
    assert summary["commands_from_stale_position"] == 1 and summary["position_reports_stamped"] == 2


def test_a_report_off_the_shared_clock_is_refused(bs_of):
    bs = bs_of()
    v = bs.vehicles[0]
    # An autopilot's time_usec counts from its own boot: 90 ms, received 5 s after the epoch.
    _report(bs, 90_000, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0), wall=EPOCH + 5.0)
    _report(bs, 90_000, (math.nan, 2.0, -3.0), (0.0, 0.0, 0.0))
    assert v.positions.stamped == 0 and v.position_stamps_refused == 2


def test_an_autopilot_without_stamped_reports_is_read_as_before(bs_of):
    bs = bs_of(uplink_wait=0.0)
    v = bs.vehicles[0]
    v.position, v.position_boot_ms = np.array([5.0, 6.0, 7.0]), 100    # LOCAL_POSITION_NED at 100 ms wall
    p, stale = bs.position_at(1e-3, v)                                      # t_1: time_boot_ms 100
    assert list(p) == [5.0, 6.0, 7.0] and stale is False
    p, stale = bs.position_at(2e-3, v)                                      # t_2: its report has not come
    assert list(p) == [5.0, 6.0, 7.0] and stale is True


def test_the_wait_ends_before_the_earliest_first_release(bs_of):
    bs = bs_of(release_margin=0.001)
    v = bs.vehicles[0]
    _report(bs, 90_000, (300.0, 400.0, -20.0), (0.0, 0.0, 0.0))
    # By hand (Eqs. 1, 4): a LoS transmission at d = sqrt(300^2 + 400^2 + 20^2) in a fade of ln(1e6):
    # SNR = 10^(122/10) ln(1e6) / ((4 pi d f_c / c)^2 10^(1/10)), t_CC = 8 * 104 / (1e6 log2(1 + SNR)).
    d = math.sqrt(300.0 ** 2 + 400.0 ** 2 + 20.0 ** 2)
    snr = 10 ** 12.2 * math.log(1e6) / ((4 * math.pi * d * 5e9 / 299_792_458.0) ** 2 * 10 ** 0.1)
    t_cc = 8 * 104 / (1e6 * math.log2(1 + snr))
    assert bs.position_deadline(1e-3, v) == pytest.approx(EPOCH + (1e-3 + t_cc) * SCALE - 0.001, abs=1e-9)
    assert 60e-6 < t_cc < 80e-6          # ~70 µs emulated: the BS may wait ~6 ms wall for the report
    fixed = bs_of(position_wait=20e-6)
    assert fixed.position_deadline(1e-3, fixed.vehicles[0]) == pytest.approx(EPOCH + (1e-3 + 20e-6) * SCALE, abs=1e-9)
