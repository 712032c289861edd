"""How long a network fault of ``formation panel --backend docker`` takes to be in place, on a running deployment.

A script that prints a Markdown table, not a test::

    python -m benchmarks.bench_docker_faults                  # 5 repetitions (about 3 minutes)
    python -m benchmarks.bench_docker_faults --repeats 3 --project mybench

It needs docker, docker-compose (or ``docker compose``), the image
(``formation image``) and root (the rules go in with ``nsenter -n``). It writes
the compose file of the paper's scenario in real time (600 s, so the run
outlasts the measurements), starts its 7 containers (orchestrator, world,
robots 1-5), waits until the run goes, and then times, ``--repeats`` times
each, on the loaded machine the running team makes:

- the library calls of :class:`formation.deploy.containers.DockerBackend`, from the
  call to its return (every rule in place in every namespace): ``isolate``
  robot 3 from everyone (7 namespaces), ``heal`` (7 namespaces), ``isolate``
  the world;
- the panel commands as a user types them, from the process start to its
  exit (imports, container lookup, rules, the record on the orchestrator):
  ``formation panel --backend docker isolate 3`` and ``heal``; and, from the
  same start, until the rules were in place (the ``wall`` the command put on
  the run's record, ``faults.jsonl``).

The deployment is torn down at the end (``down --volumes``), also on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from benchmarks._common import machine_header
from experiment.scenario import dumps, load
from formation.deploy.containers import DockerBackend, compose_command, compose_file_text, docker_problem

DURATION_S = 600.0
EVERYONE: list[int | str] = ["orchestrator", "world", 1, 2, 3, 4, 5]


def _panel(project: str, endpoint: str, namespace: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation", "panel", "--backend", "docker", "--project", project,
                           "--connect", endpoint, "--namespace", namespace, *args],
                          capture_output=True, text=True, timeout=120)


def _step(endpoint: str, namespace: str) -> int:
    r = subprocess.run([sys.executable, "-m", "formation", "panel", "--connect", endpoint, "--namespace", namespace,
                        "status", "--json"], capture_output=True, text=True, timeout=60)
    return int(json.loads(r.stdout)["step"]) if r.returncode == 0 else -1


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _recorded_wall(faults: Path) -> float | None:
    """The ``wall`` of the newest network fault on the run's record."""
    try:
        lines = [json.loads(line) for line in faults.read_text().splitlines()]
    except (OSError, ValueError):
        return None
    walls = [f["wall"] for f in lines if f.get("level") == "network"]
    return walls[-1] if walls else None


def main(repeats: int, project: str) -> int:
    problem = docker_problem()
    if problem is not None or os.geteuid() != 0:
        print(f"cannot run: {problem or 'the rules need root (nsenter)'}", file=sys.stderr)
        return 1
    print("\n".join(["# Network faults of the docker backend: time until the rule is in place", "",
                     *machine_header()]), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_docker_faults_"))
    doc = load("paper").to_doc()
    doc["duration"] = DURATION_S
    scenario = tmp / "paper_long.toml"
    scenario.write_text(dumps(doc))
    compose_file = tmp / "compose.yml"
    text, _ = compose_file_text(str(scenario), 5, tmp / "out", clock="real", namespace=project, output=compose_file)
    compose_file.write_text(text)
    compose = [*compose_command(), "-p", project, "-f", str(compose_file)]
    up = subprocess.Popen([*compose, "up"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows: dict[str, list[float]] = {}
    failed: dict[str, list[str]] = {}
    try:
        backend = DockerBackend(project)
        deadline = time.monotonic() + 120
        endpoint = ""
        while time.monotonic() < deadline:
            try:
                endpoint = f"tcp/{backend.ip('orchestrator')}:7447"
                if _step(endpoint, project) > 20:
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            time.sleep(0.5)
        else:
            print("the deployment did not start within 120 s", file=sys.stderr)
            return 1
        print(f"deployment {project!r} running (7 containers); {repeats} repetitions", flush=True)
        for _ in range(repeats):
            cases: list[tuple[str, Callable[[], object]]] = [
                ("library: isolate robot 3 from everyone", lambda: DockerBackend(project).isolate(3, EVERYONE)),
                ("library: heal", lambda: DockerBackend(project).heal(EVERYONE)),
                ("library: isolate the world from everyone", lambda: DockerBackend(project).isolate("world",
                                                                                                  EVERYONE)),
                ("library: heal", lambda: DockerBackend(project).heal(EVERYONE)),
                ("panel command: isolate 3", lambda: _check(_panel(project, endpoint, project, "isolate", "3"))),
                ("panel command: heal", lambda: _check(_panel(project, endpoint, project, "heal"))),
            ]
            for name, fn in cases:
                began = time.time()
                try:
                    rows.setdefault(name, []).append(_timed(fn))
                except Exception as exc:  # noqa: BLE001 - a container that left (older code): say so, go on
                    failed.setdefault(name, []).append(f"{type(exc).__name__}: {exc}")
                    continue
                wall = _recorded_wall(tmp / "out" / "faults.jsonl")
                if name.startswith("panel") and wall is not None and wall >= began:
                    rows.setdefault(f"{name}: until in place", []).append(wall - began)
    finally:
        up.terminate()
        subprocess.run([*compose, "down", "--volumes", "--remove-orphans", "--timeout", "5"], capture_output=True,
                       timeout=300)
        up.wait(60)
    print("\n| operation | namespaces | median s | max s |\n|---|---:|---:|---:|")
    for name, times in rows.items():
        print(f"| {name} | 7 | {statistics.median(times):.2f} | {max(times):.2f} |")
    for name, why in failed.items():
        print(f"\n{name}: failed {len(why)} time(s): {why[0]}")
    if EXAMPLES:
        print("\nwhat the last panel commands printed:\n" + "\n".join(EXAMPLES[-2:]))
    return 0


EXAMPLES: list[str] = []  # what the panel commands printed


def _check(proc: subprocess.CompletedProcess[str]) -> None:
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(proc.args[3:])}: {proc.stderr.strip()[-300:]}")
    EXAMPLES.append(proc.stdout.strip())


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--project", default=f"benchfaults{uuid.uuid4().hex[:6]}",
                        help="The compose project (and namespace) of the deployment.")
    args = parser.parse_args()
    sys.exit(main(args.repeats, args.project))
