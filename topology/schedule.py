"""Time-varying link state: topology switches, link drop windows and seeded message loss.

Floor 1 (pure): no Zenoh, no clock; times are arguments.

The reference simulator and every robot process decide with the same functions
whether a message crosses a link at a step, so a distributed run reproduces the
simulator's losses exactly.

Rules
-----
- The graph in force at ``t`` is the last one whose ``at <= t`` (the initial one at ``at = 0``).
- A link fault on ``[a, b]`` acts on both directions while ``start <= t < end``.
  ``drop``: nothing crosses. ``loss``: each message ``sender -> receiver`` at step
  ``k`` is lost with probability ``p``, decided by
  :func:`topology.crng.message_lost` from ``(seed, sender, receiver, k)``.
- The link state changes only at switch times and fault edges; between two such
  instants it is constant and carries one ``epoch`` number (0, 1, ...).
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from topology.crng import message_lost
from topology.graph import Graph, GraphError

Link = tuple[int, int]


def undirected(link: Sequence[int]) -> Link:
    a, b = int(link[0]), int(link[1])
    return (a, b) if a < b else (b, a)


@dataclass(frozen=True)
class Switch:
    """The graph in force from time ``at`` [s] on."""

    at: float
    graph: Graph


@dataclass(frozen=True)
class LinkFault:
    """A fault on link ``[a, b]`` (both directions) while ``start <= t < end`` [s]."""

    link: Link
    start: float
    end: float
    kind: Literal["drop", "loss"]
    p: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("drop", "loss"):
            raise ValueError(f"link fault kind must be 'drop' or 'loss'; got {self.kind!r}")
        if not self.end > self.start:
            raise ValueError(f"link fault on {list(self.link)}: end {self.end} must be > start {self.start}")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"link fault on {list(self.link)}: loss p must be in [0, 1]; got {self.p}")

    def active(self, t: float) -> bool:
        return self.start <= t < self.end


@dataclass(frozen=True)
class LinkState:
    """Everything a robot needs to know about its links during one epoch.

    This is what the orchestrator publishes on ``<ns>/topology``.
    """

    epoch: int
    graph: Graph
    dropped: frozenset[Link] = frozenset()
    loss: tuple[tuple[Link, float], ...] = ()

    def loss_p(self, sender: int, receiver: int) -> float:
        key = undirected((sender, receiver))
        p = 0.0
        for link, lp in self.loss:
            if link == key:
                p = 1.0 - (1.0 - p) * (1.0 - lp)
        return p

    def senders(self, receiver: int) -> tuple[int, ...]:
        """Robots whose estimates ``receiver`` subscribes to: its neighbours in the graph."""
        return self.graph.neighbours(receiver)

    def delivered(self, sender: int, receiver: int, step: int, seed: int) -> bool:
        """Whether the message ``sender -> receiver`` of ``step`` crosses the link (1-based ids)."""
        if undirected((sender, receiver)) in self.dropped:
            return False
        p = self.loss_p(sender, receiver)
        return not (p > 0.0 and bool(message_lost(seed, sender, receiver, step, p)))

    def effective_graph(self) -> Graph:
        """The graph whose links can carry messages in this epoch: dropped links (and loss p = 1) removed.

        A lossy link with p < 1 stays: it carries a message at some steps.
        """
        cut = set(self.dropped) | {link for link, _ in self.loss if self.loss_p(*link) >= 1.0}
        return self.graph.without(cut)

    def adjacency(self, step: int, seed: int) -> NDArray[np.float64]:
        """``a_ij = 1`` iff robot i receives robot j's estimate of ``step`` (vectorized :meth:`delivered`)."""
        a = self.graph.adjacency()
        for link in self.dropped:
            a[link[0] - 1, link[1] - 1] = a[link[1] - 1, link[0] - 1] = 0.0
        if self.loss:
            ends = np.array([link for link, _ in self.loss]).T
            recv = np.concatenate([ends[0], ends[1]])
            send = np.concatenate([ends[1], ends[0]])
            p = np.array([self.loss_p(s, r) for s, r in zip(send, recv, strict=True)])
            lost = message_lost(seed, send, recv, step, p)
            a[recv[lost] - 1, send[lost] - 1] = 0.0
        return a


@dataclass(frozen=True)
class Schedule:
    """The whole link-state history of a run."""

    initial: Graph
    switches: tuple[Switch, ...] = ()
    faults: tuple[LinkFault, ...] = ()
    _times: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _states: tuple[LinkState, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.initial.n_agents
        for sw in self.switches:
            if sw.graph.n_agents != n:
                raise GraphError(f"switch at t={sw.at}: graph has {sw.graph.n_agents} robots, not {n}")
        for f in self.faults:
            for v in f.link:
                if not 1 <= v <= n:
                    raise GraphError(f"fault on link {list(f.link)} names robot {v}, which does not "
                                     f"exist (robots are 1..{n})")
        switches = tuple(sorted(self.switches, key=lambda s: s.at))
        object.__setattr__(self, "switches", switches)
        edges = {0.0} | {s.at for s in switches} | {f.start for f in self.faults} | {
            f.end for f in self.faults}
        times = tuple(sorted(t for t in edges if 0.0 <= t < np.inf))
        states = tuple(self._build(epoch, t) for epoch, t in enumerate(times))
        object.__setattr__(self, "_times", times)
        object.__setattr__(self, "_states", states)

    def graphs(self) -> list[tuple[float, Graph]]:
        """``(at, graph)`` of every topology in the schedule, the initial one at 0."""
        return [(0.0, self.initial)] + [(s.at, s.graph) for s in self.switches]

    def graph_at(self, t: float) -> Graph:
        graph = self.initial
        for sw in self.switches:
            if sw.at <= t:
                graph = sw.graph
        return graph

    def _build(self, epoch: int, t: float) -> LinkState:
        active = [f for f in self.faults if f.active(t)]
        return LinkState(
            epoch=epoch,
            graph=self.graph_at(t),
            dropped=frozenset(undirected(f.link) for f in active if f.kind == "drop"),
            loss=tuple((undirected(f.link), f.p) for f in active if f.kind == "loss"),
        )

    @property
    def change_times(self) -> tuple[float, ...]:
        """Start time of every epoch."""
        return self._times

    def windows(self, until: float) -> list[tuple[float, float, LinkState]]:
        """``(start, end, state)`` of every epoch that begins before ``until`` [s], its end clipped to it."""
        starts = [t for t in self._times if t < until] or [0.0]
        ends = [*starts[1:], until]
        return [(a, b, self.state_at(a)) for a, b in zip(starts, ends, strict=True)]

    def state_at(self, t: float) -> LinkState:
        """The link state in force at ``t`` (epoch 0 before the first change)."""
        return self._states[max(bisect.bisect_right(self._times, t) - 1, 0)]

    @classmethod
    def static(cls, graph: Graph) -> Schedule:
        return cls(graph)


def fault_links(faults: Iterable[LinkFault]) -> set[Link]:
    return {undirected(f.link) for f in faults}
