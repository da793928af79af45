"""The architecture's rules (docs/design.md §3), read off the source: who may import whom, no
import cycles, and the size limits that keep modules and functions readable."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bridge", "vehicle_sitl", "ground_station")
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80
LONG_ON_PURPOSE: dict[str, str] = {}      # "path:function" -> why it may be longer


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Project modules `name` imports anywhere in its file (TYPE_CHECKING and lazy ones too)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):
                found.add(t)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


@pytest.mark.parametrize("low, high", [("bridge", "ground_station"), ("bridge", "vehicle_sitl"),
                                       ("vehicle_sitl", "ground_station")])
def test_lower_layers_never_import_higher_ones(low, high):
    bad = {m: sorted(d for d in deps if d.split(".")[0] == high)
           for m, deps in GRAPH.items() if m.split(".")[0] == low}
    assert not {m: d for m, d in bad.items() if d}


# Inside each package, the rooms (sub-packages and top-level modules) a room may import besides
# itself: what is not listed is forbidden. A new room must be added here, with its rule.
ROOMS: dict[str, set[str]] = {
    "bridge.mavlink": set(),                                     # MAVLink itself: dialect, frames, PX4, signing
    "bridge.link": {"bridge.mavlink"},                           # one vehicle's link, built on it
    "bridge.zenoh": {"bridge.stop_signal"},                      # the zenoh contract and router
    "bridge.link_impairment": set(),
    "bridge.stop_signal": set(),
    "bridge.relay": {"bridge.mavlink", "bridge.link_impairment", "bridge.stop_signal"},
    "bridge.mav2zenoh": {"bridge.mavlink", "bridge.link", "bridge.zenoh"},
    "bridge.bridge_cli": {"bridge.mavlink", "bridge.link", "bridge.zenoh", "bridge.mav2zenoh"},
    "ground_station.formation": set(),                           # the paper's kinematics and control law
    "ground_station.environment": {"ground_station.formation"},
    "ground_station.planner": {"ground_station.formation", "ground_station.environment"},
    "ground_station.flight": {"ground_station.formation", "ground_station.environment", "ground_station.planner"},
    "ground_station.outputs": {"ground_station.formation", "ground_station.planner", "ground_station.flight"},
    "ground_station.fleets": {"ground_station.formation", "ground_station.environment", "ground_station.planner",
                              "ground_station.flight", "ground_station.outputs"},
    "ground_station.cli": {"ground_station.formation", "ground_station.environment", "ground_station.planner",
                           "ground_station.flight", "ground_station.outputs", "ground_station.fleets"},
    "vehicle_sitl.dynamics": set(),                              # the airframe and its air
    "vehicle_sitl.control": {"vehicle_sitl.dynamics"},           # sensing, estimation, control
    "vehicle_sitl.vehicle": {"vehicle_sitl.dynamics", "vehicle_sitl.control"},
    "vehicle_sitl.autopilot": {"vehicle_sitl.dynamics", "vehicle_sitl.control", "vehicle_sitl.vehicle"},
    "vehicle_sitl.mavlink": {"vehicle_sitl.dynamics", "vehicle_sitl.control", "vehicle_sitl.autopilot"},
    "vehicle_sitl.clock": set(),
    "vehicle_sitl.truth": {"vehicle_sitl.dynamics"},
    "vehicle_sitl.runner": {"vehicle_sitl.dynamics", "vehicle_sitl.control", "vehicle_sitl.vehicle",
                            "vehicle_sitl.autopilot", "vehicle_sitl.mavlink", "vehicle_sitl.clock", "vehicle_sitl.truth"},
    "vehicle_sitl.cli": {"vehicle_sitl.dynamics", "vehicle_sitl.control", "vehicle_sitl.vehicle",
                         "vehicle_sitl.autopilot", "vehicle_sitl.runner"},
    "vehicle_sitl.__main__": {"vehicle_sitl.cli"},
    "vehicle_sitl.peer": set(),                                  # what the real-autopilot launchers share
    "vehicle_sitl.px4": {"vehicle_sitl.control", "vehicle_sitl.cli", "vehicle_sitl.peer"},   # real PX4 SIH as a peer
    "vehicle_sitl.ardupilot": {"vehicle_sitl.cli", "vehicle_sitl.peer"},  # real ArduCopter SITL as a peer
    "vehicle_sitl.testing": {"vehicle_sitl.peer"},               # the SITL test fleet: tests and benchmarks only
}


def _room(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_every_room_has_a_rule():
    assert sorted({_room(m) for m in GRAPH if "." in m} - set(ROOMS)) == []


def test_rooms_import_only_the_rooms_below_them():
    bad = {m: sorted(d for d in deps if _room(d) != _room(m) and _room(d).split(".")[0] == m.split(".")[0]
                     and "." in d and _room(d) not in ROOMS[_room(m)])
           for m, deps in GRAPH.items() if "." in m}
    assert {m: d for m, d in bad.items() if d} == {}


def test_no_package_folder_holds_more_than_twelve_modules():
    crowded = {str(d.relative_to(ROOT)): n for pkg in PACKAGES for d in [ROOT / pkg, *(ROOT / pkg).rglob("*/")]
               if d.is_dir() and (d / "__init__.py").exists()
               and (n := len([f for f in d.glob("*.py") if f.name not in ("__init__.py", "__main__.py")])) > 12}
    assert crowded == {}


def test_the_test_fleet_is_imported_by_tests_and_benchmarks_only():
    users = sorted(m for m, deps in GRAPH.items()
                   if not m.startswith("vehicle_sitl.testing") and any(d.startswith("vehicle_sitl.testing") for d in deps))
    assert users == []


def test_only_the_in_process_fleet_imports_the_vehicle_simulation():
    users = sorted(m for m, deps in GRAPH.items()
                   if m.startswith("ground_station") and any(d.startswith("vehicle_sitl") for d in deps))
    assert users == ["ground_station.fleets.sim.config", "ground_station.fleets.sim.fleet"]


def test_no_import_cycles():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:                    # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_graph_is_real():
    """The checks above would pass on an empty graph: make sure imports were found."""
    assert "bridge.mavlink.frames" in GRAPH["vehicle_sitl.mavlink.streams"]
    assert "ground_station.flight.sequence" in GRAPH["ground_station.fleets.sim.fleet"]
    assert "ground_station.formation.batch" in GRAPH["ground_station.environment"]


def test_files_and_functions_stay_small():
    paths = list(MODULES.values()) + list((ROOT / "tests").glob("*.py")) + list((ROOT / "benchmarks").glob("*.py"))
    too_long = {str(p.relative_to(ROOT)): n for p in paths
                if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_FILE_LINES}
    assert too_long == {}
    long_functions = {}
    for p in paths:
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                key = f"{p.relative_to(ROOT)}:{node.name}"
                if n > MAX_FUNCTION_LINES and key not in LONG_ON_PURPOSE:
                    long_functions[key] = n
    assert long_functions == {}
