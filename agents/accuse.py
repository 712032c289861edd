r"""Accusations of lying robots and a blocklist with a quorum (issue 31, parts 1 and 2).

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock. The state of R
observers (R = N in the simulator and the evaluation, 1 in a robot process),
stepped by the caller in the order below.

Threat model: at most F robots lie. A liar publishes any estimate on its own
key and announces any accusation, but it publishes one estimate a step that
all its neighbours read (it cannot tell them different things), and it cannot
announce an accusation under another robot's identity.

The disagreement (every robot i, every sender j whose estimate crossed at k)
--------------------------------------------------------------------------
.. math::
    v^{ij}_k = {}^j p_k - {}^i\hat x_k \quad\text{with block } i\text{ replaced by } {}^j p_{k,i} - y_{i,k},
    \qquad \bar v^{ij}_k = \bar v^{ij}_{k-1} + \alpha (v^{ij}_k - \bar v^{ij}_{k-1}),\ \alpha = dt/\tau

(:math:`{}^j p` what j published, :math:`y_i` robot i's measured position:
the one block it checks against a sensor). Its score is
:math:`z_{ij} = \max_b \|\bar v^{ij}_b\| / \theta_b` over the blocks of the
robots i has not blocklisted, :math:`\theta_b` =
``threshold_own`` for b = i and ``threshold_other`` otherwise.

Who stands out
--------------
Sender j stands out at robot i at step k iff

1. :math:`z_{ij} > 1`, and at least two senders crossed (one alone cannot be
   told from the robot's own error);
2. *dominance*: :math:`z_{ij} \ge \rho \max_{l \ne j} z_{il}` over i's other senders;
3. *not relayed*: :math:`z_{ij} \ge \rho\, E_{ij}`, with :math:`E_{ij}` the
   largest score j itself reports (it carries its two largest, with their
   senders, on its estimate) for a sender other than i. An honest relay one
   hop from a liar is pulled by the liar: robot i, one hop further, sees the
   relay stand out, but the relay sees the liar stand out more (the relay's
   own neighbours' disagreement explains its own), so robot i does not accuse
   the relay. A liar whose observer is the honest one reports its true,
   small disagreements and is accused by its neighbours while the lie is new.

An excuse (test 3) that alone has kept j from standing out for ``grace`` seconds holds only if something backs
it (:meth:`Accuser._backed`): the robot it names accused by a robot other than j or blocklisted, or, beside
``[fdi]``, j or that robot isolated by i's own FDI detector (a stuck robot's honest excuse is a fault's).

A sender that stands out ``persistence`` steps in a row while robot i judges
(``arm_after`` after the start and any restart, :class:`agents.fdi.ArmClock`,
and ``settle`` after a blocklisting came into force at i)
is *accused* by i: the accusation (i, j, k) joins i's knowledge.

The blocklist
-------------
Accusations flood with the estimates (:meth:`Accuser.merge`). Robot i takes
an accusation (a, v, s) at step k only if it is no older than the hops from a
to i plus ``slack`` (:func:`hops`): an accusation that an honest team floods
reaches every robot in time, and one that a liar releases late reaches none or
every robot in time alike. Robot i blocklists v once it knows accusations of v
from at least F + 1 distinct robots that it has not blocklisted: at the effect
step :math:`s_{(F+1)}` + ``horizon``, with :math:`s_{(F+1)}` the (F+1)-th
earliest of their steps. In lockstep every robot then learns the same
accusations before that step and blocklists v at the same step; F liars alone
never reach a quorum, so an honest robot is blocklisted only if an honest robot
accuses it (the rule above is what keeps that from happening, measured in
``benchmarks/resilience_eval.py``). From the effect step the robot leaves v's
estimates out of its observer and v out of its team.

The matching rule of Wardega, von Hippel, Tron, Nita-Rotaru and Li
("Byzantine resilience at swarm scale: a decentralized blocklist protocol from
inter-robot accusations", AAMAS 2023) reduces to this quorum when honest
robots never accuse each other: every accusation then has a liar at one end,
so the liars cover the accusation graph, and a robot accused by F + 1 robots
is in every cover of size F.

The step
--------
At every step k, a robot (or the simulator for every robot): merge the
accusations carried by the estimates that crossed (:meth:`Accuser.merge`),
bring due blocklistings into force (:meth:`Accuser.enter`), then
:meth:`Accuser.observe` with what crossed; its next estimate carries
:meth:`Accuser.carried` (its accusations) and :meth:`Accuser.excuse`.

A restart
---------
A robot that restarts at step k (:meth:`Accuser.reset` with k) knows no accusation, and the team's are older
than the freshness rule lets in. For ``horizon`` steps it *catches up*: it takes the accusations its neighbours
carry whatever their age, and :meth:`Accuser.enter` brings the quorums it then knows into force in the order of
their effect steps (an accuser blocklisted no longer counting after), so that it blocklists what the team did,
by the same quorum of F + 1 accusers: a liar, one accuser, cannot blocklist anyone by lying to it.

Beside fault detection
----------------------
With an ``[fdi]`` table too, a robot steps over the team without the robots it has excluded (FDI) or
blocklisted, re-planned over the union (:func:`agent_fdi_blocklist_step`, :func:`team_fdi_blocklist_step`);
with nobody blocklisted that is :func:`agents.fdi.agent_fdi_step` itself. Its detector then has the quorum
(:class:`agents.fdi.Detector` ``quorum`` = F): an exclusion takes F + 1 announcers, the blocklisted ones not
counted (the caller passes :attr:`Accuser.blocked` to :meth:`agents.fdi.Detector.enter`).

Robot ids are 0-based here, 1-based in :class:`AccuseEvent`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from agents.controller import Desired, Gains
from agents.fdi import (
    Detector,
    FdiEvent,
    TeamDesired,
    agent_fdi_step,
    block_norms,
    own_command,
    residual,
    team_fdi_step,
)
from agents.observer import excluding_step, observer_controller_step
from agents.tasks import FloatArray
from topology.schedule import Schedule

EVENTS = ("accused", "blocklisted")


@dataclass(frozen=True)
class AccuseParams:
    """The accusation detector's and the blocklist's settings.

    Attributes
    ----------
    f : int
        F, the most liars the team stands: a quorum is F + 1 accusers.
    filter : float
        tau of the disagreement's first-order filter [s].
    threshold_own, threshold_other : float
        theta of the robot's own block (against its measured position) and of the other blocks [m].
    dominance : float
        rho >= 1 of both tests (other senders, the sender's own report).
    persistence : int
        Steps a sender must stand out in a row to be accused.
    arm_after : float
        No accusation before this long after the start or any restart [s].
    settle : float
        No accusation before this long after a blocklisting comes into force at the robot [s]: the honest
        relays the liar pulled settle back with no liar left to explain them.
    horizon : int
        Steps from the quorum's (F+1)-th accusation to the blocklist's effect.
    slack : int
        Steps an accusation may be later than its hops (lost messages).
    grace : float or None
        How long a sender's excuse (test 3) holds when it alone keeps the sender from standing out and
        nothing backs it (:meth:`Accuser._backed`: the robot it names accused by another robot or blocklisted;
        beside ``[fdi]``, the sender or that robot isolated by the row's own FDI detector) [s]; None: for ever
        (the excuse always trusted). :func:`default_params`: 2 s beside ``[fdi]``, None without.
    """

    f: int = 1
    filter: float = 0.5
    threshold_own: float = 0.03
    threshold_other: float = 0.02
    dominance: float = 2.0
    persistence: int = 10
    arm_after: float = 20.0
    horizon: int = 10
    slack: int = 2
    settle: float = 5.0
    grace: float | None = None

    def __post_init__(self) -> None:
        for name in ("filter", "threshold_own", "threshold_other"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"accusation {name} must be a finite number > 0; got {value!r}")
        for name in ("arm_after", "settle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"accusation {name} must be a finite number >= 0; got {value!r}")
        if not (math.isfinite(self.dominance) and self.dominance >= 1):
            raise ValueError(f"accusation dominance must be a finite number >= 1; got {self.dominance!r}")
        if self.grace is not None and not (math.isfinite(self.grace) and self.grace >= 0):
            raise ValueError(f"accusation grace must be a finite number >= 0 or None; got {self.grace!r}")
        for name, low in (("f", 0), ("persistence", 1), ("horizon", 1), ("slack", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"accusation {name} must be an integer >= {low}; got {value!r}")


#: The ``grace`` of an excuse that :func:`default_params` gives without fault detection [s]
#: (:class:`AccuseParams`): None, the excuse always trusted. Without ``[fdi]`` a robot whose actuators stick
#: reports large scores for its neighbours as an excused liar does, and nothing tells the two apart: 2.0 there
#: would blocklist the stuck robot (``docs/resilience.md``, "An excuse must be backed").
GRACE_S: float | None = None

#: The ``grace`` :func:`default_params` gives beside ``[fdi]`` with the plain observer [s]: the robots a robot's
#: FDI detector isolates back an excuse (:meth:`Accuser._backed`), so a stuck robot's is kept and a liar's that
#: nobody backs holds 2 s. Not with the trimmed observer: W-MSR hides a stuck robot from its neighbours'
#: residuals (only it isolates itself), and the grace would blocklist it.
GRACE_FDI_S: float | None = 2.0


def default_params(schedule: Schedule, dt: float, position_std: float, f: int = 1, fdi: bool = False
                   ) -> AccuseParams:
    """The defaults, computed: thresholds over the noise the filter leaves, a horizon over the flood's time.

    With tau = 0.5 s the filter leaves about :math:`\\sqrt{\\alpha/2}` of the
    measured position's noise sigma per coordinate on the own block
    (0.22 sigma at dt = 0.05 s); ``threshold_own`` = max(0.03, 3 sigma) and
    ``threshold_other`` = max(0.02, 2 sigma) stand well above it and above the
    fault-free lag of the estimates (calibrated on the paper's team, in
    ``docs/resilience.md``). The horizon is 2 D + 4 + slack steps (D the
    schedule's largest diameter): every accusation of a quorum reaches every
    robot first. ``grace`` is :data:`GRACE_FDI_S` with fault detection beside (``fdi``), else :data:`GRACE_S`.
    """
    from agents.fdi import diameter_steps  # the same diameter as the exclusions' horizon

    slack = 2
    return AccuseParams(f=f, filter=0.5, threshold_own=max(0.03, 3.0 * position_std),
                        threshold_other=max(0.02, 2.0 * position_std), dominance=2.0,
                        persistence=max(1, int(round(0.5 / dt))), arm_after=20.0,
                        horizon=2 * diameter_steps(schedule) + 4 + slack, slack=slack, settle=5.0,
                        grace=GRACE_FDI_S if fdi else GRACE_S)


def params_for(schedule: Schedule, dt: float, position_std: float, f: int = 1, threshold: float | None = None,
               persistence_s: float | None = None, fdi: bool = False) -> AccuseParams:
    """The settings of a scenario's ``[resilience]`` table: :func:`default_params`, with ``threshold`` [m] (the
    other blocks' theta; the own block's is 1.5 times it, the defaults' ratio) and ``persistence_s`` [s] where
    given; ``fdi``: the scenario has an ``[fdi]`` table and the plain observer (not ``trimmed``), whose
    neighbours' residuals see a stuck robot (the grace of an excuse: with W-MSR only the stuck robot itself
    isolates itself, so nothing would back its excuse). The simulator and every robot process call this, so they
    run the same detector."""
    p = default_params(schedule, dt, position_std, f, fdi)
    if threshold is not None:
        p = dataclasses.replace(p, threshold_own=1.5 * threshold, threshold_other=threshold)
    if persistence_s is not None:
        p = dataclasses.replace(p, persistence=max(1, int(round(persistence_s / dt))))
    return p


def hops(schedule: Schedule) -> np.ndarray:
    """(N, N) int: ``h[a, i]`` the most hops from a to i (along the way estimates flow) over the schedule's
    graphs; N - 1 where a graph does not connect them."""
    worst: np.ndarray | None = None
    for _, g in schedule.graphs():
        n = g.n_agents
        adj = g.adjacency() > 0  # a_ij: i receives from j
        h = np.full((n, n), n - 1, dtype=np.int64)
        for src in range(n):
            seen = np.zeros(n, dtype=bool)
            seen[src] = True
            h[src, src] = 0
            frontier = seen.copy()
            step = 0
            while True:
                nxt = adj[:, frontier].any(axis=1) & ~seen
                if not nxt.any():
                    break
                step += 1
                h[src, nxt] = step
                seen |= nxt
                frontier = nxt
        worst = h if worst is None else np.maximum(worst, h)
    assert worst is not None  # a schedule has an initial graph
    return worst


class AccuseEvent(NamedTuple):
    """One accusation or blocklisting as users see it (1-based robot ids)."""

    step: int
    observer: int
    event: str  # one of EVENTS
    target: int
    z: float = 0.0  # "accused": the target's score then


#: What a robot's estimate carries: its two largest scores with their senders (0-based; -1: none).
Excuse = tuple[tuple[int, float], tuple[int, float]]

NO_EXCUSE: Excuse = ((-1, 0.0), (-1, 0.0))


class Accuser:
    """The accusation and blocklist state of R observers.

    Parameters
    ----------
    params : AccuseParams
    n_agents, dim : int
    observers : sequence of int
        The 0-based id of each row's robot.
    dt : float
    hop : ndarray (N, N) int
        :func:`hops` of the schedule.

    Attributes
    ----------
    vbar : ndarray (R, N, N, n)
        The filtered disagreement with every sender [m].
    z : ndarray (R, N)
        The latest score of every sender (0 for those that did not cross).
    knowledge : list of dict
        Per row, the accusations it knows: (accuser, accused) -> step.
    blocklist : list of dict
        Per row, accused -> effect step, once a quorum is known.
    blocked : ndarray (R, N) bool
        The blocklistings in force.
    """

    def __init__(self, params: AccuseParams, n_agents: int, dim: int, observers: Sequence[int], dt: float,
                 hop: np.ndarray) -> None:
        self.params, self.n, self.dim, self.dt = params, n_agents, dim, dt
        self.obs = np.asarray(observers, dtype=np.intp)
        r = self.obs.size
        self.rows = np.arange(r)
        self.alpha = dt / params.filter
        self.hop = np.asarray(hop, dtype=np.int64)
        self.theta = np.full((r, n_agents), params.threshold_other)
        self.theta[self.rows, self.obs] = params.threshold_own
        self.vbar = np.zeros((r, n_agents, n_agents, dim))
        self.z = np.zeros((r, n_agents))
        self.streak = np.zeros((r, n_agents), dtype=np.int64)
        self.accused = np.zeros((r, n_agents), dtype=bool)
        self.blocked = np.zeros((r, n_agents), dtype=bool)
        self.knowledge: list[dict[tuple[int, int], int]] = [{} for _ in range(r)]
        self.blocklist: list[dict[int, int]] = [{} for _ in range(r)]
        self._excuse: list[Excuse] = [NO_EXCUSE for _ in range(r)]
        self.quiet_until = np.zeros(r, dtype=np.int64)  # no judging before this step (settle)
        self.catch_up_until = np.full(r, -1, dtype=np.int64)  # a restarted row takes old accusations before this
        self.settle_steps = int(round(params.settle / dt))
        self.excused = np.zeros((r, n_agents), dtype=np.int64)  # steps in a row a sender was held by test 3 alone
        self.grace_steps = None if params.grace is None else int(round(params.grace / dt))

    def reset(self, row: int, k: int | None = None) -> None:
        """Row ``row``'s robot restarts: a fresh detector that knows no accusation (a new process).

        With ``k``, its restart step: for ``horizon`` steps from k it *catches up*, taking the accusations its
        neighbours carry whatever their age (:meth:`merge`), so that it learns the blocklist the team reached
        while it was down, by the same quorum of F + 1 accusers (:meth:`enter`)."""
        self.catch_up_until[row] = -1 if k is None else k + self.params.horizon
        self.vbar[row] = 0.0
        self.z[row] = 0.0
        self.streak[row] = 0
        self.accused[row] = False
        self.blocked[row] = False
        self.knowledge[row] = {}
        self.blocklist[row] = {}
        self._excuse[row] = NO_EXCUSE
        self.quiet_until[row] = 0
        self.excused[row] = 0

    # ------------------------------------------------------------------ what an estimate carries
    def carried(self, row: int) -> tuple[tuple[int, int, int], ...]:
        """Row ``row``'s accusations, (accuser, accused, step), sorted: what its next estimate carries."""
        return tuple(sorted((a, v, s) for (a, v), s in self.knowledge[row].items()))

    def excuse(self, row: int) -> Excuse:
        """Row ``row``'s two largest scores with their senders: what its next estimate carries."""
        return self._excuse[row]

    def announce(self, row: int, accused: int, k: int) -> None:
        """Row ``row`` accuses ``accused`` at step k (its detector's, or a liar's false accusation)."""
        key = (int(self.obs[row]), int(accused))
        if key not in self.knowledge[row]:
            self.knowledge[row][key] = k

    def forge(self, row: int, accuser: int, accused: int, k: int) -> None:
        """Row ``row`` (a liar) makes up the accusation (accuser, accused, k) in another robot's name and carries
        it on. Whether a receiver takes it is the shell's to decide: where accusations are signed, it has no
        valid signature and is dropped before :meth:`merge` (``docs/resilience.md``)."""
        key = (int(accuser), int(accused))
        if key not in self.knowledge[row]:
            self.knowledge[row][key] = k

    # ------------------------------------------------------------------ the blocklist
    def merge(self, row: int, carried: Iterable[tuple[int, int, int]], k: int) -> None:
        """Row ``row`` takes the accusations an estimate that crossed at k carried, those fresh enough (no older
        than the hops from their accuser plus ``slack``); a row catching up after its restart (:meth:`reset`)
        takes them whatever their age, as long as they are not from the future."""
        known = self.knowledge[row]
        me = int(self.obs[row])
        catching_up = k < self.catch_up_until[row]
        for a, v, s in carried:
            if (a, v) in known or a == v or not (0 <= a < self.n and 0 <= v < self.n):
                continue
            if 0 <= k - s <= self.hop[a, me] + self.params.slack or (catching_up and 0 <= k - s):
                known[(a, v)] = s

    def enter(self, k: int) -> list[AccuseEvent]:
        """Step k: quorums known give effect steps; those due come into force ("blocklisted" events).

        The blocklistings due are brought into force in the order of their effect steps, the quorums counted
        again after each (an accuser blocklisted no longer counts): a row catching up after a restart, which
        learns at once what the team learnt over time, blocklists what the team did, and not an honest robot
        that a liar accused before it was blocklisted and an honest one after. A quorum whose effect step has
        not come is kept (its effect step then stands); in a running team every quorum is learnt before its
        effect step, so this is the rule of one pass."""
        p = self.params
        events = []
        for row in self.rows:
            known = self.knowledge[row]
            if not known:
                continue
            plan = self.blocklist[row]
            while True:
                steps: dict[int, list[int]] = {}
                for (a, v), s in known.items():
                    if not self.blocked[row, a]:
                        steps.setdefault(v, []).append(s)
                quorum = {v: sorted(ss)[p.f] + p.horizon for v, ss in steps.items() if len(ss) >= p.f + 1}
                due = {v: min(e, plan.get(v, e)) for v, e in quorum.items() if min(e, plan.get(v, e)) <= k}
                due.update((v, e) for v, e in plan.items() if e <= k and v not in due)
                due = {v: e for v, e in due.items() if not self.blocked[row, v]}
                if not due:
                    break
                first = min(due.values())
                for v in sorted(v for v, e in due.items() if e == first):
                    plan[v] = first
                    self.blocked[row, v] = True
                    self.quiet_until[row] = k + self.settle_steps
                    events.append(AccuseEvent(k, int(self.obs[row]) + 1, "blocklisted", v + 1))
            for v, effect in quorum.items():  # the quorums of the blocklist as it now stands, for later steps
                if effect < plan.get(v, effect + 1):
                    plan[v] = effect
        return events

    def _backed(self, row: int, sender: int, named: int, faulty: np.ndarray | None = None) -> bool:
        """Whether ``sender``'s excuse, naming ``named``, is backed at row ``row``: ``named`` blocklisted there,
        or accused by a robot other than ``sender`` (the sender's own accusation backs nothing: a liar would
        back its excuse by accusing the robot it names); or, with fault detection beside (``faulty``, the
        robots row's own FDI detector has isolated), ``sender`` or ``named`` isolated there: a robot whose
        actuators fail honestly reports large scores for its neighbours (they estimate it where its commands
        would have taken it), and its neighbours' relays do for it; that is a fault, not a lie."""
        if faulty is not None and (faulty[row, sender] or (0 <= named < self.n and faulty[row, named])):
            return True
        if not 0 <= named < self.n:
            return False
        if self.blocked[row, named]:
            return True
        return any(v == named and a != sender for a, v in self.knowledge[row])

    def blocked_set(self, row: int) -> frozenset[int]:
        return frozenset(np.flatnonzero(self.blocked[row]).tolist())

    # ------------------------------------------------------------------ the detector
    def observe(self, k: int, published: FloatArray, estimates: FloatArray, measured: FloatArray,
                crossing: np.ndarray, excuses: Sequence[Excuse], judging: np.ndarray,
                faulty: np.ndarray | None = None) -> list[AccuseEvent]:
        """Step k of the detector: filter, scores, the three tests, persistence, accusations.

        Parameters
        ----------
        published : ndarray (N, N, n)
            Every sender's published estimate at k (rows that did not cross are ignored).
        estimates : ndarray (R, N, n)
            Each row's own estimate at k.
        measured : ndarray (R, n)
            Each row's measured position at k.
        crossing : ndarray (R, N) bool
            The senders whose estimate of k crossed to each row.
        excuses : sequence of Excuse, length N
            What each sender's estimate carried (:meth:`excuse`; NO_EXCUSE for those that did not cross).
        judging : ndarray (R,) bool
            Whether each row may accuse at k.
        faulty : ndarray (R, N) bool, optional
            With ``[fdi]`` beside: the robots each row's FDI detector has isolated or excluded (as it stands
            before its judging of step k), which back an excuse (:meth:`_backed`).

        Returns
        -------
        list of AccuseEvent
            "accused", in row then target order.
        """
        p = self.params
        r = self.rows.size
        v = published[None, :, :, :] - estimates[:, None, :, :]
        own = self.obs
        v[self.rows, :, own, :] = published[:, own, :].transpose(1, 0, 2) - measured[:, None, :]
        cross = crossing & ~self.blocked
        cross[self.rows, own] = False
        self.vbar += np.where(cross[:, :, None, None], self.alpha * (v - self.vbar), 0.0)
        scores = block_norms(np.ascontiguousarray(self.vbar)) / self.theta[:, None, :]
        if self.blocked.any():  # a blocklisted robot's block is out of the team: nobody is judged on it
            scores = np.where(self.blocked[:, None, :], 0.0, scores)
        z = np.where(cross, scores.max(axis=2), 0.0)
        self.z = z
        # 2. dominance over the other senders: the largest and second largest score of each row
        order = np.argsort(-z, axis=1, kind="stable")
        top1, top2 = z[self.rows, order[:, 0]], z[self.rows, order[:, 1]] if self.n > 1 else np.zeros(r)
        other = np.where(np.arange(self.n)[None, :] == order[:, :1], top2[:, None], top1[:, None])
        # 3. the sender's own report, for a sender other than this row's robot
        exr = np.zeros((r, self.n))
        named = np.full((r, self.n), -1, dtype=np.intp)  # the sender each excuse names, for each row
        for j, ((a1, z1), (a2, z2)) in enumerate(excuses):
            for row in self.rows:
                exr[row, j], named[row, j] = (z2, a2) if a1 == own[row] else (z1, a1)
        # one sender alone cannot be told from the robot's own error: at least two
        stands = cross & (cross.sum(axis=1) >= 2)[:, None] & (z > 1.0) & (z >= p.dominance * other)
        relayed = z >= p.dominance * exr
        if self.grace_steps is not None:  # an excuse nobody else backs holds for ``grace`` only
            held = stands & ~relayed
            self.excused = np.where(held, self.excused + 1, 0)
            for row, j in zip(*np.nonzero(held & (self.excused > self.grace_steps)), strict=True):
                if not self._backed(int(row), int(j), int(named[row, j]), faulty):
                    relayed[row, j] = True
        stands &= relayed
        self.streak = np.where(stands, self.streak + 1, 0)
        fire = stands & (judging & (k >= self.quiet_until))[:, None] & (self.streak >= p.persistence) & ~self.accused
        events = []
        for row, target in zip(*np.nonzero(fire), strict=True):
            self.accused[row, target] = True
            self.announce(int(row), int(target), k)
            events.append(AccuseEvent(k, int(own[row]) + 1, "accused", int(target) + 1, float(z[row, target])))
        for row in self.rows:
            a1, a2 = int(order[row, 0]), int(order[row, 1]) if self.n > 1 else -1
            self._excuse[row] = ((a1 if z[row, a1] > 0 else -1, float(z[row, a1])),
                                 (a2 if a2 >= 0 and z[row, a2] > 0 else -1, float(z[row, a2]) if a2 >= 0 else 0.0))
        return events


# ---------------------------------------------------------------------- beside [fdi]
def agent_fdi_blocklist_step(det: Detector, blocked: frozenset[int], k: int, estimate: FloatArray,
                             neighbour_sum: FloatArray, n_neighbours: int, index: int, measured: FloatArray,
                             desired: Desired, team_desired: TeamDesired, gains: Gains, dt: float, up: np.ndarray,
                             judging: bool) -> tuple[FloatArray, FloatArray, list[FdiEvent]]:
    """One robot's step k with fault detection and the blocklist: :func:`agents.fdi.agent_fdi_step` over the team
    without the robots it has excluded (FDI) *or* blocklisted (``blocked``, 0-based, in force).

    ``neighbour_sum`` and ``n_neighbours`` are over the senders not blocklisted (the caller leaves them out). The
    detector judges as in :func:`agents.fdi.agent_fdi_step`; the team is the robots in neither set, re-planned
    by ``team_desired`` of their union (the one function both re-plan with); a robot in it parks (command 0);
    otherwise the command is less its FDI compensation. With nobody blocklisted this is
    :func:`agents.fdi.agent_fdi_step` itself. The one-robot form of :func:`team_fdi_blocklist_step`.
    """
    if not blocked:
        return agent_fdi_step(det, k, estimate, neighbour_sum, n_neighbours, index, measured, desired, team_desired,
                              gains, dt, up, judging)
    r = residual(estimate, neighbour_sum, n_neighbours, index, measured, gains.ko)
    events = det.judge(k, r[None], up, np.array([judging]))
    out = det.excluded_set(0) | blocked
    team = np.ones(det.n, dtype=bool)
    team[sorted(out)] = False
    nxt, u = excluding_step(estimate, r, index, team, team_desired(out, k), gains, dt)
    return nxt, own_command(det, index, out, u), events


def team_fdi_blocklist_step(det: Detector, blocked: np.ndarray, k: int, estimates: FloatArray, sums: FloatArray,
                            deg: np.ndarray, measured: FloatArray, desired: Desired, team_desired: TeamDesired,
                            gains: Gains, dt: float, up: np.ndarray, judging: np.ndarray
                            ) -> tuple[FloatArray, FloatArray, list[FdiEvent]]:
    """Every robot's :func:`agent_fdi_blocklist_step` at once (the reference simulator's; row i is robot i).

    ``blocked`` (N, N) bool: the blocklistings in force (:attr:`Accuser.blocked`). The rows that leave the same
    robots out (excluded or blocklisted) step together; with nobody blocklisted this is
    :func:`agents.fdi.team_fdi_step` itself.
    """
    if not blocked.any():
        return team_fdi_step(det, k, estimates, sums, deg, measured, desired, team_desired, gains, dt, up, judging)
    n = det.n
    rows = np.arange(n)
    r = residual(estimates, sums, deg, rows, measured, gains.ko)
    events = det.judge(k, r, up, judging, up)
    nxt, u = np.empty_like(estimates), np.empty((n, estimates.shape[-1]))
    views: dict[frozenset[int], list[int]] = {}
    for i in range(n):
        views.setdefault(det.excluded_set(i) | frozenset(np.flatnonzero(blocked[i]).tolist()), []).append(i)
    for out, group in views.items():
        g = np.asarray(group, dtype=np.intp)
        if not out:
            nxt[g], u[g] = observer_controller_step(estimates[g], sums[g], deg[g], g, measured[g], desired, gains, dt)
            continue
        team = np.ones(n, dtype=bool)
        team[sorted(out)] = False
        nxt[g], u[g] = excluding_step(estimates[g], r[g], g, team, team_desired(out, k), gains, dt)
    gone = det.excluded[rows, det.obs] | blocked[rows, det.obs]  # out of its own team: it parks, command 0
    if gone.any():
        u[gone] = 0.0
    comp = det.compensating & ~gone
    if comp.any():
        u = u - np.where(comp[:, None], det.fhat, 0.0)
    return nxt, u, events
