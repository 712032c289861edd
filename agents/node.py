"""The robot process: one robot's observer-controller as its own OS process and Zenoh peer.

Floor 4 (a process): the one module of ``agents/`` that touches Zenoh. The
maths is :func:`agents.observer.agent_step`, the very function the reference
simulator vectorizes; this module only moves bytes, on the lifecycle of
:class:`bus.node.Node`. ``formation agent --id I [SCENARIO]`` (also
``python -m agents``).

Each step the robot publishes its estimate on ``<ns>/agent/<i>/estimate``,
reads its neighbours' estimates from one subscriber per neighbour key (the
neighbours of the link state in force, never a wildcard), reads its measured
pose from ``<ns>/world/pose/<i>``, and publishes its command on
``<ns>/agent/<i>/cmd``. The link state at step k comes from the schedule in
force (:attr:`bus.node.Node.sc`), the same function the simulator calls:
which neighbours send, which step's estimate a delayed link carries, who is
down. A robot that the schedule takes down parks until the orchestrator
kills it; its restart is a fresh process that joins the team (``--join-step``).

Clocks
------
``sim`` (lockstep): step k waits for the orchestrator's permit of step k, the
pose of step k and, from every neighbour whose link carries a message at k
(the same (seed, link, step) loss rule as the simulator), its estimate of step
k (k - m on a link delayed by m). It waits as long as that takes: a neighbour
that is slow, restarting or cut off by a partition (its alive token gone) is
asked for again on its queryable and waited for, and only the schedule takes
one out (counted ``down``): a partition holds the team at the step, and the
run stays deterministic. A wait longer than ``step_timeout`` is said in the
log (:meth:`bus.node.Node.holding`).

``real``: a fixed-rate loop at the scenario's ``dt`` on the wall clock, offset
by ``phase * dt`` after the world's tick; it never waits. A neighbour estimate
older than ``max_age`` is left out of the consensus sum and counted ``stale``;
a neighbour that is down (the schedule, or its alive token gone) is left out
and counted ``down``.
"""

from __future__ import annotations

import functools
import math
import os
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import click
import numpy as np
import zenoh

from agents.accuse import NO_EXCUSE, AccuseEvent, Accuser, Excuse, agent_fdi_blocklist_step, hops, params_for
from agents.avoidance import AVOIDANCE_GAIN, AVOIDANCE_THRESHOLD_M, repulsive_velocity
from agents.controller import Desired
from agents.fdi import ArmClock, Detector, FdiEvent, agent_fdi_step, all_up, residual
from agents.observer import (
    agent_step,
    excluding_step,
    sum_neighbours,
    trimmed_agent_step,
    trimmed_consensus_one,
)
from bus import keys, phases, security, wire
from bus.lockstep import QUERY_AFTER_S, hold_step
from bus.mailbox import Message, StepBuffer
from bus.net import NetOptions, install_sigterm_handler, zenoh_options
from bus.node import (
    HOLD_QUERY_S,
    Node,
    NodeError,
    NodeOptions,
    StopRun,
    child_options,
    load_child_scenario,
    lower_priority,
    may_raise_priority,
    resolve_scenario,
    run_node,
    tee_stderr,
)
from bus.process import drop_before, freeze_heap
from experiment.scenario import Scenario
from topology.schedule import LinkState, first_step, jitter_s, undirected

# Lockstep: subscribe to a new neighbour this many steps before its link
# starts, so the declaration has reached it before it publishes that step.
SUBSCRIBE_LOOKAHEAD_STEPS = 5
# Own encoded estimates kept for the queryable, and neighbours' estimates kept
# besides the delays of the schedule (steps): a live delay may start at any step
# (formation.faultdesk.MAX_LIVE_DELAY_STEPS) and needs the estimates of k - m.
HISTORY_STEPS = 24
# Own estimates and commands kept for the queryables (steps): what a neighbour or the world asks for
# again after a partition; in lockstep the team may run up to the orchestrator's permit window (50 steps)
# ahead of the newest tick it saw.
OWN_HISTORY_STEPS = 64
#: Real time: how long a restarted robot asks its warm source for its newest estimate before it starts cold
#: [s]. One query of 0.5 s was too short on a loaded 2-core machine with containers (a container test saw a
#: cold restart although the source was up and answering).
WARM_QUERY_S = 3.0
LATENCY_WINDOW = 4096
#: Real time, FORMATION_PHASES=1: the phases of a period, in order (bus.phases): the sleep's system call and
#: the mail (draining the rings, decoding and checking each message), picking the inputs, the step of (11)
#: and (17), the command's encoding and put, the estimate's, and the overload window.
REALTIME_PHASES = ("wake+mail", "inputs", "step", "cmd", "estimate", "rest")

_SEND_TIME = struct.Struct("<q")

#: Linux's CFS weight of each nice value 0..19 (kernel/sched/core.c, ``sched_prio_to_weight``): a runnable
#: task's share of a contended core is its weight over the sum of the runnable weights.
CFS_WEIGHT = (1024, 820, 655, 526, 423, 335, 272, 215, 172, 137, 110, 87, 70, 56, 45, 36, 29, 23, 18, 15)
#: The world's CPU per robot in real time at 20 Hz [core share] (``docs/performance.md``: 112 ms/s at N = 50).
WORLD_SHARE_PER_ROBOT = 0.0022
#: How much more CPU than it uses the world is guaranteed when every robot wants the CPU at once.
WORLD_HEADROOM = 1.5
#: The robots' nice never goes past this (the old fixed nice, which kept the world's ticks at N = 100).
MAX_ROBOT_NICE = 15


def robot_nice(n_agents: int, cores: int | None) -> int:
    """Real time: the nice (0..:data:`MAX_ROBOT_NICE`) of a robot spawned by the orchestrator, beside the world.

    The world keeps the clock, so it must win the CPU when the robots want more than the machine has; the
    robots must not lose it to anything else (the orchestrator's bursts, the machine's other processes).
    The least nice that still guarantees the world (nice 0) :data:`WORLD_HEADROOM` x its share when all
    ``n_agents`` robots are runnable on ``cores`` cores: ``cores * w0 / (w0 + N * w(nice)) >= headroom *
    WORLD_SHARE_PER_ROBOT * N``. On 2 cores: nice 0 up to N = 20, 5 at N = 40, 7 at 50, 14 at 100.

    Measured on 2 cores (``docs/performance.md``, 2026-12-20 and 2026-12-24): a fixed nice 15 made every
    robot lose each contended slice to any nice-0 process (3.5 % of a core against one busy process, about
    what a robot's period needs), so runs with an outside load of 1.7-3.0 missed periods in bursts; at
    N = 50 nice 15 missed 4.5-7.3 % of the periods, nice 5 0.3-1.2 %; at nice 0 the world fell behind.
    """
    cores = max(cores or 1, 1)
    need = WORLD_HEADROOM * WORLD_SHARE_PER_ROBOT * n_agents  # of one core
    w0 = CFS_WEIGHT[0]
    for nice in range(MAX_ROBOT_NICE + 1):
        if cores * w0 / (w0 + n_agents * CFS_WEIGHT[nice]) >= need:
            return nice
    return MAX_ROBOT_NICE

#: A robot's CPU a period at 20 Hz, its Zenoh threads included [s] (docs/performance.md, "issue 30 §2": 0.9-1.1
#: ms at N = 45-60 on the 2-core VM; the work pattern's 1.09 at N = 45).
ROBOT_CPU_A_PERIOD_S = 1.0e-3
#: The nice of a spawned robot while the robots together want less than the machine has (spawned_robot_nice).
FITTING_ROBOT_NICE = 3
#: The share of the cores the robots may want and still count as fitting (spawned_robot_nice): measured on 2
#: cores at 20 Hz (docs/performance.md, "issue 30 §2"), N = 60 (0.6 of the cores) at nice 3 kept every tick
#: within 2 dt in a quiet try, N = 80 (0.8) let the world fall 31-40 ticks behind under other load.
FITTING_SHARE = 0.65


def spawned_robot_nice(n_agents: int, cores: int | None, dt: float, *, world_above: bool = False) -> int:
    """Real time: the nice a robot spawned by the orchestrator runs at.

    ``world_above``: the world runs below nice 0 (``world.node.WORLD_NICE``, where the machine lets the
    processes raise their priority: :func:`bus.process.may_raise_priority`), so it wins the CPU whenever it
    wants it and no robot need give way to it: every robot at nice 0, on a par with the machine's other
    programs, at every N. Measured on 2 cores at 20 Hz (docs/performance.md, "the world above the robots").
    Otherwise the world is guaranteed its share by niceing the robots, as follows.

    :func:`robot_nice` guarantees the world its share when all ``n_agents`` robots are runnable at once, which
    happens only when they together want more CPU than the machine has (``n_agents`` x
    :data:`ROBOT_CPU_A_PERIOD_S` a period of ``dt`` against ``cores``). Below that the robots' phases spread
    their work over the period, a few are runnable at any time, and the higher nice only made every robot
    lose its slices to the world's Zenoh threads, the orchestrator and any other process of the machine:
    measured at N = 60 on 2 cores (docs/performance.md, "issue 30 §2"), nice 9 (robot_nice) missed 63 % of
    the periods, nice 3 0.1 % with every tick within 2 dt, nice 0 0.8 % with two tick gaps past 2 dt. So
    :data:`FITTING_ROBOT_NICE` at most while the robots want less than :data:`FITTING_SHARE` of the cores
    (on 2 cores at 20 Hz: N <= 64), :func:`robot_nice` beyond (at N = 80 nice 3 let the world fall behind).
    """
    if world_above:
        return 0
    nice = robot_nice(n_agents, cores)
    if n_agents * ROBOT_CPU_A_PERIOD_S < FITTING_SHARE * max(cores or 1, 1) * dt:
        return min(nice, FITTING_ROBOT_NICE)
    return nice

#: Real time, fault detection: a robot whose steps were troubled (late, a neighbour left out as stale, an old
#: pose) more than this share of the last OVERLOAD_WINDOW_S does not judge (Agent._note_trouble). Measured at
#: 20 Hz on 2 cores: at a load average of 12 (55 % of the periods missed) the residuals rose in every block
#: and every robot isolated healthy robots; at 6-9 (15-25 % missed) they stayed clean.
FDI_TROUBLE_SHARE = 0.3
OVERLOAD_WINDOW_S = 2.0


@dataclass(frozen=True, kw_only=True)
class AgentOptions(NodeOptions):
    """Settings of one robot process besides the scenario and the network.

    Parameters
    ----------
    robot_id : int
        This robot's id, 1..N.
    max_age : float or None
        Real time: an estimate older than this is left out [s]; default 3 dt.
    phase : float or None
        Real time: when the robot acts after the world's tick, as a fraction of
        dt; default :func:`default_phase`.
    """

    robot_id: int
    max_age: float | None = None
    phase: float | None = None


@dataclass
class Counters:
    """What a robot counts besides rejections (``status`` message, ``docs/protocol.md``)."""

    received: int = 0
    stale: int = 0
    missing: int = 0
    lost: int = 0
    deadline_missed: int = 0
    queried: int = 0
    down: int = 0
    blind: int = 0  # real time: steps held because the newest pose was older than max_age (the world silent)


def default_phase(robot_id: int, n_agents: int) -> float:
    """Robot i acts at (0.1 + 0.7 (i-1)/(N-1)) dt after the world's tick: the robots' work is
    spread over the period instead of N processes waking at once, and every command still
    reaches the world before its next tick."""
    return 0.1 + 0.7 * (robot_id - 1) / max(n_agents - 1, 1)


def catch_up(k: int, slot: float, now: float, dt: float, n_steps: int) -> tuple[int, int]:
    """Real time, at the wake of step ``k`` (its slot at wall time ``slot``, the clock at ``now``): the step to
    run and how many slots went by unrun. A robot that woke late runs one step, at the newest slot that has
    begun (never past the last step), and drops the ones between: no backlog, whatever it missed."""
    late = int((now - slot) // dt)
    if late <= 0:
        return k, 0
    return min(k + late, n_steps - 1), late


def _exclusions_in(fdi: wire.EstimateFdi | None) -> tuple[tuple[int, ...], ...]:
    """What an estimate's ``fdi`` carries for :meth:`agents.fdi.Detector.merge`, 0-based: its exclusions
    (target, effect step), or with the quorum its announcements (announcer, target, effect step)."""
    if fdi is None:
        return ()
    if fdi.claims:
        return tuple((a - 1, v - 1, e) for a, v, e in fdi.claims)
    return tuple((target - 1, effect) for target, effect in fdi.excl) if fdi.excl else ()


def _exclusions_out(z: np.ndarray, det: Detector) -> wire.EstimateFdi:
    """The ``fdi`` field of the estimate a robot publishes: its z, what its detector carries (1-based) and its
    compensation."""
    if det.quorum is not None:
        return wire.EstimateFdi(z, (), det.command_offset(0), tuple((a + 1, v + 1, e) for a, v, e in det.carried(0)))
    return wire.EstimateFdi(z, tuple((target + 1, effect) for target, effect in det.carried(0)),
                            det.command_offset(0))


@functools.lru_cache(maxsize=64)
def _announcer_certs(claims: Iterable[tuple[int, int, int]], res: wire.EstimateRes | None) -> list[int]:
    """The announcers (1-based, sorted) whose certificates an estimate's ``fdi`` field carries under ``--secure``:
    those of ``claims`` that its ``res`` field does not carry already as accusers (each certificate once an
    estimate; a receiver checks an announcement with the certificates of both fields)."""
    in_res = {a for a, _ in res.certs} if res is not None else set()
    return sorted({t[0] for t in claims} - in_res)


def _up_mask(state: LinkState) -> np.ndarray:
    """(N,) bool: the robots up in a link state (read-only; one per state)."""
    if not state.down:
        return all_up(state.graph.n_agents)
    up = np.ones(state.graph.n_agents, dtype=bool)
    up[[i - 1 for i in state.down]] = False
    up.setflags(write=False)
    return up


class Agent(Node):
    """One robot's Zenoh adapter around :func:`agents.observer.agent_step`."""

    def __init__(self, session: zenoh.Session, scenario: Scenario, opts: AgentOptions, ns: str,
                 secure: str | None = None) -> None:
        n = scenario.n_agents
        if not 1 <= opts.robot_id <= n:
            raise ValueError(f"robot id {opts.robot_id}: the scenario has robots 1..{n}")
        super().__init__(session, scenario, ns, opts, role=keys.agent_role(opts.robot_id))
        self.sc, self.opts = scenario, opts
        self.i, self.idx = opts.robot_id, opts.robot_id - 1
        self.max_age = 3 * scenario.dt if opts.max_age is None else opts.max_age
        #: Real time: a pose this many steps older than the step, with no newer one arriving for ``max_age``
        #: seconds, means the world has gone silent (held, counted ``blind``).
        self.blind_steps = max(1, math.ceil(self.max_age / scenario.dt - 1e-9))
        self.pose_arrived = 0.0  # monotonic time a pose newer than all before it arrived
        self.phase = default_phase(self.i, n) if opts.phase is None else opts.phase
        self.counters = Counters()
        self.latency_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        res = scenario.resilience
        blocklist = res is not None and res.blocklist
        if blocklist and res is not None and res.authenticated and secure is None:
            raise NodeError("'resilience.authenticated' is what --secure gives (signed accusations): run with "
                             "--secure, or leave the key out")
        self.est_limit = wire.estimate_max_bytes(n, scenario.dim, fdi=scenario.fdi is not None, res=blocklist,
                                                 signed=secure is not None)
        # per neighbour: step -> estimate array, and the last accepted step
        self.inbox: dict[int, StepBuffer] = {}
        self.inbox_t: dict[int, float] = {}
        self.last_step: dict[int, int] = {}
        self.history: dict[int, bytes] = {}  # own encoded estimates by step, for the queryable
        self.sent_cmds: dict[int, bytes] = {}  # lockstep: own encoded commands by step, for the world's queries
        self.pose = StepBuffer(wire.MAX_STEP_AHEAD)
        self.proximity = StepBuffer(wire.MAX_STEP_AHEAD)
        self.epoch = 0
        self.neighbours: tuple[int, ...] = ()
        self._status_lock = threading.Lock()
        self.avoidance = scenario.world.avoidance_on
        self.threshold = scenario.world.avoidance_threshold or AVOIDANCE_THRESHOLD_M
        # References depend on t_k = k dt only: evaluate them once for every step.
        self._desired = scenario.desired(scenario.times())
        # Fault detection (agents.fdi): this robot's detector, the exclusions its neighbours' estimates
        # carried (neighbour -> step -> exclusions), and the re-planned tasks of each team it saw.
        # with the blocklist, an exclusion takes F + 1 announcers (agents.fdi.Detector's quorum)
        self.det = (Detector(scenario.fdi, n, scenario.dim, [self.idx], scenario.dt, scenario.fdi_quorum)
                    if scenario.fdi is not None else None)
        self.arm = ArmClock(scenario.schedule, scenario.dt) if self.det is not None else None
        # [resilience] blocklist or both: this robot's row of the accusation detector (agents.accuse), and what
        # its neighbours' estimates carried (neighbour -> step -> their accusations and top scores)
        self.acc = (Accuser(params_for(scenario.schedule, scenario.dt, scenario.position_std, res.f, res.threshold,
                                       res.persistence_s, scenario.fdi is not None and not res.trimmed), n,
                                     scenario.dim, [self.idx],
                            scenario.dt, hops(scenario.schedule)) if res is not None and blocklist else None)
        self.acc_arm = ArmClock(scenario.schedule, scenario.dt) if self.acc is not None else None
        self._res_in: dict[int, dict[int, wire.EstimateRes | None]] = {}
        # --secure with the blocklist: this robot signs the accusations it originates and checks those it is
        # carried (bus.security); the signatures it holds, (accuser, accused, step) 1-based -> r || s
        self.signer: security.AccusationSigner | None = None
        self.verifier: security.AccusationVerifier | None = None
        self._sigs: dict[tuple[int, int, int], bytes] = {}
        self._refused: set[tuple[int, int, int]] = set()  # carried accusations refused (logged once each)
        # the same for the FDI announcements of the quorum: (announcer, target, effect) 1-based -> r || s, the
        # refused ones, and what the estimates carried (neighbour -> step -> their fdi field)
        self._exsigs: dict[tuple[int, int, int], bytes] = {}
        self._ex_refused: set[tuple[int, int, int]] = set()
        self._fdi_in: dict[int, dict[int, wire.EstimateFdi]] = {}
        self._secure_dir = Path(secure) if secure is not None else None
        if self.acc is not None and secure is not None:
            me = security.TlsIdentity(Path(secure), security.agent_identity(self.i))
            self.signer = security.AccusationSigner(me, ns)
            self.verifier = security.AccusationVerifier(me.ca, ns)
            if self.verifier.add(self.i, self.signer.certificate) is not None:
                raise ValueError(f"--secure {secure}: {me.certificate.name} is not the CA's certificate of "
                                 f"{me.name}")
        # [resilience] trimmed or both: F of the W-MSR consensus term (agents.observer.trimmed_consensus)
        self.trim: int | None = res.f if res is not None and res.trimmed else None
        self.anchor = res is not None and res.anchor
        self._carried: dict[int, dict[int, tuple[tuple[int, ...], ...]]] = {}
        self._desired_team: dict[frozenset[int], Desired] = {}
        self._start_step = 0  # where this process (re)started: its detector arms from there
        self._z_prev = np.zeros(n)  # the z of the step before the estimate being published
        self._frozen: dict[Any, np.ndarray] = {}  # a frozen lie's blocks from its first step (Scenario.published)
        self._quiet_until = 0  # real time: no judging before this step (an overloaded stretch: _note_trouble)
        self._trouble: deque[bool] = deque(maxlen=max(2, int(round(OVERLOAD_WINDOW_S / scenario.dt))) + 1)
        self._troubled = 0
        self._arrival: dict[int, dict[int, int]] = {}  # neighbour -> step -> arrival [ns], for jittery links
        self._jitter_links = any(f.kind == "jitter" for f in scenario.schedule.faults)
        self.fdi_held = 0  # real time: steps at which judging was held for it
        self.shed = 0  # real time: samples dropped undecoded by a late robot (_shed_backlog)
        self.phases: phases.Phases | None = None  # real time with FORMATION_PHASES=1: CPU per phase (bus.phases)
        self._warm_knowledge: tuple[tuple[int, ...], ...] = ()
        self._warm_fdi: wire.EstimateFdi | None = None  # --secure: the warm source's signed announcements
        self._warm_res: wire.EstimateRes | None = None  # ... and its accusations' certificates, which they may use

        self.pub_est = self.publisher(keys.estimate_key(ns, self.i))
        self.pub_cmd = self.publisher(keys.cmd_key(ns, self.i))
        self.pub_fdi = (self.publisher(keys.fdi_key(ns, self.i)) if self.det is not None or self.acc is not None
                        else None)
        # Real time: the keys the loop reads once a period are polled rings, no Python per message
        # (Node.subscribe); lockstep waits on each message, so a callback wakes it.
        self._polled_keys = opts.clock == "real"
        self.subscribe(keys.pose_key(ns, self.i), "pose", wire.DEFAULT_MAX_BYTES, polled=self._polled_keys,
                       take=self._on_pose if self._polled_keys else None)
        if self.avoidance:
            self.subscribe(keys.proximity_key(ns, self.i), "proximity", wire.DEFAULT_MAX_BYTES,
                           polled=self._polled_keys)
        self.queryable(keys.estimate_key(ns, self.i), self._on_estimate_query)
        if opts.clock == "sim":  # a command lost to a partition: the world asks for it (real time: the next)
            self.queryable(keys.cmd_key(ns, self.i), self._on_cmd_query)
        self.est_subs: dict[int, zenoh.Subscriber] = {}
        self._est_source: dict[int, str] = {}  # neighbour -> its mailbox source ("est/<j>"), made once
        self._est_sender: dict[str, int] = {}  # ... and back
        self._senders_memo: tuple[LinkState | None, tuple[int, ...]] = (None, ())  # _sorted_senders' last state
        self._max_delay = scenario.schedule.max_delay  # of the schedule in force (on_schedule)
        self._entered_states: tuple[LinkState, LinkState] | None = None  # _enter_step's last two states
        self._subscribed: frozenset[int] | None = None
        # Subscribe to the neighbours of the first step right away, so they are
        # declared before our alive token (bus.node).
        self.set_subscriptions(self._senders(self._state(opts.join_step or 0), self.i))
        self._auto_warm: bool | None = None  # a restart's warm flag when joining on our own
        # last: a status query may come the moment it is declared (a panel polling as the robot starts)
        self.queryable(keys.status_key(ns, self.i), self._on_status_query)

    # ------------------------------------------------------------------ subscriptions
    def set_subscriptions(self, senders: Iterable[int]) -> None:
        """Declare exactly one subscriber per neighbour key of ``senders``, undeclaring the others."""
        senders = frozenset(senders)
        if senders == self._subscribed:
            return
        self._subscribed = senders
        want = {j for j in senders if j != self.i}
        for j in set(self.est_subs) - want:
            self.unsubscribe(self.est_subs.pop(j))
        for j in sorted(want - set(self.est_subs)):
            self.est_subs[j] = self.subscribe(keys.estimate_key(self.ns, j), self._source_of(j), self.est_limit,
                                              polled=self._polled_keys,
                                              take=functools.partial(self._on_estimate, j) if self._polled_keys
                                              else None)
        with self._status_lock:
            self.neighbours = tuple(sorted(want))

    def _source_of(self, j: int) -> str:
        """Neighbour j's mailbox source, ``est/<j>`` (made once: the lockstep wait names it every step)."""
        source = self._est_source.get(j)
        if source is None:
            source = self._est_source[j] = f"est/{j}"
            self._est_sender[source] = j
        return source

    def _sorted_senders(self, state: LinkState) -> tuple[int, ...]:
        """:meth:`_senders` of ``state`` in order, kept for the last state asked (the loops ask every step, and
        the state changes only with the schedule's epochs: a link state is immutable, so its identity will do)."""
        memo = self._senders_memo
        if memo[0] is state:
            return memo[1]
        got = tuple(sorted(self._senders(state, self.i)))
        self._senders_memo = (state, got)
        return got

    def subscribed_keys(self) -> list[str]:
        return sorted(keys.estimate_key(self.ns, j) for j in self.est_subs)

    @staticmethod
    @functools.lru_cache(maxsize=256)
    def _senders(state: LinkState, i: int) -> frozenset[int]:
        """Neighbours whose link is up (a dropped link carries nothing: no subscription)."""
        return frozenset(j for j in state.senders(i) if undirected((i, j)) not in state.dropped)

    # ------------------------------------------------------------------ queryables
    def _status_bytes(self) -> bytes:
        with self._status_lock:
            c = self.counters
            lat = sorted(self.latency_us)
            q = ({"p50": lat[len(lat) // 2], "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))]}
                 if lat else None)
            return wire.encode_status(
                self.i, self.neighbours, self.subscribed_keys(), self.step,
                {"received": c.received, "rejected": dict(self.rejected), "stale": c.stale,
                 "missing": c.missing, "lost": c.lost, "deadline_missed": c.deadline_missed,
                 "queried": c.queried, "down": c.down, "blind": c.blind},
                q, self._fdi_status(), self.periods.doc() if self.options.clock == "real" else None,
            )

    def _fdi_status(self) -> dict[str, object] | None:
        det = self.det
        if det is None:
            return None
        off = det.command_offset(0)
        return {"isolated": (np.flatnonzero(det.isolated[0]) + 1).tolist(),
                "excluded": (np.flatnonzero(det.excluded[0]) + 1).tolist(),
                "fhat": None if off is None else off.tolist()}

    def _on_status_query(self, query: zenoh.Query) -> None:
        # Reply on our own key: replies to a wildcard query that all carried the
        # query's key expression would be consolidated into one.
        query.reply(keys.status_key(self.ns, self.i), self._status_bytes())

    def _on_estimate_query(self, query: zenoh.Query) -> None:
        """``?step=k``: our estimate of step k if we still hold it; no parameter: the newest."""
        history = self.history
        text = query.parameters.get("step")
        if text is None:
            step = max(history, default=None)
        else:
            try:
                step = int(text)
            except (TypeError, ValueError):
                return
        payload = history.get(step) if step is not None else None
        if payload is not None:
            query.reply(keys.estimate_key(self.ns, self.i), payload)

    def _on_cmd_query(self, query: zenoh.Query) -> None:
        """``?step=k``: our command of step k if we still hold it (lockstep)."""
        raw = query.parameters.get("step")
        if raw is None:
            return
        try:
            step = int(raw)
        except ValueError:
            return
        payload = self.sent_cmds.get(step)
        if payload is not None:
            query.reply(keys.cmd_key(self.ns, self.i), payload)

    # ------------------------------------------------------------------ mail
    def reason_prefix(self, source: str) -> str:
        return "" if source.startswith("est/") else f"{source}_"

    def on_message(self, m: Message) -> None:
        j = self._est_sender.get(m.source)
        if j is not None:
            self._on_estimate(j, m.payload, m.recv_ns, m.attachment)
        elif m.source.startswith("est/"):
            self._on_estimate(int(m.source[4:]), m.payload, m.recv_ns, m.attachment)
        elif m.source == "pose":
            self._on_pose(m.payload, m.recv_ns, m.attachment)
        elif m.source == "proximity":
            self._on_proximity(m.payload)

    def _on_estimate(self, j: int, payload: bytes, recv_ns: int, attachment: bytes | None,
                     asked: int | None = None) -> None:
        """A neighbour's estimate, from its key or (``asked``: the step we asked for) from its queryable.

        An answer to our own query may be older than what the subscription
        already brought (we asked because that step was missed); it is taken
        if it is the step we asked for, and never moves ``last_step`` back.
        """
        n, d = self.sc.n_agents, self.sc.dim
        try:
            est = wire.decode_estimate(payload, sender=j, n_agents=n, dim=d, max_bytes=self.est_limit,
                                       last_step=self.last_step.get(j) if asked is None else None)
            if asked is not None and est.step != asked:
                raise wire.MessageError("field", f"asked for step {asked}, got {est.step}")
        except wire.MessageError as exc:
            where = self.describe_source(self._source_of(j)) if asked is None else f"robot {j}'s queryable"
            self.reject(exc.reason, where, exc)
            return
        box = self.inbox.get(j)
        if box is None:
            box = self.inbox[j] = StepBuffer(wire.MAX_STEP_AHEAD, keep=max(self._max_delay, HISTORY_STEPS) + 2)
        if not box.put(est.step, est.array, self.step):
            self.rejected["step_ahead"] += 1
            return
        self.counters.received += 1
        # Both windows below are pruned once they hold twice what a step reads (steps older than the
        # buffer's keep are never read again), not on every message: that pass was a tenth of this method.
        if self._jitter_links:  # real time, a jittery link: when each estimate arrived
            arrived = self._arrival.setdefault(j, {})
            arrived[est.step] = recv_ns
            if len(arrived) > 2 * (box.keep + wire.MAX_STEP_AHEAD):
                for old in [s for s in arrived if s < self.step - box.keep]:
                    del arrived[old]
        if self.det is not None:
            carried = self._carried.setdefault(j, {})
            carried[est.step] = _exclusions_in(est.fdi)
            if self.verifier is not None and est.fdi is not None and est.fdi.claims:  # signed announcements
                self._fdi_in.setdefault(j, {})[est.step] = est.fdi
            if len(carried) > 2 * (box.keep + wire.MAX_STEP_AHEAD):
                for old in [s for s in carried if s < self.step - box.keep]:
                    del carried[old]
                    self._fdi_in.get(j, {}).pop(old, None)
        if self.acc is not None:  # what an estimate of step s carries is merged and judged at step s only
            res_in = self._res_in.setdefault(j, {})
            res_in[est.step] = est.res
            if len(res_in) > 2 * (box.keep + wire.MAX_STEP_AHEAD):
                for old in [s for s in res_in if s < self.step - box.keep]:
                    del res_in[old]
        if est.step >= self.last_step.get(j, -1):
            self.last_step[j] = est.step
            self.inbox_t[j] = est.t
        if attachment is not None and len(attachment) == _SEND_TIME.size:
            self.latency_us.append((recv_ns - _SEND_TIME.unpack(attachment)[0]) / 1e3)

    def _on_pose(self, payload: bytes, recv_ns: int = 0, attachment: bytes | None = None) -> None:
        """The world's pose of this robot (``recv_ns`` and ``attachment`` unused: a polled key's ``take``)."""
        try:
            msg = wire.decode_pose(payload, sender=self.i, n_agents=self.sc.n_agents, dim=self.sc.dim)
        except wire.MessageError as exc:
            self.reject(f"pose_{exc.reason}", self.describe_source("pose"), exc)
            return
        newest = self.pose.newest
        newer = newest is None or msg["step"] > newest
        if not self.pose.put(msg["step"], np.asarray(msg["pos"], dtype=np.float64), self.step):
            self.rejected["pose_step_ahead"] += 1
        elif newer:
            self.pose_arrived = time.monotonic()

    def _on_proximity(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="proximity", sender=self.i, n_agents=self.sc.n_agents)
        except wire.MessageError as exc:
            self.reject(f"proximity_{exc.reason}", self.describe_source("proximity"), exc)
            return
        rel = np.asarray([o[1:] for o in msg["others"]], dtype=np.float64).reshape(-1, 2)
        if not self.proximity.put(msg["step"], rel, self.step):
            self.rejected["proximity_step_ahead"] += 1

    # ------------------------------------------------------------------ publishing
    def publish_estimate(self, step: int, xhat: np.ndarray) -> None:
        res = None
        if self.acc is not None:  # its accusations (1-based) and its two largest scores (0: none)
            (a1, z1), (a2, z2) = self.acc.excuse(0)
            if self.sc.robot_faults:  # a liar lying about its scores (excuse): Scenario.claimed_scores
                (a1, z1), (a2, z2) = self.sc.claimed_scores(self.i, step) or ((a1, z1), (a2, z2))
            acc = tuple((a + 1, v + 1, s) for a, v, s in self.acc.carried(0))
            res = wire.EstimateRes(acc, ((a1 + 1, z1), (a2 + 1, z2)))
            if self.signer is not None and acc:
                res = res._replace(sig=tuple(self._signature(t) for t in acc),
                                   certs=tuple((a, self._certificate(a)) for a in sorted({t[0] for t in acc})))
        fdi = None
        if self.det is not None:
            fdi = _exclusions_out(self._z_prev, self.det)
            if self.signer is not None and fdi.claims:  # --secure: each announcement with its announcer's signature
                fdi = fdi._replace(sig=tuple(self._ex_signature(t) for t in fdi.claims),
                                   certs=tuple((a, self._certificate(a)) for a in _announcer_certs(fdi.claims, res)))
        sent = self.sc.published(xhat, self.i, step, self._frozen) if self.sc.robot_faults else xhat  # a lie
        payload = wire.encode_estimate(self.i, step, self.sc.time(step), self.epoch, sent, fdi, res)
        self.history[step] = payload
        drop_before(self.history, step - OWN_HISTORY_STEPS - self._max_delay + 1)
        self.pub_est.put(payload, attachment=_SEND_TIME.pack(time.time_ns()))

    def _signature(self, t: tuple[int, int, int]) -> bytes:
        """The signature carried with accusation ``t``: the accuser's, as received, or this robot's own, made once.
        Only a liar holds an accusation of another accuser it did not receive (``forge``): it signs that with
        its own key, which is all it can do."""
        sig = self._sigs.get(t)
        if sig is None:
            assert self.signer is not None
            sig = self._sigs[t] = self.signer.sign(*t)
        return sig

    def _ex_signature(self, t: tuple[int, int, int]) -> bytes:
        """The signature carried with FDI announcement ``t`` (1-based): the announcer's, as received, or this
        robot's own, made once (a forger's made-up one, ``forge_fdi``, with its own key: all it can do)."""
        sig = self._exsigs.get(t)
        if sig is None:
            assert self.signer is not None
            sig = self._exsigs[t] = self.signer.sign(*t, what="announcement")
        return sig

    def _authentic_claims(self, sender: int, fdi: wire.EstimateFdi, res: wire.EstimateRes | None = None
                          ) -> list[tuple[int, int, int]]:
        """The announcements of ``fdi`` (from ``sender``, 0-based for the detector) whose announcer's signature
        checks; the others are dropped, counted (``rejected["announcement_refused"]``) and logged once each. One
        that would not change what this robot knows is not checked, as the simulator's
        :meth:`formation.sim.simulator.SimFdi._authentic`. The certificates are those of ``fdi`` and of ``res``,
        the same estimate's accusations (an announcer that accuses too has its certificate there only)."""
        assert self.det is not None
        known = self.det.claims[0]
        certs = (*fdi.certs, *(res.certs if res is not None else ()))
        taken = self._signed(sender, fdi.claims, fdi.sig, certs, "announcement", self._exsigs, self._ex_refused,
                             lambda a, v, e: known.get((a - 1, v - 1), e + 1) <= e,
                             lambda a, v, e: f"the announcement of robot {v}'s exclusion (effect step {e}) "
                                             f"by robot {a}")
        return [(a - 1, v - 1, e) for a, v, e in taken]

    def _signed(self, sender: int, items: Sequence[tuple[int, int, int]], sigs: Sequence[bytes] | None,
                certs: Iterable[tuple[int, bytes]], what: str, cache: dict[tuple[int, int, int], bytes],
                refused: set[tuple[int, int, int]], known: Callable[[int, int, int], bool],
                describe: Callable[[int, int, int], str]) -> list[tuple[int, int, int]]:
        """Of ``items`` (1-based (signer, target, step) with their signatures ``sigs``, carried by ``sender``),
        those whose signer's signature checks (``what``: "accusation" or "announcement", the signing tag); one
        ``known`` already or refused before is skipped, one whose signature is ``cache``'s is taken unchecked.
        A refused one is counted (``rejected["<what>_refused"]``) and logged once (``describe``)."""
        assert self.verifier is not None
        certificates = dict(certs)
        out = []
        for m, t in enumerate(items):
            a, v, s = t
            if known(a, v, s) or t in refused:
                continue
            sig = sigs[m] if sigs else None
            if sig is not None and cache.get(t) == sig:
                out.append(t)
                continue
            reason = self.verifier.check(a, v, s, sig, certificates.get(a), what=what)
            if reason is None:
                cache.setdefault(t, sig)  # type: ignore[arg-type]  # checked: not None
                out.append(t)
                continue
            refused.add(t)
            self.rejected[f"{what}_refused"] += 1
            print(f"{self.label}: resilience: refused {describe(a, v, s)} carried by robot {sender}: {reason}",
                  file=sys.stderr, flush=True)
        return out

    def _certificate(self, robot: int) -> bytes:
        """The certificate carried for accuser ``robot``: the one taken from the estimates (or this robot's own);
        a forger without it carries the accuser's certificate from the certs directory where it can read it
        (a loopback run), else its own."""
        assert self.verifier is not None and self.signer is not None
        der = self.verifier.certificate(robot)
        if der is not None:
            return der
        pem = self._secure_dir / f"{security.agent_identity(robot)}.pem" if self._secure_dir else None
        if pem is not None and pem.is_file():
            from cryptography import x509  # only a forger gets here
            from cryptography.hazmat.primitives import serialization
            return x509.load_pem_x509_certificate(pem.read_bytes()).public_bytes(serialization.Encoding.DER)
        return self.signer.certificate

    def _authentic(self, sender: int, r: wire.EstimateRes) -> list[tuple[int, int, int]]:
        """The accusations of ``r`` (from ``sender``) whose accuser's signature checks; the others are dropped and
        logged once each. A pair this robot already knows is not checked again (Accuser.merge skips it), as the
        simulator's :meth:`formation.sim.simulator.SimBlocklist._authentic`."""
        assert self.acc is not None
        known = self.acc.knowledge[0]
        return self._signed(sender, r.acc, r.sig, r.certs, "accusation", self._sigs, self._refused,
                            lambda a, v, s: (a - 1, v - 1) in known,
                            lambda a, v, s: f"the accusation of robot {v} by robot {a} at step {s}")

    def command(self, u: np.ndarray, step: int) -> np.ndarray:
        if self.avoidance and self.sc.dim == 2:
            rel = self.proximity[step] if step in self.proximity else None
            if rel is not None and len(rel):
                u = u + repulsive_velocity(rel, self.threshold, AVOIDANCE_GAIN)
        return u

    # ------------------------------------------------------------------ start-up
    def peers(self) -> list[str]:
        """The world, the orchestrator and every robot ever linked to this one in the schedule."""
        others: set[int] = set()
        for _, g in self.sc.schedule.graphs():
            others |= {b for a, b in g.links() if a == self.i} | {a for a, b in g.links() if b == self.i}
        return [keys.WORLD_ROLE, keys.ORCHESTRATOR_ROLE, *(keys.agent_role(j) for j in sorted(others))]

    def join_peers(self) -> list[str]:
        """A joining robot waits (a little: :meth:`bus.node.Node.join`) for the world, the orchestrator and its
        neighbours up at its join step (real time: now), the warm start's sources."""
        out = [keys.WORLD_ROLE, keys.ORCHESTRATOR_ROLE]
        k = self.join_step if self.options.clock == "sim" or self.start is None else self._current_step()
        if k is not None:
            state = self._state(min(k, self.sc.n_steps))
            out += [keys.agent_role(j) for j in sorted(self._senders(state, self.i)) if j not in state.down]
        return out

    def auto_join_step(self) -> int:
        """Started after the run began (a container or host that came back): the step to join at.

        At the restart step of this robot's newest crash in the schedule (the
        team waits there in lockstep); in real time, the coming step if that
        has passed. In lockstep with no crash of ours in the schedule, wait for
        the orchestrator's supervisor to schedule one.
        """
        deadline = time.monotonic() + self.options.startup_timeout
        while True:
            crashes = [c for c in self.sc.schedule.crashes if c.agent == self.i and c.restart < float("inf")]
            if crashes:
                latest = max(crashes, key=lambda c: c.at)
                self._auto_warm = latest.warm
                step = first_step(latest.restart, self.sc.dt)
                if self.options.clock == "real":
                    step = max(step, self._current_step() + 1)
                return step
            if self.options.clock == "real":
                return self._current_step() + 1
            if time.monotonic() > deadline:
                raise NodeError("the run has already started and no restart of this robot is scheduled "
                                "(start the orchestrator with --restart on-failure)")
            self.wait_mail(0.2)
            self.query_run()

    def on_schedule(self) -> None:
        self._max_delay = self.sc.schedule.max_delay
        keep = max(self._max_delay, HISTORY_STEPS) + 2  # a delayed link needs the estimates of k - m
        for box in self.inbox.values():
            box.keep = keep
        if self.det is not None:
            self.arm = ArmClock(self.sc.schedule, self.sc.dt)  # restarts in the schedule re-arm the detector
        self._jitter_links = any(f.kind == "jitter" for f in self.sc.schedule.faults)

    # ------------------------------------------------------------------ loops
    def desired(self, step: int) -> Desired:
        return self._desired.at(step)

    def loop(self) -> None:
        freeze_heap()  # start-up's objects out of the collector's way (bus.process.freeze_heap)
        if self.join_step is None:
            k0, xhat = 0, self.sc.initial_estimate_array()[self.idx]
        else:
            k0 = self.join_step
            if self.options.clock == "real":  # at its restart step, or now if that has passed
                k0 = max(k0, self._current_step() + 1)
            xhat = self._restart_estimate(k0)
            if self.acc is not None:  # catches up on the team's accusations (agents.accuse.Accuser.reset)
                self.acc.reset(0, k0)
        self._start_step = k0
        if self.options.clock == "sim":
            self.run_lockstep(xhat, k0)
        else:
            self.run_realtime(xhat, k0)

    def _state(self, k: int) -> LinkState:
        return self.sc.schedule.state_at(self.sc.time(k))

    def _down(self, k: int) -> bool:
        return self.i in self._state(k).down

    def park(self, k: int) -> None:
        """Down by the schedule from step k: publish nothing more, wait to be killed (or stopped)."""
        print(f"{self.label}: down from step {k} by the schedule; waiting to be stopped", file=sys.stderr, flush=True)
        deadline = time.monotonic() + self.options.startup_timeout
        while time.monotonic() < deadline:
            self.wait_mail(0.5)
        raise StopRun(f"down from step {k} by the schedule, and nobody stopped this process")

    def _enter_step(self, k: int) -> LinkState:
        """Step k: subscriptions for it and a few steps ahead; the link state of step k."""
        sc = self.sc
        with self._status_lock:
            self.step = k
        state = self._state(k)
        self.epoch = state.epoch
        ahead = self._state(min(k + SUBSCRIBE_LOOKAHEAD_STEPS, sc.n_steps))
        last = self._entered_states
        if last is None or state is not last[0] or ahead is not last[1]:  # a link state (immutable) changed
            self._entered_states = (state, ahead)
            self.set_subscriptions(self._senders(state, self.i) | self._senders(ahead, self.i))
        return state

    def _expected(self, k: int, state: LinkState | None = None) -> dict[int, int]:
        """Neighbour -> the step of its estimate that crosses to us at step k (the schedule's rule); ``state``:
        step k's link state, if the caller has it."""
        sc = self.sc
        if state is None:
            state = self._state(k)
        senders = self._sorted_senders(state)
        if not (state.down or state.loss or state.delays or state.bursts):
            # Nothing is down, lost or delayed: every neighbour's estimate of k crosses.
            return dict.fromkeys(senders, k)
        out = {}
        for j in senders:
            if j in state.down:
                self.counters.down += 1
                continue
            source = sc.schedule.crossing(j, self.i, k, sc.dt, sc.seed)
            if source is None:
                self.counters.lost += 1
            else:
                out[j] = source
        return out

    def run_lockstep(self, xhat: np.ndarray, k0: int = 0) -> None:
        sc, i = self.sc, self.i
        K = sc.n_steps
        self.wait_permit(k0)
        state = self._enter_step(k0)
        if i in state.down:
            self.park(k0)
        self.publish_estimate(k0, xhat)
        for k in range(k0, K):
            # step k's link state, taken after its permit (no mail is read between _enter_step and here)
            expected = self._expected(k, state)
            got = self._wait_step(k, expected)
            xhat, u = self.advance(k, xhat, got, expected, self.pose[k], sc.dt)
            cmd = wire.encode_cmd(i, k, sc.time(k), self.command(u, k))
            self.wait_permit(k + 1)
            state = self._enter_step(k + 1)
            # The command and the next estimate go out back to back: puts in a
            # burst share Zenoh's wake-ups of its sending thread, and one write
            # of the record (unless the robot parks in between).
            down = i in state.down
            self.pub_cmd.put(cmd, more=not down)
            self.sent_cmds[k] = cmd
            drop_before(self.sent_cmds, k - OWN_HISTORY_STEPS + 1)
            if down:
                self.park(k + 1)
            self.publish_estimate(k + 1, xhat)

    def advance(self, k: int, xhat: np.ndarray, got: dict[int, np.ndarray], sources: dict[int, int],
                pose: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Step k of (11) and (17) with the neighbour estimates ``got`` (of the steps ``sources``).

        Without FDI, :func:`agents.observer.agent_step`. With it, the step
        order of :mod:`agents.fdi`: merge the exclusions the estimates carry,
        bring those due into force, then :func:`agents.fdi.agent_fdi_step`.
        """
        if self.acc is not None:
            return self._advance_blocklist(k, xhat, got, sources, pose, dt)
        neighbours = [got[j] for j in sorted(got)]
        det, sc = self.det, self.sc
        trim = self.trim
        if det is None:
            if trim is not None:  # [resilience] trimmed: the W-MSR term, as the simulator's
                return trimmed_agent_step(xhat, neighbours, [j - 1 for j in sorted(got)], self.idx, pose,
                                          self.desired(k), sc.gains, dt, trim, self.anchor)
            return agent_step(xhat, neighbours, self.idx, pose, self.desired(k), sc.gains, dt)
        for j in sorted(got):
            carried = self._carried.get(j, {}).get(sources[j])
            if carried:
                det.merge(0, carried)
        self._false_exclusions(k)
        events = det.enter(k)
        assert self.arm is not None and sc.fdi is not None  # set with the detector
        judging = k >= self._quiet_until and self.arm.judging(k, sc.fdi.arm_after, self._start_step)
        if trim is None:
            total, count = sum_neighbours(xhat, neighbours), len(neighbours)
        else:  # the trimmed sum of differences, no neighbour counted (agents.observer.trimmed_agent_step)
            total, count = (trimmed_consensus_one(xhat, neighbours, [j - 1 for j in sorted(got)], trim, self.anchor),
                            0)
        nxt, u, judged = agent_fdi_step(det, k, xhat, total, count, self.idx,
                                        pose, self.desired(k), self.desired_team, sc.gains, dt,
                                        _up_mask(self._state(k)), judging)
        events += judged
        self._z_prev = det.z[0]  # a fresh array each step (Detector._judge_one)
        if events:
            self.report_fdi(events)
        return nxt, u

    def _advance_blocklist(self, k: int, xhat: np.ndarray, got: dict[int, np.ndarray], sources: dict[int, int],
                           pose: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Step k with ``[resilience]`` blocklist: the order of :mod:`agents.accuse` as the simulator runs it
        (:class:`formation.sim.simulator.SimBlocklist`): merge what the estimates of k that crossed carry, the
        liar's own false accusations, the blocklistings due, the detector on those estimates; then (11) and (17)
        without the senders blocklisted, over the team without them (re-planned as ``exclude`` does)."""
        acc, sc, det = self.acc, self.sc, self.det
        assert acc is not None and self.acc_arm is not None  # set together
        n, d = sc.n_agents, sc.dim
        fdi_events: list[FdiEvent] = []
        held = False
        if det is not None:  # [fdi] beside: the exclusions first (none from a sender blocklisted before k)
            for j in sorted(got):
                excl = self._carried.get(j, {}).get(sources[j])
                if excl and not acc.blocked[0, j - 1]:
                    if self.verifier is not None and det.quorum is not None:  # --secure: signed announcements
                        signed = self._fdi_in.get(j, {}).get(sources[j])
                        excl = (tuple(self._authentic_claims(j, signed, self._res_in.get(j, {}).get(sources[j])))
                                if signed is not None else ())
                    det.merge(0, excl)
            self._false_exclusions(k)
            # restarted at k: its announcements count once it has caught up on the blocklist (below), or a liar
            # the team blocklisted before its announcement's effect step would count for it alone
            held = self.join_step is not None and k == self._start_step
            fdi_events = [] if held else det.enter(k, blocked=acc.blocked)
        fresh = self._judged(k, got, sources)
        carried = {j: self._res_in.get(j, {}).get(k) for j in fresh}
        for j in fresh:
            r = carried[j]
            if r is not None and r.acc and not acc.blocked[0, j - 1]:
                taken = r.acc if self.verifier is None else self._authentic(j, r)
                acc.merge(0, [(a - 1, v - 1, s) for a, v, s in taken], k)
        for liar, accused in sc.false_accusations(k):
            if liar == self.i:
                acc.announce(0, accused - 1, k)
        for liar, accuser, accused in sc.forged_accusations(k):
            if liar == self.i:
                acc.forge(0, accuser - 1, accused - 1, k)
        events = acc.enter(k)
        if det is not None and held:
            fdi_events = det.enter(k, blocked=acc.blocked)
        published = np.zeros((n, n, d))
        crossing = np.zeros((1, n), dtype=bool)
        excuses: list[Excuse] = [NO_EXCUSE] * n
        for j in fresh:
            if acc.blocked[0, j - 1]:
                continue
            published[j - 1] = fresh[j]
            crossing[0, j - 1] = True
            r = carried[j]
            if r is not None:
                (a1, z1), (a2, z2) = r.top
                excuses[j - 1] = ((a1 - 1, z1), (a2 - 1, z2))
        judging = np.array([self.acc_arm.judging(k, acc.params.arm_after, self._start_step)])
        faulty = det.isolated | det.excluded if det is not None else None  # FDI's isolations back an excuse
        events += acc.observe(k, published, xhat[None], pose[None], crossing, excuses, judging, faulty)
        if events:
            self.report_accusations(events)
        blocked = acc.blocked_set(0)
        keep = [j for j in sorted(got) if j - 1 not in blocked]
        neighbours = [got[j] for j in keep]
        trim = self.trim
        if det is not None:  # the FDI step over the team without the robots excluded or blocklisted
            return self._fdi_blocklist_step(k, xhat, neighbours, keep, blocked, pose, dt, fdi_events)
        if not blocked:
            if trim is not None:
                return trimmed_agent_step(xhat, neighbours, [j - 1 for j in keep], self.idx, pose, self.desired(k),
                                          sc.gains, dt, trim, self.anchor)
            return agent_step(xhat, neighbours, self.idx, pose, self.desired(k), sc.gains, dt)
        if trim is None:
            total, count = sum_neighbours(xhat, neighbours), len(neighbours)
        else:
            total, count = trimmed_consensus_one(xhat, neighbours, [j - 1 for j in keep], trim, self.anchor), 0
        team = np.ones(n, dtype=bool)
        team[sorted(blocked)] = False
        innovation = residual(xhat, total, count, self.idx, pose, sc.gains.ko)
        return excluding_step(xhat, innovation, self.idx, team, self.desired_team(blocked, k), sc.gains, dt)

    def _judged(self, k: int, got: dict[int, np.ndarray], sources: dict[int, int]) -> dict[int, np.ndarray]:
        """The senders' estimates of step k that the accusation detector judges at k (sender -> estimate).

        Those used at k, of step k: a delayed link's older estimate is not judged. In real time a sender whose
        slot comes before this robot's has already published its estimate of k + 1 when this robot steps k, and
        that newest one is what the observer uses; its estimate of k, a slot old and still in the inbox, is
        the one judged against this robot's own of k. Judging only the estimates used at k left in real time
        each robot one judged sender or none (the phases order the slots by id), and no liar was ever accused.
        """
        real = self.options.clock == "real"
        judged = {}
        for j in sorted(got):
            if sources[j] == k:
                judged[j] = got[j]
            elif real and sources[j] > k and k in (box := self.inbox[j]):
                judged[j] = box[k]
        return judged

    def _false_exclusions(self, k: int) -> None:
        """A liar's false FDI announcements at k (``false_fdi``), where the simulator makes them (SimFdi.begin)."""
        if self.sc.robot_faults and self.det is not None:
            for liar, target in self.sc.false_exclusions(k):
                if liar == self.i:
                    self.det.announce(k, 0, target - 1)
            for liar, announcer, target in self.sc.forged_exclusions(k):  # forge_fdi: in other robots' names
                if liar == self.i:
                    self.det.forge(k, 0, announcer - 1, target - 1)

    def _fdi_blocklist_step(self, k: int, xhat: np.ndarray, neighbours: list[np.ndarray], keep: list[int],
                            blocked: frozenset[int], pose: np.ndarray, dt: float, events: list[FdiEvent]
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Step k with ``[fdi]`` beside the blocklist: :func:`agents.accuse.agent_fdi_blocklist_step` on the
        senders not blocklisted (``keep``), as :meth:`advance` runs :func:`agents.fdi.agent_fdi_step`."""
        det, sc = self.det, self.sc
        assert det is not None and self.arm is not None and sc.fdi is not None  # set with the detector
        judging = k >= self._quiet_until and self.arm.judging(k, sc.fdi.arm_after, self._start_step)
        if self.trim is None:
            total, count = sum_neighbours(xhat, neighbours), len(neighbours)
        else:
            total, count = trimmed_consensus_one(xhat, neighbours, [j - 1 for j in keep], self.trim, self.anchor), 0
        nxt, u, judged = agent_fdi_blocklist_step(det, blocked, k, xhat, total, count, self.idx, pose,
                                                  self.desired(k), self.desired_team, sc.gains, dt,
                                                  _up_mask(self._state(k)), judging)
        events += judged
        self._z_prev = det.z[0]
        if events:
            self.report_fdi(events)
        return nxt, u

    def report_accusations(self, events: list[AccuseEvent]) -> None:
        """Each accusation or blocklisting on ``<ns>/agent/<i>/fdi`` (an ``fdi`` message of event ``accused`` or
        ``blocklisted``: for the record, the panel and the live view), and a log line."""
        assert self.pub_fdi is not None  # declared with the accuser
        for e in events:
            self.pub_fdi.put(wire.encode_fdi(self.i, e.step, self.sc.time(e.step), e.event, e.target, e.z, 0.0))
            print(f"{self.label}: resilience: {e.event} robot {e.target} at step {e.step} "
                  f"(t = {self.sc.time(e.step):.2f} s, z = {e.z:.2f})", file=sys.stderr, flush=True)

    def desired_team(self, excluded: frozenset[int], k: int) -> Desired:
        """The desired tasks at step k of the team without ``excluded`` (re-planned once per team)."""
        got = self._desired_team.get(excluded)
        if got is None:
            got = self._desired_team[excluded] = self.sc.desired_team(self.sc.times(), excluded)
        return got.at(k)

    def report_fdi(self, events: list[FdiEvent]) -> None:
        """Each event on ``<ns>/agent/<i>/fdi`` (for the record, the panel and the live view), and a log line."""
        assert self.pub_fdi is not None  # declared with the detector
        for e in events:
            self.pub_fdi.put(wire.encode_fdi(self.i, e.step, self.sc.time(e.step), e.event, e.target, e.z,
                                             e.residual, e.fhat or None))
            print(f"{self.label}: fdi: {e.phrase()} at step {e.step} (t = {self.sc.time(e.step):.2f} s, z = {e.z:.2f})",
                  file=sys.stderr, flush=True)

    def _have(self, k: int, expected: dict[int, int]) -> tuple[bool, dict[int, np.ndarray]]:
        inbox = self.inbox
        got: dict[int, np.ndarray] = {}
        for j, src in expected.items():
            box = inbox.get(j)
            if box is not None and src in box.items:
                got[j] = box.items[src]
        ok = len(got) == len(expected) and k in self.pose
        if ok and self.avoidance:
            ok = k in self.proximity
        return ok, got

    def _wait_step(self, k: int, expected: dict[int, int]) -> dict[int, np.ndarray]:
        """Wait for what step k needs; returns the neighbour estimates (``expected`` shrinks only by the schedule).

        Lockstep leaves a neighbour out only when the schedule says so: one
        whose estimate does not come (cut off, its token gone, restarting,
        slow) is waited for, and asked for again on its queryable, however
        long that takes (:func:`bus.lockstep.hold_step`; :meth:`bus.node.Node.holding` says so in the log).
        A crash the supervisor records for a robot that died arrives as a new
        schedule, which takes it out.
        """
        restarts = self.sc.schedule.restarts(k, self.sc.dt)  # {} but at a restart step
        restarting = bool(restarts) and any(j in restarts for j in expected)
        got: dict[int, np.ndarray] = {}

        def rescheduled() -> None:  # the supervisor's crash of a robot that died
            down = self._state(k).down
            for j in [j for j in expected if j in down]:
                del expected[j]
                self.counters.down += 1

        def ready() -> bool:
            nonlocal got
            ok, got = self._have(k, expected)
            return ok

        def wanted() -> dict[str, int]:
            mail = {self._source_of(j): 1 for j in expected if j not in got}
            if k not in self.pose:
                mail["pose"] = 1
            if self.avoidance and k not in self.proximity:
                mail["proximity"] = 1
            return mail

        hold_step(self, k, ready=ready, lacking=lambda: self._lacking(k, expected, got),
                  ask=lambda: self._query_missing(k, {j: src for j, src in expected.items() if j not in got}),
                  wanted=wanted, requery_s=QUERY_AFTER_S if restarting else HOLD_QUERY_S,
                  rescheduled=rescheduled, version=self.schedule_version)
        return got

    def _lacking(self, k: int, expected: dict[int, int], got: dict[int, np.ndarray]) -> str:
        """What step k still lacks, for the hold's log line."""
        what = [f"robot {j}'s estimate" + ("" if self.robot_alive(j) else " (no sign of it)")
                for j in sorted(expected) if j not in got]
        if k not in self.pose:
            what.append("its pose" + ("" if self.peer_alive(keys.WORLD_ROLE) else " (no sign of the world)"))
        if self.avoidance and k not in self.proximity:
            what.append("its proximity reading")
        return "waiting for " + ", ".join(what)

    def _query_missing(self, k: int, missing: dict[int, int]) -> None:
        """Ask the queryables for what step k still lacks (a subscription that came up late, a joiner)."""
        for j, src in missing.items():
            for reply in self.session.get(keys.estimate_selector(self.ns, j, src), timeout=0.5):
                if reply.ok is not None:
                    self.counters.queried += 1
                    self._on_estimate(j, reply.ok.payload.to_bytes(), time.time_ns(), None, asked=src)
        asks: list[tuple[str, Callable[[bytes], None]]] = []
        if k not in self.pose:
            asks.append((keys.pose_selector(self.ns, self.i, k), self._on_pose))
        if self.avoidance and k not in self.proximity:
            asks.append((keys.proximity_selector(self.ns, self.i, k), self._on_proximity))
        for selector, on_reply in asks:
            for reply in self.session.get(selector, timeout=0.5):
                if reply.ok is not None:
                    on_reply(reply.ok.payload.to_bytes())

    # ------------------------------------------------------------------ restarts
    def _current_step(self) -> int:
        assert self.start is not None  # real time: only after the start
        return max(int((time.time() - float(self.start["t"])) // self.sc.dt), 0)

    def _restart_estimate(self, k: int) -> np.ndarray:
        """A restarted robot's estimate at step k: a neighbour's (warm) or the initial rule (cold)."""
        sc = self.sc
        source = None
        warm = self.options.warm if self._auto_warm is None else self._auto_warm
        if warm:
            if self.options.clock == "sim":
                source = sc.schedule.warm_source(self.i, k, sc.dt)
            else:
                state = self._state(k)
                source = next((j for j in sorted(state.graph.neighbours(self.i))
                               if undirected((self.i, j)) not in state.dropped
                               and self.robot_alive(j)), None)
        if source is not None:
            estimate = self._warm_from(source, k if self.options.clock == "sim" else None)
            if estimate is not None:
                if self.det is not None:  # and the exclusions it knew (agents.fdi: a warm restart's knowledge)
                    signed = self._warm_fdi
                    if self.verifier is not None and self.det.quorum is not None:  # --secure: checked as carried
                        self.det.merge(0, self._authentic_claims(source, signed, self._warm_res)
                                       if signed is not None else ())
                    else:
                        self.det.merge(0, self._warm_knowledge)
                print(f"{self.label}: warm restart at step {k} from robot {source}'s estimate",
                      file=sys.stderr, flush=True)
                return estimate
        fresh = sc.cold_estimate(self.i, lambda: self._pose_of(k))
        print(f"{self.label}: cold restart at step {k}", file=sys.stderr, flush=True)
        return fresh

    def _warm_from(self, j: int, step: int | None) -> np.ndarray | None:
        """Robot j's estimate of ``step`` (lockstep: wait for it) or its newest (real time: asked for during
        :data:`WARM_QUERY_S` at most)."""
        deadline = time.monotonic() + (self.options.startup_timeout if step is not None else WARM_QUERY_S)
        selector = keys.estimate_selector(self.ns, j, step) if step is not None else keys.estimate_key(self.ns, j)
        self._warm_knowledge = ()
        self._warm_fdi = None
        self._warm_res = None
        while True:
            if step is not None and j in self.inbox and step in self.inbox[j]:
                self._warm_knowledge = self._carried.get(j, {}).get(step, ())
                self._warm_fdi = self._fdi_in.get(j, {}).get(step)
                self._warm_res = self._res_in.get(j, {}).get(step)
                return self.inbox[j][step].copy()
            for reply in self.session.get(selector, timeout=0.5):
                if reply.ok is None:
                    continue
                try:
                    est = wire.decode_estimate(reply.ok.payload.to_bytes(), sender=j, n_agents=self.sc.n_agents,
                                               dim=self.sc.dim, max_bytes=self.est_limit)
                except wire.MessageError as exc:
                    self.reject(exc.reason, f"robot {j}'s queryable", exc)
                    continue
                if step is None or est.step == step:
                    self.counters.queried += 1
                    if est.fdi is not None:
                        self._warm_knowledge = _exclusions_in(est.fdi)
                        self._warm_fdi = est.fdi
                        self._warm_res = est.res
                    return est.array.copy()
            if time.monotonic() > deadline:
                return None  # no answer: cold it is
            if step is None and not self.robot_alive(j):
                return None  # real time: the source went meanwhile
            self.wait_mail(0.05, {f"est/{j}": 1})  # then ask again (a get with no queryable returns at once)

    def _pose_of(self, k: int) -> np.ndarray:
        deadline = time.monotonic() + self.options.startup_timeout
        while True:
            if k in self.pose:
                return self.pose[k]
            if self.options.clock == "real" and self.pose:
                return self.pose.latest()
            for reply in self.session.get(keys.pose_selector(self.ns, self.i, k), timeout=0.5):
                if reply.ok is not None:
                    self._on_pose(reply.ok.payload.to_bytes())
            if time.monotonic() > deadline:
                raise NodeError(f"no pose for step {k} after {self.options.startup_timeout:g} s")
            self.wait_mail(0.05, {"pose": 1})

    def run_realtime(self, xhat: np.ndarray, k0: int = 0) -> None:
        sc, i, seed, dt = self.sc, self.i, self.sc.seed, self.sc.dt
        assert self.start is not None  # the loop runs after the start
        t0 = float(self.start["t"])
        K = sc.n_steps
        self.publish_estimate(k0, xhat)
        k = k0
        last_pose: np.ndarray | None = None
        late_end = False  # the step before ended past half its period
        joining = k0 > 0  # a joiner's first slots went by while it joined: counted, not the machine's overload
        ph = self.phases = phases.from_env(REALTIME_PHASES)  # None unless FORMATION_PHASES=1 (bus.phases)
        shed_ok = False  # the step before read only each neighbour's newest estimate (no delay, loss, jitter, ...)
        subscribed: LinkState | None = None  # the link state whose senders the subscriptions are for
        while k < K:
            slot = t0 + (k + self.phase) * dt
            if shed_ok and time.time() - slot >= dt:  # a whole period late already: shed the rings' backlog
                self._shed_backlog()
            self.sleep_until(slot)
            if ph is not None:
                ph.mark("wake+mail")
            now = time.time()
            k, late_slots = catch_up(k, slot, now, dt, K)
            if late_slots > 0:  # we fell behind: one step at the current slot, the ones between dropped
                self.counters.deadline_missed += late_slots
                slot = t0 + (k + self.phase) * dt  # the slot of the step that runs: its end is judged against it
            skipped = 0 if joining else late_slots  # what bus.overload counts as missed
            joining = False
            with self._status_lock:
                self.step = k
            sc = self.sc  # the schedule in force may have changed
            state = self._state(k)
            if i in state.down:
                self.park(k)
            self.epoch = state.epoch
            senders = self._sorted_senders(state)
            if state is not subscribed:  # a link state is immutable: its senders change only with it
                subscribed = state
                self.set_subscriptions(senders)
            t_now = now - t0
            plain = not (state.down or state.loss or state.delays or state.bursts)  # every link delivers, undelayed
            shed_ok = plain and not state.jitter  # the newest estimate of each neighbour is all this step reads
            left_out = self.counters.stale + self.counters.missing
            got: dict[int, np.ndarray] = {}
            sources: dict[int, int] = {}
            for j in senders:
                if j in state.down or not self.robot_alive(j):
                    self.counters.down += 1
                    continue
                box = self.inbox.get(j)
                if not box:
                    self.counters.missing += 1
                    continue
                s = box.latest_step()
                sent_t = self.inbox_t[j]
                if state.jitter and (jit := state.jitter_ms(j, i)):
                    jittered = self._jittered_step(j, s, jit, now)
                    if jittered is None:
                        self.counters.missing += 1
                        continue
                    s = jittered
                    sent_t = sc.time(s)
                if not plain and not state.delivered(j, i, s, seed):
                    self.counters.lost += 1
                    continue
                if t_now - sent_t > self.max_age:
                    self.counters.stale += 1
                    continue
                if not plain:
                    s -= state.delay(j, i)
                    if s not in box:
                        self.counters.missing += 1
                        continue
                got[j], sources[j] = box[s], s
            if self.pose:
                last_pose = self.pose.latest()
            if ph is not None:
                ph.mark("inputs")
            if last_pose is None:
                self.counters.missing += 1
                self.note_periods(skipped, 1)
                k += 1
                continue
            if self.det is not None:
                self._note_trouble(k, late_slots > 0 or self.counters.stale + self.counters.missing > left_out
                                   or not self.pose or self.pose.latest_step() < k - 1 or late_end)
            if ((not self.pose or k - self.pose.latest_step() > self.blind_steps)
                    and time.monotonic() - self.pose_arrived > self.max_age):
                # The world has been silent longer than max_age (frozen, cut off): no newer pose has arrived for
                # that long. Hold the estimate and stop, as the world's motor watchdog stops a body whose commands
                # went stale. Stepping on the old pose would integrate motion that does not happen and send
                # commands the world then applies in its catch-up burst: a 4 s freeze set the team back 7 s, not
                # 4 (docs/protocol.md, real time). Silence is judged by arrival, not by the pose's step alone: a
                # world whose poses come every period but some steps late (a slow link after a heal) is not
                # silent, and holding then stranded a restarted robot in the container tests.
                self.counters.blind += 1
                u = np.zeros(sc.dim)
            else:
                xhat, u = self.advance(k, xhat, got, sources, last_pose, dt * (1 + max(late_slots, 0)))
            if ph is not None:
                ph.mark("step")
            seen = self.proximity.latest_step() if self.proximity else -1
            # more: the estimate's record write below hands both to the OS
            self.pub_cmd.put(wire.encode_cmd(i, k, sc.time(k), self.command(u, seen)), more=True)
            if ph is not None:
                ph.mark("cmd")
            k += 1
            self.publish_estimate(k, xhat)
            if ph is not None:
                ph.mark("estimate")
            late_end = time.time() > slot + 0.5 * dt
            if late_end:
                self.counters.deadline_missed += 1
            self.note_periods(skipped + late_end, 0 if late_end else 1)
            if ph is not None:
                ph.mark("rest")
                ph.period()

    def _shed_backlog(self) -> None:
        """Real time, a robot a whole period late before it wakes: of each polled ring (the pose, each
        neighbour's estimate) only the newest sample is taken; the older ones are dropped without being
        decoded (counted ``shed`` in the log's last line). A late robot then does less work than an on-time
        one instead of more: it reads the newest of everything, which is all a plain step reads
        (:meth:`run_realtime` sheds only after such a step)."""
        put = zenoh.SampleKind.PUT
        now = time.time_ns()
        for source, handler, max_bytes, take in tuple(self._polled.values()):
            if take is None:
                continue  # not read by its newest alone (the proximity ring, the mailbox's messages)
            newest = None
            while (sample := handler.try_recv()) is not None:
                if sample.kind == put:
                    self.shed += newest is not None
                    newest = sample
            if newest is None:
                continue
            if len(newest.payload) > max_bytes and self.oversize(source, len(newest.payload), max_bytes):
                continue
            att = newest.attachment
            take(newest.payload.to_bytes(), now, att.to_bytes() if att is not None else None)

    def _jittered_step(self, j: int, newest: int, max_ms: float, now: float) -> int | None:
        """Real time, a jittery link: the newest estimate of j that arrived at least its jitter ago
        (``topology.schedule.jitter_s``), or None."""
        arrived = self._arrival.get(j, {})
        box = self.inbox[j]
        now_ns = int(now * 1e9)
        for s in range(newest, newest - box.keep - 1, -1):
            at = arrived.get(s)
            if at is not None and s in box and at + int(jitter_s(self.sc.seed, j, self.i, s, max_ms) * 1e9) <= now_ns:
                return s
        return None

    def _note_trouble(self, k: int, troubled: bool) -> None:
        """Real time: whether this step ran late (a skipped slot, or the step before ended past half its period),
        left a neighbour's estimate out as stale or missing, or had only an old pose. When more than
        :data:`FDI_TROUBLE_SHARE` of the last :data:`OVERLOAD_WINDOW_S` of steps were, the machine is overloaded:
        the residual then measures the machine, not the team, and the robot does not judge until two filter
        time constants after (``docs/protocol.md``, "Fault detection"). Lockstep never gets here."""
        window = self._trouble
        window.append(troubled)
        self._troubled += troubled
        if len(window) > (window.maxlen or 0) - 1:  # the window is built with a maxlen
            self._troubled -= window[0]
        if self._troubled > FDI_TROUBLE_SHARE * len(window):
            fdi = self.sc.fdi
            assert fdi is not None  # only a robot with a detector notes trouble
            self._quiet_until = max(self._quiet_until, k + int(math.ceil(2 * fdi.filter / self.sc.dt)))
            self.fdi_held += 1

    def report(self) -> str:
        held = f", fdi judging held {self.fdi_held} times" if self.det is not None and self.fdi_held else ""
        phased = f"; {self.phases.line()}" if self.phases is not None else ""
        shed = f", shed {self.shed} samples of a backlog" if self.shed else ""
        return (f"step {self.step}, counters {self.counters.__dict__}, rejected {dict(self.rejected)}{held}{shed}"
                f"{phased}")


def main(spec: str | None, robot: str | None, opts: AgentOptions, net: NetOptions) -> int:
    """Run one robot until the orchestrator says stop; returns the exit code.

    ``spec`` None: the scenario comes from the orchestrator (``<ns>/scenario``);
    a file or a built-in name is checked against it.
    """
    def make(session: zenoh.Session) -> Agent:
        sc = resolve_scenario(session, net.namespace, spec, robot, opts.startup_timeout)
        if not 1 <= opts.robot_id <= sc.n_agents:
            raise NodeError(f"robot {opts.robot_id} does not exist (robots are 1..{sc.n_agents})")
        return Agent(session, sc, opts, net.namespace, secure=net.secure)

    return run_node(f"robot {opts.robot_id}", net, make, identity=security.agent_identity(opts.robot_id),
                    spec=spec, robot=robot, timeout=opts.startup_timeout)


@click.command("agent")
@child_options
@click.option("--id", "robot_id", type=int, required=True, help="This robot's id, 1..N.")
@click.option("--max-age", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Real time: staleness limit of neighbour estimates [s] (default 3 dt).")
@click.option("--phase", type=click.FloatRange(0.0, 0.95), default=None,
              help="Real time: when the robot acts after the world's tick, as a fraction of dt "
                   "(default: spread over 0.1..0.8 by robot id, so robots do not all wake at once).")
@zenoh_options
def cli(scenario: str | None, robot_id: int, clock: Literal["sim", "real"], robot: str | None, step_timeout: float,
        max_age: float | None, phase: float | None, startup_timeout: float, parent_pid: int | None,
        join_step: int | None, cold: bool, log_file: str | None, orphan_timeout: float | None,
        record_dir: str | None, **net_kwargs: object) -> None:
    """One robot process: its own Zenoh peer, observer (11) and controller (17).

    SCENARIO is a built-in name or a TOML file; without it the robot takes the
    scenario the orchestrator serves (a robot on another host).
    """
    install_sigterm_handler()
    tee_stderr(log_file)
    sc = load_child_scenario(scenario, robot)  # a bad file or id fails here, before any session
    if parent_pid is not None and clock == "real":  # lockstep has no deadline: the world waits for us
        # before any thread starts (the orchestrator always gives the scenario; without it, the old fixed nice)
        lower_priority(spawned_robot_nice(sc.n_agents, os.cpu_count(), sc.dt, world_above=may_raise_priority())
                       if sc is not None else MAX_ROBOT_NICE)
    if sc is not None and not 1 <= robot_id <= sc.n_agents:
        raise click.BadParameter(f"robot {robot_id} does not exist (robots are 1..{sc.n_agents})",
                                 param_hint="--id")
    if sc is not None and join_step is not None and join_step >= sc.n_steps:
        raise click.BadParameter(f"step {join_step} is not before the last step ({sc.n_steps})",
                                 param_hint="--join-step")
    opts = AgentOptions(robot_id=robot_id, clock=clock, step_timeout=step_timeout, max_age=max_age,
                        startup_timeout=startup_timeout, phase=phase, parent_pid=parent_pid,
                        join_step=join_step, warm=not cold, orphan_timeout=orphan_timeout, record_dir=record_dir)
    sys.exit(main(scenario, robot, opts, NetOptions.from_click(net_kwargs)))
