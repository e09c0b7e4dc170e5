"""The vehicle's dispatch table (vehicle_sim/dispatch.py): each message type its capability modules register is
answered as an ArduPilot vehicle answers it, and a frame addressed to another system or component is refused, once,
by the one addressing check, whatever its type."""

from __future__ import annotations

import pytest

from gsrc_mav.mavlink.clock import epoch_announcement, epoch_in_us
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.frames import mavlink2 as m
from tests.vehicle_thread import offline as vehicle
from tests.vehicle_thread import wire

EPOCH = epoch_in_us(1797292812.345678)
GUIDED = 4                       # ArduCopter's custom_mode
CUSTOM = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def answered(v, stamp: float, msg) -> list[str]:
    """The types the vehicle sends in answer to ``msg`` received at wall ``stamp``."""
    v.sent.clear()
    v.dispatch(stamp, wire(msg))
    return [s.get_type() for s in v.sent]


def arm(target=(1, 1)):
    return m.MAVLink_command_long_message(*target, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def set_mode(target_system=1):
    return m.MAVLink_set_mode_message(target_system, CUSTOM, GUIDED)


def request_message(target=(1, 1)):
    return m.MAVLink_command_int_message(*target, 0, m.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                         m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)


def param_list(target=(1, 1)):
    return m.MAVLink_param_request_list_message(*target)


def param_read(target=(1, 1)):
    return m.MAVLink_param_request_read_message(*target, b"WPNAV_SPEED", -1)


def param_set(target=(1, 1)):
    return m.MAVLink_param_set_message(*target, b"WPNAV_SPEED", 500.0, m.MAV_PARAM_TYPE_REAL32)


def mission_list(target=(1, 1)):
    return m.MAVLink_mission_request_list_message(*target, m.MAV_MISSION_TYPE_FENCE)


def data_stream(target=(1, 1)):
    return m.MAVLink_request_data_stream_message(*target, m.MAV_DATA_STREAM_EXTRA1, 10, 1)


def setpoint(target=(1, 1), boot_ms=450):
    return cc_message((3000.0, 2000.0, 0.0), boot_ms, *target)


def test_each_message_type_is_answered_as_the_autopilot_answers_it():
    with vehicle() as v:
        assert answered(v, EPOCH, arm()) == ["COMMAND_ACK"]
        assert v.action.armed and (v.sent[0].command, v.sent[0].result) == (400, m.MAV_RESULT_ACCEPTED)
        assert (v.sent[0].target_system, v.sent[0].target_component) == (255, 190)   # to the sender
        # ArduPilot acks SET_MODE with its message id (11) as the command.
        assert answered(v, EPOCH, set_mode()) == ["COMMAND_ACK"]
        assert (v.sent[0].command, v.sent[0].result, v.action.mode_name) == (11, m.MAV_RESULT_ACCEPTED, "GUIDED")
        # COMMAND_INT is read as COMMAND_LONG: the ack, then the message asked for.
        assert answered(v, EPOCH, request_message()) == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
        assert v.counts["commands"] == 3
        # A list is streamed by the parameter timer, 5 PARAM_VALUE a tick from index 0; a second request 0.1 s
        # later is covered by the stream under way; 0.3 s later it restarts the stream from index 0.
        n = len(v.params.names)
        stream = next(t for t in v.timers if t.name == "param stream")
        assert answered(v, EPOCH, param_list()) == [] and stream.next_wall() == EPOCH
        v.sent.clear()
        stream.fire(EPOCH)
        assert [s.param_index for s in v.sent] == [0, 1, 2, 3, 4] and v.sent[0].param_count == n
        assert answered(v, EPOCH + 0.1, param_list()) == []
        assert answered(v, EPOCH + 0.3, param_list()) == []
        assert v.counts["param_lists_coalesced"] == 1 and stream.next_wall() == EPOCH + 0.3
        v.sent.clear()
        stream.fire(EPOCH + 0.3)
        assert [s.param_index for s in v.sent] == [0, 1, 2, 3, 4]
        v.param_stream.next_index = None         # the rest of the list is not this test's
        assert answered(v, EPOCH, param_read()) == ["PARAM_VALUE"]
        assert v.sent[0].param_id == "WPNAV_SPEED" and v.sent[0].param_value == pytest.approx(707106.78, rel=1e-6)
        # A PARAM_SET is echoed, and the receiver flies the new limit (500 cm/s) at once.
        assert answered(v, EPOCH, param_set()) == ["PARAM_VALUE"] and v.sent[0].param_value == 500.0
        assert v.offboard.limits.speed_xy == 5.0
        assert v.counts["params_sent"] == 2 * 5 + 2
        # No mission, fence or rally points: MISSION_COUNT 0 of the type asked for, to the sender.
        assert answered(v, EPOCH, mission_list()) == ["MISSION_COUNT"]
        assert (v.sent[0].count, v.sent[0].mission_type, v.sent[0].target_system) == (0, m.MAV_MISSION_TYPE_FENCE,
                                                                                      255)
        # REQUEST_DATA_STREAM EXTRA1 is ATTITUDE's group (ArduCopter): its wall rate becomes 10 Hz.
        assert answered(v, EPOCH, data_stream()) == []
        assert v.rates[m.MAVLINK_MSG_ID_ATTITUDE] == 10.0 and v.counts["streams_requested"] == 1
        # Armed in GUIDED: a setpoint is flown. The first C&C fixes the epoch (received 0.45 wall s after t = 0:
        # t = 4.5 ms at time_scale 100): the TTI ends at 0..4 ms are reported first, then the new velocity, each as
        # LOCAL_POSITION_NED and as the link proxy's report stamped on the shared clock (LOCAL_POSITION_NED_COV).
        assert answered(v, EPOCH + 0.57, setpoint()) == ["LOCAL_POSITION_NED", "LOCAL_POSITION_NED_COV"] * 6
        assert v.offboard.accepted == 1 and v.epoch_source == "first C&C"
        assert v.clock.epoch == pytest.approx(EPOCH + 0.12, abs=1e-9)
        # ... within the 5 m/s just set, its direction kept: 5 (3, 2) / sqrt(13).
        assert v.offboard.velocity.tolist() == pytest.approx([15 / 13 ** 0.5, 10 / 13 ** 0.5, 0.0], rel=1e-12)
        assert v.counts["setpoints_clamped"] == 1
        assert v.dispatch.addressed_elsewhere == 0


def test_system_time_latches_the_epoch_and_broadcasts_are_for_us():
    with vehicle() as v:
        assert answered(v, EPOCH - 0.2, epoch_announcement(EPOCH)) == []
        assert v.clock.epoch == EPOCH and v.epoch_source == "SYSTEM_TIME"
        assert answered(v, EPOCH, arm((0, 0))) == ["COMMAND_ACK"] and v.action.armed   # system and component 0
        assert answered(v, EPOCH, set_mode(0)) == ["COMMAND_ACK"]                    # SET_MODE has no component
        assert v.dispatch.addressed_elsewhere == 0


ELSEWHERE = [(2, 1), (1, 2), (255, 0)]    # another system; our system, another component; another, broadcast


@pytest.mark.parametrize("make", [arm, request_message, param_list, param_read, param_set, mission_list,
                                  data_stream, setpoint])
def test_a_frame_addressed_elsewhere_is_refused_once_and_changes_nothing(make):
    with vehicle() as v:
        before = dict(v.counts), dict(v.rates), v.params.values.copy(), v.offboard.limits
        for k, target in enumerate(ELSEWHERE, 1):
            assert answered(v, EPOCH + k, make(target)) == []
            assert v.dispatch.addressed_elsewhere == k      # counted once per frame
        assert (dict(v.counts), dict(v.rates), v.params.values, v.offboard.limits) == before
        assert not v.action.armed and v.clock is None and v.offboard.accepted == 0
        assert v.summary()["frames_addressed_elsewhere"] == len(ELSEWHERE)


def test_set_mode_addressed_to_another_system_is_refused():
    with vehicle() as v:
        assert answered(v, EPOCH, set_mode(2)) == [] and v.action.mode_name == "STABILIZE"
        assert v.dispatch.addressed_elsewhere == 1


def test_a_type_no_capability_registers_is_ignored_and_not_counted_as_addressed_elsewhere():
    with vehicle() as v:
        assert answered(v, EPOCH, m.MAVLink_mission_request_partial_list_message(2, 1, 0, 1, 0)) == []
        assert v.dispatch.addressed_elsewhere == 0


def test_one_handler_per_message_type():
    from vehicle_sim.dispatch import Dispatch

    d = Dispatch(1, 1)
    d.register("PARAM_SET", lambda stamp, msg: None)
    with pytest.raises(ValueError, match="PARAM_SET"):
        d.register("PARAM_SET", lambda stamp, msg: None)
