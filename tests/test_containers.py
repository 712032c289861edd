"""The container pieces that need no docker daemon: the compose file, its YAML, the apt mirror, the iptables rules.

What runs across real containers is in ``test_docker.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from formation.cli import main
from formation.deploy.containers import (
    IMAGE,
    ContainerError,
    DockerBackend,
    apt_mirror,
    compose_doc,
    compose_file_text,
    docker_problem,
    dump_yaml,
)

ROOT = Path(__file__).resolve().parent.parent


def test_the_committed_compose_file_is_what_the_generator_writes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    committed = (ROOT / "docker-compose.yml").read_text()
    first = committed.splitlines()[0]
    assert first == ("# Written by `formation compose paper --out runs/compose --clock real -o docker-compose.yml`; "
                     "regenerate it rather than edit it."), first
    text, n = compose_file_text("paper", 5, Path("runs/compose"), clock="real", output=Path("docker-compose.yml"))
    assert n == 7
    assert text == committed, "docker-compose.yml is stale: run the command on its first line"


def test_the_compose_document_has_one_container_per_process_and_reads_back_as_yaml() -> None:
    text, n = compose_file_text("paper", 5, Path("out"), clock="sim", robot="point", output=None)
    doc = yaml.safe_load(text)
    assert "version" not in doc  # the compose spec: read by docker compose v2 and docker-compose 1.29
    assert doc == compose_doc("paper", 5, "./out", clock="sim", robot="point")
    services = doc["services"]
    assert list(services) == ["orchestrator", "world", *(f"robot-{i}" for i in range(1, 6)), "panel"]
    assert n == 7
    run = services["orchestrator"]["command"]
    assert run[:4] == ["run", "paper", "--spawn", "none"] and run[-2:] == ["--robot", "point"]
    assert "--clock" in run and run[run.index("--clock") + 1] == "sim"
    for i in range(1, 6):
        robot = services[f"robot-{i}"]
        cmd = robot["command"]
        assert cmd[:3] == ["agent", "--id", str(i)]
        assert cmd[cmd.index("--connect") + 1] == "tcp/orchestrator:7447"
        assert cmd[cmd.index("--listen") + 1] == "tcp/0.0.0.0:7447"  # inside its own container only
        assert cmd[cmd.index("--log-file") + 1] == f"/results/logs/agent_{i}.log"
        assert robot["volumes"] == ["./out:/results"] and robot["depends_on"] == ["orchestrator"]
        assert robot["image"] == IMAGE and robot["networks"] == ["formation"]
        assert "paper" not in cmd  # it takes the scenario from the orchestrator
    # every pair of processes has exactly one configured link (so a link the lease closed is dialled again)
    dialled = []
    for name, svc in services.items():
        if name != "panel":
            cmd = svc["command"]
            dialled += [frozenset((name, cmd[k + 1].split("/")[1].split(":")[0]))
                        for k, word in enumerate(cmd) if word == "--connect"]
    processes = [name for name in services if name != "panel"]
    assert sorted(map(sorted, dialled)) == sorted(sorted((a, b)) for k, a in enumerate(processes)
                                                  for b in processes[k + 1:])
    assert services["panel"]["profiles"] == ["panel"]  # not started by `up`
    # `docker-compose run --rm panel status` appends `status` to the panel's entrypoint (no command of its own)
    assert "command" not in services["panel"]
    assert services["panel"]["entrypoint"] == ["formation", "panel", "--connect", "tcp/orchestrator:7447",
                                               "--namespace", "formation", "--no-gossip"]
    # gossip off everywhere: those configured links are the only ones (a second, gossiped one to a peer could
    # come back from a long cut with nothing crossing it)
    assert all(svc["command"].count("--no-gossip") == 1 for name, svc in services.items() if name != "panel")
    assert doc["networks"] == {"formation": {}}


def test_a_scenario_file_is_mounted_read_only_relative_to_the_compose_file(tmp_path: Path) -> None:
    (tmp_path / "scenarios").mkdir()
    scenario = tmp_path / "scenarios" / "ring.toml"
    scenario.write_text((ROOT / "experiment" / "scenarios" / "paper.toml").read_text())
    out = tmp_path / "deploy" / "compose.yml"
    out.parent.mkdir()
    r = CliRunner().invoke(main, ["compose", str(scenario), "--out", str(tmp_path / "results"), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output == f"wrote {out}: 7 containers (and the panel)\n"
    doc = yaml.safe_load(out.read_text())
    orchestrator = doc["services"]["orchestrator"]
    assert orchestrator["command"][1] == "/scenario/ring.toml"
    assert orchestrator["volumes"] == ["../results:/results", "../scenarios/ring.toml:/scenario/ring.toml:ro"]
    assert doc["services"]["world"]["volumes"] == ["../results:/results"]


def test_compose_refuses_a_bad_scenario_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[team]\nn = 0\n")
    r = subprocess.run([sys.executable, "-m", "formation", "compose", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr and "bad.toml" in lines[0], r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["plain", 'a "quoted" word: with colon', "- dash", "yes", "null", "7447", "é ü",
                                   "#hash", "{braces}", "back\\slash", "new\nline", 3, 2.5, True, False])
def test_dump_yaml_scalars_read_back_unchanged(value: object) -> None:
    doc = {"k": value, "list": [value, value], "nested": {"deeper": [{"a": value}]}, "empty": [], "none": {}}
    assert yaml.safe_load(dump_yaml(doc)) == doc


def test_apt_mirror_reads_one_line_and_deb822_sources(tmp_path: Path) -> None:
    one_line = tmp_path / "sources.list"
    one_line.write_text("# comment\n"
                        "deb http://security.debian.org/debian-security bookworm-security main\n"
                        "deb [arch=amd64 signed-by=/k.gpg] http://mirror.example/debian bookworm main\n")
    assert apt_mirror([one_line]) == "http://mirror.example/debian"
    deb822 = tmp_path / "debian.sources"
    deb822.write_text("Types: deb\nURIs: http://security.debian.org/debian-security\nSuites: bookworm-security\n\n"
                      "Types: deb\nURIs: http://deb.example/debian\nSuites: bookworm bookworm-updates\n"
                      "Components: main\n")
    assert apt_mirror([tmp_path / "missing.list", deb822]) == "http://deb.example/debian"
    with pytest.raises(ContainerError, match="no Debian bookworm mirror"):
        apt_mirror([tmp_path / "missing.list"])


def test_loss_rules_use_the_statistic_match_and_a_drop_has_none() -> None:
    assert DockerBackend.rules("172.20.0.3", None) == [["-s", "172.20.0.3", "-j", "DROP"],
                                                      ["-d", "172.20.0.3", "-j", "DROP"]]
    lossy = DockerBackend.rules("172.20.0.3", 0.2)
    assert lossy[0] == ["-s", "172.20.0.3", "-m", "statistic", "--mode", "random", "--probability", "0.2", "-j",
                        "DROP"]
    assert lossy[1][:2] == ["-d", "172.20.0.3"]


def test_without_docker_the_problem_is_named_and_the_panel_says_it_in_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FORMATION_DOCKER", "no-such-docker")
    assert docker_problem() == "no no-such-docker client on PATH"
    env = {**os.environ, "FORMATION_DOCKER": "no-such-docker"}
    r = subprocess.run([sys.executable, "-m", "formation", "panel", "--backend", "docker", "--project", "nothere",
                        "isolate", "3"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "no-such-docker" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_secure_compose_file_gives_each_container_only_its_own_identity(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    r = CliRunner().invoke(main, ["certs", str(certs)])
    assert r.exit_code == 0, r.output
    text, _ = compose_file_text("paper", 5, tmp_path / "out", secure=certs, output=tmp_path / "c.yml")
    doc = yaml.safe_load(text)
    identity = {"orchestrator": "orchestrator", "world": "world", "panel": "panel",
                **{f"robot-{i}": f"agent-{i}" for i in range(1, 6)}}
    for name, svc in doc["services"].items():
        mounts = [v for v in svc["volumes"] if ":/certs/" in v]
        assert mounts == [f"./certs/{f}:/certs/{f}:ro" for f in ("ca.pem", f"{identity[name]}.pem",
                                                                 f"{identity[name]}.key")], (name, mounts)
        cmd = svc["entrypoint"] if name == "panel" else svc["command"]
        assert cmd[cmd.index("--secure") + 1] == "/certs"
        assert all(cmd[k + 1].startswith("tls/") for k, w in enumerate(cmd) if w in ("--listen", "--connect"))
    (certs / "agent-4.key").unlink()
    r = CliRunner().invoke(main, ["compose", "paper", "--out", str(tmp_path / "o"), "--secure", str(certs)])
    assert r.exit_code == 2 and "no agent-4.key" in r.output, r.output


def test_the_live_foxglove_view_is_published_on_the_hosts_loopback_only() -> None:
    doc = yaml.safe_load(compose_file_text("paper", 5, Path("out"), foxglove=8800)[0])
    orchestrator = doc["services"]["orchestrator"]
    assert orchestrator["ports"] == ["127.0.0.1:8800:8765"]
    cmd = orchestrator["command"]
    assert cmd[cmd.index("--foxglove") + 1] == "0.0.0.0:8765"  # inside its own container
    assert all("ports" not in svc for name, svc in doc["services"].items() if name != "orchestrator")
