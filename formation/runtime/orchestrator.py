"""``formation run``: spawn the world and N robot processes, record the run, write its results.

Floor 5 (the application), :mod:`formation.runtime`: one of the two modules of ``formation/`` that open a
Zenoh session (the other is the panel's client, :mod:`formation.panel.client`). :class:`Orchestrator` is the
façade that opens it and wires the parts of a run, each in a module of its own: the children and their
supervision (:mod:`~formation.runtime.children`), presence (:mod:`~formation.runtime.presence`), the fault
bridge (:mod:`~formation.runtime.bridge`), status rounds (:mod:`~formation.runtime.status`), the overload
watch (:mod:`~formation.runtime.overload`) and the lifecycle around them (:mod:`~formation.runtime.lifecycle`),
sharing one :class:`~formation.runtime.state.RunState`.

Every child is a separate OS process (``subprocess``, never ``fork``: a forked
Zenoh session hangs) with its own Zenoh session, connected to the
orchestrator's listening endpoint; gossip scouting then links the peers
pairwise. Every process records what it publishes (:mod:`bus.records`): the
children spawned here under ``DIR/records``, processes elsewhere where they run
(fetched over Zenoh at the end); the orchestrator records its own control,
schedule and fault messages, listens only to what it needs while the run goes
(ticks, FDI events, the truth; estimates only for a live view that shows
them), merges the records into ``DIR/recording.mcap`` at the end, and
rebuilds ``trace.npz`` and ``summary.json`` from that recording alone.

It is the single owner of the run's faults (:class:`formation.faults.desk.FaultDesk`):
it publishes the fault tables in force on ``<ns>/schedule`` (the scenario's,
then each change a panel, a script, chaos or the supervisor makes), every
applied fault on ``<ns>/faults`` and in ``DIR/faults.jsonl``, and keeps
``DIR/replay.toml`` (the scenario with every applied fault written in) up to
date. In lockstep it permits the team a window of steps ahead
(``<ns>/control`` ``permit``) and applies a live request beyond it, so the
run stays reproducible. It carries out crashes for real: SIGKILL when the run
reaches the crash step, and a fresh process (``--join-step``) for a restart.
With ``--restart on-failure`` it supervises the robots: one that dies on its
own is restarted warm, at most ``--max-restarts`` times.

For the whole run it holds ``DIR/.lock`` (:mod:`formation.results.owner`): no other command writes into
the directory of a live run. Before it spawns anything it writes ``DIR/scenario.toml`` and a first
``DIR/run.json`` (``state: running``). A child that exits before it is told to
stop fails the run: its name, exit code and the tail of its log are reported,
the others are stopped. Ctrl-C / SIGTERM stops every child (SIGTERM, then
SIGKILL after a grace period) and closes the recording. Either way the
results are then rebuilt from what the recording holds, up to the step the run
reached (:func:`formation.results.rundir.write_results`); after a SIGKILL of the
orchestrator itself ``formation plot DIR`` does the same. Children also watch
their parent's pid, so even a SIGKILLed orchestrator leaves no orphan.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import zenoh

from bus import keys, security, wire
from bus.feed import LatestFeed
from bus.liveliness import TokenWatch
from bus.net import NetOptions, closing, listen_port, local_endpoint, open_session, resolve_links
from bus.node import HOLD_QUERY_S, orphan_timeout, scenario_digest
from bus.recording import Recorder
from bus.records import RECORDS_DIR, RecordedPublisher, open_record
from experiment.scenario import BUILTIN, load
from formation.faults.desk import FaultDesk
from formation.results import owner
from formation.results import rundir as results
from formation.runtime import lifecycle
from formation.runtime.bridge import (
    PERMIT_LOW,
    PERMIT_WINDOW,
    REAL_TIME_LEAD_STEPS,
    RECORD_WALL_SLACK_S,
    TICK_HISTORY,
    FaultBridge,
)
from formation.runtime.children import (
    LOG_TAIL_LINES,
    REAL_TIME_RESTART_S,
    STOP_GRACE_S,
    Child,
    Children,
    a_child_ended,
    spawn,
    stop_children,
)
from formation.runtime.lifecycle import describe_partial, end_reason
from formation.runtime.overload import OVERLOAD_FLAG_SHARE, OVERLOAD_POLL_S, OverloadWatch, machine_load
from formation.runtime.presence import Watch, role_names
from formation.runtime.state import Outcome, RunError, RunOptions, RunState
from formation.runtime.status import (
    STATUS_FRESH_S,
    STATUS_KEEP_S,
    STATUS_QUERY_S,
    StatusRounds,
    query_world,
    reply_data,
    world_tick,
)
from formation.sim.simulator import twin_formation

__all__ = ["Orchestrator", "Outcome", "RunError", "RunOptions", "describe_partial", "role_names", "run"]

# The names this module held before it was split along its seams, for whoever imports them from here.
_spawn, _stop_children, _a_child_ended = spawn, stop_children, a_child_ended
_reply_data, _machine_load, _end_reason = reply_data, machine_load, end_reason
_REEXPORTED = (LOG_TAIL_LINES, STOP_GRACE_S, REAL_TIME_RESTART_S, PERMIT_WINDOW, PERMIT_LOW, REAL_TIME_LEAD_STEPS,
               RECORD_WALL_SLACK_S, TICK_HISTORY, STATUS_FRESH_S, STATUS_KEEP_S, STATUS_QUERY_S, OVERLOAD_POLL_S,
               OVERLOAD_FLAG_SHARE, Child)

#: After the world's last step, how long the robots' done tokens are waited for before the run
#: ends without them (state completed, with a ``degraded`` entry naming them) [s].
END_GRACE_S = 10.0


class Orchestrator:
    """One run: the façade that wires its parts (children, presence, fault bridge, status, overload watch)
    around one :class:`RunState`, opens the session and runs the monitor loop."""

    def __init__(self, scenario_spec: str, out: Path, opts: RunOptions, net: NetOptions,
                 progress: Callable[[int, int], None] | None = None) -> None:
        sc = load(scenario_spec, robot=opts.robot)
        if opts.fdi is not None:  # the children run the scenario written to DIR/scenario.toml (lifecycle.begin)
            sc = sc.with_fdi(opts.fdi)
        if opts.resilience is not None:  # the same (lifecycle.begin)
            sc = sc.with_resilience(opts.resilience)
        spec = scenario_spec if scenario_spec in BUILTIN else str(Path(scenario_spec).resolve())
        opts = replace(opts, links=resolve_links(opts.links, sc.n_agents))  # what `formation run` does too
        self.state = RunState(sc=sc, out=Path(out), opts=opts, net=net, spec=spec, desk=FaultDesk(sc))
        self.progress = progress
        self.run_info: dict[str, Any] = {}
        self.outcome: Outcome | None = None
        self.world_status: dict[str, Any] | None = None  # the world's counters, queried after the run
        self.degraded: list[dict[str, Any]] = []  # what was missing when the run ended at its last step
        self.record: Recorder | None = None  # DIR/records/orchestrator.mcap: its control, schedule and faults
        self.feed: LatestFeed | None = None  # the thin live stream (newest truth; estimates for a live view)
        self.bridge = FaultBridge(self.state, lambda: self.status_doc())
        self.procs = Children(self.state, self.bridge.publish_changes)
        self.watch = Watch(self.state)
        self.status = StatusRounds(self.state, self.procs, self.watch, lambda: self.feed)
        self.overload = OverloadWatch(self.state, self.status)

    # ------------------------------------------------------------------ the run's state, as it always read
    sc = property(lambda self: self.state.sc)
    out = property(lambda self: self.state.out)
    opts = property(lambda self: self.state.opts)
    net = property(lambda self: self.state.net)
    ns = property(lambda self: self.state.ns)
    spec = property(lambda self: self.state.spec)
    desk = property(lambda self: self.state.desk)
    last_step = property(lambda self: self.state.last_step)
    permit = property(lambda self: self.state.permit)
    t0 = property(lambda self: self.state.t0)
    children = property(lambda self: self.procs.children)
    restarts = property(lambda self: self.procs.restarts)
    deaths = property(lambda self: self.procs.deaths)
    overloaded = property(lambda self: self.overload.overloaded)
    robot_status = property(lambda self: self.status.robot_status)

    def child_nets(self, endpoint: str) -> dict[str, NetOptions]:
        """Each child's network options (:meth:`formation.runtime.children.Children.child_nets`)."""
        return self.procs.child_nets(endpoint)

    def spawn_all(self, endpoint: str) -> None:
        self.procs.spawn_all(endpoint)

    def check_children(self) -> None:
        self.procs.check()

    def apply_step(self) -> int:
        """The first step a live request may change: past the permit in lockstep, just ahead in real time."""
        return self.bridge.apply_step()

    def handle_request(self, op: str, args: dict[str, Any], source: str = "panel") -> bytes:
        """One request: applied (``ok`` with the step it takes effect at) or refused with its reason."""
        return self.bridge.handle_request(op, args, source)

    def status_doc(self) -> dict[str, Any]:
        """What ``formation panel status`` shows: per robot, links, faults in force."""
        return self.status.status_doc()

    # ------------------------------------------------------------------ start-up
    def _wait_tokens(self, watch: TokenWatch, state: str, what: str, timeout: float) -> None:
        """Wait until every process has declared ``state``. The timeout counts from the last one that did
        (progress), not from the launch: N processes that start one after another on few cores all get there,
        and one that never does is named ``timeout`` after the others."""
        want = {keys.token_key(self.ns, state, role) for role in self.watch.roles()}
        deadline = time.monotonic() + timeout
        left = len(want) + 1
        while True:
            missing = watch.wait_for(want, 0.2)
            if not missing:
                return
            if len(missing) < left:
                left, deadline = len(missing), time.monotonic() + timeout
            self.procs.check()
            self.status.serve_status()  # a panel watching the start-up sees it (requests wait for the run)
            if time.monotonic() > deadline:
                tls = ("; in a secure run a process whose TLS handshake fails (a certificate of another CA, "
                       "a tcp/ endpoint) is retried silently and never comes alive: check its certificate"
                       if self.net.secure is not None else "")
                since = "of the launch" if left == len(want) else "of the last process that did"
                raise RunError(f"{role_names(self.ns, missing)} did not {what} within {timeout:g} s {since} "
                               f"(see the logs in {self.out / 'logs'}){tls}")

    def _announce(self, listen: tuple[str, ...]) -> None:
        """--spawn none: say how to start each process (on this host or any other)."""
        shown = ", ".join(listen)
        reach = listen[0].replace("0.0.0.0", "THIS-HOST").replace("[::]", "THIS-HOST")
        common = f"--connect {reach} --namespace {self.ns} --clock {self.opts.clock}"
        if self.net.secure is not None:
            common += " --secure CERTS-DIR"
        lines = [f"orchestrator: listening on {shown}, namespace {self.ns}; spawning nothing. Start, on any host:",
                 f"  formation world {common}"]
        lines += [f"  formation agent --id {i} {common}" for i in range(1, self.sc.n_agents + 1)]
        lines.append(f"(each takes the scenario from the orchestrator; give each one --listen "
                     f"{self.net.scheme}/0.0.0.0:PORT and a --connect to every process started before it, so that "
                     "a link a network fault closed is dialled again"
                     + ("; CERTS-DIR holds ca.pem and the process's own identity, from `formation certs`)"
                        if self.net.secure is not None else ")"))
        print("\n".join(lines), file=sys.stderr, flush=True)

    def _on_scenario_query(self, query: zenoh.Query) -> None:
        query.reply(keys.scenario_key(self.ns), self._scenario_reply)

    def _end_info(self) -> dict[str, Any]:
        return {"restarts": {str(i): n for i, n in sorted(self.restarts.items())}, "deaths": self.deaths,
                "degraded": self.degraded, "overloaded": self.overloaded,
                "schedule_version": self.desk.version, "faults": len(self.desk.records()),
                "world": self.world_status}

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        """Run the scenario; returns its summary.

        Raises
        ------
        RunError
            The run failed; :attr:`outcome` says how far it got.
        KeyboardInterrupt, SystemExit
            Interrupted (Ctrl-C, SIGTERM); partial results were written first when possible.
        formation.results.owner.DirBusy
            Another process writes the directory (a live run); nothing is written.
        """
        # DIR/.lock from before the directory is cleared to after its last file: no other command writes into
        # a live run (formation.results.owner); the kernel releases it if this process is killed.
        with owner.hold(self.out, "run"):
            return self._run()

    def _run(self) -> dict[str, Any]:
        self.run_info = lifecycle.begin(self.state)
        self.bridge.write_replay()
        started = time.perf_counter()
        # The session (and the orchestrator's alive token) outlives the results: processes on
        # other hosts leave once the token goes, and a container runtime that stops everything
        # when one container ends must see the orchestrator end last.
        with contextlib.ExitStack() as stack:
            try:
                status = self._run_processes(stack)
            except BaseException as exc:
                state: Literal["failed", "interrupted"] = "failed" if isinstance(exc, RunError) else "interrupted"
                self.outcome = lifecycle.salvage(self.state, state, time.perf_counter() - started, exc,
                                                 self.run_info, self._end_info())
                raise
            wall = time.perf_counter() - started
            info = {**self.run_info, "state": "completed", "wall_time": round(wall, 3), **self._end_info(),
                    "status": status}
            summ, _ = results.write_results(self.out, self.desk.scenario, self.ns, wall_time=wall,
                                            run_info=info, twin=twin_formation, draw=self.opts.figures)
        self.outcome = Outcome("completed", summ, self.sc.n_steps)
        lifecycle.export(self.out, self.opts)  # after the session: processes on other hosts need not wait for it
        return summ

    def _run_processes(self, stack: contextlib.ExitStack) -> dict[str, Any]:
        ns = self.ns
        listen = self.net.listen or (local_endpoint(listen_port(), self.net.scheme),)
        net = replace(self.net, listen=listen)  # --connect: the orchestrator dials it too, like its children
        access = (security.acl(security.ORCHESTRATOR, ns, security.receivers(self.sc))
                  if net.secure is not None else None)
        try:
            session = open_session(net, identity=security.ORCHESTRATOR, access=access)
        except (ValueError, zenoh.ZError) as exc:
            raise RunError(f"cannot open the orchestrator's Zenoh session: {exc}") from exc
        self.run_info["endpoint"] = listen[0]
        results.write_json(self.out / "run.json", self.run_info)
        self.record = open_record(self.out / RECORDS_DIR, keys.ORCHESTRATOR_ROLE)  # its own messages
        faults_log = open(self.out / "faults.jsonl", "a")  # noqa: SIM115 - closed in finally
        stack.enter_context(closing(session, "run"))
        self.session = self.state.session = session
        # The thin live stream: the truth for the panel's errors, the estimates only while a live view shows them.
        feed = self.feed = LatestFeed(session)
        feed.want([keys.truth_key(ns)], True)
        estimate_keys = [keys.estimate_key(ns, i) for i in range(1, self.sc.n_agents + 1)]
        self.live = None
        if self.opts.foxglove is not None:
            from formation.foxglove.live import LiveView

            host, port = self.opts.foxglove
            self.live = LiveView(self.sc, ns, feed.latest, schedule=lambda: self.desk.scenario, host=host, port=port,
                                 want_estimates=lambda on: feed.want(estimate_keys, on))
            try:
                self.live.start()
            except RuntimeError as exc:
                feed.close()
                self.record.close()
                raise RunError(str(exc)) from exc
            self.run_info["foxglove"] = self.live.url
            print(f"orchestrator: Foxglove live view on {self.live.url} (open it in Foxglove: "
                  "Open connection, Foxglove WebSocket)", file=sys.stderr, flush=True)
        # held until the session closes (run() keeps it open past the results)
        self._alive_token = session.liveliness().declare_token(keys.token_key(ns, "alive", keys.ORCHESTRATOR_ROLE))
        block = zenoh.CongestionControl.BLOCK

        def recorded(key: str) -> RecordedPublisher:
            return RecordedPublisher(session.declare_publisher(key, congestion_control=block), key,
                                     lambda: self.record)
        pub_ctl = recorded(keys.control_key(ns))
        pub_schedule = recorded(keys.schedule_key(ns))
        pub_faults = recorded(keys.faults_key(ns))
        # Progress needs only the newest tick: a native ring of one, polled by the
        # monitor, runs no Python per tick (the world's record has every one).
        tick_sub = session.declare_subscriber(keys.tick_key(ns), zenoh.handlers.RingChannel(1))
        # The robots' FDI events, for the terminal and the live view (their records have them for the results).
        # With [resilience] blocklist their accusations and blocklistings too (the panel's isolated column).
        res = self.sc.resilience
        fdi_sub = (session.declare_subscriber(keys.fdi_pattern(ns), zenoh.handlers.RingChannel(1024))
                   if self.sc.fdi is not None or (res is not None and res.blocklist) else None)
        # Panel requests wait in a ring for the monitor loop (callbacks do no work; a
        # ring never blocks Zenoh's network thread, a flood of requests only drops the oldest).
        panel_q = session.declare_queryable(keys.panel_key(ns), zenoh.handlers.RingChannel(64))
        self.bridge.open(pub_ctl, pub_schedule, pub_faults, faults_log, self.live, panel_q, fdi_sub)
        # The status document alone, read-only: for the panel's status and for an observer, which may not
        # send requests (in a secure run its list allows it this queryable, not <ns>/panel).
        status_q = self.status.status_q = session.declare_queryable(keys.orchestrator_status_key(ns),
                                                                    zenoh.handlers.RingChannel(16))
        run_q = session.declare_queryable(keys.run_key(ns), self.bridge.on_run_query)
        self._scenario_reply = wire.encode_reply(True, data={
            "text": self.sc.text, "sha256": scenario_digest(self.sc.text), "robot": self.sc.world.robot,
            "source": self.sc.source})
        scenario_q = session.declare_queryable(keys.scenario_key(ns), self._on_scenario_query)
        alive = TokenWatch(session, keys.token_pattern(ns, "alive"))
        self.watch.open(alive)
        ready = TokenWatch(session, keys.token_pattern(ns, "ready"))
        done = TokenWatch(session, keys.token_pattern(ns, "done"))
        try:
            if self.opts.spawn == "local":
                self.procs.spawn_all(listen[0])
            else:
                self._announce(listen)
            self._wait_tokens(alive, "alive", "come alive", self.opts.startup_timeout)
            self._wait_tokens(ready, "ready", "get ready", self.opts.startup_timeout)
            self.bridge.start()
            self.run_info["t0"] = self.state.t0  # the run's start, as every process's log names it
            self.degraded = self._monitor(tick_sub.handler, done)
            status = self.status.query_status(session)
            results.write_json(self.out / "status.json", status)
            self.world_status = query_world(session, ns)
            self.overload.judge(status, self.world_status)
        finally:
            self.state.stopping = True
            ending = sys.exc_info()[1]
            # Ctrl-C: stopping takes seconds (the robots' last answers, their records, the results): say so at once
            said = _say if isinstance(ending, KeyboardInterrupt) else _quiet
            # The newest tick seen here: the records may hold a step more (a tick in flight), which the results
            # then reach and the last line says.
            said(f"stopping at step {max(self.last_step, 0)}: asking the robots for their records, then writing "
                 "the results ...")
            if ending is not None:
                self.status.salvage_status(session, self.run_info)
            self.status.park_all()  # what it has: a panel waiting is answered, not left to time out
            self.status.answer_status()
            try:  # the reason says how it ended (a panel shows it)
                pub_ctl.put(wire.encode_control("stop", reason=end_reason(ending)))
            except zenoh.ZError:
                pass
            stop_children([*self.children.values()])
            said("stopping: every process stopped; merging the records ...")
            up_at_stop = frozenset(r for r in self.watch.roles() if self.watch.is_alive(r))
            for w in (alive, ready, done):
                w.close()
            for entity in (tick_sub, panel_q, status_q, run_q, scenario_q, fdi_sub):
                if entity is not None:
                    entity.undeclare()  # the alive token stays: see run()
            if self.live is not None:
                self.live.stop()
            feed.close()
            faults_log.close()
            self.bridge.write_replay()
            lifecycle.collect_records(session, self.state, self.watch.remote_roles(), self.record, self.run_info,
                                      up_at_stop)
            said("stopping: records merged; writing the results ...")
        return status

    def _monitor(self, ticks: zenoh.handlers.Handler[zenoh.Sample], done: TokenWatch) -> list[dict[str, Any]]:
        """Watch the run to its last step; returns what was missing at the end (empty: nothing).

        The run ends when the world and every robot up at the last step are
        done, or :data:`END_GRACE_S` after the world is done without some
        robots (the run completes, degraded: :meth:`Watch.degraded`). No tick for
        ``stall_timeout`` is said once, naming whom the orchestrator has lost
        sight of (a partition holds a lockstep team; the world's clock may be
        cut off in real time); the run fails only once no tick has come for
        the orphan timeout (:func:`bus.node.orphan_timeout`).
        """
        sc, run = self.sc, self.state
        last_change = time.monotonic()
        next_children = next_world_query = 0.0
        ended: float | None = None  # when the world was done
        held = False  # the hold was reported
        world_done = keys.token_key(self.ns, "done", keys.WORLD_ROLE)
        # Lockstep grants permits as the ticks come: poll often enough that the team never uses up
        # the PERMIT_LOW steps left (10 ms: 4,000 steps/s); real time needs no permits.
        poll = 0.01 if self.opts.clock == "sim" else 0.02
        while True:
            now = time.monotonic()
            if now >= next_children:
                self.procs.check()
                next_children = now + 0.05
            step = None
            sample = ticks.try_recv()
            if sample is not None:
                try:
                    step = wire.decode(sample.payload.to_bytes(), kind="tick")["step"]
                except wire.MessageError:
                    step = None
            elif (self.opts.clock == "sim" and now - last_change > HOLD_QUERY_S and now >= next_world_query
                    and self.watch.is_alive(keys.WORLD_ROLE)):
                # Ticks put while the orchestrator was cut off are lost: without the newest the
                # team would wait for a permit the orchestrator sees no reason to grant.
                next_world_query = now + HOLD_QUERY_S
                step = world_tick(self.session, self.ns)
            if step is not None and step > run.last_step:
                if self.progress is not None:
                    self.progress(step - max(run.last_step, 0), sc.n_steps)
                if held:
                    print(f"orchestrator: the run goes on at step {step} after {now - last_change:.1f} s "
                          "without a tick", file=sys.stderr, flush=True)
                    held = False
                run.last_step, last_change = step, now
                self.bridge.note_tick(step)
            if self.opts.clock == "sim" and run.permit - max(run.last_step, 0) < PERMIT_LOW:
                self.bridge.grant(max(run.last_step, 0) + PERMIT_WINDOW)
            self.bridge.serve_requests()  # panel requests, then status queries; nothing here waits (a robot
            self.status.serve_status()  # slow to answer its status would hold the loop, the permits, requests)
            self.procs.carry_out()
            self.bridge.record_due()
            self.bridge.take_fdi()
            self.watch.report()
            if self.opts.clock == "real":
                self.overload.watch()
            missing = done.wait_for(self.watch.want_done(), poll)
            if not missing:
                return []
            if world_done not in missing:  # the world ran its last step: the run is over
                ended = now if ended is None else ended
                if now - ended > END_GRACE_S:
                    return self.watch.degraded(missing)
            quiet = time.monotonic() - last_change
            if quiet > self.opts.stall_timeout and not held:
                held = True
                print(f"orchestrator: no tick for {quiet:.0f} s at step {run.last_step}; {self.watch.absent_text()}",
                      file=sys.stderr, flush=True)
            limit = orphan_timeout(sc, run.last_step, self.opts.orphan_timeout)
            if quiet > limit:
                raise RunError(self.watch.stall_message(quiet, limit))


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _quiet(_line: str) -> None:
    pass


def run(scenario_spec: str, out: Path, opts: RunOptions, net: NetOptions,
        progress: Callable[[int, int], None] | None = None) -> Orchestrator:
    """Run the scenario as a distributed system (see :class:`Orchestrator`).

    Returns the orchestrator, whose ``outcome`` holds the summary. On a
    :class:`RunError`, Ctrl-C or SIGTERM the exception carries the
    orchestrator as ``exc.orchestrator`` (its ``outcome`` says how far the run
    got and what was written).
    """
    def on_term(_signum: int, _frame: object) -> None:
        raise SystemExit(128 + signal.SIGTERM)

    old = signal.signal(signal.SIGTERM, on_term)
    orch = Orchestrator(scenario_spec, out, opts, net, progress)
    try:
        orch.run()
        return orch
    except BaseException as exc:
        exc.orchestrator = orch  # type: ignore[attr-defined]
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
