"""``gsrc-mav bs``: the ground station streaming the scheme's C&C to a vehicle (through the link proxy)."""

from __future__ import annotations

import argparse
import sys

from ...mavlink.clock import EPOCH_MARGIN
from .common import (
    add_epoch_arg,
    add_out_arg,
    add_scenario_args,
    add_scheme_arg,
    add_seed_arg,
    add_signing_key_arg,
    epoch_float,
    nonneg_float,
    on_stop_signals,
    out_dir,
    scenario_from_args,
    signal_exit_code,
    signing_key,
)


def register(sub) -> None:
    p = sub.add_parser("bs", help="the ground station: arm, GUIDED, then one C&C per TTI",
                       description="Wait for the vehicle's HEARTBEAT, set GUIDED and arm (COMMAND_LONG, waiting for "
                                   "COMMAND_ACK), then send m_i as SET_POSITION_TARGET_LOCAL_NED at every TTI start "
                                   "on the shared clock; stop after N_TTI.")
    add_scenario_args(p)
    add_scheme_arg(p, "scheme whose generator runs here")
    p.add_argument("--connect", default="udpout:127.0.0.1:14550", metavar="udpout:HOST:PORT",
                   help="the link proxy's GCS side (or the vehicle itself for an ideal link)")
    add_epoch_arg(p, "the BS fixes it once its handshake is done, --epoch-margin later; announced as SYSTEM_TIME "
                     "either way")
    p.add_argument("--epoch-margin", type=nonneg_float, default=EPOCH_MARGIN, metavar="S",
                   help=f"wall seconds from the handshake's end to t = 0 without --epoch (default {EPOCH_MARGIN:g})")
    p.add_argument("--epoch-not-before", type=epoch_float, default=None, metavar="UNIX_SECONDS",
                   help="without --epoch: t = 0 no earlier than this")
    p.add_argument("--handshake-delay", type=nonneg_float, default=0.0, help=argparse.SUPPRESS)   # tests only
    add_seed_arg(p, "accepted for symmetry with the other processes; the built-in generators are deterministic")
    add_out_arg(p, "write bs.jsonl (one line per command) and bs.json")
    p.add_argument("--checkpoint", default=None, metavar="FILE", help="DQN weights for a dqn-generator scheme")
    p.add_argument("--handshake-timeout", type=nonneg_float, default=15.0, metavar="S",
                   help="wall seconds to wait for HEARTBEAT and the ACKs (default 15)")
    p.add_argument("--uplink-wait", type=nonneg_float, default=0.002, metavar="S",
                   help="wall seconds past t_{i-1} to wait for an unstamped report of p_{i-1} (an autopilot's "
                        "LOCAL_POSITION_NED; default 0.002)")
    p.add_argument("--position-wait", type=nonneg_float, default=None, metavar="S",
                   help="emulated seconds past t_{i-1} to wait for the vehicle's stamped report covering t_{i-1} "
                        "(default: until the earliest release of the command's first repetition, less "
                        "--release-margin)")
    p.add_argument("--release-margin", type=nonneg_float, default=0.001, metavar="S",
                   help="wall seconds the default --position-wait keeps before that release (default 0.001)")
    p.add_argument("--rearm", action="store_true",
                   help="if the vehicle is seen disarmed or out of GUIDED/OFFBOARD mid-stream (a reboot), send the "
                        "set-mode and arm commands again (at most every 0.5 s; counted in bs.json as rearms)")
    add_signing_key_arg(p, "sign every frame with this MAVLink 2 key (32 raw bytes, 64 hex digits or a passphrase), "
                           "for a vehicle run with --signing-key")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ...mavlink.endpoint import EndpointError
    from ...station import BsConfig, GroundStation
    from ..main import CliError

    sc = scenario_from_args(args)
    scheme = sc.scheme(args.scheme)
    out_dir(args)
    from ...mavlink.signing import Signing

    key = signing_key(args)
    signing = Signing(key, require=False) if key is not None else None
    cfg = BsConfig(connect=args.connect, epoch=args.epoch, out=args.out, handshake_timeout=args.handshake_timeout,
                   uplink_wait=args.uplink_wait, position_wait=args.position_wait,
                   release_margin=args.release_margin, rearm=args.rearm, epoch_margin=args.epoch_margin,
                   epoch_not_before=args.epoch_not_before, handshake_delay=args.handshake_delay)
    kwargs = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    try:
        bs = GroundStation(sc, scheme, cfg, kwargs)
    except EndpointError as e:
        raise CliError(f"--connect: {e}") from None
    except ValueError as e:
        raise CliError(str(e)) from None
    if signing is not None:
        signing.attach(bs.endpoint)     # the GCS signs what it sends and reads telemetry signed or not

    def stop(name):
        bs.stopped_by = bs.stopped_by or name
        bs.stop_requested = True

    on_stop_signals(stop)
    def on_epoch(epoch):
        # The launcher reads t = 0 from this line (gsrc_mav/cli/launcher.py: BS_EPOCH_LINE).
        print(f"gsrc-mav bs: epoch {epoch!r} ({bs.epoch_source}), handshake {bs.handshake_s:.2f} s",
              file=sys.stderr, flush=True)

    summary = bs.run(on_epoch)
    if summary["partial"]:
        print(f"gsrc-mav bs: stopped by {summary['stopped_by']} after {summary['commands_sent']} commands",
              file=sys.stderr)
        return signal_exit_code(summary["stopped_by"])
    if summary["error"]:
        print(f"gsrc-mav bs: error: {summary['error']}", file=sys.stderr)
        return 1
    print(f"gsrc-mav bs: sent {summary['commands_sent']} commands, handshake {summary['handshake_s']:.2f} s, "
          f"send late p50 {summary['send_late_us_p50']:.0f} us p99 {summary['send_late_us_p99']:.0f} us wall",
          file=sys.stderr)
    return 0 if summary["complete"] else 1
