"""A fleet: the N vehicles one BS serves, and the TTIs it gives each (docs/design.md §3, "A fleet").

Every vehicle is the paper's single UAV with its own draws (``draws.stream_key(seed, run, vehicle)``), its own
trajectory (the scenario's, moved by the vehicle's offset), its own generator, link and queue. Vehicles meet only
in the BS's TTIs: under ``parallel`` each has a command every TTI on its own channel; under ``round-robin`` TTI i
carries a command for vehicle (i - 1) mod N alone. Vehicle 0 with a zero offset is the single UAV, draw for draw.
"""

from __future__ import annotations

import numpy as np

from .scenario import Scenario
from .trajectories import TargetTrajectory


def _check(sc: Scenario, vehicle: int) -> None:
    if not 0 <= vehicle < sc.fleet.vehicles:
        raise ValueError(f"vehicle {vehicle} outside the fleet's 0..{sc.fleet.vehicles - 1}")


def offsets(sc: Scenario) -> np.ndarray:
    """(N, 3): how far each vehicle's trajectory is moved from the scenario's, metres (paper frame)."""
    f = sc.fleet
    if f.offsets is not None:
        return np.array(f.offsets, dtype=float).reshape(f.vehicles, 3)
    return np.arange(f.vehicles)[:, None] * np.asarray(f.spacing, float)[None, :]


def vehicle_target(sc: Scenario, target: TargetTrajectory, vehicle: int) -> TargetTrajectory:
    """The trajectory ``vehicle`` flies: ``target`` moved by its offset (``target`` itself where that is zero, so
    vehicle 0 flies the single UAV's waypoints bit for bit)."""
    _check(sc, vehicle)
    off = offsets(sc)[vehicle]
    if not off.any():
        return target
    return TargetTrajectory(target.waypoints + off, target.tti)


def served(sc: Scenario, vehicle: int, n_tti: int) -> np.ndarray:
    """Whether TTI i carries a command for ``vehicle``, for TTIs 0..n_tti: a bool array indexed by i (index 0,
    before the first TTI, False)."""
    _check(sc, vehicle)
    i = np.arange(n_tti + 1)
    if sc.fleet.sharing == "parallel":
        return i >= 1
    return (i >= 1) & ((i - 1) % sc.fleet.vehicles == vehicle)


__all__ = ["offsets", "vehicle_target", "served"]
