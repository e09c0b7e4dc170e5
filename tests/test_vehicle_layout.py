"""The vehicle's modules as the runtime composes them: every module of vehicle_sim/ imports, none imports one that
imports it back (the import graph, read with ast as tests/test_layers.py reads it, has no cycle), and the vehicle's
attributes are the ones its class declares (a capability module returns what it builds; it never sets an attribute
on the vehicle)."""

from __future__ import annotations

import ast
import importlib

from gsrc_mav.benchmarks.harness import free_port
from gsrc_mav.model.scenario import load_scenario
from tests.test_layers import ROOT, imports
from vehicle_sim.runtime import Vehicle, VehicleConfig

PACKAGE = "vehicle_sim"


def import_graph(package: str, root=ROOT) -> dict[str, set[str]]:
    """module -> the modules of ``package`` (under ``root``) it imports, anywhere in it (function-local imports
    too)."""
    graph = {}
    for f in sorted((root / package).glob("*.py")):
        name = package if f.stem == "__init__" else f"{package}.{f.stem}"
        # The package itself is left out as a target: importing any submodule runs it first.
        graph[name] = {mod for _, mod in imports(f) if mod.startswith(package + ".") and mod != name}
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (its modules in order, the first again at the end), or None."""
    state: dict[str, str] = {}          # "open" while on the path, "done" once every path from it is explored
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def test_every_vehicle_module_imports_and_the_import_graph_has_no_cycle():
    graph = import_graph(PACKAGE)
    assert len(graph) == len(list((ROOT / PACKAGE).glob("*.py"))) >= 12
    for name in graph:
        importlib.import_module(name)
    assert cycle(graph) is None
    # The runtime composes the capabilities; the mission protocol does not know who flies it.
    assert {f"{PACKAGE}.mission", f"{PACKAGE}.auto"} <= graph[f"{PACKAGE}.runtime"]
    assert f"{PACKAGE}.auto" not in graph[f"{PACKAGE}.mission"]


def test_the_cycle_finder_finds_a_cycle_through_a_function_local_import_and_none_in_a_tree(tmp_path, monkeypatch):
    import tests.test_layers as layers

    pkg = tmp_path / PACKAGE
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("from .c import X\n")
    (pkg / "c.py").write_text("X = 1\n\n\ndef late():\n    from .a import b  # noqa: F401\n")
    monkeypatch.setattr(layers, "ROOT", tmp_path)      # where its import reader resolves modules
    graph = import_graph(PACKAGE, tmp_path)
    assert graph == {PACKAGE: set(), f"{PACKAGE}.a": {f"{PACKAGE}.b"}, f"{PACKAGE}.b": {f"{PACKAGE}.c"},
                     f"{PACKAGE}.c": {f"{PACKAGE}.a"}}
    assert cycle(graph) == [f"{PACKAGE}.a", f"{PACKAGE}.b", f"{PACKAGE}.c", f"{PACKAGE}.a"]
    assert cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_a_vehicle_has_only_the_attributes_its_class_declares_and_no_module_sets_one():
    sc = load_scenario("realistic")
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{free_port()}"))
    try:
        declared = set(Vehicle.__annotations__)
        assert set(vars(v)) == declared, (set(vars(v)) - declared, declared - set(vars(v)))
        assert {"missions", "navigator", "param_stream"} <= declared
        assert v.navigator.missions is v.missions and v.navigator in v.scheduler.processes
        assert v.param_stream.params is v.params
    finally:
        v.endpoint.close()
    # No capability module assigns to an attribute of the vehicle it is given (``vehicle.x = ...``).
    for f in sorted((ROOT / PACKAGE).glob("*.py")):
        for n in ast.walk(ast.parse(f.read_text())):
            targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(
                n, (ast.AugAssign, ast.AnnAssign)) else []
            for t in targets:
                assert not (isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name)
                            and t.value.id == "vehicle"), f"{f.name}:{n.lineno} sets vehicle.{t.attr}"
