"""Would keeping the best greedy policy seen during training rescue the training seeds that learn worst?

docs/reproduce-full lists each DQN point's worst and best training seed ("Seed spread") and any seed whose policy
scores above TUCF ("Training seeds that did not learn"). This trains such seeds again exactly as reproduce does
(``train_policy`` with reproduce's preset and budget, same seed, so the same network on the same CPU path; the
preset keeps the best of its own validation scorings), scores the greedy policy every ``EVERY`` episodes on
``HELD_OUT`` runs of draws that the evaluation never uses (seed 10 001), keeps the best, and evaluates both the
trained and the kept policy on reproduce's evaluation draws (1000 runs, seed 0). The trained policy's MSE must equal
the reproduce run's per-seed figure where the run was made on this CPU path; scoring changes nothing in training (it
draws from no training stream).

    .venv/bin/python examples/keep_best_greedy.py                     # the cases below, 2 processes
    .venv/bin/python examples/keep_best_greedy.py fit-random:gsrc:3   # POINT:SCHEME:SEED of reproduce's plan
    .venv/bin/python examples/keep_best_greedy.py --preset vectorised fit-random:gsrc:4   # another trainer preset
"""
import argparse
import copy
from concurrent.futures import ProcessPoolExecutor
from functools import partial

from gsrc_mav.benchmarks.train import Scorer
from gsrc_mav.experiments import DQN_SCHEMES, Plan, experiment_points
from gsrc_mav.rl.config import PRESETS, preset
from gsrc_mav.rl.train import train_policy

# The worst seeds of docs/reproduce-full's hard points (none scores above TUCF there), and one good seed.
CASES = ["fit-line:gsrc:4", "fit-line:deeppro:5", "fit-random:gsrc:3", "line-nobudget:gsrc:1", "line:deeppro:5"]
EVERY, HELD_OUT, EVAL_RUNS = 64, 100, 1000
PLAN = Plan()
POINTS = {p.key: p for ps in experiment_points(PLAN).values() for p in ps}


def case(text: str) -> str:
    """POINT:SCHEME:SEED of reproduce's plan, or argparse's one-line error."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in POINTS or parts[1] not in DQN_SCHEMES or not parts[2].isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not POINT:SCHEME:SEED (POINT one of {', '.join(POINTS)}; "
                                         f"SCHEME one of {', '.join(DQN_SCHEMES)}; SEED an integer)")
    return text


def run(case: str, preset_name: str = PLAN.preset) -> dict:
    key, scheme, seed = case.split(":")
    sc = POINTS[key].scenario()
    cfg = preset(preset_name, PLAN.episodes)
    held_out = Scorer(sc, scheme, HELD_OUT, cfg.observation, seed=10_001)
    evaluation = Scorer(sc, scheme, EVAL_RUNS, cfg.observation, seed=0)
    best, scores = {"mse": float("inf")}, []

    def score(log, q_network) -> bool:
        # The trainer calls this at the end of each round of num_envs episodes: score where a round passes a
        # multiple of EVERY.
        if log.episode // EVERY > (scores[-1][0] // EVERY if scores else 0):
            mse = held_out(q_network)
            scores.append((log.episode, mse))
            if mse < best["mse"]:
                best.update(mse=mse, episode=log.episode, weights=copy.deepcopy(q_network.state_dict()))
        return False

    result = train_policy(sc, scheme, cfg, int(seed), stop=score)
    final = evaluation(result.q_network)
    result.q_network.load_state_dict(best["weights"])
    return {"case": case, "final": final, "best_episode": best["episode"], "best_held_out": best["mse"],
            "best": evaluation(result.q_network), "tucf": float(_tucf(sc)), "scores": scores}


def _tucf(sc) -> float:
    from gsrc_mav.model.metrics import summarise
    from gsrc_mav.sim.array import simulate_runs

    return summarise(simulate_runs(sc, "tucf", EVAL_RUNS, 0)).mse_mean


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", type=case, default=CASES, metavar="POINT:SCHEME:SEED",
                    help=f"seeds of reproduce's plan to train again (default: {' '.join(CASES)})")
    ap.add_argument("--preset", choices=PRESETS, default=PLAN.preset,
                    help=f"the DQN trainer preset, for reproduce's budget of {PLAN.episodes} episodes (default: "
                         "reproduce's)")
    args = ap.parse_args()
    print(f"{'point:scheme:seed':24} {'TUCF':>9} {'final':>10} {'kept (episode)':>16} {'kept, held-out':>15}")
    with ProcessPoolExecutor(max_workers=2) as pool:
        for r in pool.map(partial(run, preset_name=args.preset), args.cases):
            print(f"{r['case']:24} {r['tucf']:9.1f} {r['final']:10.1f} {r['best']:10.1f} ({r['best_episode']:4d})"
                  f" {r['best_held_out']:15.1f}", flush=True)
            print("    held-out greedy MSE by episode: " + ", ".join(f"{e}: {m:.0f}" for e, m in r["scores"]))
