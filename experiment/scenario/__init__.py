"""Scenario files (TOML) and their validation: the experiment.

Floor 2: it knows the agents' references, the topology's schedules and the
world's sensing model (floor 1), nothing above; no Zenoh, no files but the
scenario itself. The schema is documented in README.md ("Scenario files"); the
keys and their meanings are fixed because other tools read them. Unknown keys
and bad values fail with a :class:`ScenarioError` that names the key and the
file; a topology that breaks the paper's stability condition only warns
(:class:`TopologyWarning`) so that it can be studied.

A package behind this facade, which re-exports every public name (``from
experiment.scenario import X`` as when it was one module):
:mod:`~experiment.scenario.parts` (errors, fault entries, the world's
settings, the fault tables' names), :mod:`~experiment.scenario.parser` (the
checked reading of every table), :mod:`~experiment.scenario.model` (the
:class:`Scenario` and :func:`parse`, :func:`loads`, :func:`load`) and
:mod:`~experiment.scenario.writer` (:func:`dumps`).
"""

from __future__ import annotations

from experiment.scenario.model import BUILTIN, Scenario, load, loads, parse, read_text, with_resilience_mode
from experiment.scenario.parser import TABLE_KEYS, check_fault_tables, fdi_defaults, parse_fault_tables
from experiment.scenario.parts import (
    BURST_KEYS,
    FAULT_TABLES,
    RESILIENCE_MODES,
    ROBOT_FAULT_KINDS,
    ROBOT_MODELS,
    ActuatorFault,
    Resilience,
    RobotFault,
    ScenarioError,
    TopologyWarning,
    WorldSpec,
    describe_window,
)
from experiment.scenario.writer import dumps

__all__ = [
    "BUILTIN",
    "BURST_KEYS",
    "FAULT_TABLES",
    "RESILIENCE_MODES",
    "ROBOT_FAULT_KINDS",
    "ROBOT_MODELS",
    "TABLE_KEYS",
    "ActuatorFault",
    "Resilience",
    "RobotFault",
    "Scenario",
    "ScenarioError",
    "TopologyWarning",
    "WorldSpec",
    "check_fault_tables",
    "describe_window",
    "dumps",
    "fdi_defaults",
    "load",
    "loads",
    "parse",
    "parse_fault_tables",
    "read_text",
    "with_resilience_mode",
]
