"""What each fault window cost: the peak errors in it, the time to recover after it, the extra formation error.

Floor 5 (the application): pure numpy on a trace's error series and the
scenario's fault tables. ``summary.json`` gets one entry per window of the
schedule (``"windows"``, README "Outputs"): link faults, crashes (the robot
down), actuator faults and robot faults (sensors, lies), in the order of their starts.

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
from collections.abc import Callable
from typing import Any

import numpy as np

from agents.tasks import FloatArray
from experiment.scenario import FAULT_TABLES, Scenario, dumps, parse
from formation.results.metrics import on_grid
from topology.schedule import first_step

__all__ = ["fault_free_twin", "fault_windows", "window_report", "windows_entry"]


def fault_windows(scenario: Scenario) -> list[dict[str, Any]]:
    """Every fault window of the schedule, ``{"table", "kind", "targets", "start", "end"}`` (end None: to the end),
    sorted by start."""
    out: list[dict[str, Any]] = []
    for f in scenario.schedule.faults:
        out.append({"table": "faults", "kind": f.kind, "targets": list(f.link), "start": f.start, "end": f.end})
    for c in scenario.schedule.crashes:
        out.append({"table": "crashes", "kind": "crash", "targets": [c.agent], "start": c.at, "end": c.restart})
    for a in scenario.actuator_faults:
        out.append({"table": "actuator_faults", "kind": a.kind, "targets": [a.agent], "start": a.start,
                    "end": a.end})
    for r in scenario.robot_faults:
        out.append({"table": "robot_faults", "kind": r.kind, "targets": [r.agent], "start": r.start, "end": r.end})
    for w in out:
        if not math.isfinite(w["end"]) or w["end"] >= scenario.duration:
            w["end"] = None
    return sorted(out, key=lambda w: (w["start"], w["table"]))


def fault_free_twin(scenario: Scenario) -> Scenario:
    """The scenario with every fault table removed: the same robots, graph, switches, noise and seed."""
    doc = {k: v for k, v in scenario.raw.items() if k not in FAULT_TABLES}
    twin = parse(doc, scenario.source, scenario.world.robot)
    return dataclasses.replace(twin, text=dumps(doc))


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
