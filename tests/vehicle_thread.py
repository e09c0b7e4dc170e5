"""A vehicle stub on a thread, on a free loopback port, with a pymavlink GCS connected to it (the parameter and
mission tests' peer)."""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gsrc_mav.benchmarks.harness import free_port  # noqa: E402
from gsrc_mav.mavlink.frames import mavlink2 as m  # noqa: E402
from gsrc_mav.model.scenario import load_scenario  # noqa: E402
from vehicle_sim.runtime import Vehicle, VehicleConfig  # noqa: E402


@contextmanager
def running(autopilot="ardupilot", overrides=(), **cfg):
    sc = load_scenario("realistic", list(overrides))
    port = free_port()
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}", autopilot=autopilot,
                                                     failsafe_timeout=None, **cfg))
    thread = threading.Thread(target=v.run, daemon=True)
    thread.start()
    master = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        master.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert master.wait_heartbeat(timeout=10) is not None
        yield v, master
    finally:
        master.close()
        v.stop_requested = True
        thread.join(10)
