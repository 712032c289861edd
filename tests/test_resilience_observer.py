"""The resilient observer (issue 31): W-MSR trimming on hand-made values, the simulator's rows against a robot's
step, r-robustness of known graphs, the ``[resilience]`` table and ``--resilience``, ``formation check``'s lines,
the built-in ``dense`` scenario, and lockstep equal to ``formation sim`` bit for bit under the trimmed observer."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from e2e_helpers import unique_ns

from agents.observer import (
    consensus_sum,
    neighbour_stack,
    observer_controller_step,
    trimmed_agent_step,
    trimmed_consensus,
    trimmed_consensus_one,
)
from experiment.scenario import ScenarioError, dumps, load, loads
from formation.cli.commands import main
from formation.sim.simulator import Trace, run, simulate
from topology.graph import Graph
from topology.robustness import connected_without_any, reach_table, robustness


def column(values: list[float], n_agents: int = 1) -> list[np.ndarray]:
    """One (N, 1) estimate per value: the value on block 0, zeros elsewhere."""
    out = []
    for v in values:
        e = np.zeros((n_agents, 1))
        e[0, 0] = v
        out.append(e)
    return out


# -- W-MSR on hand-made values --------------------------------------------------------------------------------


def test_trimming_leaves_out_the_f_largest_above_and_the_f_smallest_below_the_own_value() -> None:
    own = np.zeros((1, 1))
    got = trimmed_consensus_one(own, column([3.0, 1.0, -1.0, -5.0, 2.0]), [1, 2, 3, 4, 5], f=1)
    assert got[0, 0] == 1.0 + 2.0 - 1.0  # 3 and -5 left out
    got = trimmed_consensus_one(own, column([3.0, 1.0, -1.0, -5.0, 2.0]), [1, 2, 3, 4, 5], f=2)
    assert got[0, 0] == 1.0  # 3, 2 above and both below (-1, -5) left out


def test_fewer_than_f_values_on_a_side_are_all_left_out_and_values_equal_to_the_own_one_are_kept() -> None:
    own = np.full((1, 1), 1.0)
    # above 1: only 4 (left out); below: 0 and -2 (the smaller left out); 1 itself is kept and adds 0
    got = trimmed_consensus_one(own, column([4.0, 0.0, -2.0, 1.0]), [1, 2, 3, 4], f=1)
    assert got[0, 0] == (0.0 - 1.0)
    # every value above: F of them go, the rest enter
    got = trimmed_consensus_one(own, column([2.0, 5.0, 3.0]), [1, 2, 3], f=1)
    assert got[0, 0] == (2.0 - 1.0) + (3.0 - 1.0)


def test_f_zero_is_the_plain_sum_and_a_liar_cannot_pull_beyond_the_honest_neighbours() -> None:
    rng = np.random.default_rng(3)
    own = rng.normal(size=(4, 2))
    nbs = [rng.normal(size=(4, 2)) for _ in range(5)]
    np.testing.assert_allclose(trimmed_consensus_one(own, nbs, [1, 2, 3, 4, 5], f=0), consensus_sum(own, nbs),
                               rtol=0, atol=1e-12)
    honest = column([0.9, 1.1, 1.0])
    for lie in (-1e6, 1e6):
        got = trimmed_consensus_one(np.ones((1, 1)), [*honest, *column([lie])], [1, 2, 3, 4], f=1)
        assert abs(got[0, 0]) <= 0.1 + 1e-15  # the lie is the extreme value: left out


def test_the_sum_does_not_depend_on_the_order_the_estimates_arrived_in() -> None:
    rng = np.random.default_rng(5)
    own = rng.normal(size=(6, 2))
    nbs = [rng.normal(size=(6, 2)) for _ in range(5)]
    senders = [0, 2, 3, 4, 5]
    first = trimmed_consensus_one(own, nbs, senders, f=1, anchor=True)
    for perm in itertools.islice(itertools.permutations(range(5)), 0, None, 7):
        again = trimmed_consensus_one(own, [nbs[p] for p in perm], [senders[p] for p in perm], f=1, anchor=True)
        np.testing.assert_array_equal(again, first)


def test_anchor_keeps_an_owners_value_of_its_own_block_and_trims_among_the_others() -> None:
    own = np.zeros((3, 1))
    nbs = [np.array([[v], [9.0], [0.0]]) for v in (1.0, 5.0, 3.0)]  # robot 1 (0-based) says 9 about itself
    senders = [1, 0, 2]
    plain = trimmed_consensus_one(own, nbs, senders, f=1)
    anchored = trimmed_consensus_one(own, nbs, senders, f=1, anchor=True)
    assert plain[1, 0] == 9.0 + 9.0  # three 9s above 0: one left out
    assert anchored[1, 0] == 9.0 + 9.0  # robot 1's own 9 kept; of the other two 9s one left out
    # block 0: its owner (robot 0, slot 1) sends the largest value, 5: trimmed, unless anchored (then 3 goes)
    assert plain[0, 0] == 1.0 + 3.0 and anchored[0, 0] == 1.0 + 5.0


def test_the_simulators_rows_equal_each_robots_own_step_to_the_bit() -> None:
    sc = load("dense")
    rng = np.random.default_rng(11)
    n, d = sc.n_agents, sc.dim
    est = rng.normal(size=(n, n, d))
    pub = est.copy()
    pub[2, 0] += 0.3  # robot 3 lies about robot 1
    adjacency = sc.schedule.initial.adjacency()
    adjacency[0, 1] = adjacency[4, 3] = 0.0  # lost this step
    y = rng.normal(size=(n, d))
    dk = sc.desired(sc.times()).at(7)
    for anchor in (False, True):
        stack, senders = neighbour_stack(pub, adjacency)
        term = trimmed_consensus(est, stack, senders, 1, anchor)
        team, u = observer_controller_step(est, term, np.zeros(n, dtype=np.intp), np.arange(n), y, dk, sc.gains,
                                           sc.dt)
        for i in range(n):
            got = [j for j in range(n) if adjacency[i, j]]
            rng.shuffle(got)  # a robot's neighbours in any order
            mine, ui = trimmed_agent_step(est[i], [pub[j] for j in got], got, i, y[i], dk, sc.gains, sc.dt, 1,
                                          anchor)
            np.testing.assert_array_equal(mine, team[i])
            np.testing.assert_array_equal(ui, u[i])


# -- r-robustness ----------------------------------------------------------------------------------------------


def complete(n: int) -> Graph:
    return Graph.from_edges(n, [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1)])


def circulant(n: int, hops: list[int]) -> Graph:
    return Graph.from_edges(n, [(i + 1, (i + h) % n + 1) for i in range(n) for h in hops])


def brute_robustness(g: Graph) -> int:
    """The definition, over all 3^N pairs of disjoint sets."""
    reach, best = reach_table(g), None
    for labels in itertools.product(range(3), repeat=g.n_agents):
        s1 = sum(1 << i for i, a in enumerate(labels) if a == 1)
        s2 = sum(1 << i for i, a in enumerate(labels) if a == 2)
        if s1 and s2:
            r = max(int(reach[s1]), int(reach[s2]))
            best = r if best is None else min(best, r)
    assert best is not None
    return best


@pytest.mark.parametrize("n", range(2, 10))
def test_the_complete_graph_is_ceil_n_over_2_robust(n: int) -> None:
    assert robustness(complete(n)) == -(-n // 2)


def test_known_graphs() -> None:
    assert robustness(circulant(5, [1])) == 1  # the paper's ring
    assert robustness(circulant(7, [1, 2])) == 2  # a ring of 7 with chords of two: only 2-robust
    assert robustness(circulant(8, [1, 2, 3])) == 3  # the dense scenario's graph
    assert robustness(Graph.from_edges(4, [(1, 2), (3, 4)])) == 0  # not connected
    assert robustness(circulant(16, [1, 2, 3])) == 3  # N = 16 computes (2^16 sets)
    with pytest.raises(ValueError, match="at most 16"):
        robustness(circulant(17, [1]))


def test_robustness_equals_the_definition_on_random_graphs_directed_or_not() -> None:
    rng = np.random.default_rng(2)
    for _ in range(25):
        n = int(rng.integers(2, 7))
        pairs = [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1) if rng.random() < 0.6]
        g = Graph.from_edges(n, pairs)
        assert robustness(g) == brute_robustness(g)
        arcs = [(a, b) if rng.random() < 0.5 else (b, a) for a, b in pairs] + \
            [(b, a) for a, b in pairs if rng.random() < 0.3]
        dg = Graph.from_edges(n, arcs, directed=True)
        assert robustness(dg) == brute_robustness(dg)


def test_connected_without_any_f_robots() -> None:
    assert connected_without_any(circulant(5, [1]), 1) == (True, None)
    assert connected_without_any(circulant(5, [1]), 2) == (False, (1, 3))
    path = Graph.from_edges(4, [(1, 2), (2, 3), (3, 4)])
    assert connected_without_any(path, 1) == (False, (2,))
    assert connected_without_any(circulant(8, [1, 2, 3]), 2)[0]


# -- the [resilience] table and --resilience ---------------------------------------------------------------------

K5 = """
name = "k5"
n_agents = 5
dim = 2
duration = {duration}
dt = 0.05
seed = 4
[gains]
ko = 0.6
k1c = 0.5
k2c = 0.5
[topology]
edges = [[1, 2], [1, 3], [1, 4], [1, 5], [2, 3], [2, 4], [2, 5], [3, 4], [3, 5], [4, 5]]
[centroid]
kind = "circle"
center = [0.0, 0.0]
radius = 0.5
period = 20.0
[formation]
kind = "circle"
radius = 0.4
[initial]
random_box = [[-1.0, -1.0], [1.0, 1.0]]
[noise]
position_std = 0.005
[world]
robot = "point"
[[faults]]
link = [1, 2]
kind = "loss"
start = 0.5
p = 0.4
[[robot_faults]]
agent = 3
kind = "lie"
start = 1.0
offset = [0.2, -0.1]
blocks = [1, 3]
"""


def k5(table: str = "", duration: float = 4.0) -> str:
    return K5.format(duration=duration) + table


@pytest.mark.parametrize(("table", "message"), [
    ('mode = "trim"', "'resilience.mode' must be one of 'blocklist', 'trimmed', 'both'; got 'trim'"),
    ('mode = "trimmed"\nf = -1', "'resilience.f' must be an integer >= 0; got -1"),
    ('mode = "trimmed"\nf = 3', "'resilience.f' (3) must be below half the team (N = 5)"),
    ('mode = "trimmed"\nf = 1.0', "'resilience.f' must be of type int; got 1.0"),
    ('mode = "trimmed"\nanchor = 1', "'resilience.anchor' must be of type bool; got 1"),
    ('mode = "blocklist"\nthreshold = 0', "'resilience.threshold' must be > 0; got 0"),
    ('mode = "both"\npersistance_s = 1.0', "unknown key 'resilience.persistance_s' (did you mean 'persistence_s'?)"),
    ("f = 1", "'resilience.mode' is required"),
])
def test_a_bad_resilience_table_is_one_line_naming_the_key(table: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        loads(k5("[resilience]\n" + table), "k5.toml")
    assert str(err.value) == f"k5.toml: {message}" or str(err.value).startswith(f"k5.toml: {message}")
    assert "\n" not in str(err.value)


def test_the_table_round_trips_and_the_flag_overrides_it() -> None:
    sc = loads(k5('[resilience]\nmode = "both"\nf = 2\nthreshold = 0.05\nanchor = true'.replace("f = 2", "f = 1")))
    res = sc.resilience
    assert res is not None and (res.mode, res.f, res.anchor, res.threshold, res.persistence_s) == (
        "both", 1, True, 0.05, None)
    assert res.trimmed and res.blocklist
    again = loads(dumps(sc.to_doc()))
    assert again.resilience == res
    trimmed = sc.with_resilience("trimmed")
    assert trimmed.resilience is not None and trimmed.resilience.mode == "trimmed"
    assert trimmed.resilience.threshold == 0.05 and not trimmed.resilience.blocklist  # the other keys kept
    assert loads(trimmed.text).resilience == trimmed.resilience
    assert sc.with_resilience("off").resilience is None
    assert loads(k5()).resilience is None  # off unless asked
    assert load("paper").resilience is None
    with pytest.raises(ScenarioError, match="resilience mode must be one of"):
        sc.with_resilience("all")


def invoke(*args: str) -> str:
    result = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def test_check_prints_the_robustness_and_both_conditions_per_window() -> None:
    out = invoke("check", "dense")
    assert "  r-robustness:       3 (exact)\n  trimmed (F = 1):    3-robust holds\n" in out
    assert "blocklist" not in out  # the dense scenario is trimmed only
    out = invoke("check", "paper", "--resilience", "both")
    assert "  r-robustness:       1 (exact)\n" in out
    assert "  trimmed (F = 1):    3-robust does NOT hold (W-MSR's guarantee needs it)\n" in out
    assert "  blocklist (F = 1):  connected without any 1 robot: yes\n" in out
    assert "r-robustness" not in invoke("check", "dense", "--resilience", "off")


def test_a_bad_flag_value_is_one_line() -> None:
    result = CliRunner().invoke(main, ["sim", "--resilience", "trim"])
    assert result.exit_code == 2 and "'trim' is not one of 'blocklist', 'trimmed', 'both', 'off'" in result.output


# -- the built-in dense scenario ----------------------------------------------------------------------------------


def test_the_dense_scenario_meets_its_tolerance_with_the_trimmed_observer() -> None:
    sc = load("dense")
    assert sc.resilience is not None and sc.resilience.trimmed and robustness(sc.schedule.initial) >= 3
    _, summ = run(sc)
    for key in ("estimation_error", "centroid_error", "formation_error"):
        assert summ["final"][key] < sc.tolerance, key


def test_the_trimmed_observer_holds_off_a_lie_about_another_robots_block() -> None:
    doc = {**load("dense").raw, "robot_faults": [
        {"agent": 3, "kind": "lie", "start": 30.0, "offset": [0.1, 0.1], "blocks": [1]}]}
    errors = {}
    for mode in ("trimmed", "off"):
        sc = loads(dumps(doc)).with_resilience(mode)
        trace = simulate(sc)
        honest = [i for i in range(sc.n_agents) if i != 2]
        diff = trace.xhat[-1, honest] - trace.x[-1]
        errors[mode] = float(np.sqrt((diff ** 2).sum(axis=(1, 2))).max())
    assert errors["trimmed"] < load("dense").tolerance < 0.1 < errors["off"]


# -- lockstep equals the simulator ---------------------------------------------------------------------------------


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(240)
@pytest.mark.parametrize("anchor", ["false", "true"])
def test_lockstep_equals_the_simulator_bit_for_bit_with_the_trimmed_observer(tmp_path: Path, anchor: str) -> None:
    spec = tmp_path / "k5.toml"
    spec.write_text(k5(f'[resilience]\nmode = "blocklist"\nanchor = {anchor}'))  # the flag makes it trimmed
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--resilience", "trimmed", "--no-figures", "--no-export", "--namespace", unique_ns("wmsr")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=230, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sc = load(spec).with_resilience("trimmed")
    ref = simulate(sc)
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    plain = simulate(sc.with_resilience("off"))
    assert not np.array_equal(plain.xhat, ref.xhat)  # the trimmed term did act
