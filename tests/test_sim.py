"""The observer-controller step, the reference simulator and its outputs, closed-loop convergence."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import noiseless_doc
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.controller import Desired, Gains, control_input
from agents.observer import agent_step, consensus_sum, consensus_sum_graph, observer_rate, team_step
from agents.tasks import j2_dense
from experiment.scenario import Scenario, load, loads, parse
from formation.results import metrics
from formation.sim import simulator as sim
from topology.generators import line, random_connected, ring, star
from topology.schedule import Schedule

SUMMARY_KEYS = {"scenario", "n_agents", "dim", "duration", "dt", "tolerance", "lambda_m", "ko_bound",
                "final", "settling_time", "wall_time"}


def _random_step_data(rng: np.random.Generator, n: int, dim: int):
    estimates = rng.normal(size=(n, n, dim))
    adjacency = (rng.random((n, n)) < 0.5).astype(float)
    np.fill_diagonal(adjacency, 0.0)
    adjacency[0] = 0.0  # robot 1 hears nobody this step
    measured = rng.normal(size=(n, dim))
    des = Desired(rng.normal(size=dim), rng.normal(size=dim),
                  rng.normal(size=(n - 1, dim)), rng.normal(size=(n - 1, dim)))
    gains = Gains(*rng.uniform(0.2, 3.0, 3))
    return estimates, adjacency, measured, des, gains


# ------------------------------------------------------------- robot step == simulator step
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", range(5))
def test_agent_step_is_row_of_team_step(seed: int, dim: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    estimates, adjacency, measured, des, gains = _random_step_data(rng, n, dim)
    dt = 0.03
    team_next, team_cmd = team_step(estimates, adjacency, measured, des, gains, dt)
    for i in range(n):
        neighbours = [estimates[j] for j in range(n) if adjacency[i, j]]
        nxt, cmd = agent_step(estimates[i], neighbours, i, measured[i], des, gains, dt)
        np.testing.assert_allclose(nxt, team_next[i], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(cmd, team_cmd[i], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(cmd, control_input(estimates[i], i, des, gains), atol=1e-13)
        # neighbours may also come as one stacked array
        if neighbours:
            nxt2, _ = agent_step(estimates[i], np.stack(neighbours), i, measured[i], des, gains, dt)
            np.testing.assert_allclose(nxt2, nxt, atol=1e-15)


@pytest.mark.parametrize("dim", [2, 3])
def test_agent_step_equals_dense_observer_11(dim: int) -> None:
    """(11)-(12) written out with dense J1^+, J2^+ and Pi_i."""
    rng = np.random.default_rng(10 + dim)
    n = 5
    estimates, adjacency, measured, des, gains = _random_step_data(rng, n, dim)
    j1 = np.kron(np.ones((1, n)), np.eye(dim)) / n
    j2 = j2_dense(n, dim)
    dt = 0.02
    for i in range(n):
        z = estimates[i].ravel()
        uhat = (np.linalg.pinv(j1) @ (des.sigma1_dot + gains.k1c * (des.sigma1 - j1 @ z))
                + np.linalg.pinv(j2) @ (des.sigma2_dot.ravel() + gains.k2c * (des.sigma2.ravel() - j2 @ z)))
        pi_i = np.zeros((n * dim, n * dim))
        pi_i[i * dim:(i + 1) * dim, i * dim:(i + 1) * dim] = np.eye(dim)
        x_meas = np.zeros(n * dim)
        x_meas[i * dim:(i + 1) * dim] = measured[i]  # Pi_i x: only the own measured block is used
        cons = sum((estimates[j].ravel() - z for j in range(n) if adjacency[i, j]), np.zeros(n * dim))
        rate = gains.ko * (cons + pi_i @ x_meas - pi_i @ z) + uhat
        neighbours = [estimates[j] for j in range(n) if adjacency[i, j]]
        nxt, cmd = agent_step(estimates[i], neighbours, i, measured[i], des, gains, dt)
        np.testing.assert_allclose(nxt.ravel(), z + dt * rate, atol=1e-12)
        np.testing.assert_allclose(cmd, uhat[i * dim:(i + 1) * dim], atol=1e-12)


def test_consensus_sum_leaves_missing_neighbours_out() -> None:
    rng = np.random.default_rng(0)
    own = rng.normal(size=(4, 2))
    np.testing.assert_array_equal(consensus_sum(own, []), 0.0)
    np.testing.assert_array_equal(consensus_sum(own, np.empty((0, 4, 2))), 0.0)
    a, b = rng.normal(size=(2, 4, 2))
    np.testing.assert_allclose(consensus_sum(own, [a]), a - own)  # not a + 0 - 2 own
    np.testing.assert_allclose(consensus_sum(own, [a, b]), a + b - 2 * own)
    # no neighbour: the step is the own correction and the input estimates only
    des = Desired(np.zeros(2), np.zeros(2), np.ones((3, 2)), np.zeros((3, 2)))
    gains = Gains(1.0, 1.0, 1.0)
    nxt, _ = agent_step(own, [], 2, np.array([5.0, 5.0]), des, gains, 0.1)
    team = np.broadcast_to(own, (4, 4, 2)).copy()
    nxt_team, _ = team_step(team, np.zeros((4, 4)), np.full((4, 2), 5.0), des, gains, 0.1)
    np.testing.assert_allclose(nxt, nxt_team[2], atol=1e-14)


def test_consensus_sum_graph_is_minus_laplacian() -> None:
    rng = np.random.default_rng(1)
    g = random_connected(5, 0.3, 2)
    est = rng.normal(size=(5, 5, 3))
    out = consensus_sum_graph(est, g.adjacency())
    want = -(g.laplacian() @ est.reshape(5, -1)).reshape(est.shape)
    np.testing.assert_allclose(out, want, atol=1e-13)
    for i in range(5):
        nb = [est[j - 1] for j in g.neighbours(i + 1)]
        np.testing.assert_allclose(out[i], consensus_sum(est[i], nb), atol=1e-13)


def test_observer_rate_scalar_and_batched_index() -> None:
    rng = np.random.default_rng(2)
    est, cons, uhat = rng.normal(size=(3, 4, 4, 2))
    meas = rng.normal(size=(4, 2))
    batched = observer_rate(est, cons, np.arange(4), meas, uhat.copy(), 0.7)
    for i in range(4):
        np.testing.assert_allclose(observer_rate(est[i], cons[i], i, meas[i], uhat[i].copy(), 0.7), batched[i])


# -------------------------------------------------------------------------- helpers
def _errors_final_vs_initial(trace: sim.Trace) -> dict[str, tuple[float, float]]:
    return {k: (float(v[0]), float(v[-1])) for k, v in trace.errors.items()}


def _assert_converged(trace: sim.Trace, abs_tol: float = 1e-6, rel_tol: float = 1e-3) -> None:
    for name, (first, last) in _errors_final_vs_initial(trace).items():
        assert math.isfinite(last), name
        assert last < abs_tol or last < rel_tol * first, (name, first, last)


# ------------------------------------------------------------- closed loop, property based
@settings(max_examples=20, deadline=None, derandomize=True)
@given(
    n=st.integers(3, 8),
    p=st.floats(0.0, 1.0),
    seed=st.integers(0, 10_000),
    ko=st.floats(0.3, 3.0),
    k1c=st.floats(0.3, 3.0),
    k2c=st.floats(0.3, 3.0),
)
@pytest.mark.timeout(60)
def test_noise_free_closed_loop_converges(n: int, p: float, seed: int, ko: float, k1c: float, k2c: float) -> None:
    g = random_connected(n, p, seed)
    rate = min(g.slowest_decay_rate(ko), k1c, k2c)
    # Euler step well inside the stability region of the fastest mode; long enough for the slowest
    dt = min(0.04, 0.6 / (ko * (2 * max(map(len, map(g.neighbours, range(1, n + 1)))) + 1) + 2 * (k1c + k2c)))
    duration = max(15.0, 12.0 / rate)
    doc = {
        "n_agents": n, "dim": 2, "duration": duration, "dt": dt, "seed": seed,
        "gains": {"ko": ko, "k1c": k1c, "k2c": k2c},
        "topology": {"edges": [list(e) for e in g.edges]},
        "centroid": {"kind": "static", "point": [3.0, -1.0]},
        "formation": {"kind": "circle", "radius": 0.5},
        "initial": {"random_box": [[0.0, 0.0], [2.0, 2.0]]},
        "world": {"robot": "point"},
    }
    trace = sim.simulate(parse(doc, "hypothesis"))
    _assert_converged(trace)


# ------------------------------------------------------------------ centralized baseline
@pytest.mark.parametrize("dim", [2, 3])
def test_centralized_baseline_decays_at_k_lc(dim: int) -> None:
    k1c, k2c, dt = 0.4, 1.1, 0.01
    doc = noiseless_doc(dt=dt, duration=8.0, dim=dim, gains={"ko": 0.5, "k1c": k1c, "k2c": k2c})
    doc["centroid"]["point"] = [1.0, 1.0, 0.5][:dim]
    doc["initial"] = {"random_box": [[-2.0] * dim, [3.0] * dim]}
    if dim == 3:
        doc["world"] = {"robot": "point"}
    trace = sim.simulate(parse(doc), centralized=True)
    k = np.arange(trace.t.size)
    for err, gain in [(trace.centroid_error, k1c), (trace.formation_error, k2c)]:
        assert err[0] > 0.1
        np.testing.assert_allclose(err, err[0] * (1 - gain * dt) ** k, rtol=1e-9)
        slope = np.polyfit(trace.t, np.log(err), 1)[0]
        assert slope == pytest.approx(-gain, rel=0.02)  # Euler: log(1 - k dt)/dt = -k (1 + k dt/2 + ...)
        np.testing.assert_allclose(err, err[0] * np.exp(-gain * trace.t), rtol=0.05)
    np.testing.assert_array_equal(trace.estimation_error, 0.0)  # the "estimate" is the measured state


# ----------------------------------------------------------------------- paper scenario
@pytest.fixture(scope="module")
def paper_run() -> tuple[Scenario, sim.Trace, dict[str, Any]]:
    sc = load("paper")
    if sc.position_std != 0.0:
        sc = dataclasses.replace(sc, position_std=0.0)
    trace, summ = sim.run(sc)
    return sc, trace, summ


def test_paper_scenario_converges(paper_run) -> None:
    sc, trace, summ = paper_run
    assert sc.duration == 60.0
    for name, value in summ["final"].items():
        assert value < 1e-3, name
        assert value == pytest.approx(float(trace.errors[name][-1]))
    # every estimate started at zero: the first estimation error is the largest |x| over robots
    assert trace.estimation_error[0] == pytest.approx(np.linalg.norm(sc.initial_positions))


def test_summary_json_keys(paper_run) -> None:
    sc, trace, summ = paper_run
    doc = json.loads(json.dumps(summ))
    assert set(doc) == SUMMARY_KEYS | {"fdi"}  # the paper's scenario reports fault detection
    assert set(doc["fdi"]) == {"action", "isolations", "excluded", "recovered", "compensation", "detection_delay_s",
                               "false_isolations"}
    assert doc["fdi"]["isolations"] == [] and doc["fdi"]["action"] == "report"
    assert set(doc["final"]) == {"estimation_error", "centroid_error", "formation_error"}
    assert set(doc["settling_time"]) == {"estimation", "centroid", "formation"}
    assert (doc["scenario"], doc["n_agents"], doc["dim"], doc["duration"], doc["dt"], doc["tolerance"]) == (
        "paper", 5, 2, 60.0, 0.05, 0.01)
    assert doc["lambda_m"] == pytest.approx(ring(5).lambda_m())
    assert doc["ko_bound"] > 0.6 and doc["wall_time"] >= 0.0
    for name, key in [("estimation_error", "estimation"), ("centroid_error", "centroid"),
                      ("formation_error", "formation")]:
        exact = metrics.settling_time(trace.t, trace.errors[name], sc.tolerance)
        assert doc["settling_time"][key] == pytest.approx(exact, abs=1e-12)
        assert 0.0 < doc["settling_time"][key] < 60.0
        # rounded to the step: it prints as k dt, not 28.650000000000002
        text = json.dumps(doc["settling_time"][key])
        assert len(text.split(".")[-1]) <= 2, text


def test_times_on_the_grid_print_short() -> None:
    assert metrics.on_grid(651 * 0.05, 0.05) == 32.55 and repr(metrics.on_grid(651 * 0.05, 0.05)) == "32.55"
    assert repr(651 * 0.05) != "32.55"  # the float noise on_grid removes
    assert metrics.on_grid(None, 0.05) is None
    assert metrics.on_grid(0.0, 0.01) == 0.0 and metrics.on_grid(3 * 0.1, 0.1) == 0.3


def test_trace_shapes(paper_run, tmp_path: Path) -> None:
    sc, trace, _ = paper_run
    k, n, d = sc.n_steps, sc.n_agents, sc.dim
    assert k == round(sc.duration / sc.dt) == 1200
    assert trace.t.shape == (k + 1,)
    np.testing.assert_allclose(trace.t, np.arange(k + 1) * sc.dt)
    assert trace.x.shape == (k + 1, n, d)
    assert trace.xhat.shape == (k + 1, n, n, d)
    np.testing.assert_array_equal(trace.xhat_step, np.arange(k + 1))
    for series in trace.errors.values():
        assert series.shape == (k + 1,)
    assert trace.sigma1_d.shape == (k + 1, d) and trace.sigma2_d.shape == (k + 1, n - 1, d)
    np.testing.assert_allclose(trace.estimation_error, metrics.estimation_error(trace.x, trace.xhat), atol=1e-12)
    np.testing.assert_array_equal(trace.x[0], sc.initial_positions)
    np.testing.assert_array_equal(trace.xhat[0], 0.0)
    trace.save(tmp_path / "trace.npz")
    back = sim.Trace.load(tmp_path / "trace.npz")
    for key, value in trace.__dict__.items():
        np.testing.assert_array_equal(getattr(back, key), value)


def test_settling_time_semantics() -> None:
    t = np.arange(6) * 0.5
    assert metrics.settling_time(t, np.full(6, 0.001), 0.01) == 0.0
    assert metrics.settling_time(t, np.array([1, 1, 1, 1, 1, 0.02]), 0.01) is None
    assert metrics.settling_time(t, np.array([1, 0.5, 0.005, 0.02, 0.001, 0.0]), 0.01) == 2.0
    assert metrics.settling_time(t, np.array([1, 0.005, 0.005, 0.005, 0.005, 0.005]), 0.01) == 0.5
    assert metrics.settling_time(t, np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.nan]), 0.01) is None
    assert metrics.settling_time(t, np.array([np.nan, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.01) == 0.5
    # exactly at the tolerance counts as above
    assert metrics.settling_time(t, np.array([0.0, 0.0, 0.0, 0.0, 0.01, 0.0]), 0.01) == 2.5


def test_summary_final_nan_is_none() -> None:
    t = np.arange(3.0)
    errors = {k: np.array([1.0, 0.1, v]) for k, v in
              [("estimation_error", np.nan), ("centroid_error", 0.0), ("formation_error", 0.001)]}
    doc = metrics.summary("s", 3, 2, 2.0, 1.0, 0.01, 0.5, 3.0, t, errors, 0.1, extra_key=1)
    assert doc["final"] == {"estimation_error": None, "centroid_error": 0.0, "formation_error": 0.001}
    assert doc["settling_time"] == {"estimation": None, "centroid": 2.0, "formation": 2.0}
    assert set(doc) == SUMMARY_KEYS | {"extra_key"}


def test_simulation_is_deterministic() -> None:
    doc = noiseless_doc(noise={"position_std": 0.01},
                        faults=[{"link": [1, 2], "kind": "loss", "start": 0.0, "p": 0.5}])
    a, b = sim.simulate(parse(doc)), sim.simulate(parse(doc))
    for key, value in a.__dict__.items():
        np.testing.assert_array_equal(getattr(b, key), value)
    c = sim.simulate(parse({**doc, "seed": doc["seed"] + 1}))
    assert not np.array_equal(a.x, c.x)


# --------------------------------------------------------------- switching and link faults
def _ring_doc(n: int = 5, duration: float = 60.0, **extra: Any) -> dict[str, Any]:
    doc = noiseless_doc(n_agents=n, duration=duration, dt=0.05, gains={"ko": 1.0, "k1c": 0.6, "k2c": 0.6},
                        topology={"edges": [list(e) for e in ring(n).edges]},
                        initial={"random_box": [[0.0, 0.0], [3.0, 3.0]]}, **extra)
    doc["centroid"] = {"kind": "waypoints", "points": [[1.0, 1.0], [2.0, 1.5]], "cruise_speed": 0.2, "accel": 0.1}
    return doc


SWITCHING_TOML = """
n_agents = 5
duration = 60.0
dt = 0.05
seed = 2

[gains]
ko = 1.0
k1c = 0.6
k2c = 0.6

[topology]
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]    # ring

[[topology.switch]]
at = 3.0
edges = [[1, 2], [2, 3], [3, 4], [4, 5]]            # line

[[topology.switch]]
at = 6.5
edges = [[3, 1], [3, 2], [3, 4], [3, 5]]            # star about robot 3

[[topology.switch]]
at = 10.0
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]

[[topology.switch]]
at = 14.0
edges = [[1, 2], [2, 3], [3, 4], [4, 5]]

[[topology.switch]]
at = 20.0
edges = [[1, 2], [1, 3], [1, 4], [1, 5]]

[centroid]
kind = "waypoints"
points = [[1.0, 1.0], [2.0, 1.5]]
cruise_speed = 0.2
accel = 0.1

[formation]
kind = "circle"
radius = 0.5

[initial]
random_box = [[0.0, 0.0], [3.0, 3.0]]

[world]
robot = "point"
"""


@pytest.mark.timeout(30)
def test_switching_among_connected_graphs_converges() -> None:
    sc = loads(SWITCHING_TOML, "switching.toml")
    n = sc.n_agents
    assert [g for _, g in sc.schedule.graphs()] == [ring(n), line(n), star(n, 3), ring(n), line(n), star(n)]
    assert sc.schedule.change_times == (0.0, 3.0, 6.5, 10.0, 14.0, 20.0)
    trace = sim.simulate(sc)
    _assert_converged(trace)
    # the switches really changed the run
    static = sim.simulate(dataclasses.replace(sc, schedule=Schedule.static(ring(n))))
    assert not np.allclose(static.xhat[100], trace.xhat[100])


@pytest.mark.timeout(30)
def test_drop_window_and_loss_still_converge() -> None:
    doc = _ring_doc(faults=[
        {"link": [1, 2], "kind": "drop", "start": 1.0, "end": 15.0},
        {"link": [3, 4], "kind": "loss", "start": 0.0, "p": 0.6},
        {"link": [4, 5], "kind": "loss", "start": 5.0, "end": 30.0, "p": 0.3},
    ])
    sc = parse(doc)
    trace = sim.simulate(sc)
    _assert_converged(trace)
    # the faults really changed the run
    clean = sim.simulate(parse(_ring_doc()))
    assert not np.allclose(clean.xhat[40], trace.xhat[40])


# ---------------------------------------------------------------------- actuator faults
def _commands(sc: Scenario, trace: sim.Trace) -> np.ndarray:
    """Each robot's commanded input (17) at every step, recomputed from the trace's estimates."""
    des = sc.desired(trace.t)
    return np.array([[control_input(trace.xhat[k, i], i, des.at(k), sc.gains) for i in range(sc.n_agents)]
                     for k in range(sc.n_steps)])


def test_stuck_actuator() -> None:
    doc = noiseless_doc(duration=4.0, actuator_faults=[{"agent": 2, "kind": "stuck", "start": 1.0, "end": 2.5}])
    sc = parse(doc)
    trace = sim.simulate(sc)
    cmds = _commands(sc, trace)
    step = np.diff(trace.x, axis=0)
    window = (trace.t[:-1] >= 1.0) & (trace.t[:-1] < 2.5)
    assert window.sum() == 30
    np.testing.assert_array_equal(step[window, 1], 0.0)  # robot 2 stays put
    assert np.all(np.linalg.norm(cmds[window, 1], axis=-1) > 1e-3)  # though commanded to move
    np.testing.assert_allclose(step[~window, 1], sc.dt * cmds[~window, 1], atol=1e-14)
    others = [0, 2, 3]
    np.testing.assert_allclose(step[:, others], sc.dt * cmds[:, others], atol=1e-14)
    # the estimates keep running through the window
    assert np.all(np.abs(np.diff(trace.xhat, axis=0)[window]).max(axis=(1, 2, 3)) > 0)


def test_bias_actuator() -> None:
    bias = [0.05, -0.02]
    doc = noiseless_doc(duration=4.0, actuator_faults=[{"agent": 3, "kind": "bias", "start": 0.5, "end": 3.0,
                                                        "bias": bias}])
    sc = parse(doc)
    trace = sim.simulate(sc)
    cmds = _commands(sc, trace)
    step = np.diff(trace.x, axis=0)
    window = (trace.t[:-1] >= 0.5) & (trace.t[:-1] < 3.0)
    np.testing.assert_allclose(step[window, 2], sc.dt * (cmds[window, 2] + bias), atol=1e-14)
    np.testing.assert_allclose(step[~window, 2], sc.dt * cmds[~window, 2], atol=1e-14)
    np.testing.assert_allclose(step[:, [0, 1, 3]], sc.dt * cmds[:, [0, 1, 3]], atol=1e-14)


# ---------------------------------------------------------------------------- dimension 3
@pytest.mark.timeout(30)
def test_dimension_3_converges() -> None:
    doc = noiseless_doc(
        n_agents=5, dim=3, duration=50.0, dt=0.05, gains={"ko": 1.0, "k1c": 0.6, "k2c": 0.6},
        topology={"edges": [list(e) for e in random_connected(5, 0.2, 1).edges]},
        centroid={"kind": "waypoints", "points": [[0.0, 0.0, 0.0], [1.0, 0.5, 1.0]], "cruise_speed": 0.2,
                  "accel": 0.1},
        formation={"kind": "offsets", "offsets": [[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1]],
                   "rotation_rate": 0.0},
        initial={"random_box": [[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]]},
        world={"robot": "point"},
    )
    sc = parse(doc)
    trace = sim.simulate(sc)
    assert trace.x.shape == (sc.n_steps + 1, 5, 3) and trace.xhat.shape[-1] == 3
    _assert_converged(trace)
    np.testing.assert_allclose(trace.x[-1].mean(axis=0), [1.0, 0.5, 1.0], atol=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_fused_step_equals_the_term_by_term_observer(dim: int) -> None:
    """agent_step (what robots and the simulator run) is x + dt * (11) with (20), term by term."""
    from agents.controller import input_estimates

    rng = np.random.default_rng(dim)
    n_agents, i, dt = 6, 2, 0.05
    gains = Gains(0.7, 0.4, 0.9)
    x = rng.normal(size=(n_agents, dim))
    nbs = [rng.normal(size=(n_agents, dim)) for _ in range(3)]
    y = rng.normal(size=dim)
    des = Desired(rng.normal(size=dim), rng.normal(size=dim),
                  rng.normal(size=(n_agents - 1, dim)), rng.normal(size=(n_agents - 1, dim)))
    uhat = input_estimates(x, des, gains)
    spec = x + dt * observer_rate(x, consensus_sum(x, nbs), i, y, uhat, gains.ko)
    nxt, cmd = agent_step(x, nbs, i, y, des, gains, dt)
    np.testing.assert_allclose(nxt, spec, atol=1e-13)
    np.testing.assert_allclose(cmd, uhat[i], atol=1e-13)
