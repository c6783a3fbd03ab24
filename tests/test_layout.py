"""The layout's rules, read from the code's own imports: one direction between packages and layers, no
import cycle, no private name imported across modules, a plant that knows nothing of a ground station."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavlink_dialect", "sitl_plant", "gcs_formation")
STATION_WORDS = ("STATION_ENDPOINT", "StationKeys", "/leader/trajectory", "/formation/offsets", "/status\"",
                 "/command\"", "/reply\"", "gcs_formation", "gcs-formation")
"""What the plant must not name: the ground station's endpoint, its keys, its package."""


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "generated" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(mod: str, path: Path) -> list[tuple[str, str]]:
    """(imported module, imported name or '') for every import of the project's own modules."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(t, "") for a in node.names if (t := _resolve(a.name))]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join([*parts, *([base] if base else [])])
            for a in node.names:
                if (t := _resolve(f"{base}.{a.name}")) and t == f"{base}.{a.name}":
                    out.append((t, ""))
                elif t := _resolve(base):
                    out.append((t, a.name))
    return [(t, n) for t, n in out if t != mod]


EDGES = {m: _imports(m, p) for m, p in MODULES.items()}


def test_the_layout_was_read():
    assert len(MODULES) > 60 and "sitl_plant.physics.dynamics" in MODULES and "gcs_formation.station" in MODULES
    assert any(t == "sitl_plant.physics.params" for t, _ in EDGES["gcs_formation.control.backstepping"])


def test_no_import_cycle():
    graph = {m: {t for t, _ in e} for m, e in EDGES.items()}
    # A module's package __init__ runs before it; an edge into one's own package is no cycle.
    for m in graph:
        graph[m] = {t for t in graph[m] if not m.startswith(t + ".")}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append([*stack[stack.index(t):], t])
            elif t not in state:
                visit(t, [*stack, t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, [" -> ".join(c) for c in cycles[:5]]


def test_no_private_name_crosses_modules():
    crossing = [f"{m} <- {t}.{n}" for m, e in EDGES.items() for t, n in e
                if n.startswith("_") and not n.startswith("__")]
    assert not crossing, crossing


@pytest.mark.parametrize(("lower", "upper"), [("mavlink_dialect", "sitl_plant"), ("mavlink_dialect", "gcs_formation"),
                                              ("sitl_plant", "gcs_formation")])
def test_packages_import_in_one_direction(lower, upper):
    wrong = [f"{m} -> {t}" for m, e in EDGES.items() if m.startswith(lower) for t, _ in e if t.startswith(upper)]
    assert not wrong, wrong


def test_the_plant_names_no_ground_station_concept():
    named = [(m, w) for m, p in MODULES.items() if m.startswith("sitl_plant")
             for w in STATION_WORDS if w in p.read_text(encoding="utf-8")]
    assert not named, named


LAYERS = ["gcs_formation.control", "gcs_formation.scenario", "gcs_formation.log", "gcs_formation.bus",
          "gcs_formation.station", "gcs_formation.run", "gcs_formation.cli"]
"""The ground station's layers, lowest first: each imports only layers before it (and simulate, study)."""


def _layer(m: str) -> int | None:
    return next((i for i, lay in enumerate(LAYERS) if m == lay or m.startswith(lay + ".")), None)


def test_ground_layers_import_downwards():
    wrong = []
    for m, e in EDGES.items():
        lm = _layer(m)
        for t, _ in e:
            lt = _layer(t)
            if lm is not None and lt is not None and lt > lm:
                wrong.append(f"{m} -> {t}")
    assert not wrong, wrong


def test_every_package_says_what_it_is_and_may_import():
    for m, p in MODULES.items():
        if p.name == "__init__.py":
            doc = ast.get_docstring(ast.parse(p.read_text(encoding="utf-8")))
            assert doc and "import" in doc.lower(), f"{m}: its docstring must say what it is and what it may import"


def test_no_test_module_imports_another():
    """Shared fixtures and helpers live in conftest.py or helper modules, never in a test module."""
    wrong = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            wrong += [f"{path.name} imports {n}" for n in names if n.startswith("tests.test_")]
    assert not wrong, wrong
