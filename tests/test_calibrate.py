"""formation.calibrate: fault-free references, the residual floors they show, and thresholds set from them.

On z arrays made here (floors_from_z), then on the reference simulator's
fault-free runs of the 4-robot scenario (1 cm noise, FDI reporting): the
thresholds :func:`suggest_table` sets stand the margin asked above the floors
of the very runs they came from.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from e2e_helpers import scenario_doc

from agents.fdi import FdiParams
from experiment.scenario import loads, parse
from formation.studies.calibrate import (
    calibrate,
    fault_free,
    floors_from_z,
    reference_floors,
    suggest_table,
    table_text,
)

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

FDI = {"action": "exclude", "arm_after": 2.0}
DROP = {"link": [1, 2], "kind": "drop", "start": 4.0, "end": 5.0}
SWITCH = {"edges": [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]], "switch": [{"at": 6.0, "edges": [[1, 2], [2, 3],
                                                                                            [3, 4], [4, 1]]}]}


def faulty(**overrides):
    """10 s of the 4-robot ring with every kind of fault, FDI excluding."""
    doc = scenario_doc(duration=10.0, fdi=FDI, faults=[DROP], topology=SWITCH,
                       actuator_faults=[{"agent": 2, "kind": "stuck", "start": 3.0}],
                       robot_faults=[{"agent": 4, "kind": "sensor_bias", "bias": [0.05, 0.0], "start": 3.0}],
                       crashes=[{"agent": 1, "at": 5.0, "restart": 6.0}])
    doc.update(overrides)
    return parse(doc, "<test>")


def params(**overrides) -> FdiParams:
    base = {"action": "report", "filter": 1.0, "threshold_own": 0.5, "threshold_other": 0.25, "persistence": 5,
            "dominance": 2.0, "arm_after": 1.0, "give_up": 2.0, "compensation_gain": 1.0,
            "max_compensation": 0.08, "horizon": 7}
    base.update(overrides)
    return FdiParams(**base)


def test_the_fault_free_scenario_keeps_what_a_false_alarm_could_come_from() -> None:
    sc = faulty()
    ref = fault_free(sc)
    assert ref.actuator_faults == () and ref.robot_faults == () and ref.schedule.crashes == ()
    assert [f.link for f in ref.schedule.faults] == [(1, 2)] and len(ref.schedule.switches) == 1  # kept
    assert ref.fdi.action == "report" and ref.fdi.arm_after == 2.0  # the rest of [fdi] as written
    assert (ref.seed, ref.position_std) == (sc.seed, 0.01)
    other = fault_free(sc, seed=17, action="accommodate")
    assert (other.seed, other.fdi.action) == (17, "accommodate")
    assert loads(other.text).raw == other.raw  # what `formation calibrate` writes reads back as itself
    assert sc.actuator_faults and sc.fdi.action == "exclude"  # the scenario itself is left as it was


def test_floors_are_the_largest_filtered_residuals_after_arming_by_block() -> None:
    p = params()
    z = np.zeros((4, 3, 3))
    z[0] = 9.0  # before arming: ignored
    z[1, 0, 0], z[1, 0, 1] = 1.2, 0.4  # robot 1's own block, and its view of robot 2
    z[2, 2, 2] = 0.8
    z[3, 1, 2] = 1.6  # robot 2's view of robot 3
    steps = np.array([0, 5, 10, 15])
    own, other, zmax = floors_from_z(z, steps, p, arm_step=5)
    assert own == pytest.approx(1.2 * 0.5) and other == pytest.approx(1.6 * 0.25) and zmax == 1.6
    up = np.ones((4, 3), dtype=bool)
    up[3, 1] = False  # robot 2 was down at step 15: its z does not count
    assert floors_from_z(z, steps, p, 5, up) == (pytest.approx(0.6), pytest.approx(0.4 * 0.25), 1.2)
    assert floors_from_z(z, steps, p, arm_step=16) == (0.0, 0.0, 0.0)  # never armed


def test_calibrated_thresholds_stand_the_margin_above_the_fault_free_floors() -> None:
    sc = faulty()
    cal = calibrate(sc, runs=3)
    assert [seed for seed, *_ in cal.runs] == [3, 4, 5] and cal.how.startswith("reference simulator")
    own, other = cal.floors(sc.fdi.arm_after)
    assert own > 0 and other > 0  # noise and the transient leave a floor
    later = cal.floors(6.0)
    assert later[0] <= own and later[1] <= other  # arming later can only see less
    report = reference_floors(sc, [3, 4, 5])  # the other road to the same runs
    assert (report.own_max, report.other_max) == pytest.approx((own, other), rel=1e-12)

    table = suggest_table(cal.scenario.fdi, own, other, margin=1.5)
    assert table["threshold_own"] == pytest.approx(1.5 * own, rel=1e-3)  # 3 significant digits
    assert table["threshold_other"] == pytest.approx(1.5 * other, rel=1e-3)
    assert tomllib.loads(table_text(table))["fdi"] == table
    tuned = reference_floors(faulty(fdi=table), [3, 4, 5])
    # The floors are residuals, not z: the thresholds leave them as they were, and z stays 1 / 1.5 below 1.
    assert (tuned.own_max, tuned.other_max) == pytest.approx((own, other), rel=1e-12)
    assert tuned.margin == pytest.approx(1.5, rel=2e-3) and tuned.isolations == []
    tight = reference_floors(faulty(fdi=suggest_table(cal.scenario.fdi, own, other, margin=0.5)), [3, 4, 5])
    assert tight.margin == pytest.approx(0.5, rel=2e-3) and tight.z_max > 1  # thresholds below the floors
