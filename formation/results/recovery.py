"""What each fault window cost: the peak errors in it, the time to recover after it, the extra formation error.

Floor 5 (the application): pure numpy on a trace's error series and the
scenario's fault tables; the one walk of those tables is here
(:func:`schedule_windows`: typed windows, which ``summary.json`` reports on,
the figures shade and the Foxglove export logs). ``summary.json`` gets one
entry per window of the schedule (``"windows"``, README "Outputs"): link
faults, crashes (the robot down), actuator faults and robot faults (sensors,
lies), in the order of their starts.

* ``peak``: the largest of each error series over the steps of the window
  ``start <= t_k < end``.
* ``recovery_s``: from the window's end to the first step at which the
  estimation error is below the tolerance again [s]; 0.0 if it already is,
  ``null`` if it never is (or the window lasts to the end).
* ``extra_formation_integral``: the integral of the formation error minus
  that of a fault-free run of the same scenario and seed (the *twin*: every
  fault table removed, run by the reference simulator), from the window's
  start to the next window's start or the end [m s]; ``null`` without a twin.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.tasks import FloatArray
from experiment.scenario import FAULT_TABLES, Scenario, dumps, parse
from formation.results.metrics import on_grid
from topology.schedule import first_step

__all__ = ["FaultWindow", "fault_free_twin", "fault_windows", "figure_windows", "scenario_without", "schedule_windows",
           "window_report", "windows_entry"]


@dataclass(frozen=True)
class FaultWindow:
    """One window of a scenario's fault tables: ``table``'s entry on ``targets`` while ``start <= t < end`` [s].

    ``end`` is the schedule's own (``inf``: to the end, and it may lie past the
    run's end); ``targets`` the link ``(a, b)`` of a link fault, else ``(robot,)``.
    ``params`` is what the entry adds to its kind, for its sentence
    (:mod:`formation.faults.texts`): ``p`` (loss), ``steps`` (delay), ``bias``
    (actuator bias), ``warm`` (crash), ``std`` (noise burst), ``vector`` (the
    other robot faults).
    """

    table: str
    kind: str
    targets: tuple[int, ...]
    start: float
    end: float
    params: dict[str, Any] = field(default_factory=dict)


def schedule_windows(scenario: Scenario) -> list[FaultWindow]:
    """Every window of the scenario's four fault tables (:data:`experiment.scenario.FAULT_TABLES`), one walk.

    In the order of the tables (link faults, actuator faults, crashes, robot faults), each table in its
    entries' order: the order the figures shade them in.
    """
    out: list[FaultWindow] = []
    for f in scenario.schedule.faults:
        link_params = {"p": f.p} if f.kind == "loss" else {"steps": f.steps} if f.kind == "delay" else {}
        out.append(FaultWindow("faults", f.kind, (int(f.link[0]), int(f.link[1])), f.start, f.end, link_params))
    for a in scenario.actuator_faults:
        bias = {"bias": [float(v) for v in a.bias]} if a.kind == "bias" else {}
        out.append(FaultWindow("actuator_faults", a.kind, (a.agent,), a.start, a.end, bias))
    for c in scenario.schedule.crashes:
        out.append(FaultWindow("crashes", "crash", (c.agent,), c.at, c.restart, {"warm": c.warm}))
    for r in scenario.robot_faults:
        what = {"std": r.std} if r.kind == "noise_burst" else {"vector": [float(v) for v in r.vector]}
        out.append(FaultWindow("robot_faults", r.kind, (r.agent,), r.start, r.end, what))
    return out


def fault_windows(scenario: Scenario) -> list[dict[str, Any]]:
    """Every fault window of the schedule, ``{"table", "kind", "targets", "start", "end"}`` (end None: to the end),
    sorted by start."""
    out = [{"table": w.table, "kind": w.kind, "targets": list(w.targets), "start": w.start,
            "end": None if not math.isfinite(w.end) or w.end >= scenario.duration else w.end}
           for w in schedule_windows(scenario)]
    return sorted(out, key=lambda w: (w["start"], w["table"]))


def figure_windows(scenario: Scenario) -> list[tuple[float, float, str]]:
    """The windows the figures shade, each ``"KIND: TARGET"``: topology switches (instants), link faults
    (``"link drop: 1-2"``), actuator faults (``"actuator stuck: 3"``), crashes (``"robot down: 3"``) and robot
    faults (``"sensor bias: 2"``, ``"lie: 3"``)."""
    end = scenario.duration
    out: list[tuple[float, float, str]] = [(sw.at, sw.at, "switch") for sw in scenario.schedule.switches]
    for w in schedule_windows(scenario):
        if w.table == "faults":
            label = f"link {w.kind}: {w.targets[0]}-{w.targets[1]}"
        elif w.table == "actuator_faults":
            label = f"actuator {w.kind}: {w.targets[0]}"
        elif w.table == "crashes":
            label = f"robot down: {w.targets[0]}"
        else:
            label = f"{w.kind.replace('_', ' ')}: {w.targets[0]}"
        out.append((w.start, min(w.end, end), label))
    return out


def scenario_without(scenario: Scenario, tables: Iterable[str], **changes: Any) -> Scenario:
    """The scenario with the top-level ``tables`` removed and the keys ``changes`` set, parsed again (its
    ``text`` the new TOML): the fault-free twin, a calibration's fault-free reference."""
    drop = frozenset(tables)
    doc = {k: v for k, v in scenario.raw.items() if k not in drop}
    doc.update(changes)
    out = parse(doc, scenario.source, scenario.world.robot)
    return dataclasses.replace(out, text=dumps(doc))


def fault_free_twin(scenario: Scenario) -> Scenario:
    """The scenario with every fault table removed: the same robots, graph, switches, noise and seed."""
    return scenario_without(scenario, FAULT_TABLES)


def window_report(scenario: Scenario, t: FloatArray, errors: dict[str, FloatArray],
                  twin_formation: FloatArray | None = None) -> list[dict[str, Any]]:
    """``summary.json``'s ``windows`` (module docstring) for the error series of a trace over times ``t``."""
    dt, tol = scenario.dt, scenario.tolerance
    windows = fault_windows(scenario)
    steps = t.size
    est = errors["estimation_error"]
    out = []
    for pos, w in enumerate(windows):
        a = min(first_step(w["start"], dt), steps)
        b = steps if w["end"] is None else min(first_step(w["end"], dt), steps)
        entry = dict(w)
        entry["peak"] = {name.replace("_error", ""): _nanmax(series[a:max(b, a + 1)])
                         for name, series in errors.items()}
        entry["recovery_s"] = None
        if w["end"] is not None and b < steps:
            below = np.flatnonzero(est[b:] < tol)
            if below.size:
                entry["recovery_s"] = on_grid(float(t[b + below[0]] - w["end"]) if below[0] else 0.0, dt)
        entry["extra_formation_integral"] = None
        if twin_formation is not None and a < steps:
            nxt = next((x["start"] for x in windows[pos + 1:] if x["start"] > w["start"]), None)
            c = steps if nxt is None else min(first_step(nxt, dt), steps)
            extra = errors["formation_error"][a:c] - twin_formation[a:c]
            entry["extra_formation_integral"] = float(np.nansum(extra) * dt)
        out.append(entry)
    return out


def windows_entry(scenario: Scenario, t: FloatArray, errors: dict[str, FloatArray],
                  twin_formation: Callable[[Scenario], FloatArray] | None) -> list[dict[str, Any]]:
    """``summary.json``'s ``windows`` for a trace over times ``t`` ([] without a fault window).

    ``twin_formation(scenario)`` is the formation error at every t_k of the scenario's fault-free twin
    (:func:`fault_free_twin`); the caller hands it in (:func:`formation.sim.simulator.twin_formation`) so that
    writing results needs no simulator here. None: no ``extra_formation_integral``.
    """
    if not fault_windows(scenario):
        return []
    twin = None if twin_formation is None else twin_formation(scenario)[: t.size]
    # Times as faults.jsonl writes them (the fault desk: 12 significant digits): a panel's fault starts at the
    # exact t_k = k dt, 5.1000000000000005, which the log and replay.toml read as 5.1.
    return [{**w, **{key: float(f"{w[key]:.12g}") for key in ("start", "end") if isinstance(w[key], float)}}
            for w in window_report(scenario, t, errors, twin)]


def _nanmax(v: FloatArray) -> float | None:
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else None
