"""formation.replay: a recording back to the simulator's trace, and which recorded estimates it believes.

The recordings are written here with :class:`bus.recording.Recorder` from a
reference simulation (the world's truth and every robot's estimate of every
step, as a lockstep run publishes them), so the replayed trace must be the
simulated one, number for number; then with holes, forgeries and garbage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import noiseless_doc, scenario_doc

from agents.fdi import FdiEvent
from bus import keys, wire
from bus.recording import Recorder
from experiment.scenario import Scenario, parse
from formation.results.replay import HOLE_WINDOW_STEPS, RecordedFdi, SenderSteps, trace_from_recording
from formation.sim import simulator as sim

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

NS = "replaytest"
CRASH = {"agent": 3, "at": 1.0, "restart": 2.0}


def record(path: Path, sc: Scenario, trace: sim.Trace, *, skip=lambda step, robot: False,
           last_step: int | None = None, extra: list[tuple[str, bytes]] = ()) -> Path:
    """What a lockstep run of ``sc`` records: each step's truth, then each robot's estimate of it (none while
    it is down, or where ``skip(step, robot)``); with fault detection, the estimate of step k carries the z of
    step k - 1."""
    n, K = sc.n_agents, sc.n_steps if last_step is None else last_step
    with Recorder(path) as rec:
        for key, payload in extra:
            rec.record(key, payload)
        for k in range(K + 1):
            t = float(trace.t[k])
            rec.record(keys.truth_key(NS), wire.encode_truth(k, t, trace.x[k], np.zeros(n)))
            for i in range(1, n + 1):
                est = trace.xhat[k, i - 1]
                if np.isnan(est).any() or skip(k, i):
                    continue
                fdi = None
                if trace.fdi_z is not None and k >= 1:
                    fdi = wire.EstimateFdi(trace.fdi_z[k - 1, i - 1])
                rec.record(keys.estimate_key(NS, i), wire.encode_estimate(i, k, t, 0, est, fdi))
    return path


def assert_same_trace(got: sim.Trace, ref: sim.Trace) -> None:
    """The states bit for bit; the errors to rounding (the simulator sums them in another order)."""
    for name in ("t", "x", "xhat", "sigma1_d", "sigma2_d"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    for name in ("estimation_error", "centroid_error", "formation_error"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-12, err_msg=name)


def test_a_recorded_run_replays_to_the_simulated_trace_with_its_crash(tmp_path: Path) -> None:
    sc = parse(scenario_doc(duration=3.0, crashes=[CRASH]), "<test>")
    ref = sim.simulate(sc)
    assert np.isnan(ref.xhat[30, 2]).all()  # robot 3 is down at 1.5 s
    got, stats, fdi = trace_from_recording(record(tmp_path / "r.mcap", sc, ref), sc, NS)
    assert_same_trace(got, ref)
    assert fdi is None and got.fdi_z is None
    n_up = int((~np.isnan(ref.xhat[:, :, 0, 0])).sum())
    # Every estimate is believed, robot 3's first after its restart too (a jump of 21 steps, held back until
    # its next one continues it; counted in bad_estimate meanwhile, which this test leaves open).
    assert {k: v for k, v in stats.items() if k != "bad_estimate"} == {
        "truth": sc.n_steps + 1, "estimate": n_up, "truncated": 0, "last_step": sc.n_steps}


def test_another_namespace_is_not_this_run(tmp_path: Path) -> None:
    sc = parse(noiseless_doc(duration=1.0), "<test>")
    ref = sim.simulate(sc)
    got, stats, _ = trace_from_recording(record(tmp_path / "r.mcap", sc, ref), sc, "other")
    assert stats["last_step"] == -1 and "truth" not in stats
    np.testing.assert_array_equal(got.x, np.broadcast_to(sc.initial_positions, got.x.shape))  # nothing but x0


def test_missing_steps_hold_the_previous_one_and_truncate_ends_at_the_last_truth(tmp_path: Path) -> None:
    sc = parse(noiseless_doc(duration=3.0), "<test>")
    ref = sim.simulate(sc)
    path = record(tmp_path / "r.mcap", sc, ref, skip=lambda k, i: i == 2 and 10 <= k < 15, last_step=40)
    got, stats, _ = trace_from_recording(path, sc, NS)
    assert got.x.shape[0] == sc.n_steps + 1 and stats["last_step"] == 40
    for k in range(10, 15):
        np.testing.assert_array_equal(got.xhat[k, 1], ref.xhat[9, 1])  # robot 2 silent: its step 9 held
    np.testing.assert_array_equal(got.xhat[15:41], ref.xhat[15:41])
    np.testing.assert_array_equal(got.x[41:], np.broadcast_to(ref.x[40], got.x[41:].shape))
    short, _, _ = trace_from_recording(path, sc, NS, truncate=True)
    assert short.t.size == 41 and short.x.shape[0] == 41
    np.testing.assert_array_equal(short.x, ref.x[:41])


def test_bad_messages_are_skipped_and_counted(tmp_path: Path) -> None:
    sc = parse(noiseless_doc(duration=1.0), "<test>")
    ref = sim.simulate(sc)
    junk = [(keys.truth_key(NS), b"\x00not msgpack"), (keys.estimate_key(NS, 2), b"\x93\x01\x02"),
            (keys.estimate_key(NS, 2), wire.encode_estimate(2, 0, 0.0, 0, np.zeros((3, 2))))]  # 3 robots, not 4
    got, stats, _ = trace_from_recording(record(tmp_path / "r.mcap", sc, ref, extra=junk), sc, NS)
    assert (stats["bad_truth"], stats["bad_estimate"]) == (1, 2)
    assert_same_trace(got, ref)


def test_fault_detection_comes_back_its_events_z_and_exclusions(tmp_path: Path) -> None:
    sc = parse(scenario_doc(duration=3.0, fdi={"action": "report", "arm_after": 0.5}), "<test>")
    ref, _ = sim.simulate_fdi(sc)
    events = [FdiEvent(30, 2, "isolated", 4, 1.5, 0.02), FdiEvent(20, 1, "isolated", 4, 1.25, 0.015),
              FdiEvent(25, 3, "compensating", 3, 2.0, 0.03, (0.01, -0.02))]
    extra = [(keys.fdi_key(NS, e.observer), wire.encode_fdi(e.observer, e.step, e.step * sc.dt, e.event, e.target,
                                                            e.z, e.residual, e.fhat or None)) for e in events]
    got, stats, fdi = trace_from_recording(record(tmp_path / "r.mcap", sc, ref, extra=extra), sc, NS)
    assert stats["fdi"] == 3 and isinstance(fdi, RecordedFdi)
    assert fdi.events == sorted(events)  # by step, observer, target
    assert fdi.excluded_steps() == {}
    np.testing.assert_array_equal(got.fdi_z[:-1], ref.fdi_z[:-1])
    np.testing.assert_array_equal(got.fdi_z[-1], got.fdi_z[-2])  # the last step's z is in no estimate
    assert_same_trace(got, ref)


def test_excluded_steps_are_each_robots_first_exclusion() -> None:
    fdi = RecordedFdi([FdiEvent(50, 1, "excluded", 3, 1.0, 0.0), FdiEvent(40, 2, "excluded", 3, 1.0, 0.0),
                       FdiEvent(45, 1, "excluded", 2, 1.0, 0.0), FdiEvent(10, 1, "isolated", 4, 1.0, 0.0)])
    assert fdi.excluded_steps() == {2: 45, 3: 40}


def steps(s: SenderSteps, *offered: int) -> list[int]:
    return [step for k in offered for step, _ in s.accept(k, np.full((1, 1), float(k)))]


def test_a_senders_steps_never_go_back_except_into_a_hole() -> None:
    s = SenderSteps()
    assert steps(s, 0, 1, 3, 2, 1) == [0, 1, 3, 2]  # 2 fills a hole; 1 again is a replay
    assert steps(s, 3) == [3]  # the newest again (a re-sent message) is no step back
    s = SenderSteps()
    assert steps(s, *range(0, 201, 4)) == list(range(0, 201, 4))  # every 4th step: 4 ahead is allowed
    back = 200 - HOLE_WINDOW_STEPS
    assert steps(s, back - 2, back + 2, back + 2) == [back + 2]  # before the window: no; a hole once: yes


def test_a_far_jump_waits_for_its_next_step() -> None:
    far = 10 + wire.MAX_STEP_AHEAD + 1
    s = SenderSteps()
    assert steps(s, 9, 10, far) == [9, 10]  # held back
    assert steps(s, far + 1) == [far, far + 1]  # continued: both believed
    s = SenderSteps()
    assert steps(s, 0, 1, 10_000, 2) == [0, 1, 2]  # a forged far future, never continued, is dropped
    assert steps(s, 10_001) == [] and s.last == 2
