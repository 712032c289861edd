"""The node base: one lifecycle for every runtime process (the robot and the world).

Floor 3 (plumbing). A process of the runtime is a :class:`Node` subclass that
declares its own subscribers, publishers and queryables in ``__init__`` and
implements :meth:`Node.peers`, :meth:`Node.on_message` and :meth:`Node.loop`;
everything else lives here, once:

1. :func:`run_node` logs a first line (so a crash report always has a log
   tail), opens the Zenoh session and builds the node;
2. :meth:`Node.run` declares the *alive* token ``<ns>/alive/<role>`` (after
   the subscribers: seeing the token means they are declared), waits for the
   alive tokens of every peer the node talks to, declares *ready*, and waits
   for the orchestrator's ``start`` on ``<ns>/control``;
3. the node's :meth:`Node.loop` runs the steps (lockstep or real time; a
   real-time loop sleeps through its period with :meth:`Node.sleep_until`;
   a lockstep loop enters step k only once the orchestrator's permit reaches
   k, :meth:`Node.wait_permit`);
4. :meth:`Node.linger` declares *done* (its last message went out before the
   token, on the same link) and stays until the orchestrator says ``stop``;
5. the node reports its counters and CPU, undeclares what it declared and the
   session closes.

Peers do not relay (``docs/zenoh.md``), hence the handshake: before a run
starts every pair that talks must hold a direct link and know each other's
subscriptions (``docs/protocol.md``).

Faults: every node holds the scenario it was given and, in :attr:`Node.sc`,
the same scenario with the fault tables in force: the orchestrator's newest
``<ns>/schedule`` message (scenario faults plus live ones from a panel, a
script or the supervisor). A restarted robot joins a running team instead of
starting with it (``NodeOptions.join_step``): it takes the start, the schedule
and the permit from the orchestrator's ``<ns>/run`` queryable. Every node also
watches its peers' alive tokens, so a peer that dies is noticed at once
(:meth:`Node.peer_alive`).

Partitions: a peer out of sight (its alive token gone: crashed, or cut off
by a partition) is said in the log once, and again when it is back; it is
never a reason to leave. In real time the loops go on without it; in
lockstep a node waits for what a step needs however long it takes
(:meth:`Node.holding`), asking the senders' queryables again, since a
partition longer than the lease loses what was in flight. A node with no
parent process leaves only once the orchestrator has been out of sight for
the orphan timeout (:func:`orphan_timeout`: by default longer than what is
left of the run).

Ends: a ``stop`` command, the parent process gone, the orphan timeout or
SIGTERM end a node normally (:class:`StopRun`, exit code 0, or 143 for
SIGTERM). An expected failure (:class:`NodeError`: a peer never came at
start-up, no start command) ends it with one line naming the cause and exit
code 1. Only a bug prints a traceback.

This module holds the node (:class:`Node`, :func:`run_node`); what a node is
given (:mod:`bus.options`), what it needs before it exists (:mod:`bus.bootstrap`)
and the rest of a process's plumbing (:mod:`bus.process`) have their own
modules, whose names are importable from here too.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zenoh

from bus import keys, procstat, wire
from bus.bootstrap import fetch_scenario, node_access, resolve_scenario, scenario_digest
from bus.liveliness import Presence, TokenWatch
from bus.mailbox import MAILBOX_DEPTH, Mailbox, Message
from bus.net import NetOptions, closing, open_session
from bus.options import ORPHAN_MARGIN_S, Clock, NodeOptions, child_options, load_child_scenario, orphan_timeout
from bus.overload import MissedPeriods, overload_line
from bus.process import (
    NodeError,
    ParentWatch,
    StopRun,
    clean_warnings,
    cpu_report,
    freeze_heap,
    lower_priority,
    may_raise_priority,
    peak_rss_mib,
    raise_priority,
    tee_stderr,
    utc_time,
)
from bus.recording import Recorder
from bus.records import RecordedPublisher, RecordServer, counters_metadata, default_record_dir, open_record
from experiment.scenario import Scenario, ScenarioError

# The names of bus.bootstrap, bus.options and bus.process are re-exported: a process imports its node's
# whole vocabulary from here, as it did when this module held it all.
__all__ = [
    "CONTROL_MAX_BYTES",
    "HOLD_QUERY_S",
    "ORPHAN_MARGIN_S",
    "Clock",
    "Node",
    "NodeError",
    "NodeOptions",
    "ParentWatch",
    "StopRun",
    "child_options",
    "clean_warnings",
    "cpu_report",
    "fetch_scenario",
    "load_child_scenario",
    "lower_priority",
    "may_raise_priority",
    "node_access",
    "orphan_timeout",
    "peak_rss_mib",
    "raise_priority",
    "resolve_scenario",
    "run_node",
    "scenario_digest",
    "tee_stderr",
    "utc_time",
]

#: Size limit of a control message (start carries a few parameters).
CONTROL_MAX_BYTES = 65536

#: After ``stop``, a node with no parent waits at most this long for the orchestrator to leave [s].
STOP_WAIT_S = 60.0

#: Lockstep: while a step's messages do not come, ask for them again this often [s] (a partition
#: longer than the lease loses what was in flight; the senders keep it for their queryables).
HOLD_QUERY_S = 1.0
#: A process joining a running team waits this long for the peers it talks to [s]; the absent ones
#: (cut off, crashed) are treated as down until they come back. After JOIN_PEERS_QUICK_S, the world,
#: the orchestrator and one other peer (a warm start's source) are enough.
JOIN_PEERS_WAIT_S = 5.0
JOIN_PEERS_QUICK_S = 1.0


class Node:
    """Base of the robot and world processes: declarations, mail, handshake, linger, close.

    Parameters
    ----------
    session : zenoh.Session
        The process's open session (:func:`run_node` opens and closes it).
    scenario : Scenario
        The scenario as loaded; :attr:`sc` adds the schedule in force.
    namespace : str
        Prefix of every key.
    options : NodeOptions
    role : str
        The node's role in token keys (``"agent/3"``, ``"world"``).

    Attributes
    ----------
    mailbox : Mailbox
        Filled by the node's subscribers; drained by :meth:`process_mail`.
    rejected : collections.Counter
        Messages dropped by reason (``docs/protocol.md``, validation).
    start : dict or None
        The orchestrator's decoded ``start`` command once it arrived.
    sc : Scenario
        The scenario with the fault tables of the newest schedule.
    permit : int
        Lockstep: the last step the orchestrator allows (:meth:`wait_permit`).
    """

    def __init__(self, session: zenoh.Session, scenario: Scenario, namespace: str, options: NodeOptions, *,
                 role: str) -> None:
        self.session, self.ns, self.options, self.role = session, namespace, options, role
        self.base, self.sc = scenario, scenario
        self.schedule_version = 0  # version 0 is the scenario's own tables
        self.permit = -1
        self.permit_version = 0  # the schedule version a permit needs
        self.label = keys.role_label(role)
        self.mailbox = Mailbox()
        self.parent = ParentWatch(options.parent_pid)
        self.rejected: Counter[str] = Counter()
        self.start: dict[str, Any] | None = None
        self.stop_requested = False
        # A joiner's step counts from where it joins: messages of the team's steps are not "ahead".
        self.join_step = options.join_step
        self.step = options.join_step or 0
        # express=False (the default): Zenoh batches what is queued back to back.
        self.congestion = (zenoh.CongestionControl.BLOCK if options.clock == "sim"
                           else zenoh.CongestionControl.DROP)
        self._entities: list[Any] = []  # undeclared by close(), newest first
        # subscribe(polled=True): id(subscriber) -> (source, its Zenoh ring, max bytes, take), by process_mail
        self._polled: dict[int, tuple[str, zenoh.handlers.Handler[zenoh.Sample], int,
                                      Callable[[bytes, int, bytes | None], None] | None]] = {}
        self._polled_now: tuple[tuple[str, zenoh.handlers.Handler[zenoh.Sample], int,
                                      Callable[[bytes, int, bytes | None], None] | None], ...] = ()  # its values
        self.subscribe(keys.control_key(namespace), "control", CONTROL_MAX_BYTES)
        self.subscribe(keys.schedule_key(namespace), "schedule", wire.DEFAULT_MAX_BYTES)
        # Every peer's alive token, for the whole run: the handshake waits on it,
        # and a peer whose token goes (it died) wakes a waiting main thread.
        self.alive = TokenWatch(session, keys.token_pattern(namespace, "alive"), on_change=self.mailbox.poke)
        self._robot_alive_keys: dict[int, str] = {}
        self._entities.append(self.alive)
        self._orchestrator_key = keys.token_key(namespace, "alive", keys.ORCHESTRATOR_ROLE)
        self._orphan: tuple[float, float] | None = None  # the orchestrator lost: (when, the timeout then)
        self._presence: Presence | None = None  # the peers' tokens, once the run started (run())
        self._held: int | None = None  # lockstep: the step a hold was reported at (:meth:`holding`)
        self.periods = MissedPeriods(scenario.dt)  # real time: the loop's missed periods (:meth:`note_periods`)
        self._steal_mark: tuple[int, int] | None = None  # the machine's steal counters at the last overload line
        self.record: Recorder | None = None  # what this node publishes, from the start on (:meth:`open_record`)
        self._record_server: RecordServer | None = None

    def note_periods(self, missed: int, kept: int = 1) -> None:
        """Real time, once a pass of the loop: the periods it missed and kept. One line in the log when the
        share missed over the last 2 s passes 5 % (:mod:`bus.overload`), one when a whole window is clean. The
        pass ran :attr:`step` (where the misses were: ``bus.overload.split_missed``)."""
        change = self.periods.add(missed, kept, self.step)
        if self._steal_mark is None:  # the loop's first pass: steal is counted from here
            self._steal_mark = procstat.machine_steal() or (0, 0)
        if change == "over":
            load = os.getloadavg() if hasattr(os, "getloadavg") else None
            now = procstat.machine_steal()
            steal, self._steal_mark = procstat.steal_share(self._steal_mark, now), now or (0, 0)
            print(f"{overload_line(self.label, self.periods.window_share, load, os.cpu_count(), steal)} "
                  f"(step {self.step})", file=sys.stderr, flush=True)
        elif change == "under":
            print(f"{self.label}: keeps its periods again at step {self.step} ({self.periods.missed} of "
                  f"{self.periods.periods} missed so far)", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ declarations
    def subscribe(self, key: str, source: str, max_bytes: int, polled: bool = False,
                  depth: int = MAILBOX_DEPTH, take: Callable[[bytes, int, bytes | None], None] | None = None
                  ) -> zenoh.Subscriber[Any]:
        """A subscriber whose samples go to the mailbox queue ``source`` (larger ones are counted, not queued).

        ``polled``: no Python callback at all; Zenoh keeps the newest ``depth`` samples in a ring and
        :meth:`process_mail` takes them as messages of ``source``, stamped with the time it took them (what
        the loop sees). For keys a real-time loop reads once a period anyway: no wake-up per
        message; a wait for such a source (``wanted``) becomes a poll at its timeout. ``take`` (polled
        only): :meth:`process_mail` hands each sample's payload, that time [ns] and its attachment to it
        directly instead of making a :class:`Message` for :meth:`on_message`."""
        sub: zenoh.Subscriber[Any]
        if polled:
            sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
            self._polled[id(sub)] = (source, sub.handler, max_bytes, take)
            self._polled_now = tuple(self._polled.values())
        else:
            sub = self.session.declare_subscriber(key, self.mailbox.handler(source, max_bytes))
        self._entities.append(sub)
        return sub

    def unsubscribe(self, sub: zenoh.Subscriber[Any]) -> None:
        self._entities.remove(sub)
        if self._polled.pop(id(sub), None) is not None:
            self._polled_now = tuple(self._polled.values())
        sub.undeclare()

    def publisher(self, key: str) -> RecordedPublisher:
        """A publisher whose congestion control follows the clock (BLOCK in lockstep, DROP in real time) and
        whose every put also goes to the node's local record (:mod:`bus.records`)."""
        pub = RecordedPublisher(self.session.declare_publisher(key, congestion_control=self.congestion), key,
                                lambda: self.record)
        self._entities.append(pub)
        return pub

    def open_record(self) -> None:
        """Start the local record (once the run's start is known: its directory is the run's) and serve it."""
        if self.record is not None or self.start is None:
            return
        given = self.options.record_dir
        directory = Path(given) if given is not None else default_record_dir(self.ns, float(self.start["t"]))
        try:
            self.record = open_record(directory, self.role)
        except OSError as exc:
            raise NodeError(f"cannot write its record in {directory}: {exc.strerror or exc}") from exc
        self._record_server = RecordServer(directory, self.role, self.ns)
        self.queryable(self._record_server.key, self._record_server.on_query)

    def finish_record(self) -> None:
        """Close the local record with the node's counters (idempotent); it is then served as complete."""
        rec = self.record
        if rec is None or rec.closed:
            return
        try:
            rec.add_metadata("counters", counters_metadata(
                {"report": self.report(), "rejected": dict(self.rejected), "step": self.step}))
        except Exception:  # noqa: BLE001 - the counters are a courtesy; the messages are what matters
            pass
        rec.close()
        if self._record_server is not None:
            self._record_server.set_open(False)

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> zenoh.Queryable[None]:
        q = self.session.declare_queryable(key, handler)
        self._entities.append(q)
        return q

    def declare_token(self, state: str) -> zenoh.LivelinessToken:
        """Declare this node's liveliness token of ``state`` (alive, ready, done)."""
        token = self.session.liveliness().declare_token(keys.token_key(self.ns, state, self.role))
        self._entities.append(token)
        return token

    # ------------------------------------------------------------------ what subclasses provide
    def peers(self) -> Iterable[str]:
        """Roles of every process this node talks to during the run (the handshake waits for them)."""
        raise NotImplementedError

    def on_message(self, message: Message) -> None:
        """Decode and validate one queued message (any source but ``control``)."""
        raise NotImplementedError

    def loop(self) -> None:
        """The run's steps, from the start command to the last step."""
        raise NotImplementedError

    def ready_to_start(self) -> bool:
        """Whether everything the loop needs besides ``start`` has arrived (checked after ``start``)."""
        return True

    def on_schedule(self) -> None:
        """Called after :attr:`sc` took a new schedule."""

    def reason_prefix(self, source: str) -> str:
        """Prefix of the rejection reasons of a mailbox source (``"pose_"`` for ``pose``)."""
        return f"{source}_"

    def describe_source(self, source: str) -> str:
        """A mailbox source in a log line: ``"robot 3's command key"`` for ``cmd/3``, ``"the pose key"``."""
        kind, _, robot = source.partition("/")
        name = {"cmd": "command", "est": "estimate"}.get(kind, kind)
        return f"robot {robot}'s {name} key" if robot else f"the {name} key"

    def describe(self) -> str:
        """The second line of the node's log: what it runs."""
        sc = self.base
        digest = scenario_digest(sc.text)[:12] + "..." if sc.text else "no text"
        return f"scenario {sc.name} (sha256 {digest}), robot {sc.world.robot}, clock {self.options.clock}"

    def report(self) -> str:
        """The node's counters, for the last line of its log."""
        return f"step {self.step}, rejected {dict(self.rejected)}"

    # ------------------------------------------------------------------ mail
    def reject(self, reason: str, where: str, exc: wire.MessageError | None = None, count: int = 1) -> None:
        """Count a dropped message under ``reason``; the first malformed one of each reason is also said in the
        log with what was wrong and where it came from (``where``: the key's source), so that a count in the
        last line always has a cause above it. An old step (``step_backwards``) is the network's reordering,
        not bad input: counted only."""
        first = reason not in self.rejected
        self.rejected[reason] += count
        if first and exc is not None and exc.reason != "step_backwards":
            print(f"{self.label}: dropped a message from {where} ({reason}): {exc.detail or exc} (at step {self.step}; "
                  f"the next ones of this reason are only counted)", file=sys.stderr, flush=True)

    def oversize(self, source: str, size: int, max_bytes: int) -> bool:
        """Whether a polled sample of ``size`` bytes from ``source`` is over its key's limit (then rejected
        ``too_large``, never copied). The per-sample loops compare the size inline and call this only for a
        sample over the limit (a call a sample cost 54 ns against the comparison's 20)."""
        if size <= max_bytes:
            return False
        self.reject(f"{self.reason_prefix(source)}too_large", self.describe_source(source),
                    wire.MessageError("too_large", f"{size} bytes > limit {max_bytes}"))
        return True

    def process_mail(self) -> None:
        """Decode and validate everything received; bad messages are counted and dropped."""
        if self.mailbox.oversize:
            for source, count in self.mailbox.take_oversize().items():
                self.reject(f"{self.reason_prefix(source)}too_large", self.describe_source(source),
                            wire.MessageError("too_large", "over the size limit of its key"), count)
        for m in self.mailbox.drain():
            if m.source == "control":
                self._on_control(m.payload)
            elif m.source == "schedule":
                self._on_schedule(m.payload)
            else:
                self.on_message(m)
        if self._polled:  # after the callbacks' mail (control and schedule among it)
            for m in self._take_polled():
                self.on_message(m)

    def _take_polled(self) -> list[Message]:
        """Everything the polled subscribers' rings hold, oldest first per key, stamped now; the same size
        check as a mailbox callback's (a larger one is counted ``too_large``, never copied). A subscription
        with a ``take`` gets its samples handed to it here; the others' come back as messages."""
        out: list[Message] = []
        put = zenoh.SampleKind.PUT
        now = time.time_ns()
        for source, handler, max_bytes, take in self._polled_now:  # a take may (un)subscribe: a snapshot
            while (sample := handler.try_recv()) is not None:
                if sample.kind != put:
                    continue
                payload = sample.payload
                if len(payload) > max_bytes and self.oversize(source, len(payload), max_bytes):
                    continue
                att = sample.attachment
                if take is not None:
                    take(payload.to_bytes(), now, att.to_bytes() if att is not None else None)
                else:
                    out.append(Message(source, payload.to_bytes(), now, att.to_bytes() if att is not None else None))
        return out

    def _on_control(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="control", max_bytes=CONTROL_MAX_BYTES)
        except wire.MessageError as exc:
            self.reject(f"control_{exc.reason}", self.describe_source("control"), exc)
            return
        if msg["cmd"] == "start":
            if self.start is None and isinstance(msg.get("t"), int | float):
                # The run's identity in a log that several runs append to (a container's): every process
                # of one run prints the same time, a later `docker-compose up` another.
                print(f"{self.label}: --- the run started at {utc_time(msg['t'])} (namespace {self.ns})",
                      file=sys.stderr, flush=True)
            self.start = msg
        elif msg["cmd"] == "permit":
            if msg["step"] > self.permit:
                self.permit = msg["step"]
                version = msg.get("params", {}).get("schedule", 0)
                self.permit_version = version if isinstance(version, int) else 0
        else:
            self.stop_requested = True

    def _on_schedule(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="schedule")
        except wire.MessageError as exc:
            self.reject(f"schedule_{exc.reason}", self.describe_source("schedule"), exc)
            return
        if msg["version"] <= self.schedule_version:
            return  # an old or repeated version
        try:
            sc = self.base.with_fault_tables(msg["tables"], f"schedule {msg['version']}")
        except ScenarioError:
            self.rejected["schedule_entry"] += 1
            return
        self.sc, self.schedule_version = sc, msg["version"]
        self.on_schedule()

    def peer_alive(self, role: str) -> bool:
        """Whether the peer of ``role`` holds its alive token now (a process that died loses it at once)."""
        return keys.token_key(self.ns, "alive", role) in self.alive

    def robot_alive(self, i: int) -> bool:
        """:meth:`peer_alive` of robot ``i``, with its token key built once (the loops ask it for every
        neighbour at every step)."""
        key = self._robot_alive_keys.get(i)
        if key is None:
            key = self._robot_alive_keys[i] = keys.token_key(self.ns, "alive", keys.agent_role(i))
        return key in self.alive

    def wait_permit(self, step: int) -> None:
        """Lockstep: block until the orchestrator permits ``step`` (its live faults before it are known).

        It waits as long as it takes: an orchestrator cut off by a partition
        holds the team at the permit it gave, and once it is back its newest
        permit and schedule come from ``<ns>/run/*`` (asked every
        :data:`HOLD_QUERY_S` while the wait lasts; what was put during the
        partition is lost). Only :meth:`check_parent` ends the wait.
        """
        if self.permit >= step and self.schedule_version >= self.permit_version:
            return
        start = time.monotonic()
        next_query = start + self.options.step_timeout
        while self.permit < step or self.schedule_version < self.permit_version:
            now = time.monotonic()
            self.holding(step, now - start, lambda: (
                f"no permit yet (the orchestrator allows up to step {self.permit}, schedule version "
                f"{self.permit_version}; this process has version {self.schedule_version})"))
            if now >= next_query:
                if self.peer_alive(keys.ORCHESTRATOR_ROLE):
                    self.query_run(min(HOLD_QUERY_S, 2.0))
                next_query = time.monotonic() + HOLD_QUERY_S
                continue
            self.wait_mail(min(next_query - now, 0.2), {"control": 1} if self.permit < step else {"schedule": 1})
        self.resumed(step, time.monotonic() - start)

    def holding(self, step: int, waited: float, what: Callable[[], str]) -> None:
        """Lockstep: a wait at ``step`` that has lasted ``waited`` s; past ``step_timeout``, say once what it
        waits for (a partition holds the team; the wait goes on)."""
        if waited > self.options.step_timeout and self._held != step:
            self._held = step
            print(f"{self.label}: holding at step {step}: {what()}", file=sys.stderr, flush=True)

    def resumed(self, step: int, waited: float) -> None:
        """Lockstep: the wait at ``step`` ended; if it was reported as a hold, say how long it lasted."""
        if self._held == step:
            self._held = None
            print(f"{self.label}: step {step} goes on after {waited:.1f} s", file=sys.stderr, flush=True)

    def orphan_limit(self) -> float:
        """The orphan timeout now: this node's own, the orchestrator's (its start), or the default."""
        given = self.options.orphan_timeout
        if given is None and self.start is not None:
            value = self.start.get("params", {}).get("orphan_timeout")
            given = float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None
        return orphan_timeout(self.sc, self.step, given)

    def check_parent(self) -> None:
        """Stop when the process that spawned us is gone, or (no parent: another host) the orchestrator is.

        A node with no parent watches the orchestrator's alive token: when it
        goes (the orchestrator ended, or a partition cut it off) the node says
        so, keeps going, and leaves only once the token has been gone for the
        orphan timeout (:meth:`orphan_limit`, fixed when the token went).
        """
        if self.parent.gone():
            raise StopRun("parent process is gone")
        if self.parent.parent_pid is not None:
            return
        left = self.alive.gone_since(self._orchestrator_key)
        if left is None:
            if self._orphan is not None:
                print(f"{self.label}: the orchestrator is back after {time.monotonic() - self._orphan[0]:.1f} s",
                      file=sys.stderr, flush=True)
                self._orphan = None
            return
        if self._orphan is None or self._orphan[0] != left:
            self._orphan = (left, self.orphan_limit())
            print(f"{self.label}: no sign of the orchestrator since step {self.step}; waiting for it up to "
                  f"{self._orphan[1]:.0f} s (the orphan timeout)", file=sys.stderr, flush=True)
        if time.monotonic() - left > self._orphan[1]:
            raise StopRun(f"the orchestrator is gone (no sign of it for {self._orphan[1]:.0f} s, the orphan timeout)")

    def report_presence(self) -> None:
        """Say in the log which peers were lost (no token: crashed, or cut off) and which are back."""
        if self._presence is None:
            return
        gone, back = self._presence.update(self.step)
        if gone:
            print(f"{self.label}: no sign of {', '.join(gone)} since step {self.step}", file=sys.stderr, flush=True)
        for label, went, away in back:
            print(f"{self.label}: {label} back at step {self.step} after {away:.1f} s (gone since step {went})",
                  file=sys.stderr, flush=True)

    def wait_mail(self, timeout: float, wanted: dict[str, int] | None = None) -> None:
        """Wait for mail (see :meth:`bus.mailbox.Mailbox.wait`), process it, stop if told to.

        Raises
        ------
        StopRun
            On a stop command or when the parent process is gone.
        """
        self.mailbox.wait(timeout, wanted)
        self.process_mail()
        self.check_parent()
        self.report_presence()
        if self.stop_requested:
            raise StopRun("stop requested", requested=True)

    def sleep_until(self, wall_time: float) -> None:
        """Real time: sleep until ``wall_time`` (Unix seconds), then process the mail.

        Sleeping through the period costs less CPU than waking for each
        message only to sleep again; a stop is still seen within one period.
        """
        remaining = wall_time - time.time()
        if remaining > 0:
            time.sleep(remaining)
        self.wait_mail(0.0)

    # ------------------------------------------------------------------ lifecycle
    def run(self) -> None:
        """Alive, handshake (or join), the loop, linger (module docstring)."""
        self.declare_token("alive")
        if self.join_step is None:
            self.handshake()
        else:
            self.join()
        self.open_record()
        others = [r for r in self.peers() if r != keys.ORCHESTRATOR_ROLE]  # the orchestrator: check_parent
        self._presence = Presence(self.alive, {keys.token_key(self.ns, "alive", r): keys.role_label(r)
                                               for r in others})
        self.loop()
        self.linger()

    def query_run(self, timeout: float = 2.0) -> bool:
        """Take start, schedule and permit from the orchestrator's ``<ns>/run/*``; whether the run has started."""
        for reply in self.session.get(keys.run_key(self.ns), timeout=timeout):
            if reply.ok is None:
                continue
            payload = reply.ok.payload.to_bytes()
            if str(reply.ok.key_expr) == keys.run_item_key(self.ns, "schedule"):
                self._on_schedule(payload)
            else:
                self._on_control(payload)  # start and permit
        return self.start is not None

    def auto_join_step(self) -> int:
        """A process that finds the run already started joins it at this step (:meth:`handshake`)."""
        raise NodeError("the run has already started, and this process cannot join a running team")

    def join_peers(self) -> Iterable[str]:
        """Roles a joining process waits for: by default every peer."""
        return self.peers()

    def join(self) -> None:
        """A restarted process: wait for the orchestrator, take start, schedule and permit, join.

        The peers it talks to are waited for a little (:meth:`join_peers`);
        one that is absent (cut off, crashed) is treated as down, never as a
        reason to leave: in real time it is left out (counted ``down``), in
        lockstep the team holds for it.

        Raises
        ------
        NodeError
            When the orchestrator or its answer does not come within ``startup_timeout``.
        """
        timeout = self.options.startup_timeout
        self._wait_alive([keys.ORCHESTRATOR_ROLE], timeout)
        deadline = time.monotonic() + timeout
        while not self.query_run(min(2.0, timeout)):
            if time.monotonic() > deadline:
                raise NodeError(f"the orchestrator did not answer on {keys.run_key(self.ns)} "
                                f"after {timeout:g} s")
            self.wait_mail(0.2)
        self._join_peers()
        start = self.start  # set: query_run said the run started
        if self.options.clock == "real" and start is not None:
            self.step = max(self.step, int((time.time() - float(start["t"])) // self.sc.dt))
        self.declare_token("ready")

    def _join_peers(self) -> None:
        """Wait a little for the peers a joiner talks to (by the schedule in force now); name the absent.

        Every one of them for :data:`JOIN_PEERS_WAIT_S` at most; once
        :data:`JOIN_PEERS_QUICK_S` has passed, the world, the orchestrator and
        one other (a warm start's source) are enough.
        """
        roles = list(self.join_peers())
        want = {keys.token_key(self.ns, "alive", role) for role in roles}
        needed = {keys.token_key(self.ns, "alive", r) for r in (keys.WORLD_ROLE, keys.ORCHESTRATOR_ROLE)} & want
        others = want - needed
        wait = min(JOIN_PEERS_WAIT_S, self.options.startup_timeout)
        missing = self.alive.wait_for(want, min(JOIN_PEERS_QUICK_S, wait), abort=self.parent.gone)
        if missing and (missing & needed or not others - missing):
            missing = self.alive.wait_for(want, wait - JOIN_PEERS_QUICK_S, abort=self.parent.gone)
        self.check_parent()
        if missing:
            ordered = sorted((keys.role_of_token(self.ns, k) for k in missing), key=keys.role_order)
            print(f"{self.label}: joining without {', '.join(keys.role_label(r) for r in ordered)} (no sign of "
                  f"{'it' if len(ordered) == 1 else 'them'}: treated as down until back)", file=sys.stderr,
                  flush=True)

    def _wait_alive(self, roles: Iterable[str], timeout: float) -> None:
        """Every one of ``roles`` alive; the timeout counts from the last that came (progress)."""
        want = {keys.token_key(self.ns, "alive", role) for role in roles}
        missing = self.alive.wait_for(want, timeout, abort=self.parent.gone, progress=True)
        self.check_parent()
        if missing:
            ordered = sorted((keys.role_of_token(self.ns, k) for k in missing), key=keys.role_order)
            names = ", ".join(keys.role_label(r) for r in ordered)
            late = "" if len(missing) == len(want) else " since the last peer that came"
            raise NodeError(f"no sign of {names} after {timeout:g} s{late} (namespace {self.ns!r})")

    def handshake(self) -> None:
        """Wait for every peer's alive token, declare ready, wait for ``start``.

        Raises
        ------
        NodeError
            When a peer or the start command does not come within ``startup_timeout``.
        """
        timeout = self.options.startup_timeout
        # The orchestrator first: if the run has started, this process joins it with whoever is
        # there (a peer cut off must not keep a restarted process out); if not, everyone must come.
        self._wait_alive([keys.ORCHESTRATOR_ROLE], timeout)
        if self.query_run(min(2.0, timeout)):
            # Started by hand or by a container runtime after the run began (a host that
            # came back): join the running team instead of waiting for a start.
            self.join_step = self.auto_join_step()
            self.step = max(self.step, self.join_step)
            print(f"{self.label}: the run has already started; joining it at step {self.join_step}",
                  file=sys.stderr, flush=True)
            self._join_peers()
            self.declare_token("ready")
            return
        self._wait_alive(self.peers(), timeout)
        # Start-up's objects out of the collector's way now, not after the start: the start reaches every
        # process at once, half a second before the first slot, and N full collections then (a loop's
        # freeze_heap) took the first second's periods of 60 robots on 2 cores (docs/performance.md,
        # "issue 30 §2"). The loop's own call then finds little left to collect.
        freeze_heap()
        self.declare_token("ready")
        deadline = time.monotonic() + timeout
        orchestrator = keys.token_key(self.ns, "alive", keys.ORCHESTRATOR_ROLE)
        while self.start is None or not self.ready_to_start():
            if self.start is None and orchestrator in self.alive:
                # It is still gathering the team (N processes starting on few cores take a while) and times
                # that itself, from the last process that came; this one gives up `timeout` after it went.
                deadline = time.monotonic() + timeout
            if time.monotonic() > deadline:
                what = "no start command" if self.start is None else self.waiting_for()
                raise NodeError(f"{what} after {timeout:g} s")
            self.wait_mail(0.2)

    def waiting_for(self) -> str:
        """What :meth:`ready_to_start` still waits for, for the timeout message."""
        return "not ready to start"

    def linger(self) -> None:
        """Declare *done*, then stay until the orchestrator says stop.

        At most the orphan timeout at the last step (:meth:`orphan_limit`,
        never less than ``startup_timeout``): a done process cut off from the
        orchestrator at the end is still there when the partition heals, and
        in lockstep the others may hold for a partition before they are done.
        """
        self.declare_token("done")
        deadline = time.monotonic() + max(self.options.startup_timeout, self.orphan_limit())
        while time.monotonic() < deadline:
            self.wait_mail(0.2)

    def outlive_orchestrator(self, timeout: float = STOP_WAIT_S) -> None:
        """On another host (no parent): after ``stop``, stay until the orchestrator leaves (at most ``timeout``).

        The orchestrator writes the results after it said stop; a container
        runtime that stops everything when one container ends (``docker compose
        up --abort-on-container-exit``) must see the orchestrator end first.
        A record not yet fetched is served longer: until it is (the orchestrator asks again through a lossy or
        briefly cut link), or until the orchestrator has been gone for the orphan timeout (:meth:`orphan_limit`;
        it may come back), and the log says which.
        """
        key = keys.token_key(self.ns, "alive", keys.ORCHESTRATOR_ROLE)
        server = self._record_server
        started = time.monotonic()
        limit = max(timeout, self.orphan_limit())
        if server is not None and not server.fetched():
            print(f"{self.label}: serving its record on {server.key} until the orchestrator has fetched it, or for "
                  f"at most {limit:.0f} s (the orphan timeout)", file=sys.stderr, flush=True)
        gone: float | None = None
        while True:
            now = time.monotonic()
            fetched = server is None or server.fetched()
            here = key in self.alive
            gone = None if here else (now if gone is None else gone)
            if fetched and (not here or now - started >= timeout):
                if server is not None:
                    print(f"{self.label}: its record was fetched", file=sys.stderr, flush=True)
                break
            if not fetched and (now - started >= limit or (gone is not None and now - gone >= self.orphan_limit())):
                print(f"{self.label}: its record was not fetched (the orphan timeout is over): it stays in "
                      f"{server.directory if server is not None else '?'} for `formation merge`", file=sys.stderr,
                      flush=True)
                break
            time.sleep(0.05)

    def close(self) -> None:
        """Undeclare everything this node declared, newest first."""
        while self._entities:
            entity = self._entities.pop()
            try:
                entity.close() if isinstance(entity, TokenWatch) else entity.undeclare()
            except zenoh.ZError:
                pass  # already gone with the session


def run_node(label: str, net: NetOptions, make_node: Callable[[zenoh.Session], Node], *, identity: str,
             spec: str | None = None, robot: str | None = None, timeout: float = 30.0) -> int:
    """A node process's life: first log line, session, run, report, close; returns the exit code.

    ``make_node(session)`` builds the node (it may fetch the scenario first,
    :func:`resolve_scenario`). 0 when the node was told to stop (or its
    parent, or the orchestrator, went), 1 on a :class:`NodeError` or when the
    session cannot open, 130 on Ctrl-C; each expected end is one line on stderr.
    In a secure run (``net.secure``) the session carries ``identity``'s
    certificate and the access-control list of ``spec`` (or of the
    orchestrator's scenario, :func:`node_access`).
    """
    print(f"{label}: pid {os.getpid()}, namespace {net.namespace}", file=sys.stderr, flush=True)
    try:
        access = node_access(net, identity, spec, robot, timeout, label)
        session = open_session(net, identity=identity, access=access)
    except NodeError as exc:
        print(f"{label}: error: {exc}", file=sys.stderr)
        return 1
    except (ValueError, zenoh.ZError) as exc:
        print(f"{label}: error: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 1
    code = 0
    node: Node | None = None
    with closing(session, label):
        try:
            node = make_node(session)
            print(f"{label}: {node.describe()}", file=sys.stderr, flush=True)
            node.run()
        except StopRun as exc:
            print(f"{label}: {exc}", file=sys.stderr)
            if exc.requested and node is not None and node.parent.parent_pid is None:
                node.finish_record()  # complete now: the orchestrator fetches it while we wait for it to go
                node.outlive_orchestrator()
        except NodeError as exc:
            print(f"{label}: error: {exc}", file=sys.stderr)
            code = 1
        except KeyboardInterrupt:
            print(f"{label}: interrupted", file=sys.stderr)
            code = 130
        finally:
            if node is not None:
                if node.start is not None:  # counters mean something once the run started
                    print(f"{label}: {node.report()}; {cpu_report()}", file=sys.stderr, flush=True)
                node.finish_record()
                node.close()
    return code
