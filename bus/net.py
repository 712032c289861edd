"""The one Zenoh helper shared by every process: agent, world, orchestrator, panel.

Floor 3 (plumbing): Zenoh session options and the command-line flags for them.

Every program gets the same flags from :func:`zenoh_options`, turns them into a
:class:`NetOptions`, and opens its session with :func:`open_session`::

    @click.command()
    @zenoh_options
    @click.option("--id", "robot_id", type=int, required=True)
    def cli(robot_id: int, **net_kwargs: object) -> None:
        install_sigterm_handler()
        main(robot_id, NetOptions.from_click(net_kwargs))

    def main(robot_id: int, net: NetOptions) -> None:
        with open_session(net) as session:
            ...

The session is a context manager: leaving the ``with`` block closes it, which
is what keeps a process with callback subscribers or queryables from hanging at
interpreter exit (``docs/zenoh.md``); :func:`install_sigterm_handler` makes
SIGTERM leave the block too.

Topology of the Zenoh network. Peers do not relay each other's data: two peers
exchange samples only if they hold a direct connection. With gossip scouting (on
by default) it is enough that every process connects to one known endpoint,
e.g. the orchestrator's: the peers learn each other's locators from it and
connect pairwise (a full mesh; checked with listeners on port 0, see
``tests/test_net.py``). With ``gossip=False`` every pair that must talk needs an
explicit ``--connect``.

Listening locators of a session opened on port 0. ``session.info`` has no
listener list in zenoh-python 1.10 (only ``zid``, ``peers_zid``,
``routers_zid``, ``transports``, ``links``; a link's ``src`` shows the local
locator only once a peer is connected). The session's admin space does have
it: ``@/<zid>/peer`` replies ``{"locators": ["tcp/127.0.0.1:PORT"], ...}``, but
only when ``adminspace/enabled`` is true, which is off by default. So
:func:`listening_locators` works on sessions opened with ``adminspace=True``
(a local query, ~0.3 ms). The admin space is then readable by every peer
(zid, locators, sessions), hence off unless asked for. Without it, pick a port
with :func:`free_tcp_port` and listen on :func:`local_endpoint` ``(port)``
(racy in principle: another process can take the port in between).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import random
import signal
import socket
import sys
import threading
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal, TypeVar

import click
import zenoh

from bus.keys import adminspace_pattern, validate_namespace
from bus.security import SecurityError, TlsIdentity

__all__ = [
    "DEFAULT_LISTEN",
    "LEASE_MS",
    "MESH_MAX_ROBOTS",
    "NET_OPTION_NAMES",
    "NetOptions",
    "closing",
    "free_tcp_port",
    "install_sigterm_handler",
    "listening_locators",
    "local_endpoint",
    "make_config",
    "open_session",
    "resolve_links",
    "wait_for_peers",
    "wait_for_subscribers",
    "zenoh_options",
]

#: Listen endpoints when neither a flag nor the config file gives any: loopback
#: only, ephemeral port. (Zenoh's own peer default is ``tcp/[::]:0``, every
#: interface.)
DEFAULT_LISTEN: Final = ("tcp/127.0.0.1:0",)

#: Session lease [ms] unless the config file sets one: a peer silent this long is
#: dropped, its liveliness tokens with it. Zenoh sends keep-alives every lease / 4
#: (``transport/link/tx/keep_alive``, default 4), so a peer that stops (a killed
#: host, a partition) is noticed within 1.5-2 s; Zenoh's default is 10 s.
LEASE_MS: Final = 2000

#: ``formation run --links auto`` (the default) links the processes as a ``mesh`` up to this many robots and
#: ``neighbours`` above. In a mesh every one of the N + 2 processes holds a link to every other (gossip dials
#: them); while N + 1 interpreters start on few cores, links whose keep-alives came later than the lease (2 s,
#: :data:`LEASE_MS`) were closed (thousands of them in a ring of 100), gossip had not dialled the lost pairs
#: again 30 s later, and robots gave up waiting for a neighbour's alive token. A 10 s lease let a mesh of 60
#: start (once) but not one of 100. Measured on 2 cores (``docs/performance.md``, 2026-12-24, third
#: session): rings of 50 started, 60, 70 and 100 did not; the margin covers a busier or slower machine. The
#: choice depends on N only, not on the machine, so a scenario links the same way everywhere.
MESH_MAX_ROBOTS = 40

#: Keyword names :func:`zenoh_options` adds to a click command.
NET_OPTION_NAMES: Final = ("namespace", "listen", "connect", "zenoh_config", "gossip", "secure")

F = TypeVar("F", bound=Callable[..., Any])


def resolve_links(links: Literal["auto", "mesh", "neighbours"], n_agents: int) -> Literal["mesh", "neighbours"]:
    """``--links``: ``auto`` is ``mesh`` up to :data:`MESH_MAX_ROBOTS` robots, ``neighbours`` above; the other two
    are taken as they are."""
    if links == "auto":
        return "mesh" if n_agents <= MESH_MAX_ROBOTS else "neighbours"
    return links


def _endpoints(name: str, values: Iterable[str]) -> tuple[str, ...]:
    if isinstance(values, str):
        raise ValueError(f"{name} must be a sequence of endpoints, not a single str {values!r}")
    out = tuple(values)
    for endpoint in out:
        if not isinstance(endpoint, str) or "/" not in endpoint or endpoint != endpoint.strip():
            raise ValueError(f"{name}: {endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
    return out


@dataclass(frozen=True)
class NetOptions:
    """Network settings of one process.

    Parameters
    ----------
    namespace : str
        Prefix of every key (:mod:`bus.keys`); validated.
    listen : tuple of str
        Endpoints to listen on; empty means :data:`DEFAULT_LISTEN` unless the
        config file sets ``listen/endpoints``.
    connect : tuple of str
        Endpoints to connect to (an unreachable one is retried in the
        background; ``open()`` does not fail).
    config_file : str or None
        Zenoh JSON5 config loaded first; the fields above override it.
    gossip : bool
        ``False`` forces ``scouting/gossip/enabled: false``; ``True`` leaves
        Zenoh's default (on) or the config file's choice.
    secure : str or None
        A ``formation certs`` directory: TLS links only, mutual TLS with this
        process's identity, its own access-control list (:mod:`bus.security`).
        Every endpoint must then be ``tls/...``.

    Raises
    ------
    ValueError
        On a bad namespace or endpoint.
    """

    namespace: str = "formation"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    gossip: bool = True
    secure: str | None = None

    def __post_init__(self) -> None:
        validate_namespace(self.namespace)
        # Lists are accepted and frozen into tuples so the options stay hashable.
        object.__setattr__(self, "listen", _endpoints("listen", self.listen))
        object.__setattr__(self, "connect", _endpoints("connect", self.connect))
        if self.config_file is not None:
            object.__setattr__(self, "config_file", os.fspath(self.config_file))
        if type(self.gossip) is not bool:
            raise ValueError(f"gossip must be a bool, got {self.gossip!r}")
        if self.secure is not None:
            object.__setattr__(self, "secure", os.fspath(self.secure))
            for name in ("listen", "connect"):
                for endpoint in getattr(self, name):
                    if not endpoint.startswith("tls/"):
                        raise ValueError(f"{name} {endpoint!r}: a secure run (--secure) takes tls/ endpoints only, "
                                         f"e.g. tls/{endpoint.split('/', 1)[-1]}")

    @property
    def scheme(self) -> str:
        """``"tls"`` in a secure run, else ``"tcp"``: the protocol of every endpoint."""
        return "tls" if self.secure is not None else "tcp"

    @classmethod
    def from_click(cls, kwargs: Mapping[str, Any]) -> NetOptions:
        """Build from the keyword arguments a :func:`zenoh_options` command receives.

        Only the keys in :data:`NET_OPTION_NAMES` are read; the command's own
        arguments may be in `kwargs` too. Options that disagree raise
        :class:`click.UsageError` (one line, exit code 2).
        """
        missing = [name for name in NET_OPTION_NAMES if name not in kwargs]
        if missing:
            raise KeyError(f"not a zenoh_options command, missing {missing}")
        try:
            return cls(
                namespace=kwargs["namespace"],
                listen=tuple(kwargs["listen"]),
                connect=tuple(kwargs["connect"]),
                config_file=kwargs["zenoh_config"],
                gossip=kwargs["gossip"],
                secure=kwargs["secure"],
            )
        except ValueError as exc:  # options that disagree (a tcp/ endpoint in a secure run): a usage error
            raise click.UsageError(str(exc)) from None

    def to_args(self) -> list[str]:
        """Command-line flags that rebuild these options in a child process.

        The config path is made absolute so the child may run elsewhere. The
        listen endpoints are copied as they are: a child must not listen on its
        parent's fixed port, see :meth:`for_child`.
        """
        args = ["--namespace", self.namespace]
        for endpoint in self.listen:
            args += ["--listen", endpoint]
        for endpoint in self.connect:
            args += ["--connect", endpoint]
        if self.config_file is not None:
            args += ["--zenoh-config", os.path.abspath(self.config_file)]
        if not self.gossip:
            args.append("--no-gossip")
        if self.secure is not None:
            args += ["--secure", os.path.abspath(self.secure)]
        return args

    def for_child(self, connect: Iterable[str]) -> NetOptions:
        """Same namespace, config file, gossip and security; default listen; connect to `connect`."""
        return replace(self, listen=(), connect=tuple(connect))


def _check_namespace(_ctx: click.Context, _param: click.Parameter, value: str) -> str:
    try:
        return validate_namespace(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def _check_endpoints(_ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple[str, ...]:
    try:
        return _endpoints(param.name or "endpoint", value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def zenoh_options(func: F) -> F:
    """Click decorator adding the shared Zenoh flags to a command.

    Adds ``--namespace``, ``--listen`` (repeatable), ``--connect``
    (repeatable), ``--zenoh-config PATH``, ``--gossip/--no-gossip`` and
    ``--secure DIR``, passed
    to the command as the keywords :data:`NET_OPTION_NAMES`; turn them into
    :class:`NetOptions` with :meth:`NetOptions.from_click`.
    """
    options = [
        click.option(
            "--namespace",
            default=NetOptions.namespace,
            show_default=True,
            callback=_check_namespace,
            help="Prefix of every Zenoh key of this run.",
        ),
        click.option(
            "--listen",
            multiple=True,
            metavar="ENDPOINT",
            callback=_check_endpoints,
            help=f"Endpoint to listen on (repeatable). Default {DEFAULT_LISTEN[0]} (tls/ with --secure).",
        ),
        click.option(
            "--connect",
            multiple=True,
            metavar="ENDPOINT",
            callback=_check_endpoints,
            help="Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable).",
        ),
        click.option(
            "--zenoh-config",
            type=click.Path(exists=True, dir_okay=False),
            default=None,
            help="Zenoh JSON5 config file, loaded first; the flags above override it.",
        ),
        click.option(
            "--gossip/--no-gossip",
            default=True,
            show_default=True,
            help="Gossip scouting: peers sharing one known endpoint connect to each other.",
        ),
        click.option(
            "--secure",
            type=click.Path(exists=True, file_okay=False),
            default=None,
            metavar="DIR",
            help="Secure mode: mutual TLS with this process's identity from DIR (`formation certs`) and its "
                 "own access-control list; endpoints are tls/HOST:PORT.",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _insert(conf: zenoh.Config, key: str, value: object) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh config {key} = {value!r} refused: {exc}") from None


def make_config(opts: NetOptions, *, adminspace: bool = False, identity: str | None = None,
                access: Mapping[str, Any] | None = None) -> zenoh.Config:
    """Build the Zenoh config of a process.

    Order: the config file (if any), then the keys the file leaves at Zenoh's
    default are set: ``mode: "peer"``, ``scouting/multicast/enabled: false``,
    ``listen/endpoints`` :data:`DEFAULT_LISTEN`; then explicit options override
    the file: ``listen``, ``connect``, ``gossip=False``. The lease is
    :data:`LEASE_MS` unless the file sets it. With ``opts.secure``: TLS links
    only, this identity's certificate and key for both ends, mutual TLS, and
    ``access`` as the ``access_control`` section (:mod:`bus.security`).

    Parameters
    ----------
    opts : NetOptions
        The process's options.
    adminspace : bool
        Enable the read-only admin space, needed by :func:`listening_locators`.
    identity : str or None
        The process's identity in ``opts.secure`` (required there).
    access : mapping or None
        Its access-control list (secure mode; None: no list, e.g. a bootstrap).

    Returns
    -------
    zenoh.Config

    Raises
    ------
    ValueError
        If the config file cannot be read or Zenoh refuses a value.
    """
    defaults = zenoh.Config()
    if opts.config_file is not None:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except zenoh.ZError as exc:
            raise ValueError(f"cannot load Zenoh config {opts.config_file!r}: {exc}") from None
    else:
        conf = zenoh.Config()

    def unset(key: str) -> bool:
        return conf.get_json(key) == defaults.get_json(key)

    if unset("mode"):
        _insert(conf, "mode", "peer")
    if unset("scouting/multicast/enabled"):
        _insert(conf, "scouting/multicast/enabled", False)
    if unset("transport/link/tx/lease"):
        # A vanished peer (a killed host, a cut network) is noticed in 1-2 s, not Zenoh's default 10 s.
        _insert(conf, "transport/link/tx/lease", LEASE_MS)
    if opts.listen:
        _insert(conf, "listen/endpoints", list(opts.listen))
    elif unset("listen/endpoints"):
        _insert(conf, "listen/endpoints", [local_endpoint(0, opts.scheme)])
    if opts.connect:
        _insert(conf, "connect/endpoints", list(opts.connect))
    if not opts.gossip:
        _insert(conf, "scouting/gossip/enabled", False)
    if adminspace:
        _insert(conf, "adminspace/enabled", True)
    if opts.secure is not None:
        if identity is None:
            raise ValueError("a secure session needs the process's identity")
        try:
            tls = TlsIdentity(Path(opts.secure), identity).tls()
        except SecurityError as exc:
            raise ValueError(str(exc)) from None
        _insert(conf, "transport/link/protocols", ["tls"])  # no plain-TCP locator is tried, even from gossip
        _insert(conf, "transport/link/tls", tls)
        if access is not None:
            _insert(conf, "access_control", dict(access))
    return conf


def open_session(opts: NetOptions, *, adminspace: bool = False, identity: str | None = None,
                 access: Mapping[str, Any] | None = None) -> zenoh.Session:
    """Open a Zenoh session; use it as ``with open_session(opts) as session:``.

    Parameters
    ----------
    opts : NetOptions
        See :func:`make_config`.
    adminspace, identity, access
        See :func:`make_config`.

    Returns
    -------
    zenoh.Session
        A context manager that closes the session on exit.

    Raises
    ------
    ValueError
        From :func:`make_config`.
    zenoh.ZError
        If Zenoh cannot open, e.g. the listen port is taken.
    """
    return zenoh.open(make_config(opts, adminspace=adminspace, identity=identity, access=access))


@contextlib.contextmanager
def closing(session: zenoh.Session, label: str) -> Iterator[zenoh.Session]:
    """``with closing(session, label):`` yields the session and closes it on exit.

    Unlike ``with session:``, a close that fails (it times out when a peer sits
    behind a lossy link and the goodbye is not acknowledged) is one warning
    line on stderr naming ``label``, not an exception: the work is done by then.
    """
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            print(f"{label}: warning: the Zenoh session did not close cleanly: {exc}", file=sys.stderr)


def listening_locators(session: zenoh.Session, *, timeout: float = 1.0) -> list[str]:
    """Locators the session listens on, e.g. ``["tcp/127.0.0.1:40123"]``.

    Reads the session's own admin space (``@/<zid>/<whatami>``), so the session
    must have been opened with ``adminspace=True`` (or a config file enabling
    ``adminspace``); see the module docstring.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    timeout : float
        Query timeout [s]; the reply is local and takes well under 1 ms.

    Returns
    -------
    list of str

    Raises
    ------
    RuntimeError
        If the admin space gave no answer (not enabled).
    """
    zid = str(session.zid())
    for reply in session.get(adminspace_pattern(zid), timeout=timeout):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
        except (ValueError, UnicodeDecodeError):
            continue  # e.g. the linkstate graph, which is not JSON
        if isinstance(info, dict) and info.get("zid") == zid and "locators" in info:
            return [str(loc) for loc in info["locators"]]
    raise RuntimeError("no admin-space reply: open the session with adminspace=True")


def wait_for_peers(session: zenoh.Session, count: int, *, timeout: float) -> bool:
    """Block until the session has at least `count` peer transports open.

    Event-driven (a transport events listener with history), no polling.

    Returns
    -------
    bool
        ``True`` if reached within `timeout` seconds.
    """
    lock = threading.Condition()
    peers: set[str] = set()

    def on_event(event: Any) -> None:
        with lock:
            zid = str(event.transport.zid)
            if event.kind == zenoh.SampleKind.PUT:
                peers.add(zid)
            else:
                peers.discard(zid)
            lock.notify_all()

    with session.info.declare_transport_events_listener(on_event, history=True):
        with lock:
            return lock.wait_for(lambda: len(peers) >= count, timeout=timeout)


def wait_for_subscribers(publisher: zenoh.Publisher, *, timeout: float) -> bool:
    """Block until at least one subscriber matches `publisher`'s key.

    Useful before a first ``put`` that must not be lost (Zenoh drops samples
    nobody subscribes to yet).

    Returns
    -------
    bool
        ``True`` if matched within `timeout` seconds.
    """
    matched = threading.Event()

    def on_status(status: Any) -> None:
        if status.matching:
            matched.set()

    with publisher.declare_matching_listener(on_status):
        # zenoh's stub types matching_status as bool; it is a MatchingStatus (zenoh-python 1.x)
        if publisher.matching_status.matching:  # type: ignore[attr-defined]
            return True
        return matched.wait(timeout)


def _raise_system_exit(code: int, _signum: int, _frame: FrameType | None) -> None:
    raise SystemExit(code)


def install_sigterm_handler(exit_code: int = 128 + signal.SIGTERM) -> None:
    """Turn SIGTERM into ``SystemExit(exit_code)``.

    Without it SIGTERM kills the interpreter without unwinding, so ``with``
    blocks never close the Zenoh session; with it they do. Blocking Zenoh calls
    such as ``RingChannel.recv()`` are interrupted (checked). Call once from the
    main thread.

    Parameters
    ----------
    exit_code : int
        Default 143, the shell's code for "terminated by SIGTERM", so a parent
        can tell a requested stop from a run that finished (0).
    """
    signal.signal(signal.SIGTERM, functools.partial(_raise_system_exit, exit_code))


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago.

    Bind port 0, read the port the kernel chose, close. Another process may take
    it before you listen on it; prefer :func:`listening_locators` when possible.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def listen_port(exclude: Collection[int] = ()) -> int:
    """A free TCP port on 127.0.0.1 *below* the kernel's ephemeral range, not in ``exclude``.

    Ports chosen ahead of time for many processes (``formation run --links
    neighbours``) must not come from the ephemeral range: an outgoing
    connection made meanwhile may take one as its source port before its
    process listens on it (seen with 52 processes). Random in
    [10000, ephemeral low) and checked to be bindable; still racy against other
    programs choosing the same way. A caller choosing ports for several
    processes passes the ones it already chose as ``exclude``: a port chosen
    but not yet listened on is still bindable, and 101 random draws from this
    range repeat one about one time in five.
    """
    low = 32768
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            low = int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        pass
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(10000, max(low, 10001))
        if port in exclude:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    return free_tcp_port()


def local_endpoint(port: int, scheme: str = "tcp") -> str:
    """Zenoh endpoint ``tcp/127.0.0.1:<port>`` (``tls/...`` with ``scheme="tls"``)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an int in 0..65535, got {port!r}")
    return f"{scheme}/127.0.0.1:{port}"
