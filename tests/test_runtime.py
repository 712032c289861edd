"""End-to-end: `formation run` with real robot processes, a real pymunk world and real Zenoh peers."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from e2e_helpers import unique_ns

from bus import keys, wire
from bus.net import NetOptions, free_tcp_port, local_endpoint, open_session
from bus.process import may_raise_priority
from experiment.scenario import load
from formation.sim.simulator import Trace, simulate

pytestmark = pytest.mark.e2e

SWITCHES_AND_FAULTS = """
name = "faulty"
n_agents = 5
dim = 2
duration = 8.0
dt = 0.05
seed = 7

[gains]
ko = 1.0
k1c = 0.5
k2c = 0.5

[topology]
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]

[[topology.switch]]
at = 2.0
edges = [[1, 2], [1, 3], [1, 4], [1, 5]]

[[topology.switch]]
at = 5.0
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [2, 4]]

[centroid]
kind = "circle"
center = [0.0, 0.0]
radius = 0.5
period = 20.0

[formation]
kind = "circle"
radius = 0.4

[initial]
random_box = [[-1.0, -1.0], [1.0, 1.0]]
estimates = "own"

[noise]
position_std = 0.005

[[faults]]
link = [1, 2]
start = 1.0
end = 3.0
kind = "drop"

[[faults]]
link = [3, 4]
start = 0.5
end = 7.0
kind = "loss"
p = 0.4

[[actuator_faults]]
agent = 2
start = 3.0
end = 4.0
kind = "stuck"

[world]
robot = "point"
"""


def formation_run(scenario: str, out: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "formation", "run", scenario, "--out", str(out), "--no-figures", "--no-export",
           "--namespace", unique_ns("t"), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, start_new_session=True)
    assert proc.returncode == 0, f"formation run failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return proc


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("links", ["mesh", "neighbours"])
def test_lockstep_equals_reference_simulator_with_switches_drops_and_loss(tmp_path: Path, links: str) -> None:
    spec = write(tmp_path, SWITCHES_AND_FAULTS)
    formation_run(spec, tmp_path / "run", "--clock", "sim", "--links", links)
    ref = simulate(load(spec))
    got = Trace.load(tmp_path / "run" / "trace.npz")
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert set(status) == {"1", "2", "3", "4", "5"}
    # the 40 % loss on link 3-4 was applied by robots 3 and 4 only, with nothing missing
    lost = {k: v["counters"]["lost"] for k, v in status.items()}
    assert lost["3"] > 0 and lost["4"] > 0 and lost["1"] == lost["2"] == lost["5"] == 0
    assert all(v["counters"]["missing"] == 0 for v in status.values())


@pytest.mark.beside
@pytest.mark.timeout(240)
def test_lockstep_equals_reference_simulator_on_the_paper_scenario(tmp_path: Path) -> None:
    formation_run("paper", tmp_path / "run", "--clock", "sim", "--robot", "point")
    sc = load("paper")
    ref = simulate(dataclasses.replace(sc, world=dataclasses.replace(sc.world, robot="point")))
    got = Trace.load(tmp_path / "run" / "trace.npz")
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert set(summary) == {"scenario", "n_agents", "dim", "duration", "dt", "tolerance", "lambda_m",
                            "ko_bound", "final", "settling_time", "wall_time", "fdi"}  # the paper reports FDI
    assert summary["fdi"]["isolations"] == [] and summary["fdi"]["action"] == "report"


@pytest.mark.beside
@pytest.mark.timeout(240)
def test_paper_scenario_with_unicycles_and_1cm_noise_converges_in_lockstep(tmp_path: Path) -> None:
    sc = load("paper")
    assert sc.position_std == pytest.approx(0.01) and sc.world.robot == "unicycle"
    formation_run("paper", tmp_path / "run", "--clock", "sim")
    final = json.loads((tmp_path / "run" / "summary.json").read_text())["final"]
    assert final["estimation_error"] < 0.02
    assert final["centroid_error"] < 0.02
    assert final["formation_error"] < 0.02


SHORT_REAL_TIME = """
name = "short"
n_agents = 4
duration = {duration}
dt = 0.05
seed = 3
[gains]
ko = 2.0
k1c = 1.0
k2c = 1.0
[topology]
edges = [[1, 2], [2, 3], [3, 4], [4, 1]]
{switch}
[centroid]
kind = "static"
point = [0.5, 0.5]
[formation]
kind = "circle"
radius = 0.5
[initial]
positions = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
estimates = "own"
[world]
robot = "point"
"""


@pytest.mark.timeout(120)
def test_short_real_time_run_converges(tmp_path: Path) -> None:
    spec = write(tmp_path, SHORT_REAL_TIME.format(duration=12.0, switch=""))
    proc = formation_run(spec, tmp_path / "run", "--clock", "real")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    final = summary["final"]
    assert final["estimation_error"] < 0.02
    assert final["centroid_error"] < 0.02
    assert final["formation_error"] < 0.02
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    for robot in status.values():
        assert robot["counters"]["received"] > 0.9 * 2 * 12.0 / 0.05
        assert robot["overload"]["periods"] >= 240 and robot["overload"]["worst"] <= 0.05, robot
    # it kept its periods: no flag, no warning
    assert "overloaded" in summary and summary["overloaded"] is None, summary
    assert json.loads((tmp_path / "run" / "run.json").read_text())["overloaded"] is None
    assert "overloaded" not in proc.stderr and "does not keep up" not in proc.stderr, proc.stderr
    # where the machine lets its processes raise their priority (root: CI), the world ran above the robots
    world = (tmp_path / "run" / "logs" / "world.log").read_text()
    assert ("world: nice -10, above the robots" in world) == may_raise_priority(), world


@pytest.mark.timeout(120)
def test_a_run_the_machine_cannot_keep_up_with_says_so(tmp_path: Path) -> None:
    """2 kHz with 4 robots, a world and a recorder on 2 cores: a period (0.5 ms) is shorter than a robot's loop
    takes (0.6-1 ms of CPU here; 500 Hz no longer overloaded a runtime that got faster), so every process
    misses many of its periods; each logs one line, the orchestrator warns during the run and at the end, and
    the results carry the flag."""
    spec = write(tmp_path, SHORT_REAL_TIME.format(duration=3.0, switch="").replace("dt = 0.05", "dt = 0.0005"))
    out = tmp_path / "run"
    proc = formation_run(spec, out, "--clock", "real")
    err = proc.stderr
    assert err.count("orchestrator: warning: the machine does not keep up at step ") == 1, err
    assert err.count("orchestrator: warning: overloaded run: ") == 1, err
    assert "Traceback" not in err, err
    summary = json.loads((out / "summary.json").read_text())
    over = summary["overloaded"]
    assert over is not None and over["missed_share"] > 0.05 and over["worst"]["window_share"] > 0.05, over
    assert over["worst"]["process"] in over["processes"], over
    assert json.loads((out / "run.json").read_text())["overloaded"] == over
    logs = {p.name: p.read_text() for p in (out / "logs").glob("*.log")}
    flagged = [name for name, text in logs.items() if ": overloaded: missed " in text]
    assert flagged, logs
    for name in flagged:
        assert logs[name].count(": overloaded: missed ") <= logs[name].count("keeps its periods again") + 1, name
    # `formation plot` titles the figures so (partial_note: the note drawn above each figure)
    from formation.results.rundir import partial_note
    assert "OVERLOADED" in (partial_note(summary, None) or "")


def _statuses(session: zenoh.Session, ns: str) -> dict[int, dict]:
    out = {}
    for reply in session.get(f"{ns}/agent/*/status", target=zenoh.QueryTarget.ALL, timeout=3.0):
        if reply.ok is not None:
            msg = wire.decode(reply.ok.payload.to_bytes(), kind="status")
            out[msg["id"]] = msg
    return out


@pytest.mark.timeout(120)
def test_status_lists_exactly_the_neighbour_keys_before_and_after_a_switch(tmp_path: Path) -> None:
    switch = "[[topology.switch]]\nat = 4.0\nedges = [[1, 2], [1, 3], [1, 4]]"
    spec = write(tmp_path, SHORT_REAL_TIME.format(duration=8.0, switch=switch))
    ns = unique_ns("t")
    port = free_tcp_port()
    cmd = [sys.executable, "-m", "formation", "run", spec, "--out", str(tmp_path / "run"), "--no-figures",
           "--no-export", "--clock", "real", "--namespace", ns, "--listen", local_endpoint(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    ring = {1: [2, 4], 2: [1, 3], 3: [2, 4], 4: [1, 3]}
    star = {1: [2, 3, 4], 2: [1], 3: [1], 4: [1]}
    try:
        with open_session(NetOptions(namespace=ns, connect=(local_endpoint(port),))) as s:
            ticks = s.declare_subscriber(keys.tick_key(ns), zenoh.handlers.RingChannel(4))
            seen: list[dict[int, dict]] = []
            for threshold, expect in ((20, ring), (110, star)):  # t = 1 s and 5.5 s
                deadline = time.monotonic() + 60
                while True:
                    assert time.monotonic() < deadline, f"the run never reached step {threshold}"
                    assert proc.poll() is None, proc.stderr.read()
                    sample = ticks.recv()  # blocks until the world ticks (releases the GIL)
                    if wire.decode(sample.payload.to_bytes(), kind="tick")["step"] >= threshold:
                        break
                statuses = _statuses(s, ns)
                seen.append(statuses)
                assert set(statuses) == {1, 2, 3, 4}
                for i, st in statuses.items():
                    assert st["neighbours"] == expect[i]
                    assert st["subscriptions"] == [keys.estimate_key(ns, j) for j in expect[i]]
            ticks.undeclare()
        assert proc.wait(60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()


HEAD_ON = """
name = "head-on"
n_agents = 2
duration = 20.0
dt = 0.05
seed = 2
[gains]
ko = 2.0
k1c = 1.0
k2c = 0.5
[topology]
edges = [[1, 2]]
[centroid]
kind = "static"
point = [0.0, 0.0]
[formation]
kind = "offsets"
offsets = [[0.6, 0.0], [-0.6, 0.0]]
[initial]
positions = [[-0.6, 0.01], [0.6, -0.01]]
estimates = "own"
[world]
robot = "unicycle"
avoidance = {avoidance}
"""


def _closest_centres(recording: Path) -> float:
    """Smallest distance between the two robots' body centres over a run, from the true poses."""
    from bus.recording import read_recording
    from world.motion import OFFSET_M

    best = np.inf
    for m in read_recording(recording):
        if m.key.endswith("/world/truth"):
            pos, theta = wire.truth_arrays(wire.decode(m.payload, kind="truth"))
            centres = pos - OFFSET_M * np.stack([np.cos(theta), np.sin(theta)], axis=1)
            best = min(best, float(np.linalg.norm(centres[0] - centres[1])))
    return best


@pytest.mark.timeout(120)
def test_head_on_unicycles_keep_apart_with_avoidance_and_collide_without(tmp_path: Path) -> None:
    """The formation makes two robots swap places head-on, through the robot and world processes."""
    from world.motion import ROBOT_RADIUS_M

    results = {}
    for avoidance in ("true", "false"):
        spec = write(tmp_path, HEAD_ON.format(avoidance=avoidance), f"head_on_{avoidance}.toml")
        out = tmp_path / f"run_{avoidance}"
        formation_run(spec, out, "--clock", "sim")
        summary = json.loads((out / "summary.json").read_text())
        results[avoidance] = (_closest_centres(out / "recording.mcap"), summary["final"]["formation_error"])
    closest, formation_error = results["true"]
    assert closest > 2 * ROBOT_RADIUS_M + 0.02, results  # avoidance on: never in contact
    assert formation_error < 0.01, results  # and they still swap places
    assert results["false"][0] < 2 * ROBOT_RADIUS_M + 0.005, results  # off: the bodies meet
