"""The parameter capability: a parameter set of an autopilot's size in its own names, served the MAVLink way
(PARAM_REQUEST_LIST -> every PARAM_VALUE, streamed; PARAM_REQUEST_READ by name or index; PARAM_SET -> the new
PARAM_VALUE).

The set: the stub's own settings, which mean what they say (its system id, the failsafe silence, the speed limits
and the envelope of :mod:`gsrc_mav.model.limits`, the mission's acceptance radius, return altitude and landing
speed), and, beyond them, placeholder families named after the autopilot's real parameter groups, of the sizes a
full list has (about a thousand, :data:`FAMILIES`): they are there so that a ground station's full download takes
as long, and crosses a link as many frames, as an autopilot's. ``--params FILE`` serves a parameter file's set
instead (:func:`read_param_file`), the stub's own settings added where the file lacks them.

The list is streamed as ArduPilot streams it, a few PARAM_VALUE per tick (:class:`ParamStream`: ``burst`` every
``period`` wall seconds; default 5 per 25 ms = 200 per second, a 1000-parameter list in 5 s), not in one burst; a
PARAM_REQUEST_READ (a GCS re-requesting an index it missed) or a PARAM_SET is answered at once, also while a list
streams. All values are sent as REAL32, which reads the same under ArduPilot's C-cast and PX4's bytewise encodings.

A PARAM_SET with a NaN or infinite value changes nothing and is answered with the unchanged PARAM_VALUE, as
ArduPilot answers it (``AP_Param::set_float`` ignores such a value, then the current value is sent); it is counted.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model import limits

from .dispatch import Timer

REAL32 = m.MAV_PARAM_TYPE_REAL32
PARAM_LIST_GAP = 0.2          # wall seconds: a PARAM_REQUEST_LIST this soon after the last one started is coalesced
PARAM_BURST = 5               # PARAM_VALUE per tick: ArduPilot's cap on a link without flow control
PARAM_PERIOD = 0.025          # wall seconds per tick
MAX_PARAMS = 65535            # param_count and param_index are uint16
NAME = re.compile(r"[A-Za-z0-9_]{1,16}")    # param_id is char[16]

# Placeholder families, (group prefix, count): the groups are the autopilots' real ones (ArduCopter's and PX4's
# parameter-group prefixes), the counts ours, chosen so that a list holds about a thousand parameters as a full
# Copter or PX4 multicopter list does. Each family's names are PREFIX_01 .. PREFIX_NN.
FAMILIES = {
    "ardupilot": (("ACRO", 12), ("AHRS", 22), ("ARMING", 10), ("ATC", 64), ("AUTOTUNE", 8), ("BARO", 40),
                  ("BATT", 44), ("BRD", 22), ("CAN", 40), ("CIRCLE", 4), ("COMPASS", 72), ("EK3", 92),
                  ("FENCE", 8), ("FLTMODE", 8), ("FS", 12), ("GPS", 52), ("INS", 96), ("LAND", 6), ("LOG", 16),
                  ("MOT", 44), ("NTF", 12), ("PILOT", 8), ("PSC", 46), ("RC", 100), ("RCMAP", 4),
                  ("RNGFND1", 26), ("RTL", 8), ("SCHED", 4), ("SERIAL", 32), ("SERVO", 84), ("SR0", 10),
                  ("SR1", 10), ("SR2", 10), ("WPNAV", 10), ("WP", 6)),
    "px4": (("ASPD", 12), ("ATT", 8), ("BAT1", 24), ("CA", 96), ("CAL", 64), ("COM", 70), ("EKF2", 150),
            ("GF", 8), ("GPS", 16), ("IMU", 24), ("LNDMC", 10), ("MAV", 36), ("MC", 44), ("MIS", 10),
            ("MNT", 22), ("MPC", 66), ("NAV", 14), ("PWM_MAIN", 48), ("RC", 90), ("RTL", 14), ("SDLOG", 6),
            ("SENS", 64), ("SER", 10), ("SYS", 20), ("TRIG", 14), ("UAVCAN", 20)),
}


class ParamFileError(ValueError):
    """A parameter file that cannot be read, on one line: the file, the line, what was expected."""


def own_params(flavour: str, sysid: int, failsafe_s: float | None, speed_max: float,
               speed_up: float = 2.5, speed_down: float = 1.5) -> dict[str, float]:
    """The stub's own settings (each read by the code that flies), in the autopilot's names and units; the others
    at the autopilot's documented default. ``speed_max`` horizontal, ``speed_up`` / ``speed_down`` vertical, m/s
    (see :func:`.limits.default_speeds`)."""
    if flavour == "px4":
        return {"MAV_SYS_ID": sysid, "MAV_TYPE": m.MAV_TYPE_QUADROTOR, "SYS_AUTOSTART": 4001,
                "COM_OF_LOSS_T": failsafe_s or 0.0, "COM_OBL_RC_ACT": 0, "MPC_XY_VEL_MAX": speed_max,
                "MPC_Z_VEL_MAX_UP": speed_up, "MPC_Z_VEL_MAX_DN": speed_down, "GF_MAX_HOR_DIST": limits.RADIUS,
                "GF_MAX_VER_DIST": limits.ALT_MAX, "MIS_TAKEOFF_ALT": 2.5, "NAV_ACC_RAD": 2.0,
                "RTL_RETURN_ALT": 60.0, "MPC_LAND_SPEED": 0.7}
    return {"SYSID_THISMAV": sysid, "SYSID_MYGCS": 255, "FRAME_CLASS": 1, "FRAME_TYPE": 1,
            "GUID_TIMEOUT": failsafe_s or 0.0, "WPNAV_SPEED": speed_max * 100.0,
            "WPNAV_SPEED_UP": speed_up * 100.0, "WPNAV_SPEED_DN": speed_down * 100.0, "PILOT_SPEED_UP": 250,
            "FENCE_RADIUS": limits.RADIUS, "FENCE_ALT_MAX": limits.ALT_MAX, "FENCE_ALT_MIN": limits.ALT_MIN,
            "ARMING_CHECK": 1, "FS_GCS_ENABLE": 0, "RTL_ALT": 1500, "WPNAV_RADIUS": 200, "LAND_SPEED": 50}


def placeholder_params(flavour: str) -> dict[str, float]:
    """The families of :data:`FAMILIES`, each value a small number that depends on its name's index (so that a
    download can be checked value for value)."""
    return {f"{prefix}_{k:02d}": float(k % 10) for prefix, n in FAMILIES[flavour] for k in range(1, n + 1)}


def default_params(flavour: str, sysid: int, failsafe_s: float | None, speed_max: float,
                   speed_up: float = 2.5, speed_down: float = 1.5) -> dict[str, float]:
    """The full set, sorted by name (the index order; PX4 indexes its parameters so): the stub's own settings and
    the placeholders."""
    values = {**placeholder_params(flavour), **own_params(flavour, sysid, failsafe_s, speed_max, speed_up,
                                                          speed_down)}
    return dict(sorted(values.items()))


def read_param_file(path: str | Path) -> dict[str, float]:
    """``NAME VALUE`` per line (ArduPilot .parm, MAVProxy's ``param save``; a comma between them as Mission Planner
    writes it), ``#`` comments and blank lines skipped; QGroundControl's tab-separated ``.params`` lines (vehicle
    id, component id, name, value, type) too. A name again later overrides its value. Raises ParamFileError."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ParamFileError(f"{path}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ParamFileError(f"{path}: not a text file") from None
    values: dict[str, float] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split("\t") if "\t" in line else line.replace(",", " ").split()
        fields = [f.strip() for f in fields if f.strip()]
        if len(fields) == 5:
            fields = fields[2:4]                   # QGC: sysid, compid, name, value, type
        if len(fields) != 2:
            raise ParamFileError(f"{path} line {n}: expected NAME VALUE, got {raw.strip()[:60]!r}")
        name, value = fields
        if not NAME.fullmatch(name):
            raise ParamFileError(f"{path} line {n}: {name[:40]!r} is no parameter name (1 to 16 letters, digits "
                                 f"or _)")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise ParamFileError(f"{path} line {n}: {name} has no finite value ({value[:40]!r})")
        values[name] = number
        if len(values) > MAX_PARAMS:
            raise ParamFileError(f"{path} line {n}: more than {MAX_PARAMS} parameters (param_index is uint16)")
    if not values:
        raise ParamFileError(f"{path}: holds no parameters")
    return values


def from_file(path: str | Path, own: dict[str, float], fixed: tuple[str, ...]) -> dict[str, float]:
    """A parameter file's set, in its order; the stub's own settings it lacks are added (the code that flies reads
    them), and those in ``fixed`` (set by the stub's command line: its system id, the failsafe) are served as the
    stub uses them, whatever the file says."""
    values = read_param_file(path)
    for name, value in own.items():
        if name not in values or name in fixed:
            values[name] = value
    if len(values) > MAX_PARAMS:
        raise ParamFileError(f"{path}: more than {MAX_PARAMS} parameters with the stub's own")
    return values


class Params:
    def __init__(self, values: dict[str, float]):
        self.values = dict(values)
        self.names = list(values)          # the index order
        self.index = {name: k for k, name in enumerate(self.names)}
        self.sets = 0
        self.sets_not_finite = 0           # refused, answered with the unchanged value
        self.sets_unknown = 0              # no such parameter: ignored, as the autopilots do

    def value_message(self, k: int):
        """PARAM_VALUE of the parameter at index ``k``."""
        name = self.names[k]
        return m.MAVLink_param_value_message(name.encode(), float(self.values[name]), REAL32, len(self.names), k)

    def request_list(self, msg) -> list:
        """Every PARAM_VALUE at once (the stream, :class:`ParamStream`, sends them a few at a time)."""
        return [self.value_message(k) for k in range(len(self.names))]

    def request_read(self, msg) -> list:
        if msg.param_index >= 0:
            return [self.value_message(msg.param_index)] if msg.param_index < len(self.names) else []
        k = self.index.get(_name(msg.param_id))
        return [] if k is None else [self.value_message(k)]

    def set(self, msg) -> list:
        """An unknown name is ignored, as the autopilots do (the GCS times out); a known one is set and echoed; a
        non-finite value leaves it as it was, and the unchanged value is echoed (ArduPilot)."""
        name = _name(msg.param_id)
        k = self.index.get(name)
        if k is None:
            self.sets_unknown += 1
            return []
        if not math.isfinite(msg.param_value):
            self.sets_not_finite += 1
            return [self.value_message(k)]
        self.values[name] = float(msg.param_value)
        self.sets += 1
        return [self.value_message(k)]


@dataclass
class ParamStream:
    """PARAM_REQUEST_LIST's answer, ``burst`` PARAM_VALUE every ``period`` wall seconds, in index order. A new
    request restarts it from index 0 (ArduPilot restarts its queued parameter), unless it comes within
    PARAM_LIST_GAP of the last start: then it is covered by the stream under way and coalesced (a flood of
    requests must not keep a download from ever finishing)."""

    params: Params
    burst: int = PARAM_BURST
    period: float = PARAM_PERIOD
    next_index: int | None = None      # the next index to send; None: no list streaming
    due: float = math.inf              # wall time of the next tick
    started: float = -math.inf         # wall time of the last start

    def start(self, now: float) -> bool:
        """A PARAM_REQUEST_LIST at wall ``now``; False if coalesced."""
        if now < self.started + PARAM_LIST_GAP:
            return False
        self.started, self.next_index, self.due = now, 0, now
        return True

    def next_wall(self) -> float | None:
        return None if self.next_index is None else self.due

    def fire(self, now: float) -> list:
        """The PARAM_VALUE of this tick (at most ``burst``); the next tick one period later (never in the past:
        a late tick does not send a catch-up burst)."""
        if self.next_index is None:
            return []
        n = len(self.params.names)
        end = min(n, self.next_index + self.burst)
        out = [self.params.value_message(k) for k in range(self.next_index, end)]
        self.next_index = None if end >= n else end
        self.due = max(self.due + self.period, now)
        return out


def register(dispatch, vehicle) -> ParamStream:
    """PARAM_REQUEST_LIST (streamed: a timer of ``vehicle.timers``), PARAM_REQUEST_READ and PARAM_SET, answered
    with PARAM_VALUE (``vehicle.send``); the runtime keeps the returned stream as ``vehicle.param_stream``."""
    params = vehicle.params
    stream = ParamStream(params, PARAM_BURST, PARAM_BURST / vehicle.cfg.param_rate)

    def reply(replies) -> None:
        for r in replies:
            vehicle.send(r)
            vehicle.counts["params_sent"] += 1

    def request_list(stamp: float, msg) -> None:
        if not stream.start(stamp):
            vehicle.counts["param_lists_coalesced"] += 1

    def set_(_stamp: float, msg) -> None:
        replies = params.set(msg)
        # In effect before the echo says so.
        vehicle.offboard.limits = limits.from_params(vehicle.cfg.autopilot, params.values)
        reply(replies)

    dispatch.register("PARAM_REQUEST_LIST", request_list)
    dispatch.register("PARAM_REQUEST_READ", lambda _stamp, msg: reply(params.request_read(msg)))
    dispatch.register("PARAM_SET", set_)
    vehicle.timers.append(Timer("param stream", stream.next_wall, lambda now: reply(stream.fire(now))))
    return stream


def _name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.rstrip("\x00")
