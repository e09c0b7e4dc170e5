"""``gsrc-mav up``: BS, link proxy and vehicle as three processes on loopback, with a live dashboard."""

from __future__ import annotations

import argparse
import signal
import sys

from .common import (
    add_out_arg,
    add_radio_arg,
    add_scenario_args,
    add_scheme_arg,
    add_seed_arg,
    add_vehicles_arg,
    fleet_refusal,
    nonneg_float,
    positive_int,
    print_json,
    scenario_from_args,
    scenario_overrides,
)

EXIT_ON_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}


def register(sub) -> None:
    p = sub.add_parser("up", help="one emulated run over real sockets: vehicle, proxy, BS, and a dashboard",
                       description="Start the vehicle stub, the link proxy and the BS on free loopback ports with "
                                   "one shared epoch (fixed by the BS after its handshake), show a live dashboard "
                                   "(a TTY without --headless), stop them at the end, and leave a run directory: "
                                   "scenario.yaml, trace.jsonl, track.jsonl, summary.json, *.tlog, per-process logs. "
                                   "Ctrl-C stops all three and writes the summary marked partial.")
    add_scenario_args(p)
    add_radio_arg(p)
    add_vehicles_arg(p, "N vehicle stubs, system ids 1..N, each its own port, trajectory, link and C&C stream")
    p.add_argument("--per-process", type=positive_int, default=1, metavar="K",
                   help="with --vehicles: host K vehicles in each vehicle process (gsrc-mav vehicle --count; "
                        "default 1, a process each)")
    add_scheme_arg(p, "tucf, vaqom, deeppro, gsrc, or one of the scenario's schemes")
    add_seed_arg(p, "seed of the proxy's channel draws")
    add_out_arg(p, "run directory (default runs/<UTC>-<scheme>-s<seed>)")
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="DQN weights for a dqn scheme (default: the shipped checkpoint)")
    p.add_argument("--headless", action="store_true", help="no live dashboard; a summary table at the end")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.add_argument("--lead", type=nonneg_float, default=0.0, metavar="S",
                   help="t = 0 no earlier than this many wall seconds after launch (default 0: the BS fixes t = 0 "
                        "once its handshake is done, however long the children take to start)")
    p.add_argument("--failsafe-timeout", type=nonneg_float, default=3.0, metavar="S",
                   help="the vehicle's hold-position failsafe, wall seconds without a setpoint (0: off)")
    p.set_defaults(run=run)


def radio_refusal(sc) -> str | None:
    """Why the scenario's radio cannot carry this run at its time scale (docs/radio.md, "Time"), or None: the run's
    C&C frame and HEARTBEAT as the BS packs them, the BS's wait for the vehicle's HEARTBEAT."""
    if not sc.radio.enabled:
        return None
    from ...mavlink.frames import cc_message, mavlink2
    from ...model.radio.timing import carry_error
    from ...station import BsConfig

    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    cc = len(cc_message((0.0, 0.0, 0.0), 0).pack(mav))
    hb = len(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))
    return carry_error(sc.radio, sc.emulation.time_scale, sc.timing.tti, cc, hb, BsConfig.handshake_timeout,
                       sc.fleet.vehicles)


def run(args: argparse.Namespace) -> int:
    from ..launcher import Launcher, LaunchError, UpConfig
    from ..main import CliError

    sc = scenario_from_args(args)
    sc.scheme(args.scheme)      # an unknown scheme: one line, before anything starts
    refusal = fleet_refusal(sc) or radio_refusal(sc)
    if refusal is None and args.checkpoint:
        from ...rl.checkpoint import socket_refusal

        refusal = socket_refusal(args.checkpoint)
    if refusal is not None:
        raise CliError(refusal)
    cfg = UpConfig(scenario_arg=args.scenario, overrides=tuple(scenario_overrides(args)), scheme=args.scheme,
                   seed=args.seed, out=args.out, checkpoint=args.checkpoint, lead=args.lead,
                   failsafe_timeout=args.failsafe_timeout, per_process=args.per_process)
    launcher = Launcher(sc, cfg)

    def stop(signum, _frame):
        launcher.request_stop(signum)

    old = {s: signal.signal(s, stop) for s in EXIT_ON_SIGNAL}
    live = not args.headless and not args.json and sys.stdout.isatty()
    try:
        summary = _run_live(launcher) if live else launcher.run()
    except LaunchError as e:
        raise CliError(str(e)) from None
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if args.json:
        print_json(summary)
    else:
        from rich.console import Console

        Console().print(summary_table(summary))
    if summary["error"]:
        print(f"gsrc-mav up: error: {summary['error']} (logs in {summary['run_dir']})", file=sys.stderr)
        return 1
    if launcher.stop_signal is not None:
        return EXIT_ON_SIGNAL.get(launcher.stop_signal, 1)
    return 0


def _run_live(launcher) -> dict:
    from rich.console import Console
    from rich.live import Live

    from ..dashboard import RunFeed, dashboard

    feed = None
    # Refreshed from the launcher's own loop (every 50 ms), not from rich's thread: the launcher forks children.
    with Live(console=Console(), auto_refresh=False, transient=False) as live:
        def tick(state):
            nonlocal feed
            if feed is None:
                feed = RunFeed(state)
            feed.update()
            live.update(dashboard(feed), refresh=True)

        try:
            return launcher.run(on_tick=tick)
        finally:
            if feed is not None:
                feed.close()


def summary_table(s: dict):
    from rich.table import Table

    def num(x, spec):
        return "—" if x is None else format(x, spec)

    rel, rel_w, link = s["release_error_us"], s["release_error_wall_us"], s["link"]
    t = Table(title=f"gsrc-mav up: {s['scheme']} seed {s['seed']}" + (" (partial)" if s["partial"] else ""),
              show_header=False)
    t.add_column("field")
    t.add_column("value", justify="right", overflow="fold")
    if s.get("valid", True):
        t.add_row("MSE (Eq. 9)", num(s["mse"], ".2f") + " m²")
    else:
        t.add_row("MSE (Eq. 9)", "none: the run failed" if s["error"] else "none: no command was sent")
    t.add_row("commands sent / delivered / lost", f"{s['commands_sent']} / {s['commands_delivered']} / "
                                                  f"{s['commands_lost']}")
    t.add_row("loss rate", num(s["loss_rate"], ".4f"))
    t.add_row("avg transmissions", num(s["avg_transmissions"], ".3f"))
    t.add_row("release error p50 / p99 (emulated µs)", f"{num(rel['p50'], '.2f')} / {num(rel['p99'], '.2f')}")
    t.add_row("release error p50 / p99 (wall µs)", f"{num(rel_w['p50'], '.0f')} / {num(rel_w['p99'], '.0f')}")
    t.add_row("link: repetitions, queue drops, malformed",
              f"{link.get('repetitions')}, {link.get('queue_drops')}, "
              f"{(link.get('malformed_dropped_gcs') or 0) + (link.get('malformed_dropped_vehicle') or 0)}")
    t.add_row("run directory", s["run_dir"])
    return t
