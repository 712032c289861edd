"""Exclusions are state (docs/resilience.md, "The quorum of FDI exclusions"): a robot that restarts, however long
after the team excluded a robot, learns the announcements its neighbours carry whatever their age and counts them
by the same quorum of F + 1 announcers, so it leaves out whom the team left out, and nobody that the liars alone
announced."""

from __future__ import annotations

import pytest
from test_resil_fdi import paper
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
