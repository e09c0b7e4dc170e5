"""Would keeping the best greedy policy seen during training rescue the training seeds that do not learn?

docs/reproduce-full lists seeds whose final policy scores above TUCF ("Training seeds that did not learn"). This
trains such seeds again exactly as reproduce does (``train_policy``: the vectorised preset, same seed, so the same
final weights), scores the greedy policy every ``EVERY`` episodes on ``HELD_OUT`` runs of draws that the evaluation
never uses (seed 10 001), keeps the best, and evaluates both the final and the kept policy on reproduce's evaluation
draws (1000 runs, seed 0). The final policy's MSE must equal the reproduce run's per-seed figure; scoring changes
nothing in training (it draws from no training stream).

    .venv/bin/python examples/keep_best_greedy.py                     # the cases below, 2 processes
    .venv/bin/python examples/keep_best_greedy.py fit-random:gsrc:4   # POINT:SCHEME:SEED of reproduce's plan
"""
import copy
import sys
from concurrent.futures import ProcessPoolExecutor

from gsrc_mav.benchmarks.train import Scorer
from gsrc_mav.experiments import Plan, experiment_points
from gsrc_mav.rl.config import vectorised
from gsrc_mav.rl.train import train_policy

# Four seeds that did not learn in docs/reproduce-full, and one that did.
CASES = ["fit-random:gsrc:4", "fit-random:deeppro:3", "k3-t0.0003:gsrc:1", "k4-t5e-05:deeppro:5", "line:deeppro:1"]
EPISODES, EVERY, HELD_OUT, EVAL_RUNS = 1000, 64, 100, 1000


def run(case: str) -> dict:
    key, scheme, seed = case.split(":")
    points = {p.key: p for ps in experiment_points(Plan()).values() for p in ps}
    sc = points[key].scenario()
    held_out, evaluation = Scorer(sc, scheme, HELD_OUT, seed=10_001), Scorer(sc, scheme, EVAL_RUNS, seed=0)
    best, scores = {"mse": float("inf")}, []

    def score(log, q_network) -> bool:
        if log.episode % EVERY == 0:
            mse = held_out(q_network)
            scores.append((log.episode, mse))
            if mse < best["mse"]:
                best.update(mse=mse, episode=log.episode, weights=copy.deepcopy(q_network.state_dict()))
        return False

    result = train_policy(sc, scheme, vectorised(EPISODES), int(seed), stop=score)
    final = evaluation(result.q_network)
    result.q_network.load_state_dict(best["weights"])
    return {"case": case, "final": final, "best_episode": best["episode"], "best_held_out": best["mse"],
            "best": evaluation(result.q_network), "tucf": float(_tucf(sc)), "scores": scores}


def _tucf(sc) -> float:
    from gsrc_mav.model.metrics import summarise
    from gsrc_mav.sim.array import simulate_runs

    return summarise(simulate_runs(sc, "tucf", EVAL_RUNS, 0)).mse_mean


if __name__ == "__main__":
    cases = sys.argv[1:] or CASES
    print(f"{'point:scheme:seed':24} {'TUCF':>9} {'final':>10} {'kept (episode)':>16} {'kept, held-out':>15}")
    with ProcessPoolExecutor(max_workers=2) as pool:
        for r in pool.map(run, cases):
            print(f"{r['case']:24} {r['tucf']:9.1f} {r['final']:10.1f} {r['best']:10.1f} ({r['best_episode']:4d})"
                  f" {r['best_held_out']:15.1f}", flush=True)
            print("    held-out greedy MSE by episode: " + ", ".join(f"{e}: {m:.0f}" for e, m in r["scores"]))
