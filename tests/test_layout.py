"""The floors stay true: walk every module's imports (``ast``) and check the layering.

Floor 1 (pure maths, no I/O) < 2 (the experiment) < 3 (the contract and
plumbing) < 4 (the processes) < 5 (the application); docs/architecture.md.
A module may import its own floor or a lower one, never a higher one. A new
module must be given a floor here (the test fails until it is), and its
docstring must name it.
"""

from __future__ import annotations

import ast
import re
import tomllib
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agents", "world", "topology", "experiment", "bus", "formation")

# Modules of agents/ and world/ that are processes; the rest of those packages is pure.
PROCESSES = {"agents.node", "agents.__main__", "world.node", "world.__main__"}
FLOOR_OF_PACKAGE = {"agents": 1, "world": 1, "topology": 1, "experiment": 2, "bus": 3, "formation": 5}

# What a pure module may not import: no network, no CLI, no wire encoding, no files, no clock.
IMPURE = {"zenoh", "click", "msgpack", "mcap", "tqdm", "matplotlib", "time", "datetime", "os", "pathlib",
          "io", "socket", "subprocess", "threading", "signal", "tomllib", "json", "random"}

# Fragments of Zenoh keys: an f-string holding one builds a key, which only bus/keys.py may do.
KEY_FRAGMENTS = re.compile(r"/agent/|/world/|/alive/|/ready/|/done/|/topology|/control|/status|/\*|^@/|\?step=")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


@cache
def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[module_name(path)] = path
    return out


def floor(module: str) -> int:
    if module in PROCESSES:
        return 4
    return FLOOR_OF_PACKAGE[module.split(".")[0]]


@cache
def tree(module: str) -> ast.Module:
    return ast.parse(modules()[module].read_text(), filename=str(modules()[module]))


def imports(module: str) -> set[str]:
    """Every module named by an import anywhere in `module` (functions included)."""
    out: set[str] = set()
    for node in ast.walk(tree(module)):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            # ``from bus import keys`` imports the module bus.keys
            out |= {f"{node.module}.{alias.name}" for alias in node.names
                    if f"{node.module}.{alias.name}" in modules()}
    return out


def project_imports(module: str) -> set[str]:
    return {name for name in imports(module) if name in modules()}


def test_every_module_has_a_floor_and_names_it() -> None:
    for module in modules():
        level = floor(module)  # a KeyError here: a new package needs a floor
        doc = ast.get_docstring(tree(module)) or ""
        if modules()[module].name == "__init__.py" and not doc:
            pytest.fail(f"{module}: package docstring missing")
        assert f"floor {level}" in doc.lower(), f"{module}: its docstring does not say 'Floor {level}'"


@pytest.mark.parametrize("module", sorted(modules()))
def test_no_upward_import(module: str) -> None:
    for target in project_imports(module):
        assert floor(target) <= floor(module), (
            f"{module} (floor {floor(module)}) imports {target} (floor {floor(target)}): an upward import")


@pytest.mark.parametrize("module", sorted(m for m in modules() if floor(m) == 1))
def test_pure_modules_import_no_io(module: str) -> None:
    bad = {name for name in imports(module) if name.split(".")[0] in IMPURE}
    assert not bad, f"{module} is pure (floor 1) but imports {sorted(bad)}"


def test_only_the_node_modules_of_agents_and_world_touch_zenoh() -> None:
    touching = {m for m in modules() if any(n.split(".")[0] == "zenoh" for n in imports(m))}
    assert {m for m in touching if m.split(".")[0] in ("agents", "world")} == {"agents.node", "world.node"}
    assert not {m for m in touching if m.split(".")[0] in ("topology", "experiment")}


def test_no_import_cycle() -> None:
    # Between modules, and between packages on the same floor (agents/ and
    # world/ each hold floor 1 and floor 4, so a package is split by floor).
    def cycle(graph: dict[str, set[str]]) -> list[str] | None:
        state: dict[str, int] = {}
        path: list[str] = []

        def visit(v: str) -> list[str] | None:
            state[v] = 1
            path.append(v)
            for w in sorted(graph.get(v, ())):
                if state.get(w) == 1:
                    return path[path.index(w):] + [w]
                if w not in state and (found := visit(w)):
                    return found
            state[v] = 2
            path.pop()
            return None

        for v in sorted(graph):
            if v not in state and (found := visit(v)):
                return found
        return None

    module_graph = {m: project_imports(m) - {m} for m in modules()}
    assert cycle(module_graph) is None, f"import cycle: {' -> '.join(cycle(module_graph))}"

    def unit(m: str) -> str:
        return f"{m.split('.')[0]}@{floor(m)}"

    unit_graph: dict[str, set[str]] = {}
    for m, targets in module_graph.items():
        unit_graph.setdefault(unit(m), set()).update(unit(t) for t in targets if unit(t) != unit(m))
    assert cycle(unit_graph) is None, f"package cycle: {' -> '.join(cycle(unit_graph))}"


def test_the_linter_names_every_process_and_every_pure_module_of_agents_and_world() -> None:
    """``lint-imports`` (pyproject.toml) says floor 4 by name: its lists must be this file's ``PROCESSES`` and
    every other module of agents/ and world/, so that a new module there is checked too."""
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    forbidden = next(c for c in contracts if c["type"] == "forbidden")
    assert set(forbidden["forbidden_modules"]) == PROCESSES
    pure = {m for m in modules() if m.split(".")[0] in ("agents", "world") and m not in PROCESSES
            and m not in ("agents", "world")}
    missing = pure - set(forbidden["source_modules"])
    assert not missing, f"pure modules not in the linter's forbidden contract: {sorted(missing)}"


def test_every_room_of_formation_says_what_it_may_import() -> None:
    rooms = [m for m in modules() if m.count(".") == 1 and m.startswith("formation.")
             and modules()[m].name == "__init__.py"]
    assert len(rooms) >= 8
    for room in rooms:
        doc = (ast.get_docstring(tree(room)) or "").lower()
        assert "may import" in doc, f"{room}: its docstring does not say what it may import"


@pytest.mark.parametrize("module", sorted(m for m in modules() if m != "bus.keys"))
def test_keys_are_built_only_in_bus_keys(module: str) -> None:
    for node in ast.walk(tree(module)):
        if isinstance(node, ast.JoinedStr):
            literal = "".join(v.value for v in node.values if isinstance(v, ast.Constant) and isinstance(v.value, str))
            assert not KEY_FRAGMENTS.search(literal), (
                f"{module}:{node.lineno}: an f-string builds a Zenoh key ({literal!r}); use bus.keys")


def test_the_checks_see_a_violation() -> None:
    """The walkers above do find what they look for (so the tests are not vacuous)."""
    assert "zenoh" in imports("bus.net") and "bus.keys" in project_imports("bus.net")
    assert "experiment.scenario" in project_imports("bus.node")
    fake = ast.parse('k = f"{ns}/agent/{i}/estimate"')
    literal = "".join(v.value for v in ast.walk(fake) if isinstance(v, ast.Constant) and isinstance(v.value, str))
    assert KEY_FRAGMENTS.search(literal)
    assert floor("agents.node") == 4 and floor("agents.observer") == 1 and floor("formation.cli") == 5
