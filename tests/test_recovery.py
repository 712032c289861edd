"""formation.recovery: the fault windows of a schedule, the fault-free twin, and what each window cost.

The window report is checked on error series made here (so every peak,
recovery time and extra integral is known exactly), then on short simulator
runs of the 4-robot scenario with a crash.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from e2e_helpers import noiseless_doc

from experiment.scenario import loads, parse
from formation.results.recovery import fault_free_twin, fault_windows, window_report
from formation.sim import simulator as sim

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

#: Fast observer gains: the 4-robot ring's estimates settle within a few seconds.
FAST = {"ko": 8.0, "k1c": 0.5, "k2c": 0.8}

ALL_TABLES = {
    "faults": [{"link": [1, 2], "kind": "drop", "start": 2.0, "end": 3.0}],
    "crashes": [{"agent": 3, "at": 1.0, "restart": 2.5}],
    "actuator_faults": [{"agent": 2, "kind": "stuck", "start": 0.5}],
    "robot_faults": [{"agent": 4, "kind": "noise_burst", "std": 0.05, "start": 2.0, "end": 9.0}],
}


def test_every_table_gives_its_windows_in_start_order_and_an_open_end_is_none() -> None:
    sc = parse(noiseless_doc(**ALL_TABLES), "<test>")
    assert fault_windows(sc) == [
        {"table": "actuator_faults", "kind": "stuck", "targets": [2], "start": 0.5, "end": None},  # no end
        {"table": "crashes", "kind": "crash", "targets": [3], "start": 1.0, "end": 2.5},
        {"table": "faults", "kind": "drop", "targets": [1, 2], "start": 2.0, "end": 3.0},  # same start: by table
        {"table": "robot_faults", "kind": "noise_burst", "targets": [4], "start": 2.0, "end": None},  # past 5 s
    ]
    assert fault_windows(parse(noiseless_doc(), "<test>")) == []


def test_the_twin_drops_every_fault_table_and_keeps_the_rest() -> None:
    doc = noiseless_doc(noise={"position_std": 0.01}, seed=11, **ALL_TABLES)
    sc = parse(doc, "<test>")
    twin = fault_free_twin(sc)
    assert fault_windows(twin) == [] and twin.schedule.crashes == () and twin.actuator_faults == ()
    assert (twin.seed, twin.n_agents, twin.schedule.initial) == (11, 4, sc.schedule.initial)
    clean = parse({k: v for k, v in doc.items() if k not in ALL_TABLES}, "<test>")
    # Its text is the scenario it is (a twin written beside a run reads back as itself).
    assert loads(twin.text).raw == clean.raw
    a, b = sim.simulate(twin), sim.simulate(clean)
    np.testing.assert_array_equal(a.x, b.x)  # same noise draws, same seed: the very same run
    np.testing.assert_array_equal(a.xhat, b.xhat)


def made_up_series(sc) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Error series over the 101 steps of a 5 s run at dt = 0.05 whose every figure is known (see the test)."""
    t = sc.times()
    est = np.full(t.size, 0.001)
    est[20:40] = 0.2
    est[25] = 0.4  # the peak of the drop [1, 2) s
    est[40:46] = 0.05  # above the 0.01 tolerance until step 46 (2.3 s)
    est[60:80] = 0.3  # the crash [3, 4) s: below tolerance again at once at 4 s
    est[90:] = 0.7  # the stuck actuator from 4.5 s, never recovered
    centroid = np.full(t.size, 0.002)
    centroid[60:80] = np.nan  # robot 3 down: no centroid error
    twin = np.linspace(0.5, 0.0, t.size)
    formation = twin.copy()
    formation[20:60] += 0.2  # 40 steps between the drop's start and the crash's start
    formation[90:] += 0.1  # 11 steps from the stuck actuator to the end
    errors = {"estimation_error": est, "centroid_error": centroid, "formation_error": formation}
    return t, errors, twin


def test_peaks_recovery_times_and_extra_integrals_of_known_series() -> None:
    sc = parse(noiseless_doc(faults=[{"link": [1, 2], "kind": "drop", "start": 1.0, "end": 2.0}],
                             crashes=[{"agent": 3, "at": 3.0, "restart": 4.0}],
                             actuator_faults=[{"agent": 2, "kind": "stuck", "start": 4.5}]), "<test>")
    t, errors, twin = made_up_series(sc)
    drop, crash, stuck = window_report(sc, t, errors, twin)
    assert [w["table"] for w in (drop, crash, stuck)] == ["faults", "crashes", "actuator_faults"]
    assert drop["peak"] == {"estimation": 0.4, "centroid": 0.002, "formation": pytest.approx(0.2 + twin[20])}
    assert drop["recovery_s"] == pytest.approx(0.3, abs=1e-12)
    assert drop["extra_formation_integral"] == pytest.approx(0.2 * 40 * 0.05)
    assert crash["peak"]["estimation"] == 0.3 and crash["peak"]["centroid"] is None  # only NaN in it
    assert crash["recovery_s"] == 0.0
    assert crash["extra_formation_integral"] == pytest.approx(0.0, abs=1e-12)
    assert stuck["end"] is None and stuck["recovery_s"] is None and stuck["peak"]["estimation"] == 0.7
    assert stuck["extra_formation_integral"] == pytest.approx(0.1 * 11 * 0.05)
    assert all(w["extra_formation_integral"] is None for w in window_report(sc, t, errors))  # no twin


def test_a_window_that_never_recovers_before_the_end_has_no_recovery_time() -> None:
    sc = parse(noiseless_doc(crashes=[{"agent": 3, "at": 1.0, "restart": 2.0}]), "<test>")
    t, errors, _ = made_up_series(sc)
    errors["estimation_error"][40:] = 0.5
    (crash,) = window_report(sc, t, errors)
    assert crash["recovery_s"] is None and crash["peak"]["estimation"] == 0.4


def crash_run(down_s: float) -> tuple[sim.Trace, dict]:
    sc = parse(noiseless_doc(duration=8.0, gains=FAST, crashes=[{"agent": 3, "at": 3.0, "restart": 3.0 + down_s}]),
               "<test>")
    trace, summary = sim.run(sc)
    (window,) = summary["windows"]
    return trace, window


def test_a_simulated_crash_recovers_when_the_estimation_error_is_back_under_the_tolerance() -> None:
    trace, w = crash_run(1.0)
    assert w["recovery_s"] is not None and w["recovery_s"] > 0  # the restarted robot starts from zero
    k = round((w["end"] + w["recovery_s"]) / 0.05)
    err = trace.estimation_error
    assert err[k] < 0.01 <= err[k - 1]
    assert (err[round(4.0 / 0.05):k] >= 0.01).all()  # not before either
    assert w["peak"]["estimation"] == pytest.approx(float(np.nanmax(err[60:80])))


def test_a_longer_crash_costs_more_formation_error_than_a_short_one() -> None:
    _, short = crash_run(0.5)
    _, long = crash_run(2.0)
    assert 0 < short["extra_formation_integral"] < long["extra_formation_integral"]
    assert math.isfinite(long["extra_formation_integral"])
