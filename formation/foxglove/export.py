"""Foxglove-decodable channels of a run or sim directory: ``DIR/foxglove.mcap``, and a checker for it.

Floor 5 (the application): a run or sim directory in, an MCAP file out.

The channels' topics, schemas and encoders are in :mod:`formation.foxglove.channels`,
the 3-D scene in :mod:`formation.foxglove.scene`, the checker in
:mod:`formation.foxglove.check` and ``export --png``'s picture in
:mod:`formation.foxglove.preview`; this module writes the file, and every
name of those modules that other code uses is importable from here too.

``DIR/recording.mcap`` (:mod:`bus.recording`) holds the raw Zenoh messages,
msgpack without a schema, which Foxglove cannot decode. :func:`export` derives
from ``DIR/trace.npz``, the scenario (``replay.toml``, else ``scenario.toml``),
``DIR/faults.jsonl`` and ``DIR/status.json`` a separate file whose every
channel has a schema: Foxglove's own protobuf messages (``foxglove.SceneUpdate``,
``foxglove.Log``), written with the ``foxglove-sdk`` package, or JSON with a
JSON schema. :func:`check` reads such a file back with the ``mcap`` package and
decodes every message with its channel's schema.

Channels (``N`` robots, ids 1..N)
---------------------------------
============================  ==========================  ===========================================
topic                         schema (encoding)           content
============================  ==========================  ===========================================
``/world/robots``             ``foxglove.SceneUpdate``    one entity per robot (``robot-<i>``): a body
                              (protobuf)                  of the robot's 12 cm diameter (a cylinder
                                                          standing on the ground in 1-D and 2-D, a
                                                          sphere in 3-D) in the robot's colour at its
                                                          true position, and its id as text ("3 down"
                                                          while the schedule has it crashed; its body
                                                          is then faint). A unicycle's body also has
                                                          a white arrow along its true heading (from
                                                          the run's ``world/truth`` messages in
                                                          ``recording.mcap``; live, from the newest
                                                          one); point robots and sims have none.
``/robots/<i>/estimate``      ``foxglove.SceneUpdate``    robot i's estimate of every robot j: entity
                                                          ``estimate-<j>``, a semi-transparent 8 cm
                                                          sphere in robot j's colour. A robot that is
                                                          down (NaN estimate) gets a deletion of all
                                                          its markers instead.
``/desired``                  ``foxglove.SceneUpdate``    at the first step only, entity
                                                          ``centroid-path``: the whole desired
                                                          centroid path (line strip); every step,
                                                          entity ``centroid``: the desired centroid
                                                          (a white 4 cm sphere), and entity
                                                          ``formation``: each robot's desired place
                                                          (a faint sphere in its colour) with spokes
                                                          from the centroid.
``/links``                    ``foxglove.SceneUpdate``    entity ``links``: every link of the graph in
                                                          force, between the robots' true positions,
                                                          coloured by its state (:data:`LINK_COLOURS`:
                                                          up green, dropped red, lossy yellow, delayed
                                                          blue, a link of a down robot grey); the
                                                          entity's metadata names each link's state.
``/errors``                   ``formation.Errors``        ``{"t", "estimation_error", "centroid_error",
                              (jsonschema)                "formation_error"}`` [s, m]; an undefined
                                                          error (every robot down) is ``null``.
``/faults``                   ``foxglove.Log``            one INFO log per line of ``faults.jsonl`` at
                              (protobuf)                  its step's time (name ``faults``, file
                                                          ``faults.jsonl``, its line number); without
                                                          ``faults.jsonl``, the scenario's own fault
                                                          windows (those :func:`formation.results.recovery.
                                                          figure_windows` shades) at their start and
                                                          end (file ``scenario``).
``/robots/<i>/counters``      ``formation.RobotCounters`` with ``DIR/status.json`` only: robot i's final
                              (jsonschema)                counters, once, at the last step.
``/fdi``                      ``formation.Fdi``           with fault detection on: ``{"t", "observers":
                              (jsonschema)                [{"robot", "z": [N]}], "isolated": [ids],
                                                          "excluded": [ids]}``: every robot's z of every
                                                          robot (Plot ``/fdi.observers[0].z[2]``: robot
                                                          1's z of robot 3; the threshold is z = 1),
                                                          and who is isolated (by anyone) or excluded
                                                          so far. On ``/world/robots`` such a robot gets
                                                          a red ring and "isolated"/"excluded" in its
                                                          label (a robot blocklisted by F + 1 robots,
                                                          ``[resilience]`` blocklist: "blocklisted",
                                                          from ``resilience.jsonl``).
``/fdi/events``               ``foxglove.Log``            one WARNING log per line of ``fdi.jsonl``
                              (protobuf)                  (isolated, excluded, compensating,
                                                          recovered) at its step's time.
============================  ==========================  ===========================================

A channel that carries no message (``/faults`` of a run without faults) is
not in the file. The scenario's text is attached (MCAP attachments
``scenario.toml`` and, for a run, ``replay.toml``, media type
``application/toml``) and a metadata record ``formation`` holds the scenario's
name, N, n, dt, the exported steps and the conventions below.

Conventions
-----------
* Frames: everything is in the one frame ``"world"`` (the scenario's
  coordinates), in metres; there are no transforms. The x and y of a message
  are the first two coordinates, z the third in 3-D scenarios; 1-D scenarios
  have y = 0; n > 3 is drawn as its first three coordinates. Planar scenarios
  (n <= 2) are drawn at z = :data:`PLANAR_Z` (half a body's height) so that
  the bodies stand on the ground plane z = 0.
* Time: every message's ``log_time`` and ``publish_time`` (and every
  timestamp inside it) is the run time ``t_k`` of its step in nanoseconds
  since 0, ``round(t_k * 1e9)``: the file starts at t = 0 (Foxglove shows
  1970-01-01 00:00:00 as t = 0). Recordings' wall clocks are not used, so a sim
  and a run of the same scenario line up.
* Steps: at most :data:`MAX_STEPS` steps are exported: every s-th step,
  s = ceil((K + 1) / MAX_STEPS), and always the last one
  (:func:`exported_steps`). When ``trace.npz`` keeps estimates only every
  few steps (very large sims), an exported step shows the newest estimate kept
  at or before it.
* No NaN or infinity is written: a non-finite position is left out (its
  entity deleted), a non-finite number in JSON becomes ``null``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import LogChannel, SceneUpdateChannel

from bus import wire
from experiment.scenario import Scenario
from formation.faults.log import FaultLogError, read_faults_jsonl
from formation.faults.texts import record_text, switch_text, window_text

# The channels, the scene, the checker and the preview live in modules of their own; their names are
# importable from here too (the CLI, the orchestrator and the tests import this module).
from formation.foxglove.channels import (
    COUNTERS_SCHEMA,
    DESIRED_TOPIC,
    ERRORS_SCHEMA,
    ERRORS_TOPIC,
    FAULTS_TOPIC,
    FDI_EVENTS_TOPIC,
    FDI_SCHEMA,
    FDI_TOPIC,
    FRAME,
    LINKS_TOPIC,
    OUTPUT,
    ROBOTS_TOPIC,
    _json_bytes,
    _ns,
    _stamp,
    errors_json,
    estimate_topic,
    fault_log,
    fdi_flags,
    fdi_json,
    fdi_log,
)
from formation.foxglove.check import _dependency_order, check, iter_messages
from formation.foxglove.preview import FAULT_MARGIN_S, draw_scene, fault_instants
from formation.foxglove.scene import LINK_COLOURS, PLANAR_Z, Scene, desired_positions, link_states, robot_colour
from formation.results.recovery import schedule_windows
from formation.results.replay import RunMessages
from formation.results.rundir import OutDirError, load_dir_scenario, read_fdi_jsonl, read_json, read_resilience_jsonl
from formation.results.trace import Trace

__all__ = [
    "COUNTERS_SCHEMA",
    "DESIRED_TOPIC",
    "ERRORS_SCHEMA",
    "ERRORS_TOPIC",
    "FAULTS_TOPIC",
    "FAULT_MARGIN_S",
    "FDI_EVENTS_TOPIC",
    "FDI_SCHEMA",
    "FDI_TOPIC",
    "FRAME",
    "LINKS_TOPIC",
    "LINK_COLOURS",
    "MAX_STEPS",
    "OUTPUT",
    "PLANAR_Z",
    "ROBOTS_TOPIC",
    "_dependency_order",
    "check",
    "desired_positions",
    "draw_scene",
    "errors_json",
    "estimate_topic",
    "export",
    "exported_steps",
    "fault_instants",
    "fault_log",
    "fdi_flags",
    "fdi_json",
    "fdi_log",
    "iter_messages",
    "link_states",
    "recorded_headings",
    "robot_colour",
    "scenario_fault_events",
]


#: At most this many steps (plus the last one) are exported.
MAX_STEPS = 2000


def exported_steps(n_points: int, max_steps: int | None = None) -> np.ndarray:
    """The steps of a trace of ``n_points`` steps that :func:`export` writes: every s-th, and the last.

    s = ceil(n_points / max_steps) (default :data:`MAX_STEPS`), so at most
    ``max_steps + 1`` steps.
    """
    max_steps = MAX_STEPS if max_steps is None else max_steps
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1; got {max_steps}")
    if n_points < 1:
        return np.zeros(0, dtype=np.int64)
    stride = max(1, math.ceil(n_points / max_steps))
    steps = np.arange(0, n_points, stride, dtype=np.int64)
    if steps[-1] != n_points - 1:
        steps = np.append(steps, n_points - 1)
    return steps


def _faults_from_jsonl(path: Path, scenario: Scenario) -> list[tuple[int, str, int]]:
    """``(time_ns, text, line)`` of every line of ``faults.jsonl`` (:func:`formation.faults.log.read_faults_jsonl`),
    sorted by time."""
    try:
        records = read_faults_jsonl(path, scenario)
    except FaultLogError as exc:
        raise OutDirError(str(exc)) from exc.__cause__
    return sorted(((_ns(t), record_text(rec), lineno) for t, rec, lineno in records), key=lambda e: e[0])


def scenario_fault_events(scenario: Scenario) -> list[tuple[float, str]]:
    """``(t, text)`` of the start and end of every window of the scenario's own schedule.

    The windows are those :func:`formation.results.recovery.figure_windows` shades
    (topology switches, link faults, actuator faults, crashes, robot faults), with their
    details (:func:`formation.faults.texts.window_text`); an end is logged only if it falls within the run.
    """
    end_of_run = scenario.duration
    out: list[tuple[float, str]] = [(sw.at, switch_text(sw.graph.edges)) for sw in scenario.schedule.switches]
    for w in schedule_windows(scenario):
        out.append((w.start, window_text(w.table, w.kind, w.targets, w.params, starts=True)))
        if w.end <= end_of_run:
            out.append((w.end, window_text(w.table, w.kind, w.targets, w.params, starts=False)))
    return sorted(out, key=lambda e: e[0])


# --------------------------------------------------------------------------- export


def recorded_headings(recording: Path, n_steps: int, n_agents: int, dim: int = 2) -> np.ndarray | None:
    """Every robot's true heading per step, (n_steps, N) [rad], from a run's ``world/truth`` messages.

    NaN where a step has no truth; None when there is no recording (a sim: the
    reference simulator has no headings) or it holds no truth at all. Read
    with :class:`formation.results.replay.RunMessages`, the truth only.
    """
    if not recording.is_file():
        return None
    out = np.full((n_steps, n_agents), np.nan)
    found = False
    try:
        for _kind, _, msg in RunMessages(recording, n_agents, dim, kinds=("truth",)):
            if msg is None:
                continue
            k = int(msg["step"])
            theta = wire.truth_arrays(msg)[1]
            if 0 <= k < n_steps and theta.shape == (n_agents,):
                out[k] = theta
                found = True
    except (OSError, ValueError):
        return None
    return out if found else None


def _load(run_dir: Path) -> tuple[Scenario, Trace, dict[str, Any] | None]:
    if not run_dir.is_dir():
        raise OutDirError(f"{run_dir}: not a directory")
    run_info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else None
    scenario = load_dir_scenario(run_dir, run_info)
    if not (run_dir / "trace.npz").is_file():
        has_recording = (run_dir / "recording.mcap").is_file()
        hint = " (`formation plot DIR` rebuilds it from recording.mcap)" if has_recording else ""
        raise OutDirError(f"{run_dir}: no trace.npz{hint}")
    trace = Trace.load(run_dir / "trace.npz")
    if trace.x.ndim != 3 or trace.x.shape[1] != scenario.n_agents:
        raise OutDirError(f"{run_dir}/trace.npz holds {trace.x.shape[1] if trace.x.ndim == 3 else '?'} robots, "
                          f"the scenario {scenario.n_agents}")
    return scenario, trace, run_info


def export(run_dir: Path, out: Path | None = None) -> Path:
    """Write the Foxglove channels of a run or sim directory (module docstring) to ``out``.

    Parameters
    ----------
    run_dir : Path
        A directory written by ``formation sim`` or ``formation run``: it needs
        ``trace.npz`` and ``scenario.toml`` (or ``replay.toml``); ``run.json``,
        ``faults.jsonl`` and ``status.json`` are used when present.
    out : Path, optional
        The MCAP file to write (replaced if it exists); default ``run_dir / "foxglove.mcap"``.

    Returns
    -------
    Path
        ``out``. The file is written next to it first and moved into place
        when complete, so a reader never sees half a file.

    Raises
    ------
    formation.results.rundir.OutDirError
        If ``run_dir`` has no trace or scenario, or a file in it is malformed.
    """
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / OUTPUT
    scenario, trace, _ = _load(run_dir)
    faults_path = run_dir / "faults.jsonl"
    if faults_path.is_file():
        faults = [(ns, text, "faults.jsonl", line) for ns, text, line in _faults_from_jsonl(faults_path, scenario)]
    else:
        faults = [(_ns(t), text, "scenario", 0) for t, text in scenario_fault_events(scenario)]
    status = read_json(run_dir / "status.json") if (run_dir / "status.json").is_file() else None
    fdi_events = read_fdi_jsonl(run_dir / "fdi.jsonl") if scenario.fdi is not None else []
    res = scenario.resilience
    if res is not None and res.blocklist:  # the blocklist's events: a blocklisted robot gets the red ring too
        fdi_events = read_resilience_jsonl(run_dir / "resilience.jsonl")

    tmp = out.with_name(out.name + ".tmp")
    tmp.unlink(missing_ok=True)
    try:
        _write(tmp, run_dir, scenario, trace, faults, status, fdi_events)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def _write(path: Path, run_dir: Path, scenario: Scenario, trace: Trace,
           faults: list[tuple[int, str, str, int]], status: dict[str, Any] | None,
           fdi_events: Sequence[Any] = ()) -> None:
    n = scenario.n_agents
    steps = exported_steps(len(trace.t))
    scene = Scene(scenario, int(trace.x.shape[-1]))
    places = desired_positions(trace)
    xhat_step = np.atleast_1d(np.asarray(trace.xhat_step, dtype=np.int64))[: len(trace.xhat)]
    errors = trace.errors
    headings = (recorded_headings(run_dir / "recording.mcap", len(trace.t), n, scenario.dim)
                if scenario.world.robot == "unicycle" else None)

    ctx = foxglove.Context()  # a context of our own: nothing else logs into this file, nor we elsewhere
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx) as writer:
        robots_ch = SceneUpdateChannel(ROBOTS_TOPIC, context=ctx)
        estimate_ch = [SceneUpdateChannel(estimate_topic(i), context=ctx) for i in range(1, n + 1)]
        desired_ch = SceneUpdateChannel(DESIRED_TOPIC, context=ctx)
        links_ch = SceneUpdateChannel(LINKS_TOPIC, context=ctx)
        errors_ch = foxglove.Channel(ERRORS_TOPIC, schema=ERRORS_SCHEMA, message_encoding="json", context=ctx)
        faults_ch = LogChannel(FAULTS_TOPIC, context=ctx)
        fdi_z = trace.fdi_z if scenario.fdi is not None else None  # None: no fault detection to show
        res = scenario.resilience
        blocklist = res is not None and res.blocklist
        quorum = res.f + 1 if res is not None else 1  # F + 1 robots blocklisted it: at least one honest one
        fdi_ch = (foxglove.Channel(FDI_TOPIC, schema=FDI_SCHEMA, message_encoding="json", context=ctx)
                  if fdi_z is not None else None)
        fdi_events_ch = LogChannel(FDI_EVENTS_TOPIC, context=ctx) if fdi_z is not None and fdi_events else None
        pending_fdi = iter(enumerate(sorted(fdi_events, key=lambda e: e.step), 1))
        next_fdi = next(pending_fdi, None)
        pending = iter(faults)
        next_fault = next(pending, None)

        def log_faults(until_ns: float) -> None:
            nonlocal next_fault
            while next_fault is not None and next_fault[0] <= until_ns:
                ns, text, file, line = next_fault
                faults_ch.log(fault_log(ns, text, file, line), log_time=ns)
                next_fault = next(pending, None)

        def log_fdi(events_ch: LogChannel, until_step: float) -> None:
            nonlocal next_fdi
            while next_fdi is not None and next_fdi[1].step <= until_step:
                line, e = next_fdi
                t_ns = _ns(scenario.time(e.step))
                events_ch.log(fdi_log(t_ns, e.sentence(), line), log_time=t_ns)
                next_fdi = next(pending_fdi, None)

        ns = 0
        for count, k in enumerate(steps):
            k = int(k)
            ns = _ns(trace.t[k])
            stamp = _stamp(ns)
            log_faults(ns)
            state = scenario.schedule.state_at(scenario.time(k))
            flags = fdi_flags(fdi_events, k, quorum) if fdi_z is not None or blocklist else None
            robots_ch.log(scene.robots(trace.x[k], state.down, stamp,
                                       None if headings is None else headings[k], flags), log_time=ns)
            m = int(np.searchsorted(xhat_step, k, side="right")) - 1
            if fdi_ch is not None and fdi_z is not None and flags is not None:  # the three come together
                if fdi_events_ch is not None:
                    log_fdi(fdi_events_ch, k)
                fdi_ch.log(fdi_json(trace.t[k], fdi_z[max(m, 0)],
                                    [j for j, f in flags.items() if f == "isolated"],
                                    [j for j, f in flags.items() if f == "excluded"]), log_time=ns)
            for i in range(n):
                estimate_ch[i].log(scene.estimate(trace.xhat[m, i] if m >= 0 else None, stamp), log_time=ns)
            desired_ch.log(scene.desired(trace.sigma1_d[k], places[k], stamp,
                                         trace.sigma1_d[steps] if count == 0 else None), log_time=ns)
            links_ch.log(scene.links(trace.x[k], state, stamp), log_time=ns)
            errors_ch.log(errors_json(trace.t[k], errors["estimation_error"][k], errors["centroid_error"][k],
                                      errors["formation_error"][k]), log_time=ns)
        log_faults(math.inf)
        if fdi_events_ch is not None:
            log_fdi(fdi_events_ch, math.inf)

        if status is not None:
            for key, robot in sorted(status.items(), key=lambda kv: int(kv[0]) if str(kv[0]).isdigit() else 0):
                if not (str(key).isdigit() and isinstance(robot, dict)):
                    continue
                doc = {"robot": int(key), "last_step": robot.get("last_step"),
                       "neighbours": list(robot.get("neighbours", [])), "counters": robot.get("counters", {}),
                       "latency_us": robot.get("latency_us")}
                ch = foxglove.Channel(f"/robots/{int(key)}/counters", schema=COUNTERS_SCHEMA,
                                      message_encoding="json", context=ctx)
                ch.log(_json_bytes(doc), log_time=ns)

        for name in ("scenario.toml", "replay.toml"):
            src = run_dir / name
            if src.is_file():
                writer.attach(log_time=0, create_time=src.stat().st_mtime_ns, name=name,
                              media_type="application/toml", data=src.read_bytes())
        writer.write_metadata("formation", {
            "scenario": scenario.name, "n_agents": str(n), "dim": str(scenario.dim), "dt": repr(scenario.dt),
            "duration": repr(scenario.duration), "steps_in_trace": str(len(trace.t)),
            "steps_exported": str(len(steps)), "frame": FRAME, "units": "m",
            "time": "log_time = round(t_k * 1e9) ns since t = 0",
            "source": os.fspath(run_dir.resolve()),
        })
