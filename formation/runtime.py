"""Pieces shared by the runtime's processes (robot, world, orchestrator): Zenoh adapters only.

Start-up handshake
------------------
Peers do not relay (ZENOH.md), so before a run starts every pair that talks
must hold a direct link and know each other's subscriptions. Every process
declares its subscribers first, then its *alive* token ``<ns>/alive/<role>``;
it then waits until it sees the alive tokens of every process it talks to
(seeing a token means a direct link exists and the declarations made before it
have arrived), and only then declares its *ready* token ``<ns>/ready/<role>``.
The orchestrator starts the run when every ready token is there.
"""

from __future__ import annotations

import os
import resource
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import click
import zenoh

from formation.scenario import Scenario, ScenarioError, load
from topology.graph import Graph
from topology.keys import token_key
from topology.schedule import LinkState, undirected

# A mailbox keeps at most this many messages per source; older ones are dropped
# (ring semantics), so a flood on one key can neither block Zenoh nor evict
# another key's messages.
MAILBOX_DEPTH = 64


def alive_key(ns: str, role: str) -> str:
    """Token of a process whose subscribers are declared (role: ``agent/<i>``, ``world``, ...)."""
    return token_key(ns, "alive", role)


def ready_key(ns: str, role: str) -> str:
    """Token of a process that sees every peer it talks to."""
    return token_key(ns, "ready", role)


def done_key(ns: str, role: str) -> str:
    """Token a child declares once it has published its last step."""
    return token_key(ns, "done", role)


class StopRun(Exception):
    """A child process was told to stop, or its parent is gone."""


def child_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """The CLI options every child process (robot, world) shares, besides the Zenoh ones."""
    options = [
        click.argument("scenario", required=False, default="paper"),
        click.option("--clock", type=click.Choice(["sim", "real"]), default="sim", show_default=True),
        click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
                     help="Robot model (overrides the scenario's [world] robot and its defaults)."),
        click.option("--step-timeout", type=float, default=2.0, show_default=True,
                     help="Lockstep: longest wait for a message of the current step [s]."),
        click.option("--startup-timeout", type=float, default=30.0, show_default=True),
        click.option("--parent-pid", type=int, default=None, hidden=True),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def load_child_scenario(spec: str, robot: str | None) -> Scenario:
    """A child's scenario, with the CLI's robot override; errors become click errors."""
    try:
        return load(spec).with_robot(robot)
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from exc


def run_child(label: str, about: str, net: Any, make_node: Callable[[zenoh.Session], Any]) -> int:
    """A child process's life: log a first line, open the session, run the node, always close.

    ``make_node(session)`` returns an object with ``run()``, ``report() -> str``
    and ``close()``; a :class:`StopRun` is a normal end. The first line means a
    crash report always has a log tail, the last one gives counters and CPU.
    """
    from formation.net import open_session

    print(f"{label}: pid {os.getpid()}, {about}, namespace {net.namespace}", file=sys.stderr, flush=True)
    with open_session(net) as session:
        node = make_node(session)
        try:
            node.run()
        except StopRun as exc:
            print(f"{label}: {exc}", file=sys.stderr)
        finally:
            print(f"{label}: {node.report()}; {cpu_report()}", file=sys.stderr)
            node.close()
    return 0


def undeclare_all(*entities: Any) -> None:
    """Undeclare subscribers, queryables and tokens, skipping the ones never declared (None)."""
    for entity in entities:
        if entity is not None:
            entity.undeclare()


@dataclass
class Message:
    source: str
    payload: bytes
    recv_ns: int
    attachment: bytes | None


class Mailbox:
    """Per-source bounded queues filled by Zenoh callbacks that do no work.

    The callback only checks the payload size (no copy when it is too big),
    copies the bytes and appends to a ``deque`` (thread-safe, no lock); decoding
    and validation happen on the process's main thread.

    Waking the main thread costs more than the rest of a lockstep step (a GIL
    hand-off each time), so :meth:`wait` takes the numbers of messages still
    needed per source and the callbacks wake the waiter only once they are all
    queued (or at once for an ``urgent`` source such as ``control``). Queues only
    grow while the waiter sleeps, so a message that lands while it arms is
    never missed; a wake-up too early is harmless, the waiter checks again.
    """

    def __init__(self, depth: int = MAILBOX_DEPTH, urgent: Iterable[str] = ("control",)) -> None:
        self.depth = depth
        self.urgent = frozenset(urgent)
        self._queues: dict[str, deque[Message]] = {}
        self._ready: Callable[[], bool] | None = None
        self._event = threading.Event()
        self.oversize: Counter[str] = Counter()

    def _queue(self, source: str) -> deque[Message]:
        return self._queues.setdefault(source, deque(maxlen=self.depth))

    def handler(self, source: str, max_bytes: int) -> Callable[[zenoh.Sample], None]:
        q = self._queue(source)
        urgent = source in self.urgent

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if len(sample.payload) > max_bytes:
                self.oversize[source] += 1
                return
            att = sample.attachment
            q.append(Message(source, sample.payload.to_bytes(), time.time_ns(),
                             att.to_bytes() if att is not None else None))
            ready = self._ready
            if urgent or (ready is not None and ready()):
                self._event.set()

        return on_sample

    def drain(self) -> list[Message]:
        """Everything received so far, in arrival order."""
        out: list[Message] = []
        for q in list(self._queues.values()):
            while q:
                out.append(q.popleft())
        if len(out) > 1:
            out.sort(key=lambda m: m.recv_ns)
        return out

    def take_oversize(self) -> Counter[str]:
        out, self.oversize = self.oversize, Counter()
        return out

    def wait(self, timeout: float, wanted: dict[str, int] | None = None) -> bool:
        """Block until ``wanted`` messages are queued, or ``timeout`` [s] passes.

        ``wanted`` maps a source to the number of messages needed from it; None
        means any one message. Returns whether that many are queued.
        """
        if wanted:
            queues = [(self._queue(src), n) for src, n in wanted.items()]

            def ready() -> bool:
                return all(len(q) >= n for q, n in queues)
        else:
            queues_all = self._queues

            def ready() -> bool:
                return any(queues_all.values())

        self._event.clear()
        self._ready = ready
        try:
            if ready():
                return True
            self._event.wait(max(timeout, 0.0))
            return ready()
        finally:
            self._ready = None


class TokenWatch:
    """The set of liveliness tokens currently alive under a pattern (history included)."""

    def __init__(self, session: zenoh.Session, pattern: str) -> None:
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.left: list[str] = []
        self._sub = session.liveliness().declare_subscriber(pattern, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
            else:
                self.alive.discard(key)
                self.left.append(key)
            self._cond.notify_all()

    def wait_for(self, keys: Iterable[str], timeout: float,
                 abort: Callable[[], bool] | None = None) -> set[str]:
        """Wait until every key is alive; returns the missing ones (empty on success)."""
        want = set(keys)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = want - self.alive
                remaining = deadline - time.monotonic()
                if not missing or remaining <= 0 or (abort is not None and abort()):
                    return missing
                self._cond.wait(min(remaining, 0.2))

    def close(self) -> None:
        self._sub.undeclare()


def link_state_from_message(msg: dict[str, Any], n_agents: int) -> LinkState:
    """A decoded ``topology`` message as a :class:`~topology.schedule.LinkState`."""
    graph = Graph.from_edges(n_agents, msg["edges"], msg["directed"])
    return LinkState(
        epoch=msg["epoch"], graph=graph,
        dropped=frozenset(undirected(link) for link in msg["dropped"]),
        loss=tuple((undirected((a, b)), float(p)) for a, b, p in msg["loss"]),
    )


def link_state_fields(state: LinkState) -> dict[str, Any]:
    """Keyword arguments of :func:`topology.wire.encode_topology` for ``state`` (plus ``t``)."""
    return {
        "epoch": state.epoch,
        "directed": state.graph.directed,
        "edges": [list(e) for e in state.graph.edges],
        "dropped": [list(link) for link in sorted(state.dropped)],
        "loss": [[a, b, p] for (a, b), p in state.loss],
    }


@dataclass
class LinkStateBook:
    """Every link state a robot was told about, with the time each took effect.

    Lockstep selects the state in force at ``t_k`` exactly as
    :meth:`topology.schedule.Schedule.state_at` does (the last whose start is
    ``<= t_k``); real time uses the newest epoch received.
    """

    states: dict[int, tuple[float, LinkState]] = field(default_factory=dict)

    def add(self, t: float, state: LinkState) -> None:
        self.states[state.epoch] = (t, state)

    def at_time(self, t: float) -> LinkState | None:
        best = None
        for start, state in self.states.values():
            if start <= t and (best is None or state.epoch > best.epoch):
                best = state
        return best

    def latest(self) -> LinkState | None:
        return self.states[max(self.states)][1] if self.states else None


class ParentWatch:
    """Notices when the process that spawned us is gone (so a SIGKILLed orchestrator leaves no orphans)."""

    def __init__(self, parent_pid: int | None) -> None:
        self.parent_pid = parent_pid

    def gone(self) -> bool:
        return self.parent_pid is not None and os.getppid() != self.parent_pid


def cpu_report() -> str:
    """This process's CPU time and peak RSS, for the end of its log."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return (f"cpu user {ru.ru_utime:.2f} s, sys {ru.ru_stime:.2f} s (main thread {time.thread_time():.2f} s), "
            f"max rss {ru.ru_maxrss / 1024:.1f} MiB")


class StepBuffer:
    """Values by step, kept in a window around the owner's own step.

    A step more than ``ahead`` past the owner's is refused (a real peer is never
    that far ahead; a forged one must not push real data out), and pruning is
    relative to the owner's step, never to what arrived.
    """

    def __init__(self, ahead: int, keep: int = 2) -> None:
        self.ahead, self.keep = ahead, keep
        self.items: dict[int, Any] = {}

    def put(self, step: int, value: Any, current: int) -> bool:
        """Store ``value`` for ``step``; False (nothing stored) if it is too far ahead."""
        if step > current + self.ahead:
            return False
        self.items[step] = value
        if len(self.items) > self.ahead + self.keep + 1:
            for old in [s for s in self.items if s < current - self.keep]:
                del self.items[old]
        return True

    def __contains__(self, step: int) -> bool:
        return step in self.items

    def __getitem__(self, step: int) -> Any:
        return self.items[step]

    def __bool__(self) -> bool:
        return bool(self.items)

    def latest(self) -> Any:
        return self.items[max(self.items)]

    def latest_step(self) -> int:
        return max(self.items)
