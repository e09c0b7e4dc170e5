"""Simulator speed: episodes per second of the event engine and the array engine, side by side, per scheme.

Both engines run every scheme in this one process, alternately, on the same scenario and seed, so the ratio of the
two rates is measured under the same load. The event engine runs ``--episodes`` episodes, the array engine ``--runs``
runs in one call (its batches of up to 1000 runs). Each rate is the best of ``--repeat`` timings. Loading a DQN
checkpoint is not timed; the first timing of each engine is preceded by a short warm-up (which also compiles the
array engine's kernel, or loads it from Numba's cache). ``GSRC_MAV_NUMPY=1`` measures the array engine's numpy
passes instead of its compiled TTI; the output names the backend that ran and why.
"""

from __future__ import annotations

import argparse
import time

from ..cli.commands.common import add_scenario_args, positive_int, print_json, scenario_from_args


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--episodes", type=positive_int, default=100, help="event-engine episodes per scheme")
    p.add_argument("--runs", type=positive_int, default=1000, help="array-engine runs per scheme (one call)")
    p.add_argument("--repeat", type=positive_int, default=1, help="timings per engine and scheme; the best counts")
    p.add_argument("--scheme", default="all", help="comma list of schemes, or 'all' (every scheme of the scenario)")
    p.add_argument("--json", action="store_true")


def measure(sc, name: str, episodes: int, runs: int, repeat: int = 1) -> dict:
    """{"event_episodes_per_s", "array_episodes_per_s", "ratio"} of one scheme."""
    from ..model.draws import stream_key, stream_keys
    from ..model.generators import make_generator
    from ..model.trajectories import build_trajectory
    from ..sim.array import run_array, run_array_batches
    from ..sim.simulator import run_episode

    scheme = sc.scheme(name)
    target = build_trajectory(sc)
    generator = make_generator(scheme.generator, sc, target, scheme=scheme)
    keys = stream_keys(0, runs)
    run_array(sc, scheme, keys[:8], generator, target)              # warm caches and imports
    run_episode(sc, scheme, stream_key(12345, 0), generator, target)
    best_event = best_array = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for r in range(episodes):
            run_episode(sc, scheme, stream_key(0, r), generator, target)
        best_event = min(best_event, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in run_array_batches(sc, scheme, keys, generator, target):
            pass
        best_array = min(best_array, time.perf_counter() - t0)
    event, array = episodes / best_event, runs / best_array
    return {"event_episodes_per_s": event, "array_episodes_per_s": array, "ratio": array / event}


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.simulate import parse_schemes
    from ..sim.array import backend_choice

    sc = scenario_from_args(args)
    backend, why = backend_choice()
    rates = {name: measure(sc, name, args.episodes, args.runs, args.repeat)
             for name in parse_schemes(args.scheme, sc.schemes)}
    if args.json:
        print_json({"schemes": rates, "episodes": args.episodes, "runs": args.runs, "n_tti": sc.timing.n_tti,
                    "array_backend": backend, "array_backend_why": why})
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"bench sim: event engine {args.episodes} episodes, array engine ({backend}) {args.runs} runs "
                    f"per scheme, N_TTI = {sc.timing.n_tti}")
    t.add_column("scheme")
    t.add_column("event episodes/s", justify="right")
    t.add_column("array episodes/s", justify="right")
    t.add_column("array / event", justify="right")
    for k, v in rates.items():
        t.add_row(k, f"{v['event_episodes_per_s']:.0f}", f"{v['array_episodes_per_s']:.0f}", f"{v['ratio']:.1f}x")
    Console().print(t)
    print(f"array engine backend: {backend} ({why})")
    return 0
