"""Scenarios: typed, validated once at the edge, immutable afterwards.

A scenario is a YAML mapping whose sections mirror the dataclasses below. Every field has a default taken from
the paper (or, where the paper is silent, from docs/design.md §3), a type, an allowed range and a help line. Loading
rejects unknown keys, wrong types and out-of-range values with a :class:`ScenarioError` that names the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

BUILTIN_DIR = Path(__file__).parents[1] / "scenarios"


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the offending field."""

    def __init__(self, field_path: str, message: str):
        self.field_path = field_path
        super().__init__(f"{field_path}: {message}" if field_path else message)


def spec(default: Any = dataclasses.MISSING, *, help: str, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False, choices: Sequence[Any] | Callable[[], Sequence[Any]] | None = None,
         factory: Any = None):
    """A dataclass field carrying its validation rules and help line. ``choices`` may be a function giving them
    when a value is checked: the names in a registry, including those registered after import."""
    meta = {"help": help, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# Al-Hourani et al., "Optimal LAP Altitude for Maximum Coverage", IEEE WCL 2014, Table I: (a, b, eta_LoS, eta_NLoS).
ENVIRONMENTS: dict[str, tuple[float, float, float, float]] = {
    "suburban": (4.88, 0.43, 0.1, 21.0),
    "urban": (9.61, 0.16, 1.0, 20.0),
    "dense_urban": (12.08, 0.11, 1.6, 23.0),
    "highrise_urban": (27.23, 0.08, 2.3, 34.0),
}


@dataclass(frozen=True)
class Timing:
    tti: float = spec(1e-3, help="T, the TTI length in seconds (paper: 1 ms)", lo=0.0, lo_open=True, hi=10.0)
    n_tti: int = spec(99, help="N_TTI, TTIs per episode (paper: 99)", lo=1, hi=1_000_000)
    n_m: int = spec(9, help="N_M, MSE sample points per TTI, Eq. 9 (paper: 9)", lo=1, hi=10_000)


@dataclass(frozen=True)
class Channel:
    environment: str = spec("urban", help="Al-Hourani preset filling a, b, eta_los_db, eta_nlos_db left unset",
                            choices=tuple(ENVIRONMENTS))
    a: float | None = spec(None, help="a of Eq. 2 (ours, urban: 9.61)", lo=0.0, lo_open=True, hi=1000.0)
    b: float | None = spec(None, help="b of Eq. 2 (ours, urban: 0.16)", lo=0.0, lo_open=True, hi=100.0)
    eta_los_db: float | None = spec(None, help="eta_LoS of Eq. 1 in dB (ours, urban: 1)", lo=0.0, hi=200.0)
    eta_nlos_db: float | None = spec(None, help="eta_NLoS of Eq. 1 in dB (ours, urban: 20)", lo=0.0, hi=200.0)
    carrier_hz: float = spec(5e9, help="f_c, carrier frequency in Hz (paper: 5 GHz)", lo=1e6, hi=1e12)
    alpha: float = spec(2.0, help="path-loss exponent alpha of Eq. 1 (ours: 2)", lo=1.0, hi=8.0)
    power_dbm: float = spec(18.0, help="P, transmit power in dBm (paper: 18)", lo=-100.0, hi=100.0)
    noise_dbm: float = spec(-104.0, help="sigma^2, noise power in dBm (paper: -104)", lo=-250.0, hi=50.0)
    gamma_th_db: float = spec(5.5, help="gamma_th, decoding SNR threshold in dB, Eq. 5 (paper: 5.5)",
                              lo=-50.0, hi=100.0)
    bandwidth_hz: float = spec(1e6, help="B, bandwidth in Hz for t_CC of Eq. 4 (ours: 1 MHz)",
                               lo=0.0, lo_open=True, hi=1e18)
    n_cc_bytes: int = spec(104, help="N_CC, size of one C&C datum in bytes (paper: 104)", lo=1, hi=1_000_000)
    bs_position: tuple[float, float, float] = spec((0.0, 0.0, 0.0), help="BS position (x, y, z) in metres, paper "
                                                   "frame z up (ours: origin)")

    def __post_init__(self):
        a, b, los, nlos = ENVIRONMENTS[self.environment]
        # The preset fills only what the scenario left unset, so an explicit value always wins.
        for name, value in (("a", a), ("b", b), ("eta_los_db", los), ("eta_nlos_db", nlos)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)


@dataclass(frozen=True)
class Link:
    k_max: int = spec(3, help="K_max, repetitions per command for schemes with link 'proactive' (ours: 3)",
                      lo=1, hi=1000)
    t_rep: float = spec(5e-5, help="T_rep, period between repetitions in seconds (paper sweep base: 5e-5)",
                        lo=0.0, hi=10.0)
    # Unset (None) by default, so the digests of scenarios without a trace stay valid (Scenario.digest).
    trace: str | None = spec(None, help="a link trace (gsrc-mav linktrace, docs/linktrace.md) replayed on the C&C "
                             "downlink: a transmission the channel decodes is also lost where the trace's loss "
                             "process says so (event engine; path relative to the scenario file)")
    trace_source: tuple[int, int] | None = spec(None, help="link.trace: the source [system, component] whose loss "
                                                "is replayed (default: the one with the most frames expected)",
                                                lo=0, hi=255)
    trace_end: str | None = spec(None, help="link.trace: past the trace's end, loop (the default), clean (nothing "
                                 "lost) or lost (everything lost)", choices=("loop", "clean", "lost"))


@dataclass(frozen=True)
class Queue:
    q_max: int = spec(10, help="Q_max of the vaqom queue (paper: 10); the latest queue always holds 1",
                      lo=1, hi=100_000)
    budget: bool = spec(True, help="each command executes for at most T, then leaves the queue (docs/design.md §3)")


def _paper_velocities() -> tuple[float, ...]:
    return tuple(float(v) for v in range(-5000, 5001, 1000))


@dataclass(frozen=True)
class Actions:
    vx: tuple[float, ...] = spec(help="V^X, allowed x velocities in m/s (paper: -5000..5000 step 1000)",
                                 factory=_paper_velocities)
    vy: tuple[float, ...] = spec(help="V^Y, allowed y velocities in m/s (paper: -5000..5000 step 1000)",
                                 factory=_paper_velocities)
    vz: tuple[float, ...] = spec((0.0,), help="V^Z, allowed z velocities in m/s (paper: {0})")


@dataclass(frozen=True)
class Trajectory:
    kind: str = spec("line", help="target trajectory: line, random, csv (one waypoint per TTI), plan (a "
                     "QGroundControl .plan flown at `speed`), tlog or ulog (a logged flight's track)",
                     choices=("line", "random", "csv", "plan", "tlog", "ulog"))
    p0: tuple[float, float, float] = spec((80.0, 80.0, 20.0), help="p_0 = g_0, start position in metres "
                                          "(paper: (80, 80, 20))")
    velocity: tuple[float, float, float] = spec((3000.0, 2000.0, 0.0), help="line: target velocity in m/s "
                                                "(ours: (3000, 2000, 0))")
    seed: int = spec(7, help="random: seed of the target trajectory (fixed across Monte Carlo runs)", lo=0)
    radius: float = spec(500.0, help="R, horizontal disk radius around the BS in metres (ours: 500)",
                         lo=0.0, lo_open=True, hi=1e7)
    file: str | None = spec(None, help="csv/plan/tlog/ulog: path of the waypoint file or flight log (relative to "
                            "the scenario file)")
    speed: float | None = spec(None, help="plan: ground speed along the mission in m/s (default: |velocity|)",
                               lo=0.0, lo_open=True, hi=1e7)
    # The log fields default to None (unset) so that the digests of scenarios without them, and so the shipped
    # checkpoints, stay valid (Scenario.digest).
    position: str | None = spec(None, help="tlog/ulog: local (LOCAL_POSITION_NED, vehicle_local_position) or "
                                "global (GLOBAL_POSITION_INT, vehicle_global_position); default: local where the "
                                "log holds it", choices=("local", "global"))
    system: int | None = spec(None, help="tlog: the MAVLink system id whose positions are read (default: the only "
                              "one that sends them)", lo=1, hi=255)
    instance: int | None = spec(None, help="ulog: the topic's instance, its multi_id (default: the only one)",
                                lo=0, hi=255)
    start: float | None = spec(None, help="tlog/ulog: g_0 is the track at this many log seconds after its first "
                               "position (default: 0)", lo=0.0, hi=1e7)
    end: float | None = spec(None, help="tlog/ulog: g_N_TTI is the track at this log second, the window spread "
                             "evenly over the episode (default: start + N_TTI T, log time as emulated time)",
                             lo=0.0, lo_open=True, hi=1e7)
    max_gap: float | None = spec(None, help="tlog/ulog: the longest time between two positions inside the window, "
                                 "log seconds, else refused (default: 1)", lo=0.0, lo_open=True, hi=1e7)
    fit: bool | None = spec(None, help="tlog/ulog: a track that leaves the disk R is scaled into it horizontally "
                            "about the BS (default: refused)")


# How the BS shares its TTIs among the fleet's vehicles (docs/design.md §3, "A fleet"): ``parallel``, every vehicle
# a command every TTI on its own channel; ``round-robin``, one vehicle per TTI, vehicle v in TTIs i with
# (i - 1) mod N = v.
SHARING = ("parallel", "round-robin")


@dataclass(frozen=True)
class Fleet:
    """N vehicles served by one BS, each with its own draws, trajectory, generator, link and queue; N = 1 is the
    paper's single UAV."""

    vehicles: int = spec(1, help="N, the vehicles the BS serves (paper: 1)", lo=1, hi=4096)
    sharing: str = spec("parallel", help="how the BS shares its TTIs: parallel (every vehicle a command every TTI, "
                        "each on its own channel) or round-robin (one vehicle per TTI: vehicle v in TTIs i with "
                        "(i - 1) mod N = v)", choices=SHARING)
    spacing: tuple[float, float, float] = spec((0.0, 0.0, 5.0), help="vehicle v flies the scenario's trajectory "
                                               "moved by v * spacing, metres (ours: 5 m apart in height)")
    offsets: tuple[tuple[float, float, float], ...] | None = spec(
        None, help="instead of spacing: each vehicle's move of the trajectory, [[dx, dy, dz], ...], one per vehicle")

    def __post_init__(self):
        if self.offsets is not None and len(self.offsets) != self.vehicles:
            raise ScenarioError("offsets", f"{len(self.offsets)} offsets for {self.vehicles} vehicles; give one "
                                "per vehicle")


@dataclass(frozen=True)
class Emulation:
    time_scale: float = spec(100.0, help="wall seconds per emulated second in the socket system (ours: 100; 1 for "
                                         "real autopilots)",
                             lo=0.0, lo_open=True, hi=1e6)
    frames: str = spec("cc", help="frames the proxy sends through the channel: cc (C&C only, the rest unimpaired) or "
                       "all (every frame, both ways: loss and delay); each direction keeps its order either way",
                       choices=("cc", "all"))


# Radio presets (docs/radio.md gives each number's source). "clean" is no radio: the link of docs/design.md §4.
# SiK: ArduPilot/SiK Firmware/radio (parameters.c: 57 600 baud serial, 64 kbps air, MAX_WINDOW 131 ms; serial.c:
# 1850 B serial-to-air buffer; radio.h: 252 B packets; tdm.c: TDM). sik-lossy adds Gilbert-Elliott bursts whose
# numbers are ours (no published burst figures for 433/915 MHz telemetry radios). elrs: ArduPilot's SITL ELRS
# simulator (libraries/SITL/SIM_ELRS.cpp): 500 B/s each way, 2048 B buffers, RADIO_STATUS at 100 Hz.
RADIO_PRESETS: dict[str, dict[str, Any]] = {
    "clean": {},
    "sik": {"serial_baud": 57600, "air_rate_bps": 64000.0, "packet_bytes": 252, "tdm": True, "max_window_s": 0.131,
            "status_hz": 0.0, "side": {"buffer_bytes": 1850, "serial_out_bytes": 645, "channel": False,
                                       "gemodel": (0.0, 1.0, 0.0, 0.0), "outages": (), "byte_loss_pct": 0.0}},
    "sik-lossy": {"serial_baud": 57600, "air_rate_bps": 64000.0, "packet_bytes": 252, "tdm": True,
                  "max_window_s": 0.131, "status_hz": 0.0,
                  "side": {"buffer_bytes": 1850, "serial_out_bytes": 645, "channel": False,
                           "gemodel": (0.01, 0.25, 1.0, 0.0), "outages": (), "byte_loss_pct": 0.0}},
    "elrs": {"serial_baud": 0, "air_rate_bps": 4000.0, "packet_bytes": 280, "tdm": False, "max_window_s": 0.131,
             "status_hz": 100.0, "side": {"buffer_bytes": 2048, "serial_out_bytes": 2048, "channel": False,
                                          "gemodel": (0.0, 1.0, 0.0, 0.0), "outages": (), "byte_loss_pct": 0.0}},
}


@dataclass(frozen=True)
class RadioSide:
    """One radio's settings: its air queue (frames from its side wait there) and the loss of the air packets it
    sends. Unset fields (null) take the preset's value."""

    buffer_bytes: int | None = spec(None, help="bytes the air queue holds; a frame that does not fit is dropped "
                                    "whole (sik: 1850, serial.c; elrs: 2048)", lo=1, hi=1 << 24)
    serial_out_bytes: int | None = spec(None, help="bytes this radio's serial-out buffer holds (what it received, "
                                        "waiting for its device's serial line); a frame that does not fit is "
                                        "dropped (sik: 645, serial.c; elrs: 2048)", lo=1, hi=1 << 24)
    channel: bool | None = spec(None, help="each air packet crosses the scenario's A2G channel at the UAV's live "
                                "position (Eqs. 1-5: lost unless SNR > gamma_th); off in the presets: C&C frames "
                                "cross it in Alg. 3 already")
    gemodel: tuple[float, float, float, float] | None = spec(
        None, help="Gilbert-Elliott bursts per air packet, netem's `loss gemodel p r 1-h 1-k`: p = P(good->bad), "
        "r = P(bad->good), 1-h = loss in bad, 1-k = loss in good (off: [0, 1, 0, 0])")
    outages: tuple[tuple[float, float], ...] | None = spec(
        None, help="scripted outages [[start, duration], ...] in emulated seconds from t = 0: every air packet "
        "sent in one is lost")
    byte_loss_pct: float | None = spec(None, help="percent of bytes lost, as ArduPilot's SIM_UART_LOSS; a frame "
                                       "with a lost byte is lost", lo=0.0, hi=100.0)

    def __post_init__(self):
        if self.gemodel is not None:
            for name, v in zip(("p", "r", "1-h", "1-k"), self.gemodel):
                if not 0.0 <= v <= 1.0:
                    raise ScenarioError(f"gemodel.{name}", f"{v!r} is not a probability (0..1)")
            if self.gemodel[0] > 0 and self.gemodel[1] == 0:
                raise ScenarioError("gemodel.r", "r = 0 with p > 0 never leaves the bad state")
        for j, (start, duration) in enumerate(self.outages or ()):
            if not duration > 0 or not math.isfinite(start):
                raise ScenarioError(f"outages[{j}]", f"[{start!r}, {duration!r}]: duration must be > 0")


@dataclass(frozen=True)
class Radio:
    """A telemetry radio between the proxy's sides (docs/radio.md); ``clean`` is none (docs/design.md §4)."""

    preset: str = spec("clean", help="clean (no radio: today's link, exactly), sik, sik-lossy or elrs; the other "
                       "fields, left unset, take the preset's values", choices=tuple(RADIO_PRESETS))
    serial_baud: int | None = spec(None, help="serial rate between each device and its radio, baud, 10 bits a "
                                   "byte (sik: 57600; 0: no serial limit)", lo=0, hi=100_000_000)
    air_rate_bps: float | None = spec(None, help="air rate in bits per second (sik: 64000; elrs: 4000 = 500 B/s)",
                                      lo=0.0, lo_open=True, hi=1e9)
    packet_bytes: int | None = spec(None, help="largest air packet; whole MAVLink frames are packed into it "
                                    "(sik: 252, radio.h)", lo=16, hi=65535)
    tdm: bool | None = spec(None, help="SiK's TDM: the sides take turns on the air, an idle side yields (tdm.c); "
                            "false: full duplex")
    max_window_s: float | None = spec(None, help="TDM: the longest transmit window, seconds (sik: MAX_WINDOW "
                                      "131 ms)", lo=0.0, lo_open=True, hi=10.0)
    status_hz: float | None = spec(None, help="RADIO_STATUS to each side per emulated second; 0: one each time "
                                   "that side's HEARTBEAT enters its radio, as SiK does (elrs: 100)", lo=0.0, hi=1e4)
    gcs: RadioSide = spec(help="the ground radio: frames from the GCS side", factory=RadioSide)
    vehicle: RadioSide = spec(help="the air radio: frames from the vehicle side", factory=RadioSide)

    def __post_init__(self):
        preset = RADIO_PRESETS[self.preset]
        if not preset:
            for f in fields(self):
                default = f.default_factory() if f.default is dataclasses.MISSING else f.default
                if f.name != "preset" and getattr(self, f.name) != default:
                    raise ScenarioError(f.name, "the clean preset has no radio; pick a radio preset (sik, "
                                        "sik-lossy, elrs) to set radio fields")
            return
        # The preset fills only what the scenario left unset, so an explicit value always wins.
        for name, value in preset.items():
            if name != "side" and getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for side in ("gcs", "vehicle"):
            cfg = getattr(self, side)
            fill = {k: v for k, v in preset["side"].items() if getattr(cfg, k) is None}
            object.__setattr__(self, side, dataclasses.replace(cfg, **fill))

    @property
    def enabled(self) -> bool:
        return bool(RADIO_PRESETS[self.preset])


@dataclass(frozen=True)
class SchemeSpec:
    """A scheme is a composition generator x link x queue (docs/design.md §3), never a copy of code."""

    generator: str = spec("planned", help="C&C generator: planned, feedback, dqn, or one registered with "
                          "gsrc_mav.register_generator", choices=lambda: _registered("generators", "GENERATORS"))
    link: str = spec("single", help="single (K_max = 1) or proactive (link.k_max, link.t_rep)",
                     choices=("single", "proactive"))
    queue: str = spec("latest", help="receiver queue: latest (TUCF), vaqom (Alg. 4), hold (a plain autopilot's: "
                      "the newest setpoint until the next), or one registered with gsrc_mav.model.queues."
                      "register_queue", choices=lambda: _registered("queues", "QUEUES"))


def _registered(module: str, registry: str) -> tuple[str, ...]:
    """The names in a model registry, read when a scheme is checked (the registries' modules import this one)."""
    import importlib

    return tuple(getattr(importlib.import_module(f"{__package__}.{module}"), registry))


PAPER_SCHEMES: dict[str, SchemeSpec] = {
    "tucf": SchemeSpec("planned", "single", "latest"),
    "vaqom": SchemeSpec("planned", "single", "vaqom"),
    "deeppro": SchemeSpec("dqn", "proactive", "latest"),
    "gsrc": SchemeSpec("dqn", "proactive", "vaqom"),
}

# Built-in schemes: the paper's four, and beyond the paper the closed-loop baseline the paper omits.
BUILTIN_SCHEMES: dict[str, SchemeSpec] = {**PAPER_SCHEMES, "feedback": SchemeSpec("feedback", "single", "latest")}


@dataclass(frozen=True)
class Scenario:
    name: str = spec("paper", help="a label for reports")
    timing: Timing = spec(help="T, N_TTI, N_M", factory=Timing)
    channel: Channel = spec(help="the air-to-ground channel, Eqs. 1-5", factory=Channel)
    link: Link = spec(help="the proactive repetition scheme, Alg. 3", factory=Link)
    queue: Queue = spec(help="receiver queues", factory=Queue)
    actions: Actions = spec(help="the velocity sets V^X, V^Y, V^Z", factory=Actions)
    trajectory: Trajectory = spec(help="the target trajectory g", factory=Trajectory)
    fleet: Fleet = spec(help="the vehicles the BS serves and how it shares its TTIs", factory=Fleet)
    emulation: Emulation = spec(help="socket-mode clock", factory=Emulation)
    radio: Radio = spec(help="a telemetry radio between the proxy's sides (docs/radio.md; socket system only)",
                        factory=Radio)
    schemes: Mapping[str, SchemeSpec] = spec(help="named compositions; the paper's four are built in",
                                             factory=lambda: dict(BUILTIN_SCHEMES))
    base_dir: str = field(default=".", metadata={"help": "folder relative paths resolve against", "internal": True})

    def __post_init__(self):
        if (self.link.k_max - 1) * self.link.t_rep > self.timing.tti * (1 + 1e-9):
            raise ScenarioError("link.k_max", f"(k_max - 1) * t_rep = {(self.link.k_max - 1) * self.link.t_rep:g} s "
                                        f"exceeds T = {self.timing.tti:g} s (Alg. 3)")
        if self.radio.enabled and self.link.trace is not None:
            raise ScenarioError("link.trace", f"with radio.preset {self.radio.preset}: a replayed trace is a link of "
                                "its own (emulator/tracelink.py), not yet one side of a radio; use one of them")
        if self.radio.enabled and self.emulation.frames == "all":
            raise ScenarioError("emulation.frames", f"all with radio.preset {self.radio.preset}: the radio carries "
                                "every frame already; its A2G channel is radio.gcs.channel / radio.vehicle.channel")
        lk = self.link
        if lk.trace is None:
            for name in ("trace_source", "trace_end"):
                if getattr(lk, name) is not None:
                    raise ScenarioError(f"link.{name}", "needs link.trace")
        else:
            # linktrace imports this module, hence here
            from .linktrace import load_trace

            load_trace(self.resolve_path(lk.trace)).source(lk.trace_source)
        tr = self.trajectory
        if tr.kind in ("csv", "plan", "tlog", "ulog") and not tr.file:
            raise ScenarioError("trajectory.file", f"required when trajectory.kind is {tr.kind}")
        if tr.end is not None and tr.end <= (tr.start or 0.0):
            raise ScenarioError("trajectory.end", f"{tr.end!r} s is not after trajectory.start ({tr.start or 0.0!r} s)")
        for axis in ("vx", "vy", "vz"):
            values = getattr(self.actions, axis)
            if not values:
                raise ScenarioError(f"actions.{axis}", "must hold at least one velocity")
            if len(set(values)) != len(values):
                raise ScenarioError(f"actions.{axis}", "velocities must be distinct")

    # ---- derived values -------------------------------------------------------------------------
    def scheme(self, name: str) -> SchemeSpec:
        try:
            return self.schemes[name]
        except KeyError:
            raise ScenarioError("scheme", f"unknown scheme {name!r}; known: {', '.join(self.schemes)}") from None

    def k_max_of(self, scheme: SchemeSpec) -> int:
        return self.link.k_max if scheme.link == "proactive" else 1

    def with_all_proactive(self) -> Scenario:
        """The sweeps of Figs. MSE_K_T and Ave_MSE apply the same K_max and T_rep to every scheme."""
        return dataclasses.replace(
            self, schemes={n: dataclasses.replace(s, link="proactive") for n, s in self.schemes.items()})

    def resolve_path(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    def digest(self) -> str:
        """A hash of the model-relevant scenario (the socket clock excluded), for checkpoints.

        Unset optional fields (None) are left out, so adding an optional field later keeps old digests valid.
        """
        blob = json.dumps(digested(self.to_dict()), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


# The sections of a scenario that change no simulator number, so no digest: the name, the socket clock, the socket
# system's radio, and the fleet (a fleet's vehicle is the single UAV's model: one checkpoint serves each).
UNDIGESTED = ("name", "emulation", "radio", "fleet")


def digested(d: dict[str, Any]) -> dict[str, Any]:
    """What :meth:`Scenario.digest` hashes of a scenario's ``to_dict()`` (also one stored in a checkpoint's JSON)."""
    return {k: v for k, v in _drop_none(d).items() if k not in UNDIGESTED}


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    return obj


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in fields(obj) if not f.metadata.get("internal")}
    if isinstance(obj, Mapping):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [_to_plain(v) for v in obj]
    return obj


# ---- loading and validation ----------------------------------------------------------------------

def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, path: str, meta: Mapping[str, Any]) -> Any:
    import typing

    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], path, meta)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ScenarioError(path, f"expected a mapping, got {type(value).__name__}")
        return _build(tp, value, path)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(path, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_coerce(v, args[0], f"{path}[{i}]", meta) for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                raise ScenarioError(path, f"expected {len(args)} values, got {len(value)}")
            items = [_coerce(v, a, f"{path}[{i}]", meta) for i, (v, a) in enumerate(zip(value, args))]
        return tuple(items)
    if origin in (Mapping, dict) or tp is Mapping:
        raise AssertionError("mappings are handled by their owner")
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ScenarioError(path, f"expected an integer, got {value!r}")
        _check_range(value, path, meta)
        return value
    if tp is float:
        if isinstance(value, str):
            # PyYAML (YAML 1.1) reads 5.0e9 as a string; it needs 5.0e+9. Accept the common spelling.
            try:
                value = float(value)
            except ValueError:
                raise ScenarioError(path, f"expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(path, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(path, f"expected a finite number, got {value!r}")
        _check_range(value, path, meta)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(path, f"expected a string, got {value!r}")
        choices = meta.get("choices")
        if callable(choices):
            choices = choices()
        if choices and value not in choices:
            raise ScenarioError(path, f"{value!r} is not one of {', '.join(map(str, choices))}")
        return value
    raise AssertionError(f"unhandled type {_type_name(tp)} at {path}")


def _check_range(value: float, path: str, meta: Mapping[str, Any]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        raise ScenarioError(path, f"{value!r} is out of range ({'>' if meta.get('lo_open') else '>='} {lo:g})")
    if hi is not None and value > hi:
        raise ScenarioError(path, f"{value!r} is out of range (<= {hi:g})")


def _build(cls: type, data: Mapping[str, Any], prefix: str = "", extra: Mapping[str, Any] | None = None):
    import typing

    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls) if not f.metadata.get("internal")}
    kwargs: dict[str, Any] = dict(extra or {})
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if key not in known:
            raise ScenarioError(path, f"unknown field; known: {', '.join(known)}")
        tp = hints[key]
        if key == "schemes" and cls is Scenario:
            kwargs[key] = _build_schemes(value, path)
        else:
            kwargs[key] = _coerce(value, tp, path, known[key].metadata)
    try:
        return cls(**kwargs)
    except ScenarioError as e:
        if prefix and not e.field_path.startswith(prefix):
            raise ScenarioError(f"{prefix}.{e.field_path}", str(e).split(": ", 1)[-1]) from None
        raise


def _build_schemes(value: Any, path: str) -> dict[str, SchemeSpec]:
    if not isinstance(value, Mapping):
        raise ScenarioError(path, "expected a mapping of scheme name to {generator, link, queue}")
    schemes = dict(BUILTIN_SCHEMES)
    for name, body in value.items():
        if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
            raise ScenarioError(f"{path}.{name}", "scheme names are letters, digits, - and _")
        if not isinstance(body, Mapping):
            raise ScenarioError(f"{path}.{name}", "expected a mapping with generator, link, queue")
        base = dataclasses.asdict(schemes.get(name, SchemeSpec()))
        base.update(body)
        schemes[name] = _build(SchemeSpec, base, f"{path}.{name}")
    return schemes


def builtin_names() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ScenarioError("scenario", f"no such file: {path}") from None
    except OSError as e:
        raise ScenarioError("scenario", f"cannot read {path}: {e.strerror}") from None
    except UnicodeDecodeError as e:     # a binary file given by mistake
        raise ScenarioError("scenario", f"{path} is not UTF-8 text (byte {e.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ScenarioError("scenario", f"{path} is not valid YAML{where}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ScenarioError("scenario", f"{path} must hold a mapping at the top level")
    return data


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Apply one ``--set a.b=value`` to the raw mapping; the value is parsed as YAML (numbers, lists, booleans)."""
    if "=" not in assignment:
        raise ScenarioError("--set", f"expected key=value, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ScenarioError("--set", f"bad field name {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        raise ScenarioError(key, f"cannot parse value {raw!r}") from None
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ScenarioError(key, f"{part} is not a section")
        node = child
    node[parts[-1]] = value


def load_scenario(name_or_file: str | None = None, overrides: Sequence[str] = ()) -> Scenario:
    """Load a built-in scenario by name or a YAML file, apply ``--set`` overrides, validate."""
    name_or_file = name_or_file or "paper"
    path = Path(name_or_file)
    builtin = BUILTIN_DIR / f"{name_or_file}.yaml"
    if not path.suffix and builtin.exists():
        path = builtin
    elif not path.exists() and not path.suffix:
        raise ScenarioError("scenario", f"unknown scenario {name_or_file!r}; built in: {', '.join(builtin_names())}")
    data = _read_yaml(path)
    for assignment in overrides:
        apply_override(data, assignment)
    base_dir = str(path.parent.resolve()) if path != builtin else "."
    return _build(Scenario, data, extra={"base_dir": base_dir})


def scenario_from_dict(data: Mapping[str, Any], base_dir: str = ".") -> Scenario:
    return _build(Scenario, dict(data), extra={"base_dir": base_dir})


def field_help(cls: type = Scenario, prefix: str = "") -> list[tuple[str, str, str]]:
    """(field, default, help) rows for every scenario field: docs/scenarios.md's table is generated from this."""
    import typing

    rows = []
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        if f.metadata.get("internal"):
            continue
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(field_help(tp, path + "."))
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, Mapping):
            default = ", ".join(BUILTIN_SCHEMES)
        rows.append((path, json.dumps(_to_plain(default)) if not isinstance(default, str) else default,
                     f.metadata["help"]))
    return rows
