"""Secure mode: real certificates, real TLS sessions, real access-control lists, real runs under attack.

The attacks are real Zenoh peers: intruders without a certificate of the run's
CA, and a compromised robot holding agent-3's valid identity that forges what
it has no right to (another robot's estimate and command, the fault schedule,
a stop, a panel request). Each attack is also run against a run without
``--secure``, where it does change the run, so the defence is what the
secure tests measure.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import shutil
import stat
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from e2e_helpers import (
    FormationProcess,
    free_tcp_port,
    read_status,
    reference_trace,
    run_args,
    run_cli,
    scenario_doc,
    start_formation,
    unique_ns,
    wait_until,
    write_scenario,
)

from bus import keys, security, wire
from bus.net import NetOptions, local_endpoint, open_session
from experiment.scenario import dumps, load, loads
from formation.deploy.certs import CertError, expiry, mint
from formation.sim.simulator import Trace

NS_PREFIX = "sec"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run's identities (4 robots), minted once for the module."""
    d = tmp_path_factory.mktemp("certs")
    mint(d, 4, hosts=("robot-1", "10.1.2.3"))
    return d


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Identities of the same names from another CA."""
    d = tmp_path_factory.mktemp("other")
    mint(d, 4)
    return d


# --------------------------------------------------------------------------- certificates

def test_certs_writes_the_layout_with_private_keys_0600(certs: Path) -> None:
    names = ["orchestrator", "world", "agent-1", "agent-2", "agent-3", "agent-4", "panel", "observer"]
    assert sorted(p.name for p in certs.iterdir()) == sorted(["ca.pem", *(f"{n}{e}" for n in names
                                                                          for e in (".pem", ".key"))])
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for name in names:
        assert stat.S_IMODE((certs / f"{name}.key").stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)  # signed by the run's CA
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", name, "robot-1"}
        assert set(sans.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address(a)
                                                                 for a in ("127.0.0.1", "::1", "10.1.2.3")}
        assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey)
    assert expiry(certs / "agent-1.pem") - dt.datetime.now(dt.UTC) > dt.timedelta(days=364)


def test_certs_refuses_to_overwrite_without_force_and_writes_nothing(tmp_path: Path) -> None:
    (tmp_path / "agent-2.key").write_text("mine")
    with pytest.raises(CertError, match=r"agent-2.key exists .*--force"):
        mint(tmp_path, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent-2.key"]
    assert (tmp_path / "agent-2.key").read_text() == "mine"
    mint(tmp_path, 3, force=True, days=2)
    assert stat.S_IMODE((tmp_path / "agent-2.key").stat().st_mode) == 0o600
    assert expiry(tmp_path / "world.pem") - dt.datetime.now(dt.UTC) < dt.timedelta(days=2)


def test_certs_cli_one_line_errors_and_the_acl_it_shows(tmp_path: Path) -> None:
    r = run_cli(["certs", tmp_path / "c", "paper"])
    assert r.returncode == 0 and "9 identities" in r.stdout, r.stderr
    again = run_cli(["certs", tmp_path / "c", "paper"])
    assert again.returncode == 1 and again.stderr.count("\n") == 1 and "--force" in again.stderr, again.stderr
    bad = run_cli(["certs", tmp_path / "d", "--host", ""])
    assert bad.returncode == 1 and "--host ''" in bad.stderr and "Traceback" not in bad.stderr
    shown = run_cli(["certs", tmp_path / "e", "paper", "--show-acl", "agent-1", "--namespace", "ns"])
    assert shown.returncode == 0 and not (tmp_path / "e").exists()
    doc = json.loads(shown.stdout)
    assert doc == security.acl("agent-1", "ns", security.receivers(load("paper")))
    wrong = run_cli(["certs", tmp_path / "e", "--show-acl", "agent-9"])
    assert wrong.returncode == 2 and "agent-9" in wrong.stderr and "Traceback" not in wrong.stderr


@pytest.mark.timeout(60)
def test_certs_warns_when_its_private_keys_would_show_in_git_status(tmp_path: Path) -> None:
    repo = tmp_path / "clone"
    repo.mkdir()
    subprocess.run(["git", "init", "-q", str(repo)], check=True, timeout=30)
    r = run_cli(["certs", "certs/"], cwd=repo)  # as docs/security.md says, in a fresh clone
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"warning: certs is in the git work tree {repo} and git does not ignore it: its private keys would show "
        f"in `git status` (add it to {repo / '.gitignore'})"], r.stderr
    (repo / ".gitignore").write_text("certs/\n")
    r = run_cli(["certs", "certs/", "--force"], cwd=repo)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    r = run_cli(["certs", tmp_path / "outside"], cwd=tmp_path)  # not in any work tree: nothing to say
    assert r.returncode == 0 and r.stderr == "", r.stderr
    # and this repository ignores docs/security.md's certs/ itself
    ours = Path(__file__).resolve().parent.parent
    assert subprocess.run(["git", "-C", str(ours), "check-ignore", "-q", "certs/panel.key"], timeout=30).returncode == 0


# --------------------------------------------------------------------------- the generated lists

def _grants(doc: dict, subject: str, message: str) -> set[str]:
    """Key expressions ``subject`` may send this process as ``message`` (ingress)."""
    rules = {r["id"]: r for r in doc["rules"]}
    out: set[str] = set()
    for policy in doc["policies"]:
        if subject in policy["subjects"]:
            for rid in policy["rules"]:
                rule = rules[rid]
                if message in rule["messages"] and "ingress" in rule["flows"]:
                    out.update(rule["key_exprs"])
    return out


def test_the_lists_follow_the_adjacency_of_every_graph_of_the_schedule() -> None:
    # a ring 1-2-3-4, and from t = 2 s the chord 1-3 too (a switch): 1 hears 2, 4 and (later) 3
    ring = [[1, 2], [2, 3], [3, 4], [4, 1]]
    sc = loads(dumps(scenario_doc(topology={"edges": ring, "switch": [{"at": 2.0, "edges": [*ring, [1, 3]]}]})),
               "switching")
    receivers = security.receivers(sc)
    assert receivers == {1: {2, 3, 4}, 2: {1, 3}, 3: {1, 2, 4}, 4: {1, 3}}
    a1 = security.acl("agent-1", "ns", receivers)
    assert a1["default_permission"] == "deny"
    assert _grants(a1, "agent-2", "put") == {"ns/agent/2/estimate"}
    assert _grants(a1, "agent-3", "put") == {"ns/agent/3/estimate"}
    a2 = security.acl("agent-2", "ns", receivers)
    assert _grants(a2, "agent-4", "put") == set()  # 2 never hears 4
    assert _grants(a2, "agent-4", "declare_subscriber") == set()  # nor may 4 read 2's estimate
    assert _grants(a1, "world", "put") == {"ns/world/pose/1", "ns/world/proximity/1"}
    assert _grants(a1, "orchestrator", "put") == {"ns/schedule", "ns/control"}
    for who in ("agent-2", "agent-3", "agent-4", "panel", "observer"):
        assert not {"ns/schedule", "ns/control"} & _grants(a1, who, "put")
    assert _grants(a1, "agent-3", "liveliness_token") == {"ns/alive/agent/3", "ns/ready/agent/3",
                                                          "ns/done/agent/3"}
    world = security.acl("world", "ns", receivers)
    for i in range(1, 5):
        assert _grants(world, f"agent-{i}", "put") == {f"ns/agent/{i}/cmd"}
    orch = security.acl("orchestrator", "ns", receivers)
    assert _grants(orch, "panel", "query") == {"ns/panel", "ns/status", "ns/scenario"}
    for who in ("observer", "world", *(f"agent-{i}" for i in range(1, 5))):
        assert "ns/panel" not in _grants(orch, who, "query")
    for name in security.identities(4):
        assert _grants(security.acl(name, "ns", receivers), "observer", "put") == set()
    with pytest.raises(security.SecurityError, match="agent-5"):
        security.acl("agent-5", "ns", receivers)


# --------------------------------------------------------------------------- sessions

def _secure(name: str, certs: Path, ns: str, receivers: dict, *, listen: str | None = None,
            connect: tuple[str, ...] = ()) -> zenoh.Session:
    net = NetOptions(namespace=ns, listen=(listen or local_endpoint(0, "tls"),), connect=connect, gossip=False,
                     secure=str(certs))
    return open_session(net, identity=name, access=security.acl(name, ns, receivers))


def test_a_forged_put_or_token_is_denied_and_the_own_ones_arrive(certs: Path) -> None:
    ns = unique_ns(NS_PREFIX)
    receivers = security.receivers_from_links(4, [(1, 2), (2, 1), (1, 3), (3, 1)])
    endpoint = local_endpoint(free_tcp_port(), "tls")
    got: list[tuple[str, bytes]] = []
    tokens: list[str] = []
    done = threading.Event()
    with _secure("agent-1", certs, ns, receivers, listen=endpoint) as a1, \
            _secure("agent-2", certs, ns, receivers, connect=(endpoint,)) as a2, \
            _secure("agent-3", certs, ns, receivers, connect=(endpoint,)) as a3:
        def on(sample: zenoh.Sample) -> None:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
            if {b"real", b"last"} <= {p for _k, p in got}:
                done.set()
        subs = [a1.declare_subscriber(keys.estimate_key(ns, j), on) for j in (2, 3)]
        watch = a1.liveliness().declare_subscriber(
            keys.token_pattern(ns, "alive"),
            lambda s: tokens.append(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None, history=True)
        wait_until(lambda: len(list(a1.info.peers_zid())) == 2, 10.0, what="both peers linked")
        for j, peer in ((2, a2), (3, a3)):  # the routes are in place (a put before its sender knows of the
            # subscription goes nowhere, and on a loaded machine that takes a while): each one's own arrives
            wait_until(lambda j=j, peer=peer: peer.put(keys.estimate_key(ns, j), b"warm")
                       or (keys.estimate_key(ns, j), b"warm") in got, 10.0, interval=0.2,
                       what=f"agent-{j}'s own estimate at agent-1")
        a3.put(keys.estimate_key(ns, 2), b"forged by agent-3")
        held = [a3.liveliness().declare_token(keys.token_key(ns, "alive", keys.agent_role(r))) for r in (2, 3)]
        a2.put(keys.estimate_key(ns, 2), b"real")
        a3.put(keys.estimate_key(ns, 3), b"last")
        assert done.wait(10.0), got
        wait_until(lambda: tokens, 10.0, what="agent-3's own token")
        for entity in [*subs, watch, *held]:
            entity.undeclare()
    # a3's forgery, sent before a2's real estimate on the same key, never arrived (senders are not ordered)
    assert sorted(g for g in got if g[1] != b"warm") == [(keys.estimate_key(ns, 2), b"real"),
                                                          (keys.estimate_key(ns, 3), b"last")]
    assert tokens == [keys.token_key(ns, "alive", keys.agent_role(3))]


def test_bad_secure_settings_are_one_line(certs: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"tls/ endpoints only, e.g. tls/127.0.0.1:7447"):
        NetOptions(connect=("tcp/127.0.0.1:7447",), secure=str(certs))
    partial = tmp_path / "partial"
    shutil.copytree(certs, partial)
    (partial / "world.key").unlink()
    r = run_cli(["world", "--secure", partial, "--connect", "tls/127.0.0.1:1", "--startup-timeout", "2"])
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "no world.key (the identity 'world'" in r.stderr.strip().splitlines()[-1], r.stderr
    r = run_cli(["run", "--secure", certs, "--connect", "tcp/127.0.0.1:1", "--out", tmp_path / "o"])
    assert r.returncode == 2 and "tls/ endpoints only" in r.stderr and "Traceback" not in r.stderr, r.stderr


# --------------------------------------------------------------------------- runs under attack

def _attack_scenario(tmp_path: Path) -> Path:
    return write_scenario(tmp_path / "s.toml", scenario_doc(duration=15.0))


class Attacker:
    """A compromised robot: agent-3's valid identity (or none), forging what it has no right to, continuously."""

    def __init__(self, ns: str, sc_steps: int, session: zenoh.Session) -> None:
        self.ns, self.n_steps, self.session = ns, sc_steps, session
        self.stop = threading.Event()
        self.answers: list[bytes] = []
        self.eavesdropped: list[str] = []
        self.rounds = 0
        self._forged_cmd = [5.0, 5.0]
        self._sub = session.declare_subscriber(keys.cmd_key(ns, 1), self._on_cmd)
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        u = wire.decode(sample.payload.to_bytes(), kind="cmd")["u"]
        if list(u) != self._forged_cmd:  # its own forgeries come back to it locally; robot 1's must not
            self.eavesdropped.append(f"robot 1's command {list(u)}")

    def _loop(self) -> None:
        ns, s = self.ns, self.session
        drop_all = {"faults": [{"link": [a, b], "kind": "drop", "start": 0.0}
                               for a, b in ((1, 2), (2, 3), (3, 4), (1, 4))]}
        forged = np.full((4, 2), 9.0)
        while not self.stop.is_set():
            self.rounds += 1
            for k in range(0, self.n_steps + 1, 5):
                s.put(keys.estimate_key(ns, 1), wire.encode_estimate(1, k, 0.05 * k, 0, forged))
                s.put(keys.cmd_key(ns, 1), wire.encode_cmd(1, k, 0.05 * k, self._forged_cmd))
            s.put(keys.schedule_key(ns), wire.encode_schedule(10**6 + self.rounds, drop_all))
            if self.rounds > 3:
                s.put(keys.control_key(ns), wire.encode_control("stop", reason="forged"))
            for reply in s.get(keys.panel_key(ns), payload=wire.encode_request("isolate", robot=1), timeout=0.2):
                if reply.ok is not None:
                    self.answers.append(reply.ok.payload.to_bytes())
            self.stop.wait(0.05)

    def __enter__(self) -> Attacker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._thread.join(10.0)
        self._sub.undeclare()


@contextmanager
def attacker_session(ns: str, certs: Path | None) -> Iterator[tuple[zenoh.Session, str]]:
    """The attacker's peer, listening: the run's --connect makes every process dial it (no race with the start)."""
    scheme = "tls" if certs is not None else "tcp"
    endpoint = local_endpoint(free_tcp_port(), scheme)
    net = NetOptions(namespace=ns, listen=(endpoint,), secure=str(certs) if certs else None)
    with open_session(net, identity="agent-3") as session:  # no list of its own: it is the attacker
        yield session, endpoint


def _run(tmp_path: Path, scenario: Path, ns: str, extra: list[str]) -> FormationProcess:
    return start_formation(run_args(scenario, tmp_path / "run", namespace=ns, extra=extra), tmp_path / "proc")


def _equals_sim(out: Path, scenario: Path) -> None:
    got, ref = Trace.load(out / "trace.npz"), reference_trace(scenario)
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)


@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_a_compromised_robot_is_denied_everything_it_forges_and_the_lockstep_run_equals_the_simulator(
        certs: Path, tmp_path: Path) -> None:
    scenario = _attack_scenario(tmp_path)
    ns = unique_ns(NS_PREFIX)
    with attacker_session(ns, certs) as (session, endpoint), \
            Attacker(ns, load(scenario).n_steps, session) as attack:
        proc = _run(tmp_path, scenario, ns, ["--secure", certs, "--connect", endpoint])
        try:
            assert proc.wait(150) == 0, proc.describe()
        finally:
            proc.cleanup()
        rounds = attack.rounds
    assert rounds > 10, rounds  # it attacked all along
    _equals_sim(tmp_path / "run", scenario)
    assert attack.answers == []  # no panel request of its was answered
    assert attack.eavesdropped == []  # nor may it read robot 1's commands
    status = read_status(tmp_path / "run")
    assert all(set(s["counters"]["rejected"]) <= {"step_backwards"} for s in status.values()), status
    faults = (tmp_path / "run" / "faults.jsonl").read_text()
    assert faults == "", faults


@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_the_same_attack_without_secure_changes_the_run(tmp_path: Path) -> None:
    scenario = _attack_scenario(tmp_path)
    ns = unique_ns(NS_PREFIX)
    with attacker_session(ns, None) as (session, endpoint), Attacker(ns, load(scenario).n_steps, session) as attack:
        proc = _run(tmp_path, scenario, ns, ["--connect", endpoint])
        try:
            rc = proc.wait(150)
        finally:
            proc.cleanup()
    assert attack.rounds > 3
    if rc != 0:  # the forged stop was obeyed: the robots left before the run ended, and it failed
        logs = "".join(p.read_text() for p in (tmp_path / "run" / "logs").glob("agent_*.log"))
        assert "stop requested" in logs, logs
        assert "exited with code 0 before the run ended" in proc.stderr(), proc.stderr()
    else:
        got, ref = Trace.load(tmp_path / "run" / "trace.npz"), reference_trace(scenario)
        assert not np.allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9), "the attack changed nothing"


@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_peers_without_the_runs_certificate_cannot_join(certs: Path, other_ca: Path, tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=40.0))
    ns = unique_ns(NS_PREFIX)
    port = free_tcp_port()
    listen = local_endpoint(port, "tls")
    observer_net = NetOptions(namespace=ns, connect=(listen,), secure=str(certs))
    proc = _run(tmp_path, scenario, ns, ["--secure", certs, "--listen", listen])
    intruders: list[tuple[str, zenoh.Session]] = []
    try:
        # a legitimate observer watches the ticks, so the intruders come while the run goes
        receivers = security.receivers(load(scenario))
        with open_session(observer_net, identity="observer",
                          access=security.acl("observer", ns, receivers)) as watcher:
            ticks: list[int] = []
            sub = watcher.declare_subscriber(keys.tick_key(ns), lambda s: ticks.append(1))
            wait_until(lambda: ticks or proc.poll() is not None, 60.0, what="the first tick")
            for label, conf in _intruder_configs(listen.replace("tls/", "tcp/"), listen, other_ca):
                intruders.append((label, zenoh.open(conf)))
            forged = wire.encode_estimate(1, 10, 0.5, 0, np.zeros((4, 2)))

            def attack_while_running() -> bool:
                for _label, s in intruders:
                    s.put(keys.estimate_key(ns, 1), forged)
                    s.put(keys.control_key(ns), wire.encode_control("stop", reason="intruder"))
                return proc.poll() is not None
            wait_until(attack_while_running, 150.0, interval=0.05, what="the end of the run")
            assert len(ticks) > 100  # the run went on while they tried
            sub.undeclare()
        assert proc.wait(10) == 0, proc.describe()
        linked = {label: list(s.info.peers_zid()) for label, s in intruders}
        assert linked == {label: [] for label, _ in intruders}, linked
    finally:
        for _label, s in intruders:
            s.close()
        proc.cleanup()
    _equals_sim(tmp_path / "run", scenario)
    status = read_status(tmp_path / "run")
    n_steps = load(scenario).n_steps
    for i, s in status.items():  # every robot heard its two ring neighbours each step, and nothing else
        c = s["counters"]
        # Every estimate the run needs (steps 0..K-1 of both neighbours) came, none was missing. The last
        # ones (step K, put after the last command) may arrive after the orchestrator's stop, which travels
        # on another link, and then are not counted. A step asked of a neighbour's queryable (a late one,
        # on this loaded machine) is counted once more, and its live copy, arriving after a later step, is
        # dropped as step_backwards: nothing else.
        assert c["missing"] == 0, (i, c)
        assert 2 * n_steps <= c["received"] <= 2 * (n_steps + 1) + c["queried"], (i, c)
        assert set(c["rejected"]) <= {"step_backwards"}, (i, c)


def _intruder_configs(plain: str, tls: str, other_ca: Path) -> list[tuple[str, zenoh.Config]]:
    out = []

    def base(endpoint: str) -> zenoh.Config:
        c = zenoh.Config()
        for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False),
                           ("listen/endpoints", []), ("connect/endpoints", [endpoint])):
            c.insert_json5(key, json.dumps(value))
        return c

    out.append(("plain TCP", base(plain)))
    no_cert = base(tls)  # trusts the run's server certificate, but has none of its own
    no_cert.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(other_ca / "ca.pem")}))
    out.append(("TLS without a certificate", no_cert))
    foreign = base(tls)
    foreign.insert_json5("transport/link/tls", json.dumps(security.TlsIdentity(other_ca, "agent-1").tls()))
    out.append(("another CA's agent-1", foreign))
    return out


# --------------------------------------------------------------------------- the panel

@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_the_panel_needs_the_panel_identity(certs: Path, other_ca: Path, tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=30.0))
    ns = unique_ns(NS_PREFIX)
    run_dir = tmp_path / "runs" / "secure"  # docs/security.md's example: --out runs/secure, then a panel with no --run
    proc = start_formation(run_args(scenario, run_dir, clock="real", namespace=ns, extra=["--secure", certs]),
                           tmp_path / "proc")
    robot_host = tmp_path / "robot-host"  # what a robot's host holds: no panel identity
    robot_host.mkdir()
    for name in ("ca.pem", "agent-2.pem", "agent-2.key"):
        shutil.copy(certs / name, robot_host / name)
    try:
        def running() -> bool:
            try:
                return json.loads((run_dir / "run.json").read_text()).get("endpoint") is not None
            except (OSError, ValueError):
                return False
        wait_until(running, 60.0, what="the run's endpoint")
        r = run_cli(["panel", "--run", run_dir, "drop", "1", "2"])
        assert r.returncode == 1 and "the run is secure: give --secure DIR" in r.stderr, r.stderr
        r = run_cli(["panel", "--run", run_dir, "--secure", robot_host, "drop", "1", "2"])
        assert r.returncode == 1 and r.stderr.count("\n") == 1 and "no panel.pem" in r.stderr, r.stderr
        r = run_cli(["panel", "--run", run_dir, "--secure", certs, "--identity", "observer", "drop", "1", "2"])
        assert r.returncode == 1 and "observer identity may only read" in r.stderr, r.stderr
        r = run_cli(["panel", "--run", run_dir, "--secure", certs, "--identity", "observer", "status"])
        assert r.returncode == 0 and "robot state" in r.stdout, r.stderr
        # another CA's panel identity: one line about the certificate, no SCENARIO (the panel takes none)
        r = run_cli(["panel", "--run", run_dir, "--secure", other_ca, "--timeout", "3", "status"])
        assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "comes from the run's CA" in r.stderr and "SCENARIO" not in r.stderr, r.stderr
        # docs/security.md's `formation panel --secure certs/ drop 1 2` finds the newest running run under runs/,
        # and the panel's options may come after the command
        r = run_cli(["panel", "drop", "1", "2", "--secure", certs], cwd=tmp_path)
        assert r.returncode == 0 and "drop 1 2: acknowledged" in r.stdout, r.stderr
        # the observer's own session cannot send a request either: the orchestrator's list denies it
        receivers = security.receivers(load(scenario))
        endpoint = json.loads((run_dir / "run.json").read_text())["endpoint"]
        net = NetOptions(namespace=ns, connect=(endpoint,), secure=str(certs))
        with open_session(net, identity="observer", access=security.acl("observer", ns, receivers)) as s:
            def status_answered() -> bool:
                return any(rep.ok is not None for rep in s.get(keys.orchestrator_status_key(ns), timeout=1.0))
            wait_until(status_answered, 20.0, what="the observer's status")
            replies = list(s.get(keys.panel_key(ns), payload=wire.encode_request("kill", robot=1), timeout=2.0))
            assert [rep for rep in replies if rep.ok is not None] == []
        assert proc.wait(90) == 0, proc.describe()
    finally:
        proc.cleanup()
    faults = [json.loads(line) for line in (run_dir / "faults.jsonl").read_text().splitlines()]
    assert [(f["event"], f["kind"], f["targets"]) for f in faults] == [("apply", "drop", [1, 2])]
