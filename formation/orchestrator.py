"""``formation run``: spawn the world and N robot processes, record the run, write its results.

Floor 5 (the application): the one module of ``formation/`` that opens a Zenoh session.

Every child is a separate OS process (``subprocess``, never ``fork``: a forked
Zenoh session hangs) with its own Zenoh session, connected to the
orchestrator's listening endpoint; gossip scouting then links the peers
pairwise. The orchestrator records every message on ``<ns>/**`` to
``DIR/recording.mcap`` as it goes, publishes the link state on
``<ns>/topology`` (the scenario's switches and link faults), starts the run
with ``<ns>/control``, and afterwards rebuilds ``trace.npz`` and
``summary.json`` from the recording alone.

Before it spawns anything it writes ``DIR/scenario.toml`` and a first
``DIR/run.json`` (``state: running``). A child that exits before it is told to
stop fails the run: its name, exit code and the tail of its log are reported,
the others are stopped. Ctrl-C / SIGTERM stops every child (SIGTERM, then
SIGKILL after a grace period) and closes the recording. Either way the
results are then rebuilt from what the recording holds, up to the step the run
reached (:func:`formation.results.write_results`); after a SIGKILL of the
orchestrator itself ``formation plot DIR`` does the same. Children also watch
their parent's pid, so even a SIGKILLed orchestrator leaves no orphan.
"""

from __future__ import annotations

import datetime
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import zenoh

from bus import keys, wire
from bus.liveliness import TokenWatch
from bus.net import NetOptions, listen_port, local_endpoint, open_session
from bus.recording import Recorder, ZenohRecorder
from experiment.scenario import BUILTIN, load
from formation import results
from formation.results import OutDirError

__all__ = ["Orchestrator", "Outcome", "RunError", "RunOptions", "describe_partial", "role_names", "run"]

LOG_TAIL_LINES = 25
STOP_GRACE_S = 5.0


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
    stall_timeout: float = 30.0  # lockstep: no new tick for this long fails the run [s]
    links: Literal["mesh", "neighbours"] = "mesh"


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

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
    env = dict(os.environ, PYTHONUNBUFFERED="1")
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
        self.sc, self.out, self.opts, self.net = sc, Path(out), opts, net
        self.spec = scenario_spec if scenario_spec in BUILTIN else str(Path(scenario_spec).resolve())
        self.ns = net.namespace
        self.progress = progress
        self.children: list[Child] = []
        self.stopping = False
        self.last_step = -1
        self.run_info: dict[str, Any] = {}
        self.outcome: Outcome | None = None

    # ------------------------------------------------------------------ children
    def _child_args(self) -> list[str]:
        args = [self.spec, "--clock", self.opts.clock, "--step-timeout", str(self.opts.step_timeout),
                "--startup-timeout", str(self.opts.startup_timeout), "--parent-pid", str(os.getpid())]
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
        ports = {name: local_endpoint(listen_port()) for name in ["world", *map(str, range(1, n + 1))]}
        peers: dict[int, set[int]] = {i: set() for i in range(1, n + 1)}
        for _, g in self.sc.schedule.graphs():
            for a, b in g.links():
                peers[min(a, b)].add(max(a, b))
        nets = {"world": replace(self.net, listen=(ports["world"],), connect=(endpoint, *extra), gossip=False)}
        for i in range(1, n + 1):
            dial = (endpoint, ports["world"], *(ports[str(j)] for j in sorted(peers[i])), *extra)
            nets[str(i)] = replace(self.net, listen=(ports[str(i)],), connect=dial, gossip=False)
        return nets

    def spawn_all(self, endpoint: str) -> None:
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        base = [sys.executable, "-m", "formation"]
        common = self._child_args()
        nets = self.child_nets(endpoint)
        self.children.append(_spawn("world", base + ["world", *common, *nets["world"].to_args()],
                                    logs / "world.log"))
        for i in range(1, self.sc.n_agents + 1):
            extra = ["--id", str(i)]
            if self.opts.max_age is not None:
                extra += ["--max-age", str(self.opts.max_age)]
            self.children.append(_spawn(f"robot {i}", base + ["agent", *common, *extra, *nets[str(i)].to_args()],
                                        logs / f"agent_{i}.log"))

    def check_children(self) -> None:
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and not self.stopping:
                raise RunError(f"{c.name} (pid {c.proc.pid}) exited with code {rc} before the run "
                               f"ended; last lines of {c.log}:\n{c.tail()}")

    def _roles(self) -> list[str]:
        return [keys.WORLD_ROLE, *(keys.agent_role(i) for i in range(1, self.sc.n_agents + 1))]

    def _wait_tokens(self, watch: TokenWatch, state: str, what: str, timeout: float) -> None:
        want = {keys.token_key(self.ns, state, role) for role in self._roles()}
        deadline = time.monotonic() + timeout
        while True:
            missing = watch.wait_for(want, 0.2)
            if not missing:
                return
            self.check_children()
            if time.monotonic() > deadline:
                raise RunError(f"{role_names(self.ns, missing)} did not {what} within {timeout:g} s "
                               f"(see the logs in {self.out / 'logs'})")

    # ------------------------------------------------------------------ run
    def _begin(self) -> None:
        """The directory, ``scenario.toml`` and a first ``run.json``, before anything is spawned."""
        results.prepare_out_dir(self.out)
        results.write_scenario(self.out, self.sc)
        self.run_info = {
            "state": "running", "scenario": self.sc.name, "clock": self.opts.clock, "robot": self.sc.world.robot,
            "namespace": self.ns, "links": self.opts.links, "n_agents": self.sc.n_agents,
            "n_steps": self.sc.n_steps, "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "command": sys.argv, "orchestrator_pid": os.getpid(),
        }
        results.write_json(self.out / "run.json", self.run_info)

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
        try:
            status = self._run_processes()
        except BaseException as exc:
            state = "failed" if isinstance(exc, RunError) else "interrupted"
            self.outcome = self._salvage(state, time.perf_counter() - started, exc)
            raise
        wall = time.perf_counter() - started
        info = {**self.run_info, "state": "completed", "wall_time": round(wall, 3), "status": status}
        summ, _ = results.write_results(self.out, self.sc, self.ns, wall_time=wall, run_info=info,
                                        draw=self.opts.figures)
        self.outcome = Outcome("completed", summ, self.sc.n_steps)
        return summ

    def _salvage(self, state: Literal["interrupted", "failed"], wall: float, exc: BaseException) -> Outcome:
        """After a failure or an interrupt: results from what the recording holds, up to where the run got."""
        error = str(exc) if isinstance(exc, RunError) else None
        info = {**self.run_info, "state": state, "wall_time": round(wall, 3), "error": error}
        try:
            summ, stats = results.write_results(self.out, self.sc, self.ns, wall_time=wall, run_info=info,
                                                draw=self.opts.figures, partial=True)
        except OutDirError as why:  # nothing recorded yet
            results.write_json(self.out / "run.json", {**info, "last_step": -1})
            return Outcome(state, None, -1, error, str(why))
        except Exception as why:  # noqa: BLE001 - never mask the run's own error with this one
            results.write_json(self.out / "run.json", info)
            return Outcome(state, None, self.last_step, error,
                           f"rebuilding them failed: {type(why).__name__}: {why}")
        except KeyboardInterrupt:  # a second Ctrl-C: leave the recording for `formation plot`
            results.write_json(self.out / "run.json", info)
            return Outcome(state, None, self.last_step, error,
                           f"interrupted again; `formation plot {self.out}` rebuilds the results")
        return Outcome(state, summ, stats["last_step"], error)

    def _run_processes(self) -> dict[str, Any]:
        ns = self.ns
        listen = self.net.listen or (local_endpoint(listen_port()),)
        net = replace(self.net, listen=listen)  # --connect: the orchestrator dials it too, like its children
        try:
            session = open_session(net)
        except (ValueError, zenoh.ZError) as exc:
            raise RunError(f"cannot open the orchestrator's Zenoh session: {exc}") from exc
        recorder = Recorder(self.out / "recording.mcap")
        with session:
            zrec = ZenohRecorder(session, keys.all_key(ns), recorder)
            zrec.start()
            token = session.liveliness().declare_token(keys.token_key(ns, "alive", keys.ORCHESTRATOR_ROLE))
            pub_topo = session.declare_publisher(keys.topology_key(ns),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
            pub_ctl = session.declare_publisher(keys.control_key(ns),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
            # Progress needs only the newest tick: a native ring of one, polled by the
            # monitor, runs no Python per tick (the recorder has every one).
            tick_sub = session.declare_subscriber(keys.tick_key(ns), zenoh.handlers.RingChannel(1))
            alive = TokenWatch(session, keys.token_pattern(ns, "alive"))
            ready = TokenWatch(session, keys.token_pattern(ns, "ready"))
            done = TokenWatch(session, keys.token_pattern(ns, "done"))
            try:
                self.spawn_all(listen[0])
                self._wait_tokens(alive, "alive", "come alive", self.opts.startup_timeout)
                self._wait_tokens(ready, "ready", "get ready", self.opts.startup_timeout)
                self._start(pub_topo, pub_ctl)
                self._monitor(pub_topo, tick_sub.handler, done)
                status = self._query_status(session)
                results.write_json(self.out / "status.json", status)
            finally:
                self.stopping = True
                try:
                    pub_ctl.put(wire.encode_control("stop", reason="run ended"))
                except zenoh.ZError:
                    pass
                _stop_children(self.children)
                for w in (alive, ready, done):
                    w.close()
                tick_sub.undeclare()
                token.undeclare()
                zrec.stop()
        return status

    def _start(self, pub_topo: zenoh.Publisher, pub_ctl: zenoh.Publisher) -> None:
        sched = self.sc.schedule
        if self.opts.clock == "sim":
            # Lockstep: every scheduled link state up front; robots pick by t_k.
            self.pending: list[tuple[float, Any]] = []
            for t, st in zip(sched.change_times, (sched.state_at(t) for t in sched.change_times),
                             strict=True):
                pub_topo.put(wire.encode_topology(t=t, **wire.link_state_fields(st)))
            epochs = len(sched.change_times)
            self.t0 = time.time()
        else:
            first = sched.state_at(0.0)
            pub_topo.put(wire.encode_topology(t=0.0, **wire.link_state_fields(first)))
            self.pending = [(t, sched.state_at(t)) for t in sched.change_times[1:]]
            epochs = 1
            self.t0 = time.time() + 0.5
        pub_ctl.put(wire.encode_control("start", t=self.t0, params={"clock": self.opts.clock,
                                                                     "epochs": epochs}))

    def _monitor(self, pub_topo: zenoh.Publisher, ticks: zenoh.handlers.Handler[zenoh.Sample],
                 done: TokenWatch) -> None:
        sc, ns = self.sc, self.ns
        want_done = {keys.token_key(ns, "done", role) for role in self._roles()}
        last_change = time.monotonic()
        limit = self.opts.stall_timeout + (sc.duration if self.opts.clock == "real" else 0.0)
        while True:
            self.check_children()
            if self.pending and time.time() - self.t0 >= self.pending[0][0]:
                t, st = self.pending.pop(0)
                pub_topo.put(wire.encode_topology(t=t, **wire.link_state_fields(st)))
            sample = ticks.try_recv()
            if sample is not None:
                try:
                    step = wire.decode(sample.payload.to_bytes(), kind="tick")["step"]
                except wire.MessageError:
                    step = self.last_step
                if step > self.last_step:
                    if self.progress is not None:
                        self.progress(step - max(self.last_step, 0), sc.n_steps)
                    self.last_step, last_change = step, time.monotonic()
            if not done.wait_for(want_done, 0.05):
                return
            if time.monotonic() - last_change > limit:
                raise RunError(f"the run stalled at step {self.last_step} (no tick for {limit:g} s); "
                               "see the logs in " + str(self.out / "logs"))

    def _query_status(self, session: zenoh.Session) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for reply in session.get(keys.status_pattern(self.ns), target=zenoh.QueryTarget.ALL, timeout=3.0):
            if reply.ok is None:
                continue
            try:
                msg = wire.decode(reply.ok.payload.to_bytes(), kind="status", n_agents=self.sc.n_agents)
            except wire.MessageError:
                continue
            msg.pop("v"), msg.pop("kind")
            out[str(msg["id"])] = msg
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))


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


def describe_partial(orch: Orchestrator) -> str:
    """One line on what an interrupted or failed run left in its directory."""
    o, sc, out = orch.outcome, orch.sc, orch.out
    if o.summary is None:
        return f"no results written ({o.note})" if o.note else "no results written"
    t = o.summary["partial"]["t"]
    what = "trace.npz, summary.json" + (" and figures" if orch.opts.figures else "")
    return f"reached step {o.last_step} of {sc.n_steps} (t = {t:g} s): partial {what} in {out}"
