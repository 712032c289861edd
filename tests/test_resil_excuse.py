"""A liar that also lies about its own scores (``[[robot_faults]] kind = "lie"``, ``excuse``): the input of the
relay test of :mod:`agents.accuse` (docs/resilience.md, "What it does not do (yet)")."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import unique_ns

from agents import accuse
from experiment.scenario import ScenarioError, dumps, load, parse
from formation.sim.simulator import Trace, simulate_resilience

LIE = {"agent": 3, "start": 21.0, "kind": "lie", "offset": [0.2, 0.0]}


def ring5(lie: dict, duration: float = 40.0):
    doc = copy.deepcopy(load("paper").raw)
    doc.pop("fdi")
    doc.update(duration=duration, robot_faults=[lie], resilience={"mode": "blocklist"})
    return parse(doc, "<test>")


def test_the_excuse_is_read_checked_and_written_back() -> None:
    sc = ring5({**LIE, "excuse": 10.0})
    assert sc.robot_faults[0].excuse == 10.0
    assert sc.claimed_scores(3, 420) == ((0, 10.0), (1, 10.0)) and sc.claimed_scores(3, 419) is None
    assert sc.claimed_scores(2, 420) is None
    assert parse(copy.deepcopy(sc.to_doc()), "<again>").robot_faults[0].excuse == 10.0
    assert "excuse = 10.0" in dumps(sc.to_doc())
    with pytest.raises(ScenarioError, match=r"robot_faults\[0\]\.excuse"):
        ring5({**LIE, "excuse": -1.0})


def test_a_liar_that_lies_about_its_scores_passes_as_a_relay_and_nobody_honest_is_blocklisted() -> None:
    _, honest_scores = simulate_resilience(ring5(LIE))
    assert honest_scores is not None
    assert {e.target for e in honest_scores.events if e.event == "blocklisted"} == {3}
    _, blk = simulate_resilience(ring5({**LIE, "excuse": 10.0}))
    assert blk is not None
    # every receiver sees the liar excused by a score of 10 for another sender: nobody accuses it
    assert [e for e in blk.events if e.event == "accused" and e.target == 3] == []
    assert [e for e in blk.events if e.event == "blocklisted"] == []


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_with_a_liar_lying_about_its_scores(tmp_path: Path) -> None:
    spec = tmp_path / "excuse.toml"
    spec.write_text(dumps(ring5({**LIE, "excuse": 10.0}, duration=26.0).raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns("exc")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    replay = load(out / "replay.toml")
    assert replay.robot_faults[0].excuse == 10.0
    ref, blk = simulate_resilience(replay)
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    assert blk is not None and [e for e in blk.events if e.event == "blocklisted"] == []
    assert not (out / "resilience.jsonl").read_text().strip()


# --------------------------------------------------------------------------- the grace experiment (off by default)
@pytest.fixture
def grace(monkeypatch: pytest.MonkeyPatch) -> None:
    """An excuse holds 2 s unless another robot backs it (agents.accuse.GRACE_S; default_params reads it)."""
    monkeypatch.setattr(accuse, "GRACE_S", 2.0)


@pytest.mark.usefixtures("grace")
def test_with_a_grace_the_excused_liar_is_blocklisted_and_nobody_honest() -> None:
    _, blk = simulate_resilience(ring5({**LIE, "excuse": 10.0}))
    assert blk is not None
    # the excuse names robots 1 and 2, whom nobody else accuses: it holds 2 s, then robots 2 and 4 accuse the liar
    accused = sorted((e.step, e.observer) for e in blk.events if e.event == "accused")
    assert [o for _, o in accused] == [2, 4] and all(s > 420 + 40 for s, _ in accused)
    assert {(e.observer, e.target, e.step) for e in blk.events if e.event == "blocklisted"} == {
        (o, 3, 480) for o in range(1, 6)}
    # accusing the robots it names does not back its own excuse
    _, both = simulate_resilience(ring5({**LIE, "excuse": 10.0, "accuse": [1, 2]}))
    assert both is not None
    assert {(e.observer, e.target) for e in both.events if e.event == "blocklisted"} == {(o, 3) for o in range(1, 6)}


@pytest.mark.usefixtures("grace")
def test_with_a_grace_a_stuck_honest_robot_is_blocklisted_which_is_why_it_is_off() -> None:
    doc = copy.deepcopy(load("paper").raw)
    doc.pop("fdi")
    doc.update(duration=30.0, actuator_faults=[{"agent": 1, "start": 20.5, "kind": "stuck"}],
               resilience={"mode": "blocklist"})
    _, blk = simulate_resilience(parse(doc, "<stuck>"))
    assert blk is not None and blk.blocklisted_steps() == {1: 499}
    accuse.GRACE_S = None  # the default: the stuck robot's excuse is trusted
    _, off = simulate_resilience(parse(doc, "<stuck>"))
    assert off is not None and off.blocklisted_steps() == {} and off.events == []
