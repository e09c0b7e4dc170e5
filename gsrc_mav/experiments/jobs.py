"""The work of one job, a pure function of it (:func:`run_job`: runs in a worker process, here or on a cluster), and
running a list of jobs on an executor.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..model.metrics import Summary, ci95
from ..rl.config import DEFAULT_PRESET
from .aggregate import collect
from .plan import DQN_SCHEMES, FEEDBACK_PROACTIVE, SWAP_OF, TRACK_RUNS, Job


def train_policies(sc, scheme: str, seeds: Sequence[int], episodes: int, preset: str = DEFAULT_PRESET,
                   members: int = 1):
    """Alg. 2 for one scheme at one scenario, one training per seed: the one place the pipeline trains a DQN, with
    the configuration :func:`gsrc_mav.rl.config.preset` gives ``preset`` for ``episodes`` (docs/deeppro.md), each
    seed the best of ``members`` candidate trainings (a hard point's, Plan.members_at), by the trainer it names
    (:func:`gsrc_mav.rl.train.train_policies`: the vectorised trainer's seeds in one program)."""
    from ..rl.config import preset as dqn_preset
    from ..rl.train import train_policies as train_seeds

    cfg = dqn_preset(preset, episodes)
    return train_seeds(sc, scheme, dataclasses.replace(cfg, members=members) if members > 1 else cfg, seeds)


def train_policy(sc, scheme: str, seed: int, episodes: int, preset: str = DEFAULT_PRESET):
    """:func:`train_policies` of one seed."""
    return train_policies(sc, scheme, (seed,), episodes, preset)[0]


def evaluate(sc, scheme: str, runs: int, seed: int, generator_kwargs: dict | None = None,
             curve_runs: tuple[int, int] | None = (0, TRACK_RUNS)) -> dict[str, Any]:
    """Monte Carlo of one scheme: the summary over ``runs`` runs (the array engine where it applies) and, for
    ``curve_runs`` (first, stop) (None: none), what Fig. Comparison (a, b) draws (:func:`error_curves`)."""
    from ..model.metrics import summarise
    from ..sim.array import simulate_runs

    out = summarise(simulate_runs(sc, scheme, runs, seed, generator_kwargs=generator_kwargs)).as_dict()
    if curve_runs is not None:
        out.update(error_curves(sc, scheme, curve_runs, seed, generator_kwargs))
    out["digest"] = sc.digest()
    return out


def error_curves(sc, scheme: str, curve_runs: tuple[int, int], seed: int,
                 generator_kwargs: dict | None = None) -> dict[str, Any]:
    """The error ||p(t) - g(t)|| over time of runs ``first..stop-1`` (the same draws as the summary's runs of those
    numbers, since draws are addressed by run): its mean and 95 % CI, the runs' curves themselves
    (``error_values``, for pooling; not written out), and where run 0 is among them, run 0's track with its
    along-track lag behind the target.

    The errors come from the array engine, which records each run's squared error at Eq. 9's samples (the event
    engine's ``squared_errors`` of its track, run by run) without keeping tracks; only run 0 is flown by the event
    engine, for its track. A scheme the array engine does not run (e.g. the ``hold`` queue) flies every run there."""
    from ..model.channel import A2GChannel
    from ..model.draws import stream_key, stream_keys
    from ..model.generators import make_generator
    from ..model.metrics import interpolate_track, sample_times, squared_errors
    from ..model.trajectories import build_trajectory
    from ..sim.array import choose_engine, run_array_batches
    from ..sim.simulator import run_episode

    first, stop = curve_runs
    spec = sc.scheme(scheme)
    target = build_trajectory(sc)
    channel = A2GChannel(sc.channel)
    generator = make_generator(spec.generator, sc, target, scheme=spec, **(generator_kwargs or {}))
    n_m = sc.timing.n_m
    run0 = None
    if choose_engine("auto", generator, channel, spec.queue)[0] == "array":
        keys = stream_keys(seed, stop)[first:stop]        # run r on stream_key(seed, r), as run_episode's below
        squared = np.concatenate([b.errors for b in run_array_batches(sc, spec, keys, generator, target, channel,
                                                                      record_errors=True)])
        if first == 0:
            run0 = run_episode(sc, spec, stream_key(seed, 0), generator, target, channel)
    else:
        eps = [run_episode(sc, spec, stream_key(seed, r), generator, target, channel) for r in range(first, stop)]
        squared = np.array([squared_errors(r.track_times, r.track_points, target, n_m) for r in eps])
        run0 = eps[0] if first == 0 else None
    errors = np.sqrt(squared)
    t = sample_times(target.tti, target.n_tti, n_m)
    out = {"error_runs": len(errors), "error_times": t.tolist(), "error_mean": errors.mean(axis=0).tolist(),
           "error_ci95": [ci95(col) for col in errors.T], "error_values": errors}
    if run0 is not None:
        # Along-track lag of run 0: what tells the schemes apart on the line, where every track lies on the target.
        heading = target.waypoints[-1] - target.waypoints[0]
        heading = heading / max(float(np.linalg.norm(heading)), 1e-12)
        lag = (target.at(t) - interpolate_track(run0.track_times, run0.track_points, t)) @ heading
        out.update(lag=lag.tolist(), track=run0.track_points[:, :2].tolist(),
                   target=target.waypoints[:, :2].tolist())
    return out


def _proactive(sc, scheme: str):
    return dataclasses.replace(sc, schemes={**sc.schemes, scheme: dataclasses.replace(sc.scheme(scheme),
                                                                                    link="proactive")})


def run_job(job: Job | tuple[Job, ...]) -> list[dict[str, Any]]:
    """A pure function of ``job`` (one job, or the jobs of one DQN scheme at one point, one per training seed,
    which :func:`train_policies` trains together): per job, the evaluations it makes and, for a DQN, its
    checkpoint files' bytes (the caller writes them, so a job on a cluster node needs no shared disk). A job times
    itself: ``train_seconds`` (its training: a share of the program that trained its group), ``eval_seconds`` per
    evaluation and in all, ``seconds`` (its training share, its evaluations, its share of the scenario's
    loading)."""
    import torch

    torch.set_num_threads(1)
    group = job if isinstance(job, tuple) else (job,)
    t0 = time.perf_counter()
    first = group[0]
    sc = first.point.scenario(first.base_overrides)
    outs = [{"point": j.point.key, "scheme": j.scheme, "train_seed": j.train_seed, "evaluations": {},
             "evaluation_seconds": {}, "files": {}} for j in group]
    if first.scheme in DQN_SCHEMES:
        trained = train_policies(sc, first.scheme, [j.train_seed for j in group], first.episodes, first.preset,
                                 first.members)
    else:
        trained = [None]
    train_share = sum(r.seconds for r in trained if r is not None) / len(group)
    shared = (time.perf_counter() - t0) / len(group) - train_share
    for j, out, result in zip(group, outs, trained):
        t = time.perf_counter()
        _evaluations(j, sc, result, out)
        out["eval_seconds"] = float(sum(out["evaluation_seconds"].values()))
        out["seconds"] = time.perf_counter() - t + shared + out.get("train_seconds", 0.0)
    return outs


def _evaluations(job: Job, sc, result, out: dict[str, Any]) -> None:
    """The evaluations of one job into ``out``; ``result``: its trained policy (a DQN job)."""
    from ..rl.backend import cpu_path
    from ..rl.checkpoint import json_path, save_checkpoint

    def timed(name: str, *args, **kw) -> None:
        t = time.perf_counter()
        out["evaluations"][name] = evaluate(*args, **kw)
        out["evaluation_seconds"][name] = time.perf_counter() - t

    if job.scheme == FEEDBACK_PROACTIVE:
        timed(job.scheme, _proactive(sc, "feedback"), "feedback", job.runs, job.eval_seed, curve_runs=job.curve_runs)
    elif job.scheme in DQN_SCHEMES:
        out["train_seconds"] = result.seconds
        out["step_backends"] = result.step_backends
        out["cpu_path"] = cpu_path()
        name = f"{job.point.key}-{job.scheme}-s{job.train_seed}.pt"
        command = (f"gsrc-mav train --preset {job.preset} --scheme {job.scheme} --episodes {job.episodes} "
                   f"--seed {job.train_seed} " + (f"--members {job.members} " if job.members > 1 else "")
                   + (f"--scenario {job.point.base} " if job.point.base != "paper" else "")
                   + " ".join(f"--set {o}" for o in (*job.base_overrides, *job.point.overrides)) + f" --out {name}")
        with tempfile.TemporaryDirectory() as d:
            ckpt = Path(d) / name
            save_checkpoint(ckpt, result, sc, job.scheme, job.train_seed, command)
            timed(job.scheme, sc, job.scheme, job.runs, job.eval_seed, {"checkpoint": str(ckpt)}, job.curve_runs)
            if job.swap:
                other = SWAP_OF[job.scheme].split("@")[0]
                timed(SWAP_OF[job.scheme], sc, other, job.runs, job.eval_seed,
                      {"checkpoint": str(ckpt), "allow_scenario_mismatch": True}, curve_runs=None)
            out["files"] = {p.name: p.read_bytes() for p in (ckpt, json_path(ckpt))}
    else:
        timed(job.scheme, sc, job.scheme, job.runs, job.eval_seed, curve_runs=job.curve_runs)


def training_groups(jobs: Sequence[Job]) -> list[list[int]]:
    """Indices of ``jobs`` as the tasks :func:`run_jobs` runs: the DQN jobs that differ only in their training
    seed (and their share of the curve runs) as one task, trained together; every other job alone. DQN tasks
    first: they take longest."""
    groups: dict[Any, list[int]] = {}
    fixed = []
    for i, job in enumerate(jobs):
        if job.train_seed is None:
            fixed.append([i])
        else:
            groups.setdefault(dataclasses.replace(job, train_seed=0, curve_runs=None), []).append(i)
    return [*groups.values(), *fixed]


def job_timings(jobs: Sequence[Job], results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """What each job measured of itself, for results.json and the report's cost lines: its training's and its
    evaluations' core-seconds and the runs it evaluated."""
    return [{"point": job.point.key, "scheme": job.scheme, "train_seed": job.train_seed,
             "episodes": job.episodes if job.train_seed is not None else 0,
             "train_seconds": res.get("train_seconds", 0.0), "step_backends": res.get("step_backends"),
             "cpu_path": res.get("cpu_path"), "eval_seconds": res["eval_seconds"],
             "evaluations": len(res["evaluations"]),
             "runs_evaluated": sum(ev["runs"] for ev in res["evaluations"].values()), "seconds": res["seconds"],
             **({"same_as": res["same_as"]} if "same_as" in res else {})}
            for job, res in zip(jobs, results)]


def training_key(job: Job) -> tuple | None:
    """What a DQN job's training and its own evaluation depend on (None for a fixed scheme): its scheme's spec and
    the rest of its point's scenario (not the other schemes': the sweeps give TUCF the proactive link, which no DQN
    reads), its seed, budget, preset, members and evaluation draws. Two jobs with one key train the same networks
    and score them on the same draws: the line and the sweeps' K_max = 3, T_rep = 5e-5."""
    if job.train_seed is None:
        return None
    sc = job.point.scenario(job.base_overrides)
    own = dataclasses.replace(sc, name="", schemes={job.scheme: sc.scheme(job.scheme)})
    return (own.digest(), job.scheme, job.train_seed, job.episodes, job.preset, job.members, job.runs, job.eval_seed)


def same_trainings(jobs: Sequence[Job], tasks: Sequence[Sequence[int]]) -> dict[int, int]:
    """Job index -> the index of the earlier job it repeats (:func:`training_key`), for the tasks every one of whose
    jobs repeats one: such a task is not run."""
    first: dict[tuple, int] = {}
    repeats: dict[int, int] = {}
    for task in tasks:
        keys = [training_key(jobs[i]) for i in task]
        if all(k is not None and k in first for k in keys):
            repeats.update({i: first[k] for i, k in zip(task, keys)})
        else:
            for i, k in zip(task, keys):
                if k is not None:
                    first.setdefault(k, i)
    return repeats


def repeated_result(job: Job, original: Job, result: dict[str, Any]) -> dict[str, Any]:
    """A repeating job's result from its original's: the scheme's own summary on the same draws, no training or
    evaluation time of its own, the original's checkpoint, and ``same_as`` naming the original's point."""
    ev = result["evaluations"][job.scheme]
    own = {f.name: ev[f.name] for f in dataclasses.fields(Summary)}
    own["digest"] = job.point.scenario(job.base_overrides).digest()
    out = {"point": job.point.key, "scheme": job.scheme, "train_seed": job.train_seed,
           "evaluations": {job.scheme: own}, "evaluation_seconds": {job.scheme: 0.0}, "eval_seconds": 0.0,
           "seconds": 0.0, "train_seconds": 0.0, "same_as": original.point.key}
    return {**out, **{k: result[k] for k in ("checkpoint", "step_backends", "cpu_path") if k in result}}


def run_jobs(jobs: Sequence[Job], executor, out_dir: Path,
             progress: Callable[[int, int, str], None] | None = None) -> tuple[list[dict[str, Any]], float]:
    """Every job on the executor, a DQN point's training seeds as one task (:func:`training_groups`), but a task
    whose jobs repeat earlier ones (:func:`same_trainings`) is not run: its results are the originals'
    (:func:`repeated_result`). Results in job order, checkpoints written under ``out_dir/checkpoints``."""
    every = training_groups(jobs)
    repeats = same_trainings(jobs, every)
    tasks = [task for task in every if task[0] not in repeats]
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    done = 0
    payload = [tuple(jobs[i] for i in task) if len(task) > 1 else jobs[task[0]] for task in tasks]
    for t, outs in executor.run(run_job, payload):
        for i, result in zip(tasks[t], outs):
            job = jobs[i]
            for name, blob in result.pop("files").items():
                path = out_dir / "checkpoints" / name
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(blob)
                if name.endswith(".pt"):
                    result["checkpoint"] = str(path.relative_to(out_dir))
            results[i] = result
            done += 1
            if progress is not None:
                progress(done, len(jobs),
                         f"{job.point.key} {job.scheme}" + (f" s{job.train_seed}" if job.train_seed else ""))
    for i, o in repeats.items():
        results[i] = repeated_result(jobs[i], jobs[o], results[o])  # type: ignore[arg-type]
    return results, time.perf_counter() - t0  # type: ignore[return-value]


def run_points(jobs: Sequence[Job], out_dir: Path, executor=None,
               progress: Callable[[int, int, str], None] | None = None
               ) -> tuple[dict[str, dict[str, dict[str, Any]]], float, str, list[dict[str, Any]]]:
    """``run_jobs`` on ``executor`` (default: a local process pool) into ``out_dir`` (created), then ``collect``:
    the pooled numbers by point, the wall seconds, the executor's description for the record, and each job's
    timings (:func:`job_timings`)."""
    from .executors import LocalExecutor

    executor = executor or LocalExecutor()
    out_dir.mkdir(parents=True, exist_ok=True)
    results, wall = run_jobs(jobs, executor, out_dir, progress)
    return collect(jobs, results), wall, executor.describe(), job_timings(jobs, results)
