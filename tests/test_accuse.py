"""Accusations and the blocklist (agents.accuse), the lie kinds, and the evaluation loop on short cases."""

from __future__ import annotations

import numpy as np
import pytest
from e2e_helpers import paper_with

from agents.accuse import NO_EXCUSE, AccuseParams, Accuser, default_params, hops
from benchmarks import resilience_eval as ev
from experiment.scenario import ScenarioError, load

N, D = 5, 2


def ring_hops() -> np.ndarray:
    return hops(load("paper").schedule)


def accuser(**kw: object) -> Accuser:
    params = AccuseParams(**{"persistence": 3, "arm_after": 0.0, "horizon": 8, **kw})  # type: ignore[arg-type]
    return Accuser(params, N, D, range(N), 0.05, ring_hops())


def flood(acc: Accuser, k: int) -> None:
    """One lockstep step of the paper's ring: every robot merges what its neighbours carried."""
    carried = [acc.carried(j) for j in range(N)]
    for i in range(N):
        for j in ((i - 1) % N, (i + 1) % N):
            acc.merge(i, carried[j], k)


def test_hops_of_the_ring() -> None:
    h = ring_hops()
    assert h[0].tolist() == [0, 1, 2, 2, 1] and (h == h.T).all()


def test_a_quorum_is_f_plus_one_distinct_accusers_and_every_robot_blocklists_at_the_same_step() -> None:
    acc = accuser()
    events = []
    acc.announce(1, 2, 10)  # robot 2 accuses robot 3
    for k in range(11, 40):
        flood(acc, k)
        events += acc.enter(k)
    assert events == []  # one accuser is no quorum
    acc.announce(3, 2, 40)  # robot 4 too
    for k in range(41, 60):
        flood(acc, k)
        events += acc.enter(k)
    assert {(e.observer, e.target) for e in events} == {(i, 3) for i in range(1, 6)}
    assert {e.step for e in events} == {40 + 8}  # the second accusation's step + horizon, at every robot


def test_a_liar_alone_cannot_blocklist_anyone() -> None:
    acc = accuser()
    events = []
    for target in (0, 1, 3, 4):
        acc.announce(2, target, 5)
    for k in range(6, 80):
        flood(acc, k)
        events += acc.enter(k)
    assert events == []
    assert acc.carried(0) == ((2, 0, 5), (2, 1, 5), (2, 3, 5), (2, 4, 5))  # known everywhere, counted once


def test_an_accusation_released_late_is_refused_by_every_robot_alike() -> None:
    acc = accuser(slack=0)
    acc.knowledge[2][(2, 4)] = 10  # robot 3 claims at step 20 an accusation of step 10
    for k in range(20, 30):
        flood(acc, k)
    assert [acc.knowledge[i] for i in (0, 1, 3, 4)] == [{}, {}, {}, {}]
    fresh = accuser(slack=0)
    fresh.announce(2, 4, 20)
    for k in range(21, 30):
        flood(fresh, k)
    assert all(fresh.knowledge[i] == {(2, 4): 20} for i in range(N))


def _observe_steps(acc: Accuser, lie: float, excuse: float, steps: int = 60) -> list:
    """Robot 1 (row 0) hears robots 2 and 5; robot 2 publishes ``lie`` [m] more on block 3 and carries
    ``excuse`` as its largest score for a sender other than robot 1."""
    events = []
    xhat = np.zeros((N, N, D))
    y = np.zeros((N, D))
    crossing = np.zeros((N, N), dtype=bool)
    crossing[0, [1, 4]] = True
    ex = [NO_EXCUSE] * N
    ex[1] = ((2, excuse), (0, 0.0))
    for k in range(steps):
        pub = xhat.copy()
        pub[1, 2, 0] += lie
        events += acc.observe(k, pub, xhat, y, crossing, ex, np.ones(N, dtype=bool))
    return events


def test_a_sender_that_stands_out_alone_is_accused() -> None:
    events = _observe_steps(accuser(), 0.2, 0.0)
    assert [(e.observer, e.event, e.target) for e in events] == [(1, "accused", 2)]


def test_an_honest_relay_is_not_accused_when_its_own_neighbour_explains_it() -> None:
    # robot 2 stands out at robot 1, but it sees its other neighbour (the liar, robot 3) off by more
    assert _observe_steps(accuser(), 0.2, 12.0) == []


def test_the_relay_case_of_the_issue_and_a_liar_that_accuses_the_relays() -> None:
    # liar 3, 15 cm on its own block: its neighbours 2 and 4 accuse it; robots 1 and 5 (one hop further)
    # accuse neither relay; the liar's own accusations of the relays 2 and 4 make no quorum
    for kind in ("own", "own+accuse"):
        r = ev.evaluate("ring5", kind, 0.15, 3, 1)
        accused = [(e.observer, e.target) for e in r.events if e.event == "accused"]
        assert sorted(accused) == [(2, 3), (4, 3)], kind
        assert r.honest_blocklisted == []
        assert all(v is not None and v <= 5.0 for v in r.delays.values())  # by every honest robot within 5 s
        steps = {e.step for e in r.events if e.event == "blocklisted"}
        assert len(steps) == 1  # the same effect step everywhere
        assert r.form_err < 0.01  # the honest team, re-planned without robot 3


def test_without_lies_nobody_is_accused_after_arming() -> None:
    for team in ("ring5", "ring7"):
        r = ev.evaluate(team, "none", 0.0, 1, 1)
        assert r.events == [] and r.honest_blocklisted == []


@pytest.mark.parametrize("kind", ["all", "frozen", "far", "neighbour"])
def test_other_lie_kinds_are_blocklisted_and_no_honest_robot_is(kind: str) -> None:
    r = ev.evaluate("ring5", kind, 0.1, 3, 1)
    assert r.honest_blocklisted == []
    assert all(v is not None and v <= 5.0 for v in r.delays.values())


def test_a_liar_that_only_accuses_blocklists_nobody() -> None:
    r = ev.evaluate("ring7", "accuse", 0.0, 4, 1)
    assert [e for e in r.events if e.event == "blocklisted"] == []


def test_default_params_are_computed_from_the_scenario() -> None:
    sc = load("paper")
    p = default_params(sc.schedule, sc.dt, sc.position_std)
    assert p.horizon == 2 * 2 + 4 + p.slack and p.persistence == 10 and p.threshold_own == 0.03
    with pytest.raises(ValueError, match="accusation dominance must be"):
        AccuseParams(dominance=0.5)
    with pytest.raises(ValueError, match="accusation f must be an integer >= 0"):
        AccuseParams(f=-1)


# ---------------------------------------------------------------------- the lie kinds
def lie(**entry: object) -> list[dict]:
    return [{"agent": 3, "start": 30.0, "end": 40.0, "kind": "lie", **entry}]


def test_lie_kinds_change_what_the_liar_publishes() -> None:
    est = np.arange(10.0).reshape(5, 2)
    sc = paper_with(robot_faults=lie(mode="drift", rate=[0.1, 0.0], blocks="all"))
    pub = sc.published(est, 3, 700)  # 5 s in
    np.testing.assert_allclose(pub - est, [[0.5, 0.0]] * 5)
    sc = paper_with(robot_faults=lie(mode="noise", std=0.1, blocks=[1, 2]))
    a, b = sc.published(est, 3, 650), sc.published(est, 3, 650)
    np.testing.assert_array_equal(a, b)  # counter-based: the simulator and the robot draw the same
    assert (a[:2] != est[:2]).all() and (a[2:] == est[2:]).all()
    np.testing.assert_array_equal(sc.published_all(np.stack([est] * 5), 650)[2], a)
    sc = paper_with(robot_faults=lie(mode="frozen", blocks="all"))
    memory: dict = {}
    first = sc.published(est, 3, 600, memory)
    later = sc.published(est + 1.0, 3, 650, memory)
    np.testing.assert_array_equal(first, est)
    np.testing.assert_array_equal(later, est)  # the estimate of its first step, kept
    sc = paper_with(robot_faults=lie(offset=[0.1, 0.0], accuse=[2, 4]))
    assert sc.false_accusations(600) == [(3, 2), (3, 4)] and sc.false_accusations(601) == []
    again = sc.with_fault_tables(sc.fault_tables())
    assert again.robot_faults == sc.robot_faults


@pytest.mark.parametrize(("entry", "message"), [
    ({"mode": "sideways", "offset": [0.1, 0.0]}, "'robot_faults[0].mode' must be one of"),
    ({"mode": "frozen", "offset": [0.1, 0.0]}, "'robot_faults[0].offset' is not a key of a lie of mode 'frozen'"),
    ({"mode": "drift"}, "'robot_faults[0].rate' is required"),
    ({"mode": "noise", "std": -1.0}, "'robot_faults[0].std' must"),
    ({"offset": [0.1, 0.0], "blocks": "some"}, "'robot_faults[0].blocks' must be a non-empty list of robot ids or"),
    ({"offset": [0.1, 0.0], "accuse": [3]}, "'robot_faults[0].accuse' names the liar itself"),
    ({"offset": [0.1, 0.0], "accuse": [7]}, "'robot_faults[0].accuse' names robot 7"),
    ({"mode": "accuse"}, "'robot_faults[0].accuse' is required"),
])
def test_bad_lies_name_the_key(entry: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        paper_with(robot_faults=lie(**entry))
