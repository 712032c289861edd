"""``[resilience] mode = "blocklist"`` in ``formation sim`` (formation.sim.simulator.SimBlocklist) and its results.

The paper's team (a ring of 5, its [fdi] table left out; the two together: tests/test_resil_fdi.py), lies from
:mod:`experiment.scenario`'s ``kind = "lie"``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import paper_with, unique_ns

from experiment.scenario import dumps, load
from formation.sim.simulator import Trace, run, simulate, simulate_resilience

LIE_AT = 21.0  # the team still moves (its path ends near 24 s)


def ring5(lies: list[dict] | None = None, mode: str = "blocklist", duration: float = 40.0, **res: object):
    return paper_with(None, duration=duration, robot_faults=lies or [], resilience={"mode": mode, **res})


def test_an_offset_lie_of_20_cm_is_blocklisted_by_every_honest_robot_within_5_s_and_nobody_honest_is() -> None:
    sc = ring5([{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0]}])
    trace, blk = simulate_resilience(sc)
    assert blk is not None
    bl = [e for e in blk.events if e.event == "blocklisted"]
    assert {e.target for e in bl} == {3}  # nobody honest
    lie_step = round(LIE_AT / sc.dt)
    by = {e.observer: e.step for e in bl}
    assert set(by) >= {1, 2, 4, 5}
    assert all((by[i] - lie_step) * sc.dt <= 5.0 for i in (1, 2, 4, 5))
    assert len({by[i] for i in (1, 2, 4, 5)}) == 1  # the same effect step at every honest robot
    # the accusers are the liar's neighbours; the relays one hop further accuse nobody
    assert sorted((e.observer, e.target) for e in blk.events if e.event == "accused") == [(2, 3), (4, 3)]
    # from the effect step the liar is out of the team: the errors are the honest robots', re-planned
    assert trace.team is not None and not trace.team[-1, 2] and trace.team[-1, [0, 1, 3, 4]].all()
    assert trace.formation_error[-1] < sc.tolerance


def test_a_liar_accusing_honest_robots_blocklists_nobody_honest() -> None:
    sc = ring5([{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "accuse": [2, 4]}])
    _, blk = simulate_resilience(sc)
    assert blk is not None
    assert {e.target for e in blk.events if e.event == "blocklisted"} == {3}
    assert blk.acc.knowledge[0][(2, 1)] == round(LIE_AT / sc.dt)  # its false accusations flooded, no quorum


def test_without_lies_the_blocklist_accuses_nobody_and_the_run_is_bit_for_bit_the_plain_one() -> None:
    sc = ring5(duration=60.0)
    trace, blk = simulate_resilience(sc)
    assert blk is not None and blk.events == []
    plain = simulate(paper_with(None, duration=60.0))
    for name in ("x", "xhat", "estimation_error", "formation_error", "centroid_error"):
        assert np.array_equal(getattr(trace, name), getattr(plain, name), equal_nan=True), name
    assert trace.team is None


def test_the_table_sets_the_detector() -> None:
    _, blk = simulate_resilience(ring5(duration=1.0, threshold=0.04, persistence_s=1.0))
    assert blk is not None
    p = blk.params
    assert (p.threshold_other, p.threshold_own, p.persistence) == (0.04, pytest.approx(0.06), 20)
    _, none = simulate_resilience(ring5(mode="trimmed", duration=1.0))
    assert none is None


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_lockstep_equals_the_simulator_bit_for_bit_with_the_blocklist(tmp_path: Path) -> None:
    # robot 3 lies on its own block and accuses both relays; robot 5 accuses robot 1 later (a second liar that
    # only accuses: still no quorum against an honest robot)
    lies = [{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "accuse": [2, 4]},
            {"agent": 5, "start": 22.0, "kind": "lie", "mode": "accuse", "accuse": [1]}]
    sc = ring5(lies, duration=26.0)
    spec = tmp_path / "lie.toml"
    spec.write_text(dumps(sc.raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns("blk")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref, blk = simulate_resilience(load(out / "replay.toml"))
    assert blk is not None and {e.target for e in blk.events if e.event == "blocklisted"} == {3}
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    np.testing.assert_array_equal(got.formation_error, ref.formation_error)
    summ = json.loads((out / "summary.json").read_text())["resilience"]
    _, sim_summ = run(load(out / "replay.toml"))
    assert summ == sim_summ["resilience"]
    assert summ["blocklisted"] == {"3": blk.blocklisted_steps()[3]} and summ["false_blocklisted"] == []
    lines = [json.loads(line) for line in (out / "resilience.jsonl").read_text().splitlines()]
    assert sorted((e["step"], e["robot"], e["event"], e["target"]) for e in lines) == sorted(
        (e.step, e.observer, e.event, e.target) for e in blk.events)


def test_formation_sim_with_the_blocklist_writes_its_results_and_runs_it_beside_fdi(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from formation.cli.commands import main

    beside = CliRunner().invoke(main, ["sim", "paper", "--resilience", "blocklist", "--out", str(tmp_path / "fdi"),
                                       "--no-figures"], catch_exceptions=False)
    assert beside.exit_code == 0, beside.output
    assert "resilience (blocklist, F = 1): 0 accusations; nobody blocklisted" in beside.output
    both = json.loads((tmp_path / "fdi" / "summary.json").read_text())
    assert both["fdi"]["action"] == "report" and both["resilience"]["blocklisted"] == {}
    assert (tmp_path / "fdi" / "fdi.jsonl").is_file() and (tmp_path / "fdi" / "resilience.jsonl").is_file()
    spec = tmp_path / "lie.toml"
    spec.write_text(dumps(ring5([{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0]}],
                                mode="trimmed", duration=30.0).raw))
    out = tmp_path / "sim"
    done = CliRunner().invoke(main, ["sim", str(spec), "--resilience", "blocklist", "--out", str(out), "--no-figures"],
                              catch_exceptions=False)
    assert done.exit_code == 0, done.output
    assert "resilience (blocklist, F = 1): 2 accusations; robot 3 blocklisted at step 440 (t = 22.00 s)" in done.output
    summ = json.loads((out / "summary.json").read_text())["resilience"]
    assert summ["blocklisted"] == {"3": 440} and summ["false_blocklisted"] == []
    assert summ["accusations"] == [[2, 3, 430], [4, 3, 430]]
    assert summ["detection_delay_s"] == [{"agent": 3, "start": LIE_AT, "delay_s": 1.0}]
    events = [json.loads(line) for line in (out / "resilience.jsonl").read_text().splitlines()]
    assert [(e["robot"], e["event"]) for e in events[:2]] == [(2, "accused"), (4, "accused")]
    assert len(events) == 2 + 5  # and every robot blocklists robot 3, itself included


def test_a_sweep_with_the_blocklist_has_its_results_as_columns(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from formation.cli.commands import main

    spec = tmp_path / "ring5-lie.toml"  # docs/resilience.md's: the paper without [fdi], robot 3 lying from 21 s
    doc = dict(ring5([{"agent": 3, "start": 21.0, "kind": "lie", "offset": [0.1, 0.0], "blocks": [3],
                       "accuse": [2, 4]}], mode="trimmed", duration=60.0).raw)
    spec.write_text(dumps(doc))
    out = tmp_path / "sweep"
    done = CliRunner().invoke(main, ["sweep", str(spec), "--resilience", "blocklist", "--seeds", "1", "--set",
                                     "robot_faults[0].offset=[0.01,0.0],[0.1,0.0]", "--set",
                                     'robot_faults[0].blocks=[3],"all"', "--jobs", "1", "--out", str(out)],
                              catch_exceptions=False)
    assert done.exit_code == 0, done.output
    import csv

    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert all(r["resilience.false_blocklisted.count"] == "0" for r in rows)
    big = [r for r in rows if r["robot_faults[0].offset"] == "[0.1, 0.0]"]
    assert all(float(r["resilience.detection_delay_s[0].delay_s"]) <= 5.0 for r in big)
