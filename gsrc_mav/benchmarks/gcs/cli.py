"""``gsrc-mav bench gcs``: its flags, the links run ``--jobs`` at a time, the table or the JSON document."""

from __future__ import annotations

import argparse
import json
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path

from .links import EDGE, LINKS, OPS, P0, LinkSpec, link_spec
from .profiles import MAVSDK_LIB, PROFILES


def _names(choices) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in names if x not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(choices)}, got {text!r}")
        return names
    return parse


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--presets", type=_names(tuple(LINKS)), default=tuple(LINKS), metavar="NAME[,NAME...]",
                   help=f"links, side by side: {', '.join(LINKS)} (sik-a2g-*: SiK with the A2G channel on its air "
                        f"packets, the UAV at p_0 = ({P0[0]:g}, {P0[1]:g}, {P0[2]:g}) m or at "
                        f"({EDGE[0]:g}, {EDGE[1]:g}, {EDGE[2]:g}) m; default all)")
    p.add_argument("--ops", type=_names(OPS), default=None, metavar="OP[,OP...]",
                   help=f"operations: {', '.join(OPS)} (missionN: an N-item upload, then its download; default all, "
                        "--quick: params,mission50,commands)")
    p.add_argument("--profiles", type=_names(tuple(PROFILES)), default=tuple(PROFILES), metavar="NAME[,NAME...]",
                   help="the ground stations' timeouts and retries: qgc, mavsdk (default both)")
    p.add_argument("--peers", type=_names(("pymavlink", "mavsdk")), default=("pymavlink",),
                   metavar="pymavlink[,mavsdk]",
                   help="pymavlink: the profiles (QGC's and MAVSDK's timeouts and retries); mavsdk: MAVSDK itself "
                        "too (Param.get_all_params, MissionRaw upload and download; the mavsdk-lib column; needs "
                        "the mavsdk package)")
    p.add_argument("--trials", type=int, default=None, help="trials per operation and profile (default 3; --quick 1)")
    p.add_argument("--commands", type=int, default=None, help="command round trips per trial (default 20; --quick 5)")
    p.add_argument("--max-op-s", type=float, default=60.0,
                   help="the bench's bound on one operation, wall s: past it the operation is 'capped' (default 60)")
    p.add_argument("--quick", action="store_true", help="one trial, 50 items only, 5 commands (for CI)")
    p.add_argument("--param-rate", type=float, default=200.0, metavar="N",
                   help="the vehicle's PARAM_VALUE stream, per s (default 200, the stub's; ArduPilot's own budget, "
                        "30 %% of a 57 600 baud link, is ~47)")
    p.add_argument("--jobs", type=int, default=1,
                   help="links measured at once, each with its own vehicle and proxy (default 1)")
    p.add_argument("--seed", type=int, default=1, help="the proxy's seed (the radio's draws)")
    p.add_argument("--out", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ...cli.commands.common import print_json
    from ...cli.main import CliError
    from .table import table

    trials = args.trials if args.trials is not None else (1 if args.quick else 3)
    commands = args.commands if args.commands is not None else (5 if args.quick else 20)
    ops = args.ops or (("params", "mission50", "commands") if args.quick else OPS)
    if not 1 <= trials <= 100 or not 1 <= commands <= 1000 or not 0 < args.max_op_s <= 3600 \
            or not 1 <= args.param_rate <= 10_000 or not 1 <= args.jobs <= 8:
        raise CliError("--trials in [1, 100], --commands in [1, 1000], --max-op-s in (0, 3600], --param-rate in "
                       "[1, 10000], --jobs in [1, 8]")
    specs = [link_spec(name) for name in args.presets]
    profiles = tuple(args.profiles) if "pymavlink" in args.peers else ()
    if "mavsdk" in args.peers:
        import importlib.util

        if importlib.util.find_spec("mavsdk") is None:
            raise CliError("--peers mavsdk needs the mavsdk package (pip install mavsdk)")
        profiles += (MAVSDK_LIB,)
    args.profiles = profiles
    err = Console(stderr=True)

    def progress(link, op, profile, trial):
        err.print(f"bench gcs: {link} {op} {profile} trial {trial + 1}/{trials}", highlight=False)

    doc = {"scenario": "realistic", "autopilot": "ardupilot", "peers": list(args.peers), "trials": trials,
           "commands": commands, "max_op_s": args.max_op_s, "seed": args.seed, "param_rate": args.param_rate,
           "jobs": args.jobs,
           "profiles": {k: vars(PROFILES[k]) if k in PROFILES else "MAVSDK's own" for k in args.profiles},
           "links": {}}
    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, interrupt)      # a SIGTERM (timeout, kill) stops it as Ctrl-C does
    try:
        _run_links(args, specs, ops, trials, commands, progress, doc)
    except KeyboardInterrupt:        # every process was stopped on the way out (harness.processes)
        err.print("bench gcs: interrupted; every process it started is stopped", highlight=False)
        return 130
    finally:
        signal.signal(signal.SIGTERM, before)
    ok = all(r["accounts_add_up"] is not False and r["gcs_counts_agree"] is not False for r in doc["links"].values())
    if args.json:
        print_json(doc)
    else:
        for line in table(doc):
            print(line)
    return 0 if ok else 1


def _run_links(args, specs, ops, trials, commands, progress, doc) -> None:
    """Each link in a thread of its own, ``--jobs`` at once (their processes and ports are their own; the threads
    wait on sockets). Ctrl-C stops them all: each unwinds at its next socket wait and stops its processes."""
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    from .measure import run_link
    from .socket_gcs import STOP

    with tempfile.TemporaryDirectory(prefix="gsrc-gcs-") as tmp:
        root = Path(args.out) if args.out else Path(tmp)

        def one(spec: LinkSpec) -> dict:
            d = root / spec.name
            d.mkdir(parents=True, exist_ok=True)
            r = run_link(spec, d, ops, args.profiles, trials, commands, args.max_op_s, args.seed, args.param_rate,
                         progress)
            if args.out:        # each link's result as it comes: a long run stopped early keeps what it measured
                (d / "result.json").write_text(json.dumps(r, indent=1))
            return r

        STOP.clear()
        pool = ThreadPoolExecutor(max_workers=args.jobs)
        futures = {spec.name: pool.submit(one, spec) for spec in specs}
        try:
            pending = set(futures.values())
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_EXCEPTION)
                for f in done:
                    f.result()            # a link's error ends the run (the others are stopped below)
        except BaseException:
            STOP.set()
            for f in futures.values():
                f.cancel()
            raise
        finally:
            pool.shutdown(wait=True)
        for name, f in futures.items():     # in the order asked for, whichever finished first
            doc["links"][name] = f.result()
