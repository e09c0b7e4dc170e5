"""``gsrc-mav train``: train DeepPro's DQN (Alg. 2) for a dqn scheme and write a checkpoint."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import typing

from .common import (
    add_out_arg,
    add_scenario_args,
    add_scheme_arg,
    add_seed_arg,
    nonneg_int,
    positive_int,
    print_json,
    scenario_from_args,
    stderr_console,
)


def _hp_fields():
    from ...rl.config import DqnConfig

    hints = typing.get_type_hints(DqnConfig)
    return [(f, hints[f.name]) for f in dataclasses.fields(DqnConfig) if f.name != "episodes"]


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated layer widths, got {text!r}") from None
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"expected positive layer widths, got {text!r}")
    return widths


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "1", "yes", "on"):
        return True
    if t in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def register(sub) -> None:
    from ...rl.config import DEFAULT_PRESET, PRESET_EPISODES, PRESETS, DqnConfig

    p = sub.add_parser("train", help="train the DQN of a dqn scheme (deeppro, gsrc)",
                       description="Alg. 2: train DeepPro's DQN on the link and queue of a scheme and write a "
                                   "checkpoint FILE (weights-only state dict) with FILE.json beside it "
                                   "(hyper-parameters, scenario digest, the command, training time, MSE).")
    add_scenario_args(p)
    add_scheme_arg(p, "a scheme whose generator is dqn: deeppro, gsrc, or one from the scenario's schemes:",
                   default="deeppro")
    p.add_argument("--preset", choices=PRESETS, default=DEFAULT_PRESET,
                   help=f"trainer (gsrc_mav.rl.config.preset; docs/deeppro.md): paper = Alg. 2 as the paper gives it, "
                        f"one episode at a time; vectorised = what reproduce trained with before robust; robust = "
                        f"vectorised with the measured remedies, up to 500 episodes; robust-long = robust up to "
                        f"{PRESET_EPISODES['robust-long']}, on the paper's state; robust-long-relative = it on the "
                        f"relative state, S_i and g_i - p_{{i-1}} (beyond the paper), up to "
                        f"{PRESET_EPISODES['robust-long-relative']}; "
                        f"robust-long-relative-plan = it with the planned command g_i - g_{{i-1}} in the state too; "
                        f"robust-long-relative-queue = it with the displacement the UAV's queue still holds at "
                        f"t_{{i-1}} (from Alg. 3's ACKs) instead; "
                        f"robust-long-relative-branched = robust-long-relative with the branched head (V and one "
                        f"advantage per value of each action axis); "
                        f"robust-long-relative-last = it with m_{{i-1}} T, the command the BS sent last, in the "
                        f"state and gamma 0.9; "
                        f"default: {DEFAULT_PRESET}; flags below override")
    budgets = ", ".join(f"{name}: {n}" for name, n in PRESET_EPISODES.items())
    p.add_argument("--episodes", type=positive_int, default=None,
                   help=f"N^I, training episodes (default: the preset's budget, which it never exceeds: {budgets}; "
                        f"paper and vectorised: {DqnConfig().episodes}, no cap)")
    add_seed_arg(p, "seed of training (network, exploration, channel)")
    add_out_arg(p, "checkpoint path, e.g. runs/deeppro-line.pt", metavar="FILE", required=True)
    p.add_argument("--eval-runs", type=nonneg_int, default=200, metavar="N",
                   help="greedy evaluation episodes after training, recorded in the JSON (0: none)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--vectorised", action="store_true",
                   help="the same as --preset vectorised: num_envs, gradient_steps, batch_size and learning_rate "
                        "from gsrc_mav.rl.config.VECTORISED unless given below (num_envs at most --episodes; "
                        "gradient_steps scaled with num_envs)")
    g = p.add_argument_group("DQN hyper-parameters (DqnConfig)",
                             "each default below is DqnConfig's (Alg. 2's, the paper preset); the chosen preset "
                             "sets its own values, and a flag given here overrides it")
    for f, tp in _hp_fields():
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if f.name == "hidden":
            g.add_argument(flag, type=_widths, default=None, metavar="W1,W2",
                           help=f"{f.metadata['help']} (default {','.join(map(str, default))})")
        elif tp is bool:
            g.add_argument(flag, type=_bool, default=None, metavar="true|false",
                           help=f"{f.metadata['help']} (default {str(default).lower()})")
        else:
            g.add_argument(flag, type=tp if tp in (int, float) else str, default=None,
                           help=f"{f.metadata['help']} (default {default})")
    p.set_defaults(run=run)


def preset_name(args: argparse.Namespace) -> str:
    from ...rl.config import DEFAULT_PRESET

    return "vectorised" if getattr(args, "vectorised", False) else getattr(args, "preset", DEFAULT_PRESET)


def config_from_args(args: argparse.Namespace):
    """The preset's configuration for --episodes (or the preset's own budget), given flags on top."""
    from ...rl.config import PRESET_EPISODES, DqnConfig, preset

    kw = {f.name: getattr(args, f.name) for f, _ in _hp_fields() if getattr(args, f.name) is not None}
    name = preset_name(args)
    episodes = args.episodes or PRESET_EPISODES.get(name, DqnConfig().episodes)
    return preset(name, episodes, **kw)


def command_line(args: argparse.Namespace) -> str:
    """The canonical command that reproduces this training (recorded in the checkpoint's JSON)."""
    parts = ["gsrc-mav", "train", "--scenario", args.scenario, "--scheme", args.scheme, "--preset",
             preset_name(args)]
    if args.episodes is not None:
        parts += ["--episodes", str(args.episodes)]
    parts += ["--seed", str(args.seed)]
    for o in args.overrides:
        parts += ["--set", o]
    for f, _ in _hp_fields():
        v = getattr(args, f.name)
        if v is not None:
            text = ",".join(map(str, v)) if isinstance(v, tuple) else str(v).lower() if isinstance(v, bool) else str(v)
            parts += ["--" + f.name.replace("_", "-"), text]
    parts += ["--out", args.out]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from ...model.metrics import summarise
    from ...rl.checkpoint import save_checkpoint
    from ...rl.train import train_policy
    from ...sim.simulator import run_scheme
    from ..main import CliError

    sc = scenario_from_args(args)
    scheme = sc.scheme(args.scheme)
    if scheme.generator != "dqn":
        raise CliError(f"--scheme {args.scheme} uses the {scheme.generator!r} generator; train needs a dqn scheme "
                       f"(deeppro, gsrc)")
    cfg = config_from_args(args)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = stderr_console()
    columns = [TextColumn(f"train {args.scheme}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("MSE {task.fields[mse]:>10.1f} m^2  eps {task.fields[eps]:.3f}"), TimeRemainingColumn()]
    with Progress(*columns, console=console, disable=args.json or not sys.stderr.isatty()) as progress:
        task = progress.add_task("train", total=cfg.episodes, mse=float("nan"), eps=cfg.epsilon_start)
        result = train_policy(sc, scheme, cfg, args.seed,
                       on_episode=lambda log: progress.update(task, completed=log.episode, mse=log.mse,
                                                              eps=log.epsilon))
    path, jpath = save_checkpoint(args.out, result, sc, args.scheme, args.seed, command_line(args))
    summary = {"checkpoint": str(path), "json": str(jpath), "training_seconds": round(result.seconds, 2),
               "final_training_mse": None}
    import json

    meta = json.loads(jpath.read_text())
    summary["final_training_mse"] = meta["final_training_mse"]
    if args.eval_runs:
        # Greedy policy, fresh channel seeds (not those of training), exactly as simulate runs it.
        eps = run_scheme(sc, args.scheme, args.eval_runs, 10_000 + args.seed,
                         generator_kwargs={"checkpoint": str(path)})
        s = summarise(eps)
        meta["eval"] = {"runs": s.runs, "seed": 10_000 + args.seed, "mse_mean": s.mse_mean, "mse_ci95": s.mse_ci95}
        jpath.write_text(json.dumps(meta, indent=1) + "\n")
        summary["eval_mse_mean"], summary["eval_mse_ci95"] = s.mse_mean, s.mse_ci95
    if args.json:
        print_json(summary)
    else:
        ev = (f", greedy MSE {summary['eval_mse_mean']:.2f} ± {summary['eval_mse_ci95']:.2f} m^2 over "
              f"{args.eval_runs} runs" if args.eval_runs else "")
        from rich.console import Console

        Console().print(f"wrote {path} and {jpath}: {cfg.episodes} episodes in {result.seconds:.1f} s, "
                      f"last-20 training MSE {summary['final_training_mse']:.2f} m^2{ev}")
    return 0
