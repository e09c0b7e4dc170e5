"""``gsrc-mav bench NAME``: benchmarks that print ratios measured side by side in one run."""

from __future__ import annotations

import importlib

# benchmark name -> module with add_args(parser) and run(args) -> int
BENCHMARKS = {
    "sim": "gsrc_mav.benchmarks.sim",
    "evaluate": "gsrc_mav.benchmarks.evaluate",
    "train": "gsrc_mav.benchmarks.train",
    "link": "gsrc_mav.benchmarks.link",
    "fidelity": "gsrc_mav.benchmarks.fidelity",
    "fleet": "gsrc_mav.benchmarks.fleet",
    "linktrace": "gsrc_mav.benchmarks.linktrace",
    "fuzz": "gsrc_mav.benchmarks.fuzz",
    "load": "gsrc_mav.benchmarks.load",
    "soak": "gsrc_mav.benchmarks.soak",
    "gcs": "gsrc_mav.benchmarks.gcs",
}


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (speed, timing)", description="Run one benchmark.")
    bsub = p.add_subparsers(dest="bench", metavar="NAME", parser_class=type(p))
    bsub.required = True
    for name, module in BENCHMARKS.items():
        mod = importlib.import_module(module)
        bp = bsub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0])
        mod.add_args(bp)
        bp.set_defaults(run=mod.run)
