"""``gsrc-mav proxy``: the link emulator between a GCS side and a vehicle side (docs/design.md §4)."""

from __future__ import annotations

import argparse
import sys

from .common import (
    add_epoch_arg,
    add_radio_arg,
    add_scenario_args,
    add_scheme_arg,
    add_seed_arg,
    add_signing_key_arg,
    add_vehicles_arg,
    fleet_refusal,
    nonneg_float,
    positive_float,
    positive_int,
    scenario_from_args,
    signal_exit_code,
    signing_key,
)


def register(sub) -> None:
    p = sub.add_parser("proxy", help="the link emulator: C&C frames through the A2G channel and Alg. 3",
                       description="Forward MAVLink between a GCS side and a vehicle side; C&C frames go through "
                                   "the proactive repetition scheme and the A2G channel and are released at their "
                                   "emulated arrival time, unchanged. Everything else passes at once.")
    add_scenario_args(p)
    add_radio_arg(p)
    add_scheme_arg(p, "scheme whose link (k_max) applies, e.g. tucf, gsrc", default=None)
    p.add_argument("--gcs", default="udpin:127.0.0.1:14550", metavar="CONN",
                   help="GCS side, a pymavlink connection string (default udpin:127.0.0.1:14550)")
    p.add_argument("--vehicle", action="append", default=None, metavar="CONN",
                   help="vehicle side, a pymavlink connection string (default udpout:127.0.0.1:14560); a fleet "
                        "(--vehicles N): one per vehicle, system ids 1..N in order")
    add_vehicles_arg(p, "the vehicles (system ids 1..N), a vehicle side and a link each")
    add_seed_arg(p, "seed of the channel draws")
    add_epoch_arg(p, "the BS's SYSTEM_TIME announcement, else the first C&C, wall_now - time_boot_ms/1000")
    p.add_argument("--trace", metavar="FILE.jsonl", help="per-command link trace")
    p.add_argument("--summary", metavar="FILE.json", help="summary written at exit")
    p.add_argument("--tlog-dir", metavar="DIR", help="write proxy-gcs.tlog and proxy-vehicle.tlog here")
    p.add_argument("--cc-types", default="SET_POSITION_TARGET_LOCAL_NED,SET_POSITION_TARGET_GLOBAL_INT",
                   help="comma list of message names that go through the emulated link")
    p.add_argument("--radio-status-hz", type=nonneg_float, default=1.0, help="RADIO_STATUS rate (0: off)")
    p.add_argument("--max-inflight", type=positive_int, default=1024,
                   help="C&C frames in the link at once; more are dropped and counted (default 1024)")
    p.add_argument("--spin-us", type=nonneg_float, default=300.0,
                   help="stop sleeping this many wall µs before a release and poll (default 300)")
    p.add_argument("--duration", type=positive_float, default=None, help="stop cleanly after this many wall s")
    p.add_argument("--stop-after", type=positive_int, default=None, metavar="N",
                   help="stop cleanly once N C&C frames are delivered or lost, after --linger s more")
    p.add_argument("--linger", type=nonneg_float, default=0.5, help="see --stop-after (default 0.5 s)")
    p.add_argument("--egress-queue", choices=("vaqom", "latest"), default=None,
                   help="run this receiver queue at the vehicle-side egress, for an autopilot without one: it gets "
                        "the head command's velocity as fresh setpoints at every re-rank and --egress-refresh-hz")
    p.add_argument("--egress-refresh-hz", type=positive_float, default=4.0,
                   help="with --egress-queue: resend the head's velocity this often, wall Hz (default 4)")
    add_signing_key_arg(p, "with --egress-queue: sign the egress queue's own setpoints with this MAVLink 2 key "
                           "(frames from the GCS are forwarded unchanged, signed or not)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout at exit")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..main import CliError
    from .common import print_json

    sc = scenario_from_args(args)
    sc.scheme(args.scheme)          # a ScenarioError naming the scheme if unknown
    from ...model.trajectories import build_trajectory

    build_trajectory(sc)            # the waypoint file too: a scenario is valid for every process or for none
    from emulator import frames
    from emulator.proxy import ProxyConfig, run_proxy
    from gsrc_mav.mavlink.endpoint import EndpointError

    cc_types = tuple(t.strip().upper() for t in args.cc_types.split(",") if t.strip())
    if not cc_types:
        raise CliError("--cc-types: give at least one message name")
    for name in cc_types:
        try:
            msgid = frames.msgid_of(name)
        except ValueError as e:
            raise CliError(f"--cc-types: {e}") from None
        if not any(f == "time_boot_ms" for f in frames.dialect.mavlink_map[msgid].fieldnames):
            raise CliError(f"--cc-types: {name} has no time_boot_ms field to carry the generation time")
    if args.signing_key is not None and args.egress_queue is None:
        raise CliError("--signing-key: the proxy signs only its egress queue's setpoints; give --egress-queue "
                       "(signed GCS frames cross the proxy unchanged without a key)")
    if sc.radio.enabled and args.egress_queue is not None:
        raise CliError("--egress-queue: not with a radio (the egress queue would sit behind it); use one of them")
    refusal = fleet_refusal(sc)
    if refusal is not None:
        raise CliError(refusal)
    n = sc.fleet.vehicles
    urls = tuple(args.vehicle or ["udpout:127.0.0.1:14560"])
    if len(urls) != n:
        raise CliError(f"--vehicle: {n} vehicles need {n} --vehicle endpoints (system ids 1..{n} in order), "
                       f"got {len(urls)}")
    if n > 1 and args.egress_queue is not None:
        raise CliError("--egress-queue: it serves one vehicle; not with --vehicles > 1")
    key = signing_key(args)
    cfg = ProxyConfig(scenario=sc, scheme=args.scheme, gcs=args.gcs, vehicle=urls[0] if n == 1 else urls,
                      vehicles=tuple(range(1, n + 1)), seed=args.seed,
                      epoch=args.epoch, trace=args.trace, summary=args.summary, tlog_dir=args.tlog_dir,
                      cc_types=cc_types, radio_status_hz=args.radio_status_hz, max_inflight=args.max_inflight,
                      spin=args.spin_us * 1e-6, duration=args.duration, stop_after=args.stop_after,
                      linger=args.linger, egress_queue=args.egress_queue,
                      egress_refresh_hz=args.egress_refresh_hz, signing_key=key)

    def ready(proxy):
        def where(ep):
            addr = ep.local_address
            return f"{ep.device}" + (f" (bound {addr[0]}:{addr[1]})" if addr and ep.server else "")

        vehicles = where(proxy.vehicle) if n == 1 else f"{n} sides ({where(proxy.vehicle)}, ...)"
        print(f"gsrc-mav proxy: ready gcs={where(proxy.gcs)} vehicle={vehicles} "
              f"scheme={args.scheme} k_max={proxy.k_max} t_rep={proxy.t_rep:g} "
              f"time_scale={sc.emulation.time_scale:g}"
              + (f" egress_queue={args.egress_queue}" if args.egress_queue else ""), file=sys.stderr, flush=True)

    try:
        summary = run_proxy(cfg, ready=ready)
    except EndpointError as e:
        raise CliError(str(e)) from None
    if args.json:
        print_json(summary)
    return signal_exit_code(summary["stopped_by"]) if summary["partial"] else 0
