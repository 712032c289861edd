"""Containers: the one image of every role, the compose file of a run, and faults on real networks.

Floor 5 (the application). Three jobs:

- :func:`build_image` (``formation image``) builds ``zenoh-formation:latest``
  from the top-level ``Dockerfile`` with no registry: the project and its
  dependencies go into the build context as a wheelhouse built on the host
  (``pip wheel``), and pip installs from it with ``--no-index``. The base is
  an image with Python 3.11 and venv: given, present, pulled, or (no
  registry answers) made here from Debian's packages with ``debootstrap``
  (bookworm, minbase, python3, python3-venv, iptables, iproute2; the mirror
  taken from this machine's own apt sources) and ``docker import``.
- :func:`compose_doc` (``formation compose``) writes a compose file: one
  service per process (the orchestrator with ``--spawn none``, the world,
  robot-1..robot-N, and the panel under the ``panel`` profile), each its own
  container on one network, listening on ``tcp/0.0.0.0:7447`` inside it;
  each process dials every service listed before it (the world
  ``tcp/orchestrator:7447``, robot 2 the orchestrator, the world and robot 1,
  ...), so every link is configured and dialled again after a fault closed it;
  the world and the robots take the scenario from the orchestrator; results
  and every container's log land in the host's results directory.
- :class:`DockerBackend` (``formation panel --backend docker``) applies
  faults to the real network and containers of a compose project: iptables
  rules in the containers' network namespaces (entered from the host with
  ``nsenter -n``: the project's containers looked up once, then one batch
  per namespace, every namespace at once; in place in 0.3-0.6 s for 7
  containers on a loaded 2-core machine, ``benchmarks/bench_docker_faults.py``),
  ``-m statistic --mode random`` for loss, and ``docker
  kill``/``start``/``pause``/``unpause``. (``tc netem`` is not available on
  these machines' kernels: no delay at the network level.) Over TCP a dropped
  packet is retransmitted: loss shows up as delay, not as lost estimates.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.security import agent_identity
from experiment.scenario import BUILTIN

__all__ = [
    "BASE_IMAGE",
    "IMAGE",
    "Container",
    "ContainerError",
    "DockerBackend",
    "NetworkChange",
    "apt_mirror",
    "build_base",
    "build_image",
    "compose_command",
    "compose_doc",
    "docker_problem",
    "dump_yaml",
    "stack_doc",
]

#: The image every service runs.
IMAGE = "zenoh-formation:latest"
#: The base :func:`build_base` makes from Debian's packages.
BASE_IMAGE = "zenoh-formation-base:bookworm"
#: A registry's base image, used when present or pullable.
REGISTRY_BASE = "python:3.11-slim-bookworm"
#: Every process listens on this port inside its own container.
PORT = 7447
#: The live Foxglove view's port: on loopback for ``formation run --foxglove`` given alone, inside the
#: orchestrator's container for ``formation compose --foxglove``.
FOXGLOVE_PORT = 8765
#: The iptables chain the network faults live in, in each container's namespace.
CHAIN = "FORMATION"


class ContainerError(RuntimeError):
    """A container operation failed; the message is one line naming the cause."""


def docker() -> str:
    return os.environ.get("FORMATION_DOCKER", "docker")


def _run(cmd: Sequence[str], *, timeout: float = 600.0, check: bool = True, input_bytes: bytes | None = None,
         what: str | None = None) -> subprocess.CompletedProcess[bytes]:
    try:
        proc = subprocess.run(list(cmd), capture_output=True, timeout=timeout, input=input_bytes)
    except FileNotFoundError as exc:
        raise ContainerError(f"{cmd[0]}: not found (install it; see README, 'Containers and multiple hosts')") from exc
    except subprocess.TimeoutExpired as exc:
        raise ContainerError(f"{what or ' '.join(cmd[:3])}: no answer within {timeout:g} s") from exc
    if check and proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()
        raise ContainerError(f"{what or ' '.join(cmd[:3])} failed ({proc.returncode}): "
                             f"{tail[-1] if tail else 'no message'}")
    return proc


def docker_problem() -> str | None:
    """Why containers cannot run here (no docker client, no daemon), or None if they can."""
    if shutil.which(docker()) is None:
        return f"no {docker()} client on PATH"
    try:
        proc = subprocess.run([docker(), "info", "--format", "{{.ServerVersion}}"], capture_output=True,
                              timeout=20)
    except subprocess.TimeoutExpired:
        return "the docker daemon does not answer"
    if proc.returncode != 0:
        return f"the docker daemon does not answer: {proc.stderr.decode(errors='replace').strip()[-200:]}"
    return None


def compose_command() -> list[str]:
    """``docker compose`` (v2) if it works here, else Debian's ``docker-compose`` (1.29)."""
    try:
        if subprocess.run([docker(), "compose", "version"], capture_output=True, timeout=20).returncode == 0:
            return [docker(), "compose"]
    except (FileNotFoundError, subprocess.TimeoutExpired):
        pass
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise ContainerError("neither `docker compose` nor `docker-compose` is installed")


def image_exists(tag: str) -> bool:
    return _run([docker(), "image", "inspect", tag], check=False, timeout=60).returncode == 0


def image_id(tag: str) -> str | None:
    """The id of the image ``tag`` names now (None: no such image)."""
    proc = _run([docker(), "image", "inspect", "-f", "{{.Id}}", tag], check=False, timeout=60)
    if proc.returncode != 0:
        return None
    return proc.stdout.decode().strip() or None


def remove_replaced(tag: str, before: str | None, log: Callable[[str], None] = print) -> bool:
    """After a build retagged ``tag``: remove the image it named ``before``, now untagged (``<none>``).

    Not when the tag still names it (nothing changed), another tag names it,
    or a container uses it (docker refuses: it is kept, and the log says why).
    Returns whether it was removed.
    """
    if before is None or image_id(tag) == before:
        return False
    proc = _run([docker(), "rmi", before], check=False, timeout=120)  # never --force: a container may use it
    if proc.returncode == 0:
        log(f"removed the image {tag} replaced ({before[:19]})")
        return True
    tail = proc.stderr.decode(errors="replace").strip().splitlines()
    log(f"kept the image {tag} replaced ({before[:19]}): {tail[-1] if tail else 'docker rmi refused'}")
    return False


# --------------------------------------------------------------------------- the image


def apt_mirror(sources: Iterable[Path] | None = None) -> str:
    """The Debian mirror this machine's apt uses (``deb.debian.org`` style URL), for debootstrap.

    Reads ``/etc/apt/sources.list`` (one-line format) and ``/etc/apt/sources.list.d/*.sources``
    (deb822), and takes the first source of the ``bookworm`` suite that is not the security archive.
    """
    if sources is None:
        root = Path("/etc/apt")
        sources = [root / "sources.list", *sorted((root / "sources.list.d").glob("*.list")),
                   *sorted((root / "sources.list.d").glob("*.sources"))]
    for path in sources:
        try:
            text = path.read_text()
        except OSError:
            continue
        if path.suffix == ".sources":
            for stanza in re.split(r"\n\s*\n", text):
                fields = dict(re.findall(r"^([A-Za-z-]+):\s*(.+)$", stanza, re.M))
                uris, suites = fields.get("URIs", "").split(), fields.get("Suites", "").split()
                if "bookworm" in suites and uris and "security" not in uris[0]:
                    return uris[0]
        else:
            for line in text.splitlines():
                words = re.sub(r"\[[^]]*]", "", line).split()
                if len(words) >= 3 and words[0] == "deb" and words[2] == "bookworm" and "security" not in words[1]:
                    return words[1]
    raise ContainerError("no Debian bookworm mirror in this machine's apt sources (needed by debootstrap)")


def build_base(tag: str = BASE_IMAGE, log: Callable[[str], None] = print) -> str:
    """A Debian bookworm base image made here: debootstrap (minbase, python3, venv, iptables, iproute2), import."""
    if shutil.which("debootstrap") is None:
        raise ContainerError("debootstrap is not installed (apt-get install debootstrap)")
    if os.geteuid() != 0:
        raise ContainerError("debootstrap needs root to build the base image")
    mirror = apt_mirror()
    with tempfile.TemporaryDirectory(prefix="formation-rootfs-") as tmp:
        rootfs = Path(tmp) / "rootfs"
        log(f"building {tag} with debootstrap from {mirror} (about a minute)")
        _run(["debootstrap", "--variant=minbase", "--include=python3,python3-venv,iptables,iproute2",
              "bookworm", str(rootfs), mirror], timeout=1800, what="debootstrap")
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        assert tar.stdout is not None  # stdout=PIPE
        try:
            imported = subprocess.run([docker(), "import", "-", tag], stdin=tar.stdout, capture_output=True,
                                      timeout=600)
        finally:
            tar.stdout.close()
            tar.wait()
        if imported.returncode != 0:
            raise ContainerError(f"docker import failed: {imported.stderr.decode(errors='replace').strip()[-200:]}")
    return tag


def choose_base(base: str | None, log: Callable[[str], None] = print) -> str:
    """The base image: ``base`` if given; else ours if present, a registry's if present or pullable, else made here."""
    if base is not None:
        if not image_exists(base):
            _run([docker(), "pull", base], timeout=300, what=f"docker pull {base}")
        return base
    for candidate in (BASE_IMAGE, REGISTRY_BASE):
        if image_exists(candidate):
            return candidate
    pulled = _run([docker(), "pull", REGISTRY_BASE], check=False, timeout=60)
    if pulled.returncode == 0:
        return REGISTRY_BASE
    log(f"no registry answers ({REGISTRY_BASE} cannot be pulled): building a base image here")
    return build_base(log=log)


def project_root() -> Path:
    """The repository this package runs from (it holds the Dockerfile and pyproject.toml)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "Dockerfile").is_file() or not (root / "pyproject.toml").is_file():
        raise ContainerError(f"{root}: no Dockerfile and pyproject.toml here: build the image from a "
                             "clone of the repository (pip install -e .)")
    return root


def wheel_cache() -> Path:
    return Path(os.environ.get("FORMATION_WHEELHOUSE", Path.home() / ".cache" / "zenoh-formation" / "wheelhouse"))


def build_image(base: str | None = None, tag: str = IMAGE, log: Callable[[str], None] = print) -> str:
    """Build the image of every role (module docstring); returns its tag."""
    problem = docker_problem()
    if problem:
        raise ContainerError(f"cannot build the image: {problem}")
    root = project_root()
    base = choose_base(base, log)
    cache = wheel_cache()
    cache.mkdir(parents=True, exist_ok=True)
    log(f"wheelhouse: the project and its dependencies into {cache}")
    for old in cache.glob("zenoh_formation-*.whl"):  # same version, other code: always build ours anew
        old.unlink()
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--find-links", str(cache), "--wheel-dir", str(cache),
          str(root)], timeout=1800, what="pip wheel")
    before = image_id(tag)
    with tempfile.TemporaryDirectory(prefix="formation-image-") as ctx:
        shutil.copy(root / "Dockerfile", Path(ctx) / "Dockerfile")
        shutil.copytree(cache, Path(ctx) / "wheelhouse")
        log(f"docker build {tag} from {base}")
        _run([docker(), "build", "--build-arg", f"BASE={base}", "-t", tag, ctx], timeout=1800,
             what="docker build")
    remove_replaced(tag, before, log)  # each build would otherwise leave the last one as a <none> image
    return tag


# --------------------------------------------------------------------------- compose


def compose_doc(scenario: str, n_agents: int, out: str, *, clock: str = "real", robot: str | None = None,
                image: str = IMAGE, namespace: str = "formation", scenario_mount: str | None = None,
                extra_run_args: Sequence[str] = (), secure: str | None = None,
                foxglove: int | None = None) -> dict[str, Any]:
    """The compose document of a run (module docstring).

    Parameters
    ----------
    scenario : str
        What the orchestrator runs: a built-in name, or the path it sees inside its container.
    n_agents : int
        Robots, one service each.
    out : str
        The host directory for the results and the logs, as the compose file names it.
    scenario_mount : str or None
        The host path of a scenario file, mounted read-only at ``scenario``.
    secure : str or None
        The host path of a ``formation certs`` directory: each container gets
        ``ca.pem`` and its own identity's certificate and key in ``/certs``
        (read-only; no other identity's key), every process runs with
        ``--secure /certs`` and TLS endpoints.
    foxglove : int or None
        A host port for the live Foxglove view: the orchestrator serves it on
        ``0.0.0.0:8765`` inside its container, published on the host's
        loopback only (``127.0.0.1:PORT``).
    """
    scheme = "tls" if secure else "tcp"
    # Gossip off: each pair of processes has one configured link (connect() below), the one Zenoh dials again
    # after a fault closed it. With gossip on, the pairs also dial each other through the locators gossip hands
    # out, and a robot cut off for longer than the lease could come back with a link to the world that nothing
    # crossed (docs/deployment.md, "Gossip off"): on a swarm's overlay network in 2 of 3 cuts by hand. On the
    # compose bridge, one CI run of tests/test_docker.py (robot 3 cut off for 15 s while its neighbour was
    # killed and started again) ended with the team 4 m out of formation, the symptom of such a link. The
    # panel talks to the orchestrator only, so a link to it is all it needs.
    net = ["--namespace", namespace, "--clock", clock, "--no-gossip", *(["--secure", "/certs"] if secure else [])]
    results = f"{out}:/results"

    def certs(identity: str) -> list[str]:
        """Only the CA and the service's own identity: a container never holds another's key."""
        if not secure:
            return []
        return [f"{secure}/{name}:/certs/{name}:ro" for name in ("ca.pem", f"{identity}.pem", f"{identity}.key")]
    listed: list[str] = ["orchestrator"]  # the services so far, each a host name on the compose network

    def connect() -> list[str]:
        """Endpoints of every service listed before this one: each pair of processes has one named link.

        Gossip alone would find the peers too, but a link that the lease closed
        (a robot behind a lossy or cut link for longer than the lease) is only
        dialled again if it is configured: without these, the world and a robot
        whose own link to the orchestrator survived stay apart for good.
        """
        return [*(a for name in listed for a in ("--connect", f"{scheme}/{name}:{PORT}")),
                "--listen", f"{scheme}/0.0.0.0:{PORT}"]

    def service(command: list[str], identity: str, *, volumes: list[str] | None = None, depends: bool = True
                ) -> dict[str, Any]:
        svc: dict[str, Any] = {"image": image, "command": command, "networks": ["formation"],
                               "volumes": [*(volumes if volumes is not None else [results]), *certs(identity)]}
        if depends:
            svc["depends_on"] = ["orchestrator"]
        return svc

    run = ["run", scenario, "--spawn", "none", "--listen", f"{scheme}/0.0.0.0:{PORT}", "--out", "/results",
           *net, "--log-file", "/results/logs/orchestrator.log", *extra_run_args]
    if robot is not None:
        run += ["--robot", robot]
    if foxglove is not None:
        run += ["--foxglove", f"0.0.0.0:{FOXGLOVE_PORT}"]
    volumes = [results] + ([f"{scenario_mount}:{scenario}:ro"] if scenario_mount else [])
    services = {"orchestrator": service(run, "orchestrator", volumes=volumes, depends=False)}
    if foxglove is not None:
        services["orchestrator"]["ports"] = [f"127.0.0.1:{foxglove}:{FOXGLOVE_PORT}"]
    services["world"] = service(["world", *connect(), *net, "--log-file", "/results/logs/world.log"], "world")
    listed.append("world")
    for i in range(1, n_agents + 1):
        services[f"robot-{i}"] = service(["agent", "--id", str(i), *connect(), *net,
                                          "--log-file", f"/results/logs/agent_{i}.log"], agent_identity(i))
        listed.append(f"robot-{i}")
    # The panel's own arguments are its entrypoint, so that `docker-compose run --rm panel status` (or any
    # other panel command, or none: the live panel) appends the command to them.
    panel = service([], "panel", volumes=[])
    del panel["command"]
    panel = {"image": image, "entrypoint": ["formation", "panel", "--connect", f"{scheme}/orchestrator:{PORT}",
                                            "--namespace", namespace, "--no-gossip",
                                            *(["--secure", "/certs"] if secure else [])],
             **panel}
    panel["profiles"] = ["panel"]
    panel["stdin_open"] = True
    panel["tty"] = True
    services["panel"] = panel
    return {"services": services, "networks": {"formation": {}}}


#: Node labels a swarm stack places by (``formation compose --swarm``): each role runs on a node labelled so.
SWARM_LABELS = {"orchestrator": "formation.orchestrator", "world": "formation.world", "robot": "formation.robot"}
#: The host port a stack's orchestrator publishes its Zenoh endpoint on (host mode), for the panel: by
#: default the one it listens on inside its container.
SWARM_PANEL_PORT = PORT


def stack_doc(scenario: str, n_agents: int, out: str, *, clock: str = "real", robot: str | None = None,
              image: str = IMAGE, namespace: str = "formation", scenario_mount: str | None = None,
              extra_run_args: Sequence[str] = (), panel_port: int = SWARM_PANEL_PORT) -> dict[str, Any]:
    """The stack document of a run for ``docker stack deploy``: :func:`compose_doc`'s services on an overlay
    network, each placed on a node with its role's label (:data:`SWARM_LABELS`), with no restart (the
    orchestrator supervises) and DNS round robin (no virtual IP between peers); gossip is off as in compose.

    Gossip off: every pair of processes already has one configured link (each service connects to every
    service listed before it), and that link is the one Zenoh dials again after the lease closed it. With
    gossip on, the pairs also dial each other through the locators gossip hands out, and on the swarm's
    overlay network a robot cut off for longer than the lease then came back with its TCP link to the world
    established but nothing crossing it (no liveliness token, no command, no pose: the team held at the cut's
    step until the orphan timeout), in 2 of 3 tries of an 8 s cut; with gossip off, in none of 9.

    Only the orchestrator mounts ``out`` (on its node, an absolute path); the world and the robots keep
    their records and logs in their containers: the records come back over Zenoh at the end
    (:mod:`bus.records`), the logs through ``docker service logs``. The orchestrator publishes its Zenoh
    endpoint on its node's port ``panel_port`` (host mode), where a panel on that node connects. The
    scheduler spreads the robots over the labelled nodes (each robot is a service of one task; docker
    places a task on the eligible node running the fewest).
    """
    doc = compose_doc(scenario, n_agents, out, clock=clock, robot=robot, image=image, namespace=namespace,
                      scenario_mount=scenario_mount, extra_run_args=extra_run_args)
    services = doc["services"]
    del services["panel"]  # the panel connects from a node: `formation panel --connect tcp/127.0.0.1:PORT`
    for name, svc in services.items():
        svc.pop("depends_on", None)
        role = name if name in ("orchestrator", "world") else "robot"
        svc["deploy"] = {"endpoint_mode": "dnsrr", "restart_policy": {"condition": "none"},
                         "placement": {"constraints": [f"node.labels.{SWARM_LABELS[role]} == true"]}}
        command = svc["command"]
        if name != "orchestrator":
            svc.pop("volumes", None)
            k = command.index("--log-file")
            del command[k:k + 2]  # their log is the container's output (docker service logs)
    services["orchestrator"]["ports"] = [{"target": PORT, "published": panel_port, "protocol": "tcp",
                                          "mode": "host"}]
    return {"version": "3.8", "services": services,
            "networks": {"formation": {"driver": "overlay", "attachable": True}}}


def compose_file_text(scenario: str, n_agents: int, out: Path, *, clock: str = "real", robot: str | None = None,
                      image: str = IMAGE, namespace: str = "formation", output: Path | None = None,
                      secure: Path | None = None, foxglove: int | None = None,
                      extra_run_args: Sequence[str] = (), swarm: bool = False,
                      panel_port: int = SWARM_PANEL_PORT) -> tuple[str, int]:
    """What ``formation compose`` writes, and how many containers it runs (the panel not counted).

    ``scenario`` is a built-in name or a file (mounted read-only into every
    container); ``out`` and the file are written relative to ``output``'s
    folder (the working directory when ``output`` is None), so the compose
    file works from wherever it lies. The header names the command that wrote it. ``swarm``: the stack file
    of :func:`stack_doc` instead, with absolute host paths (a stack's bind mounts are paths on the node).
    """
    base = output.resolve().parent if output is not None else Path.cwd()

    def rel(path: Path) -> str:
        if swarm:
            return str(path.resolve())
        text = os.path.relpath(path.resolve(), base)
        return text if text.startswith("..") or text.startswith("/") else "./" + text

    if scenario in BUILTIN:
        inside, mount = scenario, None
    else:
        inside, mount = f"/scenario/{Path(scenario).name}", rel(Path(scenario))
    if swarm:
        doc = stack_doc(inside, n_agents, rel(out), clock=clock, robot=robot, image=image, namespace=namespace,
                        scenario_mount=mount, extra_run_args=extra_run_args, panel_port=panel_port)
    else:
        doc = compose_doc(inside, n_agents, rel(out), clock=clock, robot=robot, image=image,
                          namespace=namespace, scenario_mount=mount, secure=rel(secure) if secure else None,
                          foxglove=foxglove, extra_run_args=extra_run_args)
    args = [scenario, "--out", str(out), "--clock", clock, *(["--robot", robot] if robot else []),
            *extra_run_args,
            *(["--namespace", namespace] if namespace != "formation" else []),
            *(["--secure", str(secure)] if secure else []),
            *(["--foxglove", str(foxglove)] if foxglove is not None else []),
            *(["--image", image] if image != IMAGE else []),
            *(["--swarm"] if swarm else []),
            *(["--panel-port", str(panel_port)] if swarm and panel_port != SWARM_PANEL_PORT else []),
            *(["-o", str(output)] if output is not None else [])]
    if swarm:
        labels = " ".join(f"--label-add {v}=true" for v in SWARM_LABELS.values())
        text = (f"# Written by `formation compose {' '.join(args)}`; regenerate it rather than edit it.\n"
                "# A stack for `docker stack deploy -c THIS_FILE STACK` on a swarm whose nodes carry the labels\n"
                f"# (docker node update {labels} NODE); the image must be on every node that runs a service.\n"
                f"# The orchestrator writes the results to {rel(out)} on its node; the records come back over\n"
                "# Zenoh. Faults: formation panel --backend docker --project STACK --connect "
                f"tcp/127.0.0.1:{panel_port} ...\n"
                "# on the orchestrator's node. `docker stack rm STACK` when it is done.\n"
                + dump_yaml(doc) + "\n")
        return text, len(doc["services"])
    text = (f"# Written by `formation compose {' '.join(args)}`; regenerate it rather than edit it.\n"
            "# Build the image first: `formation image`. Then: docker-compose up (or docker compose up);\n"
            "# every container leaves once the orchestrator has written the results to the volume.\n"
            "# The panel: docker-compose run --rm panel status (or any panel command; none: the live panel).\n"
            "# Faults on the containers' network: formation panel --backend docker --project <compose project>,\n"
            "# on the host.\n"
            + dump_yaml(doc) + "\n")
    return text, len(doc["services"]) - 1


def dump_yaml(doc: Any, indent: int = 0) -> str:
    """A document of maps, lists, strings, numbers and booleans as YAML (strings quoted the JSON way)."""
    pad = "  " * indent
    lines: list[str] = []
    if isinstance(doc, dict):
        for key, value in doc.items():
            if isinstance(value, list) and all(not isinstance(v, dict | list) for v in value):
                lines.append(f"{pad}{key}: [{', '.join(_scalar(v) for v in value)}]")  # a flow sequence
            elif isinstance(value, dict | list) and value:
                lines.append(f"{pad}{key}:")
                lines.append(dump_yaml(value, indent + 1))
            else:
                lines.append(f"{pad}{key}: {_scalar(value)}")
    elif isinstance(doc, list):
        for value in doc:
            if isinstance(value, dict | list) and value:
                lines.append(f"{pad}-")
                lines.append(dump_yaml(value, indent + 1))
            else:
                lines.append(f"{pad}- {_scalar(value)}")
    else:
        lines.append(pad + _scalar(doc))
    return "\n".join(lines)


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, dict):
        return "{}"
    if isinstance(value, list):
        return "[]"
    return json.dumps(str(value))


# --------------------------------------------------------------------------- faults on real networks


def default_project(folder: Path) -> str:
    """The compose project docker-compose gives a file in ``folder`` (``$COMPOSE_PROJECT_NAME`` aside): the
    folder's name, lower-case, without the characters a project name cannot hold."""
    name = re.sub(r"[^a-z0-9_-]", "", folder.resolve().name.lower()).lstrip("_-")
    if not name:
        raise ContainerError(f"{folder}: its name gives no compose project name; give --project")
    return name


@dataclass(frozen=True)
class Container:
    """One container of a compose project, as one ``docker inspect`` of the project saw it."""

    id: str
    service: str
    state: str  # running, paused, exited, created, ...
    pid: int  # its init process on the host (0 when not running): the way into its network namespace
    ips: tuple[str, ...]


@dataclass(frozen=True)
class NetworkChange:
    """What a network fault did: the namespaces it changed and when the last of them had its rules.

    ``wall`` is the Unix time at which every rule was in place (or removed) in
    every namespace, which is when the fault began (or ended) for the
    processes; ``seconds`` is how long that took from the call.
    """

    namespaces: tuple[str, ...]
    wall: float
    seconds: float


@dataclass
class _Edit:
    """The changes to one namespace's chain: flushed, rules of some peers removed, rules added."""

    flush: bool = False
    remove: list[str] = field(default_factory=list)  # peer addresses whose rules go
    add: list[list[str]] = field(default_factory=list)  # rule specs appended to the chain


class DockerBackend:
    """Faults on the containers of one compose project (module docstring).

    Targets are robot ids (services ``robot-<i>``) or ``"world"``/``"orchestrator"``.
    The project's containers (id, state, pid, addresses) are looked up once, with
    one ``docker inspect`` (:meth:`containers`), and again only after a container
    was started or killed. A network fault enters each namespace it changes once:
    one ``nsenter -n`` running a short shell that makes sure our chain and its
    jumps exist and hands the rules to ``iptables-restore --noflush`` in one
    batch, every namespace at the same time; the call returns when the rules are
    in place everywhere (a :class:`NetworkChange`).
    """

    def __init__(self, project: str) -> None:
        self.project = project
        self._containers: dict[str, Container] | None = None

    # -- containers
    def service(self, target: int | str) -> str:
        return f"robot-{target}" if isinstance(target, int) else str(target)

    def containers(self) -> dict[str, Container]:
        """The project's containers by service (one ``docker ps`` and one ``docker inspect``, then cached)."""
        if self._containers is None:
            ids = _run([docker(), "ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={self.project}"],
                       timeout=60).stdout.decode().split()
            stack = not ids  # a swarm stack of that name (`docker stack deploy`): its tasks' containers
            if stack:
                ids = _run([docker(), "ps", "-a", "-q", "--filter",
                            f"label=com.docker.stack.namespace={self.project}"], timeout=60).stdout.decode().split()
            found: dict[str, Container] = {}
            if ids:
                proc = _run([docker(), "inspect", *ids], timeout=60, what="docker inspect")
                try:
                    docs = json.loads(proc.stdout)
                except ValueError as exc:
                    raise ContainerError(f"docker inspect: not JSON ({exc})") from exc
                for d in docs:
                    labels = d.get("Config", {}).get("Labels") or {}
                    service = labels.get("com.docker.compose.service")
                    if stack:  # <stack>_<service>, on this node (a panel acts on the containers of its own node)
                        service = labels.get("com.docker.swarm.service.name", "").removeprefix(f"{self.project}_")
                    if not service or service in found and found[service].state == "running":
                        continue  # one container per service; a running one wins over an old one-off
                    state = d.get("State", {})
                    nets = (d.get("NetworkSettings", {}).get("Networks") or {}).values()
                    found[service] = Container(d["Id"][:12], service, state.get("Status", "?"),
                                               int(state.get("Pid") or 0),
                                               tuple(n["IPAddress"] for n in nets if n.get("IPAddress")))
            self._containers = found
        return self._containers

    def _get(self, target: int | str) -> Container:
        service = self.service(target)
        c = self.containers().get(service)
        if c is None:  # created since the lookup?
            self._containers = None
            c = self.containers().get(service)
        if c is None:
            raise ContainerError(f"no container of service {service!r} in compose project {self.project!r}")
        return c

    def container(self, target: int | str) -> str:
        return self._get(target).id

    def services(self) -> list[str]:
        """The services whose container runs (or is paused)."""
        return sorted(s for s, c in self.containers().items() if c.state in ("running", "paused"))

    def ip(self, target: int | str) -> str:
        c = self._get(target)
        if not c.ips:
            raise ContainerError(f"{c.service} has no IP address (is it running?)")
        return c.ips[0]

    def pid(self, target: int | str) -> int:
        c = self._get(target)
        if c.pid <= 0 or c.state not in ("running", "paused"):
            raise ContainerError(f"{c.service} is not running")
        return c.pid

    # -- iptables in the containers' network namespaces
    @staticmethod
    def rules(peer_ip: str, p: float | None) -> list[list[str]]:
        """The two rules (in, out) of our chain that drop, or lose with probability ``p``, a peer's packets."""
        extra = [] if p is None else ["-m", "statistic", "--mode", "random", "--probability", f"{p:g}"]
        return [["-s", peer_ip, *extra, "-j", "DROP"], ["-d", peer_ip, *extra, "-j", "DROP"]]

    @staticmethod
    def script(edit: _Edit) -> str:
        """The shell one namespace runs: our chain and its jumps from INPUT and OUTPUT, then one batch.

        ``iptables-restore --noflush`` applies the batch at once; a chain line
        (``:FORMATION``) in it empties our chain first (a heal), ``-D`` lines
        (the rules of the peers whose rules go, as ``iptables -S`` lists them)
        delete, ``-A`` lines append.
        """
        lines = [f"iptables -w -N {CHAIN} 2>/dev/null || true",
                 *(f"iptables -w -C {hook} -j {CHAIN} 2>/dev/null || iptables -w -I {hook} -j {CHAIN} || exit 1"
                   for hook in ("INPUT", "OUTPUT"))]
        batch = ["echo '*filter'"]
        if edit.flush:
            batch.append(f"echo ':{CHAIN} - [0:0]'")
        if edit.remove:
            pattern = " ".join(f"-e ' {ip}/32 '" for ip in edit.remove)
            batch.append(f"{{ iptables -w -S {CHAIN} | grep -F {pattern} || true; }} | sed 's/^-A /-D /'")
        batch += [f"echo '-A {CHAIN} {' '.join(rule)}'" for rule in edit.add]
        batch.append("echo COMMIT")
        lines.append("{ " + "; ".join(batch) + "; } | iptables-restore -w --noflush")
        return "\n".join(lines)

    def _edit(self, edits: dict[str, _Edit]) -> NetworkChange:
        """Run every namespace's script at once; returns when each has its rules (or names the one that failed)."""
        start, wall0 = time.perf_counter(), time.time()
        procs = []
        for service, edit in edits.items():
            pid = self.pid(service)
            procs.append((service, subprocess.Popen(["nsenter", "-t", str(pid), "-n", "sh", "-c", self.script(edit)],
                                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)))
        failed = []
        for service, proc in procs:
            try:
                _, err = proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                failed.append(f"{service}: no answer within 60 s")
                continue
            if proc.returncode != 0:
                tail = err.decode(errors="replace").strip().splitlines()
                failed.append(f"{service}: {tail[-1] if tail else f'exit code {proc.returncode}'}")
        if failed:
            raise ContainerError(f"iptables failed in {'; '.join(failed)}")
        seconds = time.perf_counter() - start
        return NetworkChange(tuple(edits), wall0 + seconds, seconds)

    def _cuts(self, pairs: Iterable[tuple[int | str, int | str]], p: float | None = None) -> dict[str, _Edit]:
        """The edits that drop (``p`` None: in both namespaces) or lose (``p``: in the first's only) each pair."""
        edits: dict[str, _Edit] = {}
        for a, b in pairs:
            ends = ((a, b), (b, a)) if p is None else ((a, b),)
            for target, peer in ends:
                edits.setdefault(self.service(target), _Edit()).add += self.rules(self.ip(peer), p)
        return edits

    def cut(self, a: int | str, b: int | str, p: float | None = None) -> NetworkChange:
        """Drop (``p`` None) or randomly lose (probability ``p``) every packet between ``a`` and ``b``, both ways.

        A drop is ruled in both namespaces; a loss only in ``a``'s, so a packet
        meets the random rule once on its way (in both, a to b would be lost with
        ``1 - (1 - p)**2``, 36 % for a 20 % loss).
        """
        return self._edit(self._cuts([(a, b)], p))

    def uncut(self, a: int | str, b: int | str) -> NetworkChange:
        """Remove every rule between ``a`` and ``b``."""
        return self._edit({self.service(a): _Edit(remove=[self.ip(b)]), self.service(b): _Edit(remove=[self.ip(a)])})

    def isolate(self, target: int | str, peers: Iterable[int | str], p: float | None = None) -> NetworkChange:
        """Cut ``target`` from each of ``peers`` (:meth:`cut`: every packet dropped, or lost with ``p``)."""
        return self._edit(self._cuts([(target, peer) for peer in peers if peer != target], p))

    def partition(self, sides: Sequence[Sequence[int | str]]) -> NetworkChange:
        """Cut every member of each side from every member of the other sides."""
        pairs = [(x, y) for k, side in enumerate(sides) for other in sides[k + 1:] for x in side for y in other]
        return self._edit(self._cuts(pairs))

    def heal(self, targets: Iterable[int | str]) -> NetworkChange:
        """Unpause what is paused, start what is stopped, and empty our chain in every other namespace."""
        services = [self.service(t) for t in targets]
        by_state: dict[str, list[str]] = {}
        for s in services:
            by_state.setdefault(self._get(s).state, []).append(s)
        for verb, state in (("unpause", "paused"), ("start", "exited"), ("start", "created")):
            if by_state.get(state):
                _run([docker(), verb, *(self.container(s) for s in by_state[state])], timeout=120,
                     what=f"docker {verb}")
        flush = [s for s in services if self._get(s).state in ("running", "paused")]
        if by_state.get("exited") or by_state.get("created"):
            self._containers = None  # started: new processes, new namespaces (with no rules)
        return self._edit({s: _Edit(flush=True) for s in flush})

    def docker(self, verb: str, target: int | str) -> NetworkChange:
        """``docker kill|start|pause|unpause`` of a target's container."""
        if verb not in ("kill", "start", "pause", "unpause", "stop"):
            raise ContainerError(f"unknown container operation {verb!r}")
        start = time.perf_counter()
        _run([docker(), verb, self.container(target)], timeout=120, what=f"docker {verb} {self.service(target)}")
        if verb in ("kill", "start", "stop"):
            self._containers = None  # a new network namespace once it runs again
        seconds = time.perf_counter() - start
        return NetworkChange((self.service(target),), time.time(), seconds)
