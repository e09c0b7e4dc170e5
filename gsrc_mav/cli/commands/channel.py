"""``gsrc-mav channel``: sample the air-to-ground channel at one paper-frame position (docs/design.md §5)."""

from __future__ import annotations

import argparse

import numpy as np

from .common import add_scenario_args, add_seed_arg, positive_int, print_json, scenario_from_args


def position(text: str) -> tuple[float, float, float]:
    try:
        xyz = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    if len(xyz) != 3 or not all(np.isfinite(xyz)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
    return xyz  # type: ignore[return-value]


def register(sub) -> None:
    p = sub.add_parser("channel", help="sample the A2G channel at a position",
                       description="Draw N transmissions at a paper-frame position (z up) and report loss, "
                                   "LoS probability, mean delay and mean SNR per LoS state.")
    add_scenario_args(p)
    p.add_argument("--at", type=position, default=None, metavar="X,Y,Z", help="UAV position (default: p_0)")
    p.add_argument("--samples", type=positive_int, default=100_000)
    add_seed_arg(p, "seed of the channel draws")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=run)


def sample(channel, at, n: int, rng: np.random.Generator) -> dict:
    draws = [channel.transmit(at, rng.random(), rng.standard_exponential()) for _ in range(n)]
    los = np.array([d.los for d in draws])
    snr = np.array([d.snr for d in draws])
    ok = np.array([d.decoded for d in draws])
    t_cc = np.array([d.t_cc for d in draws if d.decoded])

    def mean_db(mask):
        # The mean SNR of a state, in dB of the linear mean: comparable with the closed form E[SNR].
        return float(10 * np.log10(snr[mask].mean())) if mask.any() else None

    return {"loss_rate": float(1 - ok.mean()), "p_los": float(los.mean()),
            "mean_delay_s": float(t_cc.mean()) if t_cc.size else None,
            "snr_db_mean_los": mean_db(los), "snr_db_mean_nlos": mean_db(~los)}


def run(args: argparse.Namespace) -> int:
    from ...model.channel import A2GChannel, linear_to_db

    sc = scenario_from_args(args)
    ch = A2GChannel(sc.channel)
    at = args.at if args.at is not None else sc.trajectory.p0
    out = sample(ch, at, args.samples, np.random.default_rng(args.seed))
    if args.json:
        print_json(out)
        return 0
    from rich.console import Console
    from rich.table import Table

    d, theta = ch.geometry(at)
    t = Table(title=f"channel at {tuple(at)} m: d = {d:.1f} m, elevation {theta:.2f} deg, {args.samples} samples")
    t.add_column("quantity")
    t.add_column("sampled", justify="right")
    t.add_column("closed form", justify="right")
    t.add_row("loss rate", f"{out['loss_rate']:.4f}", f"{ch.failure_probability(at):.4f}")
    t.add_row("P_LoS", f"{out['p_los']:.4f}", f"{ch.p_los(at):.4f}")
    for key, los in (("snr_db_mean_los", True), ("snr_db_mean_nlos", False)):
        v = out[key]
        t.add_row(f"mean SNR {'LoS' if los else 'NLoS'} (dB)", "-" if v is None else f"{v:.2f}",
                  f"{linear_to_db(ch.mean_snr(at, los)):.2f}")
    t.add_row("mean t_CC of decoded (us)", "-" if out["mean_delay_s"] is None else f"{1e6 * out['mean_delay_s']:.1f}",
              "")
    Console().print(t)
    return 0
