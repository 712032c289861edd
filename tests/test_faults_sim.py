"""Delay and crash semantics of the reference simulator, term by term against a naive loop.

The naive loop below is the specification written out with Python loops over
robots and neighbours, from the schedule's raw entries (not from the
``LinkState`` helpers the simulator uses) and the term-by-term observer (11):

- delay: the estimate that crosses at step k is the one its sender published
  at step k - m; nothing crosses if k - m < 0 or the sender was down at
  k - m; undirected graphs delay both directions, directed ones a -> b only;
  drop and loss on the same link still decide whether anything crosses at k;
- crash: while down a robot sends and receives nothing, its applied input is
  0, it is left out of the estimation error and its ``xhat`` is NaN; at the
  restart step, before anything else of that step, warm takes the estimate of
  step k_r of the lowest-id robot it receives from (graph in force, link not
  dropped, up and not itself restarting; loss does not apply), cold (or no
  such robot) the scenario's initial rule.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.controller import input_estimates
from agents.observer import consensus_sum, observer_rate
from experiment.scenario import Scenario, ScenarioError, parse
from formation.sim.simulator import simulate
from topology import crng
from topology.schedule import undirected

# Crashes and drops break the paper's condition on purpose here.
pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")


def naive(sc: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x (K+1, N, n), xhat (K+1, N, N, n) with NaN while down, estimation error (K+1,)."""
    n, d, K, dt, seed = sc.n_agents, sc.dim, sc.n_steps, sc.dt, sc.seed
    sched = sc.schedule
    xs = np.empty((K + 1, n, d))
    xhats = np.empty((K + 1, n, n, d))
    errs = np.empty(K + 1)
    x = sc.initial_positions.copy()
    xhat = sc.initial_estimate_array()
    published: dict[int, np.ndarray] = {}

    def down_at(step: int) -> set[int]:
        t = step * dt
        return {c.agent for c in sched.crashes if c.at <= t < c.restart}

    def graph_at(step: int):
        g = sched.initial
        for sw in sched.switches:
            if sw.at <= step * dt:
                g = sw.graph
        return g

    def active(step: int, kind: str):
        return [f for f in sched.faults if f.kind == kind and f.start <= step * dt < f.end]

    def delay(j: int, i: int, step: int) -> int:
        m = 0
        for f in active(step, "delay"):
            a, b = f.link
            if (a, b) == (j, i) or (not sched.initial.directed and (b, a) == (j, i)):
                m = max(m, f.steps)
        return m

    for k in range(K + 1):
        t = k * dt
        down = down_at(k)
        g = graph_at(k)
        dropped = {undirected(f.link) for f in active(k, "drop")}
        y = sc.measured(x, k)
        if k > 0:
            restarting = sorted(down_at(k - 1) - down)
            fresh = {}
            for i in restarting:
                crash = next(c for c in sched.crashes if c.agent == i and (k - 1) * dt < c.restart <= t)
                source = None
                if crash.warm:
                    for j in g.neighbours(i):  # ascending ids
                        if undirected((i, j)) not in dropped and j not in down and j not in restarting:
                            source = j
                            break
                if source is not None:
                    fresh[i] = xhat[source - 1].copy()
                else:
                    fresh[i] = np.zeros((n, d))
                    if sc.initial_estimates == "own":
                        fresh[i][i - 1] = y[i - 1]
            for i, e in fresh.items():
                xhat[i - 1] = e
        published[k] = xhat.copy()
        xs[k] = x
        xhats[k] = xhat
        up_errs = [np.linalg.norm(xhat[i - 1] - x) for i in range(1, n + 1) if i not in down]
        errs[k] = max(up_errs) if up_errs else np.nan
        for i in down:
            xhats[k, i - 1] = np.nan
        if k == K:
            break
        dk = sc.desired(t)
        new = xhat.copy()
        u = np.zeros((n, d))
        for i in range(1, n + 1):
            if i in down:
                continue  # frozen, input 0
            nbrs = []
            for j in g.neighbours(i):
                if j in down or undirected((i, j)) in dropped:
                    continue
                p = 0.0
                for f in active(k, "loss"):
                    if undirected(f.link) == undirected((i, j)):
                        p = 1.0 - (1.0 - p) * (1.0 - f.p)
                if p > 0.0 and bool(crng.message_lost(seed, j, i, k, p)):
                    continue
                m = delay(j, i, k)
                if k - m < 0 or j in down_at(k - m):
                    continue
                nbrs.append(published[k - m][j - 1])
            uhat = input_estimates(xhat[i - 1], dk, sc.gains)
            cons = consensus_sum(xhat[i - 1], nbrs)
            rate = observer_rate(xhat[i - 1], cons, i - 1, y[i - 1], uhat, sc.gains.ko)  # (11)
            new[i - 1] = xhat[i - 1] + dt * rate
            u[i - 1] = uhat[i - 1]  # (17): its own component of (20)
        applied = u.copy()
        for f in sc.actuator_faults:
            if f.active(t):
                applied[f.agent - 1] = f.apply(applied[f.agent - 1])
        for i in down:
            applied[i - 1] = 0.0
        x = x + dt * applied
        xhat = new
    return xs, xhats, errs


def scenario(dim: int, *, directed: bool = False, estimates: str = "zero", faults=(), crashes=(),
             actuator_faults=(), n_agents: int = 5, duration: float = 4.0) -> Scenario:
    rng = np.random.default_rng(dim)
    edges = [[i, i % n_agents + 1] for i in range(1, n_agents + 1)]
    if not directed:
        edges.append([1, 3])
    doc = {
        "name": "faulty", "n_agents": n_agents, "dim": dim, "duration": duration, "dt": 0.05, "seed": 11,
        "gains": {"ko": 1.2, "k1c": 0.5, "k2c": 0.7},
        "topology": {"directed": directed, "edges": edges},
        "centroid": {"kind": "static", "point": [0.5] * dim},
        "formation": {"kind": "offsets",
                      "offsets": rng.uniform(-1, 1, size=(n_agents, dim)).round(3).tolist()},
        "initial": {"positions": rng.uniform(-2, 2, size=(n_agents, dim)).round(3).tolist(),
                    "estimates": estimates},
        "noise": {"position_std": 0.005},
        "faults": list(faults), "crashes": list(crashes), "actuator_faults": list(actuator_faults),
    }
    if dim != 2:
        doc["world"] = {"robot": "point"}
    return parse(doc, "faulty.toml")


def assert_same(sc: Scenario) -> None:
    x, xhat, err = naive(sc)
    trace = simulate(sc)
    np.testing.assert_allclose(trace.x, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(trace.xhat, xhat, rtol=0, atol=1e-9)  # NaN where the naive loop has NaN
    np.testing.assert_allclose(trace.estimation_error, err, rtol=0, atol=1e-9)


DELAYS = [
    {"link": [1, 2], "kind": "delay", "steps": 3, "start": 0.5, "end": 2.5},
    {"link": [3, 4], "kind": "delay", "steps": 1, "start": 0.0},
    {"link": [3, 4], "kind": "delay", "steps": 6, "start": 1.0, "end": 1.5},  # overlapping: the longer holds
    {"link": [4, 5], "kind": "delay", "steps": 2, "start": 1.0},
    {"link": [4, 5], "kind": "loss", "p": 0.5, "start": 0.0},  # loss still decides at step k
    {"link": [1, 2], "kind": "drop", "start": 2.0, "end": 2.2},  # drop still decides at step k
]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("directed", [False, True])
def test_delays_match_the_naive_loop(dim: int, directed: bool) -> None:
    sc = scenario(dim, directed=directed, faults=DELAYS)
    assert sc.schedule.max_delay == 6
    assert_same(sc)
    # the delay changes the run (the test would pass vacuously otherwise)
    plain = simulate(scenario(dim, directed=directed))
    assert not np.allclose(simulate(sc).xhat, plain.xhat)


def test_a_directed_delay_acts_on_its_direction_only() -> None:
    sc = scenario(2, directed=True, faults=[{"link": [1, 2], "kind": "delay", "steps": 2, "start": 0.0}])
    state = sc.schedule.state_at(0.0)
    assert state.delay(1, 2) == 2 and state.delay(2, 1) == 0
    sc = scenario(2, faults=[{"link": [1, 2], "kind": "delay", "steps": 2, "start": 0.0}])
    state = sc.schedule.state_at(0.0)
    assert state.delay(1, 2) == 2 and state.delay(2, 1) == 2
    # nothing crosses before step m, nor from a sender that was down at k - m
    assert sc.schedule.crossing(1, 2, 1, sc.dt, sc.seed) is None
    assert sc.schedule.crossing(1, 2, 2, sc.dt, sc.seed) == 0


CRASHES = [
    [{"agent": 2, "at": 0.5, "restart": 1.5}],  # warm (default)
    [{"agent": 2, "at": 0.5, "restart": 1.5, "warm": False}],  # cold
    [{"agent": 3, "at": 1.0}],  # stays down
    [{"agent": 1, "at": 0.2, "restart": 2.0}, {"agent": 2, "at": 0.2, "restart": 2.0},  # 1 and 2 restart
     {"agent": 1, "at": 3.0, "restart": 3.5, "warm": False}],  # together; 1 crashes again later
]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("estimates", ["zero", "own"])
@pytest.mark.parametrize("crashes", CRASHES, ids=["warm", "cold", "forever", "together"])
def test_crashes_and_restarts_match_the_naive_loop(dim: int, estimates: str, crashes: list) -> None:
    sc = scenario(dim, estimates=estimates, crashes=crashes,
                  faults=[{"link": [2, 3], "kind": "drop", "start": 1.0, "end": 1.6}],
                  actuator_faults=[{"agent": 1, "kind": "bias", "bias": [0.1] * dim, "start": 0.0}])
    assert_same(sc)


def test_crash_semantics_in_the_trace() -> None:
    sc = scenario(2, crashes=[{"agent": 2, "at": 0.5, "restart": 1.5}])
    trace = simulate(sc)
    k_at, k_restart = 10, 30  # t = 0.5 s and 1.5 s at dt = 0.05
    assert np.isnan(trace.xhat[k_at:k_restart, 1]).all()
    assert not np.isnan(trace.xhat[: k_at, 1]).any() and not np.isnan(trace.xhat[k_restart:, 1]).any()
    # the body stops while down
    np.testing.assert_array_equal(trace.x[k_at:k_restart + 1, 1], np.broadcast_to(trace.x[k_at, 1], (21, 2)))
    # warm: at the restart step robot 2 holds the estimate of robot 1 (its lowest-id neighbour) of that step
    np.testing.assert_array_equal(trace.xhat[k_restart, 1], trace.xhat[k_restart, 0])
    assert sc.schedule.restarts(k_restart, sc.dt) == {2: True}
    assert sc.schedule.warm_source(2, k_restart, sc.dt) == 1
    # the error leaves robot 2 out while it is down
    x = trace.x[k_at + 1]
    others = max(np.linalg.norm(trace.xhat[k_at + 1, i] - x) for i in (0, 2, 3, 4))
    assert math.isclose(trace.estimation_error[k_at + 1], others, rel_tol=0, abs_tol=1e-12)


def test_a_warm_restart_with_no_source_is_cold() -> None:
    # robot 1's links in the ring are 1-2 and 1-5 (and the chord 1-3); all dropped at the restart
    drops = [{"link": [1, j], "kind": "drop", "start": 0.0} for j in (2, 3, 5)]
    sc = scenario(2, crashes=[{"agent": 1, "at": 0.1, "restart": 0.5}], faults=drops)
    assert sc.schedule.warm_source(1, 10, sc.dt) is None
    trace = simulate(sc)
    np.testing.assert_array_equal(trace.xhat[10, 0], np.zeros((5, 2)))
    assert_same(sc)


@pytest.mark.parametrize(("entry", "message"), [
    ({"agent": 9, "at": 1.0}, "'crashes[0].agent' names robot 9"),
    ({"agent": 1, "at": 2.0, "restart": 1.0}, "'crashes[0].restart' (1) must be > 'at' (2)"),
    ({"agent": 1, "at": 1.0, "warm": "yes"}, "'crashes[0].warm' must be of type bool"),
    ({"agent": 1, "at": 1.0, "when": 3}, "unknown key 'crashes[0].when'"),
])
def test_bad_crash_entries_name_the_key(entry: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                       .replace("]", r"\]")):
        scenario(2, crashes=[entry])


def test_overlapping_crashes_and_bad_delays_are_refused() -> None:
    with pytest.raises(ScenarioError, match="crashes of robot 2 overlap"):
        scenario(2, crashes=[{"agent": 2, "at": 1.0, "restart": 2.0}, {"agent": 2, "at": 1.5}])
    with pytest.raises(ScenarioError, match=r"'faults\[0\].steps' must be an integer >= 1"):
        scenario(2, faults=[{"link": [1, 2], "kind": "delay", "steps": 0, "start": 0.0}])
    with pytest.raises(ScenarioError, match=r"'faults\[0\].steps' is required"):
        scenario(2, faults=[{"link": [1, 2], "kind": "delay", "start": 0.0}])


def test_fault_tables_round_trip() -> None:
    sc = scenario(3, faults=DELAYS, crashes=CRASHES[3],
                  actuator_faults=[{"agent": 1, "kind": "bias", "bias": [0.1, 0.0, 0.2], "start": 1.0,
                                    "end": 2.0}])
    again = sc.with_fault_tables(sc.fault_tables())
    assert again.schedule == sc.schedule and again.actuator_faults == sc.actuator_faults
    np.testing.assert_array_equal(simulate(again).x, simulate(sc).x)
