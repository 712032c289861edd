"""The fault kinds beyond drop, loss and delay: bursty loss, jitter, sensor faults and a lying robot.

Each is a pure function of the scenario's seed, so the simulator and every process agree; a lockstep run
with all of them equals the simulator of its replay.toml.
"""

from __future__ import annotations

import copy
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import FormationProcess, paper_with

from agents.node import Agent
from bus.mailbox import StepBuffer
from experiment.scenario import ScenarioError, dumps, load
from formation.sim.simulator import Trace, run_fdi, simulate
from topology.graph import Graph
from topology.schedule import LinkFault, Schedule, burst_lost, jitter_s

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

RING = Graph.from_edges(4, [[1, 2], [2, 3], [3, 4], [4, 1]])


def burst(link: tuple[int, int] = (1, 2), start: float = 0.0, end: float = 1e6, chain=(0.05, 0.3, 0.0, 1.0)):
    return LinkFault(link, start, end, "burst", burst=chain)


def test_a_bursty_link_loses_in_bursts_at_the_chains_stationary_rate() -> None:
    sched = Schedule(RING, faults=(burst(),))
    state = sched.state_at(1.0)
    lost = np.array([not state.delivered(1, 2, k, 7) for k in range(20000)])
    assert lost.mean() == pytest.approx(0.05 / 0.35, abs=0.02)  # the time the chain spends bad
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]
    assert runs.mean() == pytest.approx(1 / 0.3, rel=0.15)  # a bad spell lasts 1 / p_bad_to_good steps
    other = np.array([not state.delivered(2, 1, k, 7) for k in range(20000)])
    assert (lost != other).any()  # each direction has its own chain
    again = [burst_lost(7, (0.05, 0.3, 0.0, 1.0), 1, 2, k) for k in (19999, 5, 12000)]
    assert again == [bool(lost[19999]), bool(lost[5]), bool(lost[12000])]  # a pure function, in any order
    for k in range(0, 400, 7):  # the vectorized adjacency agrees with delivered
        a = state.adjacency(k, 7)
        assert bool(a[1, 0]) == state.delivered(1, 2, k, 7) and bool(a[0, 1]) == state.delivered(2, 1, k, 7)
    sure = Schedule(RING, faults=(burst(chain=(0.5, 0.5, 1.0, 1.0)),)).state_at(1.0)
    assert (1, 2) not in sure.effective_graph().edges  # always lost: as a drop for the graph conditions


def test_jitter_is_a_bounded_pure_delay_and_the_robot_takes_an_estimate_only_after_it() -> None:
    delays = [jitter_s(3, 1, 2, k, 40.0) for k in range(2000)]
    assert 0.0 <= min(delays) and max(delays) <= 0.040 and np.mean(delays) == pytest.approx(0.020, abs=0.002)
    assert jitter_s(3, 1, 2, 17, 40.0) == jitter_s(3, 1, 2, 17, 40.0) != jitter_s(3, 2, 1, 17, 40.0)
    box = StepBuffer(4, keep=10)
    arrived = {}
    for s in range(10, 15):
        box.put(s, np.zeros((4, 2)), 12)
        arrived[s] = int(s * 0.05 * 1e9)  # estimate s arrived at t = s dt
    fake = types.SimpleNamespace(_arrival={1: arrived}, inbox={1: box}, sc=types.SimpleNamespace(seed=3), i=2)
    now = 14 * 0.05 + 0.001  # 1 ms after estimate 14 arrived: it is still held back, an older one goes
    got = Agent._jittered_step(fake, 1, 14, 40.0, now)
    for s in range(14, got, -1):
        assert arrived[s] + jitter_s(3, 1, 2, s, 40.0) * 1e9 > now * 1e9
    assert arrived[got] + jitter_s(3, 1, 2, got, 40.0) * 1e9 <= now * 1e9
    assert Agent._jittered_step(fake, 1, 14, 40.0, 0.0) is None


def test_sensor_faults_are_seen_by_the_observers_not_by_the_truth() -> None:
    sc = paper_with(robot_faults=[
        {"agent": 2, "start": 40.0, "kind": "sensor_bias", "bias": [0.05, 0.0]},
        {"agent": 4, "start": 40.0, "end": 50.0, "kind": "noise_burst", "std": 0.05},
        {"agent": 5, "start": 40.0, "kind": "sensor_drift", "rate": [0.002, 0.0]}])
    x = np.zeros((5, 2))
    before, during = sc.measured(x, 700), sc.measured(x, 900)
    clean = paper_with().measured(x, 900)
    np.testing.assert_allclose(during[1] - clean[1], [0.05, 0.0], atol=1e-15)
    np.testing.assert_allclose(during[4] - clean[4], [0.002 * 5.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(before, paper_with().measured(x, 700))
    burst_noise = np.array([sc.measured(x, k)[3] - paper_with().measured(x, k)[3] for k in range(800, 1000)])
    assert burst_noise.std() == pytest.approx(0.05, rel=0.15)
    assert np.array_equal(sc.measured(x, 1100)[3], paper_with().measured(x, 1100)[3])  # the burst ended
    trace = simulate(sc)
    # the team believes robot 2 is 5 cm further +x than it is, so the truth ends 5 cm short of its place
    end = trace.x[-1]
    places = trace.sigma1_d[-1] + (load("paper").desired(60.0).offsets)
    assert end[1, 0] - places[1, 0] == pytest.approx(-0.05 * 4 / 5, abs=0.01)
    assert trace.xhat[-1, 1, 1, 0] - end[1, 0] == pytest.approx(0.05, abs=0.01)  # its own estimate holds the bias


def test_a_lie_reaches_the_neighbours_and_the_trace_but_not_the_liars_own_estimate() -> None:
    lie = [{"agent": 3, "start": 30.0, "end": 40.0, "kind": "lie", "offset": [0.1, 0.0], "blocks": [3, 1]}]
    sc = paper_with(robot_faults=lie)
    est = np.zeros((5, 2))
    np.testing.assert_array_equal(sc.published(est, 3, 500), est)  # before (25 s): the truth
    np.testing.assert_array_equal(sc.published(est, 3, 800), est)  # 40 s: it ended
    pub = sc.published(est, 3, 650)
    assert pub[2, 0] == 0.1 and pub[0, 0] == 0.1 and pub[1, 0] == 0.0 and est[2, 0] == 0.0
    assert np.array_equal(sc.published(est, 2, 650), est)  # robot 2 does not lie
    lying, honest = simulate(sc), simulate(paper_with())
    k = 600  # the lie starts at 30 s
    np.testing.assert_allclose(lying.xhat[k - 100:k, 2] - honest.xhat[k - 100:k, 2], 0.0, atol=1e-12)  # before
    assert abs(lying.xhat[k, 2, 2, 0] - honest.xhat[k, 2, 2, 0]) > 0.05  # the trace holds what robot 3 published
    assert np.abs(lying.x[k + 100] - honest.x[k + 100]).max() > 5e-3  # and the team moved on it


@pytest.mark.parametrize(("table", "message"), [
    ({"robot_faults": [{"agent": 2, "start": 1.0, "kind": "sensor_gremlin"}]}, "'robot_faults[0].kind' must be one of"),
    ({"robot_faults": [{"agent": 2, "start": 1.0, "kind": "sensor_bias"}]}, "'robot_faults[0].bias' is required"),
    ({"robot_faults": [{"agent": 2, "start": 1.0, "kind": "noise_burst", "std": 0.0}]}, "'robot_faults[0].std' must"),
    ({"robot_faults": [{"agent": 2, "start": 1.0, "kind": "lie", "offset": [0.1, 0.0], "blocks": [9]}]},
     "'robot_faults[0].blocks' names robot 9"),
    ({"faults": [{"link": [1, 2], "start": 1.0, "kind": "burst", "p_good_to_bad": 1.5, "p_bad_to_good": 0.1}]},
     "'faults[0].p_good_to_bad' must be in [0, 1]"),
    ({"faults": [{"link": [1, 2], "start": 1.0, "kind": "burst", "p_good_to_bad": 0.1}]},
     "'faults[0].p_bad_to_good' is required"),
    ({"faults": [{"link": [1, 2], "start": 1.0, "kind": "jitter", "max_ms": 0}]}, "'faults[0].max_ms' must be > 0"),
])
def test_bad_fault_entries_name_the_key(table: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        paper_with(**table)


def test_the_new_tables_round_trip_through_replay() -> None:
    sc = paper_with(faults=[{"link": [1, 2], "start": 5.0, "end": 9.0, "kind": "burst", "p_good_to_bad": 0.1,
                             "p_bad_to_good": 0.2, "loss_good": 0.01}],
                    robot_faults=[{"agent": 3, "start": 2.0, "kind": "lie", "offset": [0.1, 0.0]}])
    again = sc.with_fault_tables(sc.fault_tables())
    assert again.schedule == sc.schedule and again.robot_faults == sc.robot_faults
    assert again.robot_faults[0].blocks == (3,)  # a lie about its own block unless told
    _, summ, _ = run_fdi(sc)
    assert [w["kind"] for w in summ["windows"]] == ["lie", "burst"]


@pytest.mark.beside
@pytest.mark.e2e
@pytest.mark.timeout(240)
def test_lockstep_with_every_new_fault_equals_the_simulator(launch: Callable[..., FormationProcess],
                                                            tmp_path: Path) -> None:
    doc = copy.deepcopy(load("paper").raw)
    doc["duration"] = 45.0
    doc["faults"] = [{"link": [1, 2], "start": 5.0, "end": 40.0, "kind": "burst", "p_good_to_bad": 0.05,
                      "p_bad_to_good": 0.3},
                     {"link": [3, 4], "start": 5.0, "end": 40.0, "kind": "jitter", "max_ms": 20.0}]
    doc["robot_faults"] = [{"agent": 2, "start": 30.0, "end": 40.0, "kind": "sensor_bias", "bias": [0.05, 0.0]},
                           {"agent": 4, "start": 30.0, "end": 40.0, "kind": "noise_burst", "std": 0.05},
                           {"agent": 5, "start": 30.0, "kind": "sensor_drift", "rate": [0.002, 0.0]},
                           {"agent": 3, "start": 35.0, "end": 44.0, "kind": "lie", "offset": [0.05, 0.0],
                            "blocks": [3, 1]},
                           # the other lie kinds: a frozen estimate, a drift of every block, noise (seeded)
                           {"agent": 2, "start": 41.0, "end": 44.0, "kind": "lie", "mode": "frozen", "blocks": "all"},
                           {"agent": 5, "start": 41.0, "kind": "lie", "mode": "drift", "rate": [0.01, 0.0],
                            "blocks": "all"},
                           {"agent": 4, "start": 41.0, "kind": "lie", "mode": "noise", "std": 0.02,
                            "blocks": [4, 5], "accuse": [3]}]
    doc["crashes"] = [{"agent": 1, "at": 38.0, "restart": 40.0}]  # a warm restart while robot 3 lies
    scenario = tmp_path / "kinds.toml"
    scenario.write_text(dumps(doc))
    out = tmp_path / "run"
    proc = launch(["run", scenario, "--out", out, "--clock", "sim", "--robot", "point", "--no-figures",
                   "--namespace", f"kinds{tmp_path.name[-6:]}"])
    assert proc.wait(200) == 0, proc.describe()
    got = Trace.load(out / "trace.npz")
    ref = simulate(load(out / "replay.toml"))
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
