"""The world process: pymunk bodies, noisy poses, the lockstep clock.

Floor 4 (a process): the one module of ``world/`` that touches Zenoh, on the
lifecycle of :class:`bus.node.Node`. ``formation world [SCENARIO]``.

Publishes, for every robot i and step k, its measured position on
``<ns>/world/pose/<i>`` (true position plus the seeded noise of
:func:`world.sensing.measured_positions`, the very function the reference
simulator uses), the relative positions of the robots within the sensing
radius on ``<ns>/world/proximity/<i>``, the true state of all robots on
``<ns>/world/truth`` (for the recording) and a tick on ``<ns>/world/tick``.
Proximity is published only when the scenario's collision avoidance is on
(``[world] avoidance``), the one consumer of that sensor. It applies each
robot's command from ``<ns>/agent/<i>/cmd`` (actuator faults act here, on the
applied input only) and steps the physics.

``sim`` clock: step k starts once the orchestrator permits it; step k+1 once
every command of step k from the robots the schedule has up arrived, however
long that takes (a robot cut off by a partition holds the team; its command
is asked for again on its queryable, ``<ns>/agent/<i>/cmd?step=k``, and
counted as queried).
``real`` clock: the world ticks at the scenario's dt on the wall clock, with
``[world] substeps`` physics substeps per tick, and applies the newest command
of each robot; a robot whose newest command is older than ``cmd_timeout``
(default 3 dt) gets zero, its body stops (a motor watchdog, counted).

Either clock: the fault schedule in force decides the applied inputs
(actuator faults, and zero for a crashed robot). The world keeps its last
poses (and proximity readings) for a few steps and answers a robot that asks
for one (``<ns>/world/pose/<i>?step=k``: a restarted robot that joined late).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Literal

import click
import numpy as np
import zenoh

from bus import keys, security, wire
from bus.lockstep import hold_step
from bus.mailbox import Message, StepBuffer
from bus.net import NetOptions, install_sigterm_handler, zenoh_options
from bus.node import (
    HOLD_QUERY_S,
    Node,
    NodeOptions,
    child_options,
    load_child_scenario,
    may_raise_priority,
    raise_priority,
    resolve_scenario,
    run_node,
    tee_stderr,
)
from bus.process import drop_before, freeze_heap
from experiment.scenario import Scenario
from world.physics import World


@dataclass(frozen=True, kw_only=True)
class WorldOptions(NodeOptions):
    """Settings of the world process besides the scenario and the network.

    Parameters
    ----------
    cmd_timeout : float or None
        Real time: a robot whose newest command is older than this gets zero [s]; default 3 dt.
    """

    cmd_timeout: float | None = None


#: Steps of poses and proximity readings the world keeps for its queryables.
HISTORY_STEPS = 8
#: Real time: commands of one robot Zenoh keeps between two periods (the newest; one comes a period).
CMD_QUEUE = 16
#: Real time, spawned by an orchestrator on a machine that lets its processes raise their priority
#: (bus.process.may_raise_priority: root, CAP_SYS_NICE): the world's nice, above every robot's 0. The world keeps
#: the clock; without it the robots had to be niced to leave the world its share, which cost them their periods
#: (docs/performance.md, "the world above the robots").
WORLD_NICE = -10


class WorldNode(Node):
    """The world's Zenoh adapter around :class:`world.physics.World`."""

    def __init__(self, session: zenoh.Session, sc: Scenario, opts: WorldOptions, ns: str) -> None:
        super().__init__(session, sc, ns, opts, role=keys.WORLD_ROLE)
        self.sc, self.opts = sc, opts
        self.n = sc.n_agents
        self.world = World(sc.initial_positions, robot=sc.world.robot,
                           initial_headings=np.full(self.n, sc.world.initial_heading),
                           substeps=sc.world.substeps, collisions=sc.world.collisions, dim=sc.dim)
        self.queried = 0  # lockstep: commands asked for on a robot's queryable (lost to a partition)
        self.watchdog = 0  # real time: bodies stopped because their command went stale
        self._stale: set[int] = set()
        self.cmds = {i: StepBuffer(wire.MAX_STEP_AHEAD) for i in range(1, self.n + 1)}
        self.cmd_time: dict[int, float] = {}
        self.cmd_arrived_step: dict[int, int] = {}  # the world's step when each robot's newest command arrived
        # One subscriber per robot, so the key a command came on is known and
        # checked against the id inside it. In real time the loop takes the
        # commands once a period: they wait in Zenoh's queue, with no Python
        # thread woken per command (at N = 100, 2,000 a second that fought the
        # loop for the interpreter lock); lockstep waits for them in the mailbox.
        self._cmd_source = {i: f"cmd/{i}" for i in range(1, self.n + 1)}  # robot -> its mailbox source
        self._cmd_sender = {source: i for i, source in self._cmd_source.items()}
        for i in range(1, self.n + 1):
            self.subscribe(keys.cmd_key(ns, i), self._cmd_source[i], wire.CMD_MAX_BYTES, polled=opts.clock == "real",
                           depth=CMD_QUEUE)
        self.pub_pose = [self.publisher(keys.pose_key(ns, i)) for i in range(1, self.n + 1)]
        # The "laser" serves the robots' collision avoidance; with avoidance off
        # nobody reads it, and each message costs every step.
        self.proximity_on = sc.world.avoidance_on
        self.pub_prox = ([self.publisher(keys.proximity_key(ns, i)) for i in range(1, self.n + 1)]
                         if self.proximity_on else [])
        self.pub_truth = self.publisher(keys.truth_key(ns))
        self.pub_tick = self.publisher(keys.tick_key(ns))
        self.queryable(keys.world_status_key(ns), self._on_status_query)
        # step -> every robot's encoded message of that step (robot i's at i - 1), for the queryables: one entry
        # a step, not one per robot (N dict writes and N prunes a step)
        self.sent_pose: dict[int, list[bytes]] = {}
        self.sent_prox: dict[int, list[bytes]] = {}
        for i in range(1, self.n + 1):
            self.queryable(keys.pose_key(ns, i), self._replay_handler(keys.pose_key(ns, i), self.sent_pose, i - 1))
            if self.proximity_on:
                self.queryable(keys.proximity_key(ns, i),
                               self._replay_handler(keys.proximity_key(ns, i), self.sent_prox, i - 1))

    @staticmethod
    def _replay_handler(key: str, sent: dict[int, list[bytes]], index: int):  # noqa: ANN205
        def on_query(query: zenoh.Query) -> None:
            """``?step=k``: what was put at step k if it is still held; no parameter: the newest."""
            text = query.parameters.get("step")
            try:
                step = max(sent, default=None) if text is None else int(text)
            except (TypeError, ValueError):
                return
            payloads = sent.get(step) if step is not None else None
            if payloads is not None:
                query.reply(key, payloads[index])

        return on_query

    # ------------------------------------------------------------------ mail
    def peers(self) -> list[str]:
        return [*(keys.agent_role(i) for i in range(1, self.n + 1)), keys.ORCHESTRATOR_ROLE]

    def reason_prefix(self, source: str) -> str:
        return "" if source.startswith("cmd/") else f"{source}_"

    def on_message(self, m: Message) -> None:
        i = self._cmd_sender.get(m.source)
        if i is not None:
            self._on_cmd(i, m.payload)

    def _on_cmd(self, i: int, payload: bytes) -> None:
        try:
            msg = wire.decode_cmd(payload, sender=i, n_agents=self.n, dim=self.sc.dim)
        except wire.MessageError as exc:
            self.reject(exc.reason, self.describe_source(f"cmd/{i}"), exc)
            return
        if not self.cmds[i].put(msg["step"], np.asarray(msg["u"], dtype=np.float64), self.step):
            self.rejected["step_ahead"] += 1
            return
        self.cmd_time[i] = time.monotonic()
        self.cmd_arrived_step[i] = self.step

    # ------------------------------------------------------------------ publishing
    def publish(self, k: int) -> None:
        """Step k's poses (and proximity) for the robots, then truth and tick for the recorder.

        What the robots wait for goes first, encoded before the first put:
        puts in a burst share Zenoh's wake-ups of its sending thread.
        """
        sc, t = self.sc, self.sc.time(k)
        x = self.world.positions()
        y = sc.measured(x, k)
        theta = self.world.headings()
        out = list(zip(self.pub_pose, wire.encode_poses(k, t, y, theta), strict=True))
        if self.proximity_on:
            seen = self.world.proximity(sc.world.sensing_radius)
            out += [(self.pub_prox[i], wire.encode_proximity(i + 1, k, t, seen[i])) for i in range(self.n)]
        for pub, payload in out:
            pub.put(payload, more=True)  # the tick's record write (last) hands the tick's messages to the OS
        n = self.n
        self.sent_pose[k] = [payload for _, payload in out[:n]]
        drop_before(self.sent_pose, k - HISTORY_STEPS + 1)
        if self.proximity_on:
            self.sent_prox[k] = [payload for _, payload in out[n:]]
            drop_before(self.sent_prox, k - HISTORY_STEPS + 1)
        self.pub_truth.put(wire.encode_truth(k, t, x, theta), more=True)
        self.pub_tick.put(wire.encode_tick(k, t))

    # ------------------------------------------------------------------ loops
    def loop(self) -> None:
        freeze_heap()  # start-up's objects out of the collector's way (bus.process.freeze_heap)
        if self.options.clock == "sim":
            self.run_lockstep()
        else:
            self.run_realtime()

    def run_lockstep(self) -> None:
        K = self.sc.n_steps
        for k in range(K + 1):
            self.step = k
            self.wait_permit(k)
            self.publish(k)
            if k == K:
                break
            self._wait_commands(k)
            sc = self.sc  # the schedule in force, up to the permit
            state = sc.schedule.state_at(sc.time(k))
            u = np.zeros((self.n, sc.dim))
            for i in self.cmds:
                if i not in state.down:
                    u[i - 1] = self.cmds[i][k]
            self.world.step(self.sc.applied_inputs(u, sc.time(k)), sc.dt)

    def _wait_commands(self, k: int) -> None:
        """Lockstep: wait for the command of step k of every robot the schedule has up, however long it takes.

        A robot cut off (its alive token gone), restarting or slow is waited
        for, and its command asked for again on its queryable (a partition
        longer than the lease loses what was in flight); only the schedule
        (a crash, also one the supervisor records for a robot that died)
        takes a robot out.
        """
        up: list[int] = []  # the robots the schedule has up (rescheduled: from the first pass on)
        waiting: list[int] = []

        def rescheduled() -> None:
            nonlocal up
            down = self.sc.schedule.state_at(self.sc.time(k)).down
            up = [i for i in self.cmds if i not in down]

        cmds, source = self.cmds, self._cmd_source

        def ready() -> bool:
            nonlocal waiting
            waiting = [i for i in up if k not in cmds[i].items]
            return not waiting

        hold_step(self, k, ready=ready,
                  lacking=lambda: "waiting for the command of " + ", ".join(
                      f"robot {i}" + ("" if self.robot_alive(i) else " (no sign of it)") for i in waiting),
                  ask=lambda: self._query_commands(k, waiting), wanted=lambda: {source[i]: 1 for i in waiting},
                  requery_s=HOLD_QUERY_S, rescheduled=rescheduled, version=-1)

    def _query_commands(self, k: int, robots: list[int]) -> None:
        """Ask the robots' queryables for their commands of step k (those not heard of yet)."""
        for i in robots:
            if not self.robot_alive(i):
                continue
            for reply in self.session.get(keys.cmd_selector(self.ns, i, k), timeout=0.5):
                if reply.ok is not None and k not in self.cmds[i]:
                    self.queried += 1
                    self._on_cmd(i, reply.ok.payload.to_bytes())

    def run_realtime(self) -> None:
        sc, dt = self.sc, self.sc.dt
        assert self.start is not None  # the loop runs after the start
        t0 = float(self.start["t"])
        max_age = 3 * dt if self.opts.cmd_timeout is None else self.opts.cmd_timeout
        # A command is stale by the world's steps too, counted from the step at which it arrived: after a freeze
        # the world runs the periods it missed back to back, and a command taken as the freeze ended (fresh by
        # the clock) was applied to all of them (a 4 s freeze moved the bodies 80 steps on one old command). Not
        # by the command's own step: a robot whose commands come every period but some steps late (a slow link
        # after a heal) is not silent, and its body must not be stopped.
        max_age_steps = max(1, math.ceil(max_age / dt - 1e-9))
        for k in range(sc.n_steps + 1):
            self.step = k
            self.sleep_until(t0 + k * dt)  # takes the commands queued since the last period (polled)
            self.publish(k)
            late = time.time() > t0 + (k + 0.5) * dt  # the tick went out past half its period
            self.note_periods(int(late), int(not late))
            if k == sc.n_steps:
                break
            now = time.monotonic()
            u = np.zeros((self.n, sc.dim))
            for i, box in self.cmds.items():
                if box and now - self.cmd_time[i] <= max_age and k - self.cmd_arrived_step[i] <= max_age_steps:
                    u[i - 1] = box.latest()
                    self._stale.discard(i)
                elif box and i not in self._stale:  # the motor watchdog stops this body
                    self._stale.add(i)
                    self.watchdog += 1
            self.world.step(self.sc.applied_inputs(u, sc.time(k)), dt)

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(keys.world_status_key(self.ns), wire.encode_reply(True, step=self.step, data=self.counters()))

    def counters(self) -> dict[str, object]:
        out: dict[str, object] = {"queried_commands": self.queried, "watchdog_stops": self.watchdog,
                                  "rejected": dict(self.rejected)}
        if self.opts.clock == "real":
            out["overload"] = self.periods.doc()
        return out

    def report(self) -> str:
        return f"queried commands {self.queried}, watchdog stops {self.watchdog}, rejected {dict(self.rejected)}"


def main(spec: str | None, robot: str | None, opts: WorldOptions, net: NetOptions) -> int:
    """Run the world until the orchestrator says stop; returns the exit code (``spec``: see agents.node.main)."""
    def make(session: zenoh.Session) -> WorldNode:
        return WorldNode(session, resolve_scenario(session, net.namespace, spec, robot, opts.startup_timeout),
                         opts, net.namespace)

    return run_node("world", net, make, identity=security.WORLD, spec=spec, robot=robot,
                    timeout=opts.startup_timeout)


@click.command("world")
@child_options
@zenoh_options
def cli(scenario: str | None, clock: Literal["sim", "real"], robot: str | None, step_timeout: float,
        startup_timeout: float, parent_pid: int | None, join_step: int | None, cold: bool, log_file: str | None,
        orphan_timeout: float | None, record_dir: str | None, **net_kwargs: object) -> None:
    """The world process: pymunk bodies, noisy poses, the lockstep clock.

    SCENARIO is a built-in name or a TOML file; without it the world takes the
    scenario the orchestrator serves (a world on another host).
    """
    install_sigterm_handler()
    tee_stderr(log_file)
    if join_step is not None or cold:
        raise click.BadParameter("the world cannot join a running team: it starts with it",
                                 param_hint="--join-step/--cold")
    if parent_pid is not None and clock == "real" and may_raise_priority() and raise_priority(WORLD_NICE):
        # before any thread starts; its robots see the same permission and stay at nice 0
        # (agents.node.spawned_robot_nice)
        print(f"world: nice {WORLD_NICE}, above the robots (the world keeps the clock)", file=sys.stderr, flush=True)
    load_child_scenario(scenario, robot)  # a bad file fails here, before any session
    opts = WorldOptions(clock=clock, step_timeout=step_timeout, startup_timeout=startup_timeout,
                        parent_pid=parent_pid, orphan_timeout=orphan_timeout, record_dir=record_dir)
    sys.exit(main(scenario, robot, opts, NetOptions.from_click(net_kwargs)))
