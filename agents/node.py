"""The robot process: one robot's observer-controller as its own OS process and Zenoh peer.

``formation agent --id I [SCENARIO]`` (also ``python -m agents``). The maths is
:func:`agents.observer.agent_step`, the very function the reference simulator
vectorizes; this module only moves bytes.

Each step the robot publishes its estimate on ``<ns>/agent/<i>/estimate``,
reads its neighbours' estimates from one subscriber per neighbour key (the
neighbours of the link state in force, never a wildcard), reads its measured
pose from ``<ns>/world/pose/<i>``, and publishes its command on
``<ns>/agent/<i>/cmd``.

Clocks
------
``sim`` (lockstep): step k waits for the pose of step k and the estimates of
step k of every neighbour whose link carries a message at k (the same
(seed, link, step) loss rule as the simulator), for at most ``step_timeout``
seconds; a neighbour still absent then is left out of the sum and counted as
``missing``. Deterministic.

``real``: a fixed-rate loop at the scenario's ``dt`` on the wall clock, offset
by ``phase * dt`` after the world's tick; it never waits. A neighbour estimate
older than ``max_age`` is left out of the consensus sum and counted ``stale``.
"""

from __future__ import annotations

import functools
import struct
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Literal

import click
import numpy as np
import zenoh

from agents.avoidance import AVOIDANCE_GAIN, AVOIDANCE_THRESHOLD_M, repulsive_velocity
from agents.controller import Desired
from agents.observer import agent_step
from formation.net import NetOptions, install_sigterm_handler, zenoh_options
from formation.runtime import (
    LinkStateBook,
    Mailbox,
    ParentWatch,
    StepBuffer,
    StopRun,
    TokenWatch,
    alive_key,
    child_options,
    done_key,
    link_state_from_message,
    load_child_scenario,
    ready_key,
    run_child,
    undeclare_all,
)
from formation.scenario import Scenario
from topology import keys, wire
from topology.keys import ORCHESTRATOR_ROLE, WORLD_ROLE, agent_role
from topology.schedule import LinkState, undirected

# Lockstep: subscribe to a new neighbour this many steps before its link
# starts, so the declaration has reached it before it publishes that step.
SUBSCRIBE_LOOKAHEAD_STEPS = 5
# Lockstep: ask a neighbour's queryable for a step still missing after this long [s].
QUERY_AFTER_S = 0.25
# A step more than this far ahead of ours is not a real neighbour's (a forged
# message could otherwise make every real one look like it went backwards).
MAX_STEP_AHEAD = 4
LATENCY_WINDOW = 4096

_SEND_TIME = struct.Struct("<q")


@dataclass(frozen=True)
class AgentOptions:
    """Settings of one robot process besides the scenario and the network."""

    robot_id: int
    clock: Literal["sim", "real"] = "sim"
    step_timeout: float = 2.0
    max_age: float | None = None  # [s]; default 3 dt
    startup_timeout: float = 30.0
    phase: float = 0.25
    parent_pid: int | None = None


@dataclass
class Counters:
    received: int = 0
    stale: int = 0
    missing: int = 0
    lost: int = 0
    deadline_missed: int = 0
    queried: int = 0

    def __post_init__(self) -> None:
        self.rejected: Counter[str] = Counter()


def default_phase(robot_id: int, n_agents: int) -> float:
    """Robot i acts at (0.1 + 0.7 (i-1)/(N-1)) dt after the world's tick: the robots' work is
    spread over the period instead of N processes waking at once, and every command still
    reaches the world before its next tick."""
    return 0.1 + 0.7 * (robot_id - 1) / max(n_agents - 1, 1)


class Agent:
    """One robot's Zenoh adapter around :func:`agents.observer.agent_step`."""

    def __init__(self, session: zenoh.Session, scenario: Scenario, opts: AgentOptions, ns: str) -> None:
        n = scenario.n_agents
        if not 1 <= opts.robot_id <= n:
            raise ValueError(f"--id {opts.robot_id}: the scenario has robots 1..{n}")
        self.s, self.sc, self.opts, self.ns = session, scenario, opts, ns
        self.i, self.idx = opts.robot_id, opts.robot_id - 1
        self.max_age = 3 * scenario.dt if opts.max_age is None else opts.max_age
        self.counters = Counters()
        self.latency_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.book = LinkStateBook()
        self.mailbox = Mailbox()
        self.parent = ParentWatch(opts.parent_pid)
        self.est_limit = wire.estimate_max_bytes(n, scenario.dim)
        # per neighbour: step -> estimate array, and the last accepted step
        self.inbox: dict[int, StepBuffer] = {}
        self.inbox_t: dict[int, float] = {}
        self.last_step: dict[int, int] = {}
        self.history: dict[int, bytes] = {}  # own encoded estimates by step, for the queryable
        self.step = 0
        self.pose = StepBuffer(MAX_STEP_AHEAD)
        self.proximity = StepBuffer(MAX_STEP_AHEAD)
        self.start: dict | None = None
        self.stop_requested = False
        self.epoch = 0
        self.neighbours: tuple[int, ...] = ()
        self._status_lock = threading.Lock()
        self.avoidance = scenario.world.avoidance_on
        self.threshold = scenario.world.avoidance_threshold or AVOIDANCE_THRESHOLD_M
        # References depend on t_k = k dt only: evaluate them once for every step.
        self._desired = scenario.desired(scenario.times())

        congestion = (zenoh.CongestionControl.BLOCK if opts.clock == "sim"
                      else zenoh.CongestionControl.DROP)
        # express=False: Zenoh batches what is queued; express cost ~0.3 ms of CPU per put here.
        self.pub_est = session.declare_publisher(keys.estimate_key(ns, self.i), congestion_control=congestion)
        self.pub_cmd = session.declare_publisher(keys.cmd_key(ns, self.i), congestion_control=congestion)
        self.subs: dict[str, zenoh.Subscriber] = {}
        self._subscribed: frozenset[int] | None = None
        fixed = {
            "pose": keys.pose_key(ns, self.i),
            "topology": keys.topology_key(ns),
            "control": keys.control_key(ns),
        }
        if self.avoidance:
            fixed["prox"] = keys.proximity_key(ns, self.i)
        for source, key in fixed.items():
            self.subs[key] = session.declare_subscriber(
                key, self.mailbox.handler(source, wire.DEFAULT_MAX_BYTES))
        self.queryables = [
            session.declare_queryable(keys.status_key(ns, self.i), self._on_status_query),
            session.declare_queryable(keys.estimate_key(ns, self.i), self._on_estimate_query),
        ]
        # Subscribe to the neighbours of the scenario's initial graph right away,
        # so they are declared before our alive token (see formation.runtime).
        self.set_subscriptions(scenario.schedule.initial.neighbours(self.i))
        self.token = session.liveliness().declare_token(alive_key(ns, agent_role(self.i)))
        self.ready_token: zenoh.LivelinessToken | None = None
        self.done_token: zenoh.LivelinessToken | None = None

    # ------------------------------------------------------------------ subscriptions
    def set_subscriptions(self, senders: tuple[int, ...] | set[int] | frozenset[int]) -> None:
        """Declare exactly one subscriber per key of ``senders``, undeclaring the others."""
        senders = frozenset(senders)
        if senders == self._subscribed:
            return
        self._subscribed = senders
        want = {keys.estimate_key(self.ns, j): j for j in sorted(senders) if j != self.i}
        current = {k for k in self.subs if k.endswith("/estimate")}
        for key in current - set(want):
            self.subs.pop(key).undeclare()
        for key, j in want.items():
            if key not in self.subs:
                self.subs[key] = self.s.declare_subscriber(key, self.mailbox.handler(f"est/{j}", self.est_limit))
        with self._status_lock:
            self.neighbours = tuple(sorted(want.values()))

    def subscribed_keys(self) -> list[str]:
        return sorted(k for k in self.subs if k.endswith("/estimate"))

    @staticmethod
    @functools.lru_cache(maxsize=256)
    def _senders(state: LinkState, i: int) -> frozenset[int]:
        """Neighbours whose link is up (a dropped link carries nothing: no subscription)."""
        return frozenset(j for j in state.senders(i) if undirected((i, j)) not in state.dropped)

    # ------------------------------------------------------------------ queryables
    def _status_bytes(self) -> bytes:
        with self._status_lock:
            c = self.counters
            lat = sorted(self.latency_us)
            q = [lat[len(lat) // 2], lat[min(len(lat) - 1, int(0.99 * len(lat)))]] if lat else []
            return wire.encode_status(
                self.i, self.neighbours, self.subscribed_keys(), self.step,
                {"received": c.received, "rejected": dict(c.rejected), "stale": c.stale,
                 "missing": c.missing, "lost": c.lost, "deadline_missed": c.deadline_missed,
                 "queried": c.queried},
                q,
            )

    def _on_status_query(self, query: zenoh.Query) -> None:
        # Reply on our own key: replies to a wildcard query that all carried the
        # query's key expression would be consolidated into one.
        query.reply(keys.status_key(self.ns, self.i), self._status_bytes())

    def _on_estimate_query(self, query: zenoh.Query) -> None:
        try:
            step = int(query.parameters.get("step"))
        except (TypeError, ValueError):
            return
        payload = self.history.get(step)
        if payload is not None:
            query.reply(keys.estimate_key(self.ns, self.i), payload)

    # ------------------------------------------------------------------ mailbox
    def _check_parent(self) -> None:
        if self.parent.gone():
            raise StopRun("parent process is gone")

    def process_mail(self) -> None:
        """Decode and validate everything received; bad messages are counted and dropped."""
        for source, count in self.mailbox.take_oversize().items():
            prefix = "" if source.startswith("est/") else f"{source}_"
            self.counters.rejected[f"{prefix}too_large"] += count
        for m in self.mailbox.drain():
            if m.source.startswith("est/"):
                self._on_estimate(int(m.source[4:]), m.payload, m.recv_ns, m.attachment)
            elif m.source == "pose":
                self._on_pose(m.payload)
            elif m.source == "prox":
                self._on_proximity(m.payload)
            elif m.source == "topology":
                self._on_topology(m.payload)
            elif m.source == "control":
                self._on_control(m.payload)

    def _on_estimate(self, j: int, payload: bytes, recv_ns: int, attachment: bytes | None) -> None:
        n, d = self.sc.n_agents, self.sc.dim
        try:
            est = wire.decode_estimate(payload, sender=j, n_agents=n, dim=d,
                                       last_step=self.last_step.get(j))
        except wire.MessageError as exc:
            self.counters.rejected[exc.reason] += 1
            return
        if not self.inbox.setdefault(j, StepBuffer(MAX_STEP_AHEAD)).put(est.step, est.array, self.step):
            self.counters.rejected["step_ahead"] += 1
            return
        self.counters.received += 1
        self.last_step[j] = est.step
        self.inbox_t[j] = est.t
        if attachment is not None and len(attachment) == _SEND_TIME.size:
            self.latency_us.append((recv_ns - _SEND_TIME.unpack(attachment)[0]) / 1e3)

    def _on_pose(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="pose", sender=self.i, n_agents=self.sc.n_agents)
            if len(msg["pos"]) != self.sc.dim:
                raise wire.MessageError("shape", f"pose has {len(msg['pos'])} coordinates")
        except wire.MessageError as exc:
            self.counters.rejected[f"pose_{exc.reason}"] += 1
            return
        if not self.pose.put(msg["step"], np.asarray(msg["pos"], dtype=np.float64), self.step):
            self.counters.rejected["pose_step_ahead"] += 1

    def _on_proximity(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="proximity", sender=self.i, n_agents=self.sc.n_agents)
        except wire.MessageError as exc:
            self.counters.rejected[f"proximity_{exc.reason}"] += 1
            return
        rel = np.asarray([o[1:] for o in msg["others"]], dtype=np.float64).reshape(-1, 2)
        if not self.proximity.put(msg["step"], rel, self.step):
            self.counters.rejected["proximity_step_ahead"] += 1

    def _on_topology(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="topology", n_agents=self.sc.n_agents)
            state = link_state_from_message(msg, self.sc.n_agents)
        except (wire.MessageError, ValueError) as exc:
            self.counters.rejected[f"topology_{getattr(exc, 'reason', 'field')}"] += 1
            return
        self.book.add(msg["t"], state)

    def _on_control(self, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, kind="control")
        except wire.MessageError as exc:
            self.counters.rejected[f"control_{exc.reason}"] += 1
            return
        if msg["cmd"] == "start":
            self.start = msg
        else:
            self.stop_requested = True

    def wait_mail(self, timeout: float, wanted: dict[str, int] | None = None) -> None:
        self.mailbox.wait(timeout, wanted)
        self.process_mail()
        self._check_parent()
        if self.stop_requested:
            raise StopRun("stop requested")

    # ------------------------------------------------------------------ publishing
    def publish_estimate(self, step: int, xhat: np.ndarray) -> None:
        payload = wire.encode_estimate(self.i, step, self.sc.time(step), self.epoch, xhat)
        self.history[step] = payload
        self.history.pop(step - 8, None)
        self.pub_est.put(payload, attachment=_SEND_TIME.pack(time.time_ns()))

    def command(self, u: np.ndarray, step: int) -> np.ndarray:
        if self.avoidance and self.sc.dim == 2:
            rel = self.proximity[step] if step in self.proximity else None
            if rel is not None and len(rel):
                u = u + repulsive_velocity(rel, self.threshold, AVOIDANCE_GAIN)
        return u

    # ------------------------------------------------------------------ start-up
    def handshake(self) -> None:
        """Wait for the processes we talk to, declare the ready token, wait for ``start``."""
        others: set[int] = set()
        for _, g in self.sc.schedule.graphs():
            others |= {b for a, b in g.links() if a == self.i} | {a for a, b in g.links() if b == self.i}
        want = [alive_key(self.ns, WORLD_ROLE), alive_key(self.ns, ORCHESTRATOR_ROLE)]
        want += [alive_key(self.ns, agent_role(j)) for j in sorted(others)]
        watch = TokenWatch(self.s, f"{self.ns}/alive/**")
        try:
            missing = watch.wait_for(want, self.opts.startup_timeout, abort=self.parent.gone)
        finally:
            watch.close()
        self._check_parent()
        if missing:
            raise RuntimeError(f"robot {self.i}: no sign of {', '.join(sorted(missing))} "
                               f"after {self.opts.startup_timeout:g} s")
        self.ready_token = self.s.liveliness().declare_token(ready_key(self.ns, agent_role(self.i)))
        deadline = time.monotonic() + self.opts.startup_timeout
        while self.start is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"robot {self.i}: no start command after {self.opts.startup_timeout:g} s")
            self.wait_mail(0.2)
        params = self.start.get("params", {})
        epochs = int(params.get("epochs", 1))
        while len(self.book.states) < epochs:  # published before start, on the same link
            if time.monotonic() > deadline:
                raise RuntimeError(f"robot {self.i}: got {len(self.book.states)} of {epochs} topology epochs")
            self.wait_mail(0.2)

    # ------------------------------------------------------------------ loops
    def desired(self, step: int) -> Desired:
        return self._desired.at(step)

    def run(self) -> None:
        self.handshake()
        xhat = self.sc.initial_estimate_array()[self.idx]
        if self.opts.clock == "sim":
            self.run_lockstep(xhat)
        else:
            self.run_realtime(xhat)
        # Our last estimate went out before this token on the same link, so the
        # orchestrator has recorded it once it sees the token.
        self.done_token = self.s.liveliness().declare_token(done_key(self.ns, agent_role(self.i)))
        # Stay until the orchestrator has what it needs and says stop.
        deadline = time.monotonic() + self.opts.startup_timeout
        while time.monotonic() < deadline:
            self.wait_mail(0.2)

    def _state(self, t: float) -> LinkState:
        state = self.book.at_time(t)
        if state is None:
            raise RuntimeError(f"robot {self.i}: no topology in force at t = {t:g} s")
        return state

    def _enter_step(self, k: int) -> tuple[LinkState, frozenset[int]]:
        """Step k's link state and senders; subscriptions for it and a few steps ahead."""
        sc = self.sc
        with self._status_lock:
            self.step = k
        state = self._state(sc.time(k))
        self.epoch = state.epoch
        senders = self._senders(state, self.i)
        ahead = self.book.at_time(sc.time(min(k + SUBSCRIBE_LOOKAHEAD_STEPS, sc.n_steps)))
        self.set_subscriptions(senders | (self._senders(ahead, self.i) if ahead else set()))
        return state, senders

    def run_lockstep(self, xhat: np.ndarray) -> None:
        sc, i, seed = self.sc, self.i, self.sc.seed
        K = sc.n_steps
        state, senders = self._enter_step(0)
        self.publish_estimate(0, xhat)
        for k in range(K):
            expected = [j for j in sorted(senders) if state.delivered(j, i, k, seed)]
            self.counters.lost += len(senders) - len(expected)
            got = self._wait_step(k, expected)
            neighbours = [self.inbox[j][k] for j in got]
            xhat, u = agent_step(xhat, neighbours, self.idx, self.pose[k], self.desired(k),
                                 sc.gains, sc.dt)
            cmd = wire.encode_cmd(i, k, sc.time(k), self.command(u, k))
            state, senders = self._enter_step(k + 1)
            # The command and the next estimate go out back to back: puts in a
            # burst share Zenoh's wake-ups of its sending thread.
            self.pub_cmd.put(cmd)
            self.publish_estimate(k + 1, xhat)

    def _have(self, k: int, expected: list[int]) -> tuple[bool, list[int]]:
        got = [j for j in expected if j in self.inbox and k in self.inbox[j]]
        ok = k in self.pose and len(got) == len(expected)
        if ok and self.avoidance:
            ok = k in self.proximity
        return ok, got

    def _wait_step(self, k: int, expected: list[int]) -> list[int]:
        start = time.monotonic()
        queried = False
        # No process_mail() first: the wait below returns at once when the
        # messages are already queued, and one decoding pass per step is
        # cheaper than two (each costs ~0.1 ms here with cold caches).
        while True:
            ok, got = self._have(k, expected)
            if ok:
                return got
            waited = time.monotonic() - start
            if waited > self.opts.step_timeout and k in self.pose:
                self.counters.missing += len(expected) - len(got)
                return got
            # The world waits step_timeout for a missing command before it
            # steps, so a robot waits longer than that for its pose.
            if waited > 2 * self.opts.step_timeout + 1.0:
                raise RuntimeError(f"robot {self.i}: no pose for step {k} after {waited:.1f} s")
            if not queried and waited > QUERY_AFTER_S:
                queried = True
                self._query_missing(k, [j for j in expected if j not in got])
                continue
            wanted = {f"est/{j}": 1 for j in expected if j not in got}
            if k not in self.pose:
                wanted["pose"] = 1
            if self.avoidance and k not in self.proximity:
                wanted["prox"] = 1
            limit = QUERY_AFTER_S if not queried else (
                self.opts.step_timeout if k in self.pose or "pose" not in wanted
                else 2 * self.opts.step_timeout + 1.0)
            self.wait_mail(max(limit - waited, 0.001), wanted)

    def _query_missing(self, k: int, missing: list[int]) -> None:
        """Ask the neighbours' queryables for step k (a subscription that came up late)."""
        for j in missing:
            for reply in self.s.get(f"{keys.estimate_key(self.ns, j)}?step={k}", timeout=0.5):
                if reply.ok is not None:
                    self.counters.queried += 1
                    self._on_estimate(j, reply.ok.payload.to_bytes(), time.time_ns(), None)

    def run_realtime(self, xhat: np.ndarray) -> None:
        sc, i, seed, dt = self.sc, self.i, self.sc.seed, self.sc.dt
        t0 = float(self.start["t"])
        K = sc.n_steps
        self.publish_estimate(0, xhat)
        k = 0
        last_pose: np.ndarray | None = None
        while k < K:
            slot = t0 + (k + self.opts.phase) * dt
            # Sleep through the period: waking for each message only to sleep
            # again cost more CPU than the step itself; a stop is seen within dt.
            if (remaining := slot - time.time()) > 0:
                time.sleep(remaining)
            self.wait_mail(0.0)
            now = time.time()
            late_slots = int((now - slot) // dt)
            if late_slots > 0:  # we fell behind: skip to the current slot
                self.counters.deadline_missed += late_slots
                k = min(k + late_slots, K - 1)
            with self._status_lock:
                self.step = k
            state = self.book.latest()
            self.epoch = state.epoch
            senders = self._senders(state, i)
            self.set_subscriptions(senders)
            t_now = now - t0
            neighbours = []
            for j in sorted(senders):
                box = self.inbox.get(j)
                if not box:
                    self.counters.missing += 1
                    continue
                s = box.latest_step()
                if not state.delivered(j, i, s, seed):
                    self.counters.lost += 1
                    continue
                if t_now - self.inbox_t[j] > self.max_age:
                    self.counters.stale += 1
                    continue
                neighbours.append(box[s])
            if self.pose:
                last_pose = self.pose.latest()
            if last_pose is None:
                self.counters.missing += 1
                k += 1
                continue
            xhat, u = agent_step(xhat, neighbours, self.idx, last_pose, self.desired(k), sc.gains,
                                 dt * (1 + max(late_slots, 0)))
            seen = self.proximity.latest_step() if self.proximity else -1
            self.pub_cmd.put(wire.encode_cmd(i, k, sc.time(k), self.command(u, seen)))
            k += 1
            self.publish_estimate(k, xhat)
            if time.time() > slot + 0.5 * dt:
                self.counters.deadline_missed += 1

    def report(self) -> str:
        return f"step {self.step}, counters {self.counters.__dict__}"

    def close(self) -> None:
        undeclare_all(*self.queryables, *self.subs.values(), self.ready_token, self.done_token, self.token)


def main(scenario: Scenario, opts: AgentOptions, net: NetOptions) -> int:
    """Run one robot until the orchestrator says stop; returns the exit code."""
    return run_child(f"robot {opts.robot_id}", f"scenario {scenario.name}, clock {opts.clock}", net,
                     lambda session: Agent(session, scenario, opts, net.namespace))


@click.command("agent")
@child_options
@click.option("--id", "robot_id", type=int, required=True, help="This robot's id, 1..N.")
@click.option("--max-age", type=float, default=None, help="Real time: staleness limit [s] (default 3 dt).")
@click.option("--phase", type=click.FloatRange(0.0, 0.95), default=None,
              help="Real time: when the robot acts after the world's tick, as a fraction of dt "
                   "(default: spread over 0.1..0.8 by robot id, so robots do not all wake at once).")
@zenoh_options
def cli(scenario: str, robot_id: int, clock: str, robot: str | None, step_timeout: float,
        max_age: float | None, phase: float | None, startup_timeout: float, parent_pid: int | None,
        **net_kwargs: object) -> None:
    """One robot process: its own Zenoh peer, observer (11) and controller (17)."""
    install_sigterm_handler()
    sc = load_child_scenario(scenario, robot)
    if not 1 <= robot_id <= sc.n_agents:
        raise click.BadParameter(f"robot {robot_id} does not exist (robots are 1..{sc.n_agents})",
                                 param_hint="--id")
    if phase is None:
        phase = default_phase(robot_id, sc.n_agents)
    opts = AgentOptions(robot_id, clock, step_timeout, max_age, startup_timeout, phase, parent_pid)
    sys.exit(main(sc, opts, NetOptions.from_click(net_kwargs)))
