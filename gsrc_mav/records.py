"""Run records on disk: JSON summaries written atomically, JSONL traces and tracks read back whole lines only.

One writer and one reader for every process (bs, proxy, vehicle, launcher) and every consumer (dashboard,
benchmarks, tests). It sits below the runtimes and the CLI and imports nothing of the project.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any


def _finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: write them as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


# One encoder, built once: json.dumps with non-default arguments builds a new one per call (the proxy writes a
# trace line per command). Same settings, same text.
_ENCODER = json.JSONEncoder(sort_keys=False, indent=None, separators=(", ", ": "), allow_nan=False)


def dump_json(obj: Any) -> str:
    """One line of JSON; non-finite floats become null."""
    try:   # the common case at C speed; same text as below
        return _ENCODER.encode(obj)
    except ValueError:
        return json.dumps(_finite(obj), sort_keys=False, indent=None, separators=(", ", ": "))


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` to ``path`` through a temporary file and a rename: a reader never sees half a summary."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dump_json(obj) + "\n")
    os.replace(tmp, path)


def read_json(path: str | Path) -> dict | None:
    """A JSON summary, or None when it is missing or unreadable (a process killed before it wrote one)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_jsonl(path: str | Path) -> list[dict]:
    """Every whole line of a JSONL file, none if it is not there (a torn last line is skipped)."""
    out = []
    try:
        f = open(path)
    except OSError:
        return out
    with f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue   # a torn last line of a killed process
    return out
