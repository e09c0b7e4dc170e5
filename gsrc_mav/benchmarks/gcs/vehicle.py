"""What the bench knows of the vehicle it runs (``gsrc-mav vehicle --autopilot ardupilot``), each fact imported
from where the stub defines it: its ids, its home, its parameter list and its mission upload's abort."""

from __future__ import annotations

from vehicle_sim.mission import TIMEOUT as UPLOAD_ABORT_S  # noqa: F401  (ArduPilot: an upload without an item ends)
from vehicle_sim.params import Params, default_params
from vehicle_sim.runtime import COMPID, VehicleConfig
from vehicle_sim.telemetry import Home

SYSID = VehicleConfig.sysid        # the one vehicle the bench starts: the config's default, system 1
VEHICLE = (SYSID, COMPID)
HOME = Home()                       # the stub's default home


def ardupilot_params() -> Params:
    """The stub's list posing as ArduPilot (its values do not matter here: the bench counts and sizes them)."""
    return Params(default_params("ardupilot", SYSID, 0.0, 10.0))


N_PARAMS = len(ardupilot_params().names)
