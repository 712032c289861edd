"""What the summaries report is the honest robots' view (docs/resilience.md, "Signed announcements"): a liar that
forges robot 1's exclusion takes its own forgery and excludes robot 1 in its own view; the honest robots drop it
under signatures. ``summary.json``'s ``fdi.excluded`` and the team of the error metrics are theirs; the raw view,
every robot's, the liars' included, is ``fdi.excluded_any``."""

from __future__ import annotations

from test_resil_forge_fdi import paper

from formation.sim.simulator import run_all


def test_a_forging_liars_own_exclusion_is_not_the_teams() -> None:
    trace, summ, fdi, _ = run_all(paper(40.0, True))
    assert fdi is not None
    liar_view = {(e.observer, e.target, e.step) for e in fdi.events if e.event == "excluded" and e.target == 1}
    assert liar_view == {(3, 1, 480)}  # the liar alone excludes robot 1, at its forged quorum's step
    assert "1" not in summ["fdi"]["excluded"] and summ["fdi"]["excluded_any"]["1"] == 480
    assert summ["fdi"]["excluded"]["3"] == summ["fdi"]["excluded_any"]["3"]  # the liar, excluded by the team
    assert trace.team is not None and trace.team[-1].tolist() == [True, True, False, True, True]
    assert fdi.excluded_steps() == {3: summ["fdi"]["excluded"]["3"]}


def test_where_the_honest_robots_exclude_it_too_both_views_agree() -> None:
    _, summ, _, _ = run_all(paper(40.0, False))  # unsigned: the forgeries reach every robot
    assert summ["fdi"]["excluded"]["1"] == summ["fdi"]["excluded_any"]["1"] == 480


def test_without_a_liar_the_summary_has_no_raw_view() -> None:
    _, summ, _, _ = run_all(paper(30.0, True, []))
    assert "excluded_any" not in summ["fdi"]
