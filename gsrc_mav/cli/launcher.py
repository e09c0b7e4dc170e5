"""``gsrc-mav up``: one emulated run over real sockets -- vehicle, proxy and BS as three processes on loopback.

The launcher picks free loopback ports, starts the children with ``sys.executable -m gsrc_mav ...`` without an
epoch, watches them, stops them at the end (or on a signal, or when one dies), and leaves the run directory of
docs/design.md §5. The shared clock's epoch (t = 0) is fixed by the BS once its handshake is done, so however slow
the children are to start (a loaded machine, a DQN importing torch) none is late for it: the BS announces it in
SYSTEM_TIME, which the proxy and the vehicle read on the way (docs/design.md §2), and prints it on its
``gsrc-mav bs: epoch ...`` line, where the launcher learns it for the run state, the stop time and the dashboard.
``lead`` only sets the earliest t = 0 (wall seconds after launch; 0: as soon as the handshake is done), so a run
fails to start only when a child fails. The run directory:

    scenario.yaml     the resolved scenario        trace.jsonl    the proxy's per-command link trace
    track.jsonl       the vehicle's track          summary.json   what ``--json`` prints
    proxy-gcs.tlog, proxy-vehicle.tlog             pymavlink telemetry logs (mavlogdump.py reads them)
    bs.jsonl, bs.json, proxy.json, vehicle.json    each child's own record; bs.log, proxy.log, vehicle.log its stderr

The MSE is Eq. 9 on the vehicle's track against the scenario's target, from
:func:`gsrc_mav.model.metrics.squared_errors`, which the simulator's score averages too (a partial run is scored over
the sample points its track reaches). Nothing here prints: a caller passes ``on_tick`` to watch (the dashboard).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..model.fleet import served, vehicle_target
from ..model.metrics import sample_times, squared_errors
from ..model.scenario import Scenario
from ..model.trajectories import build_trajectory
from ..records import TraceLine, percentiles, read_json, read_jsonl, vehicle_file, write_json_atomic

RUN_FILES = ("scenario.yaml", "trace.jsonl", "track.jsonl", "summary.json", "proxy-gcs.tlog", "proxy-vehicle.tlog",
             "bs.jsonl", "bs.json", "proxy.json", "vehicle.json", "bs.log", "proxy.log", "vehicle.log")
# A fleet's per-vehicle files (docs/design.md §5): track-<sysid>.jsonl, vehicle-<sysid>.json, proxy-vehicle-<sysid>.tlog
# and one log per vehicle process, vehicle-<first sysid>.log.
FLEET_FILES = ("track-*.jsonl", "vehicle-*.json", "proxy-vehicle-*.tlog", "vehicle-*.log")
POLL = 0.05                 # wall seconds between looks at the children
STOP_GRACE = 5.0            # wall seconds a child gets to exit after SIGTERM before it is killed
END_MARGIN = 0.3            # wall seconds past t = N_TTI T before the vehicle is stopped (its last report goes out)
# The proxy stops itself once N_TTI commands are delivered or lost; if one never reached it (a datagram dropped on
# the way in), it is stopped this long after the end instead: by then every command in it has long been settled.
PROXY_GRACE = 2.0
BS_EPOCH_LINE = re.compile(r"^gsrc-mav bs: epoch (\S+) ", re.M)   # printed by gsrc_mav/cli/commands/bs.py


class LaunchError(RuntimeError):
    """The run could not be started (a run directory that cannot be written, no free port)."""


@dataclass(frozen=True)
class UpConfig:
    scenario_arg: str = "paper"                # passed on to every child, so all three load the same scenario
    overrides: tuple[str, ...] = ()
    scheme: str = "tucf"
    seed: int = 0
    out: str | None = None                     # the run directory; None: runs/<UTC time>-<scheme>-s<seed>
    checkpoint: str | None = None
    lead: float = 0.0                          # t = 0 no earlier than this many wall seconds after launch
    handshake_timeout: float = 15.0            # the BS's, wall seconds from its start-up to the vehicle's ACKs
    failsafe_timeout: float = 3.0              # the vehicle's, wall seconds (0: off)
    extra_timeout: float = 30.0                # wall seconds past the expected end before the run is abandoned
    bs_args: tuple[str, ...] = ()              # more arguments for the BS (tests: --handshake-delay)
    per_process: int = 1                       # a fleet's vehicles hosted per vehicle process (vehicle --count)


@dataclass
class Child:
    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    returncode: int | None = None
    stopped: bool = False                      # we asked it to stop (its exit code then does not count as a death)

    def last_line(self) -> str:
        """The last line the child wrote (its stderr), unless that is its start-up banner: a child killed by a
        signal wrote nothing after it, and the banner is no error. '' if there is none."""
        try:
            lines = [ln.strip() for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        if len(lines) == 1 and lines[0].startswith(f"gsrc-mav {self.name}: ") and "error" not in lines[0].lower():
            return ""
        return lines[-1] if lines else ""

    def death(self) -> str:
        """How the child ended, in words: 'killed by SIGKILL', 'exited with code 1', 'exited with code 143
        (128 + SIGTERM)'."""
        rc = self.returncode
        if rc is not None and rc < 0:
            return f"killed by {_signal_name(-rc) or f'signal {-rc}'}"
        if rc is not None and rc > 128 and _signal_name(rc - 128):
            return f"exited with code {rc} (128 + {_signal_name(rc - 128)})"
        return f"exited with code {rc}"


def _signal_name(number: int) -> str | None:
    try:
        return signal.Signals(number).name
    except ValueError:
        return None


@dataclass
class RunState:
    """What the launcher knows while a run is going; ``on_tick`` gets it every POLL."""

    run_dir: Path
    sc: Scenario
    scheme: str
    seed: int
    epoch: float | None = None                 # None until the BS has fixed it
    children: dict[str, Child] = field(default_factory=dict)

    def emulated_now(self) -> float | None:
        if self.epoch is None:
            return None
        return (time.time() - self.epoch) / self.sc.emulation.time_scale


def _pdeathsig():
    """Linux's prctl, looked up once here in the parent: the child between fork and exec only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _pdeathsig()


def _die_with_parent() -> None:
    """SIGTERM the child if the launcher dies without stopping it (killed -9), so no vehicle runs on."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)   # PR_SET_PDEATHSIG


def free_udp_port() -> int:
    """A loopback UDP port that was free a moment ago (the OS picks it; the child binds it next)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_run_dir(scheme: str, seed: int) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path("runs") / f"{stamp}-{scheme}-s{seed}"


def vehicle_groups(n: int, per_process: int) -> list[tuple[str, range]]:
    """The vehicle processes of a fleet of ``n``: (child name, system ids), ``per_process`` vehicles each. One
    vehicle's process is ``vehicle``; a fleet's ``vehicle-<first sysid>``."""
    if n == 1:
        return [("vehicle", range(1, 2))]
    return [(f"vehicle-{a}", range(a, min(a + per_process, n + 1))) for a in range(1, n + 1, per_process)]


def commands_due(sc: Scenario) -> int:
    """The C&C frames the BS sends in a run: each vehicle's served TTIs (model/fleet.py), added over the fleet."""
    return int(sum(served(sc, v, sc.timing.n_tti).sum() for v in range(sc.fleet.vehicles)))


def child_argv(cfg: UpConfig, sc: Scenario, run_dir: Path, gcs_port: int, vehicle_ports: list[int],
               not_before: float | None = None) -> dict[str, list[str]]:
    """The command lines, vehicles first; every one carries the same scenario and scheme, none an epoch (the BS
    fixes it, no earlier than ``not_before``). ``vehicle_ports``: one per vehicle, system ids 1..N in order."""
    common = ["--scenario", cfg.scenario_arg]
    for o in cfg.overrides:
        common += ["--set", o]
    common += ["--scheme", cfg.scheme]
    py = [sys.executable, "-m", "gsrc_mav"]
    d = str(run_dir)
    bs = py + ["bs", *common, "--seed", str(cfg.seed), "--connect", f"udpout:127.0.0.1:{gcs_port}", "--out", d,
               "--handshake-timeout", repr(cfg.handshake_timeout)]
    if not_before is not None:
        bs += ["--epoch-not-before", repr(not_before)]
    if cfg.checkpoint:
        bs += ["--checkpoint", cfg.checkpoint]
    bs += list(cfg.bs_args)
    out = {}
    for name, sysids in vehicle_groups(len(vehicle_ports), cfg.per_process):
        listens = [a for s in sysids for a in ("--listen", f"udpin:127.0.0.1:{vehicle_ports[s - 1]}")]
        ids = [] if name == "vehicle" else ["--sysid", str(sysids[0]), "--count", str(len(sysids))]
        out[name] = py + ["vehicle", *common, *listens, *ids, "--out", d, "--failsafe-timeout",
                          str(cfg.failsafe_timeout)]
    to_vehicles = [a for port in vehicle_ports for a in ("--vehicle", f"udpout:127.0.0.1:{port}")]
    out["proxy"] = py + ["proxy", *common, "--seed", str(cfg.seed), "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                         *to_vehicles, "--trace", f"{d}/trace.jsonl", "--summary", f"{d}/proxy.json",
                         "--tlog-dir", d, "--stop-after", str(commands_due(sc)), "--linger", "0.2"]
    out["bs"] = bs
    return out


class Launcher:
    def __init__(self, sc: Scenario, cfg: UpConfig):
        self.sc = sc
        self.cfg = cfg
        sc.scheme(cfg.scheme)                    # a ScenarioError naming the scheme, before anything starts
        self.run_dir = Path(cfg.out) if cfg.out else default_run_dir(cfg.scheme, cfg.seed)
        self.stop_signal: int | None = None
        self.error: str | None = None
        self.state: RunState | None = None

    # ---- start -----------------------------------------------------------------------------------------
    def _prepare(self) -> RunState:
        import yaml

        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            # A reused directory: no file of an earlier run may pass for this one's.
            for path in [self.run_dir / n for n in RUN_FILES] + [p for g in FLEET_FILES for p in self.run_dir.glob(g)]:
                path.unlink(missing_ok=True)
            (self.run_dir / "scenario.yaml").write_text(yaml.safe_dump(self.sc.to_dict(), sort_keys=False))
        except OSError as e:
            raise LaunchError(f"--out: cannot write {self.run_dir}: {e.strerror}") from None
        ports: list[int] = []
        while len(ports) < 1 + self.sc.fleet.vehicles:    # the GCS side's, then one per vehicle, all distinct
            port = free_udp_port()
            if port not in ports:
                ports.append(port)
        not_before = time.time() + self.cfg.lead if self.cfg.lead > 0 else None
        state = RunState(self.run_dir, self.sc, self.cfg.scheme, self.cfg.seed)
        for name, argv in child_argv(self.cfg, self.sc, self.run_dir, ports[0], ports[1:], not_before).items():
            state.children[name] = Child(name, argv, self.run_dir / f"{name}.log")
        return state

    def _start(self, state: RunState) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for child in state.children.values():   # vehicle first: it must be bound before the proxy sends to it
            with open(child.log, "w") as log:
                # Own session: a terminal's Ctrl-C reaches the launcher only, which stops the children in order.
                child.proc = subprocess.Popen(child.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                              env=env, start_new_session=True, preexec_fn=_die_with_parent)

    def _learn_epoch(self, state: RunState) -> None:
        """t = 0 from the BS's ``gsrc-mav bs: epoch ...`` line, once it is in bs.log."""
        try:
            found = BS_EPOCH_LINE.search(state.children["bs"].log.read_text(errors="replace"))
        except OSError:
            return
        if found is not None:
            try:
                state.epoch = float(found.group(1))
            except ValueError:
                pass

    # ---- stop ------------------------------------------------------------------------------------------
    def _poll(self, state: RunState) -> None:
        for c in state.children.values():
            if c.proc is not None and c.returncode is None:
                c.returncode = c.proc.poll()

    def _stop(self, child: Child, sig: int = signal.SIGTERM) -> None:
        if child.proc is None or child.returncode is not None:
            return
        child.stopped = True
        try:
            child.proc.send_signal(sig)
        except ProcessLookupError:
            pass

    def _reap(self, state: RunState) -> None:
        """Wait for every child we stopped; kill one that outlives the grace period."""
        deadline = time.time() + STOP_GRACE
        for c in state.children.values():
            if c.proc is None:
                continue
            try:
                c.returncode = c.proc.wait(max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.returncode = c.proc.wait()

    def request_stop(self, signum: int) -> None:
        self.stop_signal = self.stop_signal or signum

    # ---- the run ---------------------------------------------------------------------------------------
    def run(self, on_tick: Callable[[RunState], None] | None = None) -> dict:
        """Start, watch, stop; returns the summary (also written to summary.json)."""
        state = self.state = self._prepare()
        sc = self.sc
        duration = sc.timing.n_tti * sc.timing.tti * sc.emulation.time_scale
        # Until t = 0 is known, the BS's handshake timeout bounds the wait (it exits when that passes).
        t_end_wall = time.time() + self.cfg.lead + self.cfg.handshake_timeout + duration
        kids = state.children
        vehicles = [c for name, c in kids.items() if name.startswith("vehicle")]
        try:
            self._start(state)
            while True:
                self._poll(state)
                if state.epoch is None:
                    self._learn_epoch(state)
                    if state.epoch is not None:
                        t_end_wall = state.epoch + duration
                give_up = t_end_wall + self.cfg.extra_timeout
                if on_tick is not None:
                    on_tick(state)
                if self.stop_signal is not None:
                    break
                dead = [c for c in kids.values() if c.returncode not in (None, 0) and not c.stopped]
                if dead:
                    c = dead[0]
                    why = c.last_line()
                    self.error = f"{c.name} {c.death()}" + (f": {why}" if why else "")
                    break
                gone = [c for c in vehicles if c.returncode is not None and not c.stopped]
                if gone:
                    self.error = f"{gone[0].name} exited before the end of the run"
                    break
                now = time.time()
                settled = kids["proxy"].returncode is not None or now >= t_end_wall + END_MARGIN + PROXY_GRACE
                if kids["bs"].returncode == 0 and state.epoch is not None and settled and \
                        now >= t_end_wall + END_MARGIN:
                    break   # the BS sent every command, the proxy settled each, the vehicle flew past t_N
                if now > give_up:
                    self.error = f"the run did not finish within {self.cfg.extra_timeout:g} s of its expected end"
                    break
                time.sleep(POLL)
        finally:
            for child in (kids["bs"], kids["proxy"], *vehicles):   # upstream first: nothing sends into a closed socket
                self._stop(child)
            self._reap(state)
        if on_tick is not None:
            on_tick(state)
        summary = self.summary(state)
        write_json_atomic(self.run_dir / "summary.json", summary)
        return summary

    # ---- the summary -----------------------------------------------------------------------------------
    def summary(self, state: RunState) -> dict:
        d = state.run_dir
        sc = self.sc
        n = sc.fleet.vehicles
        bs = read_json(d / "bs.json") or {}
        proxy = read_json(d / "proxy.json") or {}
        trace: list[TraceLine] = read_jsonl(d / "trace.jsonl")
        base = build_trajectory(sc)
        per, vehicles = [], []
        for sysid in range(1, n + 1):
            lines = trace if n == 1 else [r for r in trace if r.get("sysid") == sysid]
            score = score_track(sc, d / vehicle_file("track.jsonl", sysid, n), vehicle_target(sc, base, sysid - 1))
            vehicles.append(read_json(d / vehicle_file("vehicle.json", sysid, n)) or {})
            per.append({"sysid": sysid, **_trace_counts(lines), **score,
                        "commands_accepted_by_vehicle": vehicles[-1].get("setpoints_accepted")})
        counts = _trace_counts(trace)
        sent = bs.get("commands_sent", 0)
        # A failed run (a child died, the run timed out) or one that sent no command has no score: the track
        # then shows where the vehicle hovered, not what the scheme did. A run stopped by a signal is scored on
        # what it flew. A fleet's MSE is the mean of its vehicles' (docs/design.md §3, "A fleet").
        valid = self.error is None and sent > 0
        mses = [v["mse"] for v in per]
        t_covered = min(v["t_covered"] for v in per)
        partial = (self.stop_signal is not None or self.error is not None or not bs.get("complete", False)
                   or t_covered + 1e-12 < sc.timing.n_tti * sc.timing.tti)
        accepted = [v["commands_accepted_by_vehicle"] for v in per]
        out = {
            "scheme": self.cfg.scheme,
            "seed": self.cfg.seed,
            "partial": bool(partial),
            "error": self.error,
            "stopped_by": signal.Signals(self.stop_signal).name if self.stop_signal else None,
            "valid": valid,
            "mse": float(np.mean(mses)) if valid and None not in mses else None,
            "mse_samples": sum(v["mse_samples"] for v in per) if valid else 0,     # N_TTI * N_M a vehicle
            **{k: counts[k] for k in ("avg_transmissions", "loss_rate")},
            "commands_sent": sent,
            **{k: counts[k] for k in ("commands_delivered", "commands_lost")},
            "commands_accepted_by_vehicle": None if None in accepted else sum(accepted),
            **{k: counts[k] for k in ("release_error_us", "release_error_wall_us", "release_error_proxy_wall_us",
                                      "commands_reaching_proxy_after_arrival_time")},
            "bs_send_late_wall_us": {"p50": bs.get("send_late_us_p50"), "p99": bs.get("send_late_us_p99")},
            "link": {k: proxy.get(k) for k in ("cc_received", "cc_delivered", "cc_lost", "cc_pending", "repetitions",
                                               "repetitions_beyond_first", "queue_drops", "malformed_dropped_gcs",
                                               "malformed_dropped_vehicle", "frames_gcs_to_vehicle",
                                               "frames_vehicle_to_gcs", "radio_status_sent", "send_errors",
                                               "radio")},     # the radio's accounts (docs/radio.md); None: clean
            "vehicle": _vehicle_counts(vehicles),
            "t_covered": t_covered,
            "n_tti": sc.timing.n_tti,
            "time_scale": sc.emulation.time_scale,
            "epoch": state.epoch,
            "epoch_source": {"bs": bs.get("epoch_source"), "proxy": proxy.get("epoch_source"),
                             "vehicle": vehicles[0].get("epoch_source")},
            "exit_codes": {n: c.returncode for n, c in state.children.items()},
            "run_dir": str(d),
        }
        for v in per:     # a vehicle's score is the run's when the run has one
            if not valid:
                v["mse"], v["mse_samples"] = None, 0
        out["sharing"] = sc.fleet.sharing
        out["vehicles"] = per
        return out


VEHICLE_KEYS = ("ttis_run", "duplicates_dropped", "queue_dropped", "failsafes", "setpoints_rejected",
                "setpoints_ignored_not_offboard", "bad_frames", "armed", "mode")


def _vehicle_counts(vehicles: list[dict]) -> dict:
    """The vehicles' own counts (vehicle.json): one vehicle's as they are; a fleet's added (``armed``: all armed;
    ``ttis_run``: the fewest; ``mode``: the one mode, or the list of them)."""
    if len(vehicles) == 1:
        return {k: vehicles[0].get(k) for k in VEHICLE_KEYS}
    out = {}
    for k in VEHICLE_KEYS:
        values = [v.get(k) for v in vehicles]
        if None in values:
            out[k] = None
        elif k == "armed":
            out[k] = all(values)
        elif k == "ttis_run":
            out[k] = min(values)
        elif k == "mode":
            out[k] = values[0] if len(set(values)) == 1 else values
        else:
            out[k] = sum(values)
    return out


def _trace_counts(trace: list[TraceLine]) -> dict:
    """What the proxy's trace says of the commands in ``trace`` (a run's, or one vehicle's lines)."""
    delivered = sum(1 for r in trace if r.get("delivered"))
    lost = sum(1 for r in trace if r.get("final") and not r.get("delivered"))
    transmissions = sum(r.get("transmissions", 0) for r in trace)
    released = [r["release_error_us"] for r in trace if r.get("release_error_us") is not None]
    released_wall = [r["release_error_wall_us"] for r in trace if r.get("release_error_wall_us") is not None]
    # The proxy's own share: a frame that reached it after its arrival time was due cannot go out on time.
    # (a frame held behind an earlier one of its side was due once that one left: wall_scheduled + the hold)
    own_wall = [1e6 * (r["wall_release"] - max(r["wall_scheduled"] + 1e-6 * (r.get("held_for_order_us") or 0.0),
                                               r["wall_received"])) for r in trace
                if r.get("wall_release") is not None]
    late_in = sum(1 for r in trace if r.get("wall_release") is not None and r["wall_received"] > r["wall_scheduled"])
    return {"avg_transmissions": transmissions / len(trace) if trace else None,
            "loss_rate": lost / (delivered + lost) if delivered + lost else None,
            "commands_delivered": delivered, "commands_lost": lost,
            "release_error_us": percentiles(released), "release_error_wall_us": percentiles(released_wall),
            "release_error_proxy_wall_us": percentiles(own_wall),
            "commands_reaching_proxy_after_arrival_time": late_in}


def covered_mse(times, points, target, n_m: int) -> tuple[float | None, int]:
    """Eq. 9 over the sample points a track already reaches, and how many those are. Once the track covers the
    episode this is Eq. 9 itself; a partial run is scored on what it flew, not on a held last position."""
    times = np.asarray(times, float)
    if times.size == 0:
        return None, 0
    covered = sample_times(target.tti, target.n_tti, n_m) <= times[-1] + 1e-12
    if not covered.any():
        return None, 0
    se = squared_errors(times, np.asarray(points, float), target, n_m)
    return float(se[covered].mean()), int(covered.sum())


def score_track(sc: Scenario, path: Path, target=None) -> dict:
    """Eq. 9 on a vehicle's track file against ``target`` (default: the scenario's trajectory); ``t_covered`` is how
    far (emulated s) the track reaches."""
    from vehicle_sim.track import read_track, track_arrays

    times, points = track_arrays(read_track(path)) if path.exists() else (np.zeros(0), np.zeros((0, 3)))
    value, n = covered_mse(times, points, target if target is not None else build_trajectory(sc), sc.timing.n_m)
    return {"mse": value, "mse_samples": n, "t_covered": float(times[-1]) if times.size else 0.0}
