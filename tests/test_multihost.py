"""End-to-end: processes that are not the orchestrator's children, as on other hosts.

`formation run --spawn none` spawns nothing and serves the scenario; the world
and the robots are started by hand (here: as separate process trees on
loopback, with no parent pid and no scenario argument). The containerised
versions of these tests are in test_docker.py.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import (
    FormationProcess,
    free_endpoint,
    listening_peer,
    reference_trace,
    run_cli,
    scenario_doc,
    unique_ns,
    wait_for_tokens,
    wait_until,
    write_scenario,
)

from bus import keys
from bus.liveliness import TokenWatch
from bus.node import ORPHAN_MARGIN_S, orphan_timeout
from bus.records import merge_records
from experiment.scenario import load
from formation.sim.simulator import Trace

pytestmark = pytest.mark.e2e

N = 4




def team(launch: Callable[..., FormationProcess], endpoint: str, ns: str, clock: str,
         robots: range = range(1, N + 1)) -> dict[str, FormationProcess]:
    """The world and the robots, each its own process tree, no scenario argument, no parent pid."""
    common = ["--connect", endpoint, "--namespace", ns, "--clock", clock]
    procs = {"world": launch(["world", *common], name="world")}
    for i in robots:
        procs[f"robot {i}"] = launch(["agent", "--id", str(i), *common], name=f"robot{i}")
    return procs


def orchestrator(launch: Callable[..., FormationProcess], tmp_path: Path, scenario: Path, endpoint: str,
                 ns: str, clock: str, *extra: str) -> FormationProcess:
    return launch(["run", scenario, "--spawn", "none", "--listen", endpoint, "--out", tmp_path / "run",
                   "--clock", clock, "--no-figures", "--no-export", "--namespace", ns, *extra], name="orchestrator")


@pytest.mark.timeout(180)
def test_spawn_none_serves_the_scenario_and_hand_started_processes_equal_the_simulator(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=4.0))
    endpoint, ns = free_endpoint(), unique_ns("m")
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "sim")
    wait_until(lambda: "spawning nothing" in orch.stderr(), 30.0, what="the orchestrator's announcement")
    err = orch.stderr()
    assert f"formation agent --id 3 --connect {endpoint} --namespace {ns} --clock sim" in err, err
    procs = team(launch, endpoint, ns, "sim")
    assert orch.wait(120) == 0, orch.describe()
    for p in procs.values():
        assert p.wait(30) == 0, p.describe()
        assert "scenario small (sha256 " in p.stderr(), p.stderr()
    got, ref = Trace.load(tmp_path / "run" / "trace.npz"), reference_trace(scenario)
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    # no shared disk: each process kept its record where it ran and the orchestrator fetched it over Zenoh
    assert sorted(p.name for p in (tmp_path / "run" / "records").iterdir()) == [
        *(f"agent-{i}.mcap" for i in range(1, N + 1)), "orchestrator.mcap", "world.mcap"]
    assert "was not fetched" not in orch.stderr() and "is incomplete" not in orch.stderr(), orch.stderr()


@pytest.mark.timeout(120)
def test_a_process_with_another_scenario_is_refused_in_one_line(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=4.0))
    other = write_scenario(tmp_path / "other.toml", scenario_doc(duration=5.0))
    endpoint, ns = free_endpoint(), unique_ns("m")
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "sim", "--startup-timeout", "60")
    wait_until(lambda: "spawning nothing" in orch.stderr(), 30.0, what="the orchestrator's announcement")
    r = run_cli(["agent", "--id", "1", other, "--connect", endpoint, "--namespace", ns], timeout=60)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2 and "is not the scenario the orchestrator runs (sha256" in lines[1], lines
    orch.proc.send_signal(signal.SIGINT)
    assert orch.wait(30) == 130


@pytest.mark.timeout(120)
def test_processes_without_a_parent_leave_only_after_the_orphan_timeout(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=300.0))
    endpoint, ns = free_endpoint(), unique_ns("m")
    # the processes have no --orphan-timeout of their own: the orchestrator's start command carries its
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "real", "--orphan-timeout", "6")
    procs = team(launch, endpoint, ns, "real")
    wait_until(lambda: "run (real clock): step" in orch.stderr() or None, 60.0, interval=0.2,
               what="the run going")
    orch.proc.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    for name, p in procs.items():
        assert p.wait(40) == 0, p.describe()  # leave cleanly, rc 0, once the orphan timeout is over
        err = p.stderr()
        assert "no sign of the orchestrator since step" in err, (name, err)
        assert "the orchestrator is gone (no sign of it for 6 s, the orphan timeout)" in err, (name, err)
    assert time.monotonic() - killed >= 6.0


def test_the_orphan_timeout_outlasts_the_run_unless_given() -> None:
    sc = load("paper")  # 1200 steps of 0.05 s
    assert orphan_timeout(sc, 0) == pytest.approx(60.0 + ORPHAN_MARGIN_S)
    assert orphan_timeout(sc, 1000) == pytest.approx(10.0 + ORPHAN_MARGIN_S)
    assert orphan_timeout(sc, 1200) == orphan_timeout(sc, 5000) == pytest.approx(ORPHAN_MARGIN_S)
    assert orphan_timeout(sc, 1000, 7.5) == 7.5


@pytest.mark.timeout(180)
def test_a_robot_started_again_joins_the_running_team(launch: Callable[..., FormationProcess],
                                                       tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=10.0))
    endpoint, ns = free_endpoint(), unique_ns("m")
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "real")
    procs = team(launch, endpoint, ns, "real")
    wait_until(lambda: "run (real clock): step" in orch.stderr() or None, 60.0, interval=0.2, what="the run going")
    # robots on other hosts are up by their tokens, not "gone" for want of a child process of the orchestrator
    r = run_cli(["panel", "--connect", endpoint, "--namespace", ns, "status", "--json"], timeout=60)
    assert r.returncode == 0, r.stderr
    assert {rid: robot["alive"] for rid, robot in json.loads(r.stdout)["robots"].items()} == {
        str(i): True for i in range(1, N + 1)}, r.stdout
    procs["robot 2"].proc.send_signal(signal.SIGKILL)
    procs["robot 2"].wait(10)
    again = launch(["agent", "--id", "2", "--connect", endpoint, "--namespace", ns, "--clock", "real"],
                   name="robot2-again")
    assert orch.wait(120) == 0, orch.describe()
    assert again.wait(30) == 0, again.describe()
    err = again.stderr()
    assert "the run has already started; joining it at step" in err and "warm restart at step" in err, err
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["2"]["last_step"] == status["1"]["last_step"] >= 199  # it ran to the end with the others
    # both lives of robot 2 kept a record (the killed one's cut where it died); the second served both
    lives = {m.path.name: m.messages for m in merge_records(
        [tmp_path / "run" / "records" / f for f in ("agent-2.mcap", "agent-2.1.mcap")], tmp_path / "two.mcap")}
    assert lives["agent-2.mcap"] > 0 and lives["agent-2.1.mcap"] > 0, lives
    # a joiner is not flagged overloaded (here it joins within a slot; a longer join skip is not counted either)
    assert status["2"]["overload"]["worst"] <= 0.05, status["2"]


def staggered_team(launch: Callable[..., FormationProcess], endpoint: str, ns: str, robots: range,
                   gap_s: float) -> float:
    """The world and ``robots`` started one after another, each ``gap_s`` after the one before came alive (a
    machine slow to start N processes); returns the monotonic time the last one came alive."""
    with listening_peer(ns) as (session, watcher):
        watch = TokenWatch(session, keys.token_pattern(ns, "alive"))
        common = ["--connect", endpoint, "--connect", watcher, "--namespace", ns, "--clock", "sim"]
        roles = [(keys.WORLD_ROLE, ["world"]), *((keys.agent_role(i), ["agent", "--id", str(i)]) for i in robots)]
        for n, (role, argv) in enumerate(roles):
            proc = launch([*argv, *common], name=role.replace("/", ""))
            wait_for_tokens(watch, [keys.token_key(ns, "alive", role)], 60.0, proc)
            came = time.monotonic()
            if n < len(roles) - 1:
                time.sleep(gap_s)  # the gap is the test's input: a slow start, shorter than the timeout
        watch.close()
    return came


@pytest.mark.timeout(180)
def test_the_startup_timeout_counts_from_the_last_process_that_came(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """Five processes 1.5 s apart (9 s or more in all) start under a 6 s timeout; a sixth that never comes is
    named 6 s after the last that did."""
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=2.0))
    endpoint, ns = free_endpoint(), unique_ns("m")
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "sim", "--startup-timeout", "6")
    launched = time.monotonic()
    staggered_team(launch, endpoint, ns, range(1, N + 1), 1.5)
    assert time.monotonic() - launched > 6.0 + 1.5
    assert orch.wait(120) == 0, orch.describe()

    endpoint, ns = free_endpoint(), unique_ns("m")
    orch = orchestrator(launch, tmp_path / "b", scenario, endpoint, ns, "sim", "--startup-timeout", "6")
    last = staggered_team(launch, endpoint, ns, range(1, N), 1.5)  # robot N never comes
    assert orch.wait(60) == 1, orch.describe()
    failed = time.monotonic()
    err = orch.stderr()
    assert f"robot {N} did not come alive within 6 s of the last process that did" in err, err
    assert "Traceback" not in err, err
    assert 6.0 <= failed - last < 6.0 + 10.0, failed - last


def test_formation_help_lists_the_spawn_option() -> None:
    r = subprocess.run([sys.executable, "-m", "formation", "run", "--help"], capture_output=True, text=True,
                       timeout=30)
    assert "--spawn [local|none]" in r.stdout
