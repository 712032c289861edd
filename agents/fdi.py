r"""Observer-based fault detection and isolation (FDI), and its accommodation.

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock. The reference
simulator runs one :class:`Detector` over all N robots at once, a robot process
one over itself (R = 1); both call the same methods in the same order, so a
lockstep run equals ``formation sim`` event for event.

The residual
------------
Robot i's residual at step k is the innovation of (11) with exactly what
arrived (:func:`residual`):

.. math::
    r^i_k = k_o\Big(\sum_{j \text{ delivering at } k} ({}^j\hat x - {}^i\hat x_k)
        + \Pi_i (y_{i,k} - {}^i\hat x_k)\Big)
          = ({}^i\hat x_{k+1} - {}^i\hat x_k)/dt - {}^i\hat u_k ,

an (N, n) array [m/s]. With an additive actuator fault :math:`f_j` on robot j
(applied input :math:`u_j + f_j`; stuck: :math:`f_j = -u_j`) the estimation
error settles where :math:`k_o(L \otimes I + \Pi)\tilde x = 1 \otimes (u + f) - \hat u`,
so block j of *every* robot's residual tends to :math:`f_j` (plus the input
estimates' mismatch, small once converged): every robot can name the faulty
one, neighbour or not.

The detector (every robot, every step while it is up)
-----------------------------------------------------
1. :math:`\bar r_k = \bar r_{k-1} + \alpha (r_k - \bar r_{k-1})`, :math:`\alpha = dt/\tau`;
   :math:`\bar r = 0` at the robot's start and at each of its restarts.
2. Candidates: the robots up at k that this robot has neither isolated nor
   excluded. :math:`z_j = \|\bar r_{k,j}\| / \theta_j`, with
   :math:`\theta_i` = ``threshold_own`` for the robot's own block and
   ``threshold_other`` for the others.
3. a: the candidate of largest z (lowest id on a tie); b: the largest z of
   the other candidates (0 if none). a *stands out* iff :math:`z_a > 1` and
   :math:`z_a \ge \rho\, b` (``dominance``): a common-mode rise of every block
   (a delay, a switch, stale messages) stands out nowhere.
4. Streak: 0 if nobody stands out; +1 if a stands out and stood out at k-1;
   otherwise 1.
5. The robot *judges* at k iff :math:`t_k \ge` ``arm_after`` + the latest of
   the run's start, its own restart and any robot's restart at or before
   :math:`t_k` (:func:`arm_time`). If it judges and the streak reaches
   ``persistence`` P, it *isolates* a at k (an event), and the streak restarts
   at 0 with nobody standing out before it.

Accommodation (``action``)
--------------------------
``report``: events only. ``exclude``: a robot that isolates j announces the
exclusion of j with effect step k + ``horizon``; announcements flood with the
estimates (:meth:`Detector.merge`, earliest effect step wins) and from the
effect step every robot that knows it (j included) leaves j out of the team
(:meth:`Detector.enter`). With a ``quorum`` F (``[resilience]``'s blocklist
on, ``docs/resilience.md``) the announcements flood with their announcers and
an exclusion takes F + 1 distinct announcers not blocklisted, at the (F+1)-th
earliest of their effect steps: F lying announcers exclude nobody (under
``--secure`` each announcement is signed by its announcer and checked by every
receiver before :meth:`Detector.merge`, so a liar cannot make one up in an
honest robot's name, :meth:`Detector.forge`). ``accommodate``: a robot that isolates *itself*
compensates, :math:`\hat f_i \mathrel{+}= g\,dt\,\bar r_{ii}` clipped to
``max_compensation``, and commands :math:`{}^i\hat u_i - \hat f_i`; a robot that
isolated another robot j announces j's exclusion only if j still stands out
``give_up`` seconds later, and otherwise records j recovered.

The step
--------
At every step k with FDI on, a robot process and the reference simulator do
the same, in this order: merge the exclusions carried by the estimates that
cross at k (:meth:`Detector.merge`, by the caller, which knows what crossed),
bring those due into force (:meth:`Detector.enter`), then
:func:`agent_fdi_step` (one robot) or :func:`team_fdi_step` (every robot at
once): the residual, the detector, the step of (11) and (17) with the robot's
team, and the command less its compensation.

Robot ids are 0-based in arrays and here, 1-based in :class:`FdiEvent` (what
users and messages see).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from agents.controller import Desired, Gains
from agents.observer import excluding_step, observer_controller_step
from agents.tasks import FloatArray
from topology.schedule import Schedule, first_step

ACTIONS = ("report", "exclude", "accommodate")
EVENTS = ("isolated", "excluded", "compensating", "recovered")

Action = Literal["report", "exclude", "accommodate"]


@dataclass(frozen=True)
class FdiParams:
    """The ``[fdi]`` table of a scenario, validated (``experiment.scenario`` names a bad key).

    Attributes
    ----------
    action : {"report", "exclude", "accommodate"}
    filter : float
        Time constant tau of the residual's first-order filter [s].
    threshold_own, threshold_other : float
        theta of a robot's own block and of the other blocks [m/s].
    persistence : int
        Steps a robot must stand out in a row to be isolated (P >= 1).
    dominance : float
        rho >= 1: how far the largest z must stand above the second.
    arm_after : float
        No isolation before this long after the start or any restart [s].
    give_up : float
        ``accommodate``: how long after isolating another robot a teammate
        waits for it to recover before it announces its exclusion [s].
    compensation_gain : float
        ``accommodate``: g of the faulty robot's own compensation [1/s].
    max_compensation : float
        ``accommodate``: largest norm of the compensation [m/s].
    horizon : int
        Steps from an isolation to the exclusion's effect: the announcement's
        time to flood the team (>= the graph's diameter).
    """

    action: Action
    filter: float
    threshold_own: float
    threshold_other: float
    persistence: int
    dominance: float
    arm_after: float
    give_up: float
    compensation_gain: float
    max_compensation: float
    horizon: int

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"fdi action must be one of {', '.join(ACTIONS)}; got {self.action!r}")
        for name in ("filter", "threshold_own", "threshold_other", "compensation_gain", "max_compensation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"fdi {name} must be a finite number > 0; got {value!r}")
        for name in ("arm_after", "give_up"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"fdi {name} must be a finite number >= 0; got {value!r}")
        if not (math.isfinite(self.dominance) and self.dominance >= 1):
            raise ValueError(f"fdi dominance must be a finite number >= 1; got {self.dominance!r}")
        for name in ("persistence", "horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"fdi {name} must be an integer >= 1; got {value!r}")

    def give_up_steps(self, dt: float) -> int:
        """``give_up`` in steps (at least 1)."""
        return max(1, int(round(self.give_up / dt)))


class FdiEvent(NamedTuple):
    """One FDI event as users and messages see it (1-based robot ids)."""

    step: int
    observer: int
    event: str  # one of EVENTS
    target: int
    z: float  # the target's z at that step
    residual: float  # the target's filtered residual norm [m/s]
    fhat: tuple[float, ...] = ()  # "compensating": the compensation then [m/s]

    def phrase(self) -> str:
        """What the observer did, for its own log line: ``isolated robot 3`` (KeyError for an unknown event)."""
        return {"isolated": f"isolated robot {self.target}", "excluded": f"excludes robot {self.target} from the team",
                "compensating": "compensates its own fault", "recovered": f"robot {self.target} recovered"}[self.event]

    def sentence(self) -> str:
        """The event as one sentence (Foxglove's ``/fdi/events``, exported and live)."""
        o, t = self.observer, self.target
        what = {"isolated": f"robot {o} isolates robot {t}", "excluded": f"robot {o} excludes robot {t} from the team",
                "compensating": f"robot {o} compensates its own fault",
                "recovered": f"robot {o}: robot {t} recovered"}.get(self.event, f"{self.event} {t}")
        return f"{what} (z = {self.z:.2f}, filtered residual {self.residual:.4f} m/s, step {self.step})"


def residual(estimate: FloatArray, neighbour_sum: FloatArray, n_neighbours: int | np.ndarray,
             index: int | np.ndarray, measured: FloatArray, ko: float) -> FloatArray:
    r"""The innovation of (11): :math:`k_o(\sum_j ({}^j\hat x - {}^i\hat x) + \Pi_i(y_i - {}^i\hat x))` [m/s].

    Parameters
    ----------
    estimate : ndarray, shape (N, n) with a scalar ``index``, (R, N, n) with an index array
    neighbour_sum : ndarray, shape like ``estimate``
        Sum of the neighbour estimates that crossed at this step (not modified).
    n_neighbours : int or int ndarray (R,)
    index : int or int ndarray (R,)
        0-based id of the robot owning each estimate.
    measured : ndarray, shape (n,) or (R, n)
    ko : float

    Returns
    -------
    ndarray, shape like ``estimate`` (a fresh array)
    """
    if type(index) is int or np.ndim(index) == 0:  # a robot's own int: no numpy call to tell
        out = estimate * float(n_neighbours)
        np.subtract(neighbour_sum, out, out=out)
        out *= ko
        # the own row as Python floats: the same IEEE operations as the batched row, without numpy's
        # per-call cost on n values
        own = estimate[index].tolist()
        ys = measured.tolist() if isinstance(measured, np.ndarray) else [float(v) for v in measured]
        if len(own) == 2 and out.flags.c_contiguous:  # the plane: the row as one complex number
            out.view(np.complex128)[index, 0] += complex(ko * (ys[0] - own[0]), ko * (ys[1] - own[1]))
        else:
            out[index] += [ko * (yc - oc) for yc, oc in zip(ys, own, strict=True)]
        return out
    deg = np.asarray(n_neighbours, dtype=np.float64)
    out = estimate * deg[:, None, None]
    np.subtract(neighbour_sum, out, out=out)
    out *= ko
    rows = np.arange(np.shape(index)[0])
    out[rows, index] += ko * (measured - estimate[rows, index])
    return out


def block_norms(v: FloatArray) -> FloatArray:
    """The Euclidean norm of every row of ``v`` (..., N, n) -> (..., N), element by element.

    Written so that a batch and a single row give the same bits (a
    reduction's order may depend on the array's shape): on the plane each row
    is a complex number and its norm ``hypot``; otherwise the squares are
    summed coordinate by coordinate.
    """
    if v.shape[-1] == 2 and v.flags.c_contiguous:
        return np.abs(v.view(np.complex128)[..., 0])
    sq = v[..., 0] * v[..., 0]
    for c in range(1, v.shape[-1]):
        sq += v[..., c] * v[..., c]
    return np.sqrt(sq)


def arm_time(schedule: Schedule, dt: float, t: float, own_start: float = 0.0) -> float:
    """The latest of the run's start, ``own_start`` and any robot's restart at or before ``t`` [s].

    A restart counts from its step, ``first_step(restart) * dt``. A robot
    judges at ``t`` iff ``t >= arm_after + arm_time(...)``.
    """
    latest = max(0.0, own_start if own_start <= t else 0.0)
    for c in schedule.crashes:
        if math.isfinite(c.restart):
            at = first_step(c.restart, dt) * dt
            if at <= t and at > latest:
                latest = at
    return latest


class ArmClock:
    """:func:`arm_time` for every step, with the schedule's restart steps looked up once per schedule."""

    def __init__(self, schedule: Schedule, dt: float) -> None:
        self.schedule, self.dt = schedule, dt
        self._restarts = sorted({first_step(c.restart, dt) for c in schedule.crashes if math.isfinite(c.restart)})

    def judging(self, k: int, arm_after: float, own_start_step: int = 0) -> bool:
        """Whether a robot that (re)started at ``own_start_step`` judges at step ``k``."""
        pos = bisect.bisect_right(self._restarts, k)
        latest = max(self._restarts[pos - 1] if pos else 0, own_start_step if own_start_step <= k else 0)
        return k * self.dt >= arm_after + latest * self.dt


_ALL_UP: dict[int, np.ndarray] = {}


def all_up(n_agents: int) -> np.ndarray:
    """A shared read-only (N,) mask of True: nobody down (the detector then skips the mask)."""
    mask = _ALL_UP.get(n_agents)
    if mask is None:
        mask = _ALL_UP[n_agents] = np.ones(n_agents, dtype=bool)
        mask.setflags(write=False)
    return mask


def _clip_norm(v: FloatArray, limit: float) -> FloatArray:
    norm = float(np.sqrt((v * v).sum()))
    return v * (limit / norm) if norm > limit else v


class Detector:
    """The FDI state of R observers: R = N in the simulator, 1 in a robot process.

    Parameters
    ----------
    params : FdiParams
    n_agents, dim : int
    observers : sequence of int
        The 0-based id of each row's robot.
    dt : float
        The step [s].

    Attributes
    ----------
    rbar : ndarray (R, N, n)
        The filtered residuals [m/s].
    z : ndarray (R, N)
        The latest z of every block (every robot, candidate or not).
    isolated, excluded : ndarray (R, N) bool
        Who each observer has isolated, and whose exclusion is in force for it.
    knowledge : list of dict
        Per row, the exclusions it knows: target (0-based) -> effect step.
        Every estimate a robot publishes carries its row (:meth:`carried`).
        With a ``quorum``: the exclusions that have one (recounted by :meth:`enter`).
    claims : list of dict
        With a ``quorum``: per row, the announcements it knows, (announcer, target) -> effect step
        (0-based); every estimate carries them instead of ``knowledge``.
    fhat : ndarray (R, n)
        ``accommodate``: each robot's compensation of its own fault [m/s].
    quorum : int or None
        None (the default): one announcement excludes, as the module says. An int F (``[resilience]`` with
        the blocklist): an exclusion takes effect only once F + 1 distinct announcers not blocklisted
        announced it, at the (F+1)-th earliest of their effect steps (:meth:`enter`), so F liars alone
        exclude nobody.
    """

    def __init__(self, params: FdiParams, n_agents: int, dim: int, observers: Sequence[int], dt: float,
                 quorum: int | None = None) -> None:
        self.params, self.n, self.dim, self.dt = params, n_agents, dim, dt
        self.obs = np.asarray(observers, dtype=np.intp)
        r = self.obs.size
        self.rows = np.arange(r)
        self.alpha = dt / params.filter
        self.theta = np.full((r, n_agents), params.threshold_other)
        self.theta[self.rows, self.obs] = params.threshold_own
        self.give_up_steps = params.give_up_steps(dt)
        self.rbar = np.zeros((r, n_agents, dim))
        self.z = np.zeros((r, n_agents))
        self.streak = np.zeros(r, dtype=np.int64)
        self.prev = np.full(r, -1, dtype=np.int64)
        self.isolated = np.zeros((r, n_agents), dtype=bool)
        self.excluded = np.zeros((r, n_agents), dtype=bool)
        self.fhat = np.zeros((r, dim))
        self.compensating = np.zeros(r, dtype=bool)
        self.knowledge: list[dict[int, int]] = [{} for _ in range(r)]
        self.quorum = quorum
        self.claims: list[dict[tuple[int, int], int]] = [{} for _ in range(r)]
        self.pending: list[dict[int, int]] = [{} for _ in range(r)]  # target -> step of its give-up check
        self._flagged = False  # whether any row has isolated or excluded anyone (else every up robot is a candidate)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, row: int, knowledge: Mapping[int, int] | Iterable[tuple[int, ...]] | None = None) -> None:
        """Row ``row``'s robot (re)starts: a fresh detector, knowing ``knowledge`` (a warm source's: its
        exclusions, target -> effect step, or its :meth:`carried`)."""
        self.rbar[row] = 0.0
        self.z[row] = 0.0
        self.streak[row] = 0
        self.prev[row] = -1
        self.isolated[row] = False
        self.excluded[row] = False
        self.fhat[row] = 0.0
        self.compensating[row] = False
        self.knowledge[row] = {}
        self.claims[row] = {}
        self.pending[row] = {}
        if knowledge:
            self.merge(row, knowledge.items() if isinstance(knowledge, Mapping) else knowledge)

    # ------------------------------------------------------------------ exclusions
    def merge(self, row: int, carried: Iterable[tuple[int, ...]]) -> None:
        """Exclusions carried by a neighbour's estimate (target 0-based, effect step): the earliest wins.

        With a ``quorum`` the estimate carries announcements, (announcer, target, effect step), 0-based; per
        (announcer, target) the earliest wins, and :meth:`enter` counts them."""
        if self.quorum is not None:
            claims = self.claims[row]
            for a, target, step in carried:
                if 0 <= a < self.n and 0 <= target < self.n and step < claims.get((a, target), step + 1):
                    claims[(a, target)] = step
            return
        known = self.knowledge[row]
        for target, step in carried:
            if step < known.get(target, step + 1):
                known[target] = step

    def carried(self, row: int) -> tuple[tuple[int, ...], ...]:
        """What row ``row``'s next estimate carries: its exclusions, by target; with a ``quorum`` its
        announcements, (announcer, target, effect step), sorted."""
        if self.quorum is not None:
            return tuple(sorted((a, v, e) for (a, v), e in self.claims[row].items()))
        return tuple(sorted(self.knowledge[row].items()))

    def announce(self, k: int, row: int, target: int) -> None:
        """Row ``row`` announces the exclusion of ``target`` (0-based) at step k, effect k + ``horizon``:
        what its isolation does with ``exclude`` (and a liar's false announcement, ``false_fdi``)."""
        self._announce(k, row, target)

    def forge(self, k: int, row: int, announcer: int, target: int) -> None:
        """Row ``row`` (a liar) makes up ``announcer``'s announcement of the exclusion of ``target`` (0-based) at
        step k, effect k + ``horizon`` (``forge_fdi``); without a ``quorum`` an announcement has no announcer, so
        it is row's own (:meth:`announce`). Whether a receiver takes it is the shell's to decide: where
        announcements are signed, it has no valid signature and is dropped before :meth:`merge`
        (``docs/resilience.md``)."""
        if self.quorum is None:
            self._announce(k, row, target)
            return
        effect, claims = k + self.params.horizon, self.claims[row]
        key = (int(announcer), int(target))
        if effect < claims.get(key, effect + 1):
            claims[key] = effect

    def own_claims(self, row: int) -> list[tuple[int, int, int]]:
        """With a ``quorum``: row ``row``'s own announcements, (announcer, target, effect step), 0-based: those its
        signature covers (a robot signs what it announces, :meth:`announce`)."""
        me = int(self.obs[row])
        return [(a, v, e) for (a, v), e in self.claims[row].items() if a == me]

    def _count(self, blocked: np.ndarray | None) -> None:
        """With a ``quorum``: every row's ``knowledge`` from its announcements: per target, the (F+1)-th
        earliest effect step of the distinct announcers it has not blocklisted (``blocked`` (R, N) bool),
        where F + 1 announced it. An exclusion in force stays in force."""
        f = self.quorum
        assert f is not None
        for row in self.rows:
            steps: dict[int, list[int]] = {}
            for (a, v), e in self.claims[row].items():
                if blocked is None or not blocked[row, a]:
                    steps.setdefault(v, []).append(e)
            known = {v: sorted(es)[f] for v, es in steps.items() if len(es) > f}
            for v, e in self.knowledge[row].items():
                if self.excluded[row, v]:
                    known[v] = e
            self.knowledge[row] = known

    def enter(self, k: int, active: np.ndarray | None = None, blocked: np.ndarray | None = None
              ) -> list[FdiEvent]:
        """Step k: every exclusion known with an effect step <= k comes into force ("excluded" events).

        With a ``quorum``, the announcements are counted first (the announcers in ``blocked``, (R, N) bool, the
        blocklistings in force at each row, not counted)."""
        if self.quorum is not None:
            if not any(self.claims):
                return []
            self._count(blocked)
        if not any(self.knowledge):
            return []
        events = []
        for row in self.rows if active is None else np.flatnonzero(active):
            for target, effect in self.knowledge[row].items():
                if effect <= k and not self.excluded[row, target]:
                    self.excluded[row, target] = True
                    self._flagged = True
                    self.pending[row].pop(target, None)
                    events.append(self._event(k, row, "excluded", target))
        events.sort(key=_event_order)
        return events

    def excluded_set(self, row: int) -> frozenset[int]:
        """The robots (0-based) row ``row`` leaves out of the team now."""
        return frozenset(np.flatnonzero(self.excluded[row]).tolist())

    def _announce(self, k: int, row: int, target: int) -> None:
        effect = k + self.params.horizon
        if self.quorum is not None:
            claims, key = self.claims[row], (int(self.obs[row]), int(target))
            if effect < claims.get(key, effect + 1):
                claims[key] = effect
            return
        known = self.knowledge[row]
        if effect < known.get(target, effect + 1):
            known[target] = effect

    # ------------------------------------------------------------------ the detector
    def judge(self, k: int, r: FloatArray, up: np.ndarray, judging: np.ndarray,
              active: np.ndarray | None = None) -> list[FdiEvent]:
        """Step k of the detector for the ``active`` rows (default all): filter, z, streak, isolation, actions.

        Parameters
        ----------
        k : int
            The step.
        r : ndarray (R, N, n)
            Each row's residual (:func:`residual`); rows not active are ignored.
        up : ndarray (N,) bool
            The robots up at k (the schedule's).
        judging : ndarray (R,) bool
            Whether each row may isolate at k (:class:`ArmClock`).
        active : ndarray (R,) bool, optional
            The rows whose robot is up (a down robot's detector is frozen).

        Returns
        -------
        list of FdiEvent
            "isolated", then "compensating" or "recovered", in row order.
        """
        p = self.params
        if self.rows.size == 1:  # a robot process: scalars, a handful of numpy calls
            if active is not None and not active[0]:
                return []
            return self._judge_one(k, r, up, bool(judging[0]))
        rows = self.rows if active is None or active.all() else np.flatnonzero(active)
        if rows.size == 0:
            return []
        if rows.size == self.rows.size:  # every row (the common case): in place, no gathers
            self.rbar += self.alpha * (r - self.rbar)
            z = block_norms(self.rbar) / self.theta
        else:
            rbar = self.rbar[rows]
            rbar += self.alpha * (r[rows] - rbar)
            self.rbar[rows] = rbar
            z = block_norms(rbar) / self.theta[rows]
        self.z[rows] = z
        flagged = self.isolated[rows] | self.excluded[rows]
        zc = np.where(up[None, :] & ~flagged, z, -np.inf)
        a = np.argmax(zc, axis=1)
        idx = np.arange(rows.size)
        za = zc[idx, a]
        zc[idx, a] = -np.inf
        b = np.maximum(zc.max(axis=1), 0.0)
        stands = (za > 1.0) & (za >= p.dominance * b)
        prev, streak = self.prev[rows], self.streak[rows]
        streak = np.where(stands, np.where(prev == a, streak + 1, 1), 0)
        prev = np.where(stands, a, -1)
        fire = stands & judging[rows] & (streak >= p.persistence)
        streak[fire] = 0
        prev[fire] = -1
        self.streak[rows], self.prev[rows] = streak, prev
        events: list[FdiEvent] = []
        for pos in np.flatnonzero(fire):
            events += self._isolate(k, int(rows[pos]), int(a[pos]))
        if p.action == "accommodate":
            events += self._accommodate(k, rows, up)
        return events

    def _judge_one(self, k: int, r: FloatArray, up: np.ndarray, judging: bool) -> list[FdiEvent]:
        """:meth:`judge` of a single row: the same arithmetic on the same arrays, the decision in scalars."""
        p = self.params
        rbar = self.rbar
        step = r - rbar
        step *= self.alpha
        rbar += step
        z = block_norms(rbar)
        z /= self.theta
        self.z = z
        zc = z[0].copy()
        if self._flagged:
            zc[self.isolated[0] | self.excluded[0]] = -np.inf
        if up is not _ALL_UP.get(up.shape[0]):
            zc[~up] = -np.inf
        a = int(zc.argmax())
        za = float(zc[a])
        zc[a] = -np.inf
        b = max(float(zc.max()), 0.0)
        streak = 0
        if za > 1.0 and za >= p.dominance * b:
            streak = int(self.streak[0]) + 1 if self.prev[0] == a else 1
            self.prev[0] = a
        else:
            self.prev[0] = -1
        events: list[FdiEvent] = []
        if streak and judging and streak >= p.persistence:
            streak = 0
            self.prev[0] = -1
            events = self._isolate(k, 0, a)
        self.streak[0] = streak
        if p.action == "accommodate":
            events += self._accommodate(k, self.rows, up)
        return events

    def _isolate(self, k: int, row: int, target: int) -> list[FdiEvent]:
        """Row ``row`` isolates ``target`` at k, and acts on it as ``action`` says."""
        p = self.params
        self.isolated[row, target] = True
        self._flagged = True
        events = [self._event(k, row, "isolated", target)]
        if p.action == "exclude":
            self._announce(k, row, target)
        elif p.action == "accommodate":
            if target == self.obs[row]:
                self.compensating[row] = True
                events.append(self._event(k, row, "compensating", target))
            else:
                self.pending[row][target] = k + self.give_up_steps
        return events

    def _accommodate(self, k: int, rows: np.ndarray, up: np.ndarray) -> list[FdiEvent]:
        """``accommodate`` after the decision: due give-up checks, then each compensating robot's update."""
        p = self.params
        events = self._give_up_checks(k, rows, up) if any(self.pending[row] for row in rows) else []
        for row in rows[self.compensating[rows]]:
            own = self.obs[row]
            self.fhat[row] = _clip_norm(self.fhat[row] + (p.compensation_gain * self.dt) * self.rbar[row, own],
                                        p.max_compensation)
        return events

    def _give_up_checks(self, k: int, rows: np.ndarray, up: np.ndarray) -> list[FdiEvent]:
        """``accommodate``: a teammate isolated ``give_up`` ago still stands out (announce its exclusion) or not
        (recovered: it is a candidate again)."""
        events = []
        for row in rows:
            due = [t for t, at in self.pending[row].items() if at <= k]
            for target in sorted(due):
                del self.pending[row][target]
                if self.excluded[row, target]:
                    continue
                others = up & ~self.isolated[row] & ~self.excluded[row]
                others[target] = False
                zr = self.z[row]
                b = max(float(zr[others].max()) if others.any() else 0.0, 0.0)
                if zr[target] > 1.0 and zr[target] >= self.params.dominance * b:
                    self._announce(k, row, target)
                else:
                    self.isolated[row, target] = False
                    events.append(self._event(k, row, "recovered", target))
        return events

    def command_offset(self, row: int) -> FloatArray | None:
        """``accommodate``: what row ``row``'s robot subtracts from its command (None: nothing)."""
        return self.fhat[row] if self.compensating[row] else None

    def _event(self, k: int, row: int | np.integer, event: str, target: int) -> FdiEvent:
        fhat = tuple(self.fhat[row].tolist()) if event == "compensating" else ()
        return FdiEvent(k, int(self.obs[row]) + 1, event, int(target) + 1, float(self.z[row, target]),
                        float(self.z[row, target] * self.theta[row, target]), fhat)


def _event_order(e: FdiEvent) -> tuple[int, int, int]:
    return (e.step, e.observer, e.target)


# ---------------------------------------------------------------------- the step (module docstring)
#: Per-row judging masks of a robot process (R = 1), built once: the step allocates none.
_JUDGING = (np.array([False]), np.array([True]))

#: ``team_desired(excluded, k)``: the desired tasks at step k of the team without ``excluded`` (0-based).
TeamDesired = Callable[[frozenset[int], int], Desired]


def agent_fdi_step(det: Detector, k: int, estimate: FloatArray, neighbour_sum: FloatArray, n_neighbours: int,
                   index: int, measured: FloatArray, desired: Desired, team_desired: TeamDesired, gains: Gains,
                   dt: float, up: np.ndarray, judging: bool) -> tuple[FloatArray, FloatArray, list[FdiEvent]]:
    """One robot's step k after :meth:`Detector.enter`: its detector (R = 1), then (11) and (17) with its team.

    The one-robot form of :func:`team_fdi_step` (the same operations on the
    same values, so a lockstep run equals ``formation sim``).

    Parameters
    ----------
    det : Detector
        This robot's (one row).
    estimate, neighbour_sum : ndarray (N, n)
        Its estimate and the sum of the neighbour estimates that crossed (:func:`agents.observer.sum_neighbours`;
        scratch, scaled in place).
    n_neighbours, index : int
        How many crossed; the robot's 0-based id.
    measured : ndarray (n,)
    desired : Desired
        The desired tasks at step k of the whole team.
    team_desired : callable
        ``team_desired(excluded, k)``: the desired tasks at step k of the team without ``excluded`` (0-based).
    up : ndarray (N,) bool
        The robots up at k.
    judging : bool
        Whether it may isolate at k (:class:`ArmClock`).

    Returns
    -------
    next_estimate : ndarray (N, n)
    command : ndarray (n,)
        Less its compensation; 0 once it is excluded itself (it parks).
    events : list of FdiEvent
        The detector's.
    """
    r = residual(estimate, neighbour_sum, n_neighbours, index, measured, gains.ko)
    events = det.judge(k, r[None], up, _JUDGING[judging])
    excluded = det.excluded_set(0)
    if excluded:
        team = np.ones(det.n, dtype=bool)
        team[sorted(excluded)] = False
        nxt, u = excluding_step(estimate, r, index, team, team_desired(excluded, k), gains, dt)
    else:
        nxt, u = observer_controller_step(estimate, neighbour_sum, n_neighbours, index, measured, desired, gains, dt)
    return nxt, own_command(det, index, excluded, u), events


def own_command(det: Detector, index: int, out: frozenset[int] | set[int], u: FloatArray) -> FloatArray:
    """Robot ``index``'s command from its controller's ``u``: 0 once it is out of its own team (``out``, 0-based:
    it parks), else ``u`` less its compensation (the detector's ``command_offset``)."""
    if index in out:
        return np.zeros_like(u)
    off = det.command_offset(0)
    return u if off is None else u - off


def team_fdi_step(det: Detector, k: int, estimates: FloatArray, sums: FloatArray, deg: np.ndarray,
                  measured: FloatArray, desired: Desired, team_desired: TeamDesired, gains: Gains, dt: float,
                  up: np.ndarray, judging: np.ndarray) -> tuple[FloatArray, FloatArray, list[FdiEvent]]:
    """Every robot's :func:`agent_fdi_step` at once (the reference simulator's; row i is robot i).

    The robots that leave the same robots out step together
    (:func:`agents.observer.excluding_step` for a team short of someone); a
    down robot's detector is frozen (``up`` is also the active rows).

    Parameters
    ----------
    det : Detector
        One row per robot, ``observers`` 0 .. N - 1.
    estimates, sums : ndarray (N, N, n)
        Every robot's estimate and the sums of the neighbour estimates that crossed (scratch).
    deg : int ndarray (N,)
    measured : ndarray (N, n)
    judging : ndarray (N,) bool

    Returns
    -------
    next_estimates : ndarray (N, N, n)
    commands : ndarray (N, n)
    events : list of FdiEvent
    """
    n = det.n
    rows = np.arange(n)
    r = residual(estimates, sums, deg, rows, measured, gains.ko)
    events = det.judge(k, r, up, judging, up)
    if not det.excluded.any():
        nxt, u = observer_controller_step(estimates, sums, deg, rows, measured, desired, gains, dt)
    else:
        nxt, u = np.empty_like(estimates), np.empty((n, estimates.shape[-1]))
        views: dict[frozenset[int], list[int]] = {}
        for i in range(n):
            views.setdefault(det.excluded_set(i), []).append(i)
        for excluded, group in views.items():
            g = np.asarray(group)
            if not excluded:
                nxt[g], u[g] = observer_controller_step(estimates[g], sums[g], deg[g], g, measured[g], desired,
                                                        gains, dt)
                continue
            team = np.ones(n, dtype=bool)
            team[sorted(excluded)] = False
            nxt[g], u[g] = excluding_step(estimates[g], r[g], g, team, team_desired(excluded, k), gains, dt)
    comp = det.compensating & ~det.excluded[rows, det.obs]  # an excluded robot parks: command 0
    if comp.any():
        u = u - np.where(comp[:, None], det.fhat, 0.0)
    return nxt, u, events


def diameter_steps(schedule: Schedule) -> int:
    """The largest diameter (hops, along the direction information flows) of any topology in the schedule.

    A graph that is not (strongly) connected counts N - 1.
    """
    worst = 1
    for _, g in schedule.graphs():
        n = g.n_agents
        adj = g.adjacency() > 0  # a_ij: i receives from j
        for src in range(n):
            seen = np.zeros(n, dtype=bool)
            seen[src] = True
            frontier = seen.copy()
            hops = 0
            while True:
                nxt = adj[:, frontier].any(axis=1) & ~seen
                if not nxt.any():
                    break
                seen |= nxt
                frontier = nxt
                hops += 1
            worst = max(worst, hops if seen.all() else n - 1)
    return worst


#: The agreement horizon is at least this long [s]: time for the robots far from the faulty one, whose
#: residual rises later, to isolate it too before the team drops it.
MIN_HORIZON_S = 3.0


def default_horizon(schedule: Schedule, dt: float) -> int:
    """The agreement horizon's default: 2 D + 4 steps (D the largest diameter of the schedule's topologies),
    and at least :data:`MIN_HORIZON_S`.

    An announcement crosses one hop a step in lockstep (a robot merges what its
    neighbours' estimates of step k carry and its own estimate of k + 1 carries
    the result), so D steps reach everyone; 2 D + 4 leaves a margin for lost
    and delayed messages.
    """
    return max(2 * diameter_steps(schedule) + 4, int(math.ceil(MIN_HORIZON_S / dt - 1e-9)))
