"""The world process: pymunk bodies, noisy poses, the lockstep clock.

``formation world [SCENARIO]``. Publishes, for every robot i and step k, its
measured position on ``<ns>/world/pose/<i>`` (true position plus the seeded
noise of :func:`formation.sim.measured_positions`, the very function the
reference simulator uses), the relative positions of the robots within the
sensing radius on ``<ns>/world/proximity/<i>``, the true state of all robots
on ``<ns>/world/truth`` (for the recording) and a tick on ``<ns>/world/tick``.
Proximity is published only when the scenario's collision avoidance is on
(``[world] avoidance``), the one consumer of that sensor.
It applies each robot's command from ``<ns>/agent/<i>/cmd`` (actuator faults
act here, on the applied input only) and steps the physics.

``sim`` clock: step k+1 starts once every robot's command of step k arrived
(or after ``step_timeout``; the missing robot's command is zero and counted).
``real`` clock: the world ticks at the scenario's dt on the wall clock, with
``[world] substeps`` physics substeps per tick, and applies the newest command
of each robot (zero if none arrived for ``cmd_timeout``).
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import Literal

import click
import numpy as np
import zenoh

from formation.net import NetOptions, install_sigterm_handler, zenoh_options
from formation.runtime import (
    Mailbox,
    ParentWatch,
    StepBuffer,
    StopRun,
    TokenWatch,
    alive_key,
    child_options,
    done_key,
    load_child_scenario,
    ready_key,
    run_child,
    undeclare_all,
)
from formation.scenario import Scenario
from formation.sim import measured_positions
from topology import keys, wire
from topology.keys import ORCHESTRATOR_ROLE, WORLD_ROLE, agent_role
from world.physics import World

# A command is a map of 6 fields and n floats: a few hundred bytes at most.
CMD_MAX_BYTES = 4096
# A robot is never more than this many steps ahead of the world.
MAX_STEP_AHEAD = 4


@dataclass(frozen=True)
class WorldOptions:
    clock: Literal["sim", "real"] = "sim"
    step_timeout: float = 2.0
    cmd_timeout: float | None = None  # real time: a command older than this is zero [s]; default 3 dt
    startup_timeout: float = 30.0
    parent_pid: int | None = None


class WorldNode:
    def __init__(self, session: zenoh.Session, sc: Scenario, opts: WorldOptions, ns: str) -> None:
        self.s, self.sc, self.opts, self.ns = session, sc, opts, ns
        self.n = sc.n_agents
        self.world = World(sc.initial_positions, robot=sc.world.robot,
                           initial_headings=np.full(self.n, sc.world.initial_heading),
                           substeps=sc.world.substeps, collisions=sc.world.collisions)
        self.mailbox = Mailbox()
        self.parent = ParentWatch(opts.parent_pid)
        self.rejected: Counter[str] = Counter()
        self.missing = 0
        self.cmds = {i: StepBuffer(MAX_STEP_AHEAD) for i in range(1, self.n + 1)}
        self.step = 0
        self.cmd_time: dict[int, float] = {}
        self.start: dict | None = None
        self.stop_requested = False
        # One subscriber per robot, so the key a command came on is known and
        # checked against the id inside it.
        self.subs = [session.declare_subscriber(keys.cmd_key(ns, i), self.mailbox.handler(f"cmd/{i}", CMD_MAX_BYTES))
                     for i in range(1, self.n + 1)]
        self.subs.append(session.declare_subscriber(keys.control_key(ns), self.mailbox.handler("control", 65536)))
        congestion = (zenoh.CongestionControl.BLOCK if opts.clock == "sim"
                      else zenoh.CongestionControl.DROP)

        def pub(key: str) -> zenoh.Publisher:
            return session.declare_publisher(key, congestion_control=congestion)

        self.pub_pose = [pub(keys.pose_key(ns, i)) for i in range(1, self.n + 1)]
        # The "laser" serves the robots' collision avoidance; with avoidance off
        # nobody reads it, and each message costs every step on 2 cores.
        self.proximity_on = sc.world.avoidance_on
        self.pub_prox = [pub(keys.proximity_key(ns, i)) for i in range(1, self.n + 1)]
        self.pub_truth = pub(keys.truth_key(ns))
        self.pub_tick = pub(keys.tick_key(ns))
        self.token = session.liveliness().declare_token(alive_key(ns, WORLD_ROLE))
        self.ready_token: zenoh.LivelinessToken | None = None
        self.done_token: zenoh.LivelinessToken | None = None

    def process_mail(self) -> None:
        for _, count in self.mailbox.take_oversize().items():
            self.rejected["too_large"] += count
        for m in self.mailbox.drain():
            if m.source == "control":
                try:
                    msg = wire.decode(m.payload, kind="control")
                except wire.MessageError as exc:
                    self.rejected[f"control_{exc.reason}"] += 1
                    continue
                if msg["cmd"] == "start":
                    self.start = msg
                else:
                    self.stop_requested = True
                continue
            self._on_cmd(int(m.source[4:]), m.payload)

    def _on_cmd(self, i: int, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="cmd", sender=i, n_agents=self.n, max_bytes=CMD_MAX_BYTES)
            if len(msg["u"]) != self.sc.dim:
                raise wire.MessageError("shape", f"u has {len(msg['u'])} components")
        except wire.MessageError as exc:
            self.rejected[exc.reason] += 1
            return
        if not self.cmds[i].put(msg["step"], np.asarray(msg["u"], dtype=np.float64), self.step):
            self.rejected["step_ahead"] += 1
            return
        self.cmd_time[i] = time.monotonic()

    def wait_mail(self, timeout: float, wanted: dict[str, int] | None = None) -> None:
        self.mailbox.wait(timeout, wanted)
        self.process_mail()
        if self.parent.gone():
            raise StopRun("parent process is gone")
        if self.stop_requested:
            raise StopRun("stop requested")

    def handshake(self) -> None:
        want = [alive_key(self.ns, agent_role(i)) for i in range(1, self.n + 1)]
        want.append(alive_key(self.ns, ORCHESTRATOR_ROLE))
        watch = TokenWatch(self.s, f"{self.ns}/alive/**")
        try:
            missing = watch.wait_for(want, self.opts.startup_timeout, abort=self.parent.gone)
        finally:
            watch.close()
        if missing:
            raise RuntimeError(f"world: no sign of {', '.join(sorted(missing))}")
        self.ready_token = self.s.liveliness().declare_token(ready_key(self.ns, WORLD_ROLE))
        deadline = time.monotonic() + self.opts.startup_timeout
        while self.start is None:
            if time.monotonic() > deadline:
                raise RuntimeError("world: no start command")
            self.wait_mail(0.2)

    def publish(self, k: int) -> None:
        """Step k's poses (and proximity) for the robots, then truth and tick for the recorder.

        What the robots wait for goes first, encoded before the first put: puts
        in a burst share Zenoh's wake-ups of its sending thread (~12 us a put
        instead of ~50 us for a lone one on this machine).
        """
        sc, t = self.sc, self.sc.time(k)
        x = self.world.positions()
        y = measured_positions(sc, x, k)
        theta = self.world.headings()
        out = [(self.pub_pose[i], wire.encode_pose(i + 1, k, t, y[i], float(theta[i]))) for i in range(self.n)]
        if self.proximity_on:
            seen = self.world.proximity(sc.world.sensing_radius)
            out += [(self.pub_prox[i], wire.encode_proximity(i + 1, k, t, seen[i])) for i in range(self.n)]
        for pub, payload in out:
            pub.put(payload)
        self.pub_truth.put(wire.encode_truth(k, t, x, theta))
        self.pub_tick.put(wire.encode_tick(k, t))

    def run(self) -> None:
        self.handshake()
        if self.opts.clock == "sim":
            self.run_lockstep()
        else:
            self.run_realtime()
        self.done_token = self.s.liveliness().declare_token(done_key(self.ns, WORLD_ROLE))
        deadline = time.monotonic() + self.opts.startup_timeout
        while time.monotonic() < deadline:
            self.wait_mail(0.2)

    def run_lockstep(self) -> None:
        sc = self.sc
        for k in range(sc.n_steps + 1):
            self.step = k
            self.publish(k)
            if k == sc.n_steps:
                break
            start = time.monotonic()
            # No process_mail() first: the wait returns at once for commands
            # already queued, and one decoding pass per step is cheaper than two.
            while not all(k in self.cmds[i] for i in self.cmds):
                waited = time.monotonic() - start
                if waited > self.opts.step_timeout:
                    break
                self.wait_mail(self.opts.step_timeout - waited,
                               {f"cmd/{i}": 1 for i, box in self.cmds.items() if k not in box})
            u = np.zeros((self.n, sc.dim))
            for i, box in self.cmds.items():
                if k in box:
                    u[i - 1] = box[k]
                else:
                    self.missing += 1
            self.world.step(sc.applied_inputs(u, sc.time(k)), sc.dt)

    def run_realtime(self) -> None:
        sc, dt = self.sc, self.sc.dt
        t0 = float(self.start["t"])
        max_age = 3 * dt if self.opts.cmd_timeout is None else self.opts.cmd_timeout
        for k in range(sc.n_steps + 1):
            slot = t0 + k * dt
            self.step = k
            # Sleep through the period: waking for each message only to sleep
            # again cost more CPU than the step itself; a stop is seen within dt.
            if (remaining := slot - time.time()) > 0:
                time.sleep(remaining)
            self.wait_mail(0.0)
            self.publish(k)
            if k == sc.n_steps:
                break
            now = time.monotonic()
            u = np.zeros((self.n, sc.dim))
            for i, box in self.cmds.items():
                if box and now - self.cmd_time[i] <= max_age:
                    u[i - 1] = box.latest()
            self.world.step(sc.applied_inputs(u, sc.time(k)), dt)

    def report(self) -> str:
        return f"missing commands {self.missing}, rejected {dict(self.rejected)}"

    def close(self) -> None:
        undeclare_all(*self.subs, self.ready_token, self.done_token, self.token)


def main(sc: Scenario, opts: WorldOptions, net: NetOptions) -> int:
    """Run the world until the orchestrator says stop; returns the exit code."""
    return run_child("world", f"scenario {sc.name}, robot {sc.world.robot}, clock {opts.clock}", net,
                     lambda session: WorldNode(session, sc, opts, net.namespace))


@click.command("world")
@child_options
@zenoh_options
def cli(scenario: str, clock: str, robot: str | None, step_timeout: float, startup_timeout: float,
        parent_pid: int | None, **net_kwargs: object) -> None:
    """The world process: pymunk bodies, noisy poses, the lockstep clock."""
    install_sigterm_handler()
    sc = load_child_scenario(scenario, robot)
    opts = WorldOptions(clock, step_timeout, None, startup_timeout, parent_pid)
    sys.exit(main(sc, opts, NetOptions.from_click(net_kwargs)))
