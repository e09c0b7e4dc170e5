"""Socket runs (gsrc-mav up) against the simulator: mean MSE vs its confidence interval, widened by release errors.

The mean MSE of socket runs beside the simulator's 95 % CI on the same scenario, widened by the effect of the
release-timing error the runs measured; and each run against its twin episode with the same channel draws.

How the comparison is made, per scheme:

1. ``--runs`` socket runs (seeds seed .. seed+runs-1), one after another, each a full ``gsrc-mav up``; their MSEs
   give the socket mean and its own 95 % CI half-width ``ci_socket`` (Student's t, :func:`gsrc_mav.model.metrics.ci95`).
2. ``--sim-runs`` simulator episodes: the simulator's mean and 95 % CI half-width ``ci_sim``.
3. The timing effect: the same simulator episodes again (same seeds, so the channel draws pair up), with every
   decoded transmission's delay t_CC lengthened by a release error drawn from all the socket runs' measured
   errors (emulated seconds, negative ones taken as 0) -- a late release *is* a longer delay to the vehicle.
   ``timing = |mean(MSE with late releases) - mean(MSE)|``. (For K_max > 1 the later arrival could also let one
   more repetition go out, which the proxy does not do; the schemes compared here use K_max = 1.)
4. The band: simulator mean +- (sqrt(ci_sim^2 + ci_socket^2) + timing). The simulator's CI alone is the interval
   for its own mean over ``--sim-runs`` episodes; a mean over 20 socket runs has its own sampling spread, so the
   band adds it (the two CIs combine as independent errors do), then the timing effect. ``within`` says whether
   the socket mean lies in that band. Both the plain simulator CI and the band are reported.
5. Paired: each socket run against its *twin*, the simulator episode with the very same channel draws (the draws
   are addressed by (run, command, repetition), docs/design.md §3, so socket run seed S is simulator run 0 of seed S
   at any K_max and T_rep); the MSE differences show what the sockets add, free of sampling noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..cli.commands.common import add_scenario_args, positive_int, print_json, scenario_from_args, seed_int


class LateReleaseChannel:
    """A channel whose decoded transmissions arrive later by a delay drawn from measured release errors.

    Wraps the model's channel (composition): the outcome draws are the episode's own; the extra delays come from
    their own rng, so the episode's channel draws stay paired with the plain run's.
    """

    def __init__(self, channel, delays_s, rng: np.random.Generator):
        self.channel = channel
        self.delays = np.maximum(np.asarray(delays_s, float), 0.0)
        self.rng = rng

    def transmit(self, position, u_los, fading):
        tr = self.channel.transmit(position, u_los, fading)
        if not tr.decoded or self.delays.size == 0:
            return tr
        return dataclasses.replace(tr, t_cc=tr.t_cc + float(self.delays[self.rng.integers(self.delays.size)]))


def twin(sc, scheme_name: str, seed: int):
    """The simulator episode with the channel draws of the socket run with proxy seed ``seed``."""
    from ..sim.simulator import run_scheme

    return run_scheme(sc, scheme_name, 1, seed)[0]


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--scheme", default="tucf,vaqom", help="comma list of schemes (default tucf,vaqom)")
    p.add_argument("--runs", type=positive_int, default=20, help="socket runs per scheme (default 20)")
    p.add_argument("--sim-runs", type=positive_int, default=1000, help="simulator episodes per scheme")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--lead", type=float, default=0.0,
                   help="t = 0 of each run no earlier than this many wall seconds after its launch (default 0)")
    p.add_argument("--out", default=None, metavar="DIR", help="keep the run directories here (default: a temp dir)")
    p.add_argument("--json", action="store_true")


def socket_runs(sc, scenario_arg: str, overrides, scheme: str, runs: int, seed: int, lead: float, out: Path,
                progress=None) -> list[dict]:
    from ..cli.launcher import Launcher, UpConfig

    summaries = []
    for r in range(runs):
        cfg = UpConfig(scenario_arg=scenario_arg, overrides=tuple(overrides), scheme=scheme, seed=seed + r,
                       out=str(out / f"{scheme}-s{seed + r}"), lead=lead)
        s = Launcher(sc, cfg).run()
        if s["error"] or s["partial"]:
            raise RuntimeError(f"socket run {scheme} seed {seed + r} failed: {s['error'] or 'partial'}")
        summaries.append(s)
        if progress is not None:
            progress(scheme, r + 1)
    return summaries


def release_errors_s(run_dir: Path) -> list[float]:
    from ..records import read_jsonl

    return [r["release_error_us"] * 1e-6 for r in read_jsonl(run_dir / "trace.jsonl")
            if r.get("release_error_us") is not None]


def simulate(sc, scheme_name: str, runs: int, seed: int, delays_s=None) -> np.ndarray:
    """MSEs of ``runs`` simulator episodes; with ``delays_s``, every decoded arrival later by one of them."""
    from ..model.channel import A2GChannel
    from ..sim.simulator import run_scheme

    channel = None
    if delays_s is not None:
        late_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
        channel = LateReleaseChannel(A2GChannel(sc.channel), delays_s, late_rng)
    return np.array([r.mse for r in run_scheme(sc, scheme_name, runs, seed, channel=channel)])


def compare(sc, scheme: str, socket_mse, delays_s, sim_runs: int, seed: int) -> dict:
    from ..model.metrics import ci95
    from ..records import percentiles

    sim = simulate(sc, scheme, sim_runs, seed)
    late = simulate(sc, scheme, sim_runs, seed, delays_s)
    sock = np.asarray(socket_mse, float)
    ci_sim, ci_sock = ci95(sim), ci95(sock)
    timing = abs(float(late.mean() - sim.mean()))
    half = float(np.hypot(ci_sim, ci_sock)) + timing
    d = np.asarray(delays_s, float) * 1e6
    return {
        "socket_runs": int(sock.size), "socket_mse_mean": float(sock.mean()), "socket_mse_ci95": ci_sock,
        "sim_runs": sim_runs, "sim_mse_mean": float(sim.mean()), "sim_mse_ci95": ci_sim,
        "sim_mse_mean_with_release_errors": float(late.mean()), "timing_effect": timing,
        "band": [float(sim.mean()) - half, float(sim.mean()) + half],
        "within_sim_ci": bool(abs(sock.mean() - sim.mean()) <= ci_sim),
        "within": bool(abs(sock.mean() - sim.mean()) <= half),
        "release_error_us": percentiles(d),
    }


def paired(sc, scheme: str, summaries: list[dict]) -> dict:
    """Each socket run against its twin episode (same channel draws): how far the sockets move the MSE."""
    from ..records import read_jsonl

    diffs, same = [], 0
    for s in summaries:
        tw = twin(sc, scheme, s["seed"])
        diffs.append(s["mse"] - tw.mse)
        # Same outcome: every command delivered or lost alike, after as many repetitions.
        ours = sorted((r["i"], bool(r.get("delivered")), r["transmissions"])
                      for r in read_jsonl(Path(s["run_dir"]) / "trace.jsonl"))
        same += ours == sorted((rec.command.i, rec.delivered, rec.link.transmissions) for rec in tw.records)
    d = np.asarray(diffs)
    return {"runs": int(d.size), "same_channel_outcomes": same, "mse_minus_twin_mean": float(d.mean()),
            "mse_minus_twin_max_abs": float(np.abs(d).max()),
            "mse_minus_twin_relative_max": float(np.max(np.abs(d) / np.maximum([s["mse"] for s in summaries], 1e-12)))}


def fidelity(sc, scenario_arg: str, overrides, schemes, runs: int, sim_runs: int, seed: int, lead: float,
             out: Path, progress=None) -> dict:
    result = {}
    for scheme in schemes:
        t0 = time.time()
        summaries = socket_runs(sc, scenario_arg, overrides, scheme, runs, seed, lead, out, progress)
        wall = time.time() - t0
        delays = [e for s in summaries for e in release_errors_s(Path(s["run_dir"]))]
        result[scheme] = compare(sc, scheme, [s["mse"] for s in summaries], delays, sim_runs, seed)
        result[scheme]["socket_wall_s"] = wall
        result[scheme]["paired"] = paired(sc, scheme, summaries)
    return result


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.simulate import parse_schemes

    sc = scenario_from_args(args)
    schemes = parse_schemes(args.scheme, sc.schemes)
    from rich.console import Console

    err = Console(stderr=True)

    def progress(scheme, r):
        err.print(f"fidelity: {scheme} socket run {r}/{args.runs}", highlight=False)

    def go(out: Path) -> dict:
        return fidelity(sc, args.scenario, args.overrides, schemes, args.runs, args.sim_runs, args.seed, args.lead,
                        out, progress)

    load_before = os.getloadavg()
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        result = go(Path(args.out))
    else:
        with tempfile.TemporaryDirectory(prefix="gsrc-fidelity-") as d:
            result = go(Path(d))
    doc = {"scenario": sc.name, "runs": args.runs, "sim_runs": args.sim_runs, "seed": args.seed,
           "time_scale": sc.emulation.time_scale, "load_average_before": load_before,
           "load_average_after": os.getloadavg(), "schemes": result}
    if args.json:
        print_json(doc)
        return 0
    from rich.table import Table

    t = Table(title=f"bench fidelity: {args.runs} socket runs vs {args.sim_runs} simulator episodes, "
                    f"time_scale {sc.emulation.time_scale:g}")
    for col in ("scheme", "socket MSE", "sim MSE ± CI", "timing effect", "band", "release err p50/p99 µs",
                "within"):
        t.add_column(col, justify="right")
    for name, r in result.items():
        rel = r["release_error_us"]
        t.add_row(name, f"{r['socket_mse_mean']:.0f} ± {r['socket_mse_ci95']:.0f}",
                  f"{r['sim_mse_mean']:.0f} ± {r['sim_mse_ci95']:.0f}", f"{r['timing_effect']:.1f}",
                  f"[{r['band'][0]:.0f}, {r['band'][1]:.0f}]",
                  f"{rel['p50']:.2f} / {rel['p99']:.2f}" if rel["n"] else "—", "yes" if r["within"] else "NO")
    Console().print(t)
    for name, r in result.items():
        p = r.get("paired")
        if p:
            Console().print(f"{name}: paired with twin episodes (same channel draws): {p['same_channel_outcomes']}/"
                            f"{p['runs']} runs with identical losses; socket - twin MSE mean "
                            f"{p['mse_minus_twin_mean']:+.2f}, max |.| {p['mse_minus_twin_max_abs']:.2f} "
                            f"({100 * p['mse_minus_twin_relative_max']:.2f} % of the run's MSE)", highlight=False)
    return 0
