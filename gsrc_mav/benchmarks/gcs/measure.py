"""One link measured: a fresh vehicle and proxy with that radio in front of it, every operation run by each
profile (and by MAVSDK itself), then the proxy's radio accounts checked against what the station counted."""

from __future__ import annotations

import signal
from dataclasses import dataclass
from pathlib import Path

from ...mavlink.frames import mavlink2 as m
from ..harness import bound_port, free_port, processes, read_json, start_proxy, start_vehicle
from .bound import bounds, one_way_rate
from .links import OPS, LinkSpec
from .mavsdk_peer import run_mavsdk
from .profiles import MAVSDK_LIB, PROFILES, Profile
from .socket_gcs import GroundStation
from .transfers import CommandRoundTrip, MissionDownload, MissionUpload, ParamDownload, Transfer, mission_items
from .vehicle import N_PARAMS, UPLOAD_ABORT_S, VEHICLE


@dataclass
class Outcome:
    outcome: str                         # done, gave_up, capped; short: a download after a failed upload
    seconds: float
    retries: int
    why: str | None = None
    rtt: float | None = None

    def as_dict(self) -> dict:
        return {k: v for k, v in vars(self).items() if v is not None}


def _outcome(tr: Transfer, seconds: float) -> Outcome:
    kind = "done" if tr.done else "gave_up" if tr.failed is not None else "capped"
    return Outcome(kind, seconds, tr.retries, tr.failed if kind == "gave_up" else None if tr.done else
                   f"capped at {seconds:.0f} s", getattr(tr, "rtt", None))


def run_link(spec: LinkSpec, out: Path, ops=OPS, profiles=tuple(PROFILES), trials: int = 3, commands: int = 20,
             max_op_s: float = 60.0, seed: int = 1, param_rate: float = 200.0, progress=None) -> dict:
    """Every operation of ``ops``, ``trials`` times per profile, through one fresh vehicle and proxy; the outcomes,
    the radio's accounts and whether they add up."""
    rate = one_way_rate(spec.radio)
    # between operations, long enough for a full air queue to empty: what is left of one is not the next one's
    drain_s = 0.5 if rate is None else 0.5 + max(spec.radio.gcs.buffer_bytes, spec.radio.vehicle.buffer_bytes) / rate
    stream_s = 1.1 * N_PARAMS / param_rate            # the stub's PARAM_VALUE stream, start to end
    sets = [x for o in spec.overrides for x in ("--set", o)]
    common = ("--scenario", "realistic", *sets)
    results: dict[str, dict] = {}
    with processes() as procs:
        vport = free_port()
        veh = start_vehicle(out, vport, *common, "--autopilot", "ardupilot", "--failsafe-timeout", "0",
                            "--param-rate", f"{param_rate:g}")
        procs.append(veh)
        proxy = start_proxy(out, "udpin:127.0.0.1:0", f"udpout:127.0.0.1:{vport}", *common, "--seed", str(seed))
        procs.append(proxy)
        gcs = GroundStation(("127.0.0.1", bound_port(proxy)))
        try:
            gcs.idle(1.5)                       # the proxy learns this GCS; the first telemetry comes through
            for op in ops:
                for name in profiles:
                    if name == MAVSDK_LIB and op == "commands":
                        continue             # MAVSDK's Action has no plain COMMAND_LONG to time; pymavlink's is
                    rows = []
                    for trial in range(trials):
                        if progress is not None:
                            progress(spec.name, op, name, trial)
                        if name == MAVSDK_LIB:
                            got = run_mavsdk(gcs, op, max_op_s, out)
                            rows.extend(got)
                            ended_early = op == "params" and got[0]["outcome"] != "done"
                            failed_upload = op != "params" and got[0]["outcome"] != "done"
                            gcs.idle(drain_s + (stream_s if ended_early else 0.0)
                                     + (UPLOAD_ABORT_S if failed_upload else 0.0))   # as after _run_op's
                        else:
                            rows.extend(_run_op(gcs, op, PROFILES[name], commands, max_op_s, drain_s, stream_s))
                    results.setdefault(op, {})[name] = rows
            gcs.idle(drain_s)
            proxy.stop(signal.SIGTERM)
            gcs.drain()
            veh.stop(signal.SIGTERM)
        finally:
            gcs.close()
    px = read_json(out / "proxy.json") or {}
    radio = px.get("radio")
    if spec.radio.enabled and not radio:
        raise RuntimeError(f"{spec.name}: the proxy left no radio accounts ({out / 'proxy.stderr'})")
    return {"overrides": list(spec.overrides), "one_way_rate_Bps": rate, "ops": results,
            "bounds_s": bounds(rate, ops), "radio": radio, "gcs_sent": gcs.sent, "gcs_received": gcs.received,
            "radio_status_received": gcs.radio_frames,
            **accounts_check(radio, gcs.sent, gcs.received, other_peer=MAVSDK_LIB in profiles)}


def _run_op(gcs: GroundStation, op: str, prof: Profile, commands: int, max_op_s: float, drain_s: float,
            stream_s: float) -> list:
    """One trial of ``op``: its outcome rows (a mission: upload then download; commands: one row each)."""
    if op == "params":
        t0 = gcs.clock()
        tr = ParamDownload(prof)
        row = _outcome(tr, gcs.run(tr, max_op_s))
        if not tr.done:
            row.why = f"{row.why}, {len(tr.values)}/{tr.count} values"
        # the stub's stream runs on (5.3 s at 200/s) after a transfer that ended early: let it end, then the queues
        gcs.idle(max(0.0, t0 + stream_s - gcs.clock()) + drain_s)
        return [{"op": "params", **row.as_dict()}]
    if op.startswith("mission"):
        items = mission_items(int(op[len("mission"):]))
        up = MissionUpload(prof, items)
        r_up = _outcome(up, gcs.run(up, max_op_s))
        if not up.done:
            # The bench's own clean-up, not the profile's: the vehicle's upload may still run and would refuse the
            # download (DENIED). This GCS's MISSION_ACK cancels it if it gets through; ArduPilot's own abort, 8 s
            # after the last item it got, ends it in any case (a lossy radio can lose the cancel).
            gcs.send([m.MAVLink_mission_ack_message(*VEHICLE, m.MAV_MISSION_OPERATION_CANCELLED,
                                                    m.MAV_MISSION_TYPE_MISSION)])
            gcs.idle(UPLOAD_ABORT_S)
        gcs.idle(drain_s)
        down = MissionDownload(prof, items if up.done else None)
        r_down = _outcome(down, gcs.run(down, max_op_s))
        if down.done and not up.done:
            # after a failed upload the vehicle holds what it got of it (ArduPilot writes items as they come): the
            # download of that is no download of the N-item mission
            r_down.outcome, r_down.why = "short", f"{len(down.items)} of {len(items)} items: the upload failed"
        gcs.idle(drain_s)
        return [{"op": f"{op} up", **r_up.as_dict()}, {"op": f"{op} down", **r_down.as_dict()}]
    if op == "commands":
        rows = []
        for _ in range(commands):
            tr = CommandRoundTrip(prof)
            rows.append({"op": "command", **_outcome(tr, gcs.run(tr, max_op_s)).as_dict()})
            gcs.idle(0.1)
        return rows
    raise ValueError(op)


def accounts_check(radio: dict | None, sent: int, received: int, other_peer: bool = False) -> dict:
    """Whether the radio's accounts add up per direction, and agree with what this GCS sent and received (with
    another peer on the GCS side too, its frames are in the GCS side's offered: at least this GCS's, then)."""
    if not radio:
        return {"accounts_add_up": None, "gcs_counts_agree": None}
    add_up = all(a["offered"] == a["delivered"] + a["dropped_full"] + a["dropped_out"] + sum(a["lost"].values())
                 + a["pending"] for a in (radio["gcs"], radio["vehicle"]))
    offered = radio["gcs"]["offered"] + radio["gcs"]["malformed"]
    agree = (offered >= sent if other_peer else offered == sent) and radio["vehicle"]["delivered"] == received
    return {"accounts_add_up": add_up, "gcs_counts_agree": agree}
