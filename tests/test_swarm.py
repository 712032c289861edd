"""A run deployed as a Docker swarm stack (`formation compose --swarm`, `docker stack deploy`).

Real: the daemon's swarm (`.ci/run` initialises a single-node swarm when the
daemon is in none, and leaves it at the end), an overlay network, one service
per process, the records fetched over Zenoh at the end, and faults of `formation
panel --backend docker` on the stack's containers (iptables in their network
namespaces). Marked `docker`: it runs beside the unit tests (tests/run).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import wait_until
from test_docker import PROJECT_PREFIX, TEST_IMAGE, docker_ready, formation  # noqa: F401 - the fixture

from experiment.scenario import dumps
from experiment.scenario import load as load_scenario
from formation.deploy.containers import SWARM_LABELS, docker
from formation.sim.simulator import Trace
from formation.sim.simulator import run as simulate

pytestmark = pytest.mark.docker

REQUIRED = os.environ.get("FORMATION_REQUIRE_DOCKER") == "1"
#: How long robot 3 is cut off [s]: four leases (its links close after one and are dialled again at the heal).
CUT_S = 8.0


def _docker(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([docker(), *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def swarm_node() -> Iterator[str]:
    """This daemon's swarm node, labelled for every role for the test (labels removed after)."""
    state = _docker("info", "--format", "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}").stdout.split()
    if state != ["active", "true"]:
        problem = f"the docker daemon is not a swarm manager ({' '.join(state) or 'no answer'}): docker swarm init"
        if REQUIRED:
            pytest.fail(f"FORMATION_REQUIRE_DOCKER=1 but {problem}")
        pytest.skip(problem)
    node = _docker("info", "--format", "{{.Swarm.NodeID}}").stdout.strip()
    labels = [a for v in SWARM_LABELS.values() for a in ("--label-add", f"{v}=true")]
    assert _docker("node", "update", *labels, node).returncode == 0
    yield node
    _docker("node", "update", *(a for v in SWARM_LABELS.values() for a in ("--label-rm", v)), node)


def free_port() -> int:
    from bus.net import free_tcp_port

    return free_tcp_port()


@pytest.mark.timeout(900)
def test_a_lockstep_stack_on_a_swarm_equals_the_simulator_through_a_cut_and_fetches_every_record(
        swarm_node: str, tmp_path: Path) -> None:
    """The paper in lockstep, point robots, one service per process on the swarm's overlay network; robot 3's
    container cut from everyone by the docker panel mid-run for 8 s, four leases (the orchestrator loses robot
    3's token: its links are closed), then healed: the team holds, its links are dialled again,
    the run goes on and the trace equals `formation sim DIR/replay.toml` to 1e-9. Every process's record came
    back over Zenoh. (200 s of the paper, 4000 steps: lockstep runs ~200 steps/s here.) With gossip on, such a
    cut left robot 3 and the world apart for good in 2 of 3 tries: the stack turns gossip off."""
    stack = f"{PROJECT_PREFIX}{uuid.uuid4().hex[:8]}"
    doc = load_scenario("paper").to_doc()
    doc["duration"] = 200.0
    scenario = tmp_path / "paper_200s.toml"
    scenario.write_text(dumps(doc))
    out, stack_file, port = tmp_path / "out", tmp_path / "stack.yml", free_port()
    r = formation("compose", scenario, "--swarm", "--out", out, "--clock", "sim", "--robot", "point",
                  "--namespace", stack, "--image", TEST_IMAGE, "--panel-port", port, "--no-figures", "--no-export",
                  "-o", stack_file)
    assert r.returncode == 0 and "7 services" in r.stdout, r.stderr
    text = stack_file.read_text()
    assert '"node.labels.formation.robot == true"' in text and 'condition: "none"' in text
    assert 'driver: "overlay"' in text and 'mode: "host"' in text
    assert text.count('"--no-gossip"') == 7  # every service: one configured link per pair, no gossip
    connect = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", stack]

    def panel(*args: object) -> subprocess.CompletedProcess[str]:
        return formation("panel", *args, timeout=120)

    deployed = _docker("stack", "deploy", "-c", str(stack_file), stack, timeout=300)
    try:
        assert deployed.returncode == 0, deployed.stderr
        wait_until(lambda: panel(*connect, "wait-step", 200).returncode == 0, 240.0, interval=1.0,
                   what="the stack's run at step 200")
        r = panel("--backend", "docker", "--project", stack, *connect, "isolate", "3")
        assert r.returncode == 0 and "in place at step" in r.stdout, (r.stdout, r.stderr)
        cut = time.monotonic()

        def robot_3_lost() -> bool:  # the lease closed its links to the orchestrator
            got = panel(*connect, "status", "--json")
            return got.returncode == 0 and json.loads(got.stdout)["robots"]["3"]["alive"] is False
        wait_until(robot_3_lost, 60.0, interval=0.5, what="the orchestrator to lose robot 3 behind the cut")
        # the cut lasts CUT_S in all (the fault's length, as in the one that once did not heal)
        wait_until(lambda: time.monotonic() > cut + CUT_S, CUT_S + 5.0, interval=0.2, what=f"{CUT_S:g} s of the cut")
        held = panel(*connect, "status", "--json")
        assert held.returncode == 0 and json.loads(held.stdout)["step"] < 4000, held.stdout
        r = panel("--backend", "docker", "--project", stack, *connect, "heal")
        assert r.returncode == 0, (r.stdout, r.stderr)

        def finished() -> bool:
            run = out / "run.json"
            return run.is_file() and json.loads(run.read_text()).get("state") not in (None, "running")
        wait_until(finished, 400.0, interval=1.0, what="the stack's run written")
        run = json.loads((out / "run.json").read_text())
        assert run["state"] == "completed" and run["degraded"] == [] and run["records_missing"] == [], run
        got, ref = Trace.load(out / "trace.npz"), simulate(load_scenario(out / "replay.toml"))[0]
        np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
        assert sorted(p.name for p in (out / "records").iterdir()) == [
            *(f"agent-{i}.mcap" for i in range(1, 6)), "orchestrator.mcap", "world.mcap"]
        faults = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
        network = [f for f in faults if f.get("level") == "network"]
        assert [(f["event"], f["kind"]) for f in network] == [("apply", "isolate"), ("end", "heal")], faults
        assert network[0]["targets"] == [3] and network[0]["step"] >= 200, network  # mid-run, on the record
        world_log = _docker("service", "logs", f"{stack}_world")
        assert "no sign of robot 3" in world_log.stdout + world_log.stderr  # the links closed: a real redial
    finally:
        _docker("stack", "rm", stack, timeout=120)
        # the stack's network goes once its tasks are gone
        wait_until(lambda: not _docker("network", "ls", "-q", "--filter", f"name={stack}_formation").stdout.strip(),
                   120.0, interval=1.0, what="the stack's network removed")


def test_compose_refuses_what_a_stack_cannot_do(tmp_path: Path) -> None:
    r = formation("compose", "paper", "--swarm", "--out", tmp_path / "o", "--foxglove", "8765")
    assert r.returncode == 2 and "--foxglove" in r.stderr and "swarm" in r.stderr, r.stderr
    r = formation("compose", "paper", "--out", tmp_path / "o", "--panel-port", "9000")
    assert r.returncode == 2 and "--panel-port" in r.stderr, r.stderr

