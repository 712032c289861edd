"""Exclusions are state (docs/resilience.md, "The quorum of FDI exclusions"): a robot that restarts, however long
after the team excluded a robot, learns the announcements its neighbours carry whatever their age and counts them
by the same quorum of F + 1 announcers, so it leaves out whom the team left out, and nobody that the liars alone
announced."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_resil_fdi import assert_lockstep_is_the_simulator, lockstep, paper
from test_resil_quorum import FALSE_FDI, STUCK, exclusions

from formation.sim.simulator import run_all


@pytest.mark.parametrize("warm", [True, False])
def test_a_robot_restarted_long_after_an_exclusion_learns_it_at_its_restart_step(warm: bool) -> None:
    """Robot 1 stuck from 20.5 s, excluded by all at step 509 (25.45 s); robot 4 down from 30 s to 31 s: the
    announcements it learns at its restart step 620 are 111 steps old, older than any freshness window
    (the exclusions' horizon is 60 steps), and it excludes robot 1 at once."""
    _, summ, fdi, _ = run_all(paper(33.0, fdi="exclude", actuator_faults=STUCK,
                                    crashes=[{"agent": 4, "at": 30.0, "restart": 31.0, "warm": warm}]))
    assert fdi is not None
    assert summ["fdi"]["excluded"] == {"1": 509}
    assert [x for x in exclusions(fdi) if x[2] == 1] == [(509, o, 1) for o in range(1, 6)] + [(620, 4, 1)]


def test_a_restarted_robot_counts_old_announcements_by_the_quorum() -> None:
    """Robot 3 lies on its own block and announces robot 1's exclusion (``false_fdi``); robot 5 is down from 26 s
    to 27 s. At its restart it learns every announcement its neighbours carry, the liar's included: robot 3's
    exclusion (four honest announcers) comes into force at once, robot 1's (the liar alone) never."""
    _, summ, fdi, blk = run_all(paper(32.0, fdi="exclude", robot_faults=[FALSE_FDI],
                                      crashes=[{"agent": 5, "at": 26.0, "restart": 27.0, "warm": False}]))
    assert fdi is not None and blk is not None
    assert (2, 0) in fdi.det.claims[4]  # the liar's announcement (0-based) reached the restarted robot
    assert [x for x in exclusions(fdi) if x[1] == 5] == [(490, 5, 3), (540, 5, 3)]
    assert not fdi.det.excluded[:, 0].any() and "1" not in summ["fdi"]["excluded"]
    assert {(e.observer, e.step) for e in blk.events if e.event == "blocklisted" and e.observer == 5} == {
        (5, 440), (5, 540)}


#: Robot 2 lies by 5 cm on robot 1's block and announces robot 1's exclusion: robot 3 alone (honest, fooled by
#: the lie) isolates robot 1, and the team blocklists robot 2 (step 450) before the quorum of the two
#: announcements would take effect, so no running robot excludes robot 1.
FOOLED = {"agent": 2, "start": 21.0, "kind": "lie", "offset": [0.05, 0.0], "blocks": [1], "false_fdi": 1}
CRASH_4 = [{"agent": 4, "at": 26.0, "restart": 27.0, "warm": False}]


def test_a_restarted_robot_counts_announcements_after_catching_up_on_the_blocklist() -> None:
    _, summ, fdi, blk = run_all(paper(30.0, fdi="exclude", robot_faults=[FOOLED], crashes=CRASH_4))
    assert fdi is not None and blk is not None
    assert {(o, t) for o, t, _ in summ["fdi"]["isolations"] if t == 1 and o != 2} == {(3, 1)}
    assert summ["resilience"]["blocklisted"] == {"2": 450}
    assert (540, 4, 2) in {(e.step, e.observer, e.target) for e in blk.events if e.event == "blocklisted"}
    assert [x for x in exclusions(fdi) if x[2] == 1] == [] and "1" not in summ["fdi"].get("excluded_any", {})


def test_counting_at_the_restart_step_before_catching_up_would_exclude_the_honest_robot(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The rule above removed (the restarted robot's exclusions enter with everyone's, before its blocklist
    has caught up): the liar's announcement counts for it beside robot 3's isolation."""
    from formation.sim import simulator

    monkeypatch.setattr(simulator, "_restarting", lambda *args: None)
    _, _, fdi, _ = run_all(paper(30.0, fdi="exclude", robot_faults=[FOOLED], crashes=CRASH_4))
    assert fdi is not None and [x for x in exclusions(fdi) if x[2] == 1] == [(540, 4, 1)]


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_when_a_restarted_robot_catches_up(tmp_path: Path) -> None:
    out = lockstep(paper(28.0, fdi="exclude", robot_faults=[FOOLED], crashes=CRASH_4), tmp_path, "fooled")
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    assert "1" not in summ["fdi"]["excluded"] and "1" not in summ["fdi"].get("excluded_any", {})
    assert "excludes robot 1" not in (out / "logs" / "agent_4.restart1.log").read_text()
