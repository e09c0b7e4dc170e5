"""A vehicle stub on a thread, on a free loopback port, with a pymavlink GCS connected to it (the parameter and
mission tests' peer); and one not run, fed decoded frames by hand on a clock of the test's (:func:`offline`)."""

from __future__ import annotations

import os
import threading
import time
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


def wire(msg, sysid=255, compid=190):
    """``msg`` as a GCS sends it and the vehicle decodes it (source, sequence number and all)."""
    return m.MAVLink(None).parse_buffer(msg.pack(m.MAVLink(None, srcSystem=sysid, srcComponent=compid)))[0]


@contextmanager
def offline(scenario="paper", wall_now=time.time, scheme="tucf", **cfg):
    """A vehicle that is not run: frames are handed to ``v.dispatch`` and its wall-clock work ticked by the test
    (on ``wall_now``, a fake clock if it likes); what it sends is kept, as messages, in ``v.sent``."""
    sc = load_scenario(scenario)
    v = Vehicle(sc, sc.scheme(scheme), VehicleConfig(listen=f"udpin:127.0.0.1:{free_port()}", **cfg),
                wall_now=wall_now)
    sent: list = []
    v.endpoint.send = sent.append
    v.sent = sent
    try:
        yield v
    finally:
        v.endpoint.close()
