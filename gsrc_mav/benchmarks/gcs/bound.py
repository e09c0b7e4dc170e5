"""The lower bound beside each measured time: the bytes an operation must move each way at the least, over the
radio's one-way rate (docs/radio.md, "Lower bound"). The rate is the radio model's own
(:meth:`~gsrc_mav.model.radio.timing.TdmTiming.one_way_rate` for SiK's TDM, the ideal air's byte time otherwise),
capped by the serial line's baud / 10 (8N1)."""

from __future__ import annotations

import math

from ...mavlink.frames import mavlink2 as m
from ...model.radio.air import BITS_PER_SERIAL_BYTE
from ...model.radio.timing import ideal_timing, sik_tdm
from ...station import GCS_COMPID, GCS_SYSID
from .transfers import COMMAND, mission_items
from .vehicle import VEHICLE, ardupilot_params

PACKER = m.MAVLink(None, GCS_SYSID, GCS_COMPID)


def frame_bytes(msg) -> int:
    """Wire bytes of one MAVLink 2 frame of ``msg`` (unsigned; trailing zero bytes of its payload truncated)."""
    return len(msg.pack(PACKER))


def one_way_rate(radio) -> float | None:
    """Bytes per second one direction of ``radio`` carries at best (None: no radio, no limit): the serial line's
    and the air's, whichever is less."""
    if not radio.enabled:
        return None
    serial = radio.serial_baud / BITS_PER_SERIAL_BYTE if radio.serial_baud else math.inf
    if radio.tdm:
        tdm = sik_tdm(radio.air_rate_bps, radio.packet_bytes, radio.max_window_s)
        air = tdm.one_way_rate(radio.packet_bytes - tdm.air.trailer_bytes)
    else:
        air = 1.0 / ideal_timing(radio.air_rate_bps).byte_time
    return min(serial, air)


def op_bytes(op: str, items: list | None = None) -> tuple[int, int]:
    """(bytes GCS -> vehicle, bytes vehicle -> GCS) that ``op`` needs at the least, each frame once."""
    t = m.MAV_MISSION_TYPE_MISSION
    if op == "params":
        values = ardupilot_params()
        down = sum(frame_bytes(values.value_message(k)) for k in range(len(values.names)))
        return frame_bytes(m.MAVLink_param_request_list_message(*VEHICLE)), down
    if op == "command":
        return (frame_bytes(m.MAVLink_command_long_message(*VEHICLE, COMMAND, 0, 1, 4, 0, 0, 0, 0, 0)),
                frame_bytes(m.MAVLink_command_ack_message(COMMAND, 0)))
    n = len(items)
    item_b = sum(frame_bytes(i) for i in items)
    requests = sum(frame_bytes(m.MAVLink_mission_request_int_message(*VEHICLE, k, t)) for k in range(n))
    count = frame_bytes(m.MAVLink_mission_count_message(*VEHICLE, n, t))
    ack = frame_bytes(m.MAVLink_mission_ack_message(*VEHICLE, 0, t))
    if op == "upload":
        return count + item_b, requests + ack
    if op == "download":
        return frame_bytes(m.MAVLink_mission_request_list_message(*VEHICLE, t)) + requests + ack, count + item_b
    raise ValueError(op)


def lower_bound(up_bytes: int, down_bytes: int, rate: float | None) -> float:
    """Seconds at the least: up / rate + down / rate (the same radio both ways; a lock-step exchange never carries
    both at once); 0 without a radio."""
    return 0.0 if rate is None else (up_bytes + down_bytes) / rate


def bounds(rate: float | None, ops) -> dict[str, float]:
    """Each operation's bound, under the labels of its outcome rows."""
    out = {}
    for op in ops:
        if op == "params":
            out["params"] = lower_bound(*op_bytes("params"), rate)
        elif op.startswith("mission"):
            items = mission_items(int(op[len("mission"):]))
            out[f"{op} up"] = lower_bound(*op_bytes("upload", items=items), rate)
            out[f"{op} down"] = lower_bound(*op_bytes("download", items=items), rate)
        elif op == "commands":
            out["command"] = lower_bound(*op_bytes("command"), rate)
    return out
