"""Fault detection and isolation as a run reports it: ``summary.json``'s ``fdi`` and ``fdi.jsonl``.

Floor 5 (the application). The detector itself is :mod:`agents.fdi` (floor 1);
the simulator runs it in :class:`formation.sim.simulator.SimFdi`, a robot process in
``agents.node``. Here its events become what a user reads;
:mod:`formation.studies.calibrate` runs the fault-free references behind ``formation
check`` and ``formation calibrate``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.fdi import FdiEvent
from experiment.scenario import Scenario
from formation.results.metrics import on_grid
from topology.schedule import first_step

__all__ = ["fdi_summary", "write_fdi_jsonl"]

#: An isolation of robot j is explained by an actuator fault of j from its start to this long after its end
#: (plus five filter time constants: the filtered residual's decay) [s].
EXPLAINED_AFTER_END_S = 5.0


def _fault_window(scenario: Scenario, f: Any) -> tuple[int, float]:
    """The first step of an actuator fault, and the time up to which an isolation of its robot is explained."""
    p = scenario.fdi
    tail = EXPLAINED_AFTER_END_S + 5 * (p.filter if p is not None else 1.0) + (p.give_up if p is not None else 0.0)
    return first_step(f.start, scenario.dt), f.end + tail


def fdi_summary(scenario: Scenario, events: Sequence[FdiEvent],
                compensation: Mapping[int, Sequence[float]]) -> dict[str, Any]:
    """``summary.json``'s ``fdi`` entry (README, "Detecting faults").

    ``isolations`` [[observer, target, step], ...] in step order (observers
    ascending within a step); ``excluded`` {target: the step its exclusion took
    effect}, the first step a robot that is not a liar (:attr:`Scenario.liars`)
    excluded it: the team's view (a liar's own view may take its own forgeries);
    with liars, ``excluded_any`` the same over every robot, the liars' views
    included; ``recovered`` {target: [[observer, step], ...]}; ``compensation``
    {robot: fhat [m/s]}; ``detection_delay_s`` per actuator fault of the
    schedule (scenario and panel alike): each observer's delay from the fault's
    start to its first isolation of the faulty robot (null: never);
    ``false_isolations`` the isolations no actuator fault explains.
    """
    dt = scenario.dt
    iso = sorted((e for e in events if e.event == "isolated"), key=lambda e: (e.step, e.observer, e.target))
    liars = scenario.liars
    excluded: dict[str, int] = {}
    excluded_any: dict[str, int] = {}
    recovered: dict[str, list[list[int]]] = {}
    for e in sorted(events, key=lambda e: (e.step, e.observer)):
        if e.event == "excluded":
            excluded_any.setdefault(str(e.target), e.step)
            if e.observer not in liars:
                excluded.setdefault(str(e.target), e.step)
        elif e.event == "recovered":
            recovered.setdefault(str(e.target), []).append([e.observer, e.step])
    delays = []
    explained: set[tuple[int, int, int]] = set()
    for f in scenario.actuator_faults:
        start, until = _fault_window(scenario, f)
        first: dict[int, float | None] = {o: None for o in range(1, scenario.n_agents + 1)}
        for e in iso:
            if e.target == f.agent and start <= e.step and e.step * dt <= until:
                explained.add((e.observer, e.target, e.step))
                if first[e.observer] is None:
                    first[e.observer] = on_grid(max(e.step * dt - f.start, 0.0), dt)
        delays.append({"agent": f.agent, "kind": f.kind, "start": on_grid(f.start, dt),
                       "end": on_grid(f.end, dt) if math.isfinite(f.end) else None,
                       "delays": {str(o): v for o, v in first.items()}})
    return {
        "action": scenario.fdi.action if scenario.fdi is not None else None,
        "isolations": [[e.observer, e.target, e.step] for e in iso],
        "excluded": excluded,
        **({"excluded_any": excluded_any} if liars else {}),
        "recovered": recovered,
        "compensation": {str(i): [float(v) for v in c] for i, c in sorted(compensation.items())},
        "detection_delay_s": delays,
        "false_isolations": [[e.observer, e.target, e.step] for e in iso
                             if (e.observer, e.target, e.step) not in explained],
    }


def write_fdi_jsonl(path: Path, scenario: Scenario, events: Iterable[FdiEvent]) -> None:
    """``DIR/fdi.jsonl``: one line per event ``{t, step, robot, event, target, z, residual[, fhat]}``."""
    lines = []
    for e in sorted(events, key=lambda e: (e.step, e.observer, e.target)):
        doc: dict[str, Any] = {"t": on_grid(scenario.time(e.step), scenario.dt), "step": e.step,
                               "robot": e.observer, "event": e.event, "target": e.target,
                               "z": round(e.z, 6), "residual": round(e.residual, 9)}
        if e.fhat:
            doc["fhat"] = [round(v, 9) for v in e.fhat]
        lines.append(json.dumps(doc) + "\n")
    path.write_text("".join(lines))
