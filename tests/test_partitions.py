"""End-to-end: partitions of any length on loopback. Nobody leaves, everybody rejoins, the run completes.

Real processes (``formation run`` and its children, ``formation panel``). A
logical partition is the zenoh backend's (``formation panel isolate`` /
``partition``: the schedule drops the links); a process cut off for real is a
SIGSTOPped one: its links go silent, its peers' leases expire and its token
goes, exactly as behind a network partition, and SIGCONT heals it. The
container versions (iptables in the containers' namespaces) are in
``test_docker.py``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import (
    FormationProcess,
    cmdline,
    run_panel,
    scenario_doc,
    unique_ns,
    wait_until,
    write_scenario,
)

from experiment.scenario import dumps, load
from formation.sim.simulator import Trace
from formation.sim.simulator import run as simulate

pytestmark = [pytest.mark.e2e, pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")]

STARTUP_S = 40.0


def start(launch: Callable[..., FormationProcess], tmp_path: Path, scenario: Path, clock: str,
          *extra: str) -> tuple[FormationProcess, Path]:
    out = tmp_path / "run"
    proc = launch(["run", scenario, "--out", out, "--clock", clock, "--no-figures", "--robot", "point",
                   "--namespace", unique_ns("w"), *extra])
    wait_until(lambda: proc.poll() is None and (out / "run.json").is_file()
               and json.loads((out / "run.json").read_text()).get("endpoint"), STARTUP_S, what="the run's endpoint")
    return proc, out


def status(out: Path) -> dict:
    r = run_panel(out, "status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def wait_step(proc: FormationProcess, out: Path, step: int, timeout: float = 120.0) -> int:
    def reached() -> int | None:
        assert proc.poll() is None, proc.describe()
        now = status(out)["step"]
        return now if now >= step else None
    return wait_until(reached, timeout, interval=0.5, what=f"step {step}")


def child(proc: FormationProcess, *argv: str) -> int:
    """The pid of the orchestrator's child whose command line holds ``argv``."""
    for c in proc.descendants():
        args = cmdline(c.pid)
        if any(args[k:k + len(argv)] == list(argv) for k in range(len(args))):
            return c.pid
    raise AssertionError(f"no child with {argv}: {[cmdline(c.pid) for c in proc.descendants()]}")


def paper(tmp_path: Path, duration: float) -> Path:
    doc = load("paper").to_doc()
    doc["duration"] = duration
    path = tmp_path / "paper.toml"
    path.write_text(dumps(doc))
    return path


@pytest.mark.timeout(400)
def test_an_isolation_and_a_partition_of_40_s_in_real_time_end_with_everyone_back(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """`isolate 3` for 40 s, heal; `partition 1,2 3,4,5` for 40 s, heal: everyone stays, re-converges, exit 0."""
    proc, out = start(launch, tmp_path, paper(tmp_path, 125.0), "real")
    wait_step(proc, out, 40)
    for command, seconds in ((["isolate", 3], 40.0), (["partition", "1,2", "3,4,5"], 40.0)):
        r = run_panel(out, *command, timeout=120)
        assert r.returncode == 0, (command, r.stdout, r.stderr)
        began = time.monotonic()
        cut = status(out)
        dropped = [f"{link['a']}-{link['b']}" for link in cut["links"] if link["state"] == "dropped"]
        assert dropped, cut["links"]
        def lasted(since: float = began, length: float = seconds) -> bool:
            assert proc.poll() is None, proc.describe()
            return time.monotonic() - since >= length
        wait_until(lasted, seconds + 30, interval=0.5, what=f"{seconds:g} s of {command[0]}")
        r = run_panel(out, "heal", timeout=120)
        assert r.returncode == 0, ("heal", r.stdout, r.stderr)
        healed = status(out)["step"]

        def back(after: int = healed) -> bool:
            doc = status(out)
            robots = doc["robots"].values()
            return (all(link["state"] == "up" for link in doc["links"])
                    and all(r["alive"] and len(r["neighbours"]) == 2 and r["last_step"] > after + 40 for r in robots))
        wait_until(back, 60.0, interval=0.5, what=f"everyone back after {command[0]}")
        print(f"{' '.join(map(str, command))}: every robot up with both neighbours 2 s after the heal's step "
              f"within {time.monotonic() - began - seconds:.1f} s of the heal")
    assert proc.wait(120) == 0, proc.describe()
    run = json.loads((out / "run.json").read_text())
    assert run["state"] == "completed" and run["degraded"] == [] and run["restarts"] == {}, run
    final = json.loads((out / "summary.json").read_text())["final"]
    print(f"final errors after an isolation and a partition of 40 s each: {final}")
    assert all(v < 0.02 for v in final.values()), final
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["agent_1.log", "agent_2.log", "agent_3.log",
                                                              "agent_4.log", "agent_5.log", "world.log"]
    records = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert [(f["event"], f["kind"]) for f in records if f["kind"] != "drop" or f["event"] == "apply"][:1] == [
        ("apply", "drop")]
    assert {f["event"] for f in records} == {"apply", "end"}


@pytest.mark.timeout(300)
def test_a_lockstep_team_holds_while_a_robot_is_silent_and_still_equals_the_simulator(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """Robot 2 stopped (SIGSTOP) for 8 s, longer than the lease and the step timeout: the team holds at the
    step (nobody leaves it out), goes on when it is back, and the run equals the simulator."""
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=150.0))  # 3000 steps
    proc, out = start(launch, tmp_path, scenario, "sim")
    wait_step(proc, out, 200)
    robot2 = child(proc, "--id", "2")
    os.kill(robot2, signal.SIGSTOP)
    try:
        stopped = time.monotonic()
        wait_until(lambda: time.monotonic() - stopped > 4.0, 10.0, what="two leases")
        held = status(out)["step"]
        assert held < 3000, "the run ended before the hold: make the scenario longer"
        wait_until(lambda: time.monotonic() - stopped > 8.0, 10.0, what="8 s")
        assert status(out)["step"] == held
    finally:
        os.kill(robot2, signal.SIGCONT)
    assert proc.wait(200) == 0, proc.describe()
    got, ref = Trace.load(out / "trace.npz"), simulate(load(out / "replay.toml"))[0]
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    world = (out / "logs" / "world.log").read_text()
    # the hold is said, and that robot 2 is out of sight: in the hold's line when its token had gone by then
    # (the lease, 2 s, and the step timeout, 2 s, race), else in a line of its own
    assert "holding at step" in world, world
    assert "robot 2 (no sign of it)" in world or "no sign of robot 2 since step" in world, world
    assert "goes on after" in world, world
    statuses = json.loads((out / "status.json").read_text())
    assert all(s["counters"]["missing"] == 0 for s in statuses.values()), statuses


@pytest.mark.timeout(200)
def test_a_robot_missing_at_the_end_leaves_the_run_completed_and_degraded(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """Robot 4 stopped near the end (its token goes, as behind a partition): the run ends at its last step, says
    what was missing and since when, and completes (exit 0, state completed, a degraded entry)."""
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=12.0))  # 240 steps
    proc, out = start(launch, tmp_path, scenario, "real")
    wait_step(proc, out, 150)
    os.kill(child(proc, "--id", "4"), signal.SIGSTOP)  # SIGKILLed by the orchestrator's cleanup at the end
    assert proc.wait(120) == 0, proc.describe()
    err = proc.stderr()
    assert "without robot 4 (no sign of it since step" in err and "it completes degraded" in err, err
    run = json.loads((out / "run.json").read_text())
    assert run["state"] == "completed" and run["completed"], run
    (entry,) = run["degraded"]
    assert entry["process"] == "robot 4" and 150 <= entry["since_step"] < 240, entry
    assert json.loads((out / "summary.json").read_text())["final"]["estimation_error"] is not None
    assert "Traceback" not in err


@pytest.mark.timeout(120)
def test_the_run_fails_only_when_the_world_is_gone_and_says_so_with_the_step(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=300.0))
    proc, out = start(launch, tmp_path, scenario, "real", "--orphan-timeout", "6")
    wait_step(proc, out, 60)
    os.kill(child(proc, "-m", "world"), signal.SIGSTOP)  # SIGKILLed by the orchestrator's cleanup
    assert proc.wait(60) == 1, proc.describe()
    err = proc.stderr()
    lines = [line for line in err.splitlines() if line.startswith("Error: ")]
    assert len(lines) == 1 and "the world is gone: no tick since step" in lines[0], err
    assert "no sign of the world since step" in lines[0] and "the orphan timeout is 6 s" in lines[0], lines
    assert "Traceback" not in err
    assert json.loads((out / "run.json").read_text())["state"] == "failed"
