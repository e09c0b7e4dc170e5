"""``gsrc-mav scenario``: print a resolved scenario as YAML, or the table of every field."""

from __future__ import annotations

import argparse

from .common import add_scenario_args, scenario_from_args


def register(sub) -> None:
    p = sub.add_parser("scenario", help="show a resolved scenario or list the scenario fields",
                       description="Print the scenario after presets and --set overrides, as YAML.")
    add_scenario_args(p)
    p.add_argument("--fields", action="store_true", help="list every field with its default and meaning")
    p.set_defaults(run=run)


def fields_markdown() -> str:
    from ...model.scenario import field_help

    lines = ["| field | default | meaning |", "|---|---|---|"]
    lines += [f"| `{f}` | `{d}` | {h} |" for f, d, h in field_help()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import yaml

    if args.fields:
        print(fields_markdown())
        return 0
    print(yaml.safe_dump(scenario_from_args(args).to_dict(), sort_keys=False), end="")
    return 0
