"""The ``mavsdk-lib`` column: MAVSDK itself (:mod:`.mavsdk_worker`, a process of its own) on the proxy's GCS port,
beside the bench's station, which keeps the link and reads on meanwhile (the proxy's GCS side sends to every peer
it heard). The worker's stdout and stderr go to ``mavsdk-lib.log`` beside the other processes' logs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .profiles import MAVSDK_LIB
from .socket_gcs import GroundStation
from .transfers import mission_items
from .vehicle import N_PARAMS

START_S = 15.0                       # beyond --max-op-s: the worker's start and its wait for the autopilot


def _item_fields(op: str) -> list:
    """The mission's items as MAVSDK's MissionItem takes them (its fields in order)."""
    if op == "params":
        return []
    return [[i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3, i.param4, i.x, i.y,
             i.z, i.mission_type] for i in mission_items(int(op[len("mission"):]))]


def _last_line(path: Path) -> str:
    lines = [x for x in path.read_text(errors="replace").splitlines() if x.strip()]
    return lines[-1][:160] if lines else "nothing logged"


def run_mavsdk(gcs: GroundStation, op: str, max_op_s: float, out: Path) -> list[dict]:
    """One operation by MAVSDK itself; its outcome rows. Killed, and ``capped``, past ``max_op_s`` + START_S."""
    log, result = out / f"{MAVSDK_LIB}.log", out / f"{MAVSDK_LIB}-{op}.json"
    result.unlink(missing_ok=True)
    url = f"udpout://{gcs.dest[0]}:{gcs.dest[1]}"
    cmd = [sys.executable, "-m", __package__ + ".mavsdk_worker", url, op, str(N_PARAMS), json.dumps(_item_fields(op)),
           str(result)]
    with open(log, "a") as f:
        f.write(f"---- {op}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
        t0 = gcs.clock()
        try:
            while proc.poll() is None and gcs.clock() - t0 < max_op_s + START_S:
                gcs.idle(0.2)
        finally:
            capped = proc.poll() is None
            if capped:            # past the bound, or the bench is stopping (Ctrl-C): the worker goes too
                proc.kill()
                proc.wait()
    if capped:
        return [{"op": op, "outcome": "capped", "seconds": gcs.clock() - t0, "retries": None,
                 "why": f"capped at {max_op_s + START_S:.0f} s"}]
    if result.is_file():
        return json.loads(result.read_text())
    return [{"op": op, "outcome": "gave_up", "seconds": 0.0, "retries": None,
             "why": f"MAVSDK exited {proc.returncode}: {_last_line(log)} ({log})"}]
