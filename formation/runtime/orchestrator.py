"""``formation run``: spawn the world and N robot processes, record the run, write its results.

Floor 5 (the application), :mod:`formation.runtime`: one of the two modules of ``formation/`` that open a
Zenoh session (the other is the panel's client, :mod:`formation.panel.client`).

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

Before it spawns anything it writes ``DIR/scenario.toml`` and a first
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

import bisect
import contextlib
import datetime
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh

from bus import keys, security, wire
from bus.feed import LatestFeed
from bus.liveliness import Presence, TokenWatch
from bus.net import NetOptions, closing, listen_port, local_endpoint, open_session
from bus.node import HOLD_QUERY_S, orphan_timeout, scenario_digest
from bus.overload import SHARE as OVERLOAD_FLAG_SHARE
from bus.overload import label_order, overload_entry
from bus.query import Round, ask, decoded
from bus.recording import Recorder
from bus.records import RECORDS_DIR, RecordedPublisher, fetch_record, open_record, record_files, record_stem
from experiment.scenario import BUILTIN, dumps, load
from formation.faults.desk import PANEL_OPS, Event, FaultDesk, Refused
from formation.results import rundir as results
from formation.results.rundir import OutDirError
from formation.sim.simulator import twin_formation
from topology.schedule import first_step

__all__ = ["Orchestrator", "Outcome", "RunError", "RunOptions", "describe_partial", "role_names", "run"]

LOG_TAIL_LINES = 25
STOP_GRACE_S = 5.0
#: Lockstep: steps the orchestrator permits ahead of the newest tick, and how
#: few it lets remain before it permits more. A live request takes effect just
#: past the permit, so at most PERMIT_WINDOW + 1 steps after the tick it came in.
PERMIT_WINDOW = 50
PERMIT_LOW = 40
#: Real time: a live request takes effect this many steps after the newest tick.
REAL_TIME_LEAD_STEPS = 2
#: A panel's status is answered from the robots' answers of at most this long ago [s]; older, the
#: orchestrator asks the robots again (without waiting in its loop) and answers when they have.
STATUS_FRESH_S = 0.3
#: The longest the orchestrator waits for the robots' status answers of one round [s].
STATUS_QUERY_S = 1.0
#: A panel is shown a robot's status answer for at most this long after it came [s]: a robot that stopped
#: answering (killed, restarting) shows no counters rather than those of a process that is gone.
STATUS_KEEP_S = 3.0
#: Real time: a robot that died on its own is down this long before its restart [s]
#: (about what a new robot process takes to start and join on a busy 2-core machine).
REAL_TIME_RESTART_S = 1.5
#: After the world's last step, how long the robots' done tokens are waited for before the run
#: ends without them (state completed, with a ``degraded`` entry naming them) [s].
END_GRACE_S = 10.0
#: Real time: how often the orchestrator asks the robots and the world how many periods they miss [s]
#: (without waiting in its loop; a warning line the first time one is past bus.overload.SHARE).
OVERLOAD_POLL_S = 2.0
#: A network fault's record may say when it was in place (``wall``) at most this far from now [s].
RECORD_WALL_SLACK_S = 600.0
#: Lockstep: (Unix time, step) of the ticks the monitor saw, to place a network fault's time at a step.
TICK_HISTORY = 4096


class RunError(RuntimeError):
    """The run failed: a child crashed, did not come up, or the run stalled."""


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """Settings of ``formation run`` besides the scenario, the directory and the network."""

    clock: Literal["sim", "real"] = "real"
    robot: Literal["unicycle", "point"] | None = None
    step_timeout: float = 2.0
    startup_timeout: float = 30.0
    max_age: float | None = None
    figures: bool = True
    stall_timeout: float = 30.0  # no new tick for this long: say the run holds, and for whom [s]
    links: Literal["mesh", "neighbours"] = "mesh"
    restart: Literal["never", "on-failure"] = "never"
    max_restarts: int = 3
    spawn: Literal["local", "none"] = "local"
    foxglove: tuple[str, int] | None = None  # (host, port) of the live Foxglove WebSocket view
    fdi: Literal["report", "exclude", "accommodate", "off"] | None = None  # --fdi: [fdi] action set, or removed
    orphan_timeout: float | None = None  # [s] see bus.node.orphan_timeout; None: its default
    export: bool = True  # write DIR/foxglove.mcap with the results (what Foxglove decodes)


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    killed: bool = False  # SIGKILLed by the orchestrator (a crash of the schedule): not a failure
    since: float = 0.0  # [s] the restart it was spawned for (0: the start); crashes before it are not its own

    def tail(self, lines: int = LOG_TAIL_LINES) -> str:
        try:
            text = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(text[-lines:]) if text else "(log empty)"


@dataclass
class Outcome:
    """How a run ended, for ``run.json`` and the command line."""

    state: Literal["completed", "interrupted", "failed"]
    summary: dict[str, Any] | None = None
    last_step: int = -1
    error: str | None = None
    note: str | None = None  # why no partial results could be written


def _spawn(name: str, args: list[str], log: Path) -> Child:
    # A robot's or the world's arrays are N x n: BLAS threads would only add
    # threads to start and wake in each of N + 1 processes.
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    with open(log, "wb") as fh:
        proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True)
    return Child(name, proc, log)


def _stop_children(children: list[Child], grace: float = STOP_GRACE_S) -> None:
    """Children were told to stop: give them ``grace`` seconds, then SIGTERM, then SIGKILL."""
    deadline = time.monotonic() + grace
    for c in children:
        try:
            c.proc.wait(max(deadline - time.monotonic(), 0.05))
        except subprocess.TimeoutExpired:
            pass
    for c in children:
        if c.proc.poll() is None:
            c.proc.terminate()
    for c in children:
        try:
            c.proc.wait(3.0)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def role_names(ns: str, token_keys: Iterable[str]) -> str:
    """``"world, robot 2, robot 10"`` for a set of token keys of namespace ``ns``."""
    roles = sorted((keys.role_of_token(ns, k) for k in token_keys), key=keys.role_order)
    return ", ".join(keys.role_label(r) for r in roles)


class Orchestrator:
    def __init__(self, scenario_spec: str, out: Path, opts: RunOptions, net: NetOptions,
                 progress: Callable[[int, int], None] | None = None) -> None:
        sc = load(scenario_spec, robot=opts.robot)
        if opts.fdi is not None:  # the children run the scenario written to DIR/scenario.toml (_begin)
            sc = sc.with_fdi(opts.fdi)
        self.sc, self.out, self.opts, self.net = sc, Path(out), opts, net
        self.spec = scenario_spec if scenario_spec in BUILTIN else str(Path(scenario_spec).resolve())
        self.ns = net.namespace
        self.progress = progress
        self.children: dict[str, Child] = {}  # by name: "world", "robot 1", ...
        self.gone: list[Child] = []  # processes that ended during the run (crashed, killed)
        self.stopping = False
        self.last_step = -1
        self.run_info: dict[str, Any] = {}
        self.outcome: Outcome | None = None
        self.desk = FaultDesk(sc)
        self.permit = -1
        self._done_keys: tuple[int, set[str]] | None = None  # _want_done: (schedule version, keys)
        self.restarts: dict[int, int] = {}
        self.deaths: list[dict[str, Any]] = []  # robots that died on their own
        self._spawned_for: set[tuple[int, float]] = set()  # (robot, restart time) already spawned
        self._nets: dict[str, NetOptions] = {}
        self.world_status: dict[str, Any] | None = None  # the world's counters, queried after the run
        # Robots' status for panels (_poll_robot_status): the newest answer of each, the round in flight.
        self.robot_status: dict[str, dict[str, Any]] = {}
        self._status_came: dict[str, float] = {}  # monotonic time of each robot's newest answer
        self._status_round: tuple[Round, dict[str, Any]] | None = None
        self._status_at = -math.inf  # monotonic time the newest complete round started
        self._status_waiting: list[zenoh.Query] = []  # status queries answered when a round completes
        self._network_serial = 10**6  # ids of network faults (recorded only), apart from the desk's
        self.t0: float | None = None  # the start (Unix time), once the run started
        self.alive_watch: TokenWatch | None = None  # the world's and robots' alive tokens
        self.presence: Presence | None = None  # which of them the orchestrator has lost sight of, since when
        self.degraded: list[dict[str, Any]] = []  # what was missing when the run ended at its last step
        self._tick_walls: deque[tuple[float, int]] = deque(maxlen=TICK_HISTORY)  # (wall, step) as ticks came
        # Real time, overload (_watch_overload): the world's newest status and its round in flight, whether
        # the warning was said, and the verdict of the run (summary.json's "overloaded").
        self._world_live: dict[str, Any] | None = None
        self._world_round: Round | None = None
        self._world_at = -math.inf
        self._overload_said = False
        self.overloaded: dict[str, Any] | None = None
        self.record: Recorder | None = None  # DIR/records/orchestrator.mcap: its control, schedule and faults
        self.feed: LatestFeed | None = None  # the thin live stream (newest truth; estimates for a live view)
        self._estimate_round: Round | None = None  # with a status round

    # ------------------------------------------------------------------ children
    def _child_args(self) -> list[str]:
        args = [self.spec, "--clock", self.opts.clock, "--step-timeout", str(self.opts.step_timeout),
                "--startup-timeout", str(self.opts.startup_timeout), "--parent-pid", str(os.getpid()),
                "--record-dir", str(self.out / RECORDS_DIR)]
        if self.opts.robot is not None:
            args += ["--robot", self.opts.robot]
        return args

    def child_nets(self, endpoint: str) -> dict[str, NetOptions]:
        """Each child's network options: ``"world"`` and ``"1"`` .. ``"N"``.

        ``mesh``: every child connects to the orchestrator's endpoint and gossip
        links all peers pairwise. ``neighbours``: every child listens on its own
        port and connects to the orchestrator, the world and the neighbours it
        ever has in the schedule (the lower id dials), with gossip off, so a
        process keeps N_i + 2 links instead of N + 1.
        """
        extra = tuple(self.net.connect)
        if self.opts.links == "mesh":
            child = self.net.for_child([endpoint, *extra])
            return {"world": child, **{str(i): child for i in range(1, self.sc.n_agents + 1)}}
        n = self.sc.n_agents
        taken: set[int] = set()  # every child gets its own port (random draws repeat: see listen_port)
        tail = endpoint.rsplit(":", 1)[-1]
        if tail.isdigit():
            taken.add(int(tail))
        ports = {}
        for name in ["world", *map(str, range(1, n + 1))]:
            port = listen_port(taken)
            taken.add(port)
            ports[name] = local_endpoint(port, self.net.scheme)
        peers: dict[int, set[int]] = {i: set() for i in range(1, n + 1)}
        for _, g in self.sc.schedule.graphs():
            for a, b in g.links():
                peers[min(a, b)].add(max(a, b))
        nets = {"world": replace(self.net, listen=(ports["world"],), connect=(endpoint, *extra), gossip=False)}
        for i in range(1, n + 1):
            dial = (endpoint, ports["world"], *(ports[str(j)] for j in sorted(peers[i])), *extra)
            nets[str(i)] = replace(self.net, listen=(ports[str(i)],), connect=dial, gossip=False)
        return nets

    def _spawn_robot(self, i: int, *, join_step: int | None = None, warm: bool = True) -> None:
        # `python -m agents` is `formation agent` without the rest of the CLI's imports
        # (the world's pymunk, the panel): N processes start faster.
        base = [sys.executable, "-m", "agents"]
        extra = ["--id", str(i)]
        if self.opts.max_age is not None:
            extra += ["--max-age", str(self.opts.max_age)]
        log = self.out / "logs" / f"agent_{i}.log"
        if join_step is not None:
            extra += ["--join-step", str(join_step)] + ([] if warm else ["--cold"])
            n = sum(1 for c in self.gone if c.name == f"robot {i}")  # the processes of robot i before this one
            log = self.out / "logs" / f"agent_{i}.restart{n}.log"
        self.children[f"robot {i}"] = _spawn(
            f"robot {i}", base + [*self._child_args(), *extra, *self._nets[str(i)].to_args()], log)

    def spawn_all(self, endpoint: str) -> None:
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self._nets = self.child_nets(endpoint)
        self.children["world"] = _spawn(
            "world", [sys.executable, "-m", "world", *self._child_args(),
                      *self._nets["world"].to_args()], self.out / "logs" / "world.log")
        for i in range(1, self.sc.n_agents + 1):
            self._spawn_robot(i)

    def check_children(self) -> None:
        """A child that ended: expected (killed by a crash), supervised (restarted), or the run fails."""
        if not _a_child_ended():
            return  # one syscall instead of a poll of each of N + 1 children (4 ms at N = 100, 20 times a second)
        for name, c in list(self.children.items()):
            rc = c.proc.poll()
            if rc is None or self.stopping:
                continue
            del self.children[name]
            self.gone.append(c)
            if c.killed:
                continue
            robot = int(name.split()[1]) if name.startswith("robot ") else None
            if (robot is not None and self.opts.restart == "on-failure"
                    and self.restarts.get(robot, 0) < self.opts.max_restarts and self._supervise(robot, rc)):
                continue
            raise RunError(f"{c.name} (pid {c.proc.pid}) exited with code {rc} before the run "
                           f"ended; last lines of {c.log}:\n{c.tail()}")

    def _supervise(self, i: int, rc: int) -> bool:
        """Robot i died on its own: down from the step it was noticed at, restarted warm."""
        noticed = max(self.last_step, 0)
        if self.opts.clock == "sim":  # the team waits for the new process at the restart step
            restart = max(self.permit, noticed) + 1
        else:  # the new process joins when it is up: give it the time a process takes to start
            restart = noticed + math.ceil(REAL_TIME_RESTART_S / self.sc.dt)
        if restart >= self.sc.n_steps:
            return False
        try:
            applied = self.desk.request("crashed", {"robot": i, "at_step": noticed}, step=restart,
                                        source="supervisor")
        except Refused:
            return False
        self.restarts[i] = self.restarts.get(i, 0) + 1
        self.deaths.append({"robot": i, "exit_code": rc, "step": noticed, "restart_step": restart,
                            "wall": time.time()})
        print(f"supervisor: robot {i} exited with code {rc} at step {noticed}; restarting it warm at step "
              f"{restart} ({self.restarts[i]} of {self.opts.max_restarts})", file=sys.stderr, flush=True)
        self._publish_changes(applied.events)
        return True

    def _roles(self) -> list[str]:
        return [keys.WORLD_ROLE, *(keys.agent_role(i) for i in range(1, self.sc.n_agents + 1))]

    def _wait_tokens(self, watch: TokenWatch, state: str, what: str, timeout: float) -> None:
        """Wait until every process has declared ``state``. The timeout counts from the last one that did
        (progress), not from the launch: N processes that start one after another on few cores all get there,
        and one that never does is named ``timeout`` after the others."""
        want = {keys.token_key(self.ns, state, role) for role in self._roles()}
        deadline = time.monotonic() + timeout
        left = len(want) + 1
        while True:
            missing = watch.wait_for(want, 0.2)
            if not missing:
                return
            if len(missing) < left:
                left, deadline = len(missing), time.monotonic() + timeout
            self.check_children()
            self._serve_status()  # a panel watching the start-up sees it (requests wait for the run)
            if time.monotonic() > deadline:
                tls = ("; in a secure run a process whose TLS handshake fails (a certificate of another CA, "
                       "a tcp/ endpoint) is retried silently and never comes alive: check its certificate"
                       if self.net.secure is not None else "")
                since = "of the launch" if left == len(want) else "of the last process that did"
                raise RunError(f"{role_names(self.ns, missing)} did not {what} within {timeout:g} s {since} "
                               f"(see the logs in {self.out / 'logs'}){tls}")

    # ------------------------------------------------------------------ run
    def _begin(self) -> None:
        """The directory, ``scenario.toml`` and a first ``run.json``, before anything is spawned."""
        # --spawn none: the processes (containers) write their own logs into DIR/logs, maybe already
        results.prepare_out_dir(self.out, keep=frozenset({"logs"}) if self.opts.spawn == "none" else frozenset())
        results.write_scenario(self.out, self.sc)
        if self.opts.fdi is not None:
            self.spec = str((self.out / "scenario.toml").resolve())
        self.run_info = {
            "state": "running", "scenario": self.sc.name, "clock": self.opts.clock, "robot": self.sc.world.robot,
            "namespace": self.ns, "links": self.opts.links, "n_agents": self.sc.n_agents,
            "n_steps": self.sc.n_steps, "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "command": sys.argv, "orchestrator_pid": os.getpid(), "restart_policy": self.opts.restart,
            "secure": os.path.abspath(self.net.secure) if self.net.secure is not None else None,
            "fdi": self.sc.fdi.action if self.sc.fdi is not None else None,
        }
        results.write_json(self.out / "run.json", self.run_info)
        self._write_replay()

    def _write_replay(self) -> None:
        """``DIR/replay.toml``: the scenario with every fault applied so far written in (``formation sim`` reads it)."""
        (self.out / "replay.toml").write_text(dumps(self.desk.scenario.to_doc()))

    def _end_info(self) -> dict[str, Any]:
        return {"restarts": {str(i): n for i, n in sorted(self.restarts.items())}, "deaths": self.deaths,
                "degraded": self.degraded, "overloaded": self.overloaded,
                "schedule_version": self.desk.version, "faults": len(self.desk.records()),
                "world": self.world_status}

    def _query_world(self, session: zenoh.Session) -> dict[str, Any] | None:
        """The world's counters (missing commands, motor-watchdog stops, rejections), or None if it did not answer."""
        for answer in ask(session, keys.world_status_key(self.ns), timeout=3.0):
            if (data := _reply_data(answer)) is not None:
                return data
        return None

    def run(self) -> dict[str, Any]:
        """Run the scenario; returns its summary.

        Raises
        ------
        RunError
            The run failed; :attr:`outcome` says how far it got.
        KeyboardInterrupt, SystemExit
            Interrupted (Ctrl-C, SIGTERM); partial results were written first when possible.
        """
        self._begin()
        started = time.perf_counter()
        # The session (and the orchestrator's alive token) outlives the results: processes on
        # other hosts leave once the token goes, and a container runtime that stops everything
        # when one container ends must see the orchestrator end last.
        with contextlib.ExitStack() as stack:
            try:
                status = self._run_processes(stack)
            except BaseException as exc:
                state = "failed" if isinstance(exc, RunError) else "interrupted"
                self.outcome = self._salvage(state, time.perf_counter() - started, exc)
                raise
            wall = time.perf_counter() - started
            info = {**self.run_info, "state": "completed", "wall_time": round(wall, 3), **self._end_info(),
                    "status": status}
            summ, _ = results.write_results(self.out, self.desk.scenario, self.ns, wall_time=wall,
                                            run_info=info, twin=twin_formation, draw=self.opts.figures)
        self.outcome = Outcome("completed", summ, self.sc.n_steps)
        self._export()  # after the session: processes on other hosts need not wait for it
        return summ

    def _export(self) -> None:
        """``DIR/foxglove.mcap``: the run as Foxglove decodes it, to open as it is. A failure only warns:
        the results are written (``formation export DIR`` tries again)."""
        if not self.opts.export:
            return
        try:
            from formation.foxglove.export import export

            export(self.out)
        except KeyboardInterrupt:
            print(f"orchestrator: foxglove.mcap not written (interrupted); `formation export {self.out}` "
                  "writes it", file=sys.stderr, flush=True)
        except Exception as exc:  # noqa: BLE001 - never fail a run whose results are written
            print(f"orchestrator: warning: foxglove.mcap not written: {type(exc).__name__}: {exc}",
                  file=sys.stderr, flush=True)

    def _salvage(self, state: Literal["interrupted", "failed"], wall: float, exc: BaseException) -> Outcome:
        """After a failure or an interrupt: results from what the recording holds, up to where the run got."""
        error = str(exc) if isinstance(exc, RunError) else None
        info = {**self.run_info, "state": state, "wall_time": round(wall, 3), "error": error, **self._end_info()}
        try:
            summ, stats = results.write_results(self.out, self.desk.scenario, self.ns, wall_time=wall,
                                                run_info=info, twin=twin_formation, draw=self.opts.figures,
                                                partial=True)
        except OutDirError as why:  # nothing recorded yet
            results.write_json(self.out / "run.json", {**info, "last_step": -1})
            return Outcome(state, None, -1, error, str(why))
        except KeyboardInterrupt:  # a second Ctrl-C: leave the recording for `formation plot`
            results.write_json(self.out / "run.json", info)
            return Outcome(state, None, self.last_step, error,
                           f"interrupted again; `formation plot {self.out}` rebuilds the results")
        except Exception as why:  # noqa: BLE001 - never mask the run's own error with this one
            results.write_json(self.out / "run.json", info)
            return Outcome(state, None, self.last_step, error,
                           f"rebuilding them failed: {type(why).__name__}: {why}")
        self._export()
        return Outcome(state, summ, stats["last_step"], error)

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
        self._faults_log = open(self.out / "faults.jsonl", "a")  # noqa: SIM115 - closed in finally
        stack.enter_context(closing(session, "run"))
        self.session = session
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
        self.pub_ctl = recorded(keys.control_key(ns))
        self.pub_schedule = recorded(keys.schedule_key(ns))
        self.pub_faults = recorded(keys.faults_key(ns))
        # Progress needs only the newest tick: a native ring of one, polled by the
        # monitor, runs no Python per tick (the world's record has every one).
        tick_sub = session.declare_subscriber(keys.tick_key(ns), zenoh.handlers.RingChannel(1))
        # The robots' FDI events, for the terminal and the live view (their records have them for the results).
        self._fdi_sub = (session.declare_subscriber(keys.fdi_pattern(ns), zenoh.handlers.RingChannel(1024))
                         if self.sc.fdi is not None else None)
        self._fdi_named: set[tuple[str, int]] = set()
        # Panel requests wait in a ring for the monitor loop (callbacks do no work; a
        # ring never blocks Zenoh's network thread, a flood of requests only drops the oldest).
        self.panel_q = session.declare_queryable(keys.panel_key(ns), zenoh.handlers.RingChannel(64))
        # The status document alone, read-only: for the panel's status and for an observer, which may not
        # send requests (in a secure run its list allows it this queryable, not <ns>/panel).
        self.status_q = session.declare_queryable(keys.orchestrator_status_key(ns), zenoh.handlers.RingChannel(16))
        self._run_replies: dict[str, bytes] = {}
        run_q = session.declare_queryable(keys.run_key(ns), self._on_run_query)
        self._scenario_reply = wire.encode_reply(True, data={
            "text": self.sc.text, "sha256": scenario_digest(self.sc.text), "robot": self.sc.world.robot,
            "source": self.sc.source})
        scenario_q = session.declare_queryable(keys.scenario_key(ns), self._on_scenario_query)
        alive = self.alive_watch = TokenWatch(session, keys.token_pattern(ns, "alive"))
        self.presence = Presence(alive, {keys.token_key(ns, "alive", r): keys.role_label(r) for r in self._roles()})
        ready = TokenWatch(session, keys.token_pattern(ns, "ready"))
        done = TokenWatch(session, keys.token_pattern(ns, "done"))
        try:
            if self.opts.spawn == "local":
                self.spawn_all(listen[0])
            else:
                self._announce(listen)
            self._wait_tokens(alive, "alive", "come alive", self.opts.startup_timeout)
            self._wait_tokens(ready, "ready", "get ready", self.opts.startup_timeout)
            self._start()
            self.degraded = self._monitor(tick_sub.handler, done)
            status = self._query_status(session)
            results.write_json(self.out / "status.json", status)
            self.world_status = self._query_world(session)
            self._judge_overload(status)
        finally:
            self.stopping = True
            ending = sys.exc_info()[1]
            if ending is not None:
                self._salvage_status(session)
            while (query := self.status_q.try_recv()) is not None:  # what it has: a panel waiting is answered,
                self._status_waiting.append(query)  # not left to time out while the run ends
            self._answer_status()
            try:  # the reason says how it ended (a panel shows it)
                self.pub_ctl.put(wire.encode_control("stop", reason=_end_reason(ending)))
            except zenoh.ZError:
                pass
            _stop_children([*self.children.values()])
            for w in (alive, ready, done):
                w.close()
            for entity in (tick_sub, self.panel_q, self.status_q, run_q, scenario_q, self._fdi_sub):
                if entity is not None:
                    entity.undeclare()  # the alive token stays: see run()
            if self.live is not None:
                self.live.stop()
            feed.close()
            self._faults_log.close()
            self._write_replay()
            self._collect_records()
        return status

    # ------------------------------------------------------------------ records
    def _remote_roles(self) -> list[str]:
        """Roles whose processes ran elsewhere (--spawn none, containers) and keep their records there: those
        whose alive token was seen (one that never came has no record), once the run started (a process opens
        its record at the start)."""
        if self.opts.spawn == "local" or self.alive_watch is None or self.t0 is None:
            return []
        watch = self.alive_watch
        seen = watch.alive | set(watch.left)
        return [r for r in self._roles() if keys.token_key(self.ns, "alive", r) in seen]

    def _collect_records(self) -> None:
        """The end: fetch the records kept elsewhere, close our own, merge all into ``DIR/recording.mcap``.

        A record that cannot be fetched is named with the command that merges it later; a record cut
        short (a killed process) is merged up to its last whole message, and said."""
        records = self.out / RECORDS_DIR
        missing: list[str] = []
        roles = self._remote_roles()
        with ThreadPoolExecutor(max_workers=max(1, min(16, len(roles)))) as pool:  # each may wait for its process
            fetched = list(pool.map(lambda r: fetch_record(self.session, self.ns, r, records), roles))
        for role, (_, why) in zip(roles, fetched, strict=True):
            label = keys.role_label(role)
            if why is not None:
                have = bool(record_files(records, record_stem(role)))
                missing.append(role)
                print(f"orchestrator: {label}'s record {'is incomplete' if have else 'was not fetched'} ({why}); "
                      f"copy its {record_stem(role)}*.mcap from where it ran (its --record-dir, else "
                      f"formation-records/ in its temporary directory) and run `formation merge {self.out} "
                      "FILE...`", file=sys.stderr, flush=True)
        if self.record is not None:
            self.record.close()
        from formation.results.rundir import merge_dir_records

        try:
            for line in merge_dir_records(self.out):
                print(f"orchestrator: {line}", file=sys.stderr, flush=True)
        except (OSError, ValueError) as exc:
            print(f"orchestrator: merging the records failed ({type(exc).__name__}: {exc}); "
                  f"`formation merge {self.out}` tries again", file=sys.stderr, flush=True)
        self.run_info["records_missing"] = [keys.role_label(r) for r in missing]

    # ------------------------------------------------------------------ faults
    def _on_scenario_query(self, query: zenoh.Query) -> None:
        query.reply(keys.scenario_key(self.ns), self._scenario_reply)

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

    def _on_run_query(self, query: zenoh.Query) -> None:
        # Cached bytes only: a callback does no work.
        for item, payload in list(self._run_replies.items()):
            query.reply(keys.run_item_key(self.ns, item), payload)

    def _publish_schedule(self) -> None:
        payload = wire.encode_schedule(self.desk.version, self.desk.tables())
        self._run_replies["schedule"] = payload
        self.pub_schedule.put(payload)
        self._write_replay()

    def _grant(self, step: int) -> None:
        self.permit = step
        # The schedule version the permit was granted under: a process holds the
        # permit back until it has that version (the two travel on separate keys).
        payload = wire.encode_control("permit", step=step, params={"schedule": self.desk.version})
        self._run_replies["permit"] = payload
        self.pub_ctl.put(payload)

    def _record(self, events: list[Event], wall: float | None = None) -> None:
        wall = time.time() if wall is None else wall
        for e in events:
            self.pub_faults.put(wire.encode_fault(e.id, e.event, e.source, e.table, e.entry, e.step, e.t, wall))
            record = e.record(wall)
            self._faults_log.write(json.dumps(record) + "\n")
            if self.live is not None:
                self.live.add_fault(record)
        self._faults_log.flush()

    def _publish_changes(self, events: list[Event]) -> None:
        if events:
            self._publish_schedule()
            self._record(events)

    def apply_step(self) -> int:
        """The first step a live request may change: past the permit in lockstep, just ahead in real time."""
        if self.opts.clock == "sim":
            return self.permit + 1
        return max(self.last_step, 0) + REAL_TIME_LEAD_STEPS

    def handle_request(self, op: str, args: dict[str, Any], source: str = "panel") -> bytes:
        """One request: applied (``ok`` with the step it takes effect at) or refused with its reason."""
        if op == "status":
            return wire.encode_reply(True, step=max(self.last_step, 0), data=self.status_doc())
        if op == "record":
            return self._record_network(args)
        if op not in PANEL_OPS:
            return wire.encode_reply(False, reason=f"unknown request {op!r}")
        if op == "jitter" and self.opts.clock == "sim":
            return wire.encode_reply(False, reason="jitter is real time only: a lockstep run delivers every "
                                                   "message at its step")
        step = self.apply_step()
        if step > self.sc.n_steps and op != "schedule":
            return wire.encode_reply(False, reason=f"the run ends at step {self.sc.n_steps}; nothing left to change")
        try:
            applied = self.desk.request(op, args, step=step, source=source)
        except Refused as exc:
            return wire.encode_reply(False, reason=str(exc))
        self._publish_changes(applied.events)
        return wire.encode_reply(True, step=min((e.step for e in applied.events), default=step),
                                 data={"events": [e.record(time.time()) for e in applied.events],
                                       "version": self.desk.version})

    def _serve_panel(self) -> None:
        """Panel requests, then status queries; nothing here waits (a robot slow to answer its status
        would hold the loop, the permits and every request behind it)."""
        self._serve_requests()
        self._serve_status()

    def _serve_requests(self) -> None:
        while (query := self.panel_q.try_recv()) is not None:
            try:
                msg = wire.decode(query.payload.to_bytes() if query.payload is not None else b"", kind="request")
                source = msg["args"].pop("source", "panel")
                reply = self.handle_request(msg["op"], msg["args"],
                                            source if source in ("panel", "script", "chaos") else "panel")
            except wire.MessageError as exc:
                reply = wire.encode_reply(False, reason=f"bad request: {exc}")
            query.reply(keys.panel_key(self.ns), reply)
            query.drop()

    def _serve_status(self) -> None:
        while (query := self.status_q.try_recv()) is not None:
            self._status_waiting.append(query)
        if self._status_waiting and (time.monotonic() - self._status_at <= STATUS_FRESH_S
                                     or self._poll_robot_status(estimates=True)):
            self._answer_status()

    def _answer_status(self) -> None:
        """Answer every parked status query with the status document as it is now."""
        if not self._status_waiting:
            return
        payload = wire.encode_reply(True, step=max(self.last_step, 0), data=self.status_doc())
        for query in self._status_waiting:
            try:
                query.reply(keys.orchestrator_status_key(self.ns), payload)
            except zenoh.ZError:  # its asker gave up
                pass
            query.drop()
        self._status_waiting.clear()

    def _poll_robot_status(self, estimates: bool = False) -> bool:
        """One round of the robots' status, without waiting: start it, or take what has come; True once done.

        ``estimates``: the round also asks for every robot's newest estimate (a panel's live errors); the
        overload watch does not, so an unwatched run sends no estimates to the orchestrator at all."""
        if self._status_round is None:
            depth = max(64, 2 * self.sc.n_agents)
            self._status_round = (Round(self.session, keys.status_pattern(self.ns), target=zenoh.QueryTarget.ALL,
                                        timeout=STATUS_QUERY_S, depth=depth), {})
            if estimates:  # the robots' newest estimates for a panel's errors (not streamed: N^2 bytes a step)
                self._estimate_round = Round(self.session, keys.estimate_pattern(self.ns),
                                             target=zenoh.QueryTarget.ALL, timeout=STATUS_QUERY_S, depth=depth)
        self._take_estimates()
        rnd, got = self._status_round
        for answer in rnd.take():
            got.update(self._status_of(answer))
        if rnd.done:  # every robot answered, or the round timed out
            self.robot_status.update(got)
            self._status_came.update(dict.fromkeys(got, time.monotonic()))
            self._status_round, self._status_at = None, rnd.started
            return True
        return False

    def _take_estimates(self) -> None:
        """The estimate answers of the round in flight, into the feed (unless a live view streams them)."""
        rnd, feed = self._estimate_round, self.feed
        if rnd is None or feed is None:
            return
        for answer in rnd.take():
            if not feed.subscribed(key := str(answer.key_expr)):
                feed.note(key, answer.payload.to_bytes())
        if rnd.done:  # every robot answered, or the round timed out
            self._estimate_round = None

    def _salvage_status(self, session: zenoh.Session) -> None:
        """An interrupted or failed run: ``status.json`` with what the robots still up answer now, and
        for the others the newest answer the orchestrator has (from a panel's status)."""
        try:
            status = {**self.robot_status, **self._query_status(session, timeout=STATUS_QUERY_S)}
            if not status:  # no robot ever answered (it failed before they came up)
                return
            results.write_json(self.out / "status.json", dict(sorted(status.items(), key=lambda kv: int(kv[0]))))
            self.run_info["status"] = status
        except (KeyboardInterrupt, SystemExit, zenoh.ZError, OSError):  # a second Ctrl-C: go on stopping
            pass

    def _record_network(self, args: dict[str, Any]) -> bytes:
        """A fault a panel applied to the real network or containers (``--backend docker``): record it only."""
        event, kind, targets = args.get("event"), args.get("kind"), args.get("targets")
        if event not in ("apply", "end") or not isinstance(kind, str) or not isinstance(targets, list):
            return wire.encode_reply(False, reason="a record needs event (apply or end), kind and targets")
        now = time.time()
        wall = args.get("wall")
        # when the rules were in place everywhere (the panel measured it); the moment of the request otherwise
        if isinstance(wall, bool) or not isinstance(wall, int | float) or not abs(now - wall) < RECORD_WALL_SLACK_S:
            wall = now
        step = self._step_at(float(wall))
        entry = {"kind": kind, "targets": targets, "params": args.get("params") or {}, "level": "network"}
        self._network_serial += 1
        self._record([Event(self._network_serial, event, "panel", "network", entry, step, self.sc.time(step))],
                     wall=float(wall))
        return wire.encode_reply(True, step=step, data={"t": self.sc.time(step)})

    def _step_at(self, wall: float) -> int:
        """The step the run was at at Unix time ``wall``: real time by the clock (the first step at or after
        it), lockstep by the ticks seen (the newest at or before it)."""
        if self.t0 is None:
            return 0
        if self.opts.clock == "real":
            return min(max(first_step(wall - self.t0, self.sc.dt), 0), self.sc.n_steps)
        k = bisect.bisect_right(self._tick_walls, (wall, math.inf)) - 1
        return self._tick_walls[k][1] if k >= 0 else 0

    def status_doc(self) -> dict[str, Any]:
        """What ``formation panel status`` shows: per robot, links, faults in force."""
        sc = self.desk.scenario
        step = max(self.last_step, 0)
        state = sc.schedule.state_at(sc.time(step))
        robots = {}
        now = time.monotonic()  # _poll_robot_status keeps it fresh while panels ask
        status = {rid: msg for rid, msg in self.robot_status.items()
                  if now - self._status_came.get(rid, -math.inf) <= STATUS_KEEP_S}
        errors = self._live_errors()
        absent = self.presence.absent() if self.presence is not None else {}
        for i in range(1, sc.n_agents + 1):
            child = self.children.get(f"robot {i}")
            token = keys.token_key(self.ns, "alive", keys.agent_role(i))
            gone = absent.get(f"robot {i}")
            robots[str(i)] = {"down": i in state.down, "process": child.proc.pid if child else None,
                              # its alive token: a process on another host or in a container counts too
                              "alive": self.alive_watch is not None and token in self.alive_watch,
                              "absent_since_step": gone[0] if gone else None,
                              "restarts": self.restarts.get(i, 0),
                              "error": None if i in state.down else errors.get(i), **status.get(str(i), {})}
        links = []
        for a, b in sorted({(min(e), max(e)) for _, g in sc.schedule.graphs() for e in g.edges}):
            in_graph = (a, b) in {(min(e), max(e)) for e in state.graph.edges}
            what = "up" if in_graph else "absent"
            if (a, b) in state.dropped:
                what = "dropped"
            elif state.loss_p(a, b) > 0:
                what = f"lossy p={state.loss_p(a, b):g}"
            elif max(state.delay(a, b), state.delay(b, a)):
                what = f"delayed {max(state.delay(a, b), state.delay(b, a))}"
            if a in state.down or b in state.down:
                what += ", robot down"
            links.append({"a": a, "b": b, "state": what})
        if sc.fdi is not None:  # who names whom (each robot's status carries what its detector holds)
            for j in range(1, sc.n_agents + 1):
                robots[str(j)]["isolated_by"] = [i for i in range(1, sc.n_agents + 1)
                                                 if j in (robots[str(i)].get("fdi") or {}).get("isolated", ())]
                robots[str(j)]["excluded"] = any(j in (robots[str(i)].get("fdi") or {}).get("excluded", ())
                                                 for i in range(1, sc.n_agents + 1))
        return {"step": step, "n_steps": sc.n_steps, "permit": self.permit, "permit_window": PERMIT_WINDOW,
                "clock": self.opts.clock, "fdi": sc.fdi.action if sc.fdi is not None else None,
                "t": sc.time(step), "dt": sc.dt, "dim": sc.dim, "robots": robots, "links": links,
                "faults": [r for r in self.desk.records()], "version": self.desk.version}

    def _live_errors(self) -> dict[int, float]:
        """Each robot's newest estimate against the world's newest truth [m]: the truth from the thin live
        stream, the estimates from the live view's subscriptions or else the last status round's query."""
        sc = self.sc
        feed = self.feed
        truth = feed.latest(keys.truth_key(self.ns)) if feed is not None else None
        if truth is None:
            return {}
        try:
            x = wire.truth_arrays(wire.decode(truth, kind="truth", n_agents=sc.n_agents))[0]
        except wire.MessageError:
            return {}
        out = {}
        for i in range(1, sc.n_agents + 1):
            payload = feed.latest(keys.estimate_key(self.ns, i))
            if payload is None:
                continue
            try:
                est = wire.decode_estimate(payload, sender=i, n_agents=sc.n_agents, dim=sc.dim)
            except wire.MessageError:
                continue
            out[i] = float(np.linalg.norm(est.array - x))
        return out

    def _take_fdi(self) -> None:
        """The robots' FDI events heard since the last poll: to the live view, and a line on the terminal the
        first time a robot is isolated or excluded."""
        from agents.fdi import FdiEvent

        while (sample := self._fdi_sub.handler.try_recv()) is not None:
            try:
                _, i, _ = keys.parse_agent_key(str(sample.key_expr))
                msg = wire.decode(sample.payload.to_bytes(), kind="fdi", sender=i, n_agents=self.sc.n_agents)
            except (ValueError, wire.MessageError):
                continue
            e = FdiEvent(msg["step"], i, msg["event"], msg["target"], msg["z"], msg["residual"],
                         tuple(msg.get("fhat", ())))
            if self.live is not None:
                self.live.add_fdi(e)
            if e.event in ("isolated", "excluded") and (e.event, e.target) not in self._fdi_named:
                self._fdi_named.add((e.event, e.target))
                what = "isolated robot" if e.event == "isolated" else "excludes robot"
                print(f"fdi: robot {i} {what} {e.target} at step {e.step} (t = {self.sc.time(e.step):.2f} s, "
                      f"z = {e.z:.2f}); later events in fdi.jsonl", file=sys.stderr, flush=True)

    def _carry_out(self) -> None:
        """Process-level faults at the newest tick: SIGKILL robots the schedule takes down, spawn restarts.

        Judged by crash times, not by the state at the tick: a short crash may
        be over by the time the monitor looks (the team then waits at the
        restart step for the new process).
        """
        sc = self.desk.scenario
        k = max(self.last_step, 0)
        t = sc.time(k)
        # Nothing to kill or restart without crashes (the common case: the monitor runs this every poll).
        for i in range(1, sc.n_agents + 1) if sc.schedule.crashes else ():
            child = self.children.get(f"robot {i}")
            crashes = [c for c in sc.schedule.crashes if c.agent == i and c.at <= t]
            own = [c.at for c in crashes if c.at >= child.since] if child is not None else []
            if own and not child.killed:
                child.killed = True
                child.proc.kill()
                at = first_step(max(own), sc.dt)  # the crash's own step, as faults.jsonl has it
                late = f", seen at the tick of step {k}" if k != at else ""
                print(f"orchestrator: robot {i} crashed at step {at} (SIGKILL, pid {child.proc.pid}{late})",
                      file=sys.stderr, flush=True)
            if child is not None or self.opts.spawn != "local":
                continue  # a restart waits until the old process is gone; --spawn none starts none
            for c in crashes:
                if not np.isfinite(c.restart) or (i, c.at) in self._spawned_for:
                    continue
                join = first_step(c.restart, sc.dt)
                self._spawned_for.add((i, c.at))
                if join < sc.n_steps:
                    self._spawn_robot(i, join_step=join, warm=c.warm)
                    self.children[f"robot {i}"].since = c.restart
                    print(f"orchestrator: robot {i} restarts {'warm' if c.warm else 'cold'} at step {join} "
                          f"(pid {self.children[f'robot {i}'].proc.pid})", file=sys.stderr, flush=True)
                break
        # The scenario's own faults, and the ends of scheduled ones (scripts, chaos), go on the
        # record as the run reaches them.
        due = self.desk.due(k)
        if due:
            self._record(due)

    def _start(self) -> None:
        self._publish_schedule()
        if self.opts.clock == "sim":
            self._grant(PERMIT_WINDOW)
            self.t0 = time.time()
        else:
            self.t0 = time.time() + 0.5
        params: dict[str, str | float] = {"clock": self.opts.clock}
        if self.opts.orphan_timeout is not None:  # processes with no parent follow it (bus.node.Node.orphan_limit)
            params["orphan_timeout"] = self.opts.orphan_timeout
        self.run_info["t0"] = self.t0  # the run's start, as every process's log names it
        start = wire.encode_control("start", t=self.t0, params=params)
        self._run_replies["start"] = start
        self.pub_ctl.put(start)

    def _want_done(self) -> set[str]:
        """Done tokens to wait for: the world and every robot up at the last step (built once per schedule
        version: the monitor asks at every poll)."""
        cached = self._done_keys
        if cached is not None and cached[0] == self.desk.version:
            return cached[1]
        down = self.desk.down_at(self.sc.n_steps)
        want = {keys.token_key(self.ns, "done", keys.WORLD_ROLE)} | {
            keys.token_key(self.ns, "done", keys.agent_role(i)) for i in range(1, self.sc.n_agents + 1)
            if i not in down}
        self._done_keys = (self.desk.version, want)
        return want

    def _monitor(self, ticks: zenoh.handlers.Handler[zenoh.Sample], done: TokenWatch) -> list[dict[str, Any]]:
        """Watch the run to its last step; returns what was missing at the end (empty: nothing).

        The run ends when the world and every robot up at the last step are
        done, or :data:`END_GRACE_S` after the world is done without some
        robots (the run completes, degraded: :meth:`_degraded`). No tick for
        ``stall_timeout`` is said once, naming whom the orchestrator has lost
        sight of (a partition holds a lockstep team; the world's clock may be
        cut off in real time); the run fails only once no tick has come for
        the orphan timeout (:func:`bus.node.orphan_timeout`).
        """
        sc = self.sc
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
                self.check_children()
                next_children = now + 0.05
            step = None
            sample = ticks.try_recv()
            if sample is not None:
                try:
                    step = wire.decode(sample.payload.to_bytes(), kind="tick")["step"]
                except wire.MessageError:
                    step = None
            elif (self.opts.clock == "sim" and now - last_change > HOLD_QUERY_S and now >= next_world_query
                    and self.alive_watch is not None and keys.token_key(self.ns, "alive", keys.WORLD_ROLE)
                    in self.alive_watch):
                # Ticks put while the orchestrator was cut off are lost: without the newest the
                # team would wait for a permit the orchestrator sees no reason to grant.
                next_world_query = now + HOLD_QUERY_S
                step = self._world_tick()
            if step is not None and step > self.last_step:
                if self.progress is not None:
                    self.progress(step - max(self.last_step, 0), sc.n_steps)
                if held:
                    print(f"orchestrator: the run goes on at step {step} after {now - last_change:.1f} s "
                          "without a tick", file=sys.stderr, flush=True)
                    held = False
                self.last_step, last_change = step, now
                self._tick_walls.append((time.time(), step))
            if self.opts.clock == "sim" and self.permit - max(self.last_step, 0) < PERMIT_LOW:
                self._grant(max(self.last_step, 0) + PERMIT_WINDOW)
            self._serve_panel()
            self._carry_out()
            if self._fdi_sub is not None:
                self._take_fdi()
            self._report_presence()
            if self.opts.clock == "real":
                self._watch_overload()
            missing = done.wait_for(self._want_done(), poll)
            if not missing:
                return []
            if world_done not in missing:  # the world ran its last step: the run is over
                ended = now if ended is None else ended
                if now - ended > END_GRACE_S:
                    return self._degraded(missing)
            quiet = time.monotonic() - last_change
            if quiet > self.opts.stall_timeout and not held:
                held = True
                print(f"orchestrator: no tick for {quiet:.0f} s at step {self.last_step}; {self._absent_text()}",
                      file=sys.stderr, flush=True)
            limit = orphan_timeout(sc, self.last_step, self.opts.orphan_timeout)
            if quiet > limit:
                raise RunError(self._stall_message(quiet, limit))

    def _watch_overload(self) -> None:
        """Real time: every :data:`OVERLOAD_POLL_S`, the robots' and the world's status, without waiting in the
        loop; one warning line the first time any of them missed more than ``bus.overload.SHARE`` of its
        periods over its last window (they each log one line of their own too)."""
        now = time.monotonic()
        if self._status_round is not None or now - self._status_at >= OVERLOAD_POLL_S:
            self._poll_robot_status()
        if self._world_round is None and now - self._world_at >= OVERLOAD_POLL_S:
            self._world_round = Round(self.session, keys.world_status_key(self.ns), timeout=STATUS_QUERY_S, depth=4)
        elif (rnd := self._world_round) is not None:
            for answer in rnd.take():
                self._world_live = _reply_data(answer) or self._world_live
            if rnd.done:
                self._world_round, self._world_at = None, rnd.started
        if self._overload_said:
            return
        shares = {f"robot {rid}": st["overload"]["window_share"] for rid, st in self.robot_status.items()
                  if isinstance(st.get("overload"), dict)}
        if isinstance(self._world_live, dict) and isinstance(self._world_live.get("overload"), dict):
            shares["world"] = self._world_live["overload"].get("window_share", 0.0)
        over = {label: v for label, v in shares.items() if isinstance(v, float) and v > OVERLOAD_FLAG_SHARE}
        if over:
            self._overload_said = True
            ordered = sorted(over.items(), key=lambda kv: label_order(kv[0]))
            print(f"orchestrator: warning: the machine does not keep up at step {max(self.last_step, 0)}: "
                  + ", ".join(f"{label} missed {100 * v:.0f} %" for label, v in ordered)
                  + f" of its periods over the last 2 s ({_machine_load()}); the results measure the machine, "
                  "not only the team (README, \"When the machine cannot keep up\")", file=sys.stderr, flush=True)

    def _judge_overload(self, status: dict[str, Any]) -> None:
        """Real time, at the end: ``overloaded`` from every process's final counts, said once more if so."""
        if self.opts.clock != "real":
            return
        docs: dict[str, Any] = {f"robot {rid}": st.get("overload") for rid, st in status.items()}
        docs["world"] = (self.world_status or {}).get("overload")
        self.overloaded = overload_entry({k: v for k, v in docs.items() if isinstance(v, dict)})
        if self.overloaded is not None:
            w = self.overloaded["worst"]
            print(f"orchestrator: warning: overloaded run: {100 * self.overloaded['missed_share']:.1f} % of all "
                  f"periods missed, worst {w['process']} ({100 * w['window_share']:.0f} % over 2 s; "
                  f"{', '.join(self.overloaded['processes'])} past 5 %; {_machine_load()}): "
                  "summary.json says so and the figures are titled so; run it in lockstep (--clock sim), with a "
                  "larger dt, fewer robots, --links neighbours or on more cores", file=sys.stderr, flush=True)

    def _world_tick(self) -> int | None:
        """The newest step the world has put (one before the step its status says it is at), if it answers."""
        for answer in ask(self.session, keys.world_status_key(self.ns), timeout=0.5):
            if (msg := decoded(answer, "reply")) is None:
                continue
            step = msg.get("step")
            if isinstance(step, int) and not isinstance(step, bool):
                return step - 1
        return None

    def _report_presence(self) -> None:
        """Say whom the orchestrator lost sight of (their alive token went) and who is back."""
        if self.presence is None:
            return
        k = max(self.last_step, 0)
        gone, back = self.presence.update(k)
        if gone:
            print(f"orchestrator: no sign of {', '.join(gone)} since step {k} (t = {self.sc.time(k):g} s)",
                  file=sys.stderr, flush=True)
        for label, went, away in back:
            print(f"orchestrator: {label} back at step {k} after {away:.1f} s (gone since step {went})",
                  file=sys.stderr, flush=True)

    def _absent_text(self) -> str:
        """Whom the orchestrator has no sign of now, and since when, for a log line."""
        absent = self.presence.absent() if self.presence is not None else {}
        if not absent:
            return "every process is there (some may be cut off from each other)"
        return "no sign of " + ", ".join(f"{label} since step {step} ({away:.0f} s)"
                                         for label, (step, away) in absent.items())

    def _stall_message(self, quiet: float, limit: float) -> str:
        absent = self.presence.absent() if self.presence is not None else {}
        where = f"see the logs in {self.out / 'logs'}"
        if keys.role_label(keys.WORLD_ROLE) in absent:
            step, away = absent[keys.role_label(keys.WORLD_ROLE)]
            return (f"the world is gone: no tick since step {self.last_step}, no sign of the world since step "
                    f"{step} ({away:.0f} s; the orphan timeout is {limit:.0f} s); {where}")
        return (f"the run stalled at step {self.last_step}: no tick for {quiet:.0f} s (the orphan timeout) "
                f"although the world is there; {self._absent_text()}; {where}")

    def _degraded(self, missing: set[str]) -> list[dict[str, Any]]:
        """The run reached its last step without some robots' done tokens: name them and since when."""
        absent = self.presence.absent() if self.presence is not None else {}
        out = []
        for role in sorted((keys.role_of_token(self.ns, k) for k in missing), key=keys.role_order):
            label = keys.role_label(role)
            if label in absent:
                step, away = absent[label]
                out.append({"process": label, "since_step": step, "since_t": self.sc.time(step),
                            "reason": f"no sign of it since step {step} (t = {self.sc.time(step):g} s)"})
            else:
                out.append({"process": label, "since_step": None, "since_t": None,
                            "reason": "there, but not done by the end"})
        print(f"orchestrator: the run reached its last step (step {self.sc.n_steps}) without "
              + "; ".join(f"{d['process']} ({d['reason']})" for d in out)
              + ": it completes degraded, with what was recorded", file=sys.stderr, flush=True)
        return out

    def _query_status(self, session: zenoh.Session, timeout: float = 3.0) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for answer in ask(session, keys.status_pattern(self.ns), target=zenoh.QueryTarget.ALL, timeout=timeout):
            out.update(self._status_of(answer))
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))

    def _status_of(self, answer: zenoh.Sample) -> dict[str, Any]:
        """``{"<id>": status}`` of one robot's status answer ({} for a malformed one)."""
        if (msg := decoded(answer, "status", n_agents=self.sc.n_agents)) is None:
            return {}
        msg.pop("v"), msg.pop("kind")
        return {str(msg["id"]): msg}


def _a_child_ended() -> bool:
    """Whether any child process of ours has ended and not been reaped (``waitid`` with ``WNOWAIT``: the
    child stays for its ``Popen.poll``)."""
    try:
        return os.waitid(os.P_ALL, 0, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return False  # no child at all
    except OSError:
        return True  # cannot tell: poll them all


def _reply_data(answer: zenoh.Sample) -> dict[str, Any] | None:
    """The ``data`` of a well-formed reply (the world's status), else None."""
    msg = decoded(answer, "reply")
    data = msg.get("data") if msg is not None else None
    return data if isinstance(data, dict) else None


def _machine_load() -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"load average {load:.1f} on {os.cpu_count()} cores"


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


def _end_reason(exc: BaseException | None) -> str:
    """The ``stop`` command's reason: ``completed``, ``interrupted`` or ``failed: <the error's first line>``."""
    if exc is None:
        return "completed"
    if isinstance(exc, RunError):
        return "failed: " + (str(exc).splitlines() or [""])[0][:300]
    return "interrupted"


def describe_partial(orch: Orchestrator) -> str:
    """One line on what an interrupted or failed run left in its directory."""
    o, sc, out = orch.outcome, orch.sc, orch.out
    if o.summary is None:
        return f"no results written ({o.note})" if o.note else "no results written"
    what = "trace.npz, summary.json" + (" and figures" if orch.opts.figures else "")
    partial = o.summary.get("partial")
    if not isinstance(partial, dict):  # stopped after the last step, e.g. while it wrote its Foxglove export
        return f"every one of its {sc.n_steps} steps was done: {what} in {out}"
    return f"reached step {o.last_step} of {sc.n_steps} (t = {partial['t']:g} s): partial {what} in {out}"
