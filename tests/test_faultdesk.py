"""The orchestrator's fault desk, pure: what goes on the record, and when (faults.jsonl's lines)."""

from __future__ import annotations

from typing import Any

import pytest
from e2e_helpers import scenario_doc

from experiment.scenario import parse
from formation.faults.desk import FaultDesk

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")


def desk(**overrides: Any) -> FaultDesk:
    return FaultDesk(parse(scenario_doc(duration=10.0, **overrides)))


def events(evs) -> list[tuple[int, str, str, str, int]]:
    return [(e.id, e.event, e.source, e.table, e.step) for e in evs]


def test_a_scripts_and_a_chaos_faults_end_go_on_the_record_when_the_run_reaches_it() -> None:
    d = desk()
    applied = d.request("schedule", {"entries": [["faults", {"link": [1, 2], "kind": "drop", "start": 2.0,
                                                             "end": 3.0}],
                                                 ["crashes", {"agent": 3, "at": 4.0, "restart": 5.5}]]},
                        step=10, source="script")
    assert events(applied.events) == [(0, "apply", "script", "faults", 40), (1, "apply", "script", "crashes", 80)]
    assert d.due(39) == [] and d.due(59) == []  # the applies are on the record already, once
    assert events(d.due(60)) == [(0, "end", "script", "faults", 60)]
    assert d.due(60) == [] and d.due(109) == []
    assert events(d.due(110)) == [(1, "end", "script", "crashes", 110)]
    assert d.due(200) == []


def test_the_scenarios_own_faults_are_recorded_as_reached_and_an_early_end_once() -> None:
    d = desk(crashes=[{"agent": 3, "at": 1.0}], faults=[{"link": [1, 2], "kind": "loss", "p": 0.5, "start": 0.5,
                                                           "end": 2.0}])
    assert events(d.due(25)) == [(0, "apply", "scenario", "faults", 10), (1, "apply", "scenario", "crashes", 20)]
    # a panel restarts robot 3 (the scenario never does): one end, the panel's
    restart = d.request("restart", {"robot": 3}, step=30)
    assert events(restart.events) == [(1, "end", "panel", "crashes", 30)]
    assert events(d.due(40)) == [(0, "end", "scenario", "faults", 40)]
    assert d.due(200) == []


def test_heal_ends_a_scheduled_fault_early_and_its_planned_end_is_not_recorded_again() -> None:
    d = desk()
    d.request("schedule", {"entries": [["faults", {"link": [2, 3], "kind": "delay", "steps": 2, "start": 1.0,
                                                   "end": 5.0}]]}, step=5, source="chaos")
    healed = d.request("heal", {}, step=50)
    assert events(healed.events) == [(0, "end", "panel", "faults", 50)]  # the healer ends it
    assert d.due(100) == [] and d.due(200) == []


def test_a_timed_request_ends_by_itself_and_its_record_says_when() -> None:
    d = desk()
    applied = d.request("drop", {"a": 1, "b": 2, "for": 1.0}, step=10)  # dt 0.05: 20 steps
    assert events(applied.events) == [(0, "apply", "panel", "faults", 10)]
    record = applied.events[0].record(0.0)
    assert record["end"] == 1.5 and record["kind"] == "drop"
    assert d.due(29) == []
    assert events(d.due(30)) == [(0, "end", "panel", "faults", 30)]
    # a killed robot restarts warm by itself; a duration shorter than a step still lasts one
    kill = d.request("kill", {"robot": 3, "for": 0.01}, step=40)
    assert kill.events[0].entry == {"agent": 3, "at": 2.0, "restart": pytest.approx(2.05, abs=1e-12), "warm": True}
    assert events(d.due(41)) == [(1, "end", "panel", "crashes", 41)]
    # a partition: every cut link ends together; restore before the end ends it once, not again at its end
    part = d.request("partition", {"groups": [[1, 2]], "for": 2.0}, step=50)
    assert len(part.events) >= 2 and {e.entry["end"] for e in part.events} == {4.5}
    d.request("heal", {}, step=60)
    assert d.due(200) == []


@pytest.mark.parametrize(("op", "args", "table", "entry"), [
    ("sensor", {"robot": 2, "bias": [0.1, 0.0]}, "robot_faults", {"agent": 2, "kind": "sensor_bias",
                                                                  "bias": [0.1, 0.0]}),
    ("drift", {"robot": 2, "rate": [0.01, 0.0]}, "robot_faults", {"agent": 2, "kind": "sensor_drift",
                                                                  "rate": [0.01, 0.0]}),
    ("noise", {"robot": 1, "std": 0.05}, "robot_faults", {"agent": 1, "kind": "noise_burst", "std": 0.05}),
    ("lie", {"robot": 4, "offset": [0.2, 0.0], "blocks": [4, 1]}, "robot_faults",
     {"agent": 4, "kind": "lie", "offset": [0.2, 0.0], "blocks": [4, 1]}),
    ("burst", {"a": 1, "b": 2, "p_good_to_bad": 0.1, "p_bad_to_good": 0.4}, "faults",
     {"link": [1, 2], "kind": "burst", "p_good_to_bad": 0.1, "p_bad_to_good": 0.4}),
    ("jitter", {"a": 2, "b": 3, "max_ms": 20.0}, "faults", {"link": [2, 3], "kind": "jitter", "max_ms": 20.0}),
])
def test_every_new_fault_kind_is_a_request_in_the_scenarios_schema(op: str, args: dict, table: str,
                                                                   entry: dict) -> None:
    d = desk()
    applied = d.request(op, {**args, "for": 0.5}, step=20)
    (e,) = applied.events
    assert e.table == table and e.entry == {**entry, "start": 1.0, "end": 1.5}
    record = e.record(0.0)
    assert record["end"] == 1.5 and all(record["params"][k] == v for k, v in entry.items()
                                        if k not in ("agent", "kind", "link"))
    given = d.scenario.fault_tables()[table][-1]  # what the robots get (with the kind's defaults filled in)
    assert {k: given[k] for k in entry} | {"start": given["start"], "end": given["end"]} == \
        {**entry, "start": 1.0, "end": 1.5}
    assert events(d.due(30)) == [(0, "end", "panel", table, 30)]


def test_release_and_heal_end_sensor_faults_and_lies_too() -> None:
    d = desk()
    d.request("sensor", {"robot": 2, "bias": [0.1, 0.0]}, step=10)
    d.request("lie", {"robot": 2, "offset": [0.1, 0.0]}, step=10)
    released = d.request("release", {"robot": 2}, step=20)
    assert sorted(e.entry["kind"] for e in released.events) == ["lie", "sensor_bias"]
    d.request("noise", {"robot": 3, "std": 0.05}, step=30)
    assert [e.entry["kind"] for e in d.request("heal", {}, step=40).events] == ["noise_burst"]


@pytest.mark.parametrize(("op", "args", "reason"), [
    ("heal", {"for": 2.0}, "heal takes no duration"),
    ("restore", {"a": 1, "b": 2, "for": 2.0}, "restore takes no duration"),
    ("drop", {"a": 1, "b": 2, "for": -1.0}, "duration -1.0 is not a number of seconds > 0"),
    ("drop", {"a": 1, "b": 2, "for": "5"}, "duration '5' is not a number"),
    ("sensor", {"robot": 2, "bias": [0.1]}, "bias"),
    ("noise", {"robot": 2, "std": -0.1}, "std"),
    ("lie", {"robot": 2, "offset": [0.1, 0.0], "blocks": [9]}, "robot 9, which does not exist"),
    ("burst", {"a": 1, "b": 2, "p_good_to_bad": 1.5, "p_bad_to_good": 0.2}, "p_good_to_bad"),
    ("jitter", {"a": 1, "b": 2}, "max_ms"),
    ("sensor", {"robot": 7, "bias": [0.1, 0.0]}, "robot 7 does not exist"),
])
def test_a_bad_request_is_refused_naming_what_is_wrong_and_changes_nothing(op: str, args: dict,
                                                                           reason: str) -> None:
    from formation.faults.desk import Refused

    d = desk()
    with pytest.raises(Refused, match=reason):
        d.request(op, args, step=10)
    assert d.version == 0 and d.records() == []
