"""The layers of docs/design.md §1, checked on every module's imports.

The table is read from the design itself: a row's first cell names its layers (in backticks), its last cell what
they may import: layers in backticks, then after ";" the third-party packages ("nothing", "every layer", "any
package" as written). Every module of gsrc_mav/, emulator/ and vehicle_sim/ must sit in exactly one layer (PLACES
below) and import, anywhere in it (function-local imports too, read with ast), only its own layer, the layers its
row names, the standard library and the packages its row names. So the three socket runtimes (station, emulator/,
vehicle_sim/), which share a row, never import one another, and nothing imports upward.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("gsrc_mav", "emulator", "vehicle_sim")
ALL, ANY = "every layer", "any package"

# Where each layer's modules are: a folder (ending in "/") or a file; the longest entry that holds a module places it.
PLACES = {
    "scheduling": ("gsrc_mav/scheduling.py",),
    "model": ("gsrc_mav/model/",),
    "sim": ("gsrc_mav/sim/",),
    "rl": ("gsrc_mav/rl/",),
    "experiments": ("gsrc_mav/experiments/",),
    "mavlink": ("gsrc_mav/mavlink/",),
    "records": ("gsrc_mav/records.py",),
    "station": ("gsrc_mav/station.py",),
    "emulator": ("emulator/",),
    "vehicle_sim": ("vehicle_sim/",),
    "cli": ("gsrc_mav/cli/", "gsrc_mav/__main__.py"),
    "benchmarks": ("gsrc_mav/benchmarks/",),
    "root": ("gsrc_mav/__init__.py",),
}


def _rows() -> list[list[str]]:
    """The cells of each row of docs/design.md §1's layer table."""
    text = (ROOT / "docs" / "design.md").read_text()
    section = text.split("\n## 1.", 1)[1].split("\n## 2.", 1)[0]
    rows = re.findall(r"^\|(.*)\|$", section[section.index("| layer |"):].split("\n\n", 1)[0], re.M)[2:]
    return [[c.strip() for c in row.split("|")] for row in rows]


def design_table() -> dict[str, tuple[set[str] | str, set[str] | str]]:
    """layer -> (layers it may import or ALL, packages it may import or ANY), from docs/design.md §1."""
    table = {}
    for cells in _rows():
        layers_cell, imports_cell = cells[0], cells[-1]
        layers: set[str] | str = set()
        packages: set[str] | str = set()
        for part in imports_cell.split(";"):
            for token in (t.strip() for t in part.split(",")):
                if token.startswith("`"):
                    layers.add(token.strip("`").rstrip("/"))
                elif token == ALL:
                    layers = ALL
                elif token == ANY:
                    packages = ANY
                elif token and token != "nothing":
                    packages.add(token)
        for name in re.findall(r"`([^`]+)`", layers_cell):
            table[name.rstrip("/")] = (layers, packages)
    return table


def module_files() -> list[Path]:
    return sorted(f for p in PROJECT for f in (ROOT / p).rglob("*.py"))


def place(path: str) -> list[str]:
    """The layers whose longest matching entry holds ``path`` (exactly one, for a placed module)."""
    best, layers = 0, []
    for layer, entries in PLACES.items():
        for e in entries:
            if path == e or (e.endswith("/") and path.startswith(e)):
                if len(e) > best:
                    best, layers = len(e), [layer]
                elif len(e) == best:
                    layers.append(layer)
    return layers


def module_path(name: str) -> str | None:
    """The repository path of project module ``name``, or None if there is none."""
    base = name.replace(".", "/")
    for p in (base + ".py", base + "/__init__.py"):
        if (ROOT / p).is_file():
            return p
    return None


def imports(f: Path) -> list[tuple[int, str]]:
    """(line, module) for every import in ``f``, relative ones resolved; ``from pkg import name`` is pkg.name
    where that is a module."""
    rel = f.relative_to(ROOT)
    package = list(rel.parent.parts)
    out = []
    for n in ast.walk(ast.parse(f.read_text(), str(rel))):
        if isinstance(n, ast.Import):
            out += [(n.lineno, a.name) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            base = ".".join(package[:len(package) - n.level + 1] + ([n.module] if n.module else [])) \
                if n.level else n.module
            for a in n.names:
                sub = f"{base}.{a.name}"
                out.append((n.lineno, sub if base.split(".")[0] in PROJECT and module_path(sub) else base))
    return out


def violations() -> list[str]:
    table = design_table()
    bad = [f"docs/design.md §1 has no row for layer {name!r}" for name in PLACES if name not in table]
    bad += [f"layer {name!r} of docs/design.md §1 has no place in PLACES" for name in table if name not in PLACES]
    for f in module_files():
        rel = f.relative_to(ROOT).as_posix()
        where = place(rel)
        if len(where) != 1:
            bad.append(f"{rel}: placed in {where or 'no layer'} (the layer table must place every module once)")
            continue
        layer = where[0]
        may_layers, may_packages = table.get(layer, (set(), set()))
        for line, mod in imports(f):
            top = mod.split(".")[0]
            if top in PROJECT:
                path = module_path(mod)
                if path is None:
                    bad.append(f"{rel}:{line}: imports {mod}, which is no module of the project")
                    continue
                target = place(path)
                if len(target) == 1 and target[0] != layer and may_layers != ALL and target[0] not in may_layers:
                    bad.append(f"{rel}:{line}: {layer} imports {mod} ({target[0]})")
            elif top not in sys.stdlib_module_names and may_packages != ANY and top not in may_packages:
                bad.append(f"{rel}:{line}: {layer} imports the package {top}")
    return bad


def test_every_module_imports_only_what_its_layer_of_the_design_allows():
    assert violations() == []


def test_the_checker_sees_an_upward_import_a_runtime_importing_another_and_an_unplaced_module(tmp_path,
                                                                                               monkeypatch):
    """The check itself, on a copy of the tree with three faults planted: the model importing the simulator (in a
    function), the vehicle importing the proxy, and a module no layer holds."""
    import shutil

    for p in PROJECT:
        shutil.copytree(ROOT / p, tmp_path / p, ignore=shutil.ignore_patterns("*.pyc", "__pycache__", "*.pt"))
    (tmp_path / "docs").mkdir()
    shutil.copy(ROOT / "docs" / "design.md", tmp_path / "docs" / "design.md")
    channel, track = tmp_path / "gsrc_mav" / "model" / "channel.py", tmp_path / "vehicle_sim" / "track.py"
    n_channel, n_track = (len(f.read_text().splitlines()) for f in (channel, track))
    with open(channel, "a") as f:
        f.write("\n\ndef _upward():\n    from ..sim import simulator  # noqa: F401\n")
    with open(track, "a") as f:
        f.write("\nimport emulator.proxy  # noqa: F401,E402\n")
    (tmp_path / "gsrc_mav" / "stray.py").write_text("import numpy\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert sorted(violations()) == [
        f"gsrc_mav/model/channel.py:{n_channel + 4}: model imports gsrc_mav.sim.simulator (sim)",
        "gsrc_mav/stray.py: placed in no layer (the layer table must place every module once)",
        f"vehicle_sim/track.py:{n_track + 2}: vehicle_sim imports emulator.proxy (emulator)"]


def design_holds() -> dict[str, str]:
    """layer -> its row's "holds" cell in docs/design.md §1."""
    out = {}
    for cells in _rows():
        for name in re.findall(r"`([^`]+)`", cells[0]):
            out[name.rstrip("/")] = cells[1]
    return out


def test_every_module_of_a_folder_layer_is_named_in_its_row_of_the_design():
    """The layer table says what each module is for: every module directly in a layer's folder stands in its row
    (in backticks), so a module split off or added is named where a reader looks first."""
    holds = design_holds()
    missing = []
    for layer, entries in PLACES.items():
        for e in entries:
            if not e.endswith("/"):
                continue
            named = set(re.findall(r"`([^`]+)`", holds[layer]))
            for f in sorted((ROOT / e).glob("*.py")):
                if f.stem != "__init__" and f.stem not in named:
                    missing.append(f"{e}{f.name}")
    assert missing == [], f"docs/design.md §1 names no row entry for: {', '.join(missing)}"
