"""Time-varying link state: topology switches, link faults (drop, loss, delay) and robot crashes.

Floor 1 (pure): no Zenoh, no clock; times are arguments.

The reference simulator and every robot process decide with the same functions
whether a message crosses a link at a step and which step's estimate it
carries, so a distributed run reproduces the simulator's losses exactly.

Rules
-----
- The graph in force at ``t`` is the last one whose ``at <= t`` (the initial one at ``at = 0``).
- A link fault on ``[a, b]`` acts while ``start <= t < end``. ``drop``: nothing
  crosses, both directions. ``loss``: each message ``sender -> receiver`` at
  step ``k`` is lost with probability ``p``, both directions, decided by
  :func:`topology.crng.message_lost` from ``(seed, sender, receiver, k)``.
  ``delay``: the estimate that crosses at step ``k`` is the one its sender
  published at step ``k - m`` (``m`` = ``steps``); nothing crosses if
  ``k - m < 0`` or the sender was down at step ``k - m``. On an undirected
  graph it acts on both directions, on a directed one on ``a -> b`` only. Drop
  and loss on the same link still decide whether anything crosses at step k;
  of two delays on one direction the longer one holds.
  ``burst``: bursty loss, both directions, each with its own two-state
  Gilbert-Elliott chain (:func:`burst_lost`): good and bad, a transition at
  every step (good to bad with ``p_good_to_bad``, bad to good with
  ``p_bad_to_good``), a message lost with ``loss_good`` or ``loss_bad`` by the
  state of its step. The chain of a link direction runs from step 0 on the
  counter-based numbers of ``(seed, sender, receiver, step)``, whatever the
  window, so it is the same in every process; while the fault is in force its
  state decides the loss.
  ``jitter``: real time only, a per-message extra delay on both directions,
  uniform in ``[0, max_ms]`` from ``(seed, sender, receiver, step)``: the
  receiver takes an estimate only that long after it arrived. In lockstep and
  in the simulator it changes nothing.
- A crash of robot ``i`` holds while ``at <= t < restart``: robot i sends and
  receives nothing (every link of i, both directions, carries nothing). At the
  restart step (the first ``t_k >= restart``) it comes back, warm or cold
  (:meth:`Schedule.restarts`).
- The link state changes only at switch times, fault edges and crash edges;
  between two such instants it is constant and carries one ``epoch`` number
  (0, 1, ...).
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from topology.crng import STREAM_BURST_LOSS, STREAM_BURST_STATE, STREAM_JITTER, message_lost, uniform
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


LINK_FAULT_KINDS = ("drop", "loss", "delay", "burst", "jitter")


@dataclass(frozen=True)
class LinkFault:
    """A fault on link ``[a, b]`` while ``start <= t < end`` [s] (module docstring: rules).

    ``p`` is the loss probability (``loss``), ``steps`` the delay m >= 1 (``delay``),
    ``burst`` the chain ``(p_good_to_bad, p_bad_to_good, loss_good, loss_bad)``
    (``burst``), ``max_ms`` the largest extra delay [ms] (``jitter``).
    """

    link: Link
    start: float
    end: float
    kind: Literal["drop", "loss", "delay", "burst", "jitter"]
    p: float = 1.0
    steps: int = 0
    burst: tuple[float, float, float, float] = ()  # type: ignore[assignment]
    max_ms: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in LINK_FAULT_KINDS:
            raise ValueError(f"link fault kind must be one of {', '.join(LINK_FAULT_KINDS)}; got {self.kind!r}")
        if not self.end > self.start:
            raise ValueError(f"link fault on {list(self.link)}: end {self.end} must be > start {self.start}")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"link fault on {list(self.link)}: loss p must be in [0, 1]; got {self.p}")
        if self.kind == "delay" and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                     or self.steps < 1):
            raise ValueError(f"delay on link {list(self.link)}: steps must be an integer >= 1; got {self.steps!r}")
        if self.kind == "burst" and (len(self.burst) != 4 or not all(0.0 <= v <= 1.0 for v in self.burst)):
            raise ValueError(f"burst on link {list(self.link)}: p_good_to_bad, p_bad_to_good, loss_good and "
                             f"loss_bad must be in [0, 1]; got {self.burst!r}")
        if self.kind == "jitter" and not (math.isfinite(self.max_ms) and self.max_ms > 0):
            raise ValueError(f"jitter on link {list(self.link)}: max_ms must be > 0; got {self.max_ms!r}")

    def active(self, t: float) -> bool:
        return self.start <= t < self.end


@dataclass(frozen=True)
class Crash:
    """Robot ``agent`` is down while ``at <= t < restart`` [s]; then it restarts, warm or cold.

    ``restart = inf``: it stays down. Warm: it takes the estimate of a robot it
    receives from; cold: the scenario's initial rule (:meth:`Schedule.restarts`).
    """

    agent: int
    at: float
    restart: float = float("inf")
    warm: bool = True

    def __post_init__(self) -> None:
        if not self.restart > self.at:
            raise ValueError(f"crash of robot {self.agent}: restart {self.restart} must be > at {self.at}")

    def down(self, t: float) -> bool:
        return self.at <= t < self.restart


@dataclass(frozen=True)
class LinkState:
    """Everything a robot needs to know about its links during one epoch.

    ``delays`` holds ``((sender, receiver), m)`` per delayed direction;
    ``down`` the robots that are crashed.
    """

    epoch: int
    graph: Graph
    dropped: frozenset[Link] = frozenset()
    loss: tuple[tuple[Link, float], ...] = ()
    delays: tuple[tuple[Link, int], ...] = ()
    down: frozenset[int] = frozenset()
    bursts: tuple[tuple[Link, tuple[float, float, float, float]], ...] = ()
    jitter: tuple[tuple[Link, float], ...] = ()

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

    def delay(self, sender: int, receiver: int) -> int:
        """Steps by which the estimates ``sender -> receiver`` are delayed (0: none)."""
        return max((m for link, m in self.delays if link == (sender, receiver)), default=0)

    def delivered(self, sender: int, receiver: int, step: int, seed: int) -> bool:
        """Whether anything crosses the link ``sender -> receiver`` at ``step`` (1-based ids).

        Down robots, drop and loss decide it; a delay changes which estimate
        crosses, not whether (:meth:`Schedule.crossing`).
        """
        if sender in self.down or receiver in self.down or undirected((sender, receiver)) in self.dropped:
            return False
        p = self.loss_p(sender, receiver)
        if p > 0.0 and bool(message_lost(seed, sender, receiver, step, p)):
            return False
        if self.bursts:
            key = undirected((sender, receiver))
            return not any(link == key and burst_lost(seed, chain, sender, receiver, step)
                           for link, chain in self.bursts)
        return True

    def jitter_ms(self, sender: int, receiver: int) -> float:
        """The largest extra delay [ms] of the messages ``sender -> receiver`` in real time (0: none)."""
        key = undirected((sender, receiver))
        return max((m for link, m in self.jitter if link == key), default=0.0)

    def effective_graph(self) -> Graph:
        """The graph whose links can carry messages in this epoch: dropped links (and loss p = 1) removed.

        A lossy link with p < 1 stays: it carries a message at some steps.
        Links of down robots are removed too (:meth:`up_graph` drops the robots).
        """
        cut = set(self.dropped) | {link for link, _ in self.loss if self.loss_p(*link) >= 1.0}
        cut |= {link for link, chain in self.bursts if chain[2] >= 1.0 and chain[3] >= 1.0}
        cut |= {e for e in self.graph.edges if e[0] in self.down or e[1] in self.down}
        return self.graph.without(cut)

    def up_graph(self) -> tuple[tuple[int, ...], Graph | None]:
        """The robots that are up, and the graph in force among them (relabelled 1..len(up)); None if none is up."""
        up = tuple(i for i in range(1, self.graph.n_agents + 1) if i not in self.down)
        if not up:
            return up, None
        return up, self.effective_graph().induced(up)

    def adjacency(self, step: int, seed: int) -> NDArray[np.float64]:
        """``a_ij = 1`` iff robot i receives robot j's estimate of ``step`` (vectorized :meth:`delivered`)."""
        a = self.graph.adjacency()
        for link in self.dropped:
            a[link[0] - 1, link[1] - 1] = a[link[1] - 1, link[0] - 1] = 0.0
        for i in self.down:
            a[i - 1, :] = 0.0
            a[:, i - 1] = 0.0
        if self.loss:
            ends = np.array([link for link, _ in self.loss]).T
            recv = np.concatenate([ends[0], ends[1]])
            send = np.concatenate([ends[1], ends[0]])
            p = np.array([self.loss_p(s, r) for s, r in zip(send, recv, strict=True)])
            lost = message_lost(seed, send, recv, step, p)
            a[recv[lost] - 1, send[lost] - 1] = 0.0
        for (u, v), chain in self.bursts:
            for sender, receiver in ((u, v), (v, u)):
                if a[receiver - 1, sender - 1] and burst_lost(seed, chain, sender, receiver, step):
                    a[receiver - 1, sender - 1] = 0.0
        return a


@dataclass(frozen=True)
class Schedule:
    """The whole link-state history of a run: switches, link faults and crashes."""

    initial: Graph
    switches: tuple[Switch, ...] = ()
    faults: tuple[LinkFault, ...] = ()
    crashes: tuple[Crash, ...] = ()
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
        for c in self.crashes:
            if not 1 <= c.agent <= n:
                raise GraphError(f"crash names robot {c.agent}, which does not exist (robots are 1..{n})")
        by_agent: dict[int, list[Crash]] = {}
        for c in self.crashes:
            by_agent.setdefault(c.agent, []).append(c)
        for agent, crashes in by_agent.items():
            crashes.sort(key=lambda c: c.at)
            for a, b in zip(crashes, crashes[1:], strict=False):
                if b.at < a.restart:
                    raise GraphError(f"crashes of robot {agent} overlap: one at {a.at:g} s until "
                                     f"{a.restart:g} s, another at {b.at:g} s")
        switches = tuple(sorted(self.switches, key=lambda s: s.at))
        object.__setattr__(self, "switches", switches)
        edges = ({0.0} | {s.at for s in switches} | {f.start for f in self.faults} | {f.end for f in self.faults}
                 | {c.at for c in self.crashes} | {c.restart for c in self.crashes})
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
        delays: dict[Link, int] = {}
        for f in active:
            if f.kind == "delay":
                a, b = int(f.link[0]), int(f.link[1])
                for direction in ([(a, b)] if self.initial.directed else [(a, b), (b, a)]):
                    delays[direction] = max(delays.get(direction, 0), f.steps)
        return LinkState(
            epoch=epoch,
            graph=self.graph_at(t),
            dropped=frozenset(undirected(f.link) for f in active if f.kind == "drop"),
            loss=tuple((undirected(f.link), f.p) for f in active if f.kind == "loss"),
            delays=tuple(sorted(delays.items())),
            down=frozenset(c.agent for c in self.crashes if c.down(t)),
            bursts=tuple((undirected(f.link), f.burst) for f in active if f.kind == "burst"),
            jitter=tuple((undirected(f.link), f.max_ms) for f in active if f.kind == "jitter"),
        )

    @property
    def change_times(self) -> tuple[float, ...]:
        """Start time of every epoch."""
        return self._times

    @property
    def max_delay(self) -> int:
        """The longest delay of any link fault, in steps (0: none)."""
        return max((f.steps for f in self.faults if f.kind == "delay"), default=0)

    def windows(self, until: float) -> list[tuple[float, float, LinkState]]:
        """``(start, end, state)`` of every epoch that begins before ``until`` [s], its end clipped to it."""
        starts = [t for t in self._times if t < until] or [0.0]
        ends = [*starts[1:], until]
        return [(a, b, self.state_at(a)) for a, b in zip(starts, ends, strict=True)]

    def state_at(self, t: float) -> LinkState:
        """The link state in force at ``t`` (epoch 0 before the first change)."""
        return self._states[max(bisect.bisect_right(self._times, t) - 1, 0)]

    def crossing(self, sender: int, receiver: int, step: int, dt: float, seed: int) -> int | None:
        """The step whose estimate of ``sender`` reaches ``receiver`` at ``step``, or None if nothing crosses.

        Drop, loss and crashes at ``step`` decide whether anything crosses; a
        delay m makes it the estimate of ``step - m``, and nothing crosses if
        that step is before 0 or the sender was down then.
        """
        state = self.state_at(step * dt)
        if not state.delivered(sender, receiver, step, seed):
            return None
        m = state.delay(sender, receiver)
        if m == 0:
            return step
        source = step - m
        if source < 0 or sender in self.state_at(source * dt).down:
            return None
        return source

    def restarts(self, step: int, dt: float) -> dict[int, bool]:
        """Robots that restart at ``step`` (down at step - 1, up at step), each with its warm flag."""
        if step <= 0 or not self.crashes:
            return {}
        t_prev, t = (step - 1) * dt, step * dt
        before, now = self.state_at(t_prev).down, self.state_at(t).down
        out = {}
        for agent in sorted(before - now):
            ending = [c for c in self.crashes if c.agent == agent and t_prev < c.restart <= t]
            out[agent] = ending[0].warm if ending else True
        return out

    def warm_source(self, agent: int, step: int, dt: float) -> int | None:
        """Whose estimate a warm restart of ``agent`` at ``step`` takes: the lowest-id robot it receives from.

        Graph in force, link not dropped, that robot up and not itself
        restarting at ``step``; loss does not apply to this one query. None if
        there is none (the restart is then cold).
        """
        state = self.state_at(step * dt)
        restarting = self.restarts(step, dt)
        for j in state.graph.neighbours(agent):
            if (undirected((agent, j)) not in state.dropped and j not in state.down and j not in restarting):
                return j
        return None

    @classmethod
    def static(cls, graph: Graph) -> Schedule:
        return cls(graph)


#: Steps of a bursty link's chain drawn at a time (the chain is a scan; its numbers come in blocks).
BURST_BLOCK_STEPS = 512


class _BurstChain:
    """The Gilbert-Elliott chain of one link direction from step 0: its bad steps, grown on demand."""

    def __init__(self, seed: int, p_good_to_bad: float, p_bad_to_good: float, sender: int, receiver: int) -> None:
        self.key = (seed, sender, receiver)
        self.pgb, self.pbg = p_good_to_bad, p_bad_to_good
        self.bad = np.zeros(0, dtype=bool)

    def state(self, step: int) -> bool:
        """Whether the chain is bad at ``step`` (it starts good before step 0 and moves at every step)."""
        while step >= self.bad.size:
            start = self.bad.size
            seed, sender, receiver = self.key
            u = uniform(seed, STREAM_BURST_STATE, sender, receiver, np.arange(start, start + BURST_BLOCK_STEPS))
            bad = bool(self.bad[-1]) if start else False
            out = np.empty(BURST_BLOCK_STEPS, dtype=bool)
            for i, x in enumerate(u.tolist()):
                bad = (x >= self.pbg) if bad else (x < self.pgb)
                out[i] = bad
            self.bad = np.concatenate([self.bad, out])
        return bool(self.bad[step])


@functools.lru_cache(maxsize=1024)
def _chain(seed: int, pgb: float, pbg: float, sender: int, receiver: int) -> _BurstChain:
    return _BurstChain(seed, pgb, pbg, sender, receiver)


def burst_lost(seed: int, chain: tuple[float, float, float, float], sender: int, receiver: int, step: int) -> bool:
    """Whether the message ``sender -> receiver`` of ``step`` is lost on a bursty link (module docstring).

    ``chain`` = ``(p_good_to_bad, p_bad_to_good, loss_good, loss_bad)``. A pure
    function of its arguments (the chain is memoized, not a generator's state):
    every process and the simulator agree.
    """
    pgb, pbg, loss_good, loss_bad = chain
    bad = _chain(int(seed), float(pgb), float(pbg), int(sender), int(receiver)).state(int(step))
    p = loss_bad if bad else loss_good
    return p > 0.0 and float(uniform(seed, STREAM_BURST_LOSS, sender, receiver, step)) < p


def jitter_s(seed: int, sender: int, receiver: int, step: int, max_ms: float) -> float:
    """Real time: the extra delay [s] of the estimate ``sender -> receiver`` of ``step`` on a jittery link."""
    return float(uniform(seed, STREAM_JITTER, sender, receiver, step)) * max_ms / 1e3


def first_step(t: float, dt: float) -> int:
    """The first step k >= 0 with ``k * dt >= t`` (t_k as ``Scenario.time`` computes it): where an event at t acts."""
    k = max(int(math.floor(t / dt)), 0)
    while k * dt < t:
        k += 1
    while k > 0 and (k - 1) * dt >= t:
        k -= 1
    return k


def grid_time(t: float, dt: float) -> float:
    """``t`` written short for people (``26.4``, not ``26.400000000000002``), acting at the same step.

    The fewest significant digits (12, 15, then all 17) whose value has the
    same :func:`first_step` as ``t``: a schedule that holds it behaves exactly
    as one holding ``t`` (every comparison is ``start <= t_k``). Infinite
    values are returned as they are.
    """
    if not math.isfinite(t):
        return t
    k = first_step(t, dt)
    for digits in (12, 15):
        short = float(f"{t:.{digits}g}")
        if first_step(short, dt) == k:
            return short
    return t
