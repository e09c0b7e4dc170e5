"""Put the link emulator in front of an autopilot, with the receiver queue at its egress, and fly it with the BS.

    .venv/bin/python examples/autopilot_front.py [--autopilot stub|ardupilot|px4] [--scheme vaqom] [--queue vaqom]
                                                 [--set timing.n_tti=50] [--out DIR]

    BS (gsrc-mav bs) --udp--> 127.0.0.1:14551  gsrc-mav proxy --egress-queue Q  --udp-->  the autopilot
                               (GCS side)       channel + queue + fresh setpoints         (vehicle side)

- ``stub`` (default, runs anywhere): ``gsrc-mav vehicle --queue hold`` plays a plain autopilot that flies the newest
  setpoint it got (as ArduPilot's GUIDED and PX4's OFFBOARD do) on 127.0.0.1:14560.
- ``ardupilot``: ArduPilot SITL already running and sending to 127.0.0.1:14560, e.g.
  ``sim_vehicle.py -v ArduCopter --out=udp:127.0.0.1:14560``; take off first (``mode guided``, ``arm throttle``,
  ``takeoff 20`` in its MAVProxy console).
- ``px4``: PX4 SITL running (``make px4_sitl gz_x500``); its offboard link sends to 127.0.0.1:14540. Take off first
  (``commander takeoff`` in the pxh shell).

Untested here against real SITL (there is none on this machine); with ``stub`` it is run by tests/test_peers.py.
The BS's frames are turned into new frames by the egress queue, so they cannot keep a GCS signature: give the proxy
the key (``--signing-key``) when the autopilot requires signing.
Every process this script starts is stopped when it ends (Ctrl-C included).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fly_with_mavsdk import ROOT, _wait_for_line, stop  # noqa: E402  (the sibling example's process helpers)

GCS_PORT = 14551
VEHICLE_SIDE = {"stub": "udpout:127.0.0.1:14560", "ardupilot": "udpin:127.0.0.1:14560",
                "px4": "udpin:127.0.0.1:14540"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=tuple(VEHICLE_SIDE), default="stub")
    ap.add_argument("--scheme", default="vaqom", help="the BS's generator and the proxy's link (default vaqom)")
    ap.add_argument("--queue", choices=("vaqom", "latest"), default="vaqom", help="the egress queue")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--signing-key", default=None, metavar="FILE", help="the autopilot's key, for the egress frames")
    ap.add_argument("--gcs-port", type=int, default=GCS_PORT)
    ap.add_argument("--vehicle", default=None, metavar="CONN", help="override the proxy's vehicle side")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gsrc-front-"))
    out.mkdir(parents=True, exist_ok=True)
    scenario = ["--scenario", "realistic"] + [a for o in args.overrides for a in ("--set", o)]
    py = [sys.executable, "-m", "gsrc_mav"]
    vehicle_side = args.vehicle or VEHICLE_SIDE[args.autopilot]
    procs = []
    try:
        if args.autopilot == "stub":
            listen = "udpin:" + vehicle_side.split(":", 1)[1]
            veh = subprocess.Popen(py + ["vehicle", *scenario, "--queue", "hold", "--autopilot", "ardupilot",
                                         "--listen", listen, "--out", str(out / "vehicle")],
                                   cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
            procs.append(veh)
            _wait_for_line(veh, "stub sysid", 30)
        proxy = subprocess.Popen(py + ["proxy", *scenario, "--scheme", args.scheme, "--egress-queue", args.queue,
                                       "--gcs", f"udpin:127.0.0.1:{args.gcs_port}", "--vehicle", vehicle_side,
                                       "--trace", str(out / "trace.jsonl"), "--summary", str(out / "proxy.json"),
                                       *(("--signing-key", args.signing_key) if args.signing_key else ())],
                                 cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
        procs.append(proxy)
        _wait_for_line(proxy, "ready", 30)
        # The BS speaks to the proxy only; the autopilot hears the egress queue's setpoints.
        bs = subprocess.run(py + ["bs", *scenario, "--scheme", args.scheme,
                                  "--connect", f"udpout:127.0.0.1:{args.gcs_port}", "--out", str(out / "bs")],
                            cwd=ROOT)
        time.sleep(0.5)            # the last commands' budgets run out; the egress sends hover
    finally:
        for p in reversed(procs):
            stop(p)
    summary = json.loads((out / "proxy.json").read_text())
    eg = summary["egress"]
    print(f"proxy: {summary['cc_received']} C&C in, {summary['cc_delivered']} delivered, {summary['cc_lost']} lost; "
          f"egress {eg['kind']}: {eg['arrivals']} arrivals, {eg['sent']} setpoints sent "
          f"({eg['sent_tti_start']} at TTI starts, {eg['sent_arrival']} at arrivals, {eg['sent_spent']} at spent "
          f"heads, {eg['sent_refresh']} refreshes); run dir {out}")
    return bs.returncode


if __name__ == "__main__":
    sys.exit(main())
