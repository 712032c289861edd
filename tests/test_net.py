"""bus.net: Zenoh configurations from flags and files, the shared click options, and real sessions on
127.0.0.1 (multicast off): peers that exchange, gossip and close on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import click
import numpy as np
import pytest
import zenoh
from click.testing import CliRunner

from bus import keys
from bus.keys import estimate_key
from bus.net import (
    DEFAULT_LISTEN,
    LEASE_MS,
    NetOptions,
    closing,
    free_tcp_port,
    install_sigterm_handler,
    listening_locators,
    local_endpoint,
    make_config,
    open_session,
    wait_for_peers,
    wait_for_subscribers,
    zenoh_options,
)
from bus.wire import decode_estimate, encode_estimate

pytestmark = pytest.mark.timeout(30)

NS = "test-net"


def _json(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def _recv(sub: Any, timeout: float) -> zenoh.Sample | None:
    """Poll a RingChannel subscriber until a sample arrives or `timeout` [s] passes.

    Not ``recv()``: it has no timeout, and undeclaring a subscriber while another
    thread sits in ``recv()`` fails with "Already borrowed".
    """
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while True:
        sample = sub.try_recv()
        if sample is not None or time.monotonic() > deadline:
            return sample
        pause.wait(0.002)


def _seed() -> NetOptions:
    return NetOptions(namespace=NS, listen=(local_endpoint(free_tcp_port()),))


# --- config -------------------------------------------------------------------


def test_make_config_defaults() -> None:
    conf = make_config(NetOptions())
    assert _json(conf, "mode") == "peer"
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "listen/endpoints") == list(DEFAULT_LISTEN)
    assert _json(conf, "connect/endpoints") == []
    assert _json(conf, "scouting/gossip/enabled") is None  # Zenoh default: on
    assert _json(conf, "transport/link/tx/lease") == LEASE_MS == 2000  # a vanished peer is noticed in ~2 s
    assert _json(conf, "adminspace/enabled") is False


def test_make_config_flags() -> None:
    opts = NetOptions(listen=("tcp/127.0.0.1:7001",), connect=("tcp/127.0.0.1:7002",), gossip=False)
    conf = make_config(opts, adminspace=True)
    assert _json(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert _json(conf, "scouting/gossip/enabled") is False
    assert _json(conf, "adminspace/enabled") is True


def test_config_file_then_flags_override(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        textwrap.dedent(
            """\
            // JSON5: comments and unquoted keys
            {
              listen: { endpoints: ["tcp/127.0.0.1:7101"] },
              connect: { endpoints: ["tcp/127.0.0.1:7102"] },
              scouting: { multicast: { enabled: true }, gossip: { enabled: false } },
              transport: { link: { tx: { lease: 2000 } } },
            }
            """
        )
    )
    from_file = make_config(NetOptions(config_file=str(path)))
    assert _json(from_file, "listen/endpoints") == ["tcp/127.0.0.1:7101"]
    assert _json(from_file, "connect/endpoints") == ["tcp/127.0.0.1:7102"]
    assert _json(from_file, "scouting/multicast/enabled") is True  # explicit in the file: kept
    assert _json(from_file, "scouting/gossip/enabled") is False
    assert _json(from_file, "transport/link/tx/lease") == 2000
    assert _json(from_file, "mode") == "peer"

    flags = NetOptions(config_file=path, listen=("tcp/127.0.0.1:7201",), connect=("tcp/127.0.0.1:7202",))
    both = make_config(flags)
    assert _json(both, "listen/endpoints") == ["tcp/127.0.0.1:7201"]
    assert _json(both, "connect/endpoints") == ["tcp/127.0.0.1:7202"]
    assert _json(both, "transport/link/tx/lease") == 2000


def test_config_file_without_listen_gets_loopback_default(tmp_path: Path) -> None:
    path = tmp_path / "lease.json5"
    path.write_text("{ transport: { link: { tx: { lease: 3000 } } } }")
    conf = make_config(NetOptions(config_file=str(path)))
    assert _json(conf, "listen/endpoints") == list(DEFAULT_LISTEN)
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "transport/link/tx/lease") == 3000  # the file's lease is kept


def test_config_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot load"):
        make_config(NetOptions(config_file=str(tmp_path / "missing.json5")))
    typo = tmp_path / "typo.json5"
    typo.write_text("{ lissen: { endpoints: [] } }")  # unknown keys must fail loudly
    with pytest.raises(ValueError, match="lissen"):
        make_config(NetOptions(config_file=str(typo)))
    with pytest.raises(ValueError, match="refused"):
        make_config(NetOptions(listen=("bad/",)))


@pytest.mark.parametrize("ns", ["", "a/*", "a/**", "a//b", "/a", "a/", "a$b", "a#b", "a?b", "@/x"])
def test_bad_namespace_raises(ns: str) -> None:
    with pytest.raises(ValueError):
        NetOptions(namespace=ns)


def test_bad_options_raise() -> None:
    with pytest.raises(ValueError, match="single str"):
        NetOptions(connect="tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="endpoint"):
        NetOptions(listen=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="gossip"):
        NetOptions(gossip=1)  # type: ignore[arg-type]


def test_options_are_hashable_and_lists_frozen() -> None:
    opts = NetOptions(listen=["tcp/127.0.0.1:7447"])  # type: ignore[arg-type]
    assert opts.listen == ("tcp/127.0.0.1:7447",)
    assert hash(opts) == hash(NetOptions(listen=("tcp/127.0.0.1:7447",)))


# --- click --------------------------------------------------------------------


@click.command()
@zenoh_options
@click.option("--robot-id", type=int, default=1)
def _cli(robot_id: int, **net_kwargs: Any) -> None:
    opts = NetOptions.from_click(net_kwargs)
    click.echo(json.dumps({"robot_id": robot_id, "opts": opts.__dict__}))


def _run_cli(args: list[str]) -> dict[str, Any]:
    result = CliRunner().invoke(_cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def test_click_defaults() -> None:
    out = _run_cli([])
    assert out["opts"] == NetOptions().__dict__ | {"listen": [], "connect": []}


@pytest.mark.parametrize(
    "opts",
    [
        NetOptions(),
        NetOptions(namespace="lab/run-2", listen=("tcp/127.0.0.1:7447",), gossip=False),
        NetOptions(connect=("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448")),
    ],
)
def test_to_args_round_trip(opts: NetOptions) -> None:
    out = _run_cli([*opts.to_args(), "--robot-id", "4"])
    assert out["robot_id"] == 4
    assert NetOptions(**out["opts"]) == opts


def test_to_args_config_file_absolute(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "z.json5").write_text("{}")
    monkeypatch.chdir(tmp_path)
    args = NetOptions(config_file="z.json5").to_args()
    assert args[args.index("--zenoh-config") + 1] == str(tmp_path / "z.json5")
    assert NetOptions(**_run_cli(args)["opts"]).config_file == str(tmp_path / "z.json5")


def test_click_rejects_bad_namespace() -> None:
    result = CliRunner().invoke(_cli, ["--namespace", "a//b"])
    assert result.exit_code == 2
    assert "empty chunk" in result.output


def test_for_child() -> None:
    parent = NetOptions(namespace="x", listen=("tcp/127.0.0.1:7447",), gossip=False)
    child = parent.for_child(["tcp/127.0.0.1:7447"])
    assert child == NetOptions(namespace="x", connect=("tcp/127.0.0.1:7447",), gossip=False)


def test_from_click_requires_every_option() -> None:
    with pytest.raises(KeyError, match="zenoh_config"):
        NetOptions.from_click({"namespace": "x", "listen": (), "connect": (), "gossip": True})


# --- helpers --------------------------------------------------------------------


def test_free_port_and_endpoint() -> None:
    port = free_tcp_port()
    assert 0 < port <= 65535
    assert local_endpoint(port) == f"tcp/127.0.0.1:{port}"
    for bad in (-1, 65536, True, "7447"):
        with pytest.raises(ValueError):
            local_endpoint(bad)  # type: ignore[arg-type]


# --- real sessions ----------------------------------------------------------------


def test_two_sessions_exchange_an_estimate() -> None:
    seed = _seed()
    x = np.random.default_rng(1).normal(size=(5, 2))
    with open_session(seed) as a, open_session(seed.for_child(seed.listen)) as b:
        assert wait_for_peers(b, 1, timeout=5.0)
        key = estimate_key(NS, 2)
        sub = a.declare_subscriber(key, zenoh.handlers.RingChannel(16))
        pub = b.declare_publisher(key)
        assert wait_for_subscribers(pub, timeout=5.0)
        pub.put(encode_estimate(2, 7, 0.14, 0, x))
        sample = _recv(sub, timeout=5.0)
        assert sample is not None
        assert str(sample.key_expr) == key
        est = decode_estimate(sample.payload.to_bytes(), sender=2, n_agents=5, dim=2)
        assert (est.id, est.step, est.t, est.epoch) == (2, 7, 0.14, 0)
        np.testing.assert_array_equal(est.array, x)


def test_gossip_connects_peers_sharing_one_endpoint() -> None:
    """B and C only know A's endpoint; gossip makes them connect to each other."""
    seed = _seed()
    child = seed.for_child(seed.listen)  # listens on 127.0.0.1:0
    with open_session(seed) as a, open_session(child) as b, open_session(child) as c:
        assert wait_for_peers(b, 2, timeout=10.0)  # A and, via gossip, C
        assert str(c.zid()) in {str(z) for z in b.info.peers_zid()}
        assert str(a.zid()) in {str(z) for z in b.info.peers_zid()}
        key = estimate_key(NS, 3)
        sub = c.declare_subscriber(key, zenoh.handlers.RingChannel(16))
        pub = b.declare_publisher(key)
        assert wait_for_subscribers(pub, timeout=5.0)
        pub.put(encode_estimate(3, 1, 0.02, 0, np.zeros((4, 2))))
        sample = _recv(sub, timeout=5.0)
        assert sample is not None
        assert decode_estimate(sample.payload.to_bytes(), sender=3, n_agents=4, dim=2).step == 1


def test_without_gossip_peers_do_not_relay() -> None:
    """docs/zenoh.md: with gossip off, B's samples do not reach C through A."""
    seed = NetOptions(namespace=NS, listen=(local_endpoint(free_tcp_port()),), gossip=False)
    child = seed.for_child(seed.listen)
    with open_session(seed) as a, open_session(child) as b, open_session(child) as c:
        assert wait_for_peers(a, 2, timeout=5.0)
        key = estimate_key(NS, 3)
        sub = c.declare_subscriber(key, zenoh.handlers.RingChannel(16))
        pub = b.declare_publisher(key)
        assert not wait_for_subscribers(pub, timeout=1.0)
        pub.put(b"lost")
        assert _recv(sub, timeout=0.5) is None
        assert {str(z) for z in b.info.peers_zid()} == {str(a.zid())}


def test_listening_locators_with_adminspace() -> None:
    with open_session(NetOptions(namespace=NS), adminspace=True) as a:
        locators = listening_locators(a)
        assert len(locators) == 1
        assert locators[0].startswith("tcp/127.0.0.1:")
        port = int(locators[0].rsplit(":", 1)[1])
        assert port != 0
        with open_session(NetOptions(namespace=NS, connect=tuple(locators))) as b:
            assert wait_for_peers(b, 1, timeout=5.0)
            assert str(a.zid()) in {str(z) for z in b.info.peers_zid()}


def test_listening_locators_needs_adminspace() -> None:
    with open_session(NetOptions(namespace=NS)) as a:
        start = time.monotonic()
        with pytest.raises(RuntimeError, match="adminspace"):
            listening_locators(a)
        assert time.monotonic() - start < 1.0


def test_port_in_use_fails_to_open() -> None:
    seed = _seed()
    with open_session(seed):
        with pytest.raises(zenoh.ZError):
            open_session(seed).close()


_CHILD = """
import sys
import zenoh
from bus.net import NetOptions, install_sigterm_handler, open_session

install_sigterm_handler()
try:
    with open_session(NetOptions(namespace="test-net")) as session:
        callback_sub = session.declare_subscriber("test-net/cb", lambda sample: None)  # hangs at exit if left open
        queryable = session.declare_queryable("test-net/q", lambda query: None)
        sub = session.declare_subscriber("test-net/ring", zenoh.handlers.RingChannel(4))
        print("ready", flush=True)
        sub.recv()
finally:
    print("closed", flush=True)
"""


def test_sigterm_closes_the_session() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert out.strip() == "closed"


def test_install_sigterm_handler_in_process() -> None:
    previous = signal.getsignal(signal.SIGTERM)
    try:
        install_sigterm_handler(exit_code=7)
        with pytest.raises(SystemExit) as info:
            signal.raise_signal(signal.SIGTERM)
        assert info.value.code == 7
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize("ns", ["formation", "lab/run-1", "a.b_c-d"])
def test_every_key_is_a_valid_zenoh_key_expression(ns: str) -> None:
    builders_i = [
        keys.estimate_key,
        keys.cmd_key,
        keys.status_key,
        keys.pose_key,
        keys.proximity_key,
    ]
    builders_ns = [keys.tick_key, keys.truth_key, keys.schedule_key, keys.faults_key, keys.panel_key,
                   keys.run_key, keys.control_key, keys.all_key,
                   keys.status_pattern]
    tokens = [keys.token_key(ns, state, role) for state in keys.TOKEN_STATES
              for role in (keys.agent_role(17), keys.WORLD_ROLE, keys.ORCHESTRATOR_ROLE)]
    patterns = [keys.token_pattern(ns, state) for state in keys.TOKEN_STATES]
    exprs = [b(ns, 17) for b in builders_i] + [b(ns) for b in builders_ns] + tokens + patterns
    for expr in exprs:
        assert str(zenoh.KeyExpr(expr)) == expr
    assert zenoh.KeyExpr(keys.all_key(ns)).intersects(zenoh.KeyExpr(keys.estimate_key(ns, 1)))
    alive_2 = keys.token_key(ns, "alive", keys.agent_role(2))
    assert zenoh.KeyExpr(keys.token_pattern(ns, "alive")).intersects(zenoh.KeyExpr(alive_2))
    assert not zenoh.KeyExpr(keys.token_pattern(ns, "ready")).intersects(zenoh.KeyExpr(alive_2))
    assert zenoh.KeyExpr(keys.status_pattern(ns)).intersects(zenoh.KeyExpr(keys.status_key(ns, 3)))


def test_closing_turns_a_failed_close_into_one_warning(capsys: pytest.CaptureFixture[str]) -> None:
    class Stuck:
        """A session whose goodbye is never acknowledged (a peer behind a lossy link)."""

        closed = 0

        def close(self) -> None:
            self.closed += 1
            raise zenoh.ZError("close operation timed out!")

    stuck = Stuck()
    with closing(stuck, "robot 2") as got:  # type: ignore[arg-type]
        assert got is stuck
    assert stuck.closed == 1
    assert capsys.readouterr().err == ("robot 2: warning: the Zenoh session did not close cleanly: "
                                       "close operation timed out!\n")
    with open_session(NetOptions()) as real, closing(real, "x"):
        pass  # a real session closes quietly, and closing it twice is harmless
    assert capsys.readouterr().err == ""


def test_listen_port_skips_the_excluded_ports(monkeypatch: pytest.MonkeyPatch) -> None:
    """A port chosen for one child but not yet listened on is still bindable: the caller's exclude set decides."""
    import random as random_mod

    from bus import net as net_mod

    draws = iter([12345, 12345, 23456])
    monkeypatch.setattr(random_mod.SystemRandom, "randrange", lambda self, a, b: next(draws))
    assert net_mod.listen_port() == 12345
    draws = iter([12345, 12345, 23456])
    assert net_mod.listen_port({12345}) == 23456


def test_neighbour_links_give_every_child_its_own_port(tmp_path: Path) -> None:
    """101 random draws below the ephemeral range repeat a port about one time in five: none may repeat."""
    from e2e_helpers import write_scenario

    from formation.runtime.orchestrator import Orchestrator, RunOptions

    n = 100
    ring = {"edges": [[i, i % n + 1] for i in range(1, n + 1)]}
    circle = {"kind": "circle", "radius": 9.6}
    spec = write_scenario(tmp_path / "ring.toml", n_agents=n, topology=ring, formation=circle,
                          initial={"random_box": [[-3.0, -3.0], [3.0, 3.0]]})
    orch = Orchestrator(str(spec), tmp_path / "out", RunOptions(links="neighbours"), NetOptions())
    for _ in range(5):
        nets = orch.child_nets("tcp/127.0.0.1:17447")
        ports = [net.listen[0] for net in nets.values()]
        assert len(ports) == n + 1 and len(set(ports)) == n + 1
        assert "tcp/127.0.0.1:17447" not in ports
