"""The orchestrator's fault desk: the live fault tables of a run, and the panel's requests turned into entries.

Floor 5 (the application); pure: no Zenoh, no clock (the steps and wall times
are arguments). The orchestrator is the single owner of a run's faults. It
starts from the scenario's own ``[[faults]]``, ``[[crashes]]`` and
``[[actuator_faults]]``; every request (from a panel, a script, chaos or the
supervisor) adds entries or ends open ones, at a step the caller chooses (in
lockstep beyond every step already permitted, so the run stays reproducible).
After each change the whole tables go out as the next version of the run's
schedule (``<ns>/schedule``), and each applied fault goes on the record
(``<ns>/faults``, ``DIR/faults.jsonl``).

Requests (``op`` and ``args``), as ``formation panel`` sends them:

=========================  =====================================================
``drop a b``               link a-b carries nothing (both directions)
``restore a b``            end every live fault on link a-b (any not from the
                           scenario: a panel's, a script's, chaos's)
``loss a b p``             each message on a-b is lost with probability p
``delay a b steps``        a-b carries the estimates of ``steps`` steps before
``partition groups``       drop every link between groups (robots not listed
                           form one more group)
``isolate i``              drop every link of robot i
``heal``                   end every live fault; restart robots killed live
``kill i``                 crash robot i (its process is SIGKILLed)
``restart i [cold]``       restart a down robot (warm unless ``cold``)
``burst a b g2b b2g ...``  bursty loss on a-b (Gilbert-Elliott: p_good_to_bad,
                           p_bad_to_good, loss_good, loss_bad)
``jitter a b ms``          real time: each message on a-b taken up to ms later
``stuck i`` / ``bias i v`` actuator faults on robot i's applied input
``sensor i v``             robot i's measured position off by v [m]
``drift i v``              ... off by v [m/s] times the time since the start
``noise i std``            ... with more Gaussian noise, std [m]
``lie i v [blocks]``       robot i publishes its estimate plus v (its own block,
                           or the blocks given)
``release i``              end the live actuator and sensor faults and lies of
                           robot i
``schedule table entry``   an entry in the scenario's schema with its own
                           times (scripts, chaos); its start must be ahead
=========================  =====================================================

Every request that applies a fault (all but ``restore``, ``release``,
``heal``, ``restart`` and ``schedule``) takes ``for`` [s]: the fault ends by
itself that long after it starts (at least one step), and its record says when.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from experiment.scenario import BURST_KEYS, FAULT_TABLES, Scenario, ScenarioError
from topology.schedule import first_step, undirected

__all__ = ["MAX_LIVE_DELAY_STEPS", "PANEL_OPS", "TIMED_OPS", "Applied", "Event", "FaultDesk", "Refused", "entry_times",
           "phase"]

#: The requests that apply a fault, and so take ``for`` (a duration [s] after which it ends by itself).
TIMED_OPS = frozenset({"drop", "loss", "delay", "burst", "jitter", "partition", "isolate", "kill", "stuck", "bias",
                       "sensor", "drift", "noise", "lie"})

#: The requests a panel, a script or chaos may send (``crashed`` is the supervisor's own).
PANEL_OPS = TIMED_OPS | {"restore", "heal", "restart", "release", "schedule"}

#: The parameters of a fault entry that go on its record, besides its kind and targets.
_PARAMS = ("p", "steps", *BURST_KEYS, "max_ms", "bias", "rate", "std", "offset", "blocks")

#: The longest delay a live request may set [steps]: the robots keep this many steps of
#: their own and their neighbours' estimates, so a delay that starts now finds what it needs.
MAX_LIVE_DELAY_STEPS = 20


class Refused(ValueError):
    """A request the desk cannot apply; the message is the one-line reason."""


@dataclass(frozen=True)
class Event:
    """One applied fault or its end, for the record (``<ns>/faults``, ``faults.jsonl``)."""

    id: int
    event: str  # "apply" or "end"
    source: str
    table: str
    entry: dict[str, Any]
    step: int
    t: float

    def record(self, wall: float) -> dict[str, Any]:
        """The ``faults.jsonl`` line: wall time, t, step, kind, targets, parameters, source."""
        entry = self.entry
        if self.table == "faults":
            kind, targets = entry["kind"], list(entry["link"])
            params = {k: entry[k] for k in _PARAMS if k in entry}
        elif self.table == "crashes":
            kind, targets = ("crash" if self.event == "apply" else "restart"), [entry["agent"]]
            params = {"warm": entry.get("warm", True)} if self.event == "end" else {}
        elif self.table == "network":  # applied by a panel to the real network or containers: recorded only
            kind, targets, params = entry["kind"], list(entry["targets"]), dict(entry["params"])
        else:
            kind, targets = entry["kind"], [entry["agent"]]
            params = {k: entry[k] for k in _PARAMS if k in entry}
        t = float(f"{self.t:.12g}")  # for reading; the entry keeps the exact t_k the runtime compares
        out = {"wall": wall, "t": t, "step": self.step, "event": self.event, "kind": kind,
               "targets": targets, "params": params, "source": self.source, "id": self.id, "table": self.table}
        end = entry.get("restart" if self.table == "crashes" else "end")
        if self.event == "apply" and isinstance(end, int | float) and not isinstance(end, bool) \
                and math.isfinite(end):
            out["end"] = float(f"{end:.12g}")  # given with its end (a timed command, a script, chaos)
        if self.table == "network":
            out["level"] = "network"
        return out


@dataclass
class Applied:
    """What a request did: the events it caused and the step they take effect at."""

    step: int
    events: list[Event] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return bool(self.events)


@dataclass
class _Record:
    id: int
    table: str
    entry: dict[str, Any]
    source: str
    recorded: set[str] = field(default_factory=set)  # "apply", "end": which of its events are on the record


class FaultDesk:
    """The live fault tables of a run (module docstring).

    Parameters
    ----------
    scenario : Scenario
        The run's scenario; its fault tables are the desk's first ones (source ``"scenario"``).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.base = scenario
        self.version = 0
        self._records: list[_Record] = []
        self._next_id = 0
        self._due_from: float | None = None  # the first step at which due() has something (None: not known)
        self._for_steps = 0  # during a timed request: its duration [steps]
        for table, entries in scenario.fault_tables().items():
            for entry in entries:
                self._add(table, entry, "scenario")
        self.scenario = scenario

    # ------------------------------------------------------------------ state
    def tables(self) -> dict[str, list[dict[str, Any]]]:
        """The fault tables in force, in the scenario's schema (what ``<ns>/schedule`` carries)."""
        out: dict[str, list[dict[str, Any]]] = {table: [] for table in FAULT_TABLES}
        for r in self._records:
            out[r.table].append(dict(r.entry))
        return out

    def records(self) -> list[dict[str, Any]]:
        return [{"id": r.id, "table": r.table, "entry": dict(r.entry), "source": r.source} for r in self._records]

    def due(self, step: int) -> list[Event]:
        """The applies and ends the run has reached by ``step`` that are not on the record yet, each once.

        A request's own events are on the record when it is applied (the
        orchestrator records what :meth:`request` returns). What comes later
        by itself is returned here as the run reaches it: the scenario's
        entries, and the end of every entry given with its end (a script's, a
        chaos fault, the scenario's), at the times in force (a panel may have
        ended one early).
        """
        if self._due_from is None:
            self._due_from = min((k for r in self._records for k in self._pending_steps(r)), default=math.inf)
        if step < self._due_from:
            return []  # the common case: the monitor asks at every poll
        out = []
        for r in self._records:
            start, end = entry_times(r.table, r.entry)
            for event, t in (("apply", start), ("end", end)):
                if event not in r.recorded and math.isfinite(t) and first_step(t, self.base.dt) <= step:
                    r.recorded.add(event)
                    out.append(Event(r.id, event, r.source, r.table, dict(r.entry), first_step(t, self.base.dt), t))
        self._due_from = None
        return sorted(out, key=lambda e: (e.step, e.id, e.event != "apply"))

    def _pending_steps(self, r: _Record) -> list[int]:
        start, end = entry_times(r.table, r.entry)
        return [first_step(t, self.base.dt) for event, t in (("apply", start), ("end", end))
                if event not in r.recorded and math.isfinite(t)]

    def down_at(self, step: int) -> frozenset[int]:
        return self.scenario.schedule.state_at(self.scenario.time(step)).down

    # ------------------------------------------------------------------ requests
    def request(self, op: str, args: dict[str, Any], *, step: int, source: str = "panel") -> Applied:
        """Apply request ``op`` from ``step`` on; returns what changed.

        Raises
        ------
        Refused
            With the one-line reason (unknown robot, a link that does not
            exist, a robot that is not down, a bad entry, ...).
        """
        handler = getattr(self, f"_op_{op.replace('-', '_')}", None)
        if handler is None:
            raise Refused(f"unknown request {op!r}")
        self._for_steps = self._duration(op, args.get("for"))
        t = self.base.time(step)
        before = self._snapshot()
        try:
            events = handler(args, step, t, source)
            self._rebuild()
        except Refused:
            self._restore(before)
            raise
        except ScenarioError as exc:
            self._restore(before)
            raise Refused(str(exc)) from exc
        finally:
            self._for_steps = 0
        if events or self._records_changed(before):
            self.version += 1
        return Applied(step, events)

    def _duration(self, op: str, value: Any) -> int:
        """``for`` [s] as whole steps (at least one; 0: none given)."""
        if value is None:
            return 0
        if op not in TIMED_OPS:
            raise Refused(f"{op} takes no duration: only a request that applies a fault ends by itself")
        if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value > 0):
            raise Refused(f"duration {value!r} is not a number of seconds > 0")
        return max(1, round(value / self.base.dt))

    def _records_changed(self, before: tuple[list[_Record], int]) -> bool:
        return [(r.id, r.entry) for r in before[0]] != [(r.id, r.entry) for r in self._records]

    def _snapshot(self) -> tuple[list[_Record], int]:
        return [dataclasses.replace(r, entry=dict(r.entry), recorded=set(r.recorded)) for r in self._records], \
            self._next_id

    def _restore(self, snap: tuple[list[_Record], int]) -> None:
        self._records, self._next_id = snap
        self._rebuild()

    def _rebuild(self) -> None:
        self.scenario = self.base.with_fault_tables(self.tables(), "the run's schedule")
        self._due_from = None

    def _add(self, table: str, entry: dict[str, Any], source: str) -> _Record:
        r = _Record(self._next_id, table, dict(entry), source)
        self._next_id += 1
        self._records.append(r)
        return r

    def _apply(self, table: str, entry: dict[str, Any], step: int, t: float, source: str) -> Event:
        if self._for_steps:  # a timed request: its end goes in with it, and comes by itself (due())
            end = self.base.time(step + self._for_steps)
            entry = {**entry, "restart": end, "warm": True} if table == "crashes" else {**entry, "end": end}
        r = self._add(table, entry, source)
        r.recorded.add("apply")
        return Event(r.id, "apply", source, table, dict(r.entry), step, t)

    def _end(self, r: _Record, step: int, t: float, source: str, **extra: Any) -> Event:
        start, _ = entry_times(r.table, r.entry)
        if t <= start:  # it began at this very step: it ends one step later
            step = first_step(start, self.base.dt) + 1
            t = self.base.time(step)
        key = "restart" if r.table == "crashes" else "end"
        r.entry[key] = t
        r.entry.update(extra)
        r.recorded.add("end")
        return Event(r.id, "end", source, r.table, dict(r.entry), step, t)

    def _open(self, table: str, t: float, *, source: str | None = None) -> list[_Record]:
        """Entries of ``table`` in force at ``t`` (started, not ended), optionally of one source."""
        out = []
        for r in self._records:
            if r.table != table or (source is not None and r.source != source):
                continue
            start, end = entry_times(table, r.entry)
            if start <= t < end:
                out.append(r)
        return out

    # -- checks
    def _robot(self, value: Any, name: str = "robot") -> int:
        n = self.base.n_agents
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= n:
            raise Refused(f"{name} {value!r} does not exist (robots are 1..{n})")
        return value

    def _links(self) -> set[tuple[int, int]]:
        """Every link of any graph of the schedule, as undirected pairs."""
        out: set[tuple[int, int]] = set()
        for _, g in self.base.schedule.graphs():
            out |= {undirected(e) for e in g.edges}
        return out

    def _link(self, args: dict[str, Any]) -> tuple[int, int]:
        a, b = self._robot(args.get("a")), self._robot(args.get("b"))
        if undirected((a, b)) not in self._links():
            raise Refused(f"there is no link {a}-{b} in any graph of the scenario")
        return (a, b)

    # -- link faults
    def _link_fault(self, args: dict[str, Any], t: float, kind: str, **params: Any) -> dict[str, Any]:
        a, b = self._link(args)
        return {"link": [a, b], "kind": kind, "start": t, **params}

    def _op_drop(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return [self._apply("faults", self._link_fault(args, t, "drop"), step, t, source)]

    def _op_loss(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        p = args.get("p")
        if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
            raise Refused(f"loss probability {p!r} is not a number in [0, 1]")
        return [self._apply("faults", self._link_fault(args, t, "loss", p=float(p)), step, t, source)]

    def _op_delay(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        m = args.get("steps")
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= MAX_LIVE_DELAY_STEPS:
            raise Refused(f"delay {m!r} is not a whole number of steps in 1..{MAX_LIVE_DELAY_STEPS}")
        return [self._apply("faults", self._link_fault(args, t, "delay", steps=m), step, t, source)]

    def _op_burst(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        params = {k: args[k] for k in BURST_KEYS if k in args}  # the scenario's checks name a bad one
        return [self._apply("faults", self._link_fault(args, t, "burst", **params), step, t, source)]

    def _op_jitter(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return [self._apply("faults", self._link_fault(args, t, "jitter", max_ms=args.get("max_ms")), step, t,
                            source)]

    def _op_restore(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        link = undirected(self._link(args))
        open_ = [r for r in self._open("faults", t) if r.source != "scenario" and undirected(r.entry["link"]) == link]
        if not open_:
            raise Refused(f"no panel fault is in force on link {link[0]}-{link[1]}")
        return [self._end(r, step, t, source) for r in open_]

    def _op_partition(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        groups = args.get("groups")
        if not isinstance(groups, list) or not groups or not all(isinstance(g, list) and g for g in groups):
            raise Refused("a partition needs groups of robots, e.g. 1,2 3,4,5")
        seen: dict[int, int] = {}
        for k, group in enumerate(groups):
            for i in group:
                self._robot(i)
                if i in seen:
                    raise Refused(f"robot {i} is in two groups")
                seen[i] = k
        rest = [i for i in range(1, self.base.n_agents + 1) if i not in seen]
        for i in rest:
            seen[i] = len(groups)
        cut = sorted(link for link in self._links() if seen[link[0]] != seen[link[1]])
        if not cut:
            raise Refused("no link crosses these groups")
        return [self._apply("faults", {"link": list(link), "kind": "drop", "start": t}, step, t, source)
                for link in cut]

    def _op_isolate(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        cut = sorted(link for link in self._links() if i in link)
        return [self._apply("faults", {"link": list(link), "kind": "drop", "start": t}, step, t, source)
                for link in cut]

    # -- crashes
    def _op_kill(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        if i in self.down_at(step) or any(r.entry["agent"] == i and r.entry["at"] >= t
                                          for r in self._records if r.table == "crashes"):
            raise Refused(f"robot {i} is already down (or going down) at step {step}")
        return [self._apply("crashes", {"agent": i, "at": t}, step, t, source)]

    def _op_restart(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        warm = not bool(args.get("cold", False))
        crash = [r for r in self._open("crashes", t) if r.entry["agent"] == i]
        if not crash:
            raise Refused(f"robot {i} is not down at step {step}: nothing to restart")
        return [self._end(crash[0], step, t, source, warm=warm)]

    def _op_crashed(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        """The supervisor: robot i's process died on its own at step ``at_step``; it restarts at ``step``."""
        i = self._robot(args.get("robot"))
        at_step = args.get("at_step")
        if isinstance(at_step, bool) or not isinstance(at_step, int) or not 0 <= at_step < step:
            raise Refused(f"a crash noticed at step {at_step!r} must come before its restart at step {step}")
        for r in self._open("crashes", self.base.time(at_step)):
            if r.entry["agent"] == i:
                raise Refused(f"robot {i} is already down at step {at_step}")
        at = self.base.time(at_step)
        event = self._apply("crashes", {"agent": i, "at": at}, at_step, at, source)
        return [event, self._end(self._records[-1], step, t, source, warm=True)]

    # -- actuator faults
    def _op_stuck(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        return [self._apply("actuator_faults", {"agent": i, "kind": "stuck", "start": t}, step, t, source)]

    def _op_bias(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        bias = args.get("bias")
        if not isinstance(bias, list) or len(bias) != self.base.dim or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in bias):
            raise Refused(f"a bias needs {self.base.dim} finite numbers (the scenario's dim); got {bias!r}")
        entry = {"agent": i, "kind": "bias", "start": t, "bias": [float(v) for v in bias]}
        return [self._apply("actuator_faults", entry, step, t, source)]

    # -- sensor faults and lies
    def _robot_fault(self, args: dict[str, Any], step: int, t: float, source: str, kind: str,
                     **params: Any) -> list[Event]:
        i = self._robot(args.get("robot"))
        entry = {"agent": i, "kind": kind, "start": t, **{k: v for k, v in params.items() if v is not None}}
        return [self._apply("robot_faults", entry, step, t, source)]  # the scenario's checks name a bad value

    def _op_sensor(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return self._robot_fault(args, step, t, source, "sensor_bias", bias=args.get("bias"))

    def _op_drift(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return self._robot_fault(args, step, t, source, "sensor_drift", rate=args.get("rate"))

    def _op_noise(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return self._robot_fault(args, step, t, source, "noise_burst", std=args.get("std"))

    def _op_lie(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        return self._robot_fault(args, step, t, source, "lie", mode=args.get("mode"), offset=args.get("offset"),
                                 rate=args.get("rate"), std=args.get("std"), blocks=args.get("blocks"),
                                 accuse=args.get("accuse"), forge=args.get("forge"), excuse=args.get("excuse"),
                                 false_fdi=args.get("false_fdi"), forge_fdi=args.get("forge_fdi"))

    def _op_release(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        i = self._robot(args.get("robot"))
        open_ = [r for table in ("actuator_faults", "robot_faults") for r in self._open(table, t)
                 if r.source != "scenario" and r.entry["agent"] == i]
        if not open_:
            raise Refused(f"no panel actuator fault, sensor fault or lie is in force on robot {i}")
        return [self._end(r, step, t, source) for r in open_]

    def _op_heal(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        events = []
        for table in ("faults", "actuator_faults", "robot_faults"):
            events += [self._end(r, step, t, source) for r in self._open(table, t) if r.source != "scenario"]
        events += [self._end(r, step, t, source, warm=True) for r in self._open("crashes", t)
                   if r.source != "scenario"]
        # entries a panel scheduled to start later are cancelled: after heal nothing of the panel's remains
        for r in [r for r in self._records if r.source != "scenario" and entry_times(r.table, r.entry)[0] > t]:
            self._records.remove(r)
            start, _ = entry_times(r.table, r.entry)
            events.append(Event(r.id, "end", source, r.table, {**r.entry, "cancelled": True},
                                first_step(start, self.base.dt), start))
        return events

    # -- scheduled entries (scripts, chaos)
    def _op_schedule(self, args: dict[str, Any], step: int, t: float, source: str) -> list[Event]:
        """Entries with their own times: ``table`` and ``entry``, or ``entries`` [[table, entry], ...], all or none."""
        pairs = args.get("entries")
        if pairs is None:
            pairs = [[args.get("table"), args.get("entry")]]
        if not isinstance(pairs, list) or not pairs:
            raise Refused("a schedule request needs entries")
        events = []
        for k, pair in enumerate(pairs):
            if not isinstance(pair, list) or len(pair) != 2:
                raise Refused(f"entry {k}: expected [table, entry]")
            table, entry = pair
            if table not in FAULT_TABLES or not isinstance(entry, dict):
                raise Refused(f"entry {k}: a scheduled fault needs a table ({', '.join(FAULT_TABLES)}) and an entry")
            start, _ = entry_times(table, entry)
            if not start >= t:
                raise Refused(f"{table} entry {k} starts at t = {start:g} s, before the first step still open "
                              f"to changes (t = {t:g} s, step {step})")
            events.append(self._apply(table, entry, first_step(start, self.base.dt), start, source))
        return events


def phase(table: str, entry: dict[str, Any], t: float) -> str:
    """Where an entry of ``table`` stands at run time ``t`` [s]: ``"in force"``, ``"scheduled"`` or ``"ended"``."""
    start, end = entry_times(table, entry)
    return "scheduled" if t < start else "in force" if t < end else "ended"


def entry_times(table: str, entry: dict[str, Any]) -> tuple[float, float]:
    """(start, end) of an entry of ``table`` [s]; end ``inf`` when open."""
    if table == "crashes":
        start, end = entry.get("at"), entry.get("restart", math.inf)
    else:
        start, end = entry.get("start"), entry.get("end", math.inf)
    if isinstance(start, bool) or not isinstance(start, int | float):
        raise Refused(f"{table} entry {entry!r} has no start time")
    return float(start), float(end) if isinstance(end, int | float) and not isinstance(end, bool) else math.inf
