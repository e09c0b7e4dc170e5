"""The checkpoint format: a weights-only state dict plus a JSON of everything needed to trust it (hyper-parameters,
scenario digest, the backends the steps ran on, provenance); the shipped policies; and the ``dqn`` generator's
factory (``make_generator("dqn", ...)``, registered by the package root)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..model.generators import SOCKET_QUEUE_REFUSAL
from ..model.scenario import BUILTIN_SCHEMES, PAPER_SCHEMES, Scenario, ScenarioError, SchemeSpec, Trajectory, digested
from ..model.trajectories import TargetTrajectory
from .backend import cpu_path
from .config import QUEUE_OBSERVATIONS, DqnConfig, preset_of
from .dqn import QNetwork, TrainResult, new_network
from .env import ObservationSpec, action_branches, action_table, queue_state_error
from .policy import DqnGenerator
from .selection import held_out_seed, validation_seed

CHECKPOINT_DIR = Path(__file__).parents[1] / "checkpoints"
FORMAT = "gsrc-mav-dqn/1"

class CheckpointError(ScenarioError):
    """A checkpoint that cannot be used here; the CLI reports it on one line (exit 2)."""

    def __init__(self, message: str):
        super().__init__("checkpoint", message)


def policy_free(cfg_or_observation: DqnConfig | str) -> tuple[str, ...]:
    """The scenario sections a policy does not depend on: the table of other schemes (the policy's own scheme is
    checked on its own, :func:`load_checkpoint`), and the trajectory for a relative-state policy trained on random
    ones (it serves any)."""
    cfg = cfg_or_observation
    return ("schemes", "trajectory") if isinstance(cfg, DqnConfig) and cfg.trajectories == "random" else ("schemes",)


def policy_digest(sc: Scenario, cfg_or_observation: DqnConfig | str) -> str:
    """sc.digest() of what a policy depends on (:func:`policy_free` set to their defaults)."""
    free = policy_free(cfg_or_observation)
    sc = dataclasses.replace(sc, schemes=dict(BUILTIN_SCHEMES))
    return (dataclasses.replace(sc, trajectory=Trajectory()) if "trajectory" in free else sc).digest()


def json_path(weights: str | Path) -> Path:
    p = Path(weights)
    return p.with_suffix(".json") if p.suffix == ".pt" else p.with_name(p.name + ".json")


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def scenario_differences(a: dict[str, Any], b: dict[str, Any], limit: int = 3, free: tuple[str, ...] = ()) -> str:
    """The fields in which two scenarios' ``to_dict()`` differ where a digest sees them: not the sections no digest
    holds (name, clock, radio, fleet) nor the ``free`` ones, so that the difference that made the digests differ is
    shown first."""
    fa, fb = (_flatten({k: v for k, v in digested(d if isinstance(d, dict) else {}).items() if k not in free})
              for d in (a, b))
    keys = [k for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]
    shown = ", ".join(f"{k}: {fa.get(k)!r} -> {fb.get(k)!r}" for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def save_checkpoint(path: str | Path, result: TrainResult, sc: Scenario, scheme_name: str, seed: int,
                    command: str = "") -> tuple[Path, Path]:
    """Write ``path`` (weights-only state dict) and its JSON (hyper-parameters, scenario digest, provenance)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Each tensor on its own storage: the vectorised trainer's parameters are views of one flat buffer.
    torch.save({k: v.clone() for k, v in result.q_network.state_dict().items()}, path)
    tail = result.history[-min(20, len(result.history)):]
    meta = {
        "format": FORMAT,
        "scheme": scheme_name,
        "scheme_spec": dataclasses.asdict(sc.scheme(scheme_name)),
        "seed": seed,
        "preset": preset_of(result.config),
        "hyperparameters": result.config.to_dict(),
        "observation": result.obs_spec.to_dict(),
        "actions": {"vx": list(sc.actions.vx), "vy": list(sc.actions.vy), "vz": list(sc.actions.vz)},
        "n_actions": int(len(action_table(sc))),
        "scenario_digest": policy_digest(sc, result.config),
        "scenario": sc.to_dict(),
        "command": command,
        "training_seconds": round(result.seconds, 2),
        "training_steps": result.steps,
        "step_backends": result.step_backends,
        "cpu_path": cpu_path(),     # numpy's and torch's SIMD paths: another path trains the seed to another network
        "final_training_mse": float(np.mean([h.mse for h in tail])) if tail else math.nan,
        "history_mse": [round(h.mse, 4) for h in result.history],
    }
    if result.config.select_every:
        own = seed if result.member_seed is None else result.member_seed
        meta["selection"] = {"validation_seed": validation_seed(own), "runs": result.config.select_runs,
                             "selected_episode": result.selected_episode,
                             "scores": [[e, round(m, 4)] for e, m in result.selection]}
    if result.members:
        meta["members"] = {"held_out_seed": held_out_seed(seed), "kept_seed": result.member_seed,
                           "members": result.members}
    jpath = json_path(path)
    jpath.write_text(json.dumps(meta, indent=1) + "\n")
    return path, jpath


@dataclass
class LoadedPolicy:
    q_network: QNetwork
    obs_spec: ObservationSpec
    meta: dict[str, Any]
    config: DqnConfig
    step_backends: list[dict]     # every backend its gradient steps ran on, from the step it ran from


def hyperparameters_of(meta: dict[str, Any]) -> DqnConfig:
    """The training's configuration. A checkpoint written before the ``trainer`` field was trained by the trainer
    the code of its time chose: the vectorised one where num_envs > 1 or a weight average was kept."""
    hp = dict(meta["hyperparameters"])
    if "trainer" not in hp:
        hp["trainer"] = "vectorised" if hp.get("num_envs", 1) > 1 or hp.get("weight_average", 0.0) else "reference"
    return DqnConfig.from_dict(hp)


def step_backends_of(meta: dict[str, Any]) -> list[dict]:
    """The JSON's ``step_backends``. Written before that list: the one backend it names (``step_backend``, the
    process's last, which was its first too, since "auto" never went back to compiled), and without one, the
    reference trainer's autograd."""
    if "step_backends" in meta:
        return list(meta["step_backends"])
    return [{"backend": meta.get("step_backend", "autograd"), "from_step": 0}]


def load_checkpoint(path: str | Path, sc: Scenario, allow_scenario_mismatch: bool = False,
                    scheme: SchemeSpec | None = None) -> LoadedPolicy:
    """Load weights + JSON; any mismatch with ``sc`` (action space always; scenario digest and, given, the link and
    queue of ``scheme`` unless allowed) or any damage raises :class:`CheckpointError` with one clear line."""
    path = Path(path)
    jpath = json_path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}")
    try:
        meta = json.loads(jpath.read_text())
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError
        cfg = hyperparameters_of(meta)
        obs_spec = ObservationSpec.from_dict(meta["observation"])
        actions = meta["actions"]
        step_backends = step_backends_of(meta)
    except FileNotFoundError:
        raise CheckpointError(f"{jpath} is missing: a checkpoint is the weights file plus its JSON") from None
    except (ValueError, KeyError, TypeError, ScenarioError, OSError):
        raise CheckpointError(f"{jpath} is not a {FORMAT} checkpoint description (damaged or another format)") \
            from None
    here = {"vx": list(sc.actions.vx), "vy": list(sc.actions.vy), "vz": list(sc.actions.vz)}
    if [list(map(float, actions[k])) for k in ("vx", "vy", "vz")] != [here[k] for k in ("vx", "vy", "vz")]:
        n_ckpt = math.prod(len(actions[k]) for k in ("vx", "vy", "vz"))
        raise CheckpointError(f"{path} was trained on a different action space ({n_ckpt} actions, V^X = "
                              f"{actions['vx']}) than this scenario's ({len(action_table(sc))} actions, V^X = "
                              f"{here['vx']}); retrain with gsrc-mav train")
    digest = policy_digest(sc, cfg)
    if meta.get("scenario_digest") != digest and not allow_scenario_mismatch:
        diff = scenario_differences(meta.get("scenario", {}), sc.to_dict(), free=policy_free(cfg))
        raise CheckpointError(f"{path} was trained on another scenario (digest {meta.get('scenario_digest')} != "
                              f"{digest}; {diff or 'differs'}): train one for it with gsrc-mav train and pass "
                              f"--checkpoint FILE, or pass --allow-scenario-mismatch to use it anyway")
    trained_on = meta.get("scheme_spec")
    if scheme is not None and trained_on != dataclasses.asdict(scheme) and not allow_scenario_mismatch:
        raise CheckpointError(f"{path} was trained for {trained_on} but runs on {dataclasses.asdict(scheme)}: train "
                              f"one for it, or pass --allow-scenario-mismatch to use it anyway")
    net = new_network(obs_spec.dim, len(action_table(sc)), cfg, action_branches(sc))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        net.load_state_dict(state)
    except Exception as e:  # torch raises many types for a damaged file; all mean the same to the user
        raise CheckpointError(f"{path} holds no usable weights for a {obs_spec.dim}-input network of hidden sizes "
                              f"{list(cfg.hidden)} ({type(e).__name__})") from None
    return LoadedPolicy(net, obs_spec, meta, cfg, step_backends)


def scheme_name_of(sc: Scenario, scheme: SchemeSpec) -> str | None:
    """The paper's name of a dqn scheme (deeppro or gsrc), for the shipped checkpoints."""
    for name, s in PAPER_SCHEMES.items():
        if s == scheme:
            return name
    return None


def shipped_checkpoint(sc: Scenario, scheme: SchemeSpec, allow_scenario_mismatch: bool = False) -> Path:
    """The shipped policy for ``scheme`` on ``sc``: ``{scheme}-{trajectory.kind}.pt`` (trained on this very
    trajectory, on the state its JSON records: the paper's for ``paper``, the relative one for ``paper-fit``) where it
    matches ``sc``, else ``{scheme}-relative.pt`` (relative state, trained on random trajectories, so it serves any
    trajectory of an otherwise identical scenario). A built-in scenario other than
    ``paper`` ships its own under its name first (``paper-fit-gsrc-line.pt``). The first mismatch is raised."""
    name = scheme_name_of(sc, scheme)
    what = name or f"{scheme.generator} x {scheme.link} x {scheme.queue}"
    prefixes = ([f"{sc.name}-"] if sc.name != "paper" else []) + [""]
    candidates = [CHECKPOINT_DIR / f"{pre}{name}-{k}.pt" for pre in prefixes
                  for k in (sc.trajectory.kind, "relative")] if name else []
    first_error: CheckpointError | None = None
    for path in candidates:
        if path.is_file():
            try:
                load_checkpoint(path, sc, allow_scenario_mismatch, scheme)
                return path
            except CheckpointError as e:
                first_error = first_error or e
    if first_error is not None:
        raise first_error
    shipped = sorted(p.stem for p in CHECKPOINT_DIR.glob("*.pt"))
    raise CheckpointError(f"no shipped checkpoint for {what} on trajectory {sc.trajectory.kind!r} (shipped: "
                          f"{', '.join(shipped)}); train one with gsrc-mav train and pass --checkpoint FILE")


def factory(sc: Scenario, target: TargetTrajectory, scheme: SchemeSpec | None = None, checkpoint: str | None = None,
            allow_scenario_mismatch: bool = False, **_: Any) -> DqnGenerator:
    """``make_generator("dqn", sc, target, scheme=..., checkpoint=...)``: the greedy policy of a checkpoint."""
    torch.set_num_threads(1)
    if checkpoint is None:
        if scheme is None:
            raise CheckpointError("a dqn generator needs a scheme or a checkpoint")
        checkpoint = str(shipped_checkpoint(sc, scheme, allow_scenario_mismatch))
    policy = load_checkpoint(checkpoint, sc, allow_scenario_mismatch, scheme)
    if policy.obs_spec.uses_queue and scheme is not None and (why := queue_state_error(sc, scheme)):
        raise CheckpointError(f"{checkpoint}: {why}")
    return DqnGenerator(policy.q_network, policy.obs_spec, action_table(sc), target)


def socket_refusal(checkpoint: str | Path) -> str | None:
    """Why the socket BS cannot run ``checkpoint``'s policy, or None (a damaged file is load_checkpoint's to
    report)."""
    try:
        kind = json.loads(json_path(checkpoint).read_text())["observation"]["kind"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return f"--checkpoint {checkpoint}: {SOCKET_QUEUE_REFUSAL}" if kind in QUEUE_OBSERVATIONS else None


