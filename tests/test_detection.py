"""formation.detection: a run's FDI events as ``summary.json``'s ``fdi`` and as ``fdi.jsonl``.

First on events made here (every delay, exclusion and false isolation known),
then on the simulator's own events for a stuck robot of the paper's experiment.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from e2e_helpers import noiseless_doc, paper_with

from agents.fdi import FdiEvent
from experiment.scenario import parse
from formation.results.detection import EXPLAINED_AFTER_END_S, fdi_summary, write_fdi_jsonl
from formation.sim import simulator as sim

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")

#: Robot 3 stuck over [1, 2) s; an isolation of it is explained up to 2 + 5 + 5 * 0.5 + 1 = 10.5 s.
STUCK_1_2 = {"agent": 3, "kind": "stuck", "start": 1.0, "end": 2.0}
FDI = {"action": "report", "filter": 0.5, "give_up": 1.0}


def scenario(**overrides):
    return parse(noiseless_doc(duration=12.0, fdi=FDI, actuator_faults=[STUCK_1_2], **overrides), "<test>")


def isolated(step: int, observer: int, target: int) -> FdiEvent:
    return FdiEvent(step, observer, "isolated", target, 1.5, 0.03)


EVENTS = [
    isolated(40, 2, 3),  # 2 again: explained, its delay stays the first one's
    isolated(30, 1, 3),  # t = 1.5 s: 0.5 s after the start
    isolated(26, 2, 3),  # 0.3 s
    isolated(15, 4, 3),  # before the fault: false
    isolated(30, 1, 2),  # the wrong robot: false
    isolated(200, 3, 3),  # 10 s, still in the explained tail: 9 s
    isolated(220, 4, 3),  # 11 s, after it: false
    FdiEvent(50, 1, "excluded", 3, 1.2, 0.02),
    FdiEvent(45, 2, "excluded", 3, 1.2, 0.02),  # the earlier of the two
    FdiEvent(60, 1, "recovered", 2, 0.4, 0.01),
    FdiEvent(55, 4, "recovered", 2, 0.4, 0.01),
]


def test_delays_exclusions_recoveries_and_false_isolations_of_known_events() -> None:
    sc = scenario()
    assert 2.0 + EXPLAINED_AFTER_END_S + 5 * 0.5 + 1.0 == 10.5  # the window the comments above assume
    got = fdi_summary(sc, EVENTS, {2: [0.1, 0.0]})
    assert got["action"] == "report"
    assert got["isolations"] == [[4, 3, 15], [2, 3, 26], [1, 2, 30], [1, 3, 30], [2, 3, 40], [3, 3, 200],
                                 [4, 3, 220]]
    assert got["detection_delay_s"] == [{"agent": 3, "kind": "stuck", "start": 1.0, "end": 2.0,
                                         "delays": {"1": 0.5, "2": 0.3, "3": 9.0, "4": None}}]
    assert got["false_isolations"] == [[4, 3, 15], [1, 2, 30], [4, 3, 220]]
    assert got["excluded"] == {"3": 45}
    assert got["recovered"] == {"2": [[4, 55], [1, 60]]}
    assert got["compensation"] == {"2": [0.1, 0.0]}


def test_without_faults_every_isolation_is_false_and_without_fdi_there_is_no_action() -> None:
    sc = parse(noiseless_doc(duration=12.0, fdi=FDI), "<test>")
    got = fdi_summary(sc, EVENTS, {})
    assert got["detection_delay_s"] == [] and len(got["false_isolations"]) == len(got["isolations"]) == 7
    off = parse(noiseless_doc(actuator_faults=[{"agent": 3, "kind": "stuck", "start": 1.0}]), "<test>")
    got = fdi_summary(off, [isolated(25, 1, 3)], {})
    assert got["action"] is None
    assert got["detection_delay_s"][0]["end"] is None and got["detection_delay_s"][0]["delays"]["1"] == 0.25
    assert got["false_isolations"] == []  # a fault to the end explains every later isolation of its robot


def test_fdi_jsonl_has_one_line_per_event_in_step_order(tmp_path: Path) -> None:
    sc = scenario()
    events = [*EVENTS, FdiEvent(33, 3, "compensating", 3, 2.123456789, 0.0123456789123, (0.01, -0.0200000000004))]
    write_fdi_jsonl(tmp_path / "fdi.jsonl", sc, events)
    lines = [json.loads(line) for line in (tmp_path / "fdi.jsonl").read_text().splitlines()]
    assert len(lines) == len(events)
    assert [(d["step"], d["robot"], d["target"]) for d in lines] == sorted((d["step"], d["robot"], d["target"])
                                                                          for d in lines)
    first = lines[0]
    assert first == {"t": 0.75, "step": 15, "robot": 4, "event": "isolated", "target": 3, "z": 1.5,
                     "residual": 0.03}
    (comp,) = [d for d in lines if d["event"] == "compensating"]
    assert comp == {"t": 1.65, "step": 33, "robot": 3, "event": "compensating", "target": 3, "z": 2.123457,
                    "residual": 0.012345679, "fhat": [0.01, -0.02]}
    assert all("fhat" not in d for d in lines if d["event"] != "compensating")


STUCK_18 = {"agent": 3, "start": 18.0, "end": 40.0, "kind": "stuck"}
BIAS_25 = {"agent": 3, "start": 25.0, "end": 50.0, "kind": "bias", "bias": [0.04, 0.0]}


@pytest.mark.parametrize(("fault", "everyone"), [(STUCK_18, True), (BIAS_25, False)])
def test_the_simulators_delays_are_each_observers_first_isolation_of_the_faulty_robot(
        fault: dict, everyone: bool) -> None:
    sc = paper_with("report", [fault])
    _, summary, fdi = sim.run_fdi(sc)
    p, dt = sc.fdi, sc.dt
    (entry,) = summary["fdi"]["detection_delay_s"]
    assert summary["fdi"]["false_isolations"] == []
    assert entry["delays"]["3"] is not None  # its own block stands out most: it names itself
    for observer in range(1, 6):
        steps = [e.step for e in fdi.events if e.event == "isolated" and e.observer == observer and e.target == 3]
        delay = entry["delays"][str(observer)]
        if not steps:
            assert delay is None and not everyone
            continue
        assert delay == pytest.approx(min(steps) * dt - fault["start"], abs=1e-9)
        # No isolation before arming, and none before a streak of P steps standing out.
        assert min(steps) * dt >= p.arm_after - 1e-9 and delay >= (p.persistence - 1) * dt - 1e-9
    _, clean, _ = sim.run_fdi(paper_with("report"))
    assert clean["fdi"]["isolations"] == [] and clean["fdi"]["detection_delay_s"] == []
