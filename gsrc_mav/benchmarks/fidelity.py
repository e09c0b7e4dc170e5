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
import time
from pathlib import Path

import numpy as np

from ..cli.commands.common import (
    add_scenario_args,
    add_vehicles_arg,
    positive_int,
    print_json,
    scenario_from_args,
    scenario_overrides,
    seed_int,
)
from .harness import in_run_dir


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


class RecordingChannel:
    """The model's channel, noting the position of every transmission (in time order, which is command order:
    (K_max - 1) T_rep < T)."""

    def __init__(self, channel):
        self.channel = channel
        self.positions: list[np.ndarray] = []

    def transmit(self, position, u_los, fading):
        self.positions.append(np.array(position, dtype=float))
        return self.channel.transmit(position, u_los, fading)

    def __getattr__(self, name):
        return getattr(self.channel, name)


def twin(sc, scheme_name: str, seed: int, channel=None, vehicle: int = 0):
    """The simulator episode with the channel draws of the socket run with proxy seed ``seed``: run 0 of the seed,
    of the fleet's vehicle ``vehicle`` (0-based; system id vehicle + 1)."""
    from ..sim.simulator import run_scheme

    return run_scheme(sc, scheme_name, 1, seed, channel=channel, vehicle=vehicle)[0]


def twin_positions(sc, scheme_name: str, seed: int, vehicle: int = 0):
    """The twin episode and the UAV's position at each of its repetitions, by (command i, repetition k)."""
    from ..model.channel import A2GChannel

    rec = RecordingChannel(A2GChannel(sc.channel))
    tw = twin(sc, scheme_name, seed, channel=rec, vehicle=vehicle)
    keys = [(r.command.i, rep.k) for r in tw.records for rep in r.link.sent]
    return tw, dict(zip(keys, rec.positions))


def float32_bound(p) -> float:
    """How far a float32 report of ``p`` can be from it, with margin: one float32 step per coordinate, plus the
    µm of the trace's rounding (the proxy carries the report on along its velocity in float64)."""
    p = np.asarray(p, dtype=float)
    return float(np.linalg.norm(np.spacing(np.abs(p).astype(np.float32)).astype(float))) + 2e-6


def vehicle_path(run_dir: Path, sysid: int = 1, vehicles: int = 1):
    """The vehicle's own position at emulated t, from the breakpoints of its track (the path is linear between)."""
    from vehicle_sim.track import read_track, track_arrays

    from ..records import vehicle_file

    times, points = track_arrays(read_track(run_dir / vehicle_file("track.jsonl", sysid, vehicles)))
    return lambda t: np.array([np.interp(t, times, points[:, c]) for c in range(3)])


def flip_kind(p_proxy, p_vehicle, p_twin, channel, draws) -> str:
    """Why a repetition drawn at ``p_proxy`` decoded otherwise than its twin's at ``p_twin`` (same ``draws``,
    (u_LoS, |beta|^2)): ``position`` if the proxy was not at the vehicle's own position ``p_vehicle`` (beyond
    float32 rounding); ``rounding`` if it was at the twin's to float32 rounding, or the twin's decision itself
    changes when its position is rounded to float32; else ``timing`` (the vehicle was elsewhere than its twin)."""
    p_proxy, p_vehicle, p_twin = (np.asarray(x, float) for x in (p_proxy, p_vehicle, p_twin))
    if np.linalg.norm(p_proxy - p_vehicle) > float32_bound(p_vehicle):
        return "position"
    exact = channel.transmit(p_twin, *draws).decoded
    rounded = channel.transmit(p_twin.astype(np.float32).astype(float), *draws).decoded
    if np.linalg.norm(p_proxy - p_twin) <= float32_bound(p_twin) or rounded != exact:
        return "rounding"
    return "timing"


def command_flip_kind(p_prev, p_vehicle, p_twin) -> str:
    """Why the BS's command m_i parted from its twin's, the commands equal until then, by where the BS's p_{i-1}
    was: ``stale`` if not at the vehicle's own position at t_{i-1} ``p_vehicle`` (beyond float32 rounding: a
    report carried on past a breakpoint the BS had no report of); ``rounding`` if at the twin's to float32 rounding
    (the report's rounding alone flipped the generator's choice); else ``lag`` (the vehicle's own position, behind
    the twin's by the release errors)."""
    p_prev, p_vehicle, p_twin = (np.asarray(x, float) for x in (p_prev, p_vehicle, p_twin))
    if np.linalg.norm(p_prev - p_vehicle) > float32_bound(p_vehicle):
        return "stale"
    return "rounding" if np.linalg.norm(p_prev - p_twin) <= float32_bound(p_twin) else "lag"


def _of_vehicle(lines: list[dict], sysid: int, vehicles: int) -> list[dict]:
    """A fleet's trace or bs.jsonl lines of one vehicle (they carry its ``sysid``); one vehicle's are all."""
    return lines if vehicles == 1 else [r for r in lines if r.get("sysid") == sysid]


def position_check(sc, scheme: str, run_dir: Path, seed: int, sysid: int = 1) -> dict:
    """Each repetition the proxy drew (its trace) against the vehicle's own position at t_send (its track) and the
    twin's; the first repetition whose decoding differs from the twin's, classified by what moved the position:

    - ``position``: the proxy's position is not the vehicle's own (beyond float32 rounding): the fault this
      check is for;
    - ``rounding``: the proxy's position is the twin's to float32 rounding (or the twin's own decision flips
      when its position is rounded to float32): the flip float32 alone causes;
    - ``timing``: the proxy's position is the vehicle's, but the vehicle was elsewhere than its twin (its
      commands reach it up to the release error later than the twin's);
    - ``stale``, ``rounding``, ``lag``: before any repetition decodes differently, the BS sent a command unlike
      the twin's, and the paths part there; by :func:`command_flip_kind`: from a p_{i-1} off the vehicle's own
      (stale), at the twin's to float32 (rounding), or at the vehicle's own, which lags the twin's (lag).

    The BS's p_{i-1} is checked against the vehicle's own position at t_{i-1} (``bs_off_vehicle``), and the first
    command that parts from the twin's is classified in every run (``parted``), paired or not: a run can lose the
    same commands as its twin with other commands between.
    - ``t_cc``: no repetition decodes differently; an arrival moved across a repetition's send time.
    """
    from ..model.channel import A2GChannel
    from ..model.draws import StreamDraws, stream_key
    from ..records import read_jsonl

    n_veh = sc.fleet.vehicles
    tw, at_twin = twin_positions(sc, scheme, seed, sysid - 1)
    own = vehicle_path(run_dir, sysid, n_veh)
    trace = sorted(_of_vehicle(read_jsonl(run_dir / "trace.jsonl"), sysid, n_veh), key=lambda r: r["n"])
    channel = A2GChannel(sc.channel)
    draws = StreamDraws(stream_key(seed, 0, sysid - 1))
    twin_decoded = {(r.command.i, rep.k): rep.transmission.decoded for r in tw.records for rep in r.link.sent}
    n = off = 0
    worst_own = worst_twin = 0.0
    flip = None
    for line in trace:
        for r in line["repetitions"]:
            key = (line["i"], r["k"])
            p = np.asarray(r["p"], float)
            mine = own(r["t_send"])
            d_own = float(np.linalg.norm(p - mine))
            n += 1
            off += d_own > float32_bound(mine)
            worst_own = max(worst_own, d_own)
            if key in at_twin:
                worst_twin = max(worst_twin, float(np.linalg.norm(p - at_twin[key])))
            if flip is None and key in twin_decoded and r["decoded"] != twin_decoded[key]:
                p_tw = at_twin[key]
                kind = flip_kind(p, mine, p_tw, channel, draws.command(key[0]).repetition(key[1]))
                flip = {"kind": kind, "i": key[0], "k": key[1], "decoded": r["decoded"],
                        "from_vehicle_m": d_own, "from_twin_m": float(np.linalg.norm(p - p_tw))}
    bs = _of_vehicle(read_jsonl(run_dir / "bs.jsonl"), sysid, n_veh)
    bs_off = 0
    bs_worst = 0.0
    for r in bs:
        mine = own(r["t_gen"])
        d = float(np.linalg.norm(np.asarray(r["p_prev"], float) - mine))
        bs_off += d > float32_bound(mine)
        bs_worst = max(bs_worst, d)
    twin_v = {r.command.i: np.asarray(r.command.velocity, float) for r in tw.records}
    first = next((r for r in bs if r["i"] in twin_v and not np.allclose(r["v"], twin_v[r["i"]], atol=1e-9)), None)
    parted = None
    if first is not None:
        p_tw = np.array([np.interp(first["t_gen"], tw.track_times, tw.track_points[:, c]) for c in range(3)])
        p_prev, mine = np.asarray(first["p_prev"], float), own(first["t_gen"])
        parted = {"kind": command_flip_kind(p_prev, mine, p_tw), "i": first["i"], "k": None, "decoded": None,
                  "p_prev_stale": bool(first.get("p_prev_stale")),
                  "from_vehicle_m": float(np.linalg.norm(p_prev - mine)),
                  "from_twin_m": float(np.linalg.norm(p_prev - p_tw)),
                  "vehicle_from_twin_m": float(np.linalg.norm(mine - p_tw))}
        if flip is None or first["i"] <= flip["i"]:
            flip = parted
    return {"repetitions": n, "off_vehicle": off, "from_vehicle_max_m": worst_own, "from_twin_max_m": worst_twin,
            "flip": flip, "parted": parted, "twin": tw,
            "stale_p_prev": sum(bool(r.get("p_prev_stale")) for r in bs),
            "bs_commands": len(bs), "bs_off_vehicle": bs_off, "bs_from_vehicle_max_m": bs_worst}


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    add_vehicles_arg(p, "a fleet's socket runs, each vehicle paired with its own simulator twin")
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
    # A fleet's MSE, run by run: the mean of its vehicles' (docs/design.md §3, "A fleet"); one vehicle: its own.
    return np.mean([[r.mse for r in run_scheme(sc, scheme_name, runs, seed, channel=channel, vehicle=v)]
                    for v in range(sc.fleet.vehicles)], axis=0)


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
    """Each socket run against its twin episode (same channel draws): how far the sockets move the MSE, where the
    proxy drew the channel (against the vehicle's own position and the twin's), and why an unpaired run is."""
    import json

    from ..records import read_jsonl

    n_veh = sc.fleet.vehicles
    diffs, same, unpaired, per_vehicle = [], 0, [], {}
    flips = {"position": 0, "rounding": 0, "timing": 0, "stale": 0, "lag": 0, "t_cc": 0}
    commands_parted = {"stale": 0, "rounding": 0, "lag": 0}
    same_commands, parted_runs = 0, []
    reps = off = waited = before = stale = bs_n = bs_off = 0
    worst_own = worst_twin = bs_worst = 0.0
    # A fleet's run is N pairings, vehicle v against its own twin (simulator vehicle v, run 0 of the seed).
    pairs = [(s, sysid) for s in summaries for sysid in range(1, n_veh + 1)]
    for s, sysid in pairs:
        run_dir = Path(s["run_dir"])
        check = position_check(sc, scheme, run_dir, s["seed"], sysid)
        tw = check["twin"]
        mse = s["mse"] if n_veh == 1 else s["vehicles"][sysid - 1]["mse"]
        diffs.append(mse - tw.mse)
        # Same outcome: every command delivered or lost alike, after as many repetitions.
        ours = sorted((r["i"], bool(r.get("delivered")), r["transmissions"])
                      for r in _of_vehicle(read_jsonl(run_dir / "trace.jsonl"), sysid, n_veh))
        alike = ours == sorted((rec.command.i, rec.delivered, rec.link.transmissions) for rec in tw.records)
        same += alike
        mine = per_vehicle.setdefault(sysid, {"sysid": sysid, "runs": 0, "same_channel_outcomes": 0,
                                              "mse_minus_twin_max_abs": 0.0})
        mine["runs"] += 1
        mine["same_channel_outcomes"] += alike
        mine["mse_minus_twin_max_abs"] = max(mine["mse_minus_twin_max_abs"], abs(mse - tw.mse))
        who = {"seed": s["seed"]} if n_veh == 1 else {"seed": s["seed"], "sysid": sysid}
        if not alike:
            flip = check["flip"] or {"kind": "t_cc"}
            flips[flip["kind"]] += 1
            unpaired.append({**who, "mse_minus_twin": mse - tw.mse, **flip})
        if check["parted"] is None:
            same_commands += 1
        else:
            commands_parted[check["parted"]["kind"]] += 1
            parted_runs.append({**who, "paired": alike, **check["parted"]})
        reps += check["repetitions"]
        stale += check["stale_p_prev"]
        bs_n += check["bs_commands"]
        bs_off += check["bs_off_vehicle"]
        bs_worst = max(bs_worst, check["bs_from_vehicle_max_m"])
        off += check["off_vehicle"]
        worst_own = max(worst_own, check["from_vehicle_max_m"])
        worst_twin = max(worst_twin, check["from_twin_max_m"])
        if sysid == 1:     # the proxy's counts are the run's
            proxy = json.loads((run_dir / "proxy.json").read_text())
            waited += proxy.get("draws_waited_for_position", 0)
            before += proxy.get("draws_before_position_report", 0)
    d = np.asarray(diffs)
    mses = [s["mse"] if n_veh == 1 else s["vehicles"][sysid - 1]["mse"] for s, sysid in pairs]
    return {"runs": int(d.size), "same_channel_outcomes": same, "mse_minus_twin_mean": float(d.mean()),
            "mse_minus_twin_max_abs": float(np.abs(d).max()),
            "mse_minus_twin_relative_max": float(np.max(np.abs(d) / np.maximum(mses, 1e-12))),
            "flips": flips, "unpaired": unpaired, "same_commands": same_commands,
            "commands_parted": commands_parted, "parted": parted_runs,
            "repetitions": reps, "repetitions_off_vehicle": off, "position_from_vehicle_max_m": worst_own,
            "position_from_twin_max_m": worst_twin, "draws_waited_for_position": waited,
            "draws_before_position_report": before, "bs_stale_p_prev": stale, "bs_commands": bs_n,
            "bs_p_prev_off_vehicle": bs_off, "bs_p_prev_from_vehicle_max_m": bs_worst,
            **({"vehicles": list(per_vehicle.values())} if n_veh > 1 else {})}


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
        return fidelity(sc, args.scenario, scenario_overrides(args), schemes, args.runs, args.sim_runs, args.seed,
                        args.lead, out, progress)

    load_before = os.getloadavg()
    result = in_run_dir(args.out, "gsrc-fidelity-", go)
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
            f = p["flips"]
            Console().print(f"{name}: channel drawn at the vehicle's own position (to float32) in "
                            f"{p['repetitions'] - p['repetitions_off_vehicle']}/{p['repetitions']} repetitions "
                            f"(max {p['position_from_vehicle_max_m']:.2e} m from it, "
                            f"{p['position_from_twin_max_m']:.2e} m from the twin's); draws that waited for the "
                            f"report of their instant {p['draws_waited_for_position']}, drawn without it "
                            f"{p['draws_before_position_report']}", highlight=False)
            Console().print(f"{name}: unpaired runs by their first flip: position {f['position']}, "
                            f"timing {f['timing']}, t_cc {f['t_cc']}; the BS's command parted from the twin's first, "
                            f"from a p_(i-1) off the vehicle's {f['stale']} (generated past the wait for the report "
                            f"in {p['bs_stale_p_prev']} commands of all runs), from the vehicle's lagging one "
                            f"{f['lag']}", highlight=False)
            Console().print(f"{name}: the BS's p_(i-1) at the vehicle's own position at t_(i-1) (to float32) in "
                            f"{p['bs_commands'] - p['bs_p_prev_off_vehicle']}/{p['bs_commands']} commands (max "
                            f"{p['bs_p_prev_from_vehicle_max_m']:.2e} m from it)", highlight=False)
            c = p["commands_parted"]
            Console().print(f"{name}: runs whose every command equals the twin's {p['same_commands']}/{p['runs']}; "
                            f"the first that parts, from a p_(i-1) off the vehicle's {c['stale']}, at the twin's "
                            f"to float32 {c['rounding']}, at the vehicle's own lagging the twin's {c['lag']}",
                            highlight=False)
            Console().print(f"{name}: rounding flips (float32 alone, in the channel or the BS's command): "
                            f"{f['rounding']}", highlight=False)
            for v in p.get("vehicles", []):
                Console().print(f"{name}: vehicle {v['sysid']}: {v['same_channel_outcomes']}/{v['runs']} runs with "
                                f"its twin's losses; socket - twin MSE max |.| {v['mse_minus_twin_max_abs']:.2f}",
                                highlight=False)
    return 0
