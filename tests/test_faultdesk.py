"""The orchestrator's fault desk, pure: what goes on the record, and when (faults.jsonl's lines)."""

from __future__ import annotations

from typing import Any

import pytest
from e2e_helpers import scenario_doc

from experiment.scenario import parse
from formation.faultdesk import FaultDesk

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
