"""The bare-Zenoh bound: the runtime's message pattern and nothing else.

``formation run`` moves, per step, N poses, a truth and a tick from the world,
one command and one estimate from each robot, and a recorder (the
orchestrator) receives every one of them. This program does exactly that with
the same keys, the same payload sizes, the same session configuration
(``bus.net.make_config``: peer mode, loopback, the same links and lease) and
the same congestion control (BLOCK in lockstep, DROP in real time), but no
maths, no validation, no recording to disk (``--work core`` adds those back: below). How a sample reaches the main
thread is ``--inbox``: ``callback`` (the default, the runtime's design) runs a
Python callback per sample that puts it into a ``queue.SimpleQueue``;
``ring`` gives every key a Zenoh ``RingChannel`` and runs no Python per sample:
the main thread blocks on one key's ring for each message it awaits (lockstep)
or drains every ring once a period (real time), and the recorder polls its
ring every 2 ms. ``bench_runtime.py`` takes the faster of the two as the bound. What
the runtime does on top of this is its own cost; the ratio of the two is the
figure that survives a change of machine (``bench_runtime.py`` runs both in
one invocation).

Processes (each its own interpreter and Zenoh session, as in a run)::

    recorder   listens; subscribes to <ns>/**; notes each tick's arrival time;
               starts the run when every other process has declared `ready`
    world      lockstep: for k = 0..K put N poses, truth, tick, then wait for
               the N commands of step k. Real time: the same puts at t0 + k dt
    robot i    lockstep: put estimate 0; for each k wait for its pose of k and
               its neighbours' estimates of k, put command k and estimate k+1.
               Real time: at t0 + (k + phase_i) dt take what arrived, put
               command k and estimate k+1; count missed deadlines as the
               runtime does

A payload's first 8 bytes are its step (little-endian int64), the rest zeros
up to the real message's size; estimates carry the runtime's 8-byte send-time
attachment and receivers turn it into latency samples the same way. At exit
every process prints one JSON line (CPU, peak RSS, latencies, misses).

``--work core``: the same pattern doing the work a step needs and nothing of the
runtime around it. The payloads are real messages; each robot decodes its
neighbours' estimates and its pose with ``bus.wire``, steps
:func:`agents.observer.agent_step`, encodes its command and estimate and writes
both to its own unchunked MCAP record (``bus.recording.Recorder``, one flush
for the two); the world decodes the commands, steps the point bodies
(``world.physics.World``), adds the sensor noise and encodes and records its
poses, truth and tick. What the runtime spends beyond this pattern is its own
machinery (schedules, faults, liveliness, status, the overload watch); what
this pattern spends beyond the plain one is the work itself, on the same
machine.

``--work core-fdi``: ``--work core`` and each robot's fault detection as the runtime runs it (the built-in paper
scenario's ``[fdi]`` table; :class:`benchmarks._common.RobotFdiStepWork`): the work pattern for a runtime that
reports faults (``bench_runtime.py --targets``, the paper with FDI).

``--work fast``: the work of ``--work core`` with a fixed binary layout for every per-step message, preallocated
buffers and one call for a robot's decode + step + encode (:mod:`benchmarks._kernel`, a prototype: the same bits
as ``--work core``, ``tests/test_bare_work.py``). ``--work record``: the plain payloads, recorded as ``--work
core`` records them, and nothing else: the floor a cheaper decode + step + encode can approach. ``--ab`` runs
the plain pattern, ``record``, ``core`` and ``fast`` interleaved in one invocation and prints a table
(``docs/performance.md``, "The work itself: a prototype").

Run one pattern by hand::

    python -m benchmarks.bare --n 5 --steps 1000 --clock sim
    python -m benchmarks.bare --n 20 --steps 400 --clock real --links neighbours
    python -m benchmarks.bare --n 20 --steps 400 --clock sim --inbox ring
    python -m benchmarks.bare --n 20 --steps 400 --clock real --links neighbours --inbox ring --work core
    python -m benchmarks.bare --ab --tries 3 --rt-seconds 20 --sizes 5,20
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import resource
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.node import default_phase  # the runtime's real-time phases
from benchmarks._common import ring_neighbours
from bus import keys
from bus.net import NetOptions, listen_port, local_endpoint, open_session
from bus.node import peak_rss_mib

REPO = Path(__file__).resolve().parent.parent
STEP = struct.Struct("<q")
READY_TIMEOUT_S = 120.0
WAIT_TIMEOUT_S = 10.0  # lockstep: a message this late means the pattern is broken, not slow
SETTLE_S = 0.5  # between all ready and start: subscriptions propagate (the runtime queries instead)
START_LEAD_S = 0.5  # real time: t0 = start + this, as `formation run`


def _cpu() -> dict[str, float]:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    # peak_rss_mib, not ru_maxrss: Linux carries that across exec from the (larger) benchmark process.
    return {"user_s": ru.ru_utime, "sys_s": ru.ru_stime, "rss_mib": peak_rss_mib()}


def _payload(step: int, size: int) -> bytes:
    return STEP.pack(step) + bytes(max(size - STEP.size, 0))


def _step_of(payload: bytes) -> int:
    return STEP.unpack_from(payload)[0]


def _percentiles(samples: Sequence[float]) -> dict[str, float] | None:
    if not samples:
        return None
    s = sorted(samples)
    return {"p50": s[len(s) // 2], "p99": s[min(len(s) - 1, int(0.99 * len(s)))]}


DIRECT = os.environ.get("BARE_DIRECT") == "1"  # experiment: callbacks on Zenoh's own thread (indirect=False)
INBOXES = ("callback", "ring")  # how samples reach the main thread (module docstring)
RING_DEPTH = 64  # --inbox ring: the newest samples Zenoh keeps per key (as the runtime's mailbox)


def _cb(f: Any) -> Any:
    return zenoh.handlers.Callback(f, indirect=False) if DIRECT else f


class Rings:
    """``--inbox ring``: one Zenoh ring per key and no Python per sample; the main thread takes them.

    ``take(key)`` blocks on one key's ring (lockstep: one wake-up per awaited message, the GIL released while
    it waits); ``drain()`` empties every ring without waiting (real time: once a period)."""

    def __init__(self, session: zenoh.Session, keys_: Sequence[str], depth: int = RING_DEPTH) -> None:
        self.subs = {k: session.declare_subscriber(k, zenoh.handlers.RingChannel(depth)) for k in keys_}

    @staticmethod
    def _item(sample: zenoh.Sample) -> tuple[str, bytes, bytes | None, int]:
        att = sample.attachment
        return (str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                time.time_ns())

    def take(self, key: str) -> tuple[str, bytes, bytes | None, int]:
        return self._item(self.subs[key].handler.recv())

    def drain(self) -> list[tuple[str, bytes, bytes | None, int]]:
        out = []
        for sub in self.subs.values():
            while (sample := sub.handler.try_recv()) is not None:
                out.append(self._item(sample))
        return out

    def undeclare(self) -> None:
        for sub in self.subs.values():
            sub.undeclare()


class Inbox:
    """Plain Zenoh callbacks into one queue; the main thread takes (key, payload, attachment, recv_ns)."""

    def __init__(self) -> None:
        self.q: queue.SimpleQueue[tuple[str, bytes, bytes | None, int]] = queue.SimpleQueue()

    def __call__(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                    time.time_ns()))


class Control:
    """The recorder's ``<ns>/control`` messages: ``{"t0"}`` (start) and ``{"stop"}`` (it has every tick)."""

    def __init__(self, session: zenoh.Session, ns: str, role: str, peers: Sequence[str]) -> None:
        """Declare ``alive/<role>``; once every one of ``peers`` is alive (a direct link to each: peers do not
        relay), declare ``ready/<role>``, which the recorder counts before it starts the run."""
        self.q: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
        self._sub = session.declare_subscriber(f"{ns}/control", lambda s: self.q.put(json.loads(s.payload.to_bytes())))
        live = session.liveliness()
        self._alive = live.declare_token(f"{ns}/alive/{role}")
        wanted, seen, linked = {f"{ns}/alive/{p}" for p in peers}, set(), threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) in wanted:
                seen.add(str(sample.key_expr))
                if seen >= wanted:
                    linked.set()

        watch = live.declare_subscriber(f"{ns}/alive/**", on_token, history=True)
        if wanted and not linked.wait(READY_TIMEOUT_S):
            raise SystemExit(f"bare {role}: no link to {sorted(wanted - seen)}")
        watch.undeclare()
        self._token = live.declare_token(f"{ns}/ready/{role}")

    def start(self) -> dict[str, Any]:
        """Wait for the start (its t0)."""
        return self.q.get(timeout=READY_TIMEOUT_S)

    def wait_stop(self, timeout: float = WAIT_TIMEOUT_S) -> None:
        """Keep the session open until the recorder has everything (a closing session drops what it has queued)."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                if "stop" in self.q.get(timeout=left):
                    return
            except queue.Empty:
                return


def _sleep_until(t: float) -> None:
    while (left := t - time.time()) > 0:
        time.sleep(left)


# ----------------------------------------------------------------------------- --work core
WORKS = ("none", "record", "core", "core-fdi", "fast", "cy")
PHASES_ENV = "BARE_PHASES"  # set: a real-time robot's exit line has its main thread's CPU a period, by phase
KERNEL_DIR_ENV = "BARE_KERNEL_DIR"  # --work cy: where `python -m benchmarks._kernel_build DIR` put _kernel_cy


def _compiled_kernel() -> Any:
    """The compiled ``_kernel_cy`` module (``--work cy``), from ``$BARE_KERNEL_DIR``, or None."""
    where = os.environ.get(KERNEL_DIR_ENV)
    if not where:
        return None
    if where not in sys.path:
        sys.path.insert(0, where)
    try:
        import _kernel_cy  # type: ignore[import-not-found]
    except ImportError:
        return None
    return _kernel_cy


def _work_scenario(n: int, steps: int, dt: float, fdi: bool = False) -> Any:
    """The ring of ``bench_runtime.py`` (point robots, the paper's gains), as long as the pattern; ``fdi``: with
    the built-in paper scenario's ``[fdi]`` table (``--work core-fdi``)."""
    import math
    from dataclasses import replace

    from benchmarks._common import ring_scenario_text
    from experiment.scenario import load, loads

    if fdi:
        return replace(_work_scenario(n, steps, dt), fdi=load("paper").fdi)

    radius = 0.6 / (2.0 * math.sin(math.pi / n))  # bench_runtime.NEIGHBOUR_GAP_M apart on the circle
    text = ring_scenario_text(n, (steps + 1) * dt, radius, radius, f"bare-work-{n}")
    if "dt = 0.05\n" not in text:
        raise RuntimeError("_common.ring_scenario_text no longer writes `dt = 0.05`: update _work_scenario")
    return loads(text.replace("dt = 0.05\n", f"dt = {dt!r}\n"), "bare --work core")


class RobotWork:
    """``--work core``, one robot: decode what arrives, step, encode and record what it puts. ``--work core-fdi``:
    its fault detection too (:class:`benchmarks._common.RobotFdiStepWork`)."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        from benchmarks._common import RobotFdiStepWork, RobotStepWork
        from bus.recording import Recorder

        fdi = args.work == "core-fdi"
        sc = _work_scenario(args.n, args.steps, args.dt, fdi=fdi)
        self.work = RobotFdiStepWork(sc, args.id) if fdi else RobotStepWork(sc, args.id)
        self.fdi = self.work if isinstance(self.work, RobotFdiStepWork) else None
        self.carried: dict[int, tuple[tuple[int, int], ...]] = {}  # neighbour -> what its newest estimate carries
        self.xhat = sc.initial_estimate_array()[args.id - 1]
        self.sender = {keys.estimate_key(args.ns, j): j for j in args.neighbours}
        self.latest: dict[int, Any] = {}  # neighbour -> its newest estimate array
        self.last_step: dict[int, int] = {}
        self.pos = sc.initial_positions[args.id - 1]
        self.cmd_key, self.est_key = keys.cmd_key(args.ns, args.id), keys.estimate_key(args.ns, args.id)
        self.record = Recorder(record_dir / f"agent-{args.id}.mcap", chunked=False)

    def take(self, key: str, payload: bytes) -> int:
        """Decode and check one message as a robot does; its step."""
        j = self.sender.get(key)
        if j is None:  # the pose
            step, self.pos = self.work.decode_pose(payload)
            return step
        est = self.work.decode_estimate(j, payload, last_step=self.last_step.get(j))
        self.latest[j], self.last_step[j] = est.array, est.step
        if self.fdi is not None:
            self.carried[j] = self.fdi.carried(est)
        return est.step

    def estimate(self, k: int) -> bytes:
        return self.work.encode_estimate(k, self.xhat)

    def step(self, k: int) -> tuple[bytes, bytes]:
        """Step k with what arrived: the command of k and the estimate of k + 1."""
        got = [self.latest[j] for j in sorted(self.latest)]
        if self.fdi is not None:
            self.xhat, u = self.fdi.fdi_step(k, self.xhat, got, [self.carried.get(j, ()) for j in sorted(self.latest)],
                                             self.pos)
        else:
            self.xhat, u = self.work.step(self.xhat, got, self.pos, self.work.desired(k))
        return self.work.encode_cmd(k, u), self.estimate(k + 1)

    def close(self) -> None:
        self.record.close()


class FastRobotWork:
    """``--work fast``, one robot: the payloads taken are kept as they came; :meth:`step` decodes, checks,
    steps and encodes in one call (:class:`benchmarks._kernel.FastRobot`), the records as ``--work core``."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        from benchmarks._kernel import FastRobot, step_of
        from bus.recording import Recorder

        sc = _work_scenario(args.n, args.steps, args.dt)
        if args.work == "cy":
            compiled = _compiled_kernel()
            if compiled is None:
                raise SystemExit(f"bare --work cy: no _kernel_cy in ${KERNEL_DIR_ENV} "
                                 f"({os.environ.get(KERNEL_DIR_ENV, 'unset')}): python -m benchmarks._kernel_build DIR")
            self.kernel = compiled.CyRobot(sc, args.id, args.neighbours)
        else:
            self.kernel = FastRobot(sc, args.id, args.neighbours)
        self.step_of = step_of
        self.slot = {keys.estimate_key(args.ns, j): s for s, j in enumerate(self.kernel.neighbours)}
        self.pose: bytes | None = None
        self.arrived: list[bytes | None] = [None] * len(self.slot)
        self.cmd_key, self.est_key = keys.cmd_key(args.ns, args.id), keys.estimate_key(args.ns, args.id)
        self.record = Recorder(record_dir / f"agent-{args.id}.mcap", chunked=False)

    def take(self, key: str, payload: bytes) -> int:
        """Keep one message for the period's call; its step (read, not yet checked)."""
        s = self.slot.get(key)
        if s is None:
            self.pose = payload
        else:
            self.arrived[s] = payload
        return self.step_of(payload)

    def estimate(self, k: int) -> bytes:
        return self.kernel.estimate(k)

    def step(self, k: int) -> tuple[bytes, bytes]:
        arrived = self.arrived
        out = self.kernel.period(k, self.pose, arrived)
        self.pose = None
        for s in range(len(arrived)):
            arrived[s] = None
        return out

    def close(self) -> None:
        self.record.close()


class RecordRobotWork:
    """``--work record``, one robot: the plain pattern's payloads, recorded as ``--work core`` records its own
    (no decoding, no step, no encoding): the floor a cheaper decode + step + encode can approach."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        from bus.recording import Recorder

        self.cmd_bytes, self.est_bytes = args.cmd_bytes, args.estimate_bytes
        self.cmd_key, self.est_key = keys.cmd_key(args.ns, args.id), keys.estimate_key(args.ns, args.id)
        self.record = Recorder(record_dir / f"agent-{args.id}.mcap", chunked=False)

    def take(self, key: str, payload: bytes) -> int:
        return _step_of(payload)

    def estimate(self, k: int) -> bytes:
        return _payload(k, self.est_bytes)

    def step(self, k: int) -> tuple[bytes, bytes]:
        return _payload(k, self.cmd_bytes), _payload(k + 1, self.est_bytes)

    def close(self) -> None:
        self.record.close()


class WorldWork:
    """``--work core``, the world: decode the commands, step the point bodies, encode and record a tick."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        import numpy as np

        from bus import wire
        from bus.recording import Recorder
        from world.physics import World

        self.np, self.wire = np, wire
        self.sc = sc = _work_scenario(args.n, args.steps, args.dt)
        self.n = sc.n_agents
        self.world = World(sc.initial_positions, robot="point", initial_headings=np.zeros(self.n), dim=sc.dim)
        self.robot = {keys.cmd_key(args.ns, i): i for i in range(1, self.n + 1)}
        self.u = np.zeros((self.n, sc.dim))
        self.record = Recorder(record_dir / "world.mcap", chunked=False)

    def take(self, key: str, payload: bytes) -> int:
        i = self.robot[key]
        msg = self.wire.decode_cmd(payload, sender=i, n_agents=self.n, dim=self.sc.dim)
        self.u[i - 1] = msg["u"]
        return int(msg["step"])

    def tick(self, k: int) -> tuple[list[bytes], bytes, bytes]:
        """Step k's poses, truth and tick (after the bodies moved with the commands of k - 1)."""
        if k > 0:
            self.world.step(self.u, self.sc.dt)
        sc, t = self.sc, self.sc.time(k)
        x, theta = self.world.positions(), self.world.headings()
        return (self.wire.encode_poses(k, t, sc.measured(x, k), theta), self.wire.encode_truth(k, t, x, theta),
                self.wire.encode_tick(k, t))

    def close(self) -> None:
        self.record.close()


class FastWorldWork(WorldWork):
    """``--work fast``, the world: the commands and poses in the fixed layout (:class:`benchmarks._kernel.FastWorld`);
    the bodies, the noise and the records as ``--work core``."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        from benchmarks._kernel import FastWorld

        super().__init__(args, record_dir)
        self.fast = FastWorld(self.sc)

    def take(self, key: str, payload: bytes) -> int:
        return self.fast.command_in(self.robot[key], payload)

    def tick(self, k: int) -> tuple[list[bytes], bytes, bytes]:
        if k > 0:
            self.world.step(self.fast.commands(), self.sc.dt)
        x, theta = self.world.positions(), self.world.headings()
        return self.fast.encode(k, self.sc.measured(x, k), x, theta)


class RecordWorldWork:
    """``--work record``, the world: the plain pattern's payloads, recorded as ``--work core`` records them."""

    def __init__(self, args: argparse.Namespace, record_dir: Path) -> None:
        from bus.recording import Recorder

        self.args = args
        self.record = Recorder(record_dir / "world.mcap", chunked=False)

    def take(self, key: str, payload: bytes) -> int:
        return _step_of(payload)

    def tick(self, k: int) -> tuple[list[bytes], bytes, bytes]:
        a = self.args
        return [_payload(k, a.pose_bytes)] * a.n, _payload(k, a.truth_bytes), _payload(k, a.tick_bytes)

    def close(self) -> None:
        self.record.close()


# ----------------------------------------------------------------------------- the processes
def world(args: argparse.Namespace, session: zenoh.Session) -> dict[str, Any]:
    ns, n, steps = args.ns, args.n, args.steps
    cc = zenoh.CongestionControl.BLOCK if args.clock == "sim" else zenoh.CongestionControl.DROP
    poses = [session.declare_publisher(keys.pose_key(ns, i), congestion_control=cc) for i in range(1, n + 1)]
    truth = session.declare_publisher(keys.truth_key(ns), congestion_control=cc)
    tick = session.declare_publisher(keys.tick_key(ns), congestion_control=cc)
    cmd_keys = [keys.cmd_key(ns, i) for i in range(1, n + 1)]
    inbox = Inbox()
    rings = Rings(session, cmd_keys) if args.inbox == "ring" else None
    subs = [] if rings else [session.declare_subscriber(k, _cb(inbox)) for k in cmd_keys]
    work: WorldWork | RecordWorldWork | None = None
    if args.work != "none":
        work = {"record": RecordWorldWork, "core": WorldWork, "core-fdi": WorldWork, "fast": FastWorldWork,
                "cy": FastWorldWork}[args.work](
            args, Path(args.record_dir))
    pose_keys = [keys.pose_key(ns, i) for i in range(1, n + 1)]
    truth_key, tick_key = keys.truth_key(ns), keys.tick_key(ns)
    control = Control(session, ns, "world", [f"agent/{i}" for i in range(1, n + 1)])
    start = control.start()
    t0 = start["t0"]
    got = 0

    def step_of(key: str, payload: bytes) -> int:
        return _step_of(payload) if work is None else work.take(key, payload)

    def publish(k: int) -> None:
        if work is None:
            pose = _payload(k, args.pose_bytes)
            for p in poses:
                p.put(pose)
            truth.put(_payload(k, args.truth_bytes))
            tick.put(_payload(k, args.tick_bytes))
            return
        each, truth_msg, tick_msg = work.tick(k)
        rec = work.record
        for p, key, payload in zip(poses, pose_keys, each, strict=True):
            p.put(payload)
            rec.append(key, payload, flush=False)
        truth.put(truth_msg)
        rec.append(truth_key, truth_msg, flush=False)
        tick.put(tick_msg)
        rec.append(tick_key, tick_msg)

    for k in range(steps + 1):
        if args.clock == "real":
            _sleep_until(t0 + k * args.dt)
            if rings:
                for key, payload, _att, _t in rings.drain():
                    step_of(key, payload)
                    got += 1
            while True:  # what the robots sent since the last tick (the runtime takes the newest per robot)
                try:
                    key, payload, _att, _t = inbox.q.get_nowait()
                    step_of(key, payload)
                    got += 1
                except queue.Empty:
                    break
        publish(k)
        if k == steps or args.clock == "real":
            continue
        if rings:
            for key in cmd_keys:  # in order on each key: take until this step's
                while step_of(key, rings.take(key)[1]) < k:
                    pass
                got += 1
            continue
        need = n
        while need:
            key, payload, _att, _t = inbox.q.get(timeout=WAIT_TIMEOUT_S)
            if step_of(key, payload) == k:
                need -= 1
                got += 1
    control.wait_stop()
    del subs
    if rings:
        rings.undeclare()
    if work is not None:
        work.close()
    return {"role": "world", "commands": got, **_cpu()}


def robot(args: argparse.Namespace, session: zenoh.Session) -> dict[str, Any]:
    ns, me, steps = args.ns, args.id, args.steps
    cc = zenoh.CongestionControl.BLOCK if args.clock == "sim" else zenoh.CongestionControl.DROP
    cmd = session.declare_publisher(keys.cmd_key(ns, me), congestion_control=cc)
    est = session.declare_publisher(keys.estimate_key(ns, me), congestion_control=cc)
    inbox = Inbox()
    pose_key = keys.pose_key(ns, me)
    wanted = [pose_key, *(keys.estimate_key(ns, j) for j in args.neighbours)]
    rings = Rings(session, wanted) if args.inbox == "ring" else None
    subs = [] if rings else [session.declare_subscriber(k, _cb(inbox)) for k in wanted]
    work: RobotWork | FastRobotWork | RecordRobotWork | None = None
    if args.work != "none":
        work = {"record": RecordRobotWork, "core": RobotWork, "core-fdi": RobotWork, "fast": FastRobotWork,
                "cy": FastRobotWork}[args.work](
            args, Path(args.record_dir))
    control = Control(session, ns, f"agent/{me}", ["world", *(f"agent/{j}" for j in args.neighbours)])
    start = control.start()
    t0 = start["t0"]
    latencies: list[float] = []
    missed = 0

    def take(item: tuple[str, bytes, bytes | None, int]) -> int:
        """Note the latency of an estimate; the message's step (--work core: decoded and checked)."""
        key, payload, att, recv_ns = item
        if key != pose_key and att is not None and len(att) == 8:
            latencies.append((recv_ns - STEP.unpack(att)[0]) / 1e3)
        return _step_of(payload) if work is None else work.take(key, payload)

    def put_estimate(k: int, payload: bytes | None = None) -> None:
        if work is None:
            est.put(_payload(k, args.estimate_bytes), attachment=STEP.pack(time.time_ns()))
            return
        payload = work.estimate(k) if payload is None else payload
        est.put(payload, attachment=STEP.pack(time.time_ns()))
        work.record.append(work.est_key, payload)

    def put_step(k: int) -> None:
        """Command k and estimate k + 1, back to back (--work core: stepped, encoded, recorded)."""
        if work is None:
            cmd.put(_payload(k, args.cmd_bytes))
            put_estimate(k + 1)
            return
        cmd_msg, est_msg = work.step(k)
        cmd.put(cmd_msg)
        work.record.append(work.cmd_key, cmd_msg, flush=False)  # the estimate's record write flushes both
        put_estimate(k + 1, est_msg)

    phases: list[tuple[int, int]] | None = None
    if args.clock == "sim" and rings:
        put_estimate(0)
        for k in range(steps):
            for key in wanted:  # each key in order: take until this step's (one wake-up per awaited message)
                while take(rings.take(key)) < k:
                    pass
            put_step(k)
    elif args.clock == "sim":
        put_estimate(0)
        early: dict[int, int] = {}  # messages of a later step, counted ahead
        for k in range(steps):
            need = 1 + len(args.neighbours) - early.pop(k, 0)
            while need:
                s = take(inbox.q.get(timeout=WAIT_TIMEOUT_S))
                if s == k:
                    need -= 1
                elif s > k:
                    early[s] = early.get(s, 0) + 1
            put_step(k)
    else:
        phase = args.phase
        # $BARE_PHASES set: the main thread's CPU a period in taking what arrived and in putting the step
        phases = [] if os.environ.get(PHASES_ENV) else None
        k = 0
        while k < steps:
            slot = t0 + (k + phase) * args.dt
            _sleep_until(slot)
            late = int((time.time() - slot) / args.dt)
            if late >= 1:
                missed += late
                k = min(k + late, steps - 1)
                slot = t0 + (k + phase) * args.dt
            c0 = time.thread_time_ns() if phases is not None else 0
            if rings:
                for item in rings.drain():
                    take(item)
            while True:
                try:
                    take(inbox.q.get_nowait())
                except queue.Empty:
                    break
            c1 = time.thread_time_ns() if phases is not None else 0
            put_step(k)
            if phases is not None:
                phases.append((c1 - c0, time.thread_time_ns() - c1))
            if time.time() > slot + 0.5 * args.dt:
                missed += 1
            k += 1
    control.wait_stop()
    del subs
    if rings:
        rings.undeclare()
    if work is not None:
        work.close()
    out = {"role": f"robot {me}", "latency_us": _percentiles(latencies), "deadline_missed": missed,
           "received_estimates": len(latencies), **_cpu()}
    if phases:
        out["phases_us"] = {"take": statistics.fmean(a for a, _ in phases) / 1e3,
                            "step_put": statistics.fmean(b for _, b in phases) / 1e3, "periods": len(phases)}
    return out


def recorder(args: argparse.Namespace, session: zenoh.Session) -> dict[str, Any]:
    ns, n = args.ns, args.n
    inbox = Inbox()
    # --record world: what a design with a local record per process would leave on the network (the
    # recorder hears the world's tick and truth only; each process would append its own puts to a file)
    pattern = f"{ns}/**" if args.record == "all" else f"{ns}/world/*"
    ring = args.inbox == "ring"
    sub = session.declare_subscriber(pattern, zenoh.handlers.RingChannel(16384) if ring else inbox)

    def get(timeout: float) -> tuple[str, bytes, bytes | None, int]:
        """The next sample: from the queue, or (--inbox ring) polled from Zenoh's ring every 2 ms."""
        if not ring:
            return inbox.q.get(timeout=timeout)
        end = time.monotonic() + timeout
        while (sample := sub.handler.try_recv()) is None:
            if time.monotonic() > end:
                raise queue.Empty
            time.sleep(0.002)
        return Rings._item(sample)

    ready: set[str] = set()
    all_ready = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            ready.add(str(sample.key_expr))
            if len(ready) >= n + 1:
                all_ready.set()

    tokens = session.liveliness().declare_subscriber(f"{ns}/ready/**", on_token, history=True)
    if not all_ready.wait(READY_TIMEOUT_S):
        raise SystemExit(f"bare recorder: only {len(ready)} of {n + 1} processes ready")
    time.sleep(SETTLE_S)
    control = session.declare_publisher(f"{ns}/control", congestion_control=zenoh.CongestionControl.BLOCK)
    control.put(json.dumps({"t0": time.time() + START_LEAD_S}).encode())
    tick_key = keys.tick_key(ns)
    ticks: list[int] = []
    deliveries = 0
    deadline = time.monotonic() + args.timeout
    while len(ticks) < args.steps + 1:
        try:  # a stalled pattern (a robot gave up after WAIT_TIMEOUT_S) ends the recording too
            key, payload, _att, recv_ns = get(min(3 * WAIT_TIMEOUT_S, max(0.0, deadline - time.monotonic())))
        except queue.Empty:
            break
        deliveries += 1
        if key == tick_key:
            ticks.append(recv_ns)
    control.put(json.dumps({"stop": True}).encode())
    time.sleep(0.2)  # the last commands and estimates, still on their way, are counted too
    while True:
        try:
            get(0.0)
            deliveries += 1
        except queue.Empty:
            break
    sub.undeclare()
    tokens.undeclare()
    return {"role": "recorder", "ticks": ticks, "deliveries": deliveries, **_cpu()}


def child_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="bare.py child")
    p.add_argument("role", choices=("world", "robot", "recorder"))
    p.add_argument("--ns", required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--clock", choices=("sim", "real"), required=True)
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--id", type=int, default=0)
    p.add_argument("--phase", type=float, default=0.0)
    p.add_argument("--neighbours", type=lambda s: [int(v) for v in s.split(",") if v], default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--no-gossip", action="store_true")
    p.add_argument("--timeout", type=float, default=600.0)
    p.add_argument("--record", choices=("all", "world"), default="all")
    p.add_argument("--inbox", choices=INBOXES, default="callback")
    p.add_argument("--work", choices=WORKS, default="none")
    p.add_argument("--record-dir", default=".")
    for name in ("pose", "truth", "tick", "cmd", "estimate"):
        p.add_argument(f"--{name}-bytes", type=int, default=64)
    args = p.parse_args(argv)
    net = NetOptions(namespace=args.ns, listen=tuple(args.listen), connect=tuple(args.connect),
                     gossip=not args.no_gossip)
    with open_session(net) as session:
        out = {"world": world, "robot": robot, "recorder": recorder}[args.role](args, session)
    print(json.dumps(out), flush=True)
    return 0


# ----------------------------------------------------------------------------- the driver
def message_sizes(n_agents: int, dim: int = 2) -> dict[str, int]:
    """The byte sizes of the runtime's messages of one step (the wire encoders' own output)."""
    import numpy as np

    from bus import wire

    x = np.zeros((n_agents, dim))
    return {
        "pose": len(wire.encode_pose(n_agents, 123456, 6172.8, [1.234567, -2.345678], 0.5)),
        "truth": len(wire.encode_truth(123456, 6172.8, x, np.zeros(n_agents))),
        "tick": len(wire.encode_tick(123456, 6172.8)),
        "cmd": len(wire.encode_cmd(n_agents, 123456, 6172.8, [0.123456, -0.234567])),
        "estimate": len(wire.encode_estimate(n_agents, 123456, 6172.8, 3, x)),
    }


@dataclass
class BareResult:
    n_agents: int
    clock: str
    steps: int
    ok: bool = False
    error: str = ""
    wall_s: float = float("nan")
    ticks: list[int] = field(default_factory=list)
    procs: dict[str, dict[str, Any]] = field(default_factory=dict)  # role -> its exit line

    @property
    def run_s(self) -> float:
        return (self.ticks[-1] - self.ticks[0]) / 1e9 if len(self.ticks) > 1 else float("nan")

    @property
    def steps_per_s(self) -> float:
        return (len(self.ticks) - 1) / self.run_s if len(self.ticks) > 1 else float("nan")

    def robots(self) -> list[dict[str, Any]]:
        return [v for k, v in self.procs.items() if k.startswith("robot")]


def run_bare(n_agents: int, steps: int, clock: str, neighbours: Mapping[int, Sequence[int]], *,
             dt: float = 0.05, links: str = "mesh", ns: str | None = None, timeout_s: float = 600.0,
             dim: int = 2, record: str = "all", inbox: str = "callback", work: str = "none",
             repo: Path = REPO) -> BareResult:
    """Run the pattern once (recorder, world, N robots, each its own process); collect their exit lines.
    ``work``: ``"core"`` for the pattern that also does a step's work (module docstring). ``repo``: the checkout
    whose ``benchmarks.bare`` and project the children run (``--ab --base``: another commit's)."""
    if work == "cy" and _compiled_kernel() is None:  # each child would fail alone, the others wait for it
        raise ValueError(f"--work cy: no compiled _kernel_cy in ${KERNEL_DIR_ENV} "
                         f"({os.environ.get(KERNEL_DIR_ENV, 'unset')}); build it with "
                         "`python -m benchmarks._kernel_build DIR`")
    ns = ns or f"bare-{os.getpid()}-{time.monotonic_ns()}"
    res = BareResult(n_agents, clock, steps)
    sizes = message_sizes(n_agents, dim)
    common = ["--ns", ns, "--n", str(n_agents), "--steps", str(steps), "--clock", clock, "--dt", str(dt),
              "--timeout", str(timeout_s), "--record", record, "--inbox", inbox, "--work", work,
              *(a for k, v in sizes.items() for a in (f"--{k}-bytes", str(v)))]
    taken: set[int] = set()

    def endpoint() -> str:  # below the ephemeral range, every process its own (bus.net.listen_port)
        port = listen_port(taken)
        taken.add(port)
        return local_endpoint(port)

    rec_ep = endpoint()
    roles: list[tuple[str, list[str]]] = [("recorder", ["recorder", "--listen", rec_ep])]
    if links == "mesh":  # every process dials the recorder; gossip links the rest pairwise
        roles.append(("world", ["world", "--connect", rec_ep]))
        for i in range(1, n_agents + 1):
            roles.append((f"robot {i}", ["robot", "--id", str(i), "--connect", rec_ep]))
    else:  # neighbours: each listens; dials the recorder, the world and its lower-id neighbours
        eps = {i: endpoint() for i in range(0, n_agents + 1)}  # 0: the world
        roles.append(("world", ["world", "--listen", eps[0], "--connect", rec_ep, "--no-gossip"]))
        for i in range(1, n_agents + 1):
            dial = [rec_ep, eps[0], *(eps[j] for j in neighbours[i] if j < i)]
            roles.append((f"robot {i}", ["robot", "--id", str(i), "--listen", eps[i], "--no-gossip",
                                         *(a for e in dial for a in ("--connect", e))]))
    procs: list[tuple[str, subprocess.Popen[bytes], Any]] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bare_") as tmp:
        try:
            for role, argv in roles:
                extra: list[str] = []
                if argv[0] == "robot":
                    i = int(argv[2])
                    extra = ["--neighbours", ",".join(map(str, neighbours[i])),
                             "--phase", str(default_phase(i, n_agents))]
                out = open(Path(tmp) / f"{role}.out", "w+b")  # noqa: SIM115 - closed below
                proc = subprocess.Popen([sys.executable, "-m", "benchmarks.bare", "--child", *argv, *common,
                                         *extra, "--record-dir", tmp], cwd=repo, stdout=out, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL)
                procs.append((role, proc, out))
            deadline = time.monotonic() + timeout_s
            for _role, proc, _out in procs:
                proc.wait(max(0.1, deadline - time.monotonic()))
            res.ok = all(p.returncode == 0 for _r, p, _o in procs)
        except subprocess.TimeoutExpired:
            res.error = f"timed out after {timeout_s:g} s"
        finally:
            for _role, proc, _out in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            res.wall_s = time.perf_counter() - start
            for role, proc, out in procs:
                out.seek(0)
                text = out.read().decode(errors="replace")
                out.close()
                lines = [ln for ln in text.splitlines() if ln.startswith("{")]
                if lines:
                    res.procs[role] = json.loads(lines[-1])
                elif not res.error:
                    res.error = f"{role} exited {proc.returncode}: {text.strip().splitlines()[-1:] or '(no output)'}"
                    res.ok = False
    res.ticks = res.procs.get("recorder", {}).get("ticks", [])
    if res.ok and len(res.ticks) != steps + 1:
        res.ok, res.error = False, f"the recorder saw {len(res.ticks)} of {steps + 1} ticks"
    return res


# ----------------------------------------------------------------------------- --ab: bare, core and fast, interleaved
AB_LABEL = {"none": "bare", "record": "bare + records", "core": "core", "core-fdi": "core + fdi", "fast": "fast",
            "cy": "cy"}


def _period_costs(n: int, reps: int = 300) -> dict[str, tuple[float, float]]:
    """One robot's period of work (decode two estimates and a pose, step, encode command and estimate) in this
    process, ``--work core`` against ``--work fast``: us hot (back to back) and cold (after a pass over 32 MB)."""
    import numpy as np

    from benchmarks import _kernel as kn
    from benchmarks._common import RobotStepWork
    from bus import wire

    sc = _work_scenario(n, reps + 1, 0.05)
    rng = np.random.default_rng(1)
    nb, me = sorted({2, n}), 1
    arrays = {j: rng.normal(size=(n, 2)) for j in nb}
    evict = np.zeros(4 << 20)
    out: dict[str, tuple[float, float]] = {}
    compiled = _compiled_kernel()
    for work in ("core", "fast", *(("cy",) if compiled is not None else ())):
        if work == "core":
            core, xs = RobotStepWork(sc, me), [sc.initial_estimate_array()[0]]
            msgs = [[wire.encode_pose(me, k, sc.time(k), [0.1, 0.2], 0.0),
                     *(wire.encode_estimate(j, k, sc.time(k), 0, arrays[j]) for j in nb)] for k in range(reps)]

            def period(k: int, m: list[bytes], core: RobotStepWork = core, xs: list[Any] = xs) -> None:
                _, pos = core.decode_pose(m[0])
                got = [core.decode_estimate(j, p).array for j, p in zip(nb, m[1:], strict=True)]
                xs[0], u = core.step(xs[0], got, pos, core.desired(k))
                core.encode_cmd(k, u)
                core.encode_estimate(k + 1, xs[0])
        else:
            fast = kn.FastRobot(sc, me, nb) if work == "fast" else compiled.CyRobot(sc, me, nb)
            msgs = [[kn.POSE.pack(kn.VERSION, kn.KIND_POSE, 0, me, k, sc.time(k), 0.1, 0.2, 0.0),
                     *(kn.encode_estimate(j, k, sc.time(k), arrays[j]) for j in nb)] for k in range(reps)]

            def period(k: int, m: list[bytes], fast: kn.FastRobot = fast) -> None:
                fast.period(k, m[0], m[1:])
        hot: list[float] = []
        cold: list[float] = []
        for k in range(reps):  # every 10th period after a pass over 32 MB, the others back to back
            if k % 10 == 0:
                evict += 1.0
            t0 = time.perf_counter()
            period(k, msgs[k])
            (cold if k % 10 == 0 else hot).append(time.perf_counter() - t0)
        out[work] = (statistics.median(hot) * 1e6, statistics.median(cold) * 1e6)
    return out


def _label(work: str) -> str:
    """A pattern's name in the tables; ``WORK@base``: ``--work WORK`` run from the ``--base`` checkout."""
    name, _, where = work.partition("@")
    return AB_LABEL[name] + (" (base)" if where else "")


def _base_period_costs(base: Path, n: int) -> dict[str, tuple[float, float]]:
    """:func:`_period_costs` of the ``--base`` checkout, in a process of its own there."""
    code = ("import json, sys; from benchmarks.bare import _period_costs; "
            f"print(json.dumps(_period_costs({int(n)})))")
    out = subprocess.run([sys.executable, "-c", code], cwd=base, capture_output=True, text=True, check=True)
    return {k: (v[0], v[1]) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def ab_main(tries: int, rt_seconds: float, sizes: Sequence[int], works: Sequence[str],
            real_sizes: Sequence[int] | None = None, base: Path | None = None) -> int:
    """``--ab``: the plain pattern, ``--work core`` and ``--work fast`` interleaved in one invocation (the order
    rotated every try): lockstep steps/s and CPU per step at each ring size, and at 20 Hz each robot's CPU per
    period (from ``/proc``, between the first and the last tick); every try printed, then the medians.
    ``base``: a checkout of another commit; a pattern ``WORK@base`` runs its children from there."""
    from benchmarks._common import machine_header
    from benchmarks.bench_runtime import ProcCpu

    print("\n".join(["# bare.py --ab: the work itself (issue 30, target 3)", "", *machine_header()]), flush=True)
    print("| clock | N | try | pattern | steps/s | all processes CPU ms a step | robot CPU ms a period (median) | "
          "(mean) | world CPU ms a period | missed % | load avg 1 min |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    got: dict[tuple[str, int, str], list[dict[str, float]]] = {}
    tag = f"bare-ab-{os.getpid()}"
    for t in range(tries):
        for clock in ("sim", "real"):
            for n in (sizes if clock == "sim" or real_sizes is None else real_sizes):
                steps = (600 if n <= 5 else 200) if clock == "sim" else int(round(rt_seconds / 0.05))
                order = [*works[t % len(works):], *works[:t % len(works)]]
                for work in order:
                    ns = f"{tag}/{t}/{clock}/{n}/{work}"
                    procs = ProcCpu(ns)
                    name, _, where = work.partition("@")
                    with procs:
                        r = run_bare(n, steps, clock, ring_neighbours(n), links="neighbours", ns=ns, inbox="ring",
                                     work=name, repo=base if where and base is not None else REPO)
                    cpu = procs.per_second(r.ticks[0], r.ticks[-1]) if len(r.ticks) > 1 else {}
                    rate = r.steps_per_s if clock == "sim" else 20.0
                    robots = [v for k, v in cpu.items() if k.startswith("robot")]
                    row = {"steps_s": r.steps_per_s if r.ok else math.nan,
                           "all_ms": 1e3 * sum(cpu.values()) / rate if cpu else math.nan,
                           "robot_ms": 1e3 * statistics.median(robots) / rate if robots else math.nan,
                           # the mean too: /proc counts 10 ms ticks, so over 10 s one robot's figure moves in
                           # steps of 0.05 ms a period and the median keeps that step
                           "robot_mean_ms": 1e3 * statistics.fmean(robots) / rate if robots else math.nan,
                           "world_ms": 1e3 * cpu.get("world", math.nan) / rate,
                           "missed": (100.0 * sum(x["deadline_missed"] for x in r.robots()) / (n * steps)
                                      if r.robots() else math.nan),
                           "load": os.getloadavg()[0]}
                    got.setdefault((clock, n, work), []).append(row)
                    print(f"| {clock} | {n} | {t + 1} | {_label(work)}{'' if r.ok else ' (failed: ' + r.error + ')'}"
                          f" | {row['steps_s']:,.0f} | {row['all_ms']:.2f} | {row['robot_ms']:.3f} | "
                          f"{row['robot_mean_ms']:.3f} | "
                          f"{row['world_ms']:.3f} | {row['missed']:.2f} | {row['load']:.1f} |", flush=True)

    def med(clock: str, n: int, work: str, key: str) -> float:
        vals = [v[key] for v in got.get((clock, n, work), []) if not math.isnan(v[key])]
        return statistics.median(vals) if vals else math.nan

    print("\nMedians of the tries (core / bare and fast / bare: lockstep steps/s, target >= 0.8; robot CPU, "
          "target <= 1.2):\n")
    print(f"| clock | N | figure | {' | '.join(_label(w) for w in works)} | "
          f"{' | '.join(f'{_label(w)} / bare' for w in works[1:])} |")
    print(f"|---|---:|---|{'---:|' * (2 * len(works) - 1)}")
    def each(clock: str) -> Sequence[int]:
        return sizes if clock == "sim" or real_sizes is None else real_sizes

    for clock, key, what in (("sim", "steps_s", "steps/s"), ("sim", "all_ms", "all CPU ms a step"),
                             ("sim", "robot_ms", "robot CPU ms a step"), ("real", "robot_ms", "robot CPU ms a period"),
                             ("real", "robot_mean_ms", "robot CPU ms a period (mean over robots)"),
                             ("real", "world_ms", "world CPU ms a period"), ("real", "missed", "missed %")):
        for n in each(clock):
            vals = [med(clock, n, w, key) for w in works]
            ratios = " | ".join(f"{v / vals[0] if vals[0] else math.nan:.2f}" for v in vals[1:])
            print(f"| {clock} | {n} | {what} | {' | '.join(f'{v:.3f}' for v in vals)} | {ratios} |")
    print("\nOne robot's period of work in this process, us (two estimates, a pose, the step, two encodes):\n")
    print("| N | pattern | hot | cold |")
    print("|---:|---|---:|---:|")
    for n in sizes:
        for _ in range(3 if base is not None else 1):  # with a base: the two in turn, three times each
            for w, (hot, cold) in _period_costs(n).items():
                print(f"| {n} | {w} | {hot:.1f} | {cold:.1f} |")
            if base is not None:
                for w, (hot, cold) in _base_period_costs(base, n).items():
                    print(f"| {n} | {w} (base) | {hot:.1f} | {cold:.1f} |", flush=True)
    print(f"\nLoad average (1/5/15 min) at the end: {' / '.join(f'{v:.2f}' for v in os.getloadavg())}.", flush=True)
    return 0


def main() -> int:
    if "--ab" in sys.argv:
        q = argparse.ArgumentParser(description="bare, --work core and --work fast interleaved: a table")
        q.add_argument("--ab", action="store_true")
        q.add_argument("--tries", type=int, default=3)
        q.add_argument("--rt-seconds", type=float, default=20.0)
        q.add_argument("--sizes", type=lambda s: [int(v) for v in s.split(",") if v], default=[5, 20],
                       help="ring sizes, lockstep (and real time unless --real-sizes)")
        q.add_argument("--real-sizes", type=lambda s: [int(v) for v in s.split(",") if v], default=None,
                       help="ring sizes at 20 Hz, e.g. around N_max (default: --sizes)")
        q.add_argument("--base", type=Path, default=None,
                       help="a checkout of another commit (e.g. `git worktree add /tmp/base main`): the patterns "
                            "WORK@base of --works run their children from there")
        q.add_argument("--works", type=lambda s: [w for w in s.split(",") if w], default=None,
                       help="the patterns, in order, the first the reference (default: none,record,core,fast and "
                            "cy when built; with --base: none,record,core,core@base)")
        a = q.parse_args()
        works = a.works or (["none", "record", "core", "core@base"] if a.base is not None else
                            ["none", "record", "core", "fast"] + (["cy"] if _compiled_kernel() is not None else []))
        for w in works:
            name, _, where = w.partition("@")
            if name not in AB_LABEL or where not in ("", "base") or (where and a.base is None):
                q.error(f"--works: {w!r} is not a pattern ({', '.join(AB_LABEL)}, each optionally @base with --base)")
        return ab_main(a.tries, a.rt_seconds, a.sizes, works, a.real_sizes, a.base)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--clock", choices=("sim", "real"), default="sim")
    p.add_argument("--links", choices=("mesh", "neighbours"), default="mesh")
    p.add_argument("--record", choices=("all", "world"), default="all",
                   help="the recorder hears every put (as formation run's does), or only the world's tick and "
                        "truth (what a local record per process would leave on the network)")
    p.add_argument("--inbox", choices=INBOXES, default="callback",
                   help="callback: each sample through a Python callback into a queue (as formation run's "
                        "lockstep robots); ring: a Zenoh ring per key, taken on the main thread, no Python per "
                        "sample (as its real-time robots)")
    p.add_argument("--work", choices=WORKS, default="none",
                   help="none: the message pattern alone; core: each process also decodes, steps, encodes and "
                        "records what a step needs; core-fdi: core and the robots' fault detection (the paper's "
                        "[fdi] table); fast: the same work as core, fixed binary layout and one call; record: "
                        "the plain payloads recorded (module docstring)")
    args = p.parse_args()
    if args.n < 2 or args.steps < 1:
        p.error(f"--n must be >= 2 (a ring) and --steps >= 1, got --n {args.n} --steps {args.steps}")
    try:
        res = run_bare(args.n, args.steps, args.clock, ring_neighbours(args.n), links=args.links,
                       record=args.record, inbox=args.inbox, work=args.work)
    except ValueError as e:
        p.error(str(e))
    if not res.ok:
        print(f"bare pattern failed: {res.error}", file=sys.stderr)
        return 1
    robots = res.robots()
    cpu = [r["user_s"] + r["sys_s"] for r in robots]
    lat = [r["latency_us"] for r in robots if r.get("latency_us")]
    print(f"N = {args.n}, {args.clock}: {res.steps_per_s:,.0f} steps/s over {res.run_s:.2f} s; "
          f"robot CPU median {statistics.median(cpu):.2f} s; "
          f"latency p50 {statistics.median(v['p50'] for v in lat) / 1e3:.2f} ms, "
          f"p99 {statistics.median(v['p99'] for v in lat) / 1e3:.2f} ms (median robot); "
          f"missed {sum(r['deadline_missed'] for r in robots)}")
    return 0


if __name__ == "__main__":
    try:
        if len(sys.argv) > 1 and sys.argv[1] == "--child":
            sys.exit(child_main(sys.argv[2:]))
        sys.exit(main())
    except KeyboardInterrupt:  # the driver's finally has killed the children
        print("bare.py: interrupted", file=sys.stderr)
        sys.exit(130)
