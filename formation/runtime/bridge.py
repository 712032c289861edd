"""The fault bridge: the fault desk's changes out to the run, and the panels' requests in.

Floor 5 (the application), :mod:`formation.runtime`.

Every change of the desk (:class:`formation.faults.desk.FaultDesk`) goes on ``<ns>/schedule`` (the tables
in force), every applied fault on ``<ns>/faults``, in ``DIR/faults.jsonl`` and to a live view, and
``DIR/replay.toml`` is rewritten; a panel's request (``<ns>/panel``) is applied at :meth:`FaultBridge.apply_step`
or refused. The bridge also owns the run's control messages (start, lockstep permits), which a late process
reads back from ``<ns>/run/*``.
"""

from __future__ import annotations

import bisect
import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

import zenoh

from bus import keys, wire
from bus.records import RecordedPublisher
from experiment.scenario import dumps
from formation.faults.desk import PANEL_OPS, Event, Refused
from formation.runtime.state import RunState
from topology.schedule import first_step

__all__ = ["FaultBridge", "Outlets", "PERMIT_LOW", "PERMIT_WINDOW", "REAL_TIME_LEAD_STEPS"]

#: Lockstep: steps the orchestrator permits ahead of the newest tick, and how
#: few it lets remain before it permits more. A live request takes effect just
#: past the permit, so at most PERMIT_WINDOW + 1 steps after the tick it came in.
PERMIT_WINDOW = 50
PERMIT_LOW = 40
#: Real time: a live request takes effect this many steps after the newest tick.
REAL_TIME_LEAD_STEPS = 2
#: A network fault's record may say when it was in place (``wall``) at most this far from now [s].
RECORD_WALL_SLACK_S = 600.0
#: Lockstep: (Unix time, step) of the ticks the monitor saw, to place a network fault's time at a step.
TICK_HISTORY = 4096


@dataclass(frozen=True)
class Outlets:
    """Where the bridge puts the desk's changes: the ``<ns>/control``, ``<ns>/schedule`` and ``<ns>/faults``
    publishers, and ``DIR/faults.jsonl``."""

    ctl: RecordedPublisher
    schedule: RecordedPublisher
    faults: RecordedPublisher
    faults_log: IO[str]


class FaultBridge:
    """The desk's changes published and recorded; panel requests served. ``status_doc`` answers ``status``.

    The publishers, the faults log, the live view and the panel queryable are set by the orchestrator once
    its session is open (:meth:`open`).
    """

    def __init__(self, run: RunState, status_doc: Callable[[], dict[str, Any]]) -> None:
        self.run = run
        self.status_doc = status_doc
        self._outlets: Outlets | None = None
        self.live: Any = None  # formation.foxglove.live.LiveView, when the run serves one
        self.panel_q: Any = None  # the <ns>/panel queryable's ring
        self.fdi_sub: Any = None  # the robots' FDI events (a ring), when the scenario detects faults
        self.fdi_named: set[tuple[str, int]] = set()
        self.run_replies: dict[str, bytes] = {}  # what <ns>/run/* answers: start, schedule, permit
        self.network_serial = 10**6  # ids of network faults (recorded only), apart from the desk's
        self.tick_walls: deque[tuple[float, int]] = deque(maxlen=TICK_HISTORY)  # (wall, step) as ticks came

    def open(self, pub_ctl: RecordedPublisher, pub_schedule: RecordedPublisher, pub_faults: RecordedPublisher,
             faults_log: IO[str], live: Any, panel_q: Any, fdi_sub: Any) -> None:
        self._outlets = Outlets(pub_ctl, pub_schedule, pub_faults, faults_log)
        self.live, self.panel_q, self.fdi_sub = live, panel_q, fdi_sub

    @property
    def outlets(self) -> Outlets:
        """The publishers and the faults log (:meth:`open`).

        Raises
        ------
        RuntimeError
            Before :meth:`open`: nothing can be published before the orchestrator's session is open.
        """
        if self._outlets is None:
            raise RuntimeError("the fault bridge is not open yet: its publishers and faults log come with the "
                               "orchestrator's session (FaultBridge.open)")
        return self._outlets

    # ------------------------------------------------------------------ out: the desk's changes
    def write_replay(self) -> None:
        """``DIR/replay.toml``: the scenario with every fault applied so far written in (``formation sim`` reads it)."""
        (self.run.out / "replay.toml").write_text(dumps(self.run.desk.scenario.to_doc()))

    def on_run_query(self, query: zenoh.Query) -> None:
        # Cached bytes only: a callback does no work.
        for item, payload in list(self.run_replies.items()):
            query.reply(keys.run_item_key(self.run.ns, item), payload)

    def publish_schedule(self) -> None:
        payload = wire.encode_schedule(self.run.desk.version, self.run.desk.tables())
        self.run_replies["schedule"] = payload
        self.outlets.schedule.put(payload)
        self.write_replay()

    def grant(self, step: int) -> None:
        self.run.permit = step
        # The schedule version the permit was granted under: a process holds the
        # permit back until it has that version (the two travel on separate keys).
        payload = wire.encode_control("permit", step=step, params={"schedule": self.run.desk.version})
        self.run_replies["permit"] = payload
        self.outlets.ctl.put(payload)

    def start(self) -> None:
        """The schedule, the first permit (lockstep) and the start, which fixes the run's t0."""
        run = self.run
        self.publish_schedule()
        if run.opts.clock == "sim":
            self.grant(PERMIT_WINDOW)
            run.t0 = time.time()
        else:
            run.t0 = time.time() + 0.5
        params: dict[str, str | float] = {"clock": run.opts.clock}
        if run.opts.orphan_timeout is not None:  # processes with no parent follow it (bus.node.Node.orphan_limit)
            params["orphan_timeout"] = run.opts.orphan_timeout
        start = wire.encode_control("start", t=run.t0, params=params)
        self.run_replies["start"] = start
        self.outlets.ctl.put(start)

    def record(self, events: list[Event], wall: float | None = None) -> None:
        wall = time.time() if wall is None else wall
        out = self.outlets
        for e in events:
            out.faults.put(wire.encode_fault(e.id, e.event, e.source, e.table, e.entry, e.step, e.t, wall))
            record = e.record(wall)
            out.faults_log.write(json.dumps(record) + "\n")
            if self.live is not None:
                self.live.add_fault(record)
        out.faults_log.flush()

    def publish_changes(self, events: list[Event]) -> None:
        if events:
            self.publish_schedule()
            self.record(events)

    def record_due(self) -> None:
        """The scenario's own faults, and the ends of scheduled ones (scripts, chaos), go on the record as the
        run reaches them."""
        due = self.run.desk.due(max(self.run.last_step, 0))
        if due:
            self.record(due)

    def note_tick(self, step: int) -> None:
        self.tick_walls.append((time.time(), step))

    # ------------------------------------------------------------------ in: requests
    def apply_step(self) -> int:
        """The first step a live request may change: past the permit in lockstep, just ahead in real time."""
        if self.run.opts.clock == "sim":
            return self.run.permit + 1
        return max(self.run.last_step, 0) + REAL_TIME_LEAD_STEPS

    def handle_request(self, op: str, args: dict[str, Any], source: str = "panel") -> bytes:
        """One request: applied (``ok`` with the step it takes effect at) or refused with its reason."""
        run = self.run
        if op == "status":
            return wire.encode_reply(True, step=max(run.last_step, 0), data=self.status_doc())
        if op == "record":
            return self.record_network(args)
        if op not in PANEL_OPS:
            return wire.encode_reply(False, reason=f"unknown request {op!r}")
        if op == "jitter" and run.opts.clock == "sim":
            return wire.encode_reply(False, reason="jitter is real time only: a lockstep run delivers every "
                                                   "message at its step")
        step = self.apply_step()
        if step > run.sc.n_steps and op != "schedule":
            return wire.encode_reply(False, reason=f"the run ends at step {run.sc.n_steps}; nothing left to change")
        try:
            applied = run.desk.request(op, args, step=step, source=source)
        except Refused as exc:
            return wire.encode_reply(False, reason=str(exc))
        self.publish_changes(applied.events)
        return wire.encode_reply(True, step=min((e.step for e in applied.events), default=step),
                                 data={"events": [e.record(time.time()) for e in applied.events],
                                       "version": run.desk.version})

    def serve_requests(self) -> None:
        while (query := self.panel_q.try_recv()) is not None:
            try:
                msg = wire.decode(query.payload.to_bytes() if query.payload is not None else b"", kind="request")
                source = msg["args"].pop("source", "panel")
                reply = self.handle_request(msg["op"], msg["args"],
                                            source if source in ("panel", "script", "chaos") else "panel")
            except wire.MessageError as exc:
                reply = wire.encode_reply(False, reason=f"bad request: {exc}")
            query.reply(keys.panel_key(self.run.ns), reply)
            query.drop()

    def record_network(self, args: dict[str, Any]) -> bytes:
        """A fault a panel applied to the real network or containers (``--backend docker``): record it only."""
        event, kind, targets = args.get("event"), args.get("kind"), args.get("targets")
        if event not in ("apply", "end") or not isinstance(kind, str) or not isinstance(targets, list):
            return wire.encode_reply(False, reason="a record needs event (apply or end), kind and targets")
        now = time.time()
        wall = args.get("wall")
        # when the rules were in place everywhere (the panel measured it); the moment of the request otherwise
        if isinstance(wall, bool) or not isinstance(wall, int | float) or not abs(now - wall) < RECORD_WALL_SLACK_S:
            wall = now
        step = self.step_at(float(wall))
        entry = {"kind": kind, "targets": targets, "params": args.get("params") or {}, "level": "network"}
        self.network_serial += 1
        self.record([Event(self.network_serial, event, "panel", "network", entry, step, self.run.sc.time(step))],
                    wall=float(wall))
        return wire.encode_reply(True, step=step, data={"t": self.run.sc.time(step)})

    def step_at(self, wall: float) -> int:
        """The step the run was at at Unix time ``wall``: real time by the clock (the first step at or after
        it), lockstep by the ticks seen (the newest at or before it)."""
        run = self.run
        if run.t0 is None:
            return 0
        if run.opts.clock == "real":
            return min(max(first_step(wall - run.t0, run.sc.dt), 0), run.sc.n_steps)
        k = bisect.bisect_right(self.tick_walls, (wall, math.inf)) - 1
        return self.tick_walls[k][1] if k >= 0 else 0

    # ------------------------------------------------------------------ in: the robots' FDI events
    def take_fdi(self) -> None:
        """The robots' FDI events heard since the last poll: to the live view, and a line on the terminal the
        first time a robot is isolated or excluded."""
        from agents.fdi import FdiEvent

        if self.fdi_sub is None:
            return
        sc = self.run.sc
        while (sample := self.fdi_sub.handler.try_recv()) is not None:
            try:
                _, i, _ = keys.parse_agent_key(str(sample.key_expr))
                msg = wire.decode(sample.payload.to_bytes(), kind="fdi", sender=i, n_agents=sc.n_agents)
            except (ValueError, wire.MessageError):
                continue
            e = FdiEvent(msg["step"], i, msg["event"], msg["target"], msg["z"], msg["residual"],
                         tuple(msg.get("fhat", ())))
            if self.live is not None:
                self.live.add_fdi(e)
            if e.event in ("accused", "blocklisted"):  # [resilience] blocklist: who names whom, for the status
                seen = (self.run.accused if e.event == "accused" else self.run.blocklisted).setdefault(e.target, {})
                seen[i] = min(seen.get(i, e.step), e.step)
            if e.event in ("isolated", "excluded") and (e.event, e.target) not in self.fdi_named:
                self.fdi_named.add((e.event, e.target))
                what = "isolated robot" if e.event == "isolated" else "excludes robot"
                print(f"fdi: robot {i} {what} {e.target} at step {e.step} (t = {sc.time(e.step):.2f} s, "
                      f"z = {e.z:.2f}); later events in fdi.jsonl", file=sys.stderr, flush=True)
