"""A fleet through one proxy: the proxy's CPU per frame, forwarding rate, release error and memory for N vehicles.

Each N is one ``gsrc-mav up --vehicles N`` run of the same scenario (default ``realistic``, time_scale 1, so a
fleet of 64 keeps up on two cores), its vehicles hosted ``--per-process`` to a vehicle process (gsrc-mav vehicle
--count). Read from each run's proxy.json: the proxy's CPU seconds in its loop over the frames it moved both ways
(``cpu_s / frames``), the frames it forwarded per wall second, the C&C release error (wall µs) p50 / p99, and its peak
RSS, per vehicle. The runs go one after another in one invocation and are printed side by side with their ratios
to N = 1. The aim (issue 26): CPU per frame flat in N, within 1.5x from 1 to 64. The machine's load average is
recorded before and after: on a loaded machine CPU per frame carries the scheduler's noise.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..cli.commands.common import add_scenario_args, positive_int, print_json, scenario_from_args, scenario_overrides
from .harness import in_run_dir

FLEETS = (1, 2, 4, 8, 16, 32, 64)


def fleet_list(text: str) -> tuple[int, ...]:
    try:
        ns = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of fleet sizes, got {text!r}") from None
    if not ns or any(not 1 <= n <= 255 for n in ns):
        raise argparse.ArgumentTypeError(f"fleet sizes are 1..255, got {text!r}")
    return ns


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.set_defaults(scenario="realistic")
    p.add_argument("--fleets", type=fleet_list, default=FLEETS, metavar="N,N,...",
                   help="fleet sizes to run, one run each (default 1,2,4,8,16,32,64)")
    p.add_argument("--scheme", default="tucf", help="the scheme every run streams (default tucf)")
    p.add_argument("--n-tti", type=positive_int, default=30, metavar="N",
                   help="TTIs per run (default 30: 3 wall s at the realistic scenario's T = 100 ms)")
    p.add_argument("--per-process", type=positive_int, default=16, metavar="K",
                   help="vehicles per vehicle process (default 16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, metavar="DIR", help="keep the run directories here (default: a temp dir)")
    p.add_argument("--json", action="store_true")


def measure(proxy: dict, n: int) -> dict:
    """One run's row from its proxy.json."""
    frames = (proxy["frames_gcs_to_vehicle"] + proxy["frames_vehicle_to_gcs"])
    wall = proxy["wall_duration_s"]
    rel = proxy["release_error_wall_us"]
    return {"vehicles": n, "frames": frames, "cpu_s": proxy["cpu_s"],
            "cpu_us_per_frame": 1e6 * proxy["cpu_s"] / frames if frames else None,
            "frames_per_s": frames / wall if wall > 0 else None,
            "release_error_wall_us_p50": rel["p50"], "release_error_wall_us_p99": rel["p99"],
            "cc_delivered": proxy["cc_delivered"], "cc_lost": proxy["cc_lost"], "cc_pending": proxy["cc_pending"],
            "max_rss_mb": proxy["max_rss_mb"], "rss_mb_per_vehicle": proxy["max_rss_mb"] / n}


def bench(sc_arg: str, overrides, fleets, scheme: str, n_tti: int, per_process: int, seed: int, out: Path,
          progress=None) -> list[dict]:
    from ..cli.launcher import Launcher, UpConfig
    from ..model.scenario import load_scenario
    from ..records import read_json

    rows = []
    for n in fleets:
        ov = (*overrides, f"timing.n_tti={n_tti}", f"fleet.vehicles={n}")
        sc = load_scenario(sc_arg, list(ov))
        run_dir = out / f"fleet-{n}"
        s = Launcher(sc, UpConfig(scenario_arg=sc_arg, overrides=ov, scheme=scheme, seed=seed, out=str(run_dir),
                                  per_process=per_process)).run()
        if s["error"]:
            raise RuntimeError(f"bench fleet: the run of {n} vehicles failed: {s['error']}")
        rows.append({**measure(read_json(run_dir / "proxy.json"), n), "partial": s["partial"]})
        if progress is not None:
            progress(rows[-1])
    return rows


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from ..cli.commands.common import fleet_refusal
    from ..cli.main import CliError

    sc = scenario_from_args(args)
    refusal = fleet_refusal(scenario_from_args(argparse.Namespace(**{**vars(args), "vehicles": max(args.fleets)})))
    if refusal is not None:
        raise CliError(refusal)
    err = Console(stderr=True)
    load_before = os.getloadavg()

    def progress(row):
        err.print(f"bench fleet: {row['vehicles']} vehicles: {row['frames']} frames, "
                  f"{row['cpu_us_per_frame']:.1f} µs CPU each", highlight=False)

    def go(out: Path) -> list[dict]:
        return bench(args.scenario, scenario_overrides(args), args.fleets, args.scheme, args.n_tti,
                     args.per_process, args.seed, out, progress)

    rows = in_run_dir(args.out, "gsrc-fleet-", go)
    base = rows[0]
    for r in rows:
        for k in ("cpu_us_per_frame", "frames_per_s", "release_error_wall_us_p99", "rss_mb_per_vehicle"):
            r[f"{k}_ratio"] = r[k] / base[k] if r[k] is not None and base[k] else None
    doc = {"scenario": sc.name, "scheme": args.scheme, "n_tti": args.n_tti, "per_process": args.per_process,
           "time_scale": sc.emulation.time_scale, "load_average_before": load_before,
           "load_average_after": os.getloadavg(), "cpus": os.cpu_count(), "runs": rows}
    if args.json:
        print_json(doc)
        return 0
    t = Table(title=f"bench fleet: {sc.name}, {args.scheme}, {args.n_tti} TTIs a run, time_scale "
                    f"{sc.emulation.time_scale:g}; ratios to N = {base['vehicles']}")
    for col in ("N", "frames", "CPU µs/frame", "frames/s", "release err p50/p99 µs", "RSS MB (per vehicle)"):
        t.add_column(col, justify="right")

    def num(x, spec, ratio=None):
        return "—" if x is None else format(x, spec) + ("" if ratio is None else f" ({ratio:.2f}x)")

    for r in rows:
        t.add_row(str(r["vehicles"]), str(r["frames"]), num(r["cpu_us_per_frame"], ".1f", r["cpu_us_per_frame_ratio"]),
                  num(r["frames_per_s"], ".0f", r["frames_per_s_ratio"]),
                  f"{num(r['release_error_wall_us_p50'], '.0f')} / "
                  f"{num(r['release_error_wall_us_p99'], '.0f', r['release_error_wall_us_p99_ratio'])}",
                  f"{r['max_rss_mb']:.0f} ({num(r['rss_mb_per_vehicle'], '.2f', r['rss_mb_per_vehicle_ratio'])})")
    Console().print(t)
    Console().print(f"load average before {load_before[0]:.2f}, after {doc['load_average_after'][0]:.2f} on "
                    f"{os.cpu_count()} CPUs", highlight=False)
    return 0
