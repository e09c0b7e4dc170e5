"""``gsrc-mav vehicle``: the MAVLink vehicle stub (sysid 1, compid 1; a fleet's: --sysid S, --count K in one
process) running the scheme's receiver queue."""

from __future__ import annotations

import argparse
import sys

from .common import (
    add_epoch_arg,
    add_out_arg,
    add_scenario_args,
    add_scheme_arg,
    add_signing_key_arg,
    add_vehicles_arg,
    nonneg_float,
    on_stop_signals,
    out_dir,
    positive_float,
    positive_int,
    scenario_from_args,
    signal_exit_code,
    signing_key,
)


def home_triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (degrees, degrees, m AMSL), got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= alt <= 10000):
        raise argparse.ArgumentTypeError(f"expected -90<=LAT<=90, -180<=LON<=180, -1000<=ALT<=10000, got {text!r}")
    return lat, lon, alt


def register(sub) -> None:
    p = sub.add_parser("vehicle", help="the MAVLink vehicle stub (receiver queue + kinematics)",
                       description="A MAVLink vehicle (sysid 1, compid 1): HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED, "
                                   "COMMAND_ACK; executes velocity setpoints through the scheme's receiver queue on "
                                   "the shared clock.")
    add_scenario_args(p)
    add_scheme_arg(p, "scheme whose receiver queue runs here")
    p.add_argument("--listen", action="append", default=None, metavar="udpin:HOST:PORT",
                   help="where the vehicle listens (default udpin:127.0.0.1:14560); it replies to whichever peer "
                        "sent to it last. With --count K: once (the K vehicles on PORT..PORT+K-1) or K times")
    p.add_argument("--sysid", type=positive_int, default=1, metavar="S",
                   help="system id of the (first) vehicle; vehicle S of the scenario's fleet (default 1)")
    p.add_argument("--count", type=positive_int, default=None, metavar="K",
                   help="host K vehicles in this process, system ids S..S+K-1, each its own endpoint, one loop "
                        "(as ArduPilot's SITL runs instances; default: one per --listen)")
    add_vehicles_arg(p, "the fleet the vehicles belong to")
    add_epoch_arg(p, "the BS's SYSTEM_TIME announcement, else the first C&C, assuming it arrived without delay")
    add_out_arg(p, "write track.jsonl and vehicle.json here (a fleet: track-S.jsonl and vehicle-S.json each)")
    p.add_argument("--track", default=None, metavar="FILE", help="the track file of one vehicle (default: "
                   "DIR/track.jsonl)")
    p.add_argument("--failsafe-timeout", type=nonneg_float, default=3.0, metavar="S",
                   help="hold position after S wall seconds without a setpoint (ArduPilot GUID_TIMEOUT; 0 = off)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="mode numbering and HEARTBEAT.autopilot to pose as")
    p.add_argument("--position-hz", type=nonneg_float, default=4.0,
                   help="steady LOCAL_POSITION_NED rate in wall Hz, besides every TTI end (default 4)")
    p.add_argument("--home", type=home_triple, default=None, metavar="LAT,LON,ALT",
                   help="geodetic position of the paper frame's origin (the BS) for GLOBAL_POSITION_INT and "
                        "HOME_POSITION (default: PX4 SITL's 47.397742,8.545594,488)")
    from ...model.queues import QUEUES

    p.add_argument("--queue", choices=tuple(QUEUES), default=None,
                   help="override the scheme's receiver queue; 'hold' is a plain autopilot's: the newest setpoint "
                        "holds until replaced (use it behind 'gsrc-mav proxy --egress-queue')")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="serve this parameter set instead of the generated one: NAME VALUE per line (ArduPilot "
                        ".parm, MAVProxy's param save; # comments; QGC's tab-separated .params lines too); the "
                        "stub's own settings it lacks are added")
    p.add_argument("--param-rate", type=positive_float, default=200.0, metavar="N",
                   help="PARAM_VALUE per wall second while a parameter list streams, 5 at a tick (default 200)")
    p.add_argument("--mission-timeout", type=positive_float, default=8.0, metavar="S",
                   help="cancel a mission upload after S wall seconds without an item (ArduPilot: 8); the item is "
                        "re-requested every S/8 s (ArduPilot: 1)")
    add_signing_key_arg(p, "require MAVLink 2 signed commands with this key (32 raw bytes, 64 hex digits or a "
                           "passphrase as for MAVProxy's 'signing key'); unsigned or wrongly signed ones are "
                           "rejected and counted")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from vehicle_sim.params import ParamFileError
    from vehicle_sim.runtime import Vehicle, VehicleConfig, run_vehicles
    from vehicle_sim.telemetry import Home

    from ...mavlink.endpoint import EndpointError, parse_device
    from ...records import vehicle_file
    from ..main import CliError

    sc = scenario_from_args(args)
    scheme = sc.scheme(args.scheme)
    if args.queue is not None:
        scheme = dataclasses.replace(scheme, queue=args.queue)
    key = signing_key(args)
    out = out_dir(args)
    listens = args.listen or ["udpin:127.0.0.1:14560"]
    count = args.count or len(listens)
    if len(listens) not in (1, count):
        raise CliError(f"--listen: give it once or --count ({count}) times, not {len(listens)}")
    if len(listens) == 1 and count > 1:
        try:
            kind, host, port = parse_device(listens[0])
        except EndpointError as e:
            raise CliError(f"--listen: {e}") from None
        listens = [f"{kind}:{host}:{port + k}" for k in range(count)]
    if args.track is not None and count > 1:
        raise CliError("--track: one vehicle's; with --count the tracks go to --out DIR")
    n = sc.fleet.vehicles
    sysids = range(args.sysid, args.sysid + count)
    if sysids[-1] > n:
        raise CliError(f"--sysid/--count: system ids {sysids[0]}..{sysids[-1]} outside the scenario's fleet "
                       f"1..{n} (give --vehicles N)")
    vehicles = []

    def config(sysid, listen):
        track = args.track or (str(out / vehicle_file("track.jsonl", sysid, n)) if out else None)
        return VehicleConfig(listen=listen, sysid=sysid, epoch=args.epoch, track=track,
                             summary=str(out / vehicle_file("vehicle.json", sysid, n)) if out else None,
                             failsafe_timeout=args.failsafe_timeout or None, autopilot=args.autopilot,
                             position_hz=args.position_hz, home=Home(*args.home) if args.home else Home(),
                             signing_key=key, params_file=args.params, param_rate=args.param_rate,
                             mission_retry=args.mission_timeout / 8, mission_timeout=args.mission_timeout)
    try:
        for sysid, listen in zip(sysids, listens):
            cfg = config(sysid, listen)
            try:
                vehicles.append(Vehicle(sc, scheme, cfg))
            except EndpointError as e:
                raise CliError(f"--listen: {e}") from None
            except ParamFileError as e:
                raise CliError(f"--params: {e}") from None
            except OSError as e:
                raise CliError(f"--track: cannot write {cfg.track}: {e.strerror}") from None
    except CliError:
        for v in vehicles:
            v.endpoint.close()
        raise

    def stop(name):
        for v in vehicles:
            v.stopped_by = v.stopped_by or name
            v.stop_requested = True

    on_stop_signals(stop)
    where = listens[0] if count == 1 else f"{listens[0]} .. {listens[-1]}"
    ids = f"sysid {sysids[0]}" if count == 1 else f"{count} stubs sysid {sysids[0]}..{sysids[-1]}"
    print(f"gsrc-mav vehicle: {args.autopilot} {'stub ' if count == 1 else ''}{ids} on {where}, scheme "
          f"{args.scheme} ({scheme.queue} queue){', signed commands only' if key else ''}", file=sys.stderr,
          flush=True)
    run_vehicles(vehicles)
    return signal_exit_code(vehicles[0].stopped_by)
