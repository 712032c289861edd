"""``[resilience]`` blocklist beside ``[fdi]`` (the paper's own table), and a restarted robot that catches up on the
team's blocklist (docs/resilience.md, "Beside fault detection" and "A restarted robot").

The simulator's tests first, then the lockstep runs (``beside``): each equals ``formation sim DIR/replay.toml`` bit
for bit, as ``tests/test_blocklist.py`` checks for the blocklist alone.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import unique_ns

from agents.accuse import AccuseParams, Accuser
from experiment.scenario import Scenario, dumps, load, parse
from formation.sim.simulator import Trace, run_all, simulate_fdi

LIE_AT = 21.0  # the team still moves along the U (it ends near 24 s)
LIE = {"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0]}
LIE_STEP = 420


def paper(duration: float, *, fdi: str | None = None, resilience: str | None = "blocklist", **keys: Any
          ) -> Scenario:
    """The built-in paper scenario, its own ``[fdi]`` table kept (action ``report``, or ``fdi``), ``duration``
    long, with ``keys`` (top-level tables) and ``--resilience resilience``."""
    doc = copy.deepcopy(load("paper").raw)
    doc.update(copy.deepcopy(keys), duration=duration)
    if fdi is not None:
        doc["fdi"]["action"] = fdi
    sc = parse(doc, "<test>")
    return sc.with_resilience(resilience) if resilience is not None else sc


def events(summ: dict[str, Any]) -> tuple[set[int], set[int], set[int]]:
    """(blocklisted, FDI-excluded, FDI-isolated) robots of a summary."""
    res, fdi = summ["resilience"], summ["fdi"]
    return ({int(v) for v in res["blocklisted"]}, {int(v) for v in fdi["excluded"]},
            {t for _, t, _ in fdi["isolations"]})


# --------------------------------------------------------------------------- the simulator
def test_the_paper_with_its_fdi_and_the_blocklist_blocklists_the_liar_and_nobody_honest() -> None:
    sc = paper(40.0, robot_faults=[LIE])
    assert sc.fdi is not None and sc.fdi.action == "report"
    trace, summ, fdi, blk = run_all(sc)
    assert fdi is not None and blk is not None
    blocklisted, excluded, isolated = events(summ)
    assert blocklisted == {3} and summ["resilience"]["false_blocklisted"] == []
    assert excluded == set() and isolated == {3}  # FDI (report) names the liar too (its own block is off), nobody else
    by = {e.observer: e.step for e in blk.events if e.event == "blocklisted"}
    assert set(by) == {1, 2, 3, 4, 5} and len(set(by.values())) == 1
    assert (by[1] - LIE_STEP) * sc.dt <= 5.0
    assert trace.team is not None and not trace.team[-1, 2] and trace.team[-1, [0, 1, 3, 4]].all()
    # the FDI's z is still recorded beside the blocklist, every step
    assert trace.fdi_z is not None and np.isfinite(trace.fdi_z).all()


def test_without_a_lie_the_paper_with_the_blocklist_beside_its_fdi_is_the_paper_bit_for_bit() -> None:
    plain, plain_fdi = simulate_fdi(paper(60.0, resilience=None))
    both, both_fdi = simulate_fdi(paper(60.0))
    assert plain_fdi is not None and both_fdi is not None
    for name in ("x", "xhat", "estimation_error", "formation_error", "centroid_error", "fdi_z"):
        assert np.array_equal(getattr(both, name), getattr(plain, name), equal_nan=True), name
    assert both_fdi.events == plain_fdi.events and both.team is None


def actuator_and_liar(duration: float) -> Scenario:
    """``--fdi exclude``: robot 1 stuck from 20.5 s (while the team moves), robot 3 lying from 21 s."""
    return paper(duration, fdi="exclude", robot_faults=[LIE],
                 actuator_faults=[{"agent": 1, "start": 20.5, "kind": "stuck"}])


def assert_each_named_by_its_mechanism(summ: dict[str, Any]) -> None:
    """The stuck robot 1 is FDI's alone; the liar 3 is blocklisted (at 22 s) and, its own block being off, also
    isolated and excluded by FDI (at 24.5 s, when it is out already: nothing changes); robots 2, 4, 5 by neither."""
    blocklisted, excluded, isolated = events(summ)
    assert blocklisted == {3} and summ["resilience"]["false_blocklisted"] == []
    assert {v for _, v, _ in summ["resilience"]["accusations"] if v != 2} == {3}  # the stuck robot: never accused
    assert excluded == {1, 3} and isolated == {1, 3}
    assert summ["resilience"]["blocklisted"]["3"] < summ["fdi"]["excluded"]["3"]


def test_an_actuator_fault_and_a_liar_are_each_named_by_their_own_mechanism() -> None:
    sc = actuator_and_liar(40.0)
    trace, summ, fdi, blk = run_all(sc)
    assert fdi is not None and blk is not None
    assert_each_named_by_its_mechanism(summ)
    # every robot steps over the team without both, re-planned over robots 2, 4 and 5
    assert blk.acc.blocked[:, 2].all() and blk.acc.blocked.sum() == 5
    assert fdi.det.excluded[:, [0, 2]].all() and not fdi.det.excluded[:, [1, 3, 4]].any()
    assert trace.team is not None and trace.team[-1].tolist() == [False, True, False, True, True]
    assert trace.formation_error[-1] < sc.tolerance


# --------------------------------------------------------------------------- a restarted robot
def accuser(n: int = 5) -> Accuser:
    ring = np.array([[min(abs(a - b), n - abs(a - b)) for b in range(n)] for a in range(n)])
    return Accuser(AccuseParams(horizon=10, slack=2), n, 2, range(n), 0.05, ring)


def test_a_running_robot_refuses_old_accusations_and_a_restarted_one_takes_them_by_the_quorum() -> None:
    acc = accuser()
    old = [(1, 2, 100), (3, 2, 100)]  # robots 2 and 4 accused robot 3 (0-based ids), 300 steps ago
    acc.merge(0, old, 400)
    assert acc.knowledge[0] == {} and acc.enter(400) == []
    acc.reset(0, 400)  # robot 1 restarts at step 400: it catches up for `horizon` steps
    acc.merge(0, old, 400)
    got = acc.enter(400)
    assert [(e.observer, e.event, e.target) for e in got] == [(1, "blocklisted", 3)]
    assert acc.blocklist[0] == {2: 110}
    acc.merge(0, [(4, 1, 100)], 410)  # past its catch-up: fresh ones only again
    assert (4, 1) not in acc.knowledge[0]


def test_a_liar_cannot_blocklist_an_honest_robot_by_lying_to_a_restarted_one() -> None:
    acc = accuser()
    acc.reset(0, 400)
    # the liar (robot 3) accuses robots 2 and 4; robot 5 accused robot 2 after the liar was blocklisted (an
    # honest relay settling back), which with the liar's would be a quorum of two
    acc.merge(0, [(2, 1, 100), (2, 3, 100), (1, 2, 101), (3, 2, 101), (4, 1, 300)], 400)
    got = acc.enter(400)
    assert [(e.event, e.target) for e in got] == [("blocklisted", 3)]
    assert 1 not in acc.blocklist[0] and not acc.blocked[0, 1]
    # the liar alone, with its own accusations only: nobody
    lone = accuser()
    lone.reset(0, 400)
    lone.merge(0, [(2, 1, 100), (2, 3, 100), (2, 4, 100)], 400)
    assert lone.enter(400) == []


def restart_after_blocklisting(duration: float, warm: bool) -> Scenario:
    """The paper without [fdi], robot 3 lying from 21 s (blocklisted at 22 s), robot 1 down from 23 s to 24 s."""
    return paper(duration, fdi=None, robot_faults=[LIE],
                 crashes=[{"agent": 1, "at": 23.0, "restart": 24.0, "warm": warm}]).with_fdi("off")


@pytest.mark.parametrize("warm", [True, False])
def test_a_restarted_robot_blocklists_the_liar_again_at_its_restart_step(warm: bool) -> None:
    sc = restart_after_blocklisting(60.0, warm)  # a cold start converges again within 36 s
    trace, summ, _, blk = run_all(sc)
    assert blk is not None
    bl = sorted((e.step, e.observer) for e in blk.events if e.event == "blocklisted" and e.target == 3)
    assert bl == [(440, 1), (440, 2), (440, 3), (440, 4), (440, 5), (480, 1)]
    assert summ["resilience"]["blocklisted"] == {"3": 440} and summ["resilience"]["false_blocklisted"] == []
    assert blk.acc.blocked[:, 2].all() and blk.acc.blocked.sum() == 5
    assert trace.formation_error[-1] < sc.tolerance


# --------------------------------------------------------------------------- lockstep
def lockstep(sc: Scenario, tmp_path: Path, tag: str, *flags: str) -> Path:
    spec = tmp_path / f"{tag}.toml"
    spec.write_text(dumps(sc.raw))
    out = tmp_path / tag
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns(tag), *flags]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def assert_lockstep_is_the_simulator(out: Path) -> tuple[dict[str, Any], Any, Any]:
    """The run's trace, errors, FDI and blocklist are ``formation sim DIR/replay.toml``'s, bit for bit."""
    ref, sim_summ, fdi, blk = run_all(load(out / "replay.toml"))
    got = Trace.load(out / "trace.npz")
    for name in ("x", "xhat", "estimation_error", "formation_error", "centroid_error"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    if ref.fdi_z is not None:
        np.testing.assert_array_equal(got.fdi_z, ref.fdi_z)
    summ = json.loads((out / "summary.json").read_text())
    assert summ["resilience"] == sim_summ["resilience"]
    if "fdi" in sim_summ:
        for key in ("isolations", "excluded", "false_isolations"):
            assert summ["fdi"][key] == sim_summ["fdi"][key], key
    lines = [json.loads(line) for line in (out / "resilience.jsonl").read_text().splitlines()]
    assert sorted((e["step"], e["robot"], e["event"], e["target"]) for e in lines) == sorted(
        (e.step, e.observer, e.event, e.target) for e in blk.events)
    return summ, fdi, blk


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_with_the_paper_its_fdi_and_the_blocklist(tmp_path: Path) -> None:
    doc = copy.deepcopy(load("paper").raw)
    doc.update(duration=26.0, robot_faults=[LIE])
    out = lockstep(parse(doc, "<test>"), tmp_path, "paper", "--resilience", "blocklist")
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    blocklisted, excluded, _ = events(summ)
    assert blocklisted == {3} and excluded == set() and summ["resilience"]["false_blocklisted"] == []
    assert summ["fdi"]["action"] == "report"


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_with_an_actuator_fault_and_a_liar(tmp_path: Path) -> None:
    out = lockstep(actuator_and_liar(28.0), tmp_path, "both")
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    assert_each_named_by_its_mechanism(summ)
    fdi_lines = [json.loads(line) for line in (out / "fdi.jsonl").read_text().splitlines()]
    assert {d["event"] for d in fdi_lines} == {"isolated", "excluded"}  # FDI's own events only


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_a_restarted_robot_learns_the_blocklist_as_the_simulator(tmp_path: Path) -> None:
    out = lockstep(restart_after_blocklisting(26.0, warm=False), tmp_path, "restart")
    summ, _, blk = assert_lockstep_is_the_simulator(out)
    assert summ["resilience"]["blocklisted"] == {"3": 440} and summ["resilience"]["false_blocklisted"] == []
    assert (480, 1, 3) in {(e.step, e.observer, e.target) for e in blk.events if e.event == "blocklisted"}
    assert "resilience: blocklisted robot 3 at step 480" in (out / "logs" / "agent_1.restart1.log").read_text()
