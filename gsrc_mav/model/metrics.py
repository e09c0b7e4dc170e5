"""The metric of Eq. 9 and the statistics reported beside it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .trajectories import TargetTrajectory


def sample_times(tti: float, n_tti: int, n_m: int) -> np.ndarray:
    """t = (i-1) T + j T / N_M for i = 1..N_TTI, j = 1..N_M (Eq. 9)."""
    i = np.arange(n_tti)[:, None]
    j = np.arange(1, n_m + 1)[None, :]
    return ((i + j / n_m) * tti).ravel()


def interpolate_track(times: np.ndarray, points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions of a piecewise-linear track at times t (held constant outside it)."""
    return np.column_stack([np.interp(t, times, points[:, k]) for k in range(points.shape[1])])


def squared_errors(times: np.ndarray, points: np.ndarray, target: TargetTrajectory, n_m: int) -> np.ndarray:
    """||p(t) - g(t)||^2 at the sample points of Eq. 9, shape (N_TTI * N_M,)."""
    t = sample_times(target.tti, target.n_tti, n_m)
    d = interpolate_track(times, points, t) - target.at(t)
    return np.einsum("ij,ij->i", d, d)


def mse(times: np.ndarray, points: np.ndarray, target: TargetTrajectory, n_m: int) -> float:
    """MSE of Eq. 9."""
    return float(squared_errors(times, points, target, n_m).mean())


# Two-sided 97.5 % quantiles of Student's t for 1..30 degrees of freedom; beyond 30 the normal 1.96 is within 2 %.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t975(df: float) -> float:
    """Student's t 97.5 % quantile for ``df`` degrees of freedom, a fractional df rounded down (conservative)."""
    k = max(1, math.floor(df))
    return _T975[k - 1] if k <= len(_T975) else 1.96


def ci95(values) -> float:
    """Half-width of the 95 % confidence interval of the mean (Student's t; 0 for fewer than two values)."""
    x = np.asarray(values, float)
    n = len(x)
    if n < 2:
        return 0.0
    return float(t975(n - 1) * x.std(ddof=1) / math.sqrt(n))


@dataclass(frozen=True)
class Summary:
    mse_mean: float
    mse_ci95: float
    avg_transmissions: float
    loss_rate: float
    aoi_mean: float
    aoi_p95: float
    runs: int

    def as_dict(self) -> dict:
        return {k: (round(v, 12) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def summarise(results) -> Summary:
    """Mean over runs with a 95 % CI; transmissions, losses and start-of-execution AoI pooled over commands."""
    return _summary([r.mse for r in results], results)


def summarise_fleet(per_vehicle) -> Summary:
    """A fleet's figures (docs/design.md §3, "A fleet"): run r's MSE is the mean over vehicles of each vehicle's
    Eq. 9 MSE in run r, reported as its mean over runs with a 95 % CI over runs; transmissions, losses and AoI are
    pooled over every vehicle's commands. ``per_vehicle[v][r]``: vehicle v's run r. One vehicle: its summarise."""
    runs = len(per_vehicle[0])
    if any(len(v) != runs for v in per_vehicle):
        raise ValueError("summarise_fleet: every vehicle needs the same runs")
    mses = [float(np.mean([v[r].mse for v in per_vehicle])) for r in range(runs)]
    return _summary(mses, [res for v in per_vehicle for res in v])


def _summary(mses, results) -> Summary:
    commands = sum(r.commands for r in results)
    aois = np.concatenate([np.asarray(r.aoi_at_start, float) for r in results]) if results else np.zeros(0)
    return Summary(
        mse_mean=float(np.mean(mses)),
        mse_ci95=ci95(mses),
        avg_transmissions=sum(r.transmissions for r in results) / max(commands, 1),
        loss_rate=sum(r.lost for r in results) / max(commands, 1),
        aoi_mean=float(aois.mean()) if aois.size else math.nan,
        aoi_p95=float(np.percentile(aois, 95)) if aois.size else math.nan,
        runs=len(mses),
    )
