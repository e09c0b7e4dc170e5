"""What a reproduce run does: the schemes, the :class:`Plan`, the points of every experiment of Section V and the
flat list of :class:`Job` values they make.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..rl.config import DEFAULT_PRESET
from ..rl.config import preset as dqn_preset

SCHEMES = ("tucf", "vaqom", "deeppro", "gsrc", "feedback")


PAPER_FOUR = ("tucf", "vaqom", "deeppro", "gsrc")


DQN_SCHEMES = ("deeppro", "gsrc")


# A trained policy also flown over the other DQN scheme's link and queue: "deeppro@gsrc" is DeepPro's link and
# queue with GSRC's policy. It tells the queue's share of the GSRC - DeepPro gap from the policy's.
SWAP_OF = {"gsrc": "deeppro@gsrc", "deeppro": "gsrc@deeppro"}


SWAPS = tuple(SWAP_OF.values())


FEEDBACK_PROACTIVE = "feedback@proactive"  # the closed-loop baseline over the DQNs' proactive link


PAPER_REDUCTIONS = {"vaqom": -40.61, "deeppro": -86.92, "gsrc": -91.51}  # Fig. Comparison (c), vs TUCF, in %


FIT = "paper-fit"


LINK_READINGS = ("single", "proactive")  # the comparison's link for TUCF and VA-QOM (the paper does not say)


LABELS = {"tucf": "TUCF", "vaqom": "VA-QOM", "deeppro": "DeepPro", "gsrc": "GSRC", "feedback": "feedback (ours)"}


EXTRA_LABELS = {"deeppro@gsrc": "DeepPro's link and queue, GSRC's policy",
                "gsrc@deeppro": "GSRC's link and queue, DeepPro's policy",
                FEEDBACK_PROACTIVE: "feedback (ours), proactive link"}


def check_preset(name: str) -> None:
    """A plan names a DQN preset that exists: :func:`gsrc_mav.rl.config.preset` raises its one error if not."""
    dqn_preset(name, 1)


def trained_episodes(name: str, episodes: int) -> int:
    """The episodes a training of the plan's budget really runs (the robust preset caps its own)."""
    return dqn_preset(name, episodes).episodes


def _seed_list(seeds: tuple[int, ...]) -> str:
    """1, 2, 3 as such; a longer run of consecutive seeds as 1-16."""
    if len(seeds) > 3 and seeds == tuple(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


# The hard points (docs/deeppro.md, "Seeds on two CPU paths", "The command in flight"): (point key, seeds,
# members), where five seeds spread beyond the aim. Section V trains more seeds there, each the best of `members`
# candidate trainings on held-out draws (DqnConfig.members). At line-nobudget (MSE below 1 m^2) one training in five
# ends at 1.7-2.3 m^2 where the rest reach 0.2-1.0: three members keep such a training only where all three are.
# fit-line was one while paper-fit lay at 100 kHz (seeds 2.3-5.7x apart); at the 500 kHz it has moved to its seeds
# lie within 1.15x, and five suffice.
HARD_POINTS: tuple[tuple[str, int, int], ...] = (("line-nobudget", 10, 3),)


@dataclass(frozen=True)
class Plan:
    """What one reproduce run does; ``quick`` shrinks every size so the whole run takes minutes."""

    runs: int = 1000
    episodes: int = 1000
    train_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    dqn_runs: int | None = None   # runs per training seed of a DQN point (default: runs)
    eval_seed: int = 0
    k_values: tuple[int, ...] = (1, 2, 3, 4, 5)
    t_rep_values: tuple[float, ...] = (1e-5, 5e-5, 1e-4, 2e-4, 3e-4, 4e-4, 5e-4)
    k_for_t_rep: int = 3
    t_rep_for_k: float = 5e-5
    fit: str | None = FIT   # the calibrated scenario whose Fig. Comparison is shown beside paper's; None: none
    quick: bool = False
    preset: str = DEFAULT_PRESET   # the DQN configuration every training uses (gsrc_mav.rl.config.preset)
    # (point key, seeds, members) where a point trains otherwise than every point: that many seeds (train_seeds
    # and the next integers after their largest: seeds_at), each the best of that many members (members_at).
    hard_points: tuple[tuple[str, int, int], ...] = HARD_POINTS

    def __post_init__(self):
        check_preset(self.preset)
        for key, n, m in self.hard_points:
            if n < len(self.train_seeds):
                raise ValueError(f"point {key!r}: {n} seeds is fewer than the {len(self.train_seeds)} training "
                                 f"seeds of every point")
            if m < 1:
                raise ValueError(f"point {key!r}: members must be >= 1, got {m}")

    def seeds_note(self) -> str:
        """The training seeds in words: "seeds 1-5 (fit-line, line-nobudget: seeds 1-10, each the best of 2
        members)"."""
        groups: dict[tuple[tuple[int, ...], int], list[str]] = {}
        for key, _, members in self.hard_points:
            if (seeds := self.seeds_at(key)) != self.train_seeds or members > 1:
                groups.setdefault((seeds, members), []).append(key)
        more = "; ".join(f"{', '.join(keys)}: seeds {_seed_list(seeds)}"
                         + (f", each the best of {m} members" if m > 1 else "")
                         for (seeds, m), keys in groups.items())
        return f"seeds {_seed_list(self.train_seeds)}" + (f" ({more})" if more else "")

    def _hard(self, key: str) -> tuple[int, int]:
        """(seeds, members) of point ``key``: a hard point's, else every point's (len(train_seeds), 1)."""
        return next(((n, m) for k, n, m in self.hard_points if k == key), (len(self.train_seeds), 1))

    def seeds_at(self, key: str) -> tuple[int, ...]:
        """The training seeds of point ``key``: train_seeds, and at a hard point as many more, counting
        on from the largest, as it asks for (so its first seeds are every point's)."""
        start = max(self.train_seeds, default=0) + 1
        return self.train_seeds + tuple(range(start, start + self._hard(key)[0] - len(self.train_seeds)))

    def members_at(self, key: str) -> int:
        """Candidate trainings per seed at point ``key`` (1 but at a hard point that asks for more)."""
        return self._hard(key)[1]

    @classmethod
    def quick_plan(cls, **kw) -> Plan:
        base = dict(runs=50, episodes=60, k_values=(1, 3, 5), t_rep_values=(1e-5, 5e-5, 2.5e-4, 5e-4), quick=True,
                    hard_points=())
        base.update({k: v for k, v in kw.items() if v is not None})
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Point:
    """One scenario of an experiment: a built-in scenario plus overrides; ``all_proactive`` for the sweeps."""

    key: str
    overrides: tuple[str, ...]
    all_proactive: bool = False
    base: str = "paper"

    def scenario(self, base_overrides: tuple[str, ...] = ()):
        from ..model.scenario import load_scenario

        sc = load_scenario(self.base, [*base_overrides, *self.overrides])
        return sc.with_all_proactive() if self.all_proactive else sc


@dataclass(frozen=True)
class Job:
    """One scheme at one point, with one training seed for a DQN scheme (None otherwise)."""

    point: Point
    scheme: str
    train_seed: int | None
    runs: int
    eval_seed: int
    episodes: int
    base_overrides: tuple[str, ...] = ()
    swap: bool = False   # also fly the trained policy over the other DQN scheme's link and queue
    preset: str = DEFAULT_PRESET
    members: int = 1     # candidate trainings per seed (DqnConfig.members; Plan.members_at)
    # The runs (first, stop) of the error-over-time curves and, where first is 0, run 0's track (error_curves);
    # None: none. Only Fig. Comparison (a, b) draws them: the array engine's summary gives every number.
    curve_runs: tuple[int, int] | None = None


def _g(x: float) -> str:
    return f"{x:g}"


def experiment_points(plan: Plan) -> dict[str, list[Point]]:
    comparison = [Point("line", ("trajectory.kind=line",)), Point("random", ("trajectory.kind=random",))]
    if plan.fit:
        comparison += [Point(f"fit-{kind}", (f"trajectory.kind={kind}",), base=plan.fit) for kind in ("line", "random")]
    # VA-QOM's unsettled budget reading (docs/design.md §3): both are reported wherever VA-QOM is shown.
    nobudget = [Point("line-nobudget", ("trajectory.kind=line", "queue.budget=false")),
                Point("random-nobudget", ("trajectory.kind=random", "queue.budget=false"))]
    k_sweep = [Point(f"k{k}-t{_g(plan.t_rep_for_k)}", (f"link.k_max={k}", f"link.t_rep={plan.t_rep_for_k!r}"), True)
               for k in plan.k_values]
    t_sweep = [Point(f"k{plan.k_for_t_rep}-t{_g(t)}", (f"link.k_max={plan.k_for_t_rep}", f"link.t_rep={t!r}"), True)
               for t in plan.t_rep_values]
    return {"comparison": comparison, "nobudget": nobudget, "k_sweep": k_sweep, "t_sweep": t_sweep}


# Runs of the error-over-time curves at a point (run 0's track among them), shared out between a DQN's training
# seeds.
TRACK_RUNS = 200


def _curve_share(runs: int, k: int, n: int) -> tuple[int, int] | None:
    """Seed k of n flies the k-th of n contiguous shares of runs 0..runs-1 (the first shares one longer): the
    seeds together fly the same draws as a fixed scheme's curve, each draw by one seed's policy. None: an empty
    share (more seeds than runs)."""
    size, extra = divmod(runs, n)
    first = k * size + min(k, extra)
    stop = first + size + (k < extra)
    return (first, stop) if stop > first else None


def _scheme_jobs(point: Point, schemes: Sequence[str], plan, base_overrides: tuple[str, ...],
                 swap: bool = False, curves: bool = False) -> list[Job]:
    jobs = []
    for s in schemes:
        dqn = s in DQN_SCHEMES
        # Run r of every scheme draws from the same stream, so a DQN's fewer runs are the first of TUCF's.
        runs = (plan.dqn_runs or plan.runs) if dqn else plan.runs
        seeds = plan.seeds_at(point.key) if dqn else (None,)
        jobs += [Job(point, s, seed, runs, plan.eval_seed, plan.episodes, base_overrides, swap and dqn, plan.preset,
                     plan.members_at(point.key) if dqn else 1,
                     _curve_share(min(runs, TRACK_RUNS), k, len(seeds)) if curves else None)
                 for k, seed in enumerate(seeds)]
    return jobs


def reproduce_jobs(plan: Plan, base_overrides: tuple[str, ...] = ()) -> list[Job]:
    exps = experiment_points(plan)
    keys = {p.key for ps in exps.values() for p in ps}
    unknown = sorted(k for k, _, _ in plan.hard_points if k not in keys)
    if unknown:
        raise ValueError(f"hard_points names no point of this plan: {', '.join(unknown)} (points: "
                         f"{', '.join(sorted(keys))})")
    jobs = []
    for p in exps["comparison"]:
        jobs += _scheme_jobs(p, SCHEMES, plan, base_overrides, swap=True, curves=True)
        jobs += _scheme_jobs(p, (FEEDBACK_PROACTIVE,), plan, base_overrides)
    for p in exps["nobudget"]:
        jobs += _scheme_jobs(p, ("vaqom", "gsrc"), plan, base_overrides)
    seen = set()
    for p in [*exps["k_sweep"], *exps["t_sweep"]]:
        if p.key not in seen:   # K_max = k_for_t_rep at T_rep = t_rep_for_k is in both sweeps
            seen.add(p.key)
            jobs += _scheme_jobs(p, SCHEMES, plan, base_overrides)
    return jobs


def _all_points(exps) -> list[Point]:
    return list({p.key: p for ps in exps.values() for p in ps}.values())


def _khz(b: float) -> str:
    return f"{b / 1e6:g} MHz" if b >= 1e6 else f"{b / 1e3:g} kHz"


def describe(point: Point, base_overrides: tuple[str, ...] = ()) -> str:
    """The assumptions that matter for a figure: scenario, B, trajectory, and the link of TUCF / VA-QOM."""
    sc = point.scenario(base_overrides)
    links = {sc.scheme(s).link for s in ("tucf", "vaqom")}
    link = "single transmission" if links == {"single"} else (
        f"proactive K_max = {sc.link.k_max}" if links == {"proactive"} else "mixed links")
    return (f"scenario {point.base}, B = {_khz(sc.channel.bandwidth_hz)}, {sc.trajectory.kind} trajectory, "
            f"TUCF/VA-QOM {link}" + ("" if point.all_proactive else f", DeepPro/GSRC K_max = {sc.link.k_max}")
            + f", T_rep = {sc.link.t_rep:g} s")
