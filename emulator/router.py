"""Routing the MAVLink way (docs/design.md §4, "The proxy as a composition"): which links a frame goes to.

mavlink.io's routing rules, as mavlink-router's ``Endpoint::accept_msg`` and ArduPilot's ``MAVLink_routing.cpp``
apply them: the source (system, component) of every frame is learnt for the side it came in on; a frame addressed
to a system (and component) goes only where that system was heard, never back where it came from; a broadcast
(target system 0, or a message without a target) goes everywhere but where it came from; a frame to a system
heard nowhere is counted and dropped, not flooded. Each vehicle link's system id is known from the start (the link
table is built with it), so a GCS may address a vehicle before the vehicle has spoken (a ``udpin`` vehicle cannot
speak first).

The target is read straight from the payload at the offsets the dialect's wire order gives (MAVLink 2 drops
trailing zero bytes: a target past the payload's end is 0).
"""

from __future__ import annotations

from . import frames as fr

_SIZE = {"char": 1, "uint8_t": 1, "int8_t": 1, "uint16_t": 2, "int16_t": 2, "uint32_t": 4, "int32_t": 4,
         "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}
BROADCAST = 0


def _target_offsets() -> dict[int, tuple[int, int | None]]:
    """msgid -> (payload offset of target_system, of target_component or None), for every message with a target."""
    out = {}
    for msgid, cls in fr.dialect.mavlink_map.items():
        if "target_system" not in cls.fieldnames:
            continue
        offsets, at = {}, 0
        for name in cls.ordered_fieldnames:
            j = cls.fieldnames.index(name)
            offsets[name] = at
            at += _SIZE[cls.fieldtypes[j]] * max(1, cls.array_lengths[j])
        out[msgid] = (offsets["target_system"], offsets.get("target_component"))
    return out


TARGETS = _target_offsets()


def source(frame, start: int = 0) -> tuple[int, int]:
    """(system, component) of the valid frame at ``start``."""
    if frame[start] == fr.MAGIC_V2:
        return frame[start + 5], frame[start + 6]
    return frame[start + 3], frame[start + 4]


def target(frame, msgid: int, start: int = 0) -> tuple[int, int]:
    """(target system, target component) of the valid frame at ``start``; (0, 0) for a broadcast."""
    ofs = TARGETS.get(msgid)
    if ofs is None:
        return BROADCAST, 0
    header = fr.HEADER_V2 if frame[start] == fr.MAGIC_V2 else fr.HEADER_V1
    length = frame[start + 1]
    base = start + header
    sys_ofs, comp_ofs = ofs
    system = frame[base + sys_ofs] if sys_ofs < length else 0
    comp = frame[base + comp_ofs] if comp_ofs is not None and comp_ofs < length else 0
    return system, comp


class Router:
    """The routes: ``links`` maps each vehicle system id to its link; sources heard on the GCS side are learnt.

    ``from_gcs(frame, msgid, start)`` gives the links a GCS side's frame goes to (a tuple, empty when it is
    dropped); ``from_vehicle(link, frame, msgid, start)`` whether a vehicle's frame goes to the GCS side.
    """

    def __init__(self, links: dict):
        self.links = dict(links)          # vehicle system id -> link
        self.all_links = tuple(self.links.values())
        self._to = {sysid: (link,) for sysid, link in self.links.items()}
        self.gcs_heard: set[tuple[int, int]] = set()
        self.gcs_systems: set[int] = set()
        self.vehicle_heard: dict[tuple[int, int], object] = {}   # (sys, comp) -> the link it came through
        self.to_unknown = 0              # frames to a system heard nowhere: counted, not sent (msg_to_unknown)
        self.vehicle_to_vehicle = 0      # a vehicle's frames addressed to another vehicle: not carried
        self.to_own_side = 0             # frames addressed back to the side they came from

    def from_gcs(self, frame, msgid: int, start: int = 0) -> tuple:
        src = source(frame, start)
        if src not in self.gcs_heard:
            self.gcs_heard.add(src)
            self.gcs_systems.add(src[0])
        system, _ = target(frame, msgid, start)
        if system == BROADCAST:
            return self.all_links
        to = self._to.get(system)
        if to is not None:
            return to          # a vehicle's system is its link's, any component (its camera, its gimbal)
        if system in self.gcs_systems:
            self.to_own_side += 1
        else:
            self.to_unknown += 1
        return ()

    def from_vehicle(self, link, frame, msgid: int, start: int = 0) -> bool:
        src = source(frame, start)
        if src not in self.vehicle_heard:
            self.vehicle_heard[src] = link
        system, comp = target(frame, msgid, start)
        if system == BROADCAST:
            return True
        if (system, comp) in self.gcs_heard or (comp == 0 and system in self.gcs_systems):
            return True
        if system in self.links or (system, comp) in self.vehicle_heard:
            if self.links.get(system) is link:
                self.to_own_side += 1
            else:
                self.vehicle_to_vehicle += 1
            return False
        self.to_unknown += 1
        return False

    def summary(self) -> dict:
        return {"vehicles": sorted(self.links), "gcs_sources": sorted(self.gcs_heard),
                "vehicle_sources": sorted(self.vehicle_heard), "to_unknown": self.to_unknown,
                "vehicle_to_vehicle": self.vehicle_to_vehicle, "to_own_side": self.to_own_side}
