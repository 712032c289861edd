"""Fault detection and isolation (agents/fdi.py): the detector against a naive term-by-term loop, the
residual against its definition, the team step against the paper's controller over the team, and the
simulator's isolation, exclusion and accommodation on the paper's experiment.

The end-to-end tests (lockstep runs equal to the simulator, a real-time run) are in test_fdi_runtime.py.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest
from e2e_helpers import noiseless_doc, paper_with

from agents.controller import Gains, input_estimates
from agents.fdi import ACTIONS, ArmClock, Detector, FdiParams, arm_time, block_norms, diameter_steps, residual
from agents.observer import excluding_step, observer_controller_step
from agents.references import CirclePath, OffsetFormation, StaticPoint, circle_offsets, desired
from experiment.scenario import ScenarioError, load, parse
from formation.sim import simulator as sim
from topology.graph import Graph
from topology.schedule import Crash, Schedule

EVENT_ORDER = {"excluded": 0, "isolated": 1, "compensating": 2, "recovered": 3}


def params(**overrides: Any) -> FdiParams:
    base = {"action": "report", "filter": 1.0, "threshold_own": 0.01, "threshold_other": 0.005, "persistence": 5,
            "dominance": 2.0, "arm_after": 1.0, "give_up": 2.0, "compensation_gain": 1.0,
            "max_compensation": 0.08, "horizon": 7}
    base.update(overrides)
    return FdiParams(**base)


# --------------------------------------------------------------------------- the naive detector


def naive_detector(p: FdiParams, n: int, dt: float, rs: np.ndarray, ups: np.ndarray,
                   judging: np.ndarray) -> tuple[list[tuple], dict[int, dict[str, Any]]]:
    """The detector of docs/equations.md written out term by term, one observer and one robot at a time."""
    alpha = dt / p.filter
    give_up = max(1, round(p.give_up / dt))
    st = {i: {"rbar": np.zeros((n, rs.shape[-1])), "z": [0.0] * n, "streak": 0, "prev": None,
              "isolated": set(), "excluded": set(), "known": {}, "pending": {}, "fhat": np.zeros(rs.shape[-1]),
              "comp": False} for i in range(n)}
    events: list[tuple] = []

    def theta(i: int, j: int) -> float:
        return p.threshold_own if i == j else p.threshold_other

    def event(k: int, i: int, name: str, j: int) -> None:
        s = st[i]
        events.append((k, i + 1, name, j + 1, s["z"][j], s["z"][j] * theta(i, j)))

    def announce(k: int, i: int, j: int) -> None:
        known = st[i]["known"]
        known[j] = min(known.get(j, math.inf), k + p.horizon)

    for k in range(rs.shape[0]):
        up = ups[k]
        for i in range(n):  # exclusions come into force first
            s = st[i]
            if not up[i]:
                continue
            for j, effect in s["known"].items():
                if effect <= k and j not in s["excluded"]:
                    s["excluded"].add(j)
                    s["pending"].pop(j, None)
                    event(k, i, "excluded", j)
        for i in range(n):
            s = st[i]
            if not up[i]:
                continue
            s["rbar"] = s["rbar"] + alpha * (rs[k, i] - s["rbar"])
            s["z"] = [float(np.sqrt(np.sum(s["rbar"][j] ** 2))) / theta(i, j) for j in range(n)]
            z = s["z"]
            cands = [j for j in range(n) if up[j] and j not in s["isolated"] and j not in s["excluded"]]
            stands = False
            if cands:
                a = max(cands, key=lambda j: (z[j], -j))  # the largest z, the lowest id on a tie
                b = max([z[j] for j in cands if j != a], default=0.0)
                stands = z[a] > 1.0 and z[a] >= p.dominance * b
            if not stands:
                s["streak"], s["prev"] = 0, None
            else:
                s["streak"] = s["streak"] + 1 if s["prev"] == a else 1
                s["prev"] = a
            if stands and judging[k, i] and s["streak"] >= p.persistence:
                s["isolated"].add(a)
                s["streak"], s["prev"] = 0, None
                event(k, i, "isolated", a)
                if p.action == "exclude":
                    announce(k, i, a)
                elif p.action == "accommodate":
                    if a == i:
                        s["comp"] = True
                        event(k, i, "compensating", a)
                    else:
                        s["pending"][a] = k + give_up
            if p.action == "accommodate":
                for j in sorted(t for t, at in s["pending"].items() if at <= k):
                    del s["pending"][j]
                    if j in s["excluded"]:
                        continue
                    b = max([z[m] for m in range(n) if up[m] and m not in s["isolated"]
                             and m not in s["excluded"] and m != j], default=0.0)
                    if z[j] > 1.0 and z[j] >= p.dominance * b:
                        announce(k, i, j)
                    else:
                        s["isolated"].discard(j)
                        event(k, i, "recovered", j)
                if s["comp"]:
                    f = s["fhat"] + p.compensation_gain * dt * s["rbar"][i]
                    norm = float(np.sqrt(np.sum(f**2)))
                    s["fhat"] = f * (p.max_compensation / norm) if norm > p.max_compensation else f
    return events, st


def synthetic_residuals(seed: int, n: int = 5, dim: int = 2, steps: int = 500, dt: float = 0.05
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual streams with a fault that rises in every observer's block of one robot (and ends in some
    seeds), common-mode bursts in every block, noise, robots down for a while, and an arming time."""
    rng = np.random.default_rng(seed)
    rs = rng.normal(0.0, 0.0015, size=(steps, n, n, dim))
    target = int(rng.integers(n))
    start, end = int(rng.integers(40, 150)), int(rng.integers(250, 600))
    mag = rng.uniform(0.01, 0.08) * np.array([1.0, 0.3])[:dim]
    t = np.arange(steps)
    ramp = np.where((t >= start) & (t < end), 1.0 - np.exp(-(t - start) * dt / 0.8), 0.0)
    rs[:, :, target, :] += ramp[:, None, None] * mag
    rs[:, target, target, :] += ramp[:, None] * mag  # the faulty robot's own block rises more
    burst = int(rng.integers(100, 400))
    rs[burst:burst + 30] += rng.normal(0.0, 0.02, size=(dim,))  # common mode: every block of every observer
    ups = np.ones((steps, n), dtype=bool)
    if seed % 2:
        down = int(rng.integers(n))
        a = int(rng.integers(100, 300))
        ups[a:a + 60, down] = False
    judging = np.zeros((steps, n), dtype=bool)
    judging[int(rng.integers(10, 40)):] = True
    return rs, ups, judging


def run_detector_batched(p: FdiParams, rs: np.ndarray, ups: np.ndarray, judging: np.ndarray,
                         dt: float) -> tuple[list, Detector]:
    n = rs.shape[1]
    det = Detector(p, n, rs.shape[-1], range(n), dt)
    events = []
    for k in range(rs.shape[0]):
        events += det.enter(k, ups[k])
        events += det.judge(k, rs[k], ups[k], judging[k], ups[k])
    return events, det


def run_detector_per_robot(p: FdiParams, rs: np.ndarray, ups: np.ndarray, judging: np.ndarray,
                           dt: float) -> tuple[list, list[Detector]]:
    """One R = 1 detector per robot, as each robot process runs its own."""
    n = rs.shape[1]
    dets = [Detector(p, n, rs.shape[-1], [i], dt) for i in range(n)]
    events = []
    for k in range(rs.shape[0]):
        for i, det in enumerate(dets):
            if ups[k, i]:
                events += det.enter(k)
                events += det.judge(k, rs[k, i][None], ups[k], judging[k, i:i + 1])
    return events, dets


def _key(e: Any) -> tuple:
    return (e[0], e[1], EVENT_ORDER[e[2]], e[3])


def as_tuples(events: list) -> list[tuple]:
    return sorted(((e.step, e.observer, e.event, e.target, e.z, e.residual) for e in events), key=_key)


@pytest.mark.parametrize("action", ACTIONS)
@pytest.mark.parametrize("seed", range(8))
def test_detector_equals_the_naive_loop(action: str, seed: int) -> None:
    dt = 0.05
    p = params(action=action)
    rs, ups, judging = synthetic_residuals(seed, dt=dt)
    want, st = naive_detector(p, rs.shape[1], dt, rs, ups, judging)
    want = sorted(want, key=_key)
    got_b, det = run_detector_batched(p, rs, ups, judging, dt)
    got_r, dets = run_detector_per_robot(p, rs, ups, judging, dt)
    for got in (as_tuples(got_b), as_tuples(got_r)):
        assert [e[:4] for e in got] == [e[:4] for e in want]
        np.testing.assert_allclose([e[4:] for e in got], [e[4:] for e in want], rtol=1e-12, atol=1e-15)
    assert any(e[2] == "isolated" for e in want), "the stream should make someone isolate the faulty robot"
    for i in range(rs.shape[1]):
        s = st[i]
        for d, row in ((det, i), (dets[i], 0)):
            np.testing.assert_allclose(d.rbar[row], s["rbar"], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(d.fhat[row], s["fhat"], rtol=1e-12, atol=1e-15)
            assert set(np.flatnonzero(d.isolated[row])) == s["isolated"]
            assert set(np.flatnonzero(d.excluded[row])) == s["excluded"]
            assert d.knowledge[row] == s["known"]
    # the batched detector and the robots' own detectors agree to the bit
    for i in range(rs.shape[1]):
        assert np.array_equal(det.rbar[i], dets[i].rbar[0]) and np.array_equal(det.z[i], dets[i].z[0])


def test_exclusions_merge_earliest_first_and_come_into_force_at_their_step() -> None:
    det = Detector(params(action="exclude"), 4, 2, [0, 1], 0.05)
    det.merge(0, [(2, 30), (3, 50)])
    det.merge(0, [(2, 40), (3, 45)])  # later for 2 (ignored), earlier for 3 (taken)
    assert det.knowledge[0] == {2: 30, 3: 45}
    assert det.carried(0) == ((2, 30), (3, 45))
    assert det.enter(29) == []
    events = det.enter(30)
    assert [(e.step, e.observer, e.event, e.target) for e in events] == [(30, 1, "excluded", 3)]
    assert det.excluded_set(0) == frozenset({2}) and det.excluded_set(1) == frozenset()
    assert det.enter(30) == []  # once
    det.reset(0, {1: 3})
    assert det.knowledge[0] == {1: 3} and not det.excluded[0].any()


def test_block_norms_are_the_same_bits_for_a_batch_and_a_row() -> None:
    v = np.random.default_rng(1).normal(size=(6, 6, 2))
    whole = block_norms(v)
    for i in range(6):
        assert np.array_equal(block_norms(v[i:i + 1]), whole[i:i + 1])
    np.testing.assert_allclose(whole, np.linalg.norm(v, axis=-1), rtol=1e-15)
    v3 = np.random.default_rng(2).normal(size=(3, 4, 3))
    np.testing.assert_allclose(block_norms(v3), np.linalg.norm(v3, axis=-1), rtol=1e-15)


def test_bad_parameters_are_refused_by_name() -> None:
    for key, value, text in [("action", "panic", "action"), ("filter", 0.0, "filter"),
                             ("dominance", 0.5, "dominance"), ("persistence", 0, "persistence"),
                             ("horizon", 1.5, "horizon"), ("arm_after", -1.0, "arm_after")]:
        with pytest.raises(ValueError, match=text):
            params(**{key: value})


# --------------------------------------------------------------------------- the residual and the team step


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_the_residual_is_the_innovation_of_the_observer_step(dim: int) -> None:
    rng = np.random.default_rng(dim)
    n, dt = 6, 0.05
    gains = Gains(0.7, 0.5, 0.8)
    des = desired(StaticPoint((0.3,) * dim), OffsetFormation(rng.normal(size=(n, dim))), 0.0)
    xhat = rng.normal(size=(n, n, dim))
    y = rng.normal(size=(n, dim))
    adjacency = (rng.random((n, n)) < 0.4).astype(float)
    np.fill_diagonal(adjacency, 0.0)
    sums = adjacency @ xhat.reshape(n, -1)
    sums = sums.reshape(xhat.shape)
    deg = adjacency.sum(axis=1).astype(int)
    rows = np.arange(n)
    r = residual(xhat, sums, deg, rows, y, gains.ko)
    nxt, _ = observer_controller_step(xhat, sums.copy(), deg, rows, y, des, gains, dt)
    uhat = input_estimates(xhat, des, gains)
    np.testing.assert_allclose(r, (nxt - xhat) / dt - uhat, atol=1e-12)
    for i in range(n):  # one robot's form is the same bits as its row of the batch
        assert np.array_equal(residual(xhat[i], sums[i], int(deg[i]), i, y[i], gains.ko), r[i])


def test_the_excluding_step_is_the_papers_controller_over_the_team() -> None:
    rng = np.random.default_rng(5)
    n, dim, dt = 6, 2, 0.05
    gains = Gains(0.6, 0.5, 0.5)
    formation = OffsetFormation(circle_offsets(n, 0.5), rotation_rate=0.1, circle_radius=0.5)
    path = CirclePath((1.0, 1.0), 0.8, 40.0)
    t = 3.2
    xhat = rng.normal(size=(n, dim))
    r = rng.normal(size=(n, dim))
    team = np.array([True, True, False, True, True, False])
    # everyone in the team: the ordinary step
    full = np.ones(n, dtype=bool)
    des_all = desired(path, formation, t)
    nxt, u = excluding_step(xhat, r, 2, full, des_all, gains, dt)
    np.testing.assert_allclose(nxt, xhat + dt * (r + input_estimates(xhat, des_all, gains)), atol=1e-12)
    np.testing.assert_allclose(u, input_estimates(xhat, des_all, gains)[2], atol=1e-12)
    # robots 3 and 6 out: the paper's controller on the 4-robot team's own estimate, 0 for the others
    des_team = desired(path, formation.for_team(team), t)
    nxt, u = excluding_step(xhat, r, 1, team, des_team, gains, dt)
    sub = OffsetFormation(circle_offsets(4, 0.5), rotation_rate=0.1)
    want_team = input_estimates(xhat[team], desired(path, sub, t), gains)
    uhat = np.zeros((n, dim))
    uhat[team] = want_team
    np.testing.assert_allclose(nxt, xhat + dt * (r + uhat), atol=1e-12)
    np.testing.assert_allclose(u, uhat[1], atol=1e-12)
    _, u_out = excluding_step(xhat, r, 2, team, des_team, gains, dt)
    assert np.array_equal(u_out, np.zeros(dim))  # an excluded robot parks
    # batched rows are the same bits as one robot's step
    batch = np.stack([xhat] * n)
    nxt_b, u_b = excluding_step(batch, np.stack([r] * n), np.arange(n), team, des_team, gains, dt)
    for i in range(n):
        a, b = excluding_step(xhat, r, i, team, des_team, gains, dt)
        assert np.array_equal(nxt_b[i], a) and np.array_equal(u_b[i], b)


def test_a_formation_replanned_over_the_team() -> None:
    circle = OffsetFormation(circle_offsets(5, 0.5), circle_radius=0.5)
    team = np.array([True, True, False, True, True])
    p = circle.for_team(team).base
    np.testing.assert_allclose(p[team], circle_offsets(4, 0.5), atol=1e-15)
    np.testing.assert_allclose(p[2], 0.0, atol=1e-15)
    np.testing.assert_allclose(p.sum(axis=0), 0.0, atol=1e-15)
    given = OffsetFormation(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]))
    q = given.for_team(np.array([True, True, True, False])).base
    np.testing.assert_allclose(q[:3], given.base[:3] - given.base[:3].mean(axis=0), atol=1e-15)
    np.testing.assert_allclose(q[3], 0.0, atol=1e-15)
    assert np.array_equal(circle.for_team(np.zeros(5, dtype=bool)).base, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="booleans"):
        circle.for_team(np.ones(3, dtype=bool))


def test_arming_counts_from_the_latest_restart() -> None:
    g = Graph.from_edges(3, [[1, 2], [2, 3], [3, 1]])
    sched = Schedule(g, crashes=(Crash(2, 5.0, 10.0), Crash(3, 20.0)))
    clock = ArmClock(sched, 0.1)
    assert not clock.judging(39, 4.0) and clock.judging(40, 4.0)
    assert not clock.judging(139, 4.0) and clock.judging(140, 4.0)  # robot 2 restarted at step 100
    assert clock.judging(600, 4.0)
    assert not clock.judging(160, 4.0, own_start_step=130)  # a process that joined at step 130 itself
    assert arm_time(sched, 0.1, 12.0) == pytest.approx(10.0) and arm_time(sched, 0.1, 9.0) == 0.0


def test_the_diameter_follows_the_direction_information_flows() -> None:
    ring = Graph.from_edges(6, [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 1]])
    assert diameter_steps(Schedule(ring)) == 3
    directed = Graph.from_edges(4, [[1, 2], [2, 3], [3, 4], [4, 1]], directed=True)
    assert diameter_steps(Schedule(directed)) == 3
    path = Graph.from_edges(4, [[1, 2], [2, 3]])  # robot 4 unreached: N - 1
    assert diameter_steps(Schedule(path)) == 3


# --------------------------------------------------------------------------- the scenario's [fdi] table


def test_the_fdi_table_is_validated_like_the_rest() -> None:
    doc = noiseless_doc(fdi={"action": "exclude", "threshold_own": 0.02})
    sc = parse(doc, "s.toml")
    assert sc.fdi.action == "exclude" and sc.fdi.threshold_own == 0.02
    assert sc.fdi.horizon >= diameter_steps(sc.schedule)
    for table, text in [({"action": "panic"}, "'fdi.action' must be one of"),
                        ({"threshold": 0.1}, "unknown key 'fdi.threshold'"),
                        ({"filter": -1.0}, "'fdi.filter' must be > 0"),
                        ({"persistence": 0}, "'fdi.persistence' must be an integer >= 1"),
                        ({"horizon": 1}, "'fdi.horizon' .* must be at least the graph's diameter"),
                        ({"dominance": 0.9}, "'fdi.dominance' must be >= 1"),
                        ({"persistence": 2.5}, "'fdi.persistence' must be of type int")]:
        with pytest.raises(ScenarioError, match=text):
            parse(noiseless_doc(fdi=table), "s.toml")
    assert parse(noiseless_doc(), "s.toml").fdi is None
    on = parse(noiseless_doc(), "s.toml").with_fdi("accommodate")
    assert on.fdi.action == "accommodate" and "[fdi]" in on.text
    with pytest.raises(ScenarioError, match="fdi action"):
        parse(noiseless_doc(), "s.toml").with_fdi("nope")


# --------------------------------------------------------------------------- the simulator


STUCK = [{"agent": 3, "start": 18.0, "kind": "stuck"}]
BIAS = [{"agent": 3, "start": 18.0, "kind": "bias", "bias": [0.04, 0.0]}]


@pytest.mark.parametrize(("label", "overrides"), [
    ("paper", {}),
    ("2 cm noise", {"noise": {"position_std": 0.02}}),
    ("switches", {"topology": {"directed": False, "edges": [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]],
                               "switch": [{"at": 22.0, "edges": [[1, 2], [1, 3], [1, 4], [1, 5], [2, 3]]},
                                          {"at": 35.0, "edges": [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]}]}}),
    ("drops and delays", {"faults": [{"link": [1, 2], "start": 21.0, "end": 30.0, "kind": "drop"},
                                     {"link": [3, 4], "start": 25.0, "end": 40.0, "kind": "delay", "steps": 3}]}),
    ("20 % loss", {"faults": [{"link": [a, b], "start": 0.0, "kind": "loss", "p": 0.2}
                              for a, b in [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]]}),
])
def test_no_isolation_on_fault_free_runs(label: str, overrides: dict[str, Any]) -> None:
    for seed in (1, 2, 3):
        sc = paper_with("report", seed=seed, **overrides)
        _, summ, fdi = sim.run_fdi(sc)
        assert summ["fdi"]["isolations"] == [], (label, seed, summ["fdi"]["isolations"])


def test_exclusion_leaves_a_team_that_re_forms() -> None:
    sc = paper_with("exclude", STUCK)
    _, summ, fdi = sim.run_fdi(sc)
    iso = summ["fdi"]["isolations"]
    assert {o for o, t, _ in iso if t == 3} == {1, 2, 3, 4, 5}, iso  # the team names robot 3
    assert {t for _, t, _ in iso} == {3}
    effect = summ["fdi"]["excluded"]["3"]
    assert effect == min(k for _, _, k in iso) + sc.fdi.horizon
    assert summ["final"]["centroid_error"] < 0.01 and summ["final"]["formation_error"] < 0.01
    delays = summ["fdi"]["detection_delay_s"][0]["delays"]
    assert all(v is not None and v < 10.0 for v in delays.values()), delays
    # without fault detection the stuck robot drags the team
    _, plain = sim.run(paper_with(None, STUCK))
    assert plain["final"]["formation_error"] > 0.5


def test_accommodation_compensates_a_bias_and_nobody_excludes_it() -> None:
    _, without, _ = sim.run_fdi(paper_with("report", BIAS))
    assert without["final"]["formation_error"] > 0.1
    _, summ, fdi = sim.run_fdi(paper_with("accommodate", BIAS))
    assert summ["final"]["formation_error"] < 0.01, summ["final"]
    assert summ["fdi"]["excluded"] == {}
    assert [3, 3] in [[o, t] for o, t, _ in summ["fdi"]["isolations"]]  # it named itself
    np.testing.assert_allclose(summ["fdi"]["compensation"]["3"], [0.04, 0.0], atol=0.005)
    assert all(t == 3 for t in map(int, summ["fdi"]["recovered"]))


def test_a_stuck_robot_under_accommodate_is_excluded_after_give_up() -> None:
    sc = paper_with("accommodate", STUCK)
    _, summ, fdi = sim.run_fdi(sc)
    first = min(k for o, t, k in summ["fdi"]["isolations"] if t == 3 and o != 3)
    give_up = round(sc.fdi.give_up / sc.dt)
    assert summ["fdi"]["excluded"]["3"] == first + give_up + sc.fdi.horizon
    assert summ["final"]["formation_error"] < 0.01


def test_report_leaves_the_run_as_it_was() -> None:
    plain = sim.simulate(paper_with(None, STUCK))
    sc = paper_with("report", STUCK)
    trace, fdi = sim.simulate_fdi(sc)
    assert np.array_equal(plain.x, trace.x) and np.array_equal(plain.xhat, trace.xhat)
    assert trace.fdi_z.shape == (sc.n_steps + 1, 5, 5) and trace.team is None


def test_a_restart_starts_a_fresh_detector_that_knows_its_sources_exclusions() -> None:
    sc = paper_with("exclude", STUCK, crashes=[{"agent": 1, "at": 30.0, "restart": 32.0}])
    trace, fdi = sim.simulate_fdi(sc)
    excl = [e for e in fdi.events if e.event == "excluded"]
    restart_step = round(32.0 / sc.dt)
    # robot 1 applies robot 3's exclusion again when its new process starts (warm from robot 2)
    assert [e.step for e in excl if e.observer == 1] == [min(e.step for e in excl), restart_step]
    assert fdi.det.excluded[0, 2] and fdi.det.rbar[0].any()
    assert not any(e.event == "isolated" and e.observer == 1 and e.step >= restart_step for e in fdi.events)


# --------------------------------------------------------------------------- the command line


def test_check_judges_the_thresholds_by_fault_free_simulations(tmp_path) -> None:
    from e2e_helpers import run_cli

    r = run_cli(["check"], timeout=120)
    assert r.returncode == 0, r.stderr
    assert "fault detection ([fdi]): action report" in r.stdout
    assert "fault-free reference simulations" in r.stdout and "x above it" in r.stdout
    assert "warning" not in r.stderr
    doc = copy.deepcopy(load("paper").raw)
    doc["fdi"].update(threshold_own=0.002, threshold_other=0.001)  # below the noise floor
    path = tmp_path / "touchy.toml"
    path.write_text(__import__("experiment.scenario", fromlist=["dumps"]).dumps(doc))
    r = run_cli(["check", path, "--seeds", "1"], timeout=120)
    assert r.returncode == 0, r.stderr
    assert "warning: a fault-free run (seed 1) would isolate: robot" in r.stderr
    r = run_cli(["check", "--fdi", "off"], timeout=60)
    assert "fault detection: off" in r.stdout


def test_calibrate_suggests_a_table_that_loads(tmp_path) -> None:
    from e2e_helpers import run_cli

    out = tmp_path / "fdi.toml"
    r = run_cli(["calibrate", "--robot", "point", "--runs", "2", "--margin", "2", "-o", out], timeout=100)
    assert r.returncode == 0, r.stderr
    assert "reference simulator" in r.stdout and "<- arm_after" in r.stdout
    table = __import__("tomllib").loads(out.read_text())["fdi"]
    doc = copy.deepcopy(load("paper").raw)
    doc["fdi"] = table
    sc = parse(doc, str(out))
    floors = [float(line.split()[2]) for line in r.stdout.splitlines() if line.strip().endswith("<- arm_after")]
    assert sc.fdi.threshold_own == pytest.approx(2 * floors[0], rel=0.02)
    _, summ, _ = sim.run_fdi(sc)
    assert summ["fdi"]["isolations"] == []
