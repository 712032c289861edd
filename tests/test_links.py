"""``formation run --links``: what ``auto`` (the default) picks, the one line that names a lost mesh link at
start-up, and a ring too large for a mesh on 2 cores that starts with the default flags (issue 30, target 4)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from click.testing import CliRunner
from e2e_helpers import run_cli, unique_ns
from test_realtime import ring_text

from bus import keys
from bus.net import MESH_MAX_ROBOTS, resolve_links
from formation.cli import main
from formation.runtime.children import Child, mesh_failure, spawn_order

pytestmark = pytest.mark.timeout(30)

NS = "test-links"


def test_auto_is_mesh_up_to_the_threshold_and_neighbours_above_it() -> None:
    assert resolve_links("auto", 1) == "mesh"
    assert resolve_links("auto", MESH_MAX_ROBOTS) == "mesh"
    assert resolve_links("auto", MESH_MAX_ROBOTS + 1) == "neighbours"
    assert resolve_links("auto", 100) == "neighbours"
    for n in (5, MESH_MAX_ROBOTS + 1, 100):  # an explicit choice is kept at every size
        assert resolve_links("mesh", n) == "mesh"
        assert resolve_links("neighbours", n) == "neighbours"


def test_a_programmatic_run_resolves_auto_as_the_command_does(tmp_path: Path) -> None:
    """RunOptions' default is ``auto`` too: a caller of the Orchestrator (formation.studies, a script) gets a
    mesh for the paper and neighbour links for a ring above MESH_MAX_ROBOTS, as ``formation run`` does."""
    from bus.net import NetOptions
    from formation.runtime.orchestrator import Orchestrator
    from formation.runtime.state import RunOptions

    assert RunOptions().links == "auto"
    assert Orchestrator("paper", tmp_path / "a", RunOptions(), NetOptions()).state.opts.links == "mesh"
    big = tmp_path / "ring.toml"
    big.write_text(ring_text(MESH_MAX_ROBOTS + 1, 2.0))
    assert Orchestrator(str(big), tmp_path / "b", RunOptions(), NetOptions()).state.opts.links == "neighbours"
    assert Orchestrator(str(big), tmp_path / "c", RunOptions(links="mesh"), NetOptions()).state.opts.links == "mesh"


def test_the_threshold_is_below_the_smallest_ring_measured_not_to_start_as_a_mesh() -> None:
    assert MESH_MAX_ROBOTS < 60  # docs/performance.md, 2026-12-24 (third session): 60, 70 and 100 failed


def test_run_help_says_what_auto_picks() -> None:
    r = CliRunner().invoke(main, ["run", "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "[default: auto]" in text
    assert f"auto: mesh up to {MESH_MAX_ROBOTS} robots, neighbours above" in text


def _run(links: str = "mesh", t0: float | None = None, n: int = 100) -> Any:
    return SimpleNamespace(opts=SimpleNamespace(links=links), t0=t0, ns=NS, sc=SimpleNamespace(n_agents=n),
                           session=None)


def _child(tmp_path: Path, tail: str) -> Child:
    log = tmp_path / "agent_1.log"
    log.write_text(f"robot 1: pid 1, namespace {NS}\n{tail}\n")
    return Child("robot 1", None, log)  # type: ignore[arg-type]


def _alive(*roles: str) -> set[str]:
    return {keys.token_key(NS, "alive", r) for r in roles}


LOST = (f"robot 1: error: no sign of world, robot 2, robot 100 after 30 s since the last peer that came "
        f"(namespace '{NS}')")


def test_a_robot_that_never_saw_peers_the_orchestrator_sees_is_named_with_the_lost_mesh_link(tmp_path: Path) -> None:
    child = _child(tmp_path, LOST)
    line = mesh_failure(_run(), child, _alive(keys.WORLD_ROLE, keys.agent_role(2), keys.agent_role(100)))
    assert line is not None and "\n" not in line
    assert line.startswith("robot 1 never saw world, robot 2, robot 100, which the orchestrator sees")
    assert "--links mesh" in line and "all 102 processes link pairwise" in line
    assert f"Run with --links neighbours (the default, --links auto, picks it above {MESH_MAX_ROBOTS} robots)" in line


def test_no_mesh_line_for_another_failure(tmp_path: Path) -> None:
    seen = _alive(keys.WORLD_ROLE, keys.agent_role(2), keys.agent_role(100))
    lost = _child(tmp_path, LOST)
    assert mesh_failure(_run(links="neighbours"), lost, seen) is None  # no gossip links to lose
    assert mesh_failure(_run(t0=1.0), lost, seen) is None  # after the start: not the start-up's links
    # robot 100 never came alive for the orchestrator either: a process that did not start, not a lost link
    assert mesh_failure(_run(), lost, _alive(keys.WORLD_ROLE, keys.agent_role(2))) is None
    other = _child(tmp_path, "robot 1: error: the scenario's digest does not match")
    assert mesh_failure(_run(), other, seen) is None


@pytest.mark.e2e
@pytest.mark.timeout(150)
def test_a_ring_of_60_starts_with_the_default_flags(tmp_path: Path) -> None:
    """60 robots, real time, every flag at its default but the robot model: as a mesh this ring did not start
    on 2 cores (links lost at start-up); ``--links auto`` links it by neighbours and it completes."""
    spec = tmp_path / "ring60.toml"
    spec.write_text(ring_text(60, 1.0))
    out = tmp_path / "run"
    r = run_cli(["run", spec, "--out", out, "--robot", "point", "--no-figures", "--no-export",
                 "--namespace", unique_ns("links")], timeout=140)
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((out / "run.json").read_text())
    assert info["state"] == "completed" and info["links"] == "neighbours"
    status = json.loads((out / "status.json").read_text())
    assert len(status) == 60 and all(s["last_step"] >= 1 for s in status.values()), status


def test_robots_are_spawned_breadth_first_so_neighbours_start_together() -> None:
    """A robot's wait for its neighbours counts from the last of them that came: in id order a ring's robot 1
    (first wave) waited for robot N (last wave) and gave up at N = 120 on a slow VM."""
    ring = [(i, i % 6 + 1) for i in range(1, 7)]
    assert spawn_order(6, ring) == [1, 2, 6, 3, 5, 4]
    n = 120
    big = [(i, i % n + 1) for i in range(1, n + 1)]
    order = spawn_order(n, big)
    assert sorted(order) == list(range(1, n + 1))
    place = {robot: k for k, robot in enumerate(order)}
    spread = max(max(place[a], place[b]) - min(place[a], place[b]) for a, b in big)
    assert spread <= 2, spread  # in id order: 119 (robots 1 and 120)
    # either direction of a link counts, and robots no link reaches come after, the lowest first
    assert spawn_order(6, [(2, 1), (5, 4), (4, 6)]) == [1, 2, 3, 4, 5, 6]
    assert spawn_order(3, []) == [1, 2, 3]
