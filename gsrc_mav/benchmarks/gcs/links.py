"""The links measured side by side: a radio preset each (the realistic scenario's overrides, for both processes),
and SiK with the A2G channel on its air packets with the UAV at the paper's p_0 and near the disk's edge."""

from __future__ import annotations

from dataclasses import dataclass, field

from ...model.scenario import Trajectory, load_scenario

P0 = Trajectory().p0                              # the paper's p_0
EDGE = (Trajectory().radius - 20.0, 0.0, P0[2])   # 20 m inside the disk's edge

# The links measured side by side: name -> scenario overrides (the realistic scenario, both processes).
CHANNEL_ON_AIR = ("radio.gcs.channel=true", "radio.vehicle.channel=true")
LINKS: dict[str, tuple[str, ...]] = {
    "clean": (),
    "sik": ("radio.preset=sik",),
    "sik-lossy": ("radio.preset=sik-lossy",),
    "elrs": ("radio.preset=elrs",),
    "sik-a2g-p0": ("radio.preset=sik", *CHANNEL_ON_AIR, f"trajectory.p0=[{P0[0]:g}, {P0[1]:g}, {P0[2]:g}]"),
    "sik-a2g-edge": ("radio.preset=sik", *CHANNEL_ON_AIR,
                     f"trajectory.p0=[{EDGE[0]:g}, {EDGE[1]:g}, {EDGE[2]:g}]"),
}
OPS = ("params", "mission50", "mission200", "commands")


@dataclass
class LinkSpec:
    name: str
    overrides: tuple[str, ...]
    radio: object = field(default=None)


def link_spec(name: str, extra: tuple[str, ...] = ()) -> LinkSpec:
    overrides = LINKS[name] + tuple(extra)
    return LinkSpec(name, overrides, load_scenario("realistic", list(overrides)).radio)
