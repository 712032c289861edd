"""A run whose records did not all come is never reported as whole (issue 28 §1).

A robot's record missing or cut short: ``summary.json`` and ``run.json`` say whose and where
(``incomplete``), the estimation error is over the robots whose estimates are there, the figures and the
last line say ``incomplete: robot 2's record missing``, ``formation run`` exits 3 unless
``--allow-incomplete``, and ``formation merge DIR FILE`` with the record gives the numbers of the whole run.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import (
    FormationProcess,
    free_endpoint,
    read_json,
    run_args,
    run_cli,
    scenario_doc,
    unique_ns,
    wait_until,
    write_scenario,
)
from test_replay import NS, record

from experiment.scenario import parse
from formation.results.replay import coverage, read_run, trace_from_recording
from formation.results.trace import Trace
from formation.sim import simulator as sim

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

DURATION = 3.0  # 60 steps of 0.05 s, 4 point robots on a ring
#: The runs: 4 s (80 steps) with gains under which the team's estimates converge to about 1 cm by the end.
RUN_DOC = scenario_doc(duration=4.0, gains={"ko": 8.0, "k1c": 3.0, "k2c": 3.0})


# --------------------------------------------------------------------------- the recording's coverage (pure)

def test_a_short_record_is_told_from_a_crash_the_schedule_explains(tmp_path: Path) -> None:
    """Robot 3 crashed for good at 2.0 s (the schedule says so: not short); robot 4 crashed and came back (a
    gap, not an early end); robot 2's estimates end at step 30 while it was up: short, and the estimation error
    is over what is there (robot 2 up to step 30)."""
    crashes = [{"agent": 3, "at": 2.0}, {"agent": 4, "at": 0.5, "restart": 1.0}]
    sc = parse(scenario_doc(duration=DURATION, crashes=crashes), "<test>")
    ref = sim.simulate(sc)
    path = record(tmp_path / "r.mcap", sc, ref, skip=lambda k, i: i == 2 and k > 30)
    trace, stats, _, cover = read_run(path, sc, NS)
    assert stats["last_step"] == sc.n_steps
    assert cover.missing == () and cover.short == {2: 30} and cover.over == [1, 2, 3, 4]
    assert np.isnan(trace.xhat[31:, 1]).all() and not np.isnan(trace.xhat[:31, 1]).any()
    others = np.sqrt(((ref.xhat[31:, [0]] - ref.x[31:, None]) ** 2).sum(axis=(2, 3))).max(axis=1)
    np.testing.assert_allclose(trace.estimation_error[31:], others, rtol=0, atol=1e-12)  # robot 1 alone (3 down)
    held, _, _ = trace_from_recording(path, sc, NS)  # the plain replay holds robot 2's step 30, as before
    np.testing.assert_array_equal(held.xhat[31:, 1], np.broadcast_to(ref.xhat[30, 1], held.xhat[31:, 1].shape))


def test_a_whole_recording_reads_the_same_either_way_and_an_interrupted_one_is_never_short(tmp_path: Path) -> None:
    sc = parse(scenario_doc(duration=DURATION), "<test>")
    ref = sim.simulate(sc)
    path = record(tmp_path / "r.mcap", sc, ref)
    (a, _, _, cover), (b, _, _) = read_run(path, sc, NS), trace_from_recording(path, sc, NS)
    assert cover.whole and cover.over == [1, 2, 3, 4]
    for name in ("x", "xhat", "estimation_error", "centroid_error", "formation_error"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # the recording ends at step 40 of 60 (Ctrl-C): every robot ends there too, nobody is short
    assert coverage(sc, {1: 40, 2: 39, 3: 40, 4: 40}, 40).whole
    assert coverage(sc, {1: 60, 2: -1, 3: 60, 4: 60}, 60).missing == (2,)


# --------------------------------------------------------------------------- real lockstep runs

#: Long enough in lockstep (600 steps) that a test takes a record out of DIR/records before the run ends and
#: merges, also on a loaded machine (4 s, 80 steps, once ended first).
LONG_DOC = scenario_doc(duration=30.0, gains={"ko": 8.0, "k1c": 3.0, "k2c": 3.0})


def _run(launch: Callable[..., FormationProcess], tmp_path: Path, name: str, *extra: str,
         doc: dict | None = None) -> tuple[FormationProcess, Path]:
    scenario = tmp_path / ("s.toml" if doc is None else "s-long.toml")
    if not scenario.is_file():
        write_scenario(scenario, RUN_DOC if doc is None else doc)
    out = tmp_path / name
    return launch(run_args(scenario, out, namespace=unique_ns("inc"), extra=extra), name=name), out


def _estimation_over(trace: Trace, robots: list[int]) -> float:
    """The final estimation error over ``robots`` (max of ||ix^ - x||), from a whole run's trace."""
    diff = trace.xhat[-1, [i - 1 for i in robots]] - trace.x[-1][None]
    return float(np.sqrt((diff**2).sum(axis=(1, 2))).max())


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(120)
def test_a_missing_record_is_said_everywhere_and_merge_completes_the_results(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, full = _run(launch, tmp_path, "full")
    assert proc.wait(90) == 0, proc.describe()
    whole = read_json(full / "summary.json")
    assert "incomplete" not in whole and read_json(full / "run.json")["incomplete"] is None
    # The same run as the orchestrator leaves it when robot 2's record could not be fetched: not in
    # DIR/records, run.json naming it (records_missing), no results yet (`formation plot` rebuilds them).
    inc, far = tmp_path / "inc", tmp_path / "far"
    shutil.copytree(full, inc)
    far.mkdir()
    shutil.move(inc / "records" / "agent-2.mcap", far / "agent-2.mcap")
    for name in ("recording.mcap", "trace.npz", "summary.json"):
        (inc / name).unlink()
    info = read_json(inc / "run.json")
    (inc / "run.json").write_text(json.dumps({**info, "records_missing": ["robot 2"]}))
    r = run_cli(["plot", inc])
    assert r.returncode == 0, r.stderr
    line = "incomplete: robot 2's record missing (the estimation error is over robots 1, 3, 4)"
    assert r.stdout.strip().splitlines()[-1] == line, r.stdout
    summ = read_json(inc / "summary.json")
    assert summ["incomplete"] == {"records_missing": ["robot 2"], "records_short": {},
                                  "estimation_over": [1, 3, 4], "note": "robot 2's record missing"}
    assert read_json(inc / "run.json")["incomplete"] == summ["incomplete"]
    # over robots 1, 3 and 4: what the whole run's estimates of those three give (small, not robot 2's held
    # initial estimate); the centroid and formation errors come from the world's truth, as before
    est = summ["final"]["estimation_error"]
    assert est == pytest.approx(_estimation_over(Trace.load(full / "trace.npz"), [1, 3, 4]), rel=0, abs=1e-12)
    assert 0.0 <= est < 0.05
    held, _, _ = trace_from_recording(inc / "recording.mcap", parse(RUN_DOC, "<test>"), info["namespace"])
    assert held.estimation_error[-1] > 1.0  # what it was before: robot 2's initial estimate, held to the end
    assert summ["final"]["centroid_error"] == whole["final"]["centroid_error"]
    assert summ["final"]["formation_error"] == whole["final"]["formation_error"]
    # merge with the record: the whole run's numbers, no incomplete entry
    r = run_cli(["merge", inc, far / "agent-2.mcap"])
    assert r.returncode == 0, r.stderr
    assert "incomplete" not in r.stdout, r.stdout
    merged = read_json(inc / "summary.json")
    assert merged == whole
    after = read_json(inc / "run.json")
    assert after["records_missing"] == [] and after["incomplete"] is None, after


def _lose_robot_2s_record(out: Path, keep: Path) -> None:
    """Take robot 2's record out of DIR/records while the run goes (kept as a hard link at ``keep``: its
    process goes on writing into it): what the orchestrator then finds is a run without it."""
    path = out / "records" / "agent-2.mcap"
    wait_until(path.is_file, 60.0, what=str(path))
    keep.parent.mkdir()
    os.link(path, keep)
    path.unlink()


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(120)
def test_a_completed_run_with_a_record_missing_exits_3_unless_allowed(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    strict, strict_out = _run(launch, tmp_path, "strict", doc=LONG_DOC)
    _lose_robot_2s_record(strict_out, tmp_path / "strict-far" / "agent-2.mcap")
    allowed, allowed_out = _run(launch, tmp_path, "allowed", "--allow-incomplete", doc=LONG_DOC)
    _lose_robot_2s_record(allowed_out, tmp_path / "allowed-far" / "agent-2.mcap")
    assert strict.wait(90) == 3, strict.describe()
    assert allowed.wait(90) == 0, allowed.describe()
    for proc, out in ((strict, strict_out), (allowed, allowed_out)):
        last = proc.stdout().strip().splitlines()[-1]
        assert last.startswith("incomplete: robot 2's record missing (the estimation error is over robots 1, 3, "
                               "4); `formation merge"), proc.stdout()
        summ = read_json(out / "summary.json")
        assert summ["incomplete"]["records_missing"] == ["robot 2"], summ
        est = summ["final"]["estimation_error"]
        assert est is not None and est < 0.05, summ  # over 1, 3, 4: not robot 2's initial estimate held
        assert read_json(out / "run.json")["state"] == "completed"
        assert "Traceback" not in proc.stderr()
    # the record kept aside completes the strict run: what the other run (the same lockstep run) gives too
    r = run_cli(["merge", strict_out, tmp_path / "strict-far" / "agent-2.mcap"])
    assert r.returncode == 0, r.stderr
    assert "incomplete" not in read_json(strict_out / "summary.json")


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(120)
def test_a_process_on_another_host_serves_its_record_until_it_is_fetched_and_says_so(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    from test_multihost import orchestrator, team

    scenario = write_scenario(tmp_path / "s.toml", RUN_DOC)
    endpoint, ns = free_endpoint(), unique_ns("inc")
    orch = orchestrator(launch, tmp_path, scenario, endpoint, ns, "sim")
    procs = team(launch, endpoint, ns, "sim")
    assert orch.wait(90) == 0, orch.describe()
    assert "incomplete" not in orch.stdout(), orch.stdout()
    for name, p in procs.items():
        assert p.wait(30) == 0, p.describe()
        err = p.stderr()
        assert "serving its record on " in err and "until the orchestrator has fetched it, or for at most" in err, (
            name, err)
        assert "its record was fetched" in err, (name, err)
