"""From a run's ``recording.mcap`` to the same ``trace.npz`` and ``summary.json`` as ``formation sim``.

Floor 5 (the application). :class:`RunMessages` is the one reader of a run's
recording: its keys are told apart by :mod:`bus.keys`' parse functions and
its payloads checked by :mod:`bus.wire`; :func:`trace_from_recording` and the
Foxglove export (a unicycle's headings) read through it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.fdi import FdiEvent
from agents.references import team_desired_sigma2
from bus import wire
from bus.keys import parse_agent_key, parse_truth_key, validate_namespace
from bus.recording import read_recording
from experiment.scenario import Scenario
from formation.results import metrics
from formation.results.trace import Trace, z_unrecorded


class RunMessages:
    """The world's truth, the robots' estimates and their FDI events in a recording, decoded, in file order.

    Iterating yields ``(kind, robot, message)`` for every message of the
    ``kinds`` asked for: ``("truth", 0, dict)`` (:func:`bus.wire.decode`,
    kind ``truth``) on ``<namespace>/world/truth`` (any namespace when
    ``namespace`` is None), ``("estimate", i, Estimate)``
    (:func:`bus.wire.decode_estimate`) and ``("fdi", i, dict)`` on robot i's
    keys; ``message`` is None when the payload fails validation. Other keys
    are skipped. :attr:`truncated` is set once the iteration is over.
    """

    def __init__(self, path: str | Path, n_agents: int, dim: int, namespace: str | None = None,
                 kinds: tuple[str, ...] = ("truth", "estimate", "fdi")) -> None:
        self.path, self.n_agents, self.dim, self.namespace, self.kinds = path, n_agents, dim, namespace, kinds
        self.truncated = False

    def __iter__(self) -> Iterator[tuple[str, int, Any]]:
        reader = read_recording(self.path)
        n, d = self.n_agents, self.dim
        for m in reader:
            ns, i, kind = _route(m.key)
            if kind not in self.kinds:
                continue
            try:
                if kind == "truth":
                    if self.namespace is not None and ns != self.namespace:
                        continue
                    yield kind, 0, wire.decode(m.payload, kind="truth", n_agents=n)
                elif kind == "estimate":
                    yield kind, i, wire.decode_estimate(m.payload, sender=i, n_agents=n, dim=d)
                else:
                    yield kind, i, wire.decode(m.payload, kind="fdi", sender=i, n_agents=n)
            except wire.MessageError:
                yield kind, i, None
        self.truncated = bool(getattr(reader, "truncated", False))


def _route(key: str) -> tuple[str, int, str]:
    """``(ns, robot, kind)`` of a recorded key (robot 0 and kind ``truth`` for the world's truth; kind ``""``
    for a key of no robot nor of the truth)."""
    try:
        return parse_agent_key(key)
    except ValueError:
        pass
    try:
        return parse_truth_key(key), 0, "truth"
    except ValueError:
        return "", 0, ""


@dataclass
class RecordedFdi:
    """What the robots' fault detection left in a recording: their events and final compensations."""

    events: list[FdiEvent] = field(default_factory=list)
    compensation: dict[int, list[float]] = field(default_factory=dict)  # robot -> its newest fhat [m/s]

    def excluded_steps(self, event: str = "excluded", liars: Iterable[int] = ()) -> dict[int, int]:
        """``{robot: the first step any robot but the ``liars`` excluded it}`` (the team of the error metrics);
        ``event`` ``"blocklisted"``: the first step any of them blocklisted it (``[resilience]`` blocklist)."""
        out: dict[int, int] = {}
        skip = frozenset(liars)
        for e in self.events:
            if e.event == event and e.observer not in skip and e.step < out.get(e.target, e.step + 1):
                out[e.target] = e.step
        return dict(sorted(out.items()))


@dataclass(frozen=True)
class Coverage:
    """Which robots' estimates a recording holds, and up to which step (what ``summary.json``'s
    ``incomplete`` entry says, :meth:`entry`).

    ``last``: robot -> its last recorded estimate step (-1: none). ``missing``: robots the schedule had up
    that left no estimate at all. ``short``: robot -> its last step, for a robot whose estimates end before
    the recording's last step (the run completed) while the schedule had it up then: a record cut short,
    not a crash the fault log explains (a robot down by the schedule at the end is not short; a crash and
    restart leaves a gap, not an early end). ``over``: the robots the estimation error is taken over
    (every robot but the missing ones; a short one up to its last step).
    """

    last: dict[int, int]
    missing: tuple[int, ...] = ()
    short: dict[int, int] = field(default_factory=dict)

    @property
    def over(self) -> list[int]:
        return [i for i in sorted(self.last) if i not in self.missing]

    @property
    def whole(self) -> bool:
        return not self.missing and not self.short


def coverage(scenario: Scenario, last: dict[int, int], last_step: int) -> Coverage:
    """:class:`Coverage` of a recording whose robots' last estimate steps are ``last`` and whose world's truth
    ends at ``last_step``. Short records are judged only when the recording reaches the run's last step (an
    interrupted run ends at different steps for each process)."""
    sched = scenario.schedule
    down_end = sched.state_at(scenario.time(max(last_step, 0))).down if sched.crashes else frozenset()

    def ever_up(i: int) -> bool:
        if not sched.crashes:
            return True
        return any(i not in sched.state_at(scenario.time(k)).down for k in range(max(last_step, 0) + 1))

    missing = tuple(i for i, s in sorted(last.items()) if s < 0 and last_step >= 0 and ever_up(i))
    short: dict[int, int] = {}
    if last_step >= scenario.n_steps:
        short = {i: s for i, s in sorted(last.items()) if 0 <= s < last_step and i not in down_end}
    return Coverage(dict(last), missing, short)


def trace_from_recording(path: str | Path, scenario: Scenario, namespace: str, *,
                         truncate: bool = False) -> tuple[Trace, dict[str, Any], RecordedFdi | None]:
    """Rebuild a :class:`~formation.results.trace.Trace` from a recording (:func:`read_run`, every robot's
    estimates taken as they are: a robot with none holds its initial estimate)."""
    trace, stats, fdi, _ = read_run(path, scenario, namespace, truncate=truncate, over_recorded=False)
    return trace, stats, fdi


def read_run(path: str | Path, scenario: Scenario, namespace: str, *, truncate: bool = False,
             over_recorded: bool = True) -> tuple[Trace, dict[str, Any], RecordedFdi | None, Coverage]:
    """Rebuild a :class:`~formation.results.trace.Trace` from a recording, and say whose estimates it holds.

    ``x[k]`` is the world's true state of step k; ``xhat[k, i]`` robot i's
    estimate of step k. A step with no message (real-time runs, a killed run)
    holds the previous one (the initial estimate before the first); a step at
    which the scenario's schedule has robot i down is NaN, as in the simulator. Messages
    that fail validation are skipped and counted in the returned stats, whose
    ``last_step`` is the last step of the world's truth in the recording (-1
    when there is none) and ``truncated`` whether the file ended without its
    summary (a killed writer).

    With ``truncate`` the trace ends at ``last_step`` (at least step 0): what
    an interrupted run's recording holds, without steps it never reached.

    With fault detection on (``[fdi]``), also every robot's z (carried by its
    estimates: the estimate of step k holds the z of step k - 1; NaN at the steps a robot was down and the
    step before, whose estimate it never sent: :func:`~formation.results.trace.z_unrecorded`), its FDI
    events (``<ns>/agent/<i>/fdi``) and compensations; the errors are then over
    the team (robots excluded from the step they were first excluded).

    With the blocklist (``[resilience]`` mode blocklist or both), also every robot's accusations and
    blocklistings (``fdi`` messages of events ``accused`` and ``blocklisted``) in the returned events; the
    errors are then over the robots not blocklisted (from the step any robot first blocklisted them), as the
    simulator's; with both, over the robots neither excluded nor blocklisted (from the earlier step).

    With ``over_recorded`` the estimation error is over the robots whose
    estimates are recorded (:class:`Coverage`): a robot with no estimate is
    NaN throughout, a short one NaN after its last step (left out of the
    maximum, :func:`metrics.estimation_error`), instead of a held estimate
    that never moved. A whole recording gives the same trace either way.
    """
    n, d, K = scenario.n_agents, scenario.dim, scenario.n_steps
    x = np.full((K + 1, n, d), np.nan)
    xhat = np.full((K + 1, n, n, d), np.nan)
    stats: Counter[str] = Counter()
    steps = {i: SenderSteps() for i in range(1, n + 1)}
    last_step = -1
    blocklist = scenario.resilience is not None and scenario.resilience.blocklist
    # the blocklist's accusations come as fdi messages too (events "accused" and "blocklisted")
    fdi = RecordedFdi() if scenario.fdi is not None or blocklist else None
    z = np.full((K + 1, n, n), np.nan) if scenario.fdi is not None else None
    kinds = ("truth", "estimate", "fdi") if fdi is not None else ("truth", "estimate")
    reader = RunMessages(path, n, d, validate_namespace(namespace), kinds)
    for kind, i, msg in reader:
        if kind == "truth":
            if msg is None:
                stats["bad_truth"] += 1
                continue
            if msg["step"] <= K:
                x[msg["step"]] = wire.truth_arrays(msg)[0]
                stats["truth"] += 1
                last_step = max(last_step, msg["step"])
        elif kind == "estimate":
            if msg is None:
                stats["bad_estimate"] += 1
                continue
            est = msg
            accepted = steps[i].accept(est.step, est.array)
            if not accepted:
                stats["bad_estimate"] += 1
            for step, array in accepted:
                if step <= K:
                    xhat[step, i - 1] = array
                    stats["estimate"] += 1
            if fdi is not None and z is not None and est.fdi is not None and accepted and 1 <= est.step <= K + 1:
                z[est.step - 1, i - 1] = est.fdi.z
                if est.fdi.fhat is not None:
                    fdi.compensation[i] = est.fdi.fhat.tolist()
        elif fdi is not None:
            if msg is None:
                stats["bad_fdi"] += 1
                continue
            fdi.events.append(FdiEvent(msg["step"], i, msg["event"], msg["target"], msg["z"], msg["residual"],
                                       tuple(msg.get("fhat", ()))))
            stats["fdi"] += 1
    stats["truncated"] = int(reader.truncated)
    stats["last_step"] = last_step
    cover = coverage(scenario, {i: min(max(s.seen, default=-1), K) for i, s in steps.items()}, last_step)
    if truncate:
        end = max(last_step, 0) + 1
        x, xhat = x[:end], xhat[:end]
        if z is not None:
            z = z[:end]
    if np.isnan(x[0]).any():
        x[0] = scenario.initial_positions
    init = scenario.initial_estimate_array()
    for i in range(n):
        if np.isnan(xhat[0, i]).any():
            xhat[0, i] = init[i]
    _fill_forward(x)
    _fill_forward(xhat)
    if z is not None:  # a step with no z (the last one, a slot a robot skipped) holds the one before
        z[0][np.isnan(z[0])] = 0.0
        _fill_forward(z)
    if scenario.schedule.crashes:  # a robot that was down has no estimate then (as in the simulator)
        for k in range(x.shape[0]):
            down = scenario.schedule.state_at(scenario.time(k)).down
            for i in down:
                xhat[k, i - 1] = np.nan
        if z is not None:  # nor a z, nor the z of the step before (its estimate never sent: it parked)
            z[z_unrecorded(scenario, np.arange(z.shape[0]))] = np.nan
    if over_recorded:  # the estimates that are not there are not held (the error is over the others)
        for i in cover.missing:
            xhat[:, i - 1] = np.nan
        for i, s in cover.short.items():
            xhat[s + 1:, i - 1] = np.nan
    t = scenario.times()[: x.shape[0]]
    des = scenario.desired(t)
    team = None
    if fdi is not None:
        fdi.events.sort(key=lambda e: (e.step, e.observer, e.target, e.event))
        # out of the team: excluded (FDI) or blocklisted by an honest robot, the earlier (a liar's view is its own)
        out = fdi.excluded_steps("excluded", scenario.liars)
        for v, at in fdi.excluded_steps("blocklisted", scenario.liars).items():
            out[v] = min(at, out.get(v, at))
        team = metrics.team_from_exclusions(t.size - 1, n, dict(sorted(out.items())))
    sigma2_d = des.sigma2 if team is None else team_desired_sigma2(scenario.desired_team, t, team, scenario.dim)
    errors = metrics.team_errors(x, xhat, des.sigma1, sigma2_d, team)
    trace = Trace(
        t=t, x=x, xhat=xhat, xhat_step=np.arange(t.size), **errors,
        sigma1_d=des.sigma1, sigma2_d=sigma2_d, team=team, fdi_z=z,
    )
    return trace, dict(stats), fdi, cover


#: A recorded estimate older than its sender's newest may fill a hole this many steps back (a message
#: a partition took from the recorder, fetched from the sender's queryable once it was back).
HOLE_WINDOW_STEPS = 128


class SenderSteps:
    """Which of one robot's recorded estimates to believe.

    Zenoh keeps each publisher's order but not the order across publishers, so
    a robot's estimates are checked against its own previous step only: never
    backwards (a forged past step), except into a hole (a step of the last
    :data:`HOLE_WINDOW_STEPS` with no estimate yet: what the orchestrator
    fetched after a partition), at most :data:`wire.MAX_STEP_AHEAD` ahead. A
    larger jump (a real-time robot that fell behind skips slots) is accepted
    once the sender's next estimate continues from it; a forged far-future
    step is never continued.
    """

    def __init__(self) -> None:
        self.last = -1
        self.pending: tuple[int, np.ndarray] | None = None
        self.seen: set[int] = set()

    def accept(self, step: int, array: np.ndarray) -> list[tuple[int, np.ndarray]]:
        out = self._accept(step, array)
        self.seen.update(s for s, _ in out)
        return out

    def _accept(self, step: int, array: np.ndarray) -> list[tuple[int, np.ndarray]]:
        out: list[tuple[int, np.ndarray]] = []
        if self.pending is not None and step == self.pending[0] + 1:
            out.append(self.pending)
            self.last = self.pending[0]
        self.pending = None
        if step < self.last:
            if step not in self.seen and step >= self.last - HOLE_WINDOW_STEPS:
                out.append((step, array))  # a hole filled afterwards
            return out
        if step > self.last + wire.MAX_STEP_AHEAD:
            self.pending = (step, array)
            return out
        self.last = step
        out.append((step, array))
        return out


def _fill_forward(a: np.ndarray) -> None:
    """Replace NaN rows along axis 0 by the previous step's values, in place."""
    for k in range(1, a.shape[0]):
        missing = np.isnan(a[k])
        if missing.any():
            a[k][missing] = a[k - 1][missing]
