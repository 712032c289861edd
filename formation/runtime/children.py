"""The run's child processes: spawn the world and the robots, check on them, supervise, carry out crashes, stop.

Floor 5 (the application), :mod:`formation.runtime`.

Every child is a separate OS process (``subprocess``, never ``fork``: a forked Zenoh session hangs) in a
session of its own, writing its log under ``DIR/logs``.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bus import keys
from bus.net import MESH_MAX_ROBOTS, NetOptions, listen_port, local_endpoint
from bus.records import RECORDS_DIR
from formation.faults.desk import Event, Refused
from formation.runtime.state import RunError, RunState
from topology.schedule import first_step

__all__ = ["Child", "Children", "a_child_ended", "mesh_failure", "spawn", "spawn_order", "stop_children"]

LOG_TAIL_LINES = 25
STOP_GRACE_S = 5.0
#: Start-up: at most this many children per core are starting at once (spawned, their session not yet open);
#: the next are spawned as those get there (:meth:`Children.spawn_next`). 101 interpreters launched at once on
#: 2 cores share them evenly, so none had imported enough to come alive 30 s after the launch; in waves the
#: first are alive within a second or two and the start-up timeout counts progress from there. Measured on
#: 2 cores beside other load (``docs/performance.md``, 2026-12-24), N = 100, launch to all ready: 12-15 s at
#: once (first alive after 6-8 s), 20-21 s with 2 per core, 12-16 s with 4 (first alive after 1.0-1.3 s).
STARTING_PER_CORE = 4
#: A child starting for longer than this no longer holds the next back [s] (one stuck in its imports).
STARTING_HOLD_S = 10.0
#: Real time: a robot that died on its own is down this long before its restart [s]
#: (about what a new robot process takes to start and join on a busy 2-core machine).
REAL_TIME_RESTART_S = 1.5


def spawn_order(n_agents: int, links: Iterable[tuple[int, int]]) -> list[int]:
    """The order robots ``1..n_agents`` are spawned in at start-up: breadth first over ``links`` (every link the
    schedule ever has, either way) from robot 1, neighbours in increasing id; a robot no link reaches starts the
    next search, the lowest first.

    A robot waits for its neighbours' alive tokens with a timeout counted from the last of them that came
    (:meth:`bus.node.Node.handshake`), so its neighbours must not come one wave after another: in id order, a
    ring's robot 1 (first wave) waited for robot N (last wave), and at N = 120 on a slow 2-core VM it gave up
    30 s after robot 2 came, while the team was still starting. Breadth first, a robot's neighbours are spawned
    within a few places of each other on a ring or a chain (1, 2, N, 3, N - 1, ...)."""
    near: dict[int, set[int]] = {i: set() for i in range(1, n_agents + 1)}
    for a, b in links:
        near[a].add(b)
        near[b].add(a)
    order: list[int] = []
    seen: set[int] = set()
    for root in range(1, n_agents + 1):
        if root in seen:
            continue
        seen.add(root)
        queue = deque([root])
        while queue:
            i = queue.popleft()
            order.append(i)
            for j in sorted(near[i] - seen):
                seen.add(j)
                queue.append(j)
    return order


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    killed: bool = False  # SIGKILLed by the orchestrator (a crash of the schedule): not a failure
    since: float = 0.0  # [s] the restart it was spawned for (0: the start); crashes before it are not its own
    spawned: float = field(default_factory=time.monotonic)  # when (monotonic): start-up waves

    def starting(self) -> bool:
        """Whether it is still in its interpreter's start-up: alive, one thread (its Zenoh session, which
        starts Zenoh's threads, not yet open), for less than :data:`STARTING_HOLD_S`."""
        if self.proc.poll() is not None or time.monotonic() - self.spawned > STARTING_HOLD_S:
            return False
        try:
            return len(os.listdir(f"/proc/{self.proc.pid}/task")) <= 1
        except OSError:
            return False  # no /proc (not Linux) or gone: do not hold the others back

    def tail(self, lines: int = LOG_TAIL_LINES) -> str:
        try:
            text = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(text[-lines:]) if text else "(log empty)"


#: A node's start-up error when peers' alive tokens never came (:meth:`bus.node.Node._wait_alive`).
_NO_SIGN = re.compile(r": error: no sign of (?P<names>.+?) after [0-9.]+ s")
_ROLE_LABEL = re.compile(r"robot (\d+)|world|orchestrator")


def _roles(names: str) -> list[str]:
    """``"world, robot 2"`` -> their roles."""
    out = []
    for m in _ROLE_LABEL.finditer(names):
        out.append(keys.agent_role(int(m.group(1))) if m.group(1) else
                   keys.WORLD_ROLE if m.group(0) == "world" else keys.ORCHESTRATOR_ROLE)
    return out


def mesh_failure(run: RunState, child: Child, seen: set[str] | None = None) -> str | None:
    """The cause, in one line, when ``child`` gave up at start-up in a ``mesh`` run because peers' alive tokens
    never reached it although the orchestrator sees them (alive, so not missing: the link between the two is).
    None for any other failure. ``seen``: the alive-token keys the orchestrator sees (None: ask its session)."""
    if run.opts.links != "mesh" or run.t0 is not None:
        return None
    found = _NO_SIGN.search(child.tail())
    if found is None:
        return None
    missing = _roles(found.group("names"))
    want = {keys.token_key(run.ns, "alive", r) for r in missing}
    if seen is None:
        seen = {keys.token_key(run.ns, "alive", keys.ORCHESTRATOR_ROLE)}  # its own
        if run.session is not None:
            try:
                for reply in run.session.liveliness().get(keys.token_pattern(run.ns, "alive"), timeout=1.0):
                    if reply.ok is not None:
                        seen.add(str(reply.ok.key_expr))
            except zenoh.ZError:
                return None
    there = [r for r in missing if keys.token_key(run.ns, "alive", r) in seen]
    if not want or len(there) < len(want):
        return None  # some never came alive at all: not a lost link
    n = run.sc.n_agents
    return (f"{child.name} never saw {', '.join(keys.role_label(r) for r in there)}, which the orchestrator sees: "
            f"with --links mesh all {n + 2} processes link pairwise, and on {os.cpu_count() or 1} cores links "
            f"were lost while {n + 1} processes started (their keep-alives came later than the lease) and gossip "
            f"did not dial them again in time. Run with --links neighbours (the default, --links auto, picks it above "
            f"{MESH_MAX_ROBOTS} robots)")


def spawn(name: str, args: list[str], log: Path) -> Child:
    # A robot's or the world's arrays are N x n: BLAS threads would only add
    # threads to start and wake in each of N + 1 processes.
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    with open(log, "wb") as fh:
        proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True)
    return Child(name, proc, log)


def stop_children(children: list[Child], grace: float = STOP_GRACE_S) -> None:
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


def a_child_ended() -> bool:
    """Whether any child process of ours has ended and not been reaped (``waitid`` with ``WNOWAIT``: the
    child stays for its ``Popen.poll``)."""
    try:
        return os.waitid(os.P_ALL, 0, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return False  # no child at all
    except OSError:
        return True  # cannot tell: poll them all


class Children:
    """The world's and the robots' processes of one run, and the supervisor's count of who died.

    ``publish`` puts a change of the fault desk on the schedule and the faults log (the fault bridge): the
    supervisor's restart is a fault like any other.
    """

    def __init__(self, run: RunState, publish: Callable[[list[Event]], None]) -> None:
        self.run = run
        self.publish = publish
        self.children: dict[str, Child] = {}  # by name: "world", "robot 1", ...
        self.gone: list[Child] = []  # processes that ended during the run (crashed, killed)
        self.restarts: dict[int, int] = {}
        self.deaths: list[dict[str, Any]] = []  # robots that died on their own
        self.spawned_for: set[tuple[int, float]] = set()  # (robot, restart time) already spawned
        self.nets: dict[str, NetOptions] = {}
        self.pending: deque[int] = deque()  # start-up: robots not spawned yet (:meth:`spawn_next`)
        self.wave = STARTING_PER_CORE * max(os.cpu_count() or 1, 1)
        self._starting: list[Child] = []  # start-up: the children of the last wave that may still be starting

    def child_args(self) -> list[str]:
        run, opts = self.run, self.run.opts
        args = [run.spec, "--clock", opts.clock, "--step-timeout", str(opts.step_timeout),
                "--startup-timeout", str(opts.startup_timeout), "--parent-pid", str(os.getpid()),
                "--record-dir", str(run.out / RECORDS_DIR)]
        if opts.robot is not None:
            args += ["--robot", opts.robot]
        return args

    def child_nets(self, endpoint: str) -> dict[str, NetOptions]:
        """Each child's network options: ``"world"`` and ``"1"`` .. ``"N"``.

        ``mesh``: every child connects to the orchestrator's endpoint and gossip
        links all peers pairwise. ``neighbours``: every child listens on its own
        port and connects to the orchestrator, the world and the neighbours it
        ever has in the schedule (the lower id dials), with gossip off, so a
        process keeps N_i + 2 links instead of N + 1.
        """
        net, sc = self.run.net, self.run.sc
        extra = tuple(net.connect)
        if self.run.opts.links == "mesh":
            child = net.for_child([endpoint, *extra])
            return {"world": child, **{str(i): child for i in range(1, sc.n_agents + 1)}}
        n = sc.n_agents
        taken: set[int] = set()  # every child gets its own port (random draws repeat: see listen_port)
        tail = endpoint.rsplit(":", 1)[-1]
        if tail.isdigit():
            taken.add(int(tail))
        ports = {}
        for name in ["world", *map(str, range(1, n + 1))]:
            port = listen_port(taken)
            taken.add(port)
            ports[name] = local_endpoint(port, net.scheme)
        peers: dict[int, set[int]] = {i: set() for i in range(1, n + 1)}
        for _, g in sc.schedule.graphs():
            for a, b in g.links():
                peers[min(a, b)].add(max(a, b))
        nets = {"world": replace(net, listen=(ports["world"],), connect=(endpoint, *extra), gossip=False)}
        for i in range(1, n + 1):
            dial = (endpoint, ports["world"], *(ports[str(j)] for j in sorted(peers[i])), *extra)
            nets[str(i)] = replace(net, listen=(ports[str(i)],), connect=dial, gossip=False)
        return nets

    def spawn_robot(self, i: int, *, join_step: int | None = None, warm: bool = True) -> None:
        # `python -m agents` is `formation agent` without the rest of the CLI's imports
        # (the world's pymunk, the panel): N processes start faster.
        base = [sys.executable, "-m", "agents"]
        extra = ["--id", str(i)]
        if self.run.opts.max_age is not None:
            extra += ["--max-age", str(self.run.opts.max_age)]
        logs = self.run.out / "logs"
        log = logs / f"agent_{i}.log"
        if join_step is not None:
            extra += ["--join-step", str(join_step)] + ([] if warm else ["--cold"])
            n = sum(1 for c in self.gone if c.name == f"robot {i}")  # the processes of robot i before this one
            log = logs / f"agent_{i}.restart{n}.log"
        self.children[f"robot {i}"] = spawn(
            f"robot {i}", base + [*self.child_args(), *extra, *self.nets[str(i)].to_args()], log)

    def spawn_all(self, endpoint: str) -> None:
        logs = self.run.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        self.nets = self.child_nets(endpoint)
        self.children["world"] = spawn(
            "world", [sys.executable, "-m", "world", *self.child_args(), *self.nets["world"].to_args()],
            logs / "world.log")
        sc = self.run.sc
        self.pending = deque(spawn_order(sc.n_agents, (link for _, g in sc.schedule.graphs() for link in g.links())))
        self._starting = [self.children["world"]]
        self.spawn_next()

    def spawn_next(self) -> None:
        """Start-up: spawn robots until :attr:`wave` children are starting at once (:meth:`Child.starting`),
        the world first; :meth:`check` calls it until every robot is spawned. A child that is no longer
        starting stays so (Zenoh's threads live as long as its session): only the last wave is read."""
        if not self.pending:
            return
        self._starting = [c for c in self._starting if c.starting()]
        while self.pending and len(self._starting) < self.wave:
            i = self.pending.popleft()
            self.spawn_robot(i)
            self._starting.append(self.children[f"robot {i}"])

    def check(self) -> None:
        """A child that ended: expected (killed by a crash), supervised (restarted), or the run fails; at
        start-up, the next robots (:meth:`spawn_next`)."""
        self.spawn_next()
        if not a_child_ended():
            return  # one syscall instead of a poll of each of N + 1 children (4 ms at N = 100, 20 times a second)
        opts = self.run.opts
        for name, c in list(self.children.items()):
            rc = c.proc.poll()
            if rc is None or self.run.stopping:
                continue
            del self.children[name]
            self.gone.append(c)
            if c.killed:
                continue
            robot = int(name.split()[1]) if name.startswith("robot ") else None
            if (robot is not None and opts.restart == "on-failure"
                    and self.restarts.get(robot, 0) < opts.max_restarts and self.supervise(robot, rc)):
                continue
            cause = mesh_failure(self.run, c) if rc != 0 else None
            raise RunError(("" if cause is None else cause + "\n")
                           + f"{c.name} (pid {c.proc.pid}) exited with code {rc} before the run "
                           f"ended; last lines of {c.log}:\n{c.tail()}")

    def supervise(self, i: int, rc: int) -> bool:
        """Robot i died on its own: down from the step it was noticed at, restarted warm."""
        run = self.run
        noticed = max(run.last_step, 0)
        if run.opts.clock == "sim":  # the team waits for the new process at the restart step
            restart = max(run.permit, noticed) + 1
        else:  # the new process joins when it is up: give it the time a process takes to start
            restart = noticed + math.ceil(REAL_TIME_RESTART_S / run.sc.dt)
        if restart >= run.sc.n_steps:
            return False
        try:
            applied = run.desk.request("crashed", {"robot": i, "at_step": noticed}, step=restart,
                                       source="supervisor")
        except Refused:
            return False
        self.restarts[i] = self.restarts.get(i, 0) + 1
        self.deaths.append({"robot": i, "exit_code": rc, "step": noticed, "restart_step": restart,
                            "wall": time.time()})
        print(f"supervisor: robot {i} exited with code {rc} at step {noticed}; restarting it warm at step "
              f"{restart} ({self.restarts[i]} of {run.opts.max_restarts})", file=sys.stderr, flush=True)
        self.publish(applied.events)
        return True

    def carry_out(self) -> None:
        """Process-level faults at the newest tick: SIGKILL robots the schedule takes down, spawn restarts.

        Judged by crash times, not by the state at the tick: a short crash may
        be over by the time the monitor looks (the team then waits at the
        restart step for the new process).
        """
        sc = self.run.desk.scenario
        k = max(self.run.last_step, 0)
        t = sc.time(k)
        # Nothing to kill or restart without crashes (the common case: the monitor runs this every poll).
        for i in range(1, sc.n_agents + 1) if sc.schedule.crashes else ():
            child = self.children.get(f"robot {i}")
            crashes = [c for c in sc.schedule.crashes if c.agent == i and c.at <= t]
            own = [c.at for c in crashes if c.at >= child.since] if child is not None else []
            if child is not None and own and not child.killed:
                child.killed = True
                child.proc.kill()
                at = first_step(max(own), sc.dt)  # the crash's own step, as faults.jsonl has it
                late = f", seen at the tick of step {k}" if k != at else ""
                print(f"orchestrator: robot {i} crashed at step {at} (SIGKILL, pid {child.proc.pid}{late})",
                      file=sys.stderr, flush=True)
            if child is not None or self.run.opts.spawn != "local":
                continue  # a restart waits until the old process is gone; --spawn none starts none
            for c in crashes:
                if not np.isfinite(c.restart) or (i, c.at) in self.spawned_for:
                    continue
                join = first_step(c.restart, sc.dt)
                self.spawned_for.add((i, c.at))
                if join < sc.n_steps:
                    self.spawn_robot(i, join_step=join, warm=c.warm)
                    self.children[f"robot {i}"].since = c.restart
                    print(f"orchestrator: robot {i} restarts {'warm' if c.warm else 'cold'} at step {join} "
                          f"(pid {self.children[f'robot {i}'].proc.pid})", file=sys.stderr, flush=True)
                break
