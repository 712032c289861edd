"""FDI exclusions with a quorum beside the blocklist (docs/resilience.md, "Beside fault detection"): a liar that
announces an honest robot's exclusion (``[[robot_faults]] kind = "lie"``, ``false_fdi``) excludes nobody, and a
real actuator fault is still excluded, by every robot at one step.

The simulator's tests first, then the lockstep runs (``beside``): each equals ``formation sim DIR/replay.toml`` bit
for bit.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_resil_fdi import assert_lockstep_is_the_simulator, events, lockstep, paper

from agents.fdi import Detector
from bus import wire
from experiment.scenario import Scenario, ScenarioError, dumps, load, parse
from formation.sim.simulator import Trace, run_all

LIE_AT, LIE_STEP = 21.0, 420
#: robot 3 lies by 0.2 m on its own block (so that the blocklist names it) and announces robot 1's exclusion
FALSE_FDI = {"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "false_fdi": 1}
STUCK = [{"agent": 1, "start": 20.5, "kind": "stuck"}]


def exclusions(fdi: Any) -> list[tuple[int, int, int]]:
    """(step, observer, target) of every "excluded" event."""
    return sorted((e.step, e.observer, e.target) for e in fdi.events if e.event == "excluded")


# --------------------------------------------------------------------------- the lie key
def test_false_fdi_is_read_checked_and_written_back() -> None:
    sc = paper(30.0, fdi="exclude", robot_faults=[FALSE_FDI])
    assert sc.robot_faults[0].false_fdi == (1,)
    assert sc.false_exclusions(LIE_STEP) == [(3, 1)] and sc.false_exclusions(LIE_STEP + 1) == []
    again = parse(copy.deepcopy(sc.to_doc()), "<again>")
    assert again.robot_faults[0].false_fdi == (1,) and "false_fdi = [1]" in dumps(sc.to_doc())
    accuse_only = paper(30.0, robot_faults=[{"agent": 3, "start": LIE_AT, "kind": "lie", "mode": "accuse",
                                             "false_fdi": [1, 2]}])
    assert accuse_only.robot_faults[0].false_fdi == (1, 2) and accuse_only.robot_faults[0].accuse == ()
    for bad, why in ((3, "liar itself"), (9, "does not exist"), ("1", "robot ids"), ([1, 1], "twice")):
        with pytest.raises(ScenarioError, match=rf"robot_faults\[0\]\.false_fdi.*{why}"):
            paper(30.0, robot_faults=[{**FALSE_FDI, "false_fdi": bad}])


# --------------------------------------------------------------------------- the detector's quorum
def test_one_announcer_excludes_nobody_under_the_quorum_and_two_do_at_the_second_effect_step() -> None:
    sc = load("paper")
    assert sc.fdi is not None
    det = Detector(sc.fdi, 5, 2, range(5), sc.dt, quorum=1)
    det.merge(0, [(2, 0, 100)])  # robot 3 (a liar) announces robot 1's exclusion, effect step 100
    assert det.enter(200) == [] and not det.excluded.any()
    det.merge(0, [(1, 0, 130)])  # robot 2 too: a quorum of two, at the later effect step
    det.merge(1, [(2, 0, 100), (1, 0, 130)])
    assert det.enter(129) == []
    assert [(e.step, e.observer, e.event, e.target) for e in det.enter(130)] == [
        (130, 1, "excluded", 1), (130, 2, "excluded", 1)]
    # a blocklisted announcer does not count
    det2 = Detector(sc.fdi, 5, 2, range(5), sc.dt, quorum=1)
    det2.merge(0, [(2, 0, 100), (1, 0, 130)])
    blocked = np.zeros((5, 5), dtype=bool)
    blocked[0, 2] = True
    assert det2.enter(200, blocked=blocked) == [] and det2.knowledge[0] == {}
    # without a quorum one announcement excludes, as before
    plain = Detector(sc.fdi, 5, 2, range(5), sc.dt)
    plain.merge(0, [(0, 100)])
    assert [e.target for e in plain.enter(100)] == [1]
    # what an estimate carries: the announcements, on the wire as fdi.exq
    det.announce(140, 0, 3)
    carried = det.carried(0)
    assert carried == ((0, 3, 140 + sc.fdi.horizon), (1, 0, 130), (2, 0, 100))
    x = np.zeros((5, 2))
    fdi = wire.EstimateFdi(np.zeros(5), (), None, tuple((a + 1, v + 1, e) for a, v, e in carried))
    est = wire.decode_estimate(wire.encode_estimate(1, 7, 0.35, 0, x, fdi), sender=1, n_agents=5, dim=2)
    assert est.fdi is not None and est.fdi.claims == fdi.claims and est.fdi.excl == ()


@pytest.mark.parametrize(("claims", "reason"), [(((1, 6, 3),), "id_range"), (((1, 2, -1),), "field"),
                                                (((1, 2, 3), (1, 2, 4)), "field")])
def test_bad_announcements_on_the_wire_are_refused(claims: tuple[tuple[int, int, int], ...], reason: str) -> None:
    with pytest.raises(wire.MessageError) as exc:  # the encoder checks what it writes with the decoder's checks
        payload = wire.encode_estimate(1, 7, 0.35, 0, np.zeros((5, 2)), wire.EstimateFdi(np.zeros(5), (), None,
                                                                                          claims))
        wire.decode_estimate(payload, sender=1, n_agents=5, dim=2)
    assert exc.value.reason == reason


# --------------------------------------------------------------------------- the simulator
def false_fdi(duration: float, resilience: str | None) -> Scenario:
    """The paper with ``--fdi exclude``: robot 3 lies on its own block and announces robot 1's exclusion."""
    return paper(duration, fdi="exclude", resilience=resilience, robot_faults=[FALSE_FDI])


def test_without_resilience_a_false_announcement_excludes_an_honest_robot() -> None:
    _, summ, fdi, _ = run_all(false_fdi(40.0, None))
    assert fdi is not None
    assert summ["fdi"]["excluded"]["1"] == LIE_STEP + fdi.params.horizon  # the attack the quorum stops
    assert {o for _, o, t in exclusions(fdi) if t == 1} == {1, 2, 3, 4, 5}


def test_with_the_blocklist_nobody_excludes_the_honest_robot_and_the_liar_is_blocklisted() -> None:
    trace, summ, fdi, blk = run_all(false_fdi(40.0, "blocklist"))
    assert fdi is not None and blk is not None
    assert [x for x in exclusions(fdi) if x[2] == 1] == [] and not fdi.det.excluded[:, 0].any()
    blocklisted, excluded, _ = events(summ)
    assert blocklisted == {3} and summ["resilience"]["false_blocklisted"] == [] and excluded <= {3}
    assert trace.team is not None and trace.team[-1].tolist() == [True, True, False, True, True]
    assert trace.formation_error[-1] < 0.01


def test_an_actuator_fault_is_still_excluded_under_the_quorum_by_every_robot_at_one_step() -> None:
    plain = paper(40.0, fdi="exclude", resilience=None, actuator_faults=STUCK)
    _, plain_summ, plain_fdi, _ = run_all(plain)
    trace, summ, fdi, blk = run_all(plain.with_resilience("blocklist"))
    assert plain_fdi is not None and fdi is not None and blk is not None
    isolations = sorted(s for _, t, s in summ["fdi"]["isolations"] if t == 1)
    assert len(isolations) == 5  # every robot isolates the stuck one
    assert plain_summ["fdi"]["excluded"] == {"1": isolations[0] + fdi.params.horizon}  # the first announcer's
    assert summ["fdi"]["excluded"] == {"1": isolations[1] + fdi.params.horizon}  # the second's: the quorum's
    assert {s for s, _, t in exclusions(fdi) if t == 1} == {isolations[1] + fdi.params.horizon}
    assert {o for _, o, t in exclusions(fdi) if t == 1} == {1, 2, 3, 4, 5}
    assert summ["resilience"]["blocklisted"] == {} and summ["resilience"]["accusations"] == []
    assert trace.formation_error[-1] < plain.tolerance


# --------------------------------------------------------------------------- lockstep
@pytest.mark.beside
@pytest.mark.timeout(300)
@pytest.mark.parametrize("resilience", ["blocklist", None])
def test_lockstep_equals_the_simulator_with_a_false_announcement(tmp_path: Path, resilience: str | None) -> None:
    """With the blocklist the robots' quorum refuses the liar's announcement; without, the robots exclude the
    honest robot as the simulator does (the same announcement path)."""
    out = lockstep(false_fdi(28.0, resilience), tmp_path, f"false-fdi-{resilience}")
    ref, sim_summ, fdi, _ = run_all(load(out / "replay.toml"))
    if resilience is None:
        got = Trace.load(out / "trace.npz")
        for name in ("x", "xhat", "estimation_error", "formation_error", "fdi_z"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
        summ = json.loads((out / "summary.json").read_text())
        assert summ["fdi"]["excluded"] == sim_summ["fdi"]["excluded"] and "1" in summ["fdi"]["excluded"]
        return
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    blocklisted, excluded, _ = events(summ)
    assert blocklisted == {3} and 1 not in excluded and summ["resilience"]["false_blocklisted"] == []


def stuck_and_restart(duration: float, warm: bool) -> Scenario:
    """``--fdi exclude`` and the blocklist: robot 1 stuck from 20.5 s (excluded at 25.45 s), robot 4 down from 26 s
    to 27 s."""
    return paper(duration, fdi="exclude", actuator_faults=STUCK,
                 crashes=[{"agent": 4, "at": 26.0, "restart": 27.0, "warm": warm}])


@pytest.mark.parametrize("warm", [True, False])
def test_a_restarted_robot_excludes_the_faulty_one_again_by_the_quorum(warm: bool) -> None:
    _, summ, fdi, _ = run_all(stuck_and_restart(32.0, warm))
    assert fdi is not None
    assert summ["fdi"]["excluded"] == {"1": 509}
    assert [x for x in exclusions(fdi) if x[2] == 1] == [(509, o, 1) for o in range(1, 6)] + [(540, 4, 1)]
    assert fdi.det.excluded[:, 0].all() and fdi.det.excluded.sum() == 5


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_with_an_actuator_fault_a_restart_and_the_quorum(tmp_path: Path) -> None:
    """The trace, the errors, every robot's FDI z at every step and the summary's FDI and blocklist are the
    simulator's, bit for bit. Robot 4's z is NaN in both from the step before its crash until its restart
    (519-539): no record holds it (``formation.results.trace.z_unrecorded``)."""
    out = lockstep(stuck_and_restart(29.0, warm=False), tmp_path, "stuck-restart")
    ref, sim_summ, fdi, _ = run_all(load(out / "replay.toml"))
    got = Trace.load(out / "trace.npz")
    for name in ("x", "xhat", "estimation_error", "formation_error", "centroid_error"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    assert got.fdi_z is not None and ref.fdi_z is not None
    np.testing.assert_array_equal(got.fdi_z, ref.fdi_z)
    gap = np.isnan(ref.fdi_z).any(axis=2)
    assert np.isnan(ref.fdi_z[519:540, 3]).all() and gap.sum() == 540 - 519
    summ = json.loads((out / "summary.json").read_text())
    assert summ["resilience"] == sim_summ["resilience"]
    for key in ("isolations", "excluded", "false_isolations"):
        assert summ["fdi"][key] == sim_summ["fdi"][key], key
    assert summ["fdi"]["excluded"] == {"1": 509} and (540, 4, 1) in exclusions(fdi)
    assert "excludes robot 1 from the team at step 540" in (out / "logs" / "agent_4.restart1.log").read_text()
