"""The reference simulator: the whole closed loop of N robots, every observer included.

Floor 5 (the application). No Zenoh, no processes: the same maths as the robots.

Vectorized over robots: one ``(N, N, n)`` estimate array and no Python loop over
robots or neighbours in a step. Forward Euler with the scenario's ``dt``; at each
:math:`t_k = k\\,dt`:

1. every robot i computes its input estimates (20) from its own estimate;
2. the applied input :math:`u_k` is each robot's own component (17), then
   actuator faults act on the applied input only;
3. every estimate steps (11) with the neighbours' estimates of step k and the
   robot's measured position of step k; the neighbours of step k are those of
   the graph in force at :math:`t_k` minus the links dropped or lost at step k;
4. positions step :math:`x_{k+1} = x_k + dt\\,u_k`.

The robot processes of ``formation run`` call the very same functions
(:func:`agents.observer.agent_step` is :func:`agents.observer.team_step` for one row).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from agents.accuse import NO_EXCUSE, AccuseEvent, Accuser, hops, params_for, team_fdi_blocklist_step
from agents.controller import Desired, centralized_input
from agents.fdi import ArmClock, Detector, FdiEvent, residual, team_fdi_step
from agents.observer import (
    excluding_step,
    neighbour_stack,
    neighbour_sum_graph,
    observer_controller_step,
    trimmed_consensus,
)
from agents.references import team_desired_sigma2
from agents.tasks import FloatArray
from experiment.scenario import Scenario
from formation.results import metrics
from formation.results.detection import fdi_summary
from formation.results.recovery import fault_free_twin, windows_entry
from formation.results.trace import Trace, resilience_entry, scenario_summary, z_unrecorded
from topology.schedule import Schedule

# Estimates kept in the trace at most (floats): beyond this xhat is decimated in time.
XHAT_BUDGET_FLOATS = 20_000_000

def xhat_stride(scenario: Scenario) -> int:
    per_step = scenario.n_agents**2 * scenario.dim
    return max(1, int(np.ceil((scenario.n_steps + 1) * per_step / XHAT_BUDGET_FLOATS)))


def simulate(
    scenario: Scenario,
    centralized: bool = False,
    progress: Callable[[int], None] | None = None,
) -> Trace:
    """Run the reference simulator over t_0 .. t_K.

    Parameters
    ----------
    scenario : Scenario
    centralized : bool
        Run the centralized baseline (7)-(8) on the measured state instead; the
        "estimate" of every robot is then the measured state itself.
    progress : callable, optional
        Called with the number of steps done since the last call.

    Notes
    -----
    Faults follow :mod:`topology.schedule`: a delayed link carries the
    sender's estimate of ``k - m``; a crashed robot sends and receives nothing,
    its applied input is 0, its estimate is frozen (NaN in the trace) and left
    out of the estimation error; at its restart step, before anything else of
    that step, its estimate becomes the warm source's estimate of that step
    (:meth:`topology.schedule.Schedule.warm_source`) or, cold or without a
    source, the scenario's initial rule.

    With ``[resilience]`` in mode ``trimmed`` or ``both`` every observer's consensus term is W-MSR's
    (:func:`agents.observer.trimmed_consensus` over :func:`agents.observer.neighbour_stack`, fed to the
    fused step with no neighbour counted, as a robot process's :func:`agents.observer.trimmed_agent_step`).

    With ``[resilience]`` in mode ``blocklist`` or ``both`` every robot runs its row of
    :class:`agents.accuse.Accuser` on what its neighbours publish, as a robot process does
    (:class:`SimBlocklist`): a robot leaves the senders it has blocklisted out of its observer sum and out of
    its team, re-planned as ``[fdi] action = "exclude"`` re-plans it.

    With ``[fdi]`` every robot runs :class:`agents.fdi.Detector` on its
    innovation, as a robot process does (:class:`SimFdi`); its events are in
    :attr:`SimFdi.events` of the trace's ``fdi`` attribute.
    """
    return _simulate(scenario, centralized, progress)[0]


def simulate_resilience(scenario: Scenario, progress: Callable[[int], None] | None = None
                        ) -> tuple[Trace, SimBlocklist | None]:
    """:func:`simulate`, and every robot's accusations and blocklist (None unless ``[resilience]`` asks for the
    blocklist)."""
    trace, _, blk = _run(scenario, False, progress)
    return trace, blk


def simulate_fdi(scenario: Scenario, progress: Callable[[int], None] | None = None) -> tuple[Trace, SimFdi | None]:
    """:func:`simulate`, and the FDI of every robot (None when the scenario has no ``[fdi]``)."""
    return _simulate(scenario, False, progress)


def _simulate(scenario: Scenario, centralized: bool, progress: Callable[[int], None] | None
              ) -> tuple[Trace, SimFdi | None]:
    trace, fdi, _ = _run(scenario, centralized, progress)
    return trace, fdi


def _run(scenario: Scenario, centralized: bool, progress: Callable[[int], None] | None
         ) -> tuple[Trace, SimFdi | None, SimBlocklist | None]:
    n, d, K, dt = scenario.n_agents, scenario.dim, scenario.n_steps, scenario.dt
    t = scenario.times()
    des = scenario.desired(t)
    gains = scenario.gains
    stride = xhat_stride(scenario)
    xhat_step = np.arange(0, K + 1, stride)

    x = np.empty((K + 1, n, d))
    xhat_keep = np.empty((xhat_step.size, n, n, d))
    est_err = np.empty(K + 1)
    x[0] = scenario.initial_positions
    xhat = scenario.initial_estimate_array()
    sched, seed = scenario.schedule, scenario.seed
    crashes, max_delay = bool(sched.crashes), sched.max_delay
    history: dict[int, FloatArray] = {}  # step -> estimates of that step, for delayed links
    rows = np.arange(n)
    report_every = max(1, K // 100)
    fdi = SimFdi(scenario) if scenario.fdi is not None and not centralized else None
    z_keep = np.zeros((xhat_step.size, n, n)) if fdi is not None else None
    up = np.ones(n, dtype=bool)
    lies = any(f.kind == "lie" for f in scenario.robot_faults)
    frozen: dict[Any, FloatArray] = {}  # a frozen lie's blocks, from its first step (as a robot process keeps them)
    res = scenario.resilience
    trim = res.f if res is not None and res.trimmed and not centralized else None  # W-MSR's F, or plain sums
    anchor = res is not None and res.anchor
    blk = SimBlocklist(scenario) if res is not None and res.blocklist and not centralized else None
    for k in range(K + 1):
        y = scenario.measured(x[k], k)
        state = sched.state_at(t[k])
        down = sorted(i - 1 for i in state.down) if crashes else []
        if crashes:
            up[:] = True
            up[down] = False
        if crashes and k > 0:
            _restart(scenario, xhat, y, k, fdi, frozen, blk)
        if centralized:
            xhat = np.broadcast_to(y, (n, n, d))
        else:
            adjacency = state.adjacency(k, seed)
            if state.delays:
                now, late = _delayed_links(sched, adjacency, k, dt, seed)
            else:
                now, late = adjacency, []
            # with the quorum, a robot restarting at k counts its announcements once it has caught up on the
            # blocklist (SimFdi.begin's hold, then enter_held), as a robot process does (Agent._advance_blocklist)
            held = _restarting(sched, k, dt, n) if fdi is not None and blk is not None and crashes else None
            if fdi is not None:  # what a blocklisted sender's estimate carries is left out, its exclusions too
                fdi_now, fdi_late = blk.live(now, late) if blk is not None else (now, late)
                fdi.begin(k, fdi_now, fdi_late, up, blk.acc.blocked if blk is not None else None, held)
            if blk is not None:
                blk.begin(k, now)
                if fdi is not None and held is not None:
                    fdi.enter_held(k, held, up, blk.acc.blocked)
        # What every robot publishes (a lying robot's estimate is off on the blocks it lies about): what its
        # neighbours sum and what the trace holds, as a run's recording does. Its own estimate is not changed.
        pub = scenario.published_all(xhat, k, frozen) if lies else xhat
        if stride > 1:  # xhat decimated: the error of every step now (else from the kept xhat below)
            diff = pub - x[k]
            members = _members(fdi, blk)
            if members is not None:
                diff = diff[:, members]  # the team's blocks; its robots below
            per_robot = np.einsum("ijk,ijk->i", diff, diff)
            if down:
                per_robot[down] = -np.inf  # left out of the error while down
            if members is not None:
                per_robot = per_robot[members]
            worst = per_robot.max(initial=-np.inf)
            est_err[k] = np.sqrt(worst) if worst >= 0 else np.nan
        if k % stride == 0:
            xhat_keep[k // stride] = pub
            if down:
                xhat_keep[k // stride, down] = np.nan
        if k == K:
            if fdi is not None and z_keep is not None and k % stride == 0:  # z_keep is kept with fdi
                z_keep[k // stride] = fdi.det.z
            break
        dk = des.at(k)
        if centralized:
            u = centralized_input(y, dk, gains)
        else:
            if max_delay:
                history[k] = pub.copy()
                history.pop(k - max_delay - 1, None)
            links = adjacency
            if blk is not None:  # judge what crossed, then leave the blocklisted senders out
                now, late = blk.observe(k, pub, xhat, y, now, late, up,
                                        fdi.det.isolated | fdi.det.excluded if fdi is not None else None)
                if blk.acc.blocked.any():
                    links = now
            if trim is not None:  # the W-MSR term, no neighbour counted (agents.observer.trimmed_agent_step)
                stack, senders = neighbour_stack(pub, now, [(r, j, history[src][j]) for r, j, src in late])
                sums, deg = trimmed_consensus(xhat, stack, senders, trim, anchor), np.zeros(n, dtype=np.intp)
            elif late or state.delays:
                sums, deg = _delayed_sums(pub, now, late, history)
            else:
                sums, deg = neighbour_sum_graph(pub, links)
            blocked = blk.acc.blocked if blk is not None and blk.acc.blocked.any() else None
            if fdi is not None:  # beside the blocklist: over the team without either's robots
                nxt, u = fdi.step(k, xhat, sums, deg, y, dk, up, blocked)
                if z_keep is not None and k % stride == 0:
                    z_keep[k // stride] = fdi.det.z
            elif blk is not None and blocked is not None:
                nxt, u = blk.step(k, xhat, sums, deg, y, dk)
            else:
                nxt, u = observer_controller_step(xhat, sums, deg, rows, y, dk, gains, dt)
            if down:
                nxt[down] = xhat[down]  # a crashed robot's estimate does not move
            xhat = nxt
        x[k + 1] = x[k] + dt * scenario.applied_inputs(u, t[k])
        if progress is not None and (k + 1) % report_every == 0:
            progress(report_every)

    if progress is not None:
        progress(K - (K // report_every) * report_every)
    if z_keep is not None and crashes:  # a down robot's z, and the z its parked robot never sent: none
        z_keep[z_unrecorded(scenario, xhat_step)] = np.nan
    team = _team(fdi, blk, K)
    if team is None:
        sigma2_d = des.sigma2
        cen, form = metrics.centroid_error(x, des), metrics.formation_error(x, des)
    else:
        sigma2_d = team_desired_sigma2(scenario.desired_team, t, team, scenario.dim)
        errs = metrics.team_errors(x, np.zeros((K + 1, n, n, d)), des.sigma1, sigma2_d, team)
        cen, form = errs["centroid_error"], errs["formation_error"]
    if stride == 1:
        # Every step's xhat kept (down robots NaN): the error series by the very function a lockstep run's
        # recording goes through (replay), so that the two agree to the bit as x and xhat do; summed per step
        # above, the squares add up in another order and differ in the last bit (4e-16).
        est_err = metrics.team_errors(x, xhat_keep, des.sigma1, sigma2_d, team)["estimation_error"]
    return Trace(
        t=t, x=x, xhat=xhat_keep, xhat_step=xhat_step,
        estimation_error=est_err, centroid_error=cen, formation_error=form,
        sigma1_d=des.sigma1, sigma2_d=sigma2_d, team=team, fdi_z=z_keep,
    ), fdi, blk


def _restarting(sched: Schedule, k: int, dt: float, n: int) -> np.ndarray | None:
    """(N,) bool: the robots that restart at step k (None: none)."""
    restarting = sched.restarts(k, dt)
    if not restarting:
        return None
    held = np.zeros(n, dtype=bool)
    held[[i - 1 for i in restarting]] = True
    return held


def _members(fdi: SimFdi | None, blk: SimBlocklist | None) -> np.ndarray | None:
    """The team of the error metrics at this step: the robots nobody has excluded (FDI) nor blocklisted (None:
    everyone)."""
    a = fdi.members if fdi is not None else None
    b = blk.members if blk is not None else None
    return a if b is None else b if a is None else a & b


def _team(fdi: SimFdi | None, blk: SimBlocklist | None, n_steps: int) -> np.ndarray | None:
    """Who is in the team at each step: out from the first step any honest robot (not a liar,
    :attr:`experiment.scenario.Scenario.liars`) excluded or blocklisted it."""
    out = dict(fdi.excluded_steps()) if fdi is not None else {}
    for v, s in (blk.blocklisted_steps() if blk is not None else {}).items():
        out[v] = min(s, out.get(v, s))
    n = fdi.det.n if fdi is not None else blk.acc.n if blk is not None else 0
    return metrics.team_from_exclusions(n_steps, n, dict(sorted(out.items())))


def _team_desired(sc: Scenario, cache: dict[frozenset[int], Desired], excluded: frozenset[int], k: int
                  ) -> Desired:
    """The desired tasks at step k of a team that leaves ``excluded`` out, re-planned once over every step and
    kept in ``cache`` (the one home of what :class:`SimFdi` and :class:`SimBlocklist` exclude)."""
    got = cache.get(excluded)
    if got is None:
        got = cache[excluded] = sc.desired_team(sc.times(), excluded)
    return got.at(k)


class SimFdi:
    """Every robot's fault detection in the reference simulator: what each robot process does, batched.

    The step order of :mod:`agents.fdi`, as a robot process runs it
    (``docs/equations.md``): :meth:`begin` merges the exclusions carried by
    the estimates that cross at k and brings those due into force;
    :meth:`step` is :func:`agents.fdi.team_fdi_step`.
    """

    def __init__(self, scenario: Scenario) -> None:
        if scenario.fdi is None:
            raise ValueError(f"scenario {scenario.name!r} has no [fdi] table: no detector to run")
        self.sc = scenario
        self.params = p = scenario.fdi
        n = scenario.n_agents
        self.det = Detector(p, n, scenario.dim, range(n), scenario.dt, scenario.fdi_quorum)
        self.arm = ArmClock(scenario.schedule, scenario.dt)
        self.events: list[FdiEvent] = []
        # None: no robot carried anything at that step
        self._carried_history: dict[int, list[tuple[tuple[int, ...], ...]] | None] = {}
        self._desired: dict[frozenset[int], Desired] = {}
        self._excluded_at: dict[int, int] = {}  # target (0-based) -> the first step any honest robot excluded it
        self._liars = frozenset(scenario.liars)  # 1-based: their own views are not the team's
        self.members: np.ndarray | None = None  # the team of the error metrics at this step (None: everyone)
        self._judging = np.zeros(n, dtype=bool)
        # with the quorum and [resilience] authenticated (what --secure gives a robot process): a carried
        # announcement is taken only if its announcer made it (a signature only the announcer's key makes, as
        # SimBlocklist's accusations); a forged one (forge_fdi) is refused
        res = scenario.resilience
        self.authenticated = self.det.quorum is not None and res is not None and res.authenticated
        self.genuine: set[tuple[int, int, int]] = set()  # (announcer, target, effect step), 0-based: those made
        self.refused: set[tuple[int, int, int, int]] = set()  # (receiver, announcer, target, effect): dropped

    def restart(self, agent: int, source: int | None) -> None:
        """Robot ``agent`` (1-based) restarts: a fresh detector, knowing what its warm source knew (with signed
        announcements, what of it checks, as a robot process checks its warm source's estimate)."""
        if source is not None and self.authenticated:
            self.det.reset(agent - 1)
            self.genuine.update(t for j in range(self.det.n) for t in self.det.own_claims(j))
            self.det.merge(agent - 1, self._authentic(agent - 1, self.det.carried(source - 1)))
            return
        self.det.reset(agent - 1, self.det.carried(source - 1) if source is not None else None)

    def begin(self, k: int, adjacency: FloatArray, late: list[tuple[int, int, int]], up: np.ndarray,
              blocked: np.ndarray | None = None, held: np.ndarray | None = None) -> None:
        """Step k before the errors: merge what the crossing estimates carry, a liar's false announcements
        (``false_fdi``), bring due exclusions into force (with the quorum, counted over the announcers not in
        ``blocked``, the blocklistings in force before k). The rows ``held`` (robots restarting at k, with the
        blocklist) bring theirs into force after their blocklist has caught up (:meth:`enter_held`)."""
        det = self.det
        max_delay = self.sc.schedule.max_delay
        carried = ([det.carried(j) for j in range(det.n)]
                   if any(det.claims if det.quorum is not None else det.knowledge) else None)
        take = self._authentic if self.authenticated else None
        if take is not None and carried is not None:  # what each robot signed in the estimate it publishes at k
            for j in range(det.n):
                self.genuine.update(det.own_claims(j))
        if max_delay:
            self._carried_history[k] = carried
            self._carried_history.pop(k - max_delay - 1, None)
        if carried is not None:
            recv, send = np.nonzero(adjacency)
            for i, j in zip(recv.tolist(), send.tolist(), strict=True):
                if carried[j]:
                    det.merge(i, carried[j] if take is None else take(i, carried[j]))
        for receiver, sender, source in late:
            old = self._carried_history.get(source)
            if old is not None and old[sender]:
                det.merge(receiver, old[sender] if take is None else take(receiver, old[sender]))
        for liar, target in self.sc.false_exclusions(k):
            if up[liar - 1]:
                det.announce(k, liar - 1, target - 1)
        for liar, announcer, target in self.sc.forged_exclusions(k):
            if up[liar - 1]:
                det.forge(k, liar - 1, announcer - 1, target - 1)
        self._entered(det.enter(k, up if held is None else up & ~held, blocked))

    def enter_held(self, k: int, held: np.ndarray, up: np.ndarray, blocked: np.ndarray) -> None:
        """Step k, after the blocklist's: the rows ``held`` (restarting at k) bring their exclusions into force,
        counted over the announcers not in ``blocked`` (their blocklist caught up at k: a liar the team
        blocklisted before its announcement's effect step counts no more for them than for the team)."""
        self._entered(self.det.enter(k, up & held, blocked))

    def _entered(self, events: list[FdiEvent]) -> None:
        for e in events:
            self.events.append(e)
            if e.observer not in self._liars:
                self._excluded_at.setdefault(e.target - 1, e.step)
        if self._excluded_at:
            members = np.ones(self.det.n, dtype=bool)
            members[list(self._excluded_at)] = False
            self.members = members

    def _authentic(self, receiver: int, carried: tuple[tuple[int, ...], ...]) -> list[tuple[int, ...]]:
        """What ``receiver`` takes of an estimate's announcements when they are signed: those their announcer made
        (a robot process verifies the announcer's signature, ``bus.security.AccusationVerifier``); one that would
        not change what the receiver knows (:meth:`agents.fdi.Detector.merge` keeps the earliest) is not
        checked, as a robot process."""
        known = self.det.claims[receiver]
        out: list[tuple[int, ...]] = []
        for t in carried:
            a, v, e = t
            if known.get((a, v), e + 1) <= e:
                continue
            if t in self.genuine:
                out.append(t)
            else:
                self.refused.add((receiver, a, v, e))
        return out

    def step(self, k: int, xhat: FloatArray, sums: FloatArray, deg: np.ndarray, y: FloatArray, dk: Desired,
             up: np.ndarray, blocked: np.ndarray | None = None) -> tuple[FloatArray, FloatArray]:
        """Step k after the errors: :func:`agents.fdi.team_fdi_step` (the detector, every robot's step); with
        ``blocked`` (the blocklistings in force, :class:`SimBlocklist`), :func:`agents.accuse.team_fdi_blocklist_step`
        over the team without the robots excluded or blocklisted."""
        sc = self.sc
        self._judging[:] = self.arm.judging(k, self.params.arm_after)
        if blocked is not None:
            nxt, u, events = team_fdi_blocklist_step(self.det, blocked, k, xhat, sums, deg, y, dk, self.desired,
                                                     sc.gains, sc.dt, up, self._judging)
        else:
            nxt, u, events = team_fdi_step(self.det, k, xhat, sums, deg, y, dk, self.desired, sc.gains, sc.dt, up,
                                           self._judging)
        self.events += events
        return nxt, u

    def desired(self, excluded: frozenset[int], k: int) -> Desired:
        """The desired tasks at step k of a team that leaves ``excluded`` out (:func:`_team_desired`)."""
        return _team_desired(self.sc, self._desired, excluded, k)

    def excluded_steps(self) -> dict[int, int]:
        """``{robot (1-based): the first step any honest robot (not a liar) excluded it}``."""
        return {j + 1: s for j, s in sorted(self._excluded_at.items())}

    def compensation(self) -> dict[int, list[float]]:
        """``{robot (1-based): its compensation at the end}`` of the robots that compensate."""
        return {i + 1: self.det.fhat[i].tolist() for i in np.flatnonzero(self.det.compensating).tolist()}

    def team(self, n_steps: int) -> np.ndarray | None:
        return metrics.team_from_exclusions(n_steps, self.det.n, self.excluded_steps())


class SimBlocklist:
    """Every robot's accusations and blocklist in the reference simulator: what each robot process does, batched.

    The step order of :mod:`agents.accuse`, as a robot process runs it: :meth:`begin` merges the accusations
    carried by the estimates of step k that cross (a delayed link's older estimate is neither merged nor
    judged, in a robot process too), announces the liars' false accusations and brings due blocklistings into
    force; :meth:`observe` runs the detector on what crossed and returns the links less the senders each robot
    has blocklisted; :meth:`step` is the observer and controller of the robots that blocklist someone, over
    their team (:func:`agents.observer.excluding_step`).
    """

    def __init__(self, scenario: Scenario) -> None:
        res = scenario.resilience
        if res is None or not res.blocklist:
            raise ValueError(f"scenario {scenario.name!r} has no [resilience] blocklist: no accusations to run")
        self.sc = scenario
        n = scenario.n_agents
        self.params = p = params_for(scenario.schedule, scenario.dt, scenario.position_std, res.f, res.threshold,
                                     res.persistence_s, scenario.fdi is not None and not res.trimmed)
        self.acc = Accuser(p, n, scenario.dim, range(n), scenario.dt, hops(scenario.schedule))
        self.arm = ArmClock(scenario.schedule, scenario.dt)
        self.events: list[AccuseEvent] = []
        self._desired: dict[frozenset[int], Desired] = {}
        self._blocked_at: dict[int, int] = {}  # target (0-based) -> the first step any honest robot blocklisted it
        self._liars = frozenset(scenario.liars)  # 1-based: their own views are not the team's
        self.members: np.ndarray | None = None  # the team of the error metrics at this step (None: everyone)
        self._judging = np.zeros(n, dtype=bool)
        self._excuses = [NO_EXCUSE] * n
        # [resilience] authenticated (what --secure gives a robot process): a carried accusation is taken only
        # if its accuser announced it (a signature only the accuser's key makes); a forged one is refused
        self.authenticated = res.authenticated
        self.genuine: set[tuple[int, int, int]] = set()  # (accuser, accused, step), 0-based: those announced
        self.refused: set[tuple[int, int, int, int]] = set()  # (receiver, accuser, accused, step): forgeries dropped

    def restart(self, agent: int, k: int) -> None:
        """Robot ``agent`` (1-based) restarts at step k: a fresh row, as a fresh robot process has, that catches
        up on the accusations its neighbours carry (:meth:`agents.accuse.Accuser.reset`)."""
        self.acc.reset(agent - 1, k)

    def live(self, now: FloatArray, late: list[tuple[int, int, int]]
             ) -> tuple[FloatArray, list[tuple[int, int, int]]]:
        """The links ``now`` and ``late`` less the senders each robot has blocklisted (in force before this step's
        :meth:`begin`): what FDI beside the blocklist merges exclusions from."""
        acc = self.acc
        if not acc.blocked.any():
            return now, late
        return now * ~acc.blocked, [(r, j, src) for r, j, src in late if not acc.blocked[r, j]]

    def begin(self, k: int, now: FloatArray) -> None:
        """Step k before the errors: merge what the estimates of k that cross carry (from the senders not
        blocklisted), the liars' false accusations, the blocklistings due."""
        acc, n = self.acc, self.acc.n
        carried = [acc.carried(j) for j in range(n)]
        self._excuses = [acc.excuse(j) for j in range(n)]  # what every estimate of k carries
        for j in range(n) if self.sc.robot_faults else ():  # a liar lying about its scores (excuse)
            claimed = self.sc.claimed_scores(j + 1, k)
            if claimed is not None:
                self._excuses[j] = claimed
        if any(carried):
            recv, send = np.nonzero(now)
            for i, j in zip(recv.tolist(), send.tolist(), strict=True):
                if carried[j] and not acc.blocked[i, j]:
                    acc.merge(i, self._authentic(i, carried[j]) if self.authenticated else carried[j], k)
        for liar, accused in self.sc.false_accusations(k):
            acc.announce(liar - 1, accused - 1, k)
            self._announced(liar - 1, accused - 1)
        for liar, accuser, accused in self.sc.forged_accusations(k):
            acc.forge(liar - 1, accuser - 1, accused - 1, k)
        for e in acc.enter(k):
            self.events.append(e)
            if e.observer not in self._liars:
                self._blocked_at.setdefault(e.target - 1, e.step)
        if self._blocked_at:
            members = np.ones(n, dtype=bool)
            members[list(self._blocked_at)] = False
            self.members = members

    def _announced(self, accuser: int, accused: int) -> None:
        """``accuser`` announced its accusation of ``accused``: the one its signature covers."""
        self.genuine.add((accuser, accused, self.acc.knowledge[accuser][(accuser, accused)]))

    def _authentic(self, receiver: int, carried: tuple[tuple[int, int, int], ...]) -> list[tuple[int, int, int]]:
        """What ``receiver`` takes of an estimate's accusations when they are signed: those their accuser announced
        (a robot process verifies the accuser's signature, ``bus.security.AccusationVerifier``); a receiver that
        already knows the pair does not check it again (:meth:`agents.accuse.Accuser.merge` skips it), as a
        robot process."""
        known = self.acc.knowledge[receiver]
        out = []
        for t in carried:
            if (t[0], t[1]) in known:
                continue
            if t in self.genuine:
                out.append(t)
            else:
                self.refused.add((receiver, *t))
        return out

    def observe(self, k: int, pub: FloatArray, xhat: FloatArray, y: FloatArray, now: FloatArray,
                late: list[tuple[int, int, int]], up: np.ndarray, faulty: np.ndarray | None = None
                ) -> tuple[FloatArray, list[tuple[int, int, int]]]:
        """Step k's detector on the estimates of k that crossed; the links ``now`` and ``late`` less the senders
        each robot has blocklisted. ``faulty``: with ``[fdi]`` beside, the robots each robot's FDI detector has
        isolated or excluded (:meth:`agents.accuse.Accuser.observe`)."""
        acc = self.acc
        live = now * ~acc.blocked if acc.blocked.any() else now
        crossing = live > 0
        self._judging[:] = self.arm.judging(k, self.params.arm_after)
        self._judging &= up
        sent: np.ndarray = np.asarray(crossing.any(axis=0))
        fired = acc.observe(k, pub, xhat, y, crossing, [self._excuses[j] if sent[j] else NO_EXCUSE
                                                        for j in range(acc.n)], self._judging, faulty)
        for e in fired:
            self._announced(e.observer - 1, e.target - 1)
        self.events += fired
        if late and acc.blocked.any():
            late = [(r, j, src) for r, j, src in late if not acc.blocked[r, j]]
        return live, late

    def step(self, k: int, xhat: FloatArray, sums: FloatArray, deg: np.ndarray, y: FloatArray, dk: Desired
             ) -> tuple[FloatArray, FloatArray]:
        """Step k of (11) and (17) of every robot: over its team, the robots it has not blocklisted (the rows
        grouped by what they left out; the same operations on the same values as a robot process's)."""
        sc, acc = self.sc, self.acc
        n = acc.n
        nxt, u = np.empty_like(xhat), np.empty((n, sc.dim))
        views: dict[frozenset[int], list[int]] = {}
        for i in range(n):
            views.setdefault(acc.blocked_set(i), []).append(i)
        for out, group in views.items():
            g = np.asarray(group, dtype=np.intp)
            if not out:
                nxt[g], u[g] = observer_controller_step(xhat[g], sums[g], deg[g], g, y[g], dk, sc.gains, sc.dt)
                continue
            team = np.ones(n, dtype=bool)
            team[sorted(out)] = False
            r = residual(xhat[g], sums[g], deg[g], g, y[g], sc.gains.ko)
            nxt[g], u[g] = excluding_step(xhat[g], r, g, team, self.desired(out, k), sc.gains, sc.dt)
        return nxt, u

    def desired(self, excluded: frozenset[int], k: int) -> Desired:
        """The desired tasks at step k of a team that leaves ``excluded`` out (:func:`_team_desired`)."""
        return _team_desired(self.sc, self._desired, excluded, k)

    def blocklisted_steps(self) -> dict[int, int]:
        """``{robot (1-based): the first step any honest robot (not a liar) blocklisted it}``."""
        return {j + 1: s for j, s in sorted(self._blocked_at.items())}

    def team(self, n_steps: int) -> np.ndarray | None:
        return metrics.team_from_exclusions(n_steps, self.acc.n, self.blocklisted_steps())


def restart_estimate(scenario: Scenario, agent: int, warm: bool, step: int, estimates: FloatArray,
                     measured: FloatArray) -> FloatArray:
    """Robot ``agent``'s estimate at its restart ``step`` (1-based id), shape (N, n).

    Warm: a copy of the warm source's estimate of that step (``estimates[j - 1]``);
    cold, or warm with no source: the scenario's initial rule, with the robot's
    own block its measured position ``measured[agent - 1]`` under ``"own"``.
    """
    source = scenario.schedule.warm_source(agent, step, scenario.dt) if warm else None
    if source is not None:
        return estimates[source - 1].copy()
    return scenario.cold_estimate(agent, lambda: measured[agent - 1])


def _restart(scenario: Scenario, xhat: FloatArray, y: FloatArray, k: int, fdi: SimFdi | None = None,
             frozen: dict[Any, FloatArray] | None = None, blk: SimBlocklist | None = None) -> None:
    """Every restart of step k, in place; all read the estimates as they were (sources never restart).

    With FDI the restarted robot's detector starts afresh, knowing the exclusions its warm source knew.
    """
    restarting = scenario.schedule.restarts(k, scenario.dt)
    published = scenario.published_all(xhat, k, frozen)  # a warm start takes what its source publishes
    fresh = {i: restart_estimate(scenario, i, warm, k, published, y) for i, warm in restarting.items()}
    if fdi is not None:
        for i, warm in restarting.items():
            fdi.restart(i, scenario.schedule.warm_source(i, k, scenario.dt) if warm else None)
    if blk is not None:
        for i in restarting:
            blk.restart(i, k)
    for i, estimate in fresh.items():
        xhat[i - 1] = estimate


def _delayed_links(sched: Schedule, adjacency: FloatArray, k: int, dt: float, seed: int
                   ) -> tuple[FloatArray, list[tuple[int, int, int]]]:
    """The links of step k that carry the estimate of step k, and ``(receiver, sender, source step)``
    (0-based robots) of the delayed ones that carry an older one."""
    now = adjacency.copy()
    late: list[tuple[int, int, int]] = []
    for (sender, receiver), _m in sched.state_at(k * dt).delays:
        if now[receiver - 1, sender - 1]:
            now[receiver - 1, sender - 1] = 0.0
            source = sched.crossing(sender, receiver, k, dt, seed)
            if source is not None:
                late.append((receiver - 1, sender - 1, source))
    return now, late


def _delayed_sums(xhat: FloatArray, now: FloatArray, late: list[tuple[int, int, int]],
                  history: dict[int, FloatArray]) -> tuple[FloatArray, np.ndarray]:
    """Neighbour sums of step k when some links carry older estimates (the delayed links are few)."""
    sums, deg = neighbour_sum_graph(xhat, now)
    deg = deg.copy()
    for receiver, sender, source in late:
        sums[receiver] += history[source][sender]
        deg[receiver] += 1
    return sums, deg


def run(scenario: Scenario, centralized: bool = False,
        progress: Callable[[int], None] | None = None) -> tuple[Trace, dict[str, Any]]:
    """Simulate and summarize; the summary's ``wall_time`` is the simulation's [s]."""
    trace, summ, _ = run_fdi(scenario, centralized, progress)
    return trace, summ


def run_fdi(scenario: Scenario, centralized: bool = False, progress: Callable[[int], None] | None = None
            ) -> tuple[Trace, dict[str, Any], SimFdi | None]:
    """:func:`run`, and the robots' fault detection (None without ``[fdi]``); the summary holds its ``fdi``."""
    trace, summ, fdi, _ = run_all(scenario, centralized, progress)
    return trace, summ, fdi


def run_all(scenario: Scenario, centralized: bool = False, progress: Callable[[int], None] | None = None
            ) -> tuple[Trace, dict[str, Any], SimFdi | None, SimBlocklist | None]:
    """:func:`run_fdi`, and the robots' accusations and blocklist (None unless ``[resilience]`` asks for the
    blocklist); the summary holds its ``resilience`` (:func:`formation.results.trace.resilience_entry`)."""
    start = time.perf_counter()
    trace, fdi, blk = _run(scenario, centralized, progress)
    wall = time.perf_counter() - start
    extra: dict[str, Any] = {}
    if fdi is not None:
        extra["fdi"] = fdi_summary(scenario, fdi.events, fdi.compensation())
    if blk is not None:
        extra["resilience"] = resilience_entry(scenario, blk.events)
    windows = fault_windows_entry(scenario, trace, twin=not centralized)
    if windows:
        extra["windows"] = windows
    return trace, scenario_summary(scenario, trace, wall, **extra), fdi, blk


def twin_formation(scenario: Scenario) -> FloatArray:
    """The formation error at every t_k of the fault-free twin of ``scenario`` (:func:`formation.results.recovery.
    fault_free_twin`) run by the reference simulator: what a fault window's extra formation error is measured over."""
    return _simulate(fault_free_twin(scenario), False, None)[0].formation_error


def fault_windows_entry(scenario: Scenario, trace: Trace, twin: bool = True) -> list[dict[str, Any]]:
    """``summary.json``'s ``windows`` (:mod:`formation.results.recovery`): per fault window its peak errors,
    recovery time and, with ``twin``, the extra formation error over the fault-free reference run of the same
    seed."""
    return windows_entry(scenario, trace.t, trace.errors, twin_formation if twin else None)
