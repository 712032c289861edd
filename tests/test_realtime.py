"""Real time that keeps its periods: the robots' priority, a late robot's catch-up and shed backlog, the
overload line's machine figures, and start-up in waves (issue 30)."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import zenoh
from e2e_helpers import run_cli, unique_ns

from agents.node import CFS_WEIGHT, MAX_ROBOT_NICE, WORLD_HEADROOM, WORLD_SHARE_PER_ROBOT, Agent, catch_up, robot_nice
from bus.overload import overload_line
from bus.procstat import machine_steal, steal_share
from formation.runtime import children as children_mod
from formation.runtime.children import Children


def ring_text(n: int, duration: float) -> str:
    """A ring of n point robots on a circle 0.3 m apart (the benchmarks' real-time ring)."""
    edges = ", ".join(f"[{i}, {i % n + 1}]" for i in range(1, n + 1))
    half = 0.3 / (2 * math.sin(math.pi / n))
    return f"""name = "waves-{n}"
n_agents = {n}
dim = 2
duration = {duration}
dt = 0.05
seed = 1
[gains]
ko = 0.6
k1c = 0.5
k2c = 0.5
[topology]
directed = false
edges = [{edges}]
[centroid]
kind = "static"
point = [0.0, 0.0]
[formation]
kind = "circle"
radius = {half:.6f}
[initial]
random_box = [[{-half:.6f}, {-half:.6f}], [{half:.6f}, {half:.6f}]]
[world]
robot = "point"
"""


# --------------------------------------------------------------------------- catch-up
def test_an_on_time_wake_runs_its_own_step() -> None:
    assert catch_up(7, slot=10.0, now=10.0, dt=0.05, n_steps=100) == (7, 0)
    assert catch_up(7, slot=10.0, now=10.049, dt=0.05, n_steps=100) == (7, 0)  # late, but within its period
    assert catch_up(7, slot=10.0, now=9.9, dt=0.05, n_steps=100) == (7, 0)  # early (a short sleep)


def test_a_late_wake_runs_one_step_at_the_newest_slot_and_drops_the_ones_between() -> None:
    assert catch_up(7, slot=10.0, now=10.05, dt=0.05, n_steps=100) == (8, 1)
    assert catch_up(7, slot=10.0, now=10.26, dt=0.05, n_steps=100) == (12, 5)
    # never past the last step, whatever it missed
    assert catch_up(97, slot=10.0, now=11.01, dt=0.05, n_steps=100) == (99, 20)


# --------------------------------------------------------------------------- priorities
def test_few_robots_run_at_the_machines_own_priority() -> None:
    """Up to 20 robots on 2 cores want less than the machine has: nothing to protect the world from, and a
    niced robot would lose every contended slice to any other process of the machine."""
    assert [robot_nice(n, 2) for n in (1, 5, 10, 20)] == [0, 0, 0, 0]


def test_the_robots_nice_rises_with_n_and_keeps_the_world_its_share() -> None:
    niced = [robot_nice(n, 2) for n in range(1, 201)]
    assert niced == sorted(niced) and niced[-1] == MAX_ROBOT_NICE
    assert robot_nice(50, 2) < 15 and robot_nice(100, 2) >= 10  # measured: 15 costs N = 50, N = 100 needs it
    for n in (30, 50, 80, 100):
        w = CFS_WEIGHT[robot_nice(n, 2)]
        assert 2 * CFS_WEIGHT[0] / (CFS_WEIGHT[0] + n * w) >= WORLD_HEADROOM * WORLD_SHARE_PER_ROBOT * n
    assert robot_nice(50, 8) <= robot_nice(50, 2)  # more cores: less to protect
    assert robot_nice(50, None) == robot_nice(50, 1)


# --------------------------------------------------------------------------- the overload line
def test_the_overload_line_names_the_steal_time_where_there_is_one() -> None:
    line = overload_line("robot 3", 0.125, (6.5, 3.0, 1.0), 2, 0.031)
    assert line == ("robot 3: overloaded: missed 12 % of its periods over the last 2 s (load average 6.5 on "
                    "2 cores, CPU steal 3 %); the machine does not keep up")
    assert "(CPU steal 0 %)" in overload_line("world", 0.2, None, 2, 0.0)
    assert "steal" not in overload_line("world", 0.2, (1.0, 1.0, 1.0), 2)


def test_steal_share_between_two_readings() -> None:
    assert steal_share((100, 10_000), (150, 11_000)) == 0.05
    assert steal_share(None, (150, 11_000)) is None
    assert steal_share((100, 10_000), (100, 10_000)) is None  # no time went by
    now = machine_steal()
    if Path("/proc/stat").is_file():
        assert now is not None and 0 <= now[0] <= now[1]


# --------------------------------------------------------------------------- shedding the backlog
class _Ring:
    def __init__(self, samples: list[Any]) -> None:
        self.samples = samples

    def try_recv(self) -> Any:
        return self.samples.pop(0) if self.samples else None


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


def test_a_late_robot_takes_only_the_newest_sample_of_each_ring() -> None:
    agent = Agent.__new__(Agent)  # the method reads the rings only: no session needed
    taken: list[tuple[str, bytes]] = []
    put, delete = zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE

    def sample(p: bytes, kind: zenoh.SampleKind = put) -> Any:
        return SimpleNamespace(kind=kind, payload=_Payload(p), attachment=None)

    agent._polled = {
        1: ("pose", _Ring([sample(b"p1"), sample(b"p2"), sample(b"p3")]), 100,
            lambda b, t, a: taken.append(("pose", b))),
        2: ("est/2", _Ring([sample(b"e1"), sample(b"e2"), sample(b"", delete)]), 100,
            lambda b, t, a: taken.append(("est/2", b))),
        3: ("est/3", _Ring([sample(b"x" * 10), sample(b"y" * 200)]), 100,  # the newest is too large
            lambda b, t, a: taken.append(("est/3", b))),
        4: ("proximity", _Ring([sample(b"q1"), sample(b"q2")]), 100, None),  # no take: left for the mail
    }
    agent.shed, agent.rejected = 0, Counter()
    agent.label, agent.step = "robot 1", 7  # the first too large one is said in the log
    agent._shed_backlog()
    assert taken == [("pose", b"p3"), ("est/2", b"e2")]
    assert agent.shed == 2 + 1 + 1
    assert agent.rejected == Counter({"too_large": 1})
    assert len(agent._polled[4][1].samples) == 2


# --------------------------------------------------------------------------- start-up in waves
class _FakeChild:
    def __init__(self, name: str) -> None:
        self.name = name
        self.up = False

    def starting(self) -> bool:
        return not self.up


def test_start_up_spawns_a_wave_at_a_time_and_the_next_as_the_first_get_there(monkeypatch: Any) -> None:
    procs = Children(SimpleNamespace(sc=SimpleNamespace(n_agents=10)), lambda events: None)  # type: ignore[arg-type]
    procs.wave = 4
    spawned: list[int] = []

    def spawn_robot(i: int, **_: Any) -> None:
        spawned.append(i)
        procs.children[f"robot {i}"] = _FakeChild(f"robot {i}")  # type: ignore[assignment]

    monkeypatch.setattr(procs, "spawn_robot", spawn_robot)
    world = _FakeChild("world")
    procs.children["world"] = world  # type: ignore[assignment]
    procs.pending = children_mod.deque(range(1, 11))
    procs._starting = [world]  # type: ignore[list-item]
    procs.spawn_next()
    assert spawned == [1, 2, 3]  # the world is one of the wave
    procs.spawn_next()
    assert spawned == [1, 2, 3]  # nobody got there yet
    world.up = True
    procs.children["robot 2"].up = True  # type: ignore[attr-defined]
    procs.spawn_next()
    assert spawned == [1, 2, 3, 4, 5]
    for c in procs.children.values():
        c.up = True  # type: ignore[attr-defined]
    procs.spawn_next()
    assert spawned == list(range(1, 10))
    procs.children["robot 9"].up = True  # type: ignore[attr-defined]
    procs.spawn_next()
    assert spawned == list(range(1, 11)) and not procs.pending


@pytest.mark.e2e
@pytest.mark.timeout(150)
def test_thirty_robots_start_in_waves_within_the_startup_timeout(tmp_path: Path) -> None:
    """A real-time ring of 30 with the default flags on this machine: every process comes alive and gets
    ready (the timeout counts from the last that did) and the run completes; how the waves go is
    :func:`test_start_up_spawns_a_wave_at_a_time_and_the_next_as_the_first_get_there`."""
    spec = tmp_path / "ring30.toml"
    spec.write_text(ring_text(30, 2.0))
    out = tmp_path / "run"
    r = run_cli(["run", spec, "--out", out, "--clock", "real", "--robot", "point", "--no-figures",
                 "--namespace", unique_ns("waves")], timeout=140)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((out / "run.json").read_text())["state"] == "completed"
    status = json.loads((out / "status.json").read_text())
    assert len(status) == 30 and all(s["last_step"] >= 30 for s in status.values()), status
    logs = out / "logs"
    assert all((logs / f"agent_{i}.log").read_text().count(" step ") >= 1 for i in range(1, 31))


def test_a_history_forgets_every_step_below_its_window_also_the_skipped_ones() -> None:
    from bus.process import drop_before

    history = {k: f"m{k}" for k in (1, 2, 4, 7, 8, 11)}  # a real-time process skipped 3, 5, 6, 9, 10
    drop_before(history, 8)
    assert list(history) == [8, 11]
    drop_before(history, 8)  # nothing below: nothing dropped
    assert list(history) == [8, 11]
    drop_before(history, 100)
    assert history == {}
