"""End-to-end faults of `formation run`: a hostile peer, two runs side by side, signals, a killed robot, bad input.

Every test runs the real CLI as OS processes on loopback. A test that needs to
see the run from inside joins its Zenoh network with a peer of its own
(:func:`e2e_helpers.listening_peer`, which the run dials from its start)
and waits on liveliness tokens and ticks, never on a sleep. Lockstep runs of point robots equal the reference simulator
exactly, so "the result is unchanged" is checked against ``formation.sim.simulator``.
"""

from __future__ import annotations

import ast
import json
import os
import random
import re
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from e2e_helpers import (
    FormationProcess,
    TickWatch,
    alive_keys,
    cmdline,
    free_endpoint,
    listening_peer,
    processes_with_arg,
    read_json,
    read_status,
    reference_trace,
    rejections,
    run_args,
    run_cli,
    scenario_doc,
    still_running,
    unique_ns,
    wait_for_tokens,
    write_scenario,
)

from bus import keys, wire
from bus.liveliness import TokenWatch
from bus.recording import keys_in, read_recording
from experiment.scenario import load as load_scenario
from formation.results.metrics import formation_error
from formation.sim.simulator import Trace

STARTUP_S = 40.0  # spawning 5-6 Python processes on 2 busy cores
N = 4
DIM = 2




def assert_same_as_reference(out: Path, scenario: Path) -> None:
    got, ref = Trace.load(out / "trace.npz"), reference_trace(scenario)
    assert got.x.shape == ref.x.shape and got.xhat.shape == ref.xhat.shape
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9, err_msg="true positions differ")
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9, err_msg="estimates differ")


def world_log(out: Path) -> tuple[int, Counter[str]]:
    """``(queried commands, rejected by reason)`` from the world's last log line."""
    text = (out / "logs" / "world.log").read_text()
    found = re.findall(r"world: queried commands (\d+), watchdog stops \d+, rejected (\{[^}]*\})", text)
    assert found, f"no summary line in world.log:\n{text[-2000:]}"
    queried, rejected = found[-1]
    return int(queried), Counter(ast.literal_eval(rejected))


# --------------------------------------------------------------------------- a hostile peer

class Nemesis:
    """A foreign peer that publishes on a run's keys; it notes the ticks it saw when it started and stopped.

    Publishers use ``DROP`` congestion control, so the garbage never blocks us.
    The run's recording holds only what the team's own processes published (each
    records its own puts), never a foreign peer's: the fault window is taken from
    the ticks the nemesis saw (:attr:`marks`).
    """

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.session, self.ns = session, ns
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.sent: Counter[str] = Counter()
        self.marks: dict[str, dict[str, Any]] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP)
        pub.put(payload)
        self.sent[key] += 1

    def mark(self, event: str, **info: Any) -> None:
        self.marks[event] = info
        self.put(f"{self.ns}/nemesis", json.dumps({"event": event, **info}).encode())

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _estimate(j: int, **override: Any) -> dict[str, Any]:
    msg = {"v": 1, "kind": "estimate", "id": j, "step": 0, "t": 0.0, "epoch": 0,
           "shape": [N, DIM], "data": bytes(8 * N * DIM)}
    msg.update(override)
    return msg


def estimate_garbage(j: int, rng: random.Random, huge: bool) -> list[bytes]:
    """Everything robot j's neighbours must reject on ``<ns>/agent/<j>/estimate``."""
    nan_data = np.zeros((N, DIM))
    nan_data[1, 0] = np.nan
    limit = wire.estimate_max_bytes(N, DIM)
    out = [
        rng.randbytes(48),                                               # random bytes
        _pack(_estimate(j))[:-7],                                        # truncated msgpack
        _pack([1, 2, 3]),                                                # not a map
        _pack(_estimate(j, v=2)),                                        # schema
        _pack(_estimate(j, kind="pose")),                                # kind
        _pack({**_estimate(j), "evil": 1}),                              # extra field
        _pack(_estimate(j, id=True)),                                    # bool id
        _pack(_estimate(j, step=True)),                                  # bool step
        _pack(_estimate(j, step=-1)),                                    # negative step
        _pack(_estimate(j, t="now")),                                    # t not a number
        _pack(_estimate(j, shape=[N + 1, DIM], data=bytes(8 * (N + 1) * DIM))),  # wrong shape
        _pack(_estimate(j, data=bytes(8 * N * DIM - 8))),                # data too short
        # A far step, so that step_backwards (checked first) does not catch them.
        _pack(_estimate(j, step=10**9, data=nan_data.tobytes())),        # NaN
        _pack(_estimate(j, step=10**9, t=float("inf"))),                 # infinite t
        _pack(_estimate(j, id=j % N + 1)),                               # id != key's robot
        _pack(_estimate(j, id=0)),                                       # id out of range
        _pack(_estimate(j, id=N + 7)),                                   # id out of range
        _pack(_estimate(j, step=10**9)),                                 # valid, but far ahead
        bytes(limit + 1),                                                # just over the size limit
    ]
    if huge:
        out.append(rng.randbytes(5 * 2**20))                             # 5 MB
    return out


def _pose(i: int, **override: Any) -> dict[str, Any]:
    msg = {"v": 1, "kind": "pose", "id": i, "step": 0, "t": 0.0, "pos": [0.0, 0.0], "theta": 0.0}
    msg.update(override)
    return msg


def pose_garbage(i: int, rng: random.Random) -> list[bytes]:
    """Invalid messages on ``<ns>/world/pose/<i>`` (never a valid pose of robot i)."""
    return [
        rng.randbytes(40),
        _pack(_pose(i))[:-3],
        _pack(_pose(i, id=i % N + 1)),          # another robot's pose on i's key
        _pack(_pose(i, id=N + 3)),              # no such robot
        _pack(_pose(i, pos=[0.0, 0.0, 0.0])),   # 3 coordinates in 2-D
        _pack(_pose(i, pos=[float("nan"), 0.0])),
        _pack(_pose(i, theta=True)),
        _pack(_pose(i, kind="cmd")),
    ]


def _cmd(i: int, **override: Any) -> dict[str, Any]:
    msg = {"v": 1, "kind": "cmd", "id": i, "step": 0, "t": 0.0, "u": [0.0, 0.0]}
    msg.update(override)
    return msg


def cmd_garbage(i: int, rng: random.Random) -> list[bytes]:
    """Invalid messages on ``<ns>/agent/<i>/cmd`` (never a valid command)."""
    return [
        rng.randbytes(40),
        _pack(_cmd(i))[:-4],
        _pack(_cmd(i, u=[0.0, 0.0, 0.0])),      # 3 components in 2-D
        _pack(_cmd(i, u=[float("nan"), 0.0])),
        _pack(_cmd(i, id=N + 5)),
        _pack(_cmd(i, id=True)),
        _pack(_cmd(i, kind="pose")),
    ]


def attack_run(launch: Callable[..., FormationProcess], tmp_path: Path, scenario: Path,
               n_steps: int, attack: Callable[[Nemesis, int, int], None],
               start_at_tick: int = -1, pace: float = 0.03,
               clock: str = "sim") -> tuple[FormationProcess, Path, str]:
    """Run `scenario` (lockstep unless `clock`) while a foreign peer calls ``attack(nemesis, round, tick)``.

    The foreign peer also declares liveliness tokens of roles the run does not
    have. The attack starts once every robot's and the world's token is seen
    (and, if `start_at_tick` >= 0, that tick), goes on every `pace` s until the
    world's last tick, and is framed by ``garbage start`` / ``garbage stop``
    markers (:attr:`Nemesis.marks`). Returns the finished process, its output
    directory and its namespace; the marks are in ``DIR/../nemesis.json``.
    """
    ns, out = unique_ns("tg"), tmp_path / "run"
    with listening_peer(ns) as (session, endpoint):
        watch = TokenWatch(session, keys.token_pattern(ns, "alive"))
        ticks = TickWatch(session, ns)
        nemesis = Nemesis(session, ns)
        proc = launch(run_args(scenario, out, clock=clock, namespace=ns, connect=[endpoint]))
        # Tokens of processes the run does not know must not disturb its handshake.
        intruders = [session.liveliness().declare_token(f"{ns}/{kind}/{role}")
                     for kind in ("alive", "ready") for role in ("intruder", f"agent/{N + 9}")]
        try:
            wait_for_tokens(watch, alive_keys(ns, N), STARTUP_S, proc)
            if start_at_tick >= 0:
                ticks.wait_for_step(start_at_tick, STARTUP_S, proc)
            nemesis.mark("garbage start", tick=ticks.step)
            rounds = 0
            while proc.poll() is None and ticks.step < n_steps:
                attack(nemesis, rounds, ticks.step)
                rounds += 1
                try:  # pacing: wake early if the run ends
                    proc.wait(pace)
                except subprocess.TimeoutExpired:
                    pass
            nemesis.mark("garbage stop", tick=ticks.step, rounds=rounds)
            (tmp_path / "nemesis.json").write_text(json.dumps(nemesis.marks))
            proc.wait(120)
        finally:
            for token in intruders:
                token.undeclare()
            nemesis.close()
            ticks.close()
            watch.close()
    return proc, out, ns


def steps_under_attack(out: Path) -> int:
    """How many ticks went by between the nemesis's start and stop marks (``attack_run``)."""
    marks = json.loads((out.parent / "nemesis.json").read_text())
    return marks["garbage stop"]["tick"] - marks["garbage start"]["tick"]


@pytest.mark.e2e
@pytest.mark.timeout(120)
def test_garbage_from_a_foreign_peer_is_rejected_and_changes_nothing(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path, duration=20.0)
    n_steps = 400
    rng = random.Random(42)

    def attack(nemesis: Nemesis, rnd: int, _tick: int) -> None:
        i = rnd % N + 1  # one robot's keys per round keeps each mailbox far below its depth
        for payload in estimate_garbage(i, rng, huge=rnd in (0, 41, 82, 123)):
            nemesis.put(keys.estimate_key(nemesis.ns, i), payload)
        for payload in pose_garbage(i, rng):
            nemesis.put(keys.pose_key(nemesis.ns, i), payload)
        for payload in cmd_garbage(i, rng):
            nemesis.put(keys.cmd_key(nemesis.ns, i), payload)

    proc, out, ns = attack_run(launch, tmp_path, scenario, n_steps, attack)
    assert proc.poll() == 0, proc.describe()

    # The result is the reference simulator's, to the last bit.
    assert_same_as_reference(out, scenario)

    # The garbage overlapped the run: most of its steps lie inside the fault window.
    inside = steps_under_attack(out)
    assert inside > n_steps // 2, f"only {inside} steps ran under garbage"

    status = read_status(out)
    assert sorted(status) == [str(i) for i in range(1, N + 1)]
    for robot in status.values():
        assert robot["counters"]["missing"] == 0, robot  # no step ran short of a neighbour
    rejected = rejections(status)
    for reason in ("decode", "schema", "kind", "field", "shape", "nonfinite", "sender",
                   "id_range", "step_ahead", "too_large"):
        assert rejected[reason] > 0, f"no estimate rejected as {reason!r}: {dict(rejected)}"
    for reason in ("decode", "kind", "field", "shape", "nonfinite", "sender", "id_range"):
        assert rejected[f"pose_{reason}"] > 0, f"no pose rejected as {reason!r}: {dict(rejected)}"

    _, world_rejected = world_log(out)  # no command went missing: the trace equals the simulator's (above)
    for reason in ("decode", "kind", "field", "shape", "nonfinite", "id_range"):
        assert world_rejected[reason] > 0, f"no command rejected as {reason!r}: {dict(world_rejected)}"

    # The recording holds the team's own messages only (each process records what it puts): no garbage in it.
    recording = read_json(out / "run.json")["recording"]
    assert recording.get("bad_estimate", 0) == 0 and recording.get("bad_truth", 0) == 0, recording
    assert not any(m.key.endswith("/nemesis") for m in read_recording(out / "recording.mcap"))


@pytest.mark.e2e
@pytest.mark.timeout(120)
def test_garbage_commands_in_real_time_are_rejected_by_the_world(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """In real time the world takes the commands from Zenoh's queues once a period, not from callbacks:
    the same checks, in the same order, count every kind of bad command."""
    scenario = write_scenario(tmp_path, duration=8.0)
    rng = random.Random(7)

    def attack(nemesis: Nemesis, rnd: int, _tick: int) -> None:
        i = rnd % N + 1
        for payload in [*cmd_garbage(i, rng), b"\x00" * (wire.CMD_MAX_BYTES + 1)]:
            nemesis.put(keys.cmd_key(nemesis.ns, i), payload)

    proc, out, ns = attack_run(launch, tmp_path, scenario, 160, attack, pace=0.05, clock="real")
    assert proc.poll() == 0, proc.describe()
    _, world_rejected = world_log(out)
    for reason in ("decode", "kind", "field", "shape", "nonfinite", "id_range", "too_large"):
        assert world_rejected[reason] > 0, f"no command rejected as {reason!r}: {dict(world_rejected)}"
    # the first malformed command of each reason is said once in the log, with its key and what was wrong
    said = re.findall(r"world: dropped a message from robot \d+'s command key \((\w+)\): (.+) \(at step \d+; "
                      r"the next ones of this reason are only counted\)", (out / "logs" / "world.log").read_text())
    reasons = [r for r, _ in said]
    assert sorted(reasons) == sorted(set(reasons)) and set(reasons) == set(world_rejected), (said, world_rejected)
    assert all(detail for _, detail in said), said
    # The good commands still drove the bodies: the run ends where the simulator does.
    sc = load_scenario(str(scenario), robot="point")
    ref = formation_error(reference_trace(scenario).x, sc.desired(sc.times()))[-1]
    final = read_json(out / "summary.json")["final"]
    assert final["formation_error"] < ref + 0.05, (final, ref)


# Valid-looking forgeries, each of which once broke the run or its recorded trace:
FORGERIES = {
    # a far-future pose evicted the buffered poses (the robot died: "no pose for step k")
    "pose_far_ahead",
    # a command's id was not checked against its key: robot 1's key could drive robot 2
    "cmd_on_wrong_key",
    # an estimate the robots reject as step_backwards still overwrote the recorded trace
    "estimate_step_backwards",
}


def _forge(hole: str) -> Callable[[Nemesis, int, int], None]:
    def attack(nemesis: Nemesis, rnd: int, tick: int) -> None:
        ns = nemesis.ns
        if hole == "pose_far_ahead":  # one every ~1 ms: some land between a pose and its use
            nemesis.put(keys.pose_key(ns, 2), wire.encode_pose(2, 10**9, 0.0, [0.0, 0.0], 0.0))
        elif hole == "cmd_on_wrong_key":
            for step in range(max(tick, 0), max(tick, 0) + 20):
                nemesis.put(keys.cmd_key(ns, 1), wire.encode_cmd(2, step, 0.05 * step, [0.3, -0.3]))
        else:
            data = np.full((N, DIM), 9.0)
            nemesis.put(keys.estimate_key(ns, 3), wire.encode_estimate(3, 1, 0.05, 0, data))
    return attack


@pytest.mark.e2e
@pytest.mark.timeout(90)
@pytest.mark.parametrize("hole", sorted(FORGERIES))
def test_valid_looking_forgeries_are_rejected(launch: Callable[..., FormationProcess],
                                              tmp_path: Path, hole: str) -> None:
    scenario = write_scenario(tmp_path, duration=5.0)
    proc, out, _ = attack_run(launch, tmp_path, scenario, 100, _forge(hole), start_at_tick=5,
                              pace=0.001 if hole == "pose_far_ahead" else 0.03)
    assert proc.poll() == 0, proc.describe()
    assert_same_as_reference(out, scenario)


# --------------------------------------------------------------------------- namespaces

@pytest.mark.e2e
@pytest.mark.timeout(150)
def test_two_runs_in_one_zenoh_network_do_not_interfere(launch: Callable[..., FormationProcess],
                                                         tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    # Different seeds and starts: a message crossing over would change a result.
    # Long enough (600 lockstep steps) that the two runs overlap in time.
    sc_a = write_scenario(tmp_path / "a", duration=30.0, seed=3)
    sc_b = write_scenario(tmp_path / "b", duration=30.0, seed=11,
                          initial={"positions": [[0.5, 0.0], [1.5, 0.2], [1.8, 1.9], [0.1, 1.4]]})
    ns_a, ns_b = unique_ns("ta"), unique_ns("tb")
    ep_a, ep_b = free_endpoint(), free_endpoint()
    out_a, out_b = tmp_path / "a" / "run", tmp_path / "b" / "run"
    # A peer that only run A dials (it dials nobody itself) sees B's robots: the
    # networks did merge. It listens before the runs start, so it cannot miss them.
    with listening_peer(ns_a) as (session, peer):
        watch = TokenWatch(session, "*/alive/**")
        run_a = launch(run_args(sc_a, out_a, namespace=ns_a, listen=ep_a, connect=[peer]), name="a")
        # B's processes connect to A's endpoint: gossip then meshes both runs into one network.
        run_b = launch(run_args(sc_b, out_b, namespace=ns_b, listen=ep_b, connect=[ep_a]), name="b")
        try:
            wait_for_tokens(watch, alive_keys(ns_a, N), STARTUP_S, run_a, gone_counts=True)
            wait_for_tokens(watch, alive_keys(ns_b, N), STARTUP_S, run_b, gone_counts=True)
        finally:
            watch.close()

    for run, out, scenario, ns in ((run_a, out_a, sc_a, ns_a), (run_b, out_b, sc_b, ns_b)):
        assert run.wait(120) == 0, run.describe()
        assert_same_as_reference(out, scenario)
        recorded = keys_in(out / "recording.mcap")
        assert recorded, f"{out}: empty recording"
        foreign = [k for k in recorded if not k.startswith(ns + "/")]
        assert not foreign, f"{ns}'s recording holds other keys: {foreign[:10]}"
        for counters in (r["counters"] for r in read_status(out).values()):
            assert counters["rejected"] == {} and counters["missing"] == 0, counters


# --------------------------------------------------------------------------- signals and crashes

def start_and_wait_running(launch: Callable[..., FormationProcess], tmp_path: Path, clock: str,
                           duration: float) -> tuple[FormationProcess, str, Path, list]:
    """Start a run; return once its world ticks and every child is alive, with the children listed."""
    scenario = write_scenario(tmp_path, duration=duration)
    ns, out = unique_ns(f"t{clock}"), tmp_path / "run"
    with listening_peer(ns) as (session, endpoint):
        watch = TokenWatch(session, keys.token_pattern(ns, "alive"))
        ticks = TickWatch(session, ns)
        proc = launch(run_args(scenario, out, clock=clock, namespace=ns, connect=[endpoint]))
        try:
            wait_for_tokens(watch, alive_keys(ns, N), STARTUP_S, proc)
            ticks.wait_for_step(1, STARTUP_S, proc)
        finally:
            ticks.close()
            watch.close()
    children = proc.descendants()
    argv = [cmdline(c.pid) for c in children]
    assert len(children) == N + 1, f"expected the world and {N} robots, got {argv}"
    assert sum(a[1:3] == ["-m", "world"] for a in argv) == 1, argv  # spawned as `python -m world`
    assert sum(a[1:3] == ["-m", "agents"] and "--id" in a for a in argv) == N, argv  # `python -m agents --id i`
    assert all(a[a.index("--namespace") + 1] == ns for a in argv), argv
    return proc, ns, out, children


def assert_no_orphans(children: list, ns: str) -> None:
    left = still_running(children, timeout=5.0)
    assert not left, f"still running after the orchestrator exited: {[cmdline(p.pid) for p in left]}"
    strays = processes_with_arg("--namespace", ns)
    assert not strays, f"processes of the run still alive: {[cmdline(p.pid) for p in strays]}"


@pytest.mark.e2e
@pytest.mark.timeout(90)
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=["SIGINT", "SIGTERM"])
def test_a_signal_to_the_orchestrator_stops_everything_and_closes_the_recording(
        launch: Callable[..., FormationProcess], tmp_path: Path, signum: int, code: int) -> None:
    proc, ns, out, children = start_and_wait_running(launch, tmp_path, "real", duration=60.0)
    proc.proc.send_signal(signum)
    started = time.monotonic()
    assert proc.wait(30) == code, proc.describe()
    assert time.monotonic() - started < 20, "stopping took longer than the grace periods"
    if signum == signal.SIGINT:
        assert "interrupted" in proc.stderr(), proc.describe()
    assert_no_orphans(children, ns)

    # The children were stopped by the stop command, not killed.
    for i in range(1, N + 1):
        assert f"robot {i}: stop requested" in (out / "logs" / f"agent_{i}.log").read_text()
    assert "world: stop requested" in (out / "logs" / "world.log").read_text()

    reader = read_recording(out / "recording.mcap")
    recorded = Counter(m.key for m in reader)
    assert not reader.truncated, "the recording was not closed"
    assert recorded[keys.truth_key(ns)] >= 2 and recorded[keys.tick_key(ns)] >= 2, recorded


@pytest.mark.e2e
@pytest.mark.timeout(90)
def test_a_killed_robot_fails_the_run_and_is_named(launch: Callable[..., FormationProcess],
                                                   tmp_path: Path) -> None:
    proc, ns, out, children = start_and_wait_running(launch, tmp_path, "sim", duration=60.0)
    robot3 = [c for c in children if "--id" in (argv := cmdline(c.pid))
              and argv[argv.index("--id") + 1] == "3"]
    assert len(robot3) == 1, [cmdline(c.pid) for c in children]
    os.kill(robot3[0].pid, signal.SIGKILL)

    assert proc.wait(60) != 0, proc.describe()
    err = proc.stderr()
    assert "robot 3" in err, err
    assert re.search(r"exited with code (-9|137)\b", err), err
    assert "agent_3.log" in err, err
    tail = [line for line in (out / "logs" / "agent_3.log").read_text().splitlines() if line.strip()]
    assert all(line in err for line in tail[-5:]), (tail[-5:], err)
    assert_no_orphans(children, ns)


# --------------------------------------------------------------------------- bad input

@pytest.mark.e2e
@pytest.mark.timeout(60)
def test_bad_input_to_the_cli_fails_fast_and_says_why(tmp_path: Path) -> None:
    started = time.monotonic()
    r = run_cli(["run", "nonexistent.toml", "--out", tmp_path / "out1"], cwd=tmp_path)
    assert r.returncode != 0
    assert "nonexistent.toml" in r.stderr and "no such file" in r.stderr, r.stderr
    assert time.monotonic() - started < 15, "a missing file should fail before anything starts"
    assert not (tmp_path / "out1").exists()

    doc = scenario_doc(bogus_key=1)
    r = run_cli(["run", write_scenario(tmp_path / "typo.toml", doc), "--out", tmp_path / "out2"])
    assert r.returncode != 0 and "'bogus_key'" in r.stderr and "unknown key" in r.stderr, r.stderr
    assert not (tmp_path / "out2").exists()

    doc = scenario_doc(world={"robot": "point", "robto": "point"})
    r = run_cli(["run", write_scenario(tmp_path / "nested.toml", doc), "--out", tmp_path / "out3"])
    assert r.returncode != 0 and "'world.robto'" in r.stderr, r.stderr

    r = run_cli(["agent", "--id", "9", "paper"], timeout=30)
    assert r.returncode == 2, r.stderr
    assert "--id" in r.stderr and "robot 9" in r.stderr and "1..5" in r.stderr, r.stderr
