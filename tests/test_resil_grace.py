"""The grace of an excuse beside fault detection (docs/resilience.md, "An excuse must be backed"): on by default
where the scenario has ``[fdi]``, where the robots a robot's FDI detector isolates back an excuse, so that a robot
whose actuators stick is never blocklisted and a liar that lies about its own scores (``excuse``) is."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import unique_ns

from agents import accuse
from experiment.scenario import Scenario, dumps, load, parse
from formation.sim.simulator import Trace, run_all, simulate_resilience

STUCK = {"agent": 1, "start": 20.5, "kind": "stuck"}
EXCUSED = {"agent": 3, "start": 21.0, "kind": "lie", "offset": [0.2, 0.0], "excuse": 10.0}


def paper(duration: float = 30.0, fdi: str | None = "report", **keys: Any) -> Scenario:
    """The paper's team with the blocklist, its ``[fdi]`` table with action ``fdi`` (None: left out)."""
    doc = copy.deepcopy(load("paper").raw)
    if fdi is None:
        doc.pop("fdi")
    else:
        doc["fdi"]["action"] = fdi
    doc.update(copy.deepcopy(keys), duration=duration, resilience={"mode": "blocklist"})
    return parse(doc, "<grace>")


def test_the_grace_is_on_by_default_beside_fdi_and_off_without() -> None:
    with_fdi, without = paper(), paper(fdi=None)
    p = accuse.params_for(with_fdi.schedule, with_fdi.dt, with_fdi.position_std, fdi=True)
    assert p.grace == accuse.GRACE_FDI_S == 2.0
    assert accuse.params_for(without.schedule, without.dt, without.position_std).grace is None


@pytest.mark.parametrize("action", ["report", "exclude"])
def test_beside_fdi_a_stuck_honest_robot_is_never_accused(action: str) -> None:
    """Its neighbours 2 and 5 isolate it (step 449) before its unbacked excuse would run out (step 480):
    without the isolations backing it they accuse it at 480 and 489 and every robot blocklists it at 499."""
    _, summ, fdi, blk = run_all(paper(actuator_faults=[STUCK], fdi=action))
    assert fdi is not None and blk is not None
    assert blk.events == [] and summ["resilience"]["blocklisted"] == {}
    assert {(o, t) for o, t, _ in summ["fdi"]["isolations"]} >= {(2, 1), (5, 1)}


def test_with_the_trimmed_observer_beside_the_grace_is_off_and_a_stuck_robot_is_never_accused() -> None:
    """W-MSR hides robot 1's fault from its neighbours' residuals (only robot 1 isolates itself, step 432), so no
    isolation could back its excuse: with the grace, robots 2 and 5 would accuse it (479, 489) and every robot
    blocklist it at 499; the grace is off with ``mode = "both"``."""
    doc = copy.deepcopy(paper().raw)
    doc.update(actuator_faults=[STUCK], resilience={"mode": "both"})
    sc = parse(doc, "<both>")
    assert sc.resilience is not None and sc.resilience.trimmed
    _, summ, fdi, blk = run_all(sc)
    assert blk is not None and blk.params.grace is None and blk.events == []
    assert {(o, t) for o, t, _ in summ["fdi"]["isolations"]} == {(1, 1)}


def test_without_the_isolations_backing_it_the_stuck_robot_would_be_blocklisted(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The rule the test above checks, removed: the grace alone blocklists the stuck robot."""
    backed = accuse.Accuser._backed
    monkeypatch.setattr(accuse.Accuser, "_backed",
                        lambda self, row, sender, named, faulty=None: backed(self, row, sender, named))
    _, blk = simulate_resilience(paper(actuator_faults=[STUCK]))
    assert blk is not None and blk.blocklisted_steps() == {1: 499}


def test_beside_fdi_an_excused_liar_on_every_block_is_blocklisted_and_nobody_honest() -> None:
    """FDI isolates nobody for a lie on every block, so nothing backs the liar's excuse: robots 2 and 4 accuse it
    once the grace is over (2 s after it first stood out), and every robot blocklists it."""
    _, summ, _, blk = run_all(paper(40.0, robot_faults=[{**EXCUSED, "blocks": "all"}]))
    assert blk is not None
    assert summ["resilience"]["false_blocklisted"] == [] and set(summ["resilience"]["blocklisted"]) == {"3"}
    accused = sorted((e.step, e.observer) for e in blk.events if e.event == "accused")
    assert [o for _, o in accused] == [2, 4] and all(s > 420 + 40 for s, _ in accused)
    assert {e.observer for e in blk.events if e.event == "blocklisted"} == {1, 2, 3, 4, 5}
    accuse_off = paper(40.0, fdi=None, robot_faults=[{**EXCUSED, "blocks": "all"}])
    _, off = simulate_resilience(accuse_off)  # without [fdi] the excuse is trusted, as before: nobody accuses it
    assert off is not None and off.events == []


def test_beside_fdi_an_excused_liar_on_its_own_block_is_fdis_to_name() -> None:
    """A lie on the liar's own block looks like an actuator fault: every robot's FDI isolates it, which backs
    its excuse, so it is not blocklisted; ``exclude`` takes it out of the team (the liar's own block, the one it
    lies about, then counts for nothing) and the honest team re-forms."""
    trace, summ, _, blk = run_all(paper(40.0, fdi="exclude", robot_faults=[EXCUSED]))
    assert blk is not None and summ["resilience"]["blocklisted"] == {}
    assert summ["fdi"]["excluded"] == {"3": 490}
    assert trace.formation_error[-1] < 0.01


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_with_the_grace_beside_fdi(tmp_path: Path) -> None:
    """Robot 1 stuck and robot 3 lying on every block about its scores too: the FDI isolations that back an
    excuse are each robot process's own detector's, as the simulator's. Nobody accuses the stuck robot; robot 4
    accuses the liar once the grace is over, robot 2 (beside the stuck robot, whose disagreement dominates
    there) does not, so the liar is not blocklisted in this run."""
    sc = paper(26.0, actuator_faults=[STUCK], robot_faults=[{**EXCUSED, "blocks": "all"}])
    spec = tmp_path / "grace.toml"
    spec.write_text(dumps(sc.raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns("grace")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref, blk = simulate_resilience(load(out / "replay.toml"))
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    assert blk is not None and blk.blocklisted_steps() == {}
    assert [(e.observer, e.event, e.target, e.step) for e in blk.events] == [(4, "accused", 3, 470)]
    lines = (out / "resilience.jsonl").read_text().splitlines()
    assert len(lines) == 1 and '"accused"' in lines[0] and '"robot": 4' in lines[0], lines
