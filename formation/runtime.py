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
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from topology.graph import Graph
from topology.schedule import LinkState, undirected

# A mailbox keeps at most this many messages per source; older ones are dropped
# (ring semantics), so a flood on one key can neither block Zenoh nor evict
# another key's messages.
MAILBOX_DEPTH = 64


def ready_key(ns: str, role: str) -> str:
    return f"{ns}/ready/{role}"


def alive_key(ns: str, role: str) -> str:
    return f"{ns}/alive/{role}"


def done_key(ns: str, role: str) -> str:
    """Token a child declares once it has published its last step."""
    return f"{ns}/done/{role}"


def agent_role(i: int) -> str:
    return f"agent/{i}"


WORLD_ROLE = "world"
ORCHESTRATOR_ROLE = "orchestrator"


@dataclass
class Message:
    source: str
    payload: bytes
    recv_ns: int
    attachment: bytes | None


@dataclass
class Mailbox:
    """Per-source bounded queues filled by Zenoh callbacks that do no work.

    The callback only checks the payload size (no copy when it is too big),
    copies the bytes and appends; decoding and validation happen on the
    process's main thread. Waiters block on one condition variable.
    """

    max_bytes: dict[str, int] = field(default_factory=dict)
    depth: int = MAILBOX_DEPTH
    _queues: dict[str, deque[Message]] = field(default_factory=dict)
    _cond: threading.Condition = field(default_factory=threading.Condition)
    oversize: Counter[str] = field(default_factory=Counter)

    def handler(self, source: str, max_bytes: int) -> Callable[[zenoh.Sample], None]:
        self.max_bytes[source] = max_bytes
        with self._cond:
            self._queues.setdefault(source, deque(maxlen=self.depth))

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if len(sample.payload) > max_bytes:
                with self._cond:
                    self.oversize[source] += 1
                return
            att = sample.attachment
            msg = Message(source, sample.payload.to_bytes(), time.time_ns(),
                          att.to_bytes() if att is not None else None)
            with self._cond:
                self._queues.setdefault(source, deque(maxlen=self.depth)).append(msg)
                self._cond.notify_all()

        return on_sample

    def drain(self) -> list[Message]:
        """Everything received so far, in arrival order per source."""
        with self._cond:
            out = [m for q in self._queues.values() for m in q]
            for q in self._queues.values():
                q.clear()
            out.sort(key=lambda m: m.recv_ns)
            return out

    def take_oversize(self) -> Counter[str]:
        with self._cond:
            out, self.oversize = self.oversize, Counter()
            return out

    def wait(self, timeout: float) -> bool:
        """Block until some message is queued or ``timeout`` [s] passes."""
        with self._cond:
            return self._cond.wait_for(lambda: any(self._queues.values()), timeout=max(timeout, 0.0))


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
