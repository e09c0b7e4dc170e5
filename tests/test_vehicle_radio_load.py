"""What the vehicle stub sends a second, by message, at the realistic scenario's settings, and whether a SiK radio
carries it: the vehicle on a fake wall clock, fed one setpoint a TTI, its frames packed as they go on the wire and
then offered, at their instants, to the radio model (gsrc_mav/model/radio/) beside the GCS's load.

The stamped reports (LOCAL_POSITION_NED_COV, docs/design.md §4) go at every breakpoint and at every draw instant,
tens a second with GSRC's K_max = 3; at 237 B a frame (the zero covariance unsent only if the frame ends in zeros)
they alone were ~9 kB/s, three times what SiK carries, and the vehicle's air queue dropped most of its frames.
"""

from __future__ import annotations

import numpy as np

from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.radio import RadioLink
from gsrc_mav.model.radio.timing import carried_bytes_per_s
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.scheduling import Scheduler
from tests.vehicle_thread import offline, wire

WALL0, EPOCH = 1000.0, 1000.5       # the fake wall clock's start, and t = 0 half a second later
N_TTI = 40                          # 4 s of the realistic scenario's 30
ARRIVAL = 0.02                      # s after t_{i-1}: m_i reaches the vehicle (past the last draw instant, 10 ms)
VELOCITIES = ((6.0, 4.0, 0.0), (-4.0, 2.0, 0.0))     # m/s, alternated: every command a new velocity
STEP = 1e-3                         # the fake clock's tick, s
GCS, VEHICLE = 0, 1                 # RadioLink's sides


def wire_bytes(msg) -> int:
    """The frame's length as the vehicle's endpoint sends it: MAVLink 2, trailing zeros of the payload trimmed."""
    return len(msg.pack(m.MAVLink(None, srcSystem=1, srcComponent=1)))


def fly_realistic_gsrc():
    """The vehicle's frames, (emulated t, message id, bytes), over N_TTI TTIs of GSRC on the realistic scenario."""
    wall = [WALL0]
    sent = []
    with offline("realistic", wall_now=lambda: wall[0], scheme="gsrc", failsafe_timeout=None, epoch=EPOCH) as v:
        v.endpoint.send = lambda msg: sent.append((wall[0] - EPOCH, msg.get_msgId(), wire_bytes(msg)))
        v.dispatch(wall[0], wire(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0,
                                                                m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0, 0, 0, 0, 0)))
        v.dispatch(wall[0], wire(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0,
                                                                0, 0, 0, 0)))
        assert v.action.armed and v.action.offboard
        tti = v.tti
        arrivals = [(i * tti + ARRIVAL, i) for i in range(N_TTI)]
        for k in range(int(round((EPOCH - WALL0 + N_TTI * tti) / STEP))):
            wall[0] = WALL0 + k * STEP
            while arrivals and EPOCH + arrivals[0][0] <= wall[0] + 1e-9:
                _, i = arrivals.pop(0)
                v.dispatch(wall[0], wire(cc_message(VELOCITIES[i % 2], int(round(i * tti * 1000)))))
            v.step()
        k_max, hz = v.sc.k_max_of(v.sc.scheme("gsrc")), v.cfg.position_hz
    return [f for f in sent if 0.0 <= f[0] < N_TTI * tti], tti, k_max, hz


def test_the_vehicles_streams_at_the_realistic_scenarios_rates_and_a_sik_radio_carries_them():
    frames, tti, k_max, position_hz = fly_realistic_gsrc()
    span = N_TTI * tti
    count = {mid: sum(1 for f in frames if f[1] == mid) for mid in {f[1] for f in frames}}
    size = {mid: {f[2] for f in frames if f[1] == mid} for mid in count}
    cov, lpn = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    # A stamped report: 12 B of header and CRC, then time_usec, x..vz, ax..az and the covariance's NaN (48 B);
    # the other 44 covariance floats and the estimator type are zeros MAVLink 2 does not send.
    assert size[cov] == {12 + 8 + 9 * 4 + 4}
    # Each report of the UAV's state goes as LOCAL_POSITION_NED and its stamped twin; the draw instants
    # t_{i,k}, k = 2..K_max, have the stamped one alone.
    draws = N_TTI * (k_max - 1)
    assert count[cov] == count[lpn] + draws
    # Per TTI at least its boundary's report and, at most, one for m_i's arrival and one for its spent budget too;
    # beside them the steady stream at position_hz (its first at t = 0, with the boundary's).
    steady = position_hz * span
    low, high = N_TTI * 1 + steady, N_TTI * 3 + steady + 1
    assert low <= count[lpn] <= high
    cov_per_s = count[cov] * min(size[cov]) / span
    assert 60 * (low + draws) / span <= cov_per_s <= 60 * (high + draws) / span       # 2040 .. 3255 B/s
    # The 1 Hz streams once a second, the 4 Hz ones four times (the first of each at t = 0 or just before).
    for mid, hz in ((m.MAVLINK_MSG_ID_HEARTBEAT, 1), (m.MAVLINK_MSG_ID_SYS_STATUS, 1),
                    (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 4), (m.MAVLINK_MSG_ID_ATTITUDE, 4)):
        assert hz * span - 1 <= count[mid] <= hz * span + 1, m.mavlink_map[mid].msgname

    # The same frames into a SiK radio at their instants (time_scale 1: emulated = wall seconds), the GCS side
    # sending a C&C frame each TTI and a HEARTBEAT and a SYSTEM_TIME each second, as the run does: every vehicle
    # frame gets through, none dropped at the full air queue. SiK carries 3142 B/s a side with both busy.
    sc = load_scenario("realistic", ["radio.preset=sik"])
    vehicle_per_s = sum(f[2] for f in frames) / span
    # Beyond what SiK carries with both sides busy: it gets through as the GCS side, mostly idle, yields its turns.
    assert vehicle_per_s > carried_bytes_per_s(sc.radio)
    gcs_frames = [(i * tti, wire_bytes(cc_message(VELOCITIES[i % 2], i * 100)), False) for i in range(N_TTI)]
    gcs_frames += [(s + 0.5, wire_bytes(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, 0, 0, 0, 0, 3)), True)
                   for s in range(int(span))]
    gcs_frames += [(s + 0.5, wire_bytes(m.MAVLink_system_time_message(0, 0)), False) for s in range(int(span))]
    offers = sorted([(t, GCS, n, hb) for t, n, hb in gcs_frames]
                    + [(t, VEHICLE, n, mid == m.MAVLINK_MSG_ID_HEARTBEAT) for t, mid, n in frames])
    delivered = [0, 0]
    link = RadioLink(sc.radio, A2GChannel(sc.channel), (np.random.default_rng(0), np.random.default_rng(1)),
                     lambda t: (t, (80.0, 80.0, 20.0)),
                     lambda side, _token, _t: delivered.__setitem__(side, delivered[side] + 1))
    radio = Scheduler([link])
    for t, side, n, hb in offers:
        radio.run_until(t)
        link.offer(side, n, t, heartbeat=hb)
    radio.run_until(span + 1.0)
    accounts = link.accounts()
    for side, name in ((GCS, "gcs"), (VEHICLE, "vehicle")):
        a = accounts[name]
        assert (a["dropped_full"], a["dropped_out"], a["pending"]) == (0, 0, 0), name
        assert a["delivered"] == a["offered"] == delivered[side] == sum(1 for o in offers if o[1] == side), name
    assert accounts["vehicle"]["max_queue_bytes"] < sc.radio.vehicle.buffer_bytes
