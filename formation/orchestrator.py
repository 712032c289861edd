"""``formation run``: spawn the world and N robot processes, record the run, write its results.

Every child is a separate OS process (``subprocess``, never ``fork``: a forked
Zenoh session hangs) with its own Zenoh session, connected to the
orchestrator's listening endpoint; gossip scouting then links the peers
pairwise. The orchestrator records every message on ``<ns>/**`` to
``DIR/recording.mcap`` as it goes, publishes the link state on
``<ns>/topology`` (the scenario's switches and link faults), starts the run
with ``<ns>/control``, and afterwards rebuilds ``trace.npz`` and
``summary.json`` from the recording alone.

A child that exits before it is told to stop fails the run: its name, exit code
and the tail of its log are reported, the others are stopped. Ctrl-C / SIGTERM
stops every child (SIGTERM, then SIGKILL after a grace period) and closes the
recording. Children also watch their parent's pid, so even a SIGKILLed
orchestrator leaves no orphan.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import zenoh

from bus import keys, wire
from bus.keys import ORCHESTRATOR_ROLE, WORLD_ROLE, agent_role, token_key
from bus.liveliness import TokenWatch
from bus.net import NetOptions, listen_port, local_endpoint, open_session
from bus.recording import Recorder, ZenohRecorder
from bus.wire import link_state_fields
from experiment.scenario import BUILTIN, load

LOG_TAIL_LINES = 25
STOP_GRACE_S = 5.0


class RunError(RuntimeError):
    """The run failed: a child crashed, did not come up, or the run stalled."""


@dataclass(frozen=True)
class RunOptions:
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


def _names(keys_: set[str], ns: str) -> str:
    out = []
    for k in sorted(keys_, key=lambda s: (len(s), s)):
        role = k.split("/", 2)[-1] if k.startswith(ns + "/") else k
        role = role.split("/", 1)[1] if "/" in role else role
        out.append(role.replace("agent/", "robot "))
    return ", ".join(out)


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

    def _wait_tokens(self, watch: TokenWatch, role_prefix: str, what: str, timeout: float) -> None:
        want = {f"{self.ns}/{role_prefix}/{WORLD_ROLE}"} | {
            f"{self.ns}/{role_prefix}/{agent_role(i)}" for i in range(1, self.sc.n_agents + 1)}
        deadline = time.monotonic() + timeout
        while True:
            missing = watch.wait_for(want, 0.2)
            if not missing:
                return
            self.check_children()
            if time.monotonic() > deadline:
                raise RunError(f"{_names(missing, self.ns)} did not {what} within {timeout:g} s")

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        ns = self.ns
        self.out.mkdir(parents=True, exist_ok=True)
        for stale in ("summary.json", "trace.npz", "status.json"):
            (self.out / stale).unlink(missing_ok=True)
        listen = self.net.listen or (local_endpoint(listen_port()),)
        net = replace(self.net, listen=listen)  # --connect: the orchestrator dials it too, like its children
        started = time.perf_counter()
        recorder = Recorder(self.out / "recording.mcap")
        with open_session(net) as session:
            zrec = ZenohRecorder(session, keys.all_key(ns), recorder)
            zrec.start()
            token = session.liveliness().declare_token(token_key(ns, "alive", ORCHESTRATOR_ROLE))
            pub_topo = session.declare_publisher(keys.topology_key(ns),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
            pub_ctl = session.declare_publisher(keys.control_key(ns),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
            # Progress needs only the newest tick: a native ring of one, polled by the
            # monitor, runs no Python per tick (the recorder has every one).
            tick_sub = session.declare_subscriber(keys.tick_key(ns), zenoh.handlers.RingChannel(1))
            alive = TokenWatch(session, f"{ns}/alive/**")
            ready = TokenWatch(session, f"{ns}/ready/**")
            done = TokenWatch(session, f"{ns}/done/**")
            try:
                self.spawn_all(listen[0])
                self._wait_tokens(alive, "alive", "come alive", self.opts.startup_timeout)
                self._wait_tokens(ready, "ready", "get ready", self.opts.startup_timeout)
                self._start(pub_topo, pub_ctl)
                self._monitor(pub_topo, tick_sub.handler, done)
                status = self._query_status(session)
                (self.out / "status.json").write_text(json.dumps(status, indent=2) + "\n")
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
        wall = time.perf_counter() - started
        return self._results(wall, status)

    def _start(self, pub_topo: zenoh.Publisher, pub_ctl: zenoh.Publisher) -> None:
        sched = self.sc.schedule
        if self.opts.clock == "sim":
            # Lockstep: every scheduled link state up front; robots pick by t_k.
            self.pending: list[tuple[float, Any]] = []
            for t, st in zip(sched.change_times, (sched.state_at(t) for t in sched.change_times),
                             strict=True):
                pub_topo.put(wire.encode_topology(t=t, **link_state_fields(st)))
            epochs = len(sched.change_times)
            self.t0 = time.time()
        else:
            first = sched.state_at(0.0)
            pub_topo.put(wire.encode_topology(t=0.0, **link_state_fields(first)))
            self.pending = [(t, sched.state_at(t)) for t in sched.change_times[1:]]
            epochs = 1
            self.t0 = time.time() + 0.5
        pub_ctl.put(wire.encode_control("start", t=self.t0, params={"clock": self.opts.clock,
                                                                     "epochs": epochs}))

    def _monitor(self, pub_topo: zenoh.Publisher, ticks: zenoh.handlers.Handler[zenoh.Sample],
                 done: TokenWatch) -> None:
        sc, ns = self.sc, self.ns
        want_done = {token_key(ns, "done", WORLD_ROLE)} | {token_key(ns, "done", agent_role(i))
                                                   for i in range(1, sc.n_agents + 1)}
        last_step, last_change = -1, time.monotonic()
        limit = self.opts.stall_timeout + (sc.duration if self.opts.clock == "real" else 0.0)
        while True:
            self.check_children()
            if self.pending and time.time() - self.t0 >= self.pending[0][0]:
                t, st = self.pending.pop(0)
                pub_topo.put(wire.encode_topology(t=t, **link_state_fields(st)))
            sample = ticks.try_recv()
            if sample is not None:
                try:
                    step = wire.decode(sample.payload.to_bytes(), kind="tick")["step"]
                except wire.MessageError:
                    step = last_step
                if step > last_step:
                    if self.progress is not None:
                        self.progress(step - max(last_step, 0), sc.n_steps)
                    last_step, last_change = step, time.monotonic()
            if not done.wait_for(want_done, 0.05):
                return
            if time.monotonic() - last_change > limit:
                raise RunError(f"the run stalled at step {last_step} (no tick for {limit:g} s); "
                               "see the logs in " + str(self.out / "logs"))

    def _query_status(self, session: zenoh.Session) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for reply in session.get(f"{self.ns}/agent/*/status", target=zenoh.QueryTarget.ALL, timeout=3.0):
            if reply.ok is None:
                continue
            try:
                msg = wire.decode(reply.ok.payload.to_bytes(), kind="status", n_agents=self.sc.n_agents)
            except wire.MessageError:
                continue
            msg.pop("v"), msg.pop("kind")
            out[str(msg["id"])] = msg
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))

    def _results(self, wall: float, status: dict[str, Any]) -> dict[str, Any]:
        from formation import figures
        from formation.replay import trace_from_recording
        from formation.sim import scenario_summary

        trace, stats = trace_from_recording(self.out / "recording.mcap", self.sc, self.ns)
        trace.save(self.out / "trace.npz")
        summ = scenario_summary(self.sc, trace, wall)
        (self.out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n")
        run_info = {"clock": self.opts.clock, "robot": self.sc.world.robot, "recording": stats,
                    "status": status}
        (self.out / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
        if self.opts.figures:
            figures.draw_all(trace, self.out, self.sc.tolerance)
        return summ


def run(scenario_spec: str, out: Path, opts: RunOptions, net: NetOptions,
        progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the scenario as a distributed system; returns its summary (see :class:`Orchestrator`)."""
    def on_term(_signum: int, _frame: object) -> None:
        raise SystemExit(128 + signal.SIGTERM)

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        return Orchestrator(scenario_spec, out, opts, net, progress).run()
    finally:
        signal.signal(signal.SIGTERM, old)

