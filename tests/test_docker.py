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

from bus.recording import read_recording
from formation.containers import (
    IMAGE,
    ContainerError,
    DockerBackend,
    compose_command,
    docker,
    docker_problem,
    image_exists,
)
from formation.sim import Trace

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


@pytest.fixture
def deploy(tmp_path: Path) -> Iterator[callable]:
    made: list[Deployment] = []

    def make(scenario: str | Path, *, clock: str, robot: str | None = None, secure: Path | None = None,
             foxglove: int | None = None) -> Deployment:
        project = f"{PROJECT_PREFIX}{uuid.uuid4().hex[:8]}"
        out = tmp_path / "out"
        compose_file = tmp_path / "compose.yml"
        args = ["compose", scenario, "--out", out, "--clock", clock, "--namespace", project, "-o", compose_file,
                "--image", TEST_IMAGE]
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


def assert_converged(d: Deployment, limit: float = 0.02) -> dict:
    summary = d.results()
    for key, value in summary["final"].items():
        assert value is not None and value < limit, (key, summary["final"])
    return summary


def network_records(d: Deployment) -> list[dict]:
    return [json.loads(line) for line in (d.out / "faults.jsonl").read_text().splitlines()
            if json.loads(line).get("level") == "network"]


def _run_equals_the_simulator(d) -> None:
    """Start the paper's lockstep deployment; its trace equals `formation sim` of the paper to 1e-9."""
    d.start()
    assert d.wait(400) == 0, d.log()[-3000:]
    got = Trace.load(d.out / "trace.npz")
    ref = reference_trace("paper", robot="point")
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)


@pytest.mark.timeout(600)
def test_a_lockstep_run_across_containers_equals_the_simulator(deploy) -> None:
    d = deploy("paper", clock="sim", robot="point")
    _run_equals_the_simulator(d)
    logs = sorted(p.name for p in (d.out / "logs").iterdir())
    assert logs == ["agent_1.log", "agent_2.log", "agent_3.log", "agent_4.log", "agent_5.log", "orchestrator.log",
                    "world.log"], logs
    assert "scenario paper (sha256 " in (d.out / "logs" / "agent_3.log").read_text()  # from the orchestrator


@pytest.mark.timeout(600)
def test_a_secure_lockstep_run_across_containers_equals_the_simulator(deploy, tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    r = formation("certs", certs, "paper", *(a for h in ("orchestrator", "world", "robot-1", "robot-2", "robot-3",
                                                          "robot-4", "robot-5") for a in ("--host", h)))
    assert r.returncode == 0, r.stderr
    d = deploy("paper", clock="sim", robot="point", secure=certs)
    compose = d.compose_file.read_text()
    assert '"--secure", "/certs"' in compose and "tls/orchestrator:7447" in compose and "tcp/" not in compose
    _run_equals_the_simulator(d)
    run = json.loads((d.out / "run.json").read_text())
    assert run["secure"] == "/certs" and run["endpoint"] == "tls/0.0.0.0:7447"


@pytest.mark.timeout(600)
def test_a_robot_partitioned_for_10_s_rejoins_and_the_team_reconverges(deploy) -> None:
    d = deploy("paper", clock="real")
    d.start()
    d.wait_step(200)  # t = 10 s
    # as the README says: from the compose file's folder, the project is the folder's name, and the panel
    # finds the orchestrator's container without --run; the robots in their containers are up
    folder = d.compose_file.parent / d.project
    folder.mkdir()
    r = subprocess.run([sys.executable, "-m", "formation", "panel", "--backend", "docker", "--namespace", d.namespace,
                        "status"], cwd=folder, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "robot state" in r.stdout, r.stderr
    states = [line.split()[1] for line in r.stdout.splitlines() if line[:5].strip().isdigit()]
    assert states == ["up"] * 5, r.stdout
    r = d.panel("isolate", 3)
    assert r.returncode == 0, r.stderr
    d.wait_step(400)  # 10 s later
    r = d.panel("heal")
    assert r.returncode == 0, r.stderr
    assert d.wait(400) == 0, d.log()[-3000:]
    assert_converged(d)
    status = json.loads((d.out / "status.json").read_text())
    counters = {i: s["counters"] for i, s in status.items()}
    # robot 3's neighbours (2 and 4 on the ring) went without it, and robot 3 without them
    assert all(counters[i]["down"] + counters[i]["stale"] + counters[i]["missing"] > 0 for i in ("2", "3", "4"))
    kinds = [(f["event"], f["kind"]) for f in network_records(d)]
    assert kinds == [("apply", "isolate"), ("end", "heal")], kinds
    recorded = [m for m in read_recording(d.out / "recording.mcap") if m.key.endswith("/faults")]
    assert len(recorded) >= 2  # the partition is in the recording too


@pytest.mark.timeout(600)
def test_a_robot_container_killed_and_started_again_rejoins_warm(deploy) -> None:
    d = deploy("paper", clock="real")
    d.start()
    d.wait_step(400)  # t = 20 s
    assert d.panel("kill", 2).returncode == 0
    d.wait_step(440)
    r = d.panel("restart", 2)
    assert r.returncode == 0, r.stderr
    assert d.wait(400) == 0, d.log()[-3000:]
    log = (d.out / "logs" / "agent_2.log").read_text()
    assert log.count("--- pid ") == 2, log  # two processes of robot 2, one after the other
    runs = re.findall(r"--- the run started at (\S+) ", log)
    assert len(runs) == 2 and runs[0] == runs[1], log  # of one run: another `up` would name another start
    assert "the run has already started; joining it at step" in log and "warm restart at step" in log, log
    assert_converged(d)
    assert [(f["event"], f["kind"]) for f in network_records(d)] == [("apply", "crash"), ("end", "restart")]


@pytest.mark.timeout(600)
def test_the_world_paused_for_2_s_crashes_no_robot(deploy, tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=20.0))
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
    assert d.wait(300) == 0, d.log()[-3000:]
    for i in range(1, 5):
        log = (d.out / "logs" / f"agent_{i}.log").read_text()
        assert log.count("--- pid ") == 1 and "Traceback" not in log, log
    assert d.results()["final"]["formation_error"] < 0.05


@pytest.mark.timeout(600)
def test_20_percent_packet_loss_on_one_robot_completes_and_converges(deploy) -> None:
    d = deploy("paper", clock="real")
    d.start()
    d.wait_step(20)
    r = d.panel("lossy", 2, 0.2)
    assert r.returncode == 0, r.stderr
    assert d.wait(300) == 0, d.log()[-3000:]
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
    assert d.wait(300) == 0, d.log()[-3000:]
    x = Trace.load(d.out / "trace.npz").x[:, 1]  # robot 2's path
    moved = [float(np.linalg.norm(x[k + 20] - x[k])) for k in range(healed_at, len(x) - 20, 20)]
    assert max(moved[:10]) > 0.01, (cut_at, healed_at, moved)  # it drives again within ~10 s of the heal
    assert_converged(d, limit=0.05)


@pytest.mark.timeout(120)
def test_a_rebuilt_image_removes_the_one_it_replaced(tmp_path: Path) -> None:
    """`formation image` left each earlier build as a 733 MB <none> image; now the one it retags goes."""
    import tarfile

    from formation.containers import image_id, remove_replaced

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
