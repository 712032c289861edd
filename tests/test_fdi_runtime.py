"""End-to-end: fault detection and isolation across real robot processes.

Lockstep runs of point robots equal ``formation sim`` of their ``replay.toml``
in all three actions, with a stuck robot applied live from the panel and a
biased one from the scenario: trajectories to 1e-9, and the same isolations,
exclusions, recoveries and compensations. A real-time run of the paper's
unicycles names and drops a robot stuck from the panel.
"""

from __future__ import annotations

import copy
import json
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import FormationProcess, read_json, wait_until

from bus.net import NetOptions
from experiment.scenario import dumps, load
from formation.panel.client import connect
from formation.sim.simulator import Trace, run_fdi

pytestmark = [pytest.mark.e2e, pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")]

STARTUP_S = 40.0


def _ns(tag: str) -> str:
    return f"fdi{tag}{uuid.uuid4().hex[:8]}"


def paper_file(path: Path, *, duration: float, actuator: list[dict] | None = None, circling: bool = True) -> Path:
    """The paper's experiment (its robots, gains, noise and [fdi]); ``circling``: the centroid goes round a
    circle instead of the U, so that a robot that sticks at any time is a fault the team can see (the U
    ends at 25.8 s, after which a stuck robot that reached its place is indistinguishable from one at rest)."""
    doc = copy.deepcopy(load("paper").raw)
    doc["duration"] = duration
    if circling:
        doc["centroid"] = {"kind": "circle", "center": [1.4, 2.2], "radius": 1.0, "period": 60.0}
    if actuator:
        doc["actuator_faults"] = actuator
    path.write_text(dumps(doc))
    return path


def wait_endpoint(out: Path) -> None:
    wait_until(lambda: read_json(out / "run.json").get("endpoint") if (out / "run.json").is_file() else None,
               STARTUP_S, what="run.json with the endpoint")


def assert_replay_equals_run(out: Path) -> dict:
    """``formation sim DIR/replay.toml`` gives the run's trace, errors and fault detection."""
    got = Trace.load(out / "trace.npz")
    ref_trace, ref_summary, _ = run_fdi(load(out / "replay.toml"))
    np.testing.assert_allclose(got.x, ref_trace.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref_trace.xhat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.fdi_z, ref_trace.fdi_z, rtol=0, atol=1e-9)
    summary = read_json(out / "summary.json")
    for key in ("estimation_error", "centroid_error", "formation_error"):
        assert abs(summary["final"][key] - ref_summary["final"][key]) <= 1e-9, key
    run_fdi_doc, sim_fdi = summary["fdi"], ref_summary["fdi"]
    for key in ("isolations", "excluded", "recovered", "detection_delay_s", "false_isolations"):
        assert run_fdi_doc[key] == sim_fdi[key], (key, run_fdi_doc[key], sim_fdi[key])
    assert run_fdi_doc["compensation"].keys() == sim_fdi["compensation"].keys()
    for robot, fhat in sim_fdi["compensation"].items():
        np.testing.assert_allclose(run_fdi_doc["compensation"][robot], fhat, atol=1e-9)
    return summary


# Between them the two tests below run every action: a stuck robot (from the panel) where the team acts on it,
# a biased one (from the scenario) where it only reports or compensates (a lockstep run each: ~20 s).
@pytest.mark.beside
@pytest.mark.timeout(240)
@pytest.mark.parametrize("action", ["exclude", "accommodate"])
def test_lockstep_equals_the_simulator_with_a_stuck_robot_from_the_panel(
        launch: Callable[..., FormationProcess], tmp_path: Path, action: str) -> None:
    scenario = paper_file(tmp_path / "paper.toml", duration=45.0)
    out = tmp_path / "run"
    proc = launch(["run", scenario, "--out", out, "--clock", "sim", "--robot", "point", "--no-figures",
                   "--fdi", action, "--namespace", _ns(action)])
    wait_endpoint(out)
    # A panel of our own (the CLI's start-up would let a fast lockstep run pass the step): the request takes
    # effect past the steps already permitted, as every live request does.
    with connect(NetOptions(), out) as client:
        client.wait_step(100, STARTUP_S, poll=0.02)
        reply = client.request("stuck", robot=3)
        assert reply["ok"], reply
    assert proc.wait(180) == 0, proc.describe()
    applied = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert [(f["kind"], f["source"]) for f in applied] == [("stuck", "panel")] and applied[0]["step"] < 400
    summary = assert_replay_equals_run(out)
    fdi = summary["fdi"]
    assert fdi["action"] == action
    assert {t for _, t, _ in fdi["isolations"]} == {3}, fdi["isolations"]  # nobody but the faulty robot
    lines = [json.loads(line) for line in (out / "fdi.jsonl").read_text().splitlines()]
    assert {(d["robot"], d["target"]) for d in lines if d["event"] == "isolated"} == \
        {(o, t) for o, t, _ in fdi["isolations"]}
    # exclude, or accommodate giving up on a robot that cannot move
    assert set(fdi["excluded"]) == {"3"}
    assert summary["final"]["formation_error"] < 0.01
    logs = (out / "logs" / "agent_2.log").read_text()
    assert "fdi: isolated robot 3 at step" in logs


@pytest.mark.beside
@pytest.mark.timeout(240)
@pytest.mark.parametrize("action", ["report", "accommodate"])
def test_lockstep_equals_the_simulator_with_a_biased_robot(launch: Callable[..., FormationProcess],
                                                            tmp_path: Path, action: str) -> None:
    scenario = paper_file(tmp_path / "paper.toml", duration=60.0,  # the compensation settles in ~30 s
                          actuator=[{"agent": 3, "start": 18.0, "kind": "bias", "bias": [0.04, 0.0]}])
    out = tmp_path / "run"
    proc = launch(["run", scenario, "--out", out, "--clock", "sim", "--robot", "point", "--no-figures",
                   "--fdi", action, "--namespace", _ns(action)])
    assert proc.wait(200) == 0, proc.describe()
    summary = assert_replay_equals_run(out)
    fdi = summary["fdi"]
    assert {t for _, t, _ in fdi["isolations"]} == {3}, fdi["isolations"]
    assert fdi["excluded"] == {}
    if action == "accommodate":  # it compensates its own bias: nobody drops it
        assert "3" in fdi["compensation"]
        assert summary["final"]["formation_error"] < 0.01


@pytest.mark.timeout(240)
def test_in_real_time_the_team_names_a_stuck_unicycle_and_re_forms_without_it(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """The paper's experiment as docs/fdi.md runs it (five unicycles, real time), ``--fdi exclude``, robot 3
    stuck from the panel at about 18 s, while the team still moves along the U: every other robot names
    robot 3 within 10 s, nobody names anyone before, and the four re-form."""
    out = tmp_path / "run"
    proc = launch(["run", "paper", "--out", out, "--no-figures", "--fdi", "exclude", "--namespace", _ns("rt")])
    wait_endpoint(out)
    with connect(NetOptions(), out) as client:
        client.wait_step(360, STARTUP_S + 30.0)
        reply = client.request("stuck", robot=3)
        assert reply["ok"], reply
        fault_step = reply["step"]
        # while it runs, the panel shows who named robot 3
        wait_until(lambda: len(client.status()["robots"]["3"].get("isolated_by", [])) >= 2
                   or client.status()["robots"]["3"].get("excluded"), 20.0, what="robot 3 isolated in the status")
    assert proc.wait(120) == 0, proc.describe()
    summary = read_json(out / "summary.json")
    fdi = summary["fdi"]
    iso = fdi["isolations"]
    assert all(step >= fault_step for _, _, step in iso), iso  # nobody isolates anyone before the fault
    assert {t for _, t, _ in iso} == {3}, iso
    # each robot names robot 3 by isolating it, or by excluding it once another's isolation reached it (a robot
    # the flood reaches first has nothing left to isolate)
    events = [json.loads(line) for line in (out / "fdi.jsonl").read_text().splitlines()]
    sc = load("paper")
    named = {e["robot"] for e in events if e["target"] == 3 and e["event"] in ("isolated", "excluded")
             and (e["step"] - fault_step) * sc.dt <= 10.0}
    assert named >= {1, 2, 4, 5}, (named, events)
    assert "3" in fdi["excluded"]
    for key in ("estimation_error", "centroid_error", "formation_error"):
        assert summary["final"][key] < 0.05, (key, summary["final"])
