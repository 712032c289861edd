"""Across containers: the compose deployment of `formation compose`, with faults on the real network.

Every process is its own container (the orchestrator with --spawn none, the
world, one per robot) on one compose network; faults come from
`formation panel --backend docker`: iptables rules in the containers' network
namespaces, docker kill/start/pause/unpause. The tests need a docker daemon,
the image (`formation image`) and root (nsenter). Without them they are
skipped, unless FORMATION_REQUIRE_DOCKER=1 (as in .ci/run), which makes a
missing docker a failure.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import websockets
from e2e_helpers import free_tcp_port, reference_trace, scenario_doc, wait_until, write_scenario
from test_foxglove_live import SUBPROTOCOLS, Client

from bus import wire
from bus.recording import read_recording
from experiment.scenario import dumps
from experiment.scenario import load as load_scenario
from formation.deploy.containers import (
    IMAGE,
    ContainerError,
    DockerBackend,
    compose_command,
    docker,
    docker_problem,
    image_exists,
)
from formation.sim.simulator import Trace
from formation.sim.simulator import run as simulate

pytestmark = pytest.mark.docker

REQUIRED = os.environ.get("FORMATION_REQUIRE_DOCKER") == "1"
#: The image the deployments run: FORMATION_TEST_IMAGE names another tag (a machine whose zenoh-formation:latest
#: is someone else's build), built here if missing.
TEST_IMAGE = os.environ.get("FORMATION_TEST_IMAGE", IMAGE)
#: Compose projects (and namespaces) start with this (FORMATION_TEST_PROJECT_PREFIX: apart from others' on one daemon).
PROJECT_PREFIX = os.environ.get("FORMATION_TEST_PROJECT_PREFIX", "ft")


@pytest.fixture(scope="module", autouse=True)
def docker_ready() -> None:
    problem = docker_problem()
    if problem is None and os.geteuid() != 0:
        problem = "network faults need root (nsenter into the containers' namespaces)"
    if problem is None and not image_exists(TEST_IMAGE):
        build = subprocess.run([sys.executable, "-m", "formation", "image", "--tag", TEST_IMAGE], capture_output=True,
                               text=True, timeout=1800)
        if build.returncode != 0:
            problem = f"cannot build {TEST_IMAGE}: {build.stderr.strip()[-300:]}"
    if problem is not None:
        if REQUIRED:
            pytest.fail(f"FORMATION_REQUIRE_DOCKER=1 but {problem}")
        pytest.skip(problem)


def formation(*args: object, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@dataclass
class Deployment:
    project: str
    compose_file: Path
    out: Path
    namespace: str
    up: subprocess.Popen[bytes] | None = None
    orchestrator: str = ""  # its address on the compose network, once started

    def compose(self, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[bytes]:
        return subprocess.run([*compose_command(), "-p", self.project, "-f", str(self.compose_file), *args],
                              capture_output=True, timeout=timeout)

    def start(self) -> None:
        log = open(self.compose_file.with_suffix(".up.log"), "wb")  # noqa: SIM115 - closed with the process
        # as the compose file says: plain `up`, every container leaves by itself after the orchestrator
        self.up = subprocess.Popen([*compose_command(), "-p", self.project, "-f", str(self.compose_file), "up"],
                                   stdout=log, stderr=subprocess.STDOUT)

        def orchestrator_ip() -> str | None:
            assert self.up is not None and self.up.poll() is None, self.log()[-3000:]
            try:
                return DockerBackend(self.project).ip("orchestrator")
            except ContainerError:
                return None  # compose has not created it yet
        self.orchestrator = wait_until(orchestrator_ip, 120.0, interval=0.2, what="the orchestrator's container")

    def wait(self, timeout: float) -> int:
        """Wait for `up` to return (every container gone); the orchestrator container's exit code."""
        assert self.up is not None
        assert self.up.wait(timeout) == 0, self.log()[-3000:]
        backend = DockerBackend(self.project)
        out = subprocess.run([docker(), "inspect", "-f", "{{.State.ExitCode}}", backend.container("orchestrator")],
                             capture_output=True, text=True, timeout=60)
        return int(out.stdout.strip())

    def log(self) -> str:
        return self.compose_file.with_suffix(".up.log").read_text(errors="replace")

    def ended(self) -> str:
        """Why a deployment's run did not end well, for an assertion: every orchestrator line about an error, a
        record or the run's state (the containers' last lines come after them, past any tail), then the
        log's tail."""
        said = [line for line in self.log().splitlines() if "orchestrator" in line
                and any(w in line for w in ("error", "record", "incomplete", "exit status", "warning", "failed"))]
        return "\n".join([*said[-30:], "--- the log's tail:", self.log()[-2000:]])

    def panel(self, *args: object, docker: bool = True) -> subprocess.CompletedProcess[str]:
        backend = ["--backend", "docker", "--project", self.project] if docker else []
        return formation("panel", *backend, "--connect", f"tcp/{self.orchestrator}:7447", "--namespace",
                         self.namespace, *args)

    def wait_step(self, step: int, timeout: float = 120.0) -> None:
        def reached() -> bool:
            try:
                r = self.panel("wait-step", step, docker=False)
            except subprocess.TimeoutExpired:
                return False
            return r.returncode == 0
        wait_until(reached, timeout, interval=0.5, what=f"step {step}")

    def step(self) -> int:
        """The run's current step, from the orchestrator's status document."""
        r = self.panel("status", "--json", docker=False)
        assert r.returncode == 0, r.stderr
        return int(json.loads(r.stdout)["step"])

    def results(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def status(self) -> dict:
        """The orchestrator's status document (the panel from the host)."""
        r = self.panel("status", "--json", docker=False)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    def orchestrator_log(self) -> str:
        path = self.out / "logs" / "orchestrator.log"
        return path.read_text(errors="replace") if path.is_file() else ""

    def going(self) -> None:
        """The deployment still runs (compose's `up` has not returned)."""
        assert self.up is not None and self.up.poll() is None, self.log()[-3000:]

    def hold_until(self, wall: float) -> None:
        """Let the run go on until Unix time ``wall`` (a fault that lasts), failing at once if it ends."""
        def over() -> bool:
            self.going()
            return time.time() >= wall
        wait_until(over, max(wall - time.time(), 0.0) + 30.0, interval=0.5, what=f"Unix time {wall:.1f}")


@pytest.fixture
def deploy(tmp_path: Path) -> Iterator[callable]:
    made: list[Deployment] = []

    def make(scenario: str | Path, *, clock: str, robot: str | None = None, secure: Path | None = None,
             foxglove: int | None = None, figures: bool = False) -> Deployment:
        project = f"{PROJECT_PREFIX}{uuid.uuid4().hex[:8]}"
        out = tmp_path / "out"
        compose_file = tmp_path / "compose.yml"
        args = ["compose", scenario, "--out", out, "--clock", clock, "--namespace", project, "-o", compose_file,
                "--image", TEST_IMAGE]
        if not figures:  # the figures and the Foxglove export cost the orchestrator's container ~10-20 s
            args += ["--no-figures", "--no-export"]
        if robot:
            args += ["--robot", robot]
        if secure:
            args += ["--secure", secure]
        if foxglove:
            args += ["--foxglove", foxglove]
        r = formation(*args)
        assert r.returncode == 0, r.stderr
        d = Deployment(project, compose_file, out, project)
        made.append(d)
        return d

    yield make
    for d in made:
        if d.up is not None and d.up.poll() is None:
            d.up.kill()
        d.compose("down", "--volumes", "--remove-orphans", "--timeout", "5")


def watch_foxglove(port: int) -> int:
    """Connect to a live view on 127.0.0.1:port as Foxglove does; the /world/robots messages seen in 3 s."""
    async def watch() -> int:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, proxy=None) as ws:
            client = Client(ws)
            await client.handshake({"/world/robots", "/errors"})
            await client.subscribe("/world/robots")
            deadline, seen = time.monotonic() + 3.0, 0
            while time.monotonic() < deadline - 0.5:
                topic, _, _ = await client.next_message(deadline)
                seen += topic == "/world/robots"
            return seen
    return asyncio.run(watch())


def assert_converged(d: Deployment, limit: float = 0.02, what: str = "") -> dict:
    summary = d.results()
    for key, value in summary["final"].items():
        assert value is not None and value < limit, (key, summary["final"], what, diagnosis(d))
    return summary


def diagnosis(d: Deployment) -> str:
    """What a failed convergence needs for its cause, since CI keeps no run directory: per robot, how far its
    estimate of the team and of itself is from the truth at the end and every 10 s, and every log's end."""
    lines = []
    try:
        z = np.load(d.out / "trace.npz")
        x, xhat, t = z["x"], z["xhat"], z["t"]
        for k in [*range(0, len(t), max(1, int(round(10.0 / (t[1] - t[0]))))), len(t) - 1]:
            team = np.linalg.norm(xhat[k] - x[k][None], axis=(1, 2))
            own = [np.linalg.norm(xhat[k, i, i] - x[k, i]) for i in range(x.shape[1])]
            lines.append(f"t = {t[k]:g} s: |xhat_i - x| {np.round(team, 3).tolist()}, own block "
                         f"{np.round(own, 3).tolist()}, positions {np.round(x[k], 2).tolist()}")
    except (OSError, KeyError, ValueError, IndexError) as exc:
        lines.append(f"no trace: {exc}")
    for log in sorted((d.out / "logs").glob("*.log")):
        lines += [f"--- {log.name}", *log.read_text(errors="replace").splitlines()[-14:]]
    return "\n".join(lines)


def network_records(d: Deployment) -> list[dict]:
    return [json.loads(line) for line in (d.out / "faults.jsonl").read_text().splitlines()
            if json.loads(line).get("level") == "network"]


def paper_for(tmp_path: Path, duration: float) -> Path:
    """The paper's scenario (still named paper) lasting ``duration`` s: after its U the centroid stays put."""
    doc = load_scenario("paper").to_doc()
    doc["duration"] = duration
    path = tmp_path / f"paper_{duration:g}s.toml"
    path.write_text(dumps(doc))
    return path


def absent_in_log(text: str) -> set[str]:
    """Whom the orchestrator's log says it has no sign of now ("no sign of A, B since ...", "A back at ...")."""
    absent: set[str] = set()
    for line in text.splitlines():
        if line.startswith("orchestrator: no sign of ") and " since step " in line:
            absent |= set(line[len("orchestrator: no sign of "):].split(" since step ")[0].split(", "))
        elif line.startswith("orchestrator: ") and " back at step " in line:
            absent.discard(line[len("orchestrator: "):].split(" back at step ")[0])
    return absent


def compose_status(d: Deployment) -> dict[str, str]:
    """`docker-compose run --rm panel status` (docs/deployment.md's command; -T: the test has no terminal): each
    robot's state."""
    r = d.compose("run", "--rm", "-T", "panel", "status", timeout=120)
    out = r.stdout.decode(errors="replace")
    assert r.returncode == 0, (out, r.stderr.decode(errors="replace"))
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit() and len(line.split()) > 2]
    return {row[0]: row[1] for row in rows}


def first_after(d: Deployment, wall: float, key_end: str) -> float | None:
    """Seconds after ``wall`` (Unix time) of the first recorded message whose key ends with ``key_end``."""
    for m in read_recording(d.out / "recording.mcap"):
        if m.key.endswith(key_end) and m.log_time_ns / 1e9 > wall:
            return m.log_time_ns / 1e9 - wall
    return None


def _run_equals_the_simulator(d) -> None:
    """Start the paper's lockstep deployment; its trace equals `formation sim` of the paper to 1e-9."""
    d.start()
    assert d.wait(400) == 0, d.ended()
    got = Trace.load(d.out / "trace.npz")
    ref = reference_trace("paper", robot="point")
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)


@pytest.mark.lane2
@pytest.mark.timeout(600)
def test_a_lockstep_team_holds_while_a_robot_is_cut_off_and_still_equals_the_simulator(deploy,
                                                                                     tmp_path: Path) -> None:
    """Robot 3's container cut from everyone for 35 s in lockstep (longer than the lease, the step timeout and
    the orchestrator's 30 s without a tick): the team holds at the step, resumes at the heal, and the run is
    still `formation sim DIR/replay.toml` to 1e-9."""
    d = deploy(paper_for(tmp_path, 120.0), clock="sim", robot="point")  # 2400 steps
    d.start()
    d.wait_step(300)
    r = d.panel("isolate", 3)
    assert r.returncode == 0 and "in place at step" in r.stdout, (r.stdout, r.stderr)
    cut = network_records(d)[-1]
    d.hold_until(cut["wall"] + 5.0)  # two leases: whoever waits for robot 3 has lost sight of it
    held = d.step()
    assert held < 2400, "the run ended before the cut: make the scenario longer"
    d.hold_until(cut["wall"] + 35.0)
    assert d.step() == held  # nobody went on without robot 3
    r = d.panel("heal")
    assert r.returncode == 0, r.stderr
    heal = network_records(d)[-1]
    d.wait_step(held + 100, timeout=120.0)
    assert d.wait(400) == 0, d.ended()
    print(f"lockstep: held at step {held} for {heal['wall'] - cut['wall']:.1f} s; the next tick recorded "
          f"{first_after(d, heal['wall'], '/world/tick'):.1f} s after the heal")
    run = json.loads((d.out / "run.json").read_text())
    assert run["state"] == "completed" and run["degraded"] == [], run
    got, ref = Trace.load(d.out / "trace.npz"), simulate(load_scenario(d.out / "replay.toml"))[0]
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    logs = sorted(p.name for p in (d.out / "logs").iterdir())
    assert logs == ["agent_1.log", "agent_2.log", "agent_3.log", "agent_4.log", "agent_5.log", "orchestrator.log",
                    "world.log"], logs
    assert "scenario paper (sha256 " in (d.out / "logs" / "agent_3.log").read_text()  # from the orchestrator
    world = (d.out / "logs" / "world.log").read_text()
    assert "holding at step" in world and "goes on after" in world, world  # the hold is said, and its end
    assert "no tick for" in d.orchestrator_log()  # past its 30 s: said, and the run went on
    for i in range(1, 6):
        text = (d.out / "logs" / f"agent_{i}.log").read_text()
        assert text.count("--- pid ") == 1 and "Traceback" not in text and "error" not in text, text


@pytest.mark.lane2
@pytest.mark.timeout(600)
def test_a_secure_lockstep_run_across_containers_equals_the_simulator(deploy, tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    r = formation("certs", certs, "paper", *(a for h in ("orchestrator", "world", "robot-1", "robot-2", "robot-3",
                                                          "robot-4", "robot-5") for a in ("--host", h)))
    assert r.returncode == 0, r.stderr
    d = deploy("paper", clock="sim", robot="point", secure=certs, figures=True)
    compose = d.compose_file.read_text()
    assert '"--secure", "/certs"' in compose and "tls/orchestrator:7447" in compose and "tcp/" not in compose
    _run_equals_the_simulator(d)
    # the orchestrator's container draws the figures and writes the Foxglove export into OUT on the host
    assert all((d.out / name).is_file() for name in ("errors.png", "fig3_paths.png", "foxglove.mcap"))
    run = json.loads((d.out / "run.json").read_text())
    assert run["secure"] == "/certs" and run["endpoint"] == "tls/0.0.0.0:7447"


#: Isolations of the long real-time run, one after the other: (target, seconds, its name in the logs).
ISOLATIONS = ((3, 60.0, "robot 3"), ("world", 30.0, "world"), ("orchestrator", 30.0, None))


@pytest.mark.timeout(900)
def test_isolations_of_60_and_30_s_end_with_everyone_back_and_the_run_complete(deploy, tmp_path: Path) -> None:
    """Robot 3's container cut from everyone for 60 s, then the world's for 30 s, then the orchestrator's for
    30 s, each healed: nobody leaves, everyone is back after each heal, the run completes and converges."""
    d = deploy(paper_for(tmp_path, 200.0), clock="real")
    d.start()
    d.wait_step(100)  # t = 5 s
    # the panel inside the network, as docs/deployment.md writes it: every robot that runs is up
    assert compose_status(d) == dict.fromkeys("12345", "up")
    # and from the host, as docs/deployment.md says: from the compose file's folder the project is the folder's name,
    # and the panel finds the orchestrator's container without --run
    folder = d.compose_file.parent / d.project
    folder.mkdir()
    r = subprocess.run([sys.executable, "-m", "formation", "panel", "--backend", "docker", "--namespace", d.namespace,
                        "status"], cwd=folder, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "robot state" in r.stdout, r.stderr
    states = [line.split()[1] for line in r.stdout.splitlines() if line[:5].strip().isdigit()]
    assert states == ["up"] * 5, r.stdout
    rejoin: dict[str, float] = {}
    for target, seconds, label in ISOLATIONS:
        r = d.panel("isolate", target)
        assert r.returncode == 0 and "in place at step" in r.stdout, (r.stdout, r.stderr)
        cut = network_records(d)[-1]
        assert (cut["event"], cut["kind"], cut["targets"]) == ("apply", "isolate", [target]), cut
        if target == 3:
            d.hold_until(cut["wall"] + 8.0)  # four leases
            assert compose_status(d) == {"1": "up", "2": "up", "3": "absent", "4": "up", "5": "up"}
        d.hold_until(cut["wall"] + seconds)
        # the cut was real: the orchestrator lost sight of the target (or, cut itself, of everyone)
        seen = d.orchestrator_log()
        assert f"no sign of {label or 'world'}" in seen, seen[-2000:]
        r = d.panel("heal")
        assert r.returncode == 0 and "in place at step" in r.stdout, (r.stdout, r.stderr)
        heal = network_records(d)[-1]
        assert heal["event"] == "end" and heal["wall"] - cut["wall"] >= seconds, (cut, heal)

        def everyone_back() -> bool:
            d.going()
            return not absent_in_log(d.orchestrator_log())
        wait_until(everyone_back, 60.0, interval=0.2, what=f"everyone back after the heal of {target}")
        back = time.time() - heal["wall"]
        rejoin[str(target)] = back
        doc = d.status()  # and the panel's status says so
        assert all(r["alive"] and r["absent_since_step"] is None for r in doc["robots"].values()), doc["robots"]
        print(f"isolated {target} for {heal['wall'] - cut['wall']:.1f} s (steps {cut['step']}-{heal['step']}); "
              f"the orchestrator saw everyone back {back:.1f} s after the heal")
        assert heal["step"] < 3800, "the machine is too slow for this timeline: make the scenario longer"
    assert d.wait(600) == 0, d.ended()
    run = json.loads((d.out / "run.json").read_text())
    assert run["state"] == "completed" and run["degraded"] == [], run
    summary = assert_converged(d)
    print(f"final errors after the three isolations: {summary['final']}")
    for i in range(1, 6):
        log = (d.out / "logs" / f"agent_{i}.log").read_text()
        assert log.count("--- pid ") == 1 and "Traceback" not in log, log  # one process each: nobody left
        assert "the orchestrator is gone" not in log, log
    robot3 = (d.out / "logs" / "agent_3.log").read_text()
    assert "no sign of the orchestrator since step" in robot3 and "the orchestrator is back after" in robot3
    # the recording holds each target's messages again after its heal
    heals = [f for f in network_records(d) if f["event"] == "end"]
    assert len(heals) == 3
    after = {"robot 3": first_after(d, heals[0]["wall"], "/agent/3/estimate"),
             "world": first_after(d, heals[1]["wall"], "/world/truth"),
             "orchestrator": first_after(d, heals[2]["wall"], "/agent/1/estimate")}
    print(f"first recorded message after each heal [s]: {after}; everyone up in the status [s]: {rejoin}")
    assert all(v is not None and v < 30.0 for v in after.values()), after
    # nothing is lost to the partition: robot 3 recorded its own estimates while cut off (its container's
    # record, fetched over Zenoh at the end), so the merged recording has nearly every step of those 60 s
    cut3 = next(f for f in network_records(d) if f["event"] == "apply" and f["targets"] == [3])
    def robot_3_steps(path: Path) -> set[int]:
        return {wire.decode_estimate(m.payload, sender=3, n_agents=5, dim=2).step
                for m in read_recording(path) if m.key.endswith("/agent/3/estimate")}
    steps = robot_3_steps(d.out / "recording.mcap")
    window = range(cut3["step"], heals[0]["step"])
    held = sum(1 for k in window if k in steps)
    print(f"robot 3's estimates recorded during its isolation: {held} of {len(window)} steps")
    assert held >= 0.95 * len(window), (held, len(window))
    published = robot_3_steps(d.out / "records" / "agent-3.mcap")  # its own record: all it put
    assert {k for k in published if k in window} <= steps  # every one it published while cut off is merged
    assert sorted(p.name for p in (d.out / "records").iterdir()) == [
        *(f"agent-{i}.mcap" for i in range(1, 6)), "orchestrator.mcap", "world.mcap"]


@pytest.mark.lane2
@pytest.mark.timeout(600)
def test_a_robot_killed_while_its_neighbour_is_cut_off_is_started_again_and_joins(deploy, tmp_path: Path) -> None:
    """Robot 3 isolated; robot 2 (its neighbour) killed and started again meanwhile: robot 2 joins without
    robot 3 (absent: treated as down), robot 3 rejoins at the heal, the team converges."""
    # 100 s: the errors peak at ~5 m while robot 2 is down and robot 3 cut off, and take ~30 s after the heal
    # to fall below 2 cm; the heal waits on a container start, which took up to ~20 s more under CI's load.
    d = deploy(paper_for(tmp_path, 100.0), clock="real")
    d.start()
    d.wait_step(200)  # t = 10 s
    assert d.panel("isolate", 3).returncode == 0
    cut = network_records(d)[-1]
    d.hold_until(cut["wall"] + 4.0)  # two leases: every process lost sight of robot 3
    assert d.panel("kill", 2).returncode == 0
    d.wait_step(cut["step"] + 140)
    r = d.panel("restart", 2)
    assert r.returncode == 0, r.stderr
    log = d.out / "logs" / "agent_2.log"
    wait_until(lambda: d.going() or "warm restart at step" in log.read_text(), 60.0, interval=0.5,
               what="robot 2 joined")
    assert d.panel("heal").returncode == 0
    assert d.wait(400) == 0, d.ended()
    log = (d.out / "logs" / "agent_2.log").read_text()
    assert log.count("--- pid ") == 2, log  # two processes of robot 2, one after the other
    runs = re.findall(r"--- the run started at (\S+) ", log)
    assert len(runs) == 2 and runs[0] == runs[1], log  # of one run: another `up` would name another start
    assert "the run has already started; joining it at step" in log and "warm restart at step" in log, log
    assert "joining without robot 3" in log, log  # absent, not a reason to leave
    assert "error" not in log.split("--- pid ")[2], log
    assert_converged(d, what=f"healed at t = {network_records(d)[-1]['t']} s")
    assert [(f["event"], f["kind"]) for f in network_records(d)] == [
        ("apply", "isolate"), ("apply", "crash"), ("end", "restart"), ("end", "heal")]
    # robot 2's container kept the record of its first life (killed) beside its second's: both fetched
    records = sorted(p.name for p in (d.out / "records").iterdir())
    assert "agent-2.mcap" in records and "agent-2.1.mcap" in records, records


@pytest.mark.lane2
@pytest.mark.timeout(600)
def test_the_world_paused_for_2_s_crashes_no_robot(deploy, tmp_path: Path) -> None:
    # 25 s: the pause (at step 100, 5 s in) sets the team back about its length, so the run ends some 18 s
    # after the unpause, when the simulator's team is at 0.003-0.006 m; at 20 s the final formation error
    # sat at the bound (0.0517 against 0.05 once in CI): the team had not had time to converge, not a fault.
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=25.0))
    port = free_tcp_port()
    d = deploy(scenario, clock="real", foxglove=port)
    d.start()
    d.wait_step(100)
    # the live Foxglove view of the orchestrator's container, published on the host's loopback
    assert watch_foxglove(port) >= 3
    assert d.panel("pause", "world").returncode == 0
    # while the world is frozen the run's clock stands still: sample it for 2 s of wall clock
    steps = []
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        steps.append(d.step())
    assert len(steps) >= 2 and steps[-1] - steps[0] <= 1, steps  # at most the tick in flight
    assert d.panel("unpause", "world").returncode == 0
    assert d.wait(300) == 0, d.ended()
    for i in range(1, 5):
        log = (d.out / "logs" / f"agent_{i}.log").read_text()
        assert log.count("--- pid ") == 1 and "Traceback" not in log, log
    print(f"final errors after the world's 2 s pause: {d.results()['final']}")
    assert d.results()["final"]["formation_error"] < 0.05


@pytest.mark.lane2
@pytest.mark.timeout(600)
def test_20_percent_packet_loss_on_one_robot_completes_and_converges(deploy) -> None:
    d = deploy("paper", clock="real")
    d.start()
    d.wait_step(20)
    r = d.panel("lossy", 2, 0.2)
    assert r.returncode == 0, r.stderr
    assert d.wait(300) == 0, d.ended()
    print(f"final errors with 20 % loss on robot 2's container: {d.results()['final']}")
    assert_converged(d)
    status = json.loads((d.out / "status.json").read_text())
    p99 = {i: s["latency_us"]["p99"] / 1e3 for i, s in status.items() if s.get("latency_us")}
    print(f"estimate latency p99 with 20 % loss on robot 2's container: {p99} ms")
    (d.out / "loss_latency.json").write_text(json.dumps(p99))
    assert [(f["event"], f["kind"]) for f in network_records(d)] == [("apply", "loss")]


@pytest.mark.timeout(600)
def test_a_link_cut_for_longer_than_the_lease_is_dialled_again(deploy, tmp_path: Path) -> None:
    """Only the world-robot 2 link goes (robot 2 still reaches the orchestrator): it must come back by itself."""
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=30.0))
    d = deploy(scenario, clock="real")
    d.start()
    d.wait_step(100)  # t = 5 s
    backend = DockerBackend(d.project)
    backend.cut("world", 2)
    cut_at = d.step()
    deadline = time.monotonic() + 5.0  # 2.5 leases: the lease closes the link
    while time.monotonic() < deadline:
        d.step()
    backend.uncut("world", 2)
    healed_at = d.step()
    assert d.wait(300) == 0, d.ended()
    x = Trace.load(d.out / "trace.npz").x[:, 1]  # robot 2's path
    moved = [float(np.linalg.norm(x[k + 20] - x[k])) for k in range(healed_at, len(x) - 20, 20)]
    assert max(moved[:10]) > 0.01, (cut_at, healed_at, moved)  # it drives again within ~10 s of the heal
    assert_converged(d, limit=0.05)


@pytest.mark.timeout(120)
def test_a_rebuilt_image_removes_the_one_it_replaced(tmp_path: Path) -> None:
    """`formation image` left each earlier build as a 733 MB <none> image; now the one it retags goes."""
    import tarfile

    from formation.deploy.containers import image_id, remove_replaced

    tag = f"w20-replaced-{uuid.uuid4().hex[:8]}:latest"

    def make(content: str) -> str:  # a one-file image, imported: no registry, no build
        (tmp_path / "f").write_text(content)
        with tarfile.open(tmp_path / "img.tar", "w") as tar:
            tar.add(tmp_path / "f", arcname="f")
        subprocess.run([docker(), "import", str(tmp_path / "img.tar"), tag], check=True, capture_output=True,
                       timeout=60)
        made = image_id(tag)
        assert made is not None
        return made

    first = make("one")
    try:
        assert remove_replaced(tag, first, log=lambda _: None) is False  # the tag still names it: kept
        second = make("two")
        said: list[str] = []
        assert second != first and remove_replaced(tag, first, log=said.append) is True, said
        assert image_id(first) is None and image_id(tag) == second
        assert said == [f"removed the image {tag} replaced ({first[:19]})"]
    finally:
        subprocess.run([docker(), "rmi", "-f", tag], capture_output=True, timeout=60)
        subprocess.run([docker(), "rmi", "-f", first], capture_output=True, timeout=60)
