"""What a crashed robot's records hold (``formation.results.trace.z_unrecorded``): its estimates are NaN while it
is down, and so is its FDI z, from the step before its crash (the z of step k travels in the estimate of k + 1,
which a robot that parks at k + 1 never sends) until the step before its restart, in the simulator's trace as in
a lockstep run's; each crash kind (warm, cold, none) with and without ``[resilience]``.

The simulator's and the replay's tests first, then the lockstep runs (``beside``): each equals
``formation sim DIR/replay.toml`` at every step, every field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_replay import NS, assert_same_trace
from test_resil_fdi import lockstep, paper

from bus import keys, wire
from bus.recording import Recorder
from experiment.scenario import Scenario, load
from formation.results.replay import trace_from_recording
from formation.results.trace import z_unrecorded
from formation.sim.simulator import Trace, run_all, simulate_fdi

CRASH_STEP, RESTART_STEP = 520, 540  # robot 4 down from 26 s to 27 s (dt = 0.05 s)
STUCK = [{"agent": 1, "start": 20.5, "kind": "stuck"}]


def crashed(duration: float, restart: str, resilience: str | None = None, stuck: bool = False) -> Scenario:
    """The paper with its ``[fdi]`` (report), robot 4 down from 26 s: ``restart`` warm or cold at 27 s, or
    ``none`` (down to the end); with ``stuck``, ``--fdi exclude`` and robot 1 stuck from 20.5 s (excluded by
    everyone at step 509, before the crash)."""
    crash: dict[str, Any] = {"agent": 4, "at": 26.0}
    if restart != "none":
        crash.update(restart=27.0, warm=restart == "warm")
    if stuck:
        return paper(duration, fdi="exclude", resilience=resilience, crashes=[crash], actuator_faults=STUCK)
    return paper(duration, resilience=resilience, crashes=[crash])


def gap_of(sc: Scenario) -> slice:
    """The steps at which robot 4's z is in no record."""
    return slice(CRASH_STEP - 1, RESTART_STEP if sc.schedule.crashes[0].restart < 1e9 else sc.n_steps + 1)


def test_the_unrecorded_z_is_the_step_before_the_crash_to_the_step_before_the_restart() -> None:
    sc = crashed(29.0, "cold")
    gap = z_unrecorded(sc, np.arange(sc.n_steps + 1))
    assert gap.shape == (sc.n_steps + 1, 5) and not gap[:, [0, 1, 2, 4]].any()
    assert np.flatnonzero(gap[:, 3]).tolist() == list(range(CRASH_STEP - 1, RESTART_STEP))
    down = crashed(29.0, "none")
    assert np.flatnonzero(z_unrecorded(down, np.arange(down.n_steps + 1))[:, 3]).tolist() == list(
        range(CRASH_STEP - 1, down.n_steps + 1))
    assert not z_unrecorded(paper(29.0), np.arange(581)).any()  # no crash: every z is recorded
    assert z_unrecorded(sc, np.array([0, 519, 530, 540])).tolist() == [[False] * 5] + [
        [False, False, False, True, False]] * 2 + [[False] * 5]  # kept steps only (a decimated trace)


@pytest.mark.parametrize("restart", ["warm", "cold", "none"])
def test_the_simulator_leaves_a_down_robots_z_out_as_its_estimate(restart: str) -> None:
    sc = crashed(29.0, restart)
    trace, fdi = simulate_fdi(sc)
    assert fdi is not None and trace.fdi_z is not None
    gap = gap_of(sc)
    assert np.isnan(trace.fdi_z[gap, 3]).all()
    rest = np.ones(trace.fdi_z.shape[:2], dtype=bool)
    rest[gap, 3] = False
    assert np.isfinite(trace.fdi_z[rest]).all()  # everyone else's z, robot 4's outside its gap: all there
    assert np.isnan(trace.xhat[CRASH_STEP:gap.stop, 3]).all() and np.isfinite(trace.xhat[CRASH_STEP - 1, 3]).all()
    # the robots up judge robot 4 all along: their z of it is kept
    assert np.isfinite(trace.fdi_z[:, [0, 1, 2, 4], 3]).all()


def record_as_robots(path: Path, sc: Scenario, trace: Trace, z_of: dict[tuple[int, int], np.ndarray]) -> Path:
    """What the robots record of ``sc``: each step's truth, then each robot's estimate while it is up, the
    estimate of step k with the robot's z of step k - 1 (``z_of``: its own, even the z the trace leaves out)
    and a restarted robot's first estimate with a fresh detector's zeros."""
    n = sc.n_agents
    with Recorder(path) as rec:
        for k in range(sc.n_steps + 1):
            t = float(trace.t[k])
            rec.record(keys.truth_key(NS), wire.encode_truth(k, t, trace.x[k], np.zeros(n)))
            for i in range(1, n + 1):
                if np.isnan(trace.xhat[k, i - 1]).any():
                    continue  # down: it parked
                z = z_of.get((k - 1, i), np.zeros(n)) if k >= 1 else None
                rec.record(keys.estimate_key(NS, i), wire.encode_estimate(
                    i, k, t, 0, trace.xhat[k, i - 1], wire.EstimateFdi(z) if z is not None else None))
    return path


@pytest.mark.parametrize("restart", ["warm", "cold", "none"])
def test_a_recording_of_a_crash_gives_the_simulators_z_at_every_step(tmp_path: Path, restart: str) -> None:
    sc = crashed(29.0, restart)
    ref, _ = simulate_fdi(sc)
    assert ref.fdi_z is not None
    z_of = {(k, i): ref.fdi_z[k, i - 1] for k in range(sc.n_steps + 1) for i in range(1, 6)
            if np.isfinite(ref.fdi_z[k, i - 1]).all()}
    z_of[(CRASH_STEP - 1, 4)] = np.full(5, 0.5)  # what robot 4 judged before it parked: in no estimate
    got, _, _ = trace_from_recording(record_as_robots(tmp_path / "r.mcap", sc, ref, z_of), sc, NS)
    assert_same_trace(got, ref)
    assert got.fdi_z is not None
    np.testing.assert_array_equal(got.fdi_z, ref.fdi_z)
    assert np.isnan(got.fdi_z[gap_of(sc), 3]).all()


# --------------------------------------------------------------------------- lockstep
@pytest.mark.beside
@pytest.mark.timeout(300)
@pytest.mark.parametrize(("restart", "resilience"), [("warm", None), ("cold", None), ("none", None),
                                                     ("cold", "blocklist"), ("warm", "both")])
def test_lockstep_records_a_crash_as_the_simulator(tmp_path: Path, restart: str, resilience: str | None) -> None:
    """Every field at every step: the trace (estimates, errors, every robot's z), the FDI events of
    ``fdi.jsonl`` and the blocklist's of ``resilience.jsonl``, the summary's detection and blocklist."""
    out = lockstep(crashed(29.0, restart, resilience, stuck=True), tmp_path, f"crash-{restart}-{resilience}")
    sc = load(out / "replay.toml")
    ref, sim_summ, fdi, blk = run_all(sc)
    got = Trace.load(out / "trace.npz")
    for name in ("x", "xhat", "estimation_error", "formation_error", "centroid_error", "fdi_z", "team"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    # robot 1 is excluded by everyone at step 509 (with W-MSR, ``both``, only robot 1 itself isolates it)
    excludes = resilience != "both"
    assert (ref.team is not None and not ref.team[-1, 0] and ref.team[-1, 1:].all()) if excludes else (
        ref.team is None)
    assert ref.fdi_z is not None and np.isnan(ref.fdi_z[gap_of(sc), 3]).all()
    assert fdi is not None
    lines = [json.loads(line) for line in (out / "fdi.jsonl").read_text().splitlines()]
    assert sorted((d["step"], d["robot"], d["event"], d["target"]) for d in lines) == sorted(
        (e.step, e.observer, e.event, e.target) for e in fdi.events)
    if excludes and restart != "none":  # the restarted robot excludes the stuck one again
        assert (RESTART_STEP, 4, "excluded", 1) in {(e.step, e.observer, e.event, e.target) for e in fdi.events}
    np.testing.assert_allclose(sorted(d["z"] for d in lines), sorted(e.z for e in fdi.events), rtol=0, atol=1e-6)
    summ = json.loads((out / "summary.json").read_text())
    for key in ("isolations", "excluded", "false_isolations", "recovered"):
        assert summ["fdi"][key] == sim_summ["fdi"][key], key
    if resilience is not None:
        assert blk is not None or resilience == "trimmed"
        assert summ["resilience"] == sim_summ["resilience"]
        res_path = out / "resilience.jsonl"
        res_lines = [json.loads(line) for line in res_path.read_text().splitlines()] if res_path.exists() else []
        assert sorted((e["step"], e["robot"], e["event"], e["target"]) for e in res_lines) == sorted(
            (e.step, e.observer, e.event, e.target) for e in (blk.events if blk is not None else []))
