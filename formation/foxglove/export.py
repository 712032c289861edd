"""Foxglove-decodable channels of a run or sim directory: ``DIR/foxglove.mcap``, and a checker for it.

Floor 5 (the application): a run or sim directory in, an MCAP file out.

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
                                                          windows (those :func:`formation.results.rundir.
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
                                                          label.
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

import colorsys
import json
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import LogChannel, SceneUpdateChannel
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message
from mcap.reader import make_reader

from bus import wire
from bus.recording import read_recording
from experiment.scenario import Scenario
from formation.results.metrics import desired_positions as metrics_desired_positions
from formation.results.rundir import OutDirError, figure_windows, load_dir_scenario, read_fdi_jsonl, read_json
from formation.results.trace import Trace
from topology.schedule import LinkState
from world.motion import ROBOT_RADIUS_M

__all__ = [
    "COUNTERS_SCHEMA",
    "ERRORS_SCHEMA",
    "FRAME",
    "LINK_COLOURS",
    "MAX_STEPS",
    "OUTPUT",
    "ROBOTS_TOPIC",
    "DESIRED_TOPIC",
    "ERRORS_TOPIC",
    "FAULTS_TOPIC",
    "LINKS_TOPIC",
    "check",
    "desired_positions",
    "draw_scene",
    "estimate_topic",
    "export",
    "exported_steps",
    "iter_messages",
    "link_states",
    "robot_colour",
    "scenario_fault_events",
]

#: The file :func:`export` writes into the run directory by default.
OUTPUT = "foxglove.mcap"
#: The one frame of every entity.
FRAME = "world"
#: The topic of the robots' bodies.
ROBOTS_TOPIC = "/world/robots"
#: The topics of the desired centroid and formation, the links, the error norms and the faults.
DESIRED_TOPIC = "/desired"
LINKS_TOPIC = "/links"
ERRORS_TOPIC = "/errors"
FAULTS_TOPIC = "/faults"
FDI_TOPIC = "/fdi"
FDI_EVENTS_TOPIC = "/fdi/events"
#: The ring drawn around an isolated or excluded robot's body (r, g, b, a).
FLAG_COLOUR = (0.95, 0.1, 0.1, 0.45)
FLAG_RING_SCALE = 1.8
#: At most this many steps (plus the last one) are exported.
MAX_STEPS = 2000
#: ``export --png`` of a run with faults: its instants this long before the first fault and after it [s].
FAULT_MARGIN_S = 0.5
ROBOT_DIAMETER_M = 2 * ROBOT_RADIUS_M  # 0.12 m
BODY_HEIGHT_M = 0.06
#: z of everything drawn for a planar (n <= 2) scenario [m]: bodies stand on z = 0.
PLANAR_Z = BODY_HEIGHT_M / 2
ESTIMATE_DIAMETER_M = 0.08
TEXT_HEIGHT_M = 0.12  # the id label floats this far above a body's centre
HEADING_SHAFT_M = 0.07  # a unicycle's heading arrow, from its centre (with a 3 cm head: 10 cm long)

#: ``/links`` colours (r, g, b, a) by link state (:func:`link_states`).
LINK_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "up": (0.2, 0.8, 0.2, 1.0),
    "dropped": (0.9, 0.1, 0.1, 1.0),
    "lossy": (1.0, 0.85, 0.0, 1.0),
    "delayed": (0.2, 0.45, 1.0, 1.0),
    "down": (0.55, 0.55, 0.55, 1.0),
}
LINK_PIXELS = 3.0
PATH_PIXELS = 2.0
SPOKE_PIXELS = 1.0

# matplotlib's tab10, so the picture and Foxglove agree with formation/results/figures.py's colours.
_TAB10 = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
          "#bcbd22", "#17becf")

_NUMBER_OR_NULL = {"type": ["number", "null"]}
#: JSON schema of ``/errors``.
ERRORS_SCHEMA: dict[str, Any] = {
    "title": "formation.Errors",
    "description": "The three error norms of step k (README, summary.json) [m]; null when undefined.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "t_k [s]"},
        "estimation_error": _NUMBER_OR_NULL,
        "centroid_error": _NUMBER_OR_NULL,
        "formation_error": _NUMBER_OR_NULL,
    },
    "required": ["t", "estimation_error", "centroid_error", "formation_error"],
}
_COUNT = {"type": "integer", "minimum": 0}
#: JSON schema of ``/robots/<i>/counters``.
COUNTERS_SCHEMA: dict[str, Any] = {
    "title": "formation.RobotCounters",
    "description": "A robot's final status from status.json: its counters of neighbour messages.",
    "type": "object",
    "properties": {
        "robot": {"type": "integer"},
        "last_step": {"type": ["integer", "null"]},
        "neighbours": {"type": "array", "items": {"type": "integer"}},
        "counters": {
            "type": "object",
            "properties": {
                "received": _COUNT, "stale": _COUNT, "missing": _COUNT, "lost": _COUNT,
                "deadline_missed": _COUNT, "queried": _COUNT, "down": _COUNT,
                "rejected": {"type": "object", "additionalProperties": _COUNT},
            },
            "required": ["received", "rejected", "stale", "missing"],
        },
        "latency_us": {"type": ["object", "null"],
                       "properties": {"p50": _NUMBER_OR_NULL, "p99": _NUMBER_OR_NULL}},
    },
    "required": ["robot", "last_step", "counters"],
}

#: JSON schema of ``/fdi``.
FDI_SCHEMA: dict[str, Any] = {
    "title": "formation.Fdi",
    "description": "Fault detection at step k: every robot's z (filtered residual / threshold) of every robot; "
                   "a robot stands out when its z > 1 and dominates the others'.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "t_k [s]"},
        "observers": {"type": "array", "items": {
            "type": "object",
            "properties": {"robot": {"type": "integer"}, "z": {"type": "array", "items": _NUMBER_OR_NULL}},
            "required": ["robot", "z"]}},
        "isolated": {"type": "array", "items": {"type": "integer"}},
        "excluded": {"type": "array", "items": {"type": "integer"}},
    },
    "required": ["t", "observers", "isolated", "excluded"],
}

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


# --------------------------------------------------------------------------- helpers


def robot_colour(i: int, n_agents: int) -> tuple[float, float, float]:
    """Robot ``i``'s colour (1-based), (r, g, b) in [0, 1]: tab10 up to 10 robots, evenly spaced hues beyond."""
    if n_agents <= len(_TAB10):
        h = _TAB10[(i - 1) % len(_TAB10)]
        return (int(h[1:3], 16) / 255, int(h[3:5], 16) / 255, int(h[5:7], 16) / 255)
    return colorsys.hsv_to_rgb((i - 1) / n_agents, 0.75, 0.95)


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


def link_states(state: LinkState) -> dict[tuple[int, int], str]:
    """The state of every link of the graph in force, as ``/links`` colours it.

    Keys are ``(a, b)`` with ``a < b`` (a directed graph's two directions are
    one line); values are, first match wins: ``"down"`` (a robot of the link
    is down), ``"dropped"``, ``"lossy"`` (loss p > 0), ``"delayed"``, ``"up"``.
    """
    out: dict[tuple[int, int], str] = {}
    for e in state.graph.edges:
        a, b = (int(e[0]), int(e[1])) if e[0] < e[1] else (int(e[1]), int(e[0]))
        if a in state.down or b in state.down:
            what = "down"
        elif (a, b) in state.dropped:
            what = "dropped"
        elif state.loss_p(a, b) > 0:
            what = "lossy"
        elif max(state.delay(a, b), state.delay(b, a)) > 0:
            what = "delayed"
        else:
            what = "up"
        out[(a, b)] = what
    return out


def estimate_topic(i: int) -> str:
    """The topic of robot ``i``'s estimate of everyone (1-based): ``/robots/<i>/estimate``."""
    return f"/robots/{int(i)}/estimate"


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _xyz(p: np.ndarray, lift: float) -> np.ndarray:
    """(..., n) positions as (..., 3) scene points (module docstring, Frames)."""
    out = np.zeros((*p.shape[:-1], 3))
    d = min(p.shape[-1], 3)
    out[..., :d] = p[..., :d]
    out[..., 2] += lift
    return out


def _vec(p: np.ndarray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _point(p: np.ndarray) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p: np.ndarray) -> Pose:
    return Pose(position=_vec(p), orientation=_IDENTITY)


def _pose_at(x: float, y: float, z: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def _color(rgb: Sequence[float], a: float) -> Color:
    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _finite_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, dict):
        return {str(k): _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    return value


def _json_bytes(doc: dict[str, Any]) -> bytes:
    return json.dumps(_finite_json(doc), allow_nan=False, separators=(",", ":")).encode()


def desired_positions(trace: Trace) -> np.ndarray:
    """(K+1, N, n): the desired place of every robot, sigma1_d plus the mean-free offsets of sigma2_d."""
    return metrics_desired_positions(trace.sigma1_d, trace.sigma2_d, trace.team)


def errors_json(t: float, estimation: float, centroid: float, formation: float) -> bytes:
    """One ``/errors`` message (:data:`ERRORS_SCHEMA`); a non-finite error becomes null."""
    return _json_bytes({"t": float(t), "estimation_error": float(estimation), "centroid_error": float(centroid),
                        "formation_error": float(formation)})


def fault_log(ns: int, text: str, file: str, line: int) -> Log:
    """One ``/faults`` message: an INFO log named ``faults`` at ``ns`` [ns]."""
    return Log(timestamp=_stamp(ns), level=LogLevel.Info, message=text, name="faults", file=file, line=line)


def fdi_json(t: float, z: np.ndarray, isolated: Iterable[int], excluded: Iterable[int]) -> bytes:
    """One ``/fdi`` message (:data:`FDI_SCHEMA`) from z (N, N): ``[i, j]`` robot i+1's z of robot j+1."""
    rows = np.asarray(z, dtype=np.float64).tolist()
    return _json_bytes({"t": float(t), "observers": [{"robot": i + 1, "z": row} for i, row in enumerate(rows)],
                        "isolated": sorted(isolated), "excluded": sorted(excluded)})


def fdi_event_text(e: Any) -> str:
    """An FDI event as one sentence (``/fdi/events``, the live view)."""
    what = {"isolated": f"robot {e.observer} isolates robot {e.target}",
            "excluded": f"robot {e.observer} excludes robot {e.target} from the team",
            "compensating": f"robot {e.observer} compensates its own fault",
            "recovered": f"robot {e.observer}: robot {e.target} recovered"}.get(e.event, f"{e.event} {e.target}")
    return f"{what} (z = {e.z:.2f}, filtered residual {e.residual:.4f} m/s, step {e.step})"


def fdi_log(ns: int, text: str, line: int) -> Log:
    """One ``/fdi/events`` message: a WARNING log named ``fdi`` at ``ns`` [ns]."""
    return Log(timestamp=_stamp(ns), level=LogLevel.Warning, message=text, name="fdi", file="fdi.jsonl", line=line)


def fdi_flags(events: Iterable[Any], step: int) -> dict[int, str]:
    """``{robot: "isolated" | "excluded"}`` for the robots someone isolated or excluded at or before ``step``."""
    flags: dict[int, str] = {}
    for e in events:
        if e.step <= step:
            if e.event == "excluded":
                flags[e.target] = "excluded"
            elif e.event == "isolated":
                flags.setdefault(e.target, "isolated")
            elif e.event == "recovered" and flags.get(e.target) == "isolated":
                del flags[e.target]
    return flags


# --------------------------------------------------------------------------- faults as logs


def _fault_text(rec: dict[str, Any]) -> str:
    """A ``faults.jsonl`` line as one sentence."""
    table, event, kind = rec.get("table"), rec.get("event"), rec.get("kind")
    targets, params = rec.get("targets") or [], rec.get("params") or {}
    extra = "".join(f" {k}={v}" for k, v in params.items() if not (table == "crashes" and k == "warm"))
    if table == "faults":
        what = f"link {list(targets)}: {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "crashes":
        robot = targets[0] if targets else "?"
        if event == "apply":
            what = f"robot {robot}: crash"
        else:
            what = f"robot {robot}: restart ({'warm' if params.get('warm', True) else 'cold'})"
    elif table == "actuator_faults":
        robot = targets[0] if targets else "?"
        what = f"robot {robot}: actuator {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "robot_faults":
        robot = targets[0] if targets else "?"
        what = f"robot {robot}: {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "network":
        done = "applied" if event == "apply" else "ended"
        what = f"network: {kind} {list(targets)}{extra} ({done} in the containers)"
    else:
        what = f"{event} {kind} {targets}{extra}"
    where = [f"source {rec['source']}" if "source" in rec else None,
             f"fault #{rec['id']}" if "id" in rec else None,
             f"step {rec['step']}" if "step" in rec else None]
    return what + " (" + ", ".join(w for w in where if w) + ")"


def _faults_from_jsonl(path: Path, scenario: Scenario) -> list[tuple[int, str, int]]:
    """``(time_ns, text, line)`` of every line of ``faults.jsonl``; a cut last line (a killed run) is skipped."""
    text = path.read_text()
    lines = text.splitlines()
    out = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
            if isinstance(rec.get("step"), int) and not isinstance(rec.get("step"), bool):
                t = scenario.time(rec["step"])
            else:
                t = float(rec["t"])
            if not math.isfinite(t) or t < 0:
                raise ValueError(f"bad time {t!r}")
        except (ValueError, KeyError, TypeError) as exc:
            if lineno == len(lines) and not text.endswith("\n"):
                break  # the writer was killed inside its last line
            raise OutDirError(f"{path}:{lineno}: not a fault record: {exc}") from exc
        out.append((_ns(t), _fault_text(rec), lineno))
    return sorted(out, key=lambda e: e[0])


def _params(kind: str, p: float | None = None, steps: int | None = None) -> str:
    if kind == "loss":
        return f" p={p:g}"
    if kind == "delay":
        return f" steps={steps}"
    return ""


def scenario_fault_events(scenario: Scenario) -> list[tuple[float, str]]:
    """``(t, text)`` of the start and end of every window of the scenario's own schedule.

    The windows are those :func:`formation.results.rundir.figure_windows` shades
    (topology switches, link faults, actuator faults, crashes), with their
    details; an end is logged only if it falls within the run.
    """
    end_of_run = scenario.duration
    out: list[tuple[float, str]] = []
    for sw in scenario.schedule.switches:
        edges = [list(e) for e in sw.graph.edges]
        shown = str(edges) if len(edges) <= 12 else f"{len(edges)} links"
        out.append((sw.at, f"topology switch: {shown}"))
    for f in scenario.schedule.faults:
        what = f"link {list(f.link)}: {f.kind}{_params(f.kind, f.p, f.steps)}"
        out.append((f.start, f"{what} starts"))
        if f.end <= end_of_run:
            out.append((f.end, f"{what} ends"))
    for a in scenario.actuator_faults:
        bias = f" bias={[float(v) for v in a.bias]}" if a.kind == "bias" else ""
        out.append((a.start, f"robot {a.agent}: actuator {a.kind}{bias} starts"))
        if a.end <= end_of_run:
            out.append((a.end, f"robot {a.agent}: actuator {a.kind}{bias} ends"))
    for c in scenario.schedule.crashes:
        out.append((c.at, f"robot {c.agent}: crash"))
        if c.restart <= end_of_run:
            out.append((c.restart, f"robot {c.agent}: restart ({'warm' if c.warm else 'cold'})"))
    for r in scenario.robot_faults:
        what = f"robot {r.agent}: {r.kind}" + (f" std={r.std:g}" if r.kind == "noise_burst" else
                                               f" {[float(v) for v in r.vector]}")
        out.append((r.start, f"{what} starts"))
        if r.end <= end_of_run:
            out.append((r.end, f"{what} ends"))
    return sorted(out, key=lambda e: e[0])


# --------------------------------------------------------------------------- export


class _Scene:
    """Builds the SceneUpdates of one team (positions in, foxglove messages out): the export's and the live view's.

    Built for speed (the live view calls it rate_hz times a second): finiteness is checked once per
    message with numpy, coordinates are converted to floats once (``tolist``), and what does not
    change between messages (sizes, colours, ids, metadata) is made once here.
    """

    def __init__(self, scenario: Scenario, dim: int) -> None:
        self.n = scenario.n_agents
        self.dim = int(dim)
        self.lift = PLANAR_Z if self.dim <= 2 else 0.0
        self.rgb = [robot_colour(i, self.n) for i in range(1, self.n + 1)]
        self.body_colour = [_color(c, 0.9) for c in self.rgb]
        self.faint_body_colour = [_color(c, 0.3) for c in self.rgb]
        self.estimate_colour = [_color(c, 0.55) for c in self.rgb]
        self.desired_colour = [_color(c, 0.2) for c in self.rgb]
        self.text_colour = _color((1.0, 1.0, 1.0), 1.0)
        self.link_colour = {k: _color(v[:3], v[3]) for k, v in LINK_COLOURS.items()}
        d, e = ROBOT_DIAMETER_M, ESTIMATE_DIAMETER_M
        self._body_size = Vector3(x=d, y=d, z=d) if self.dim >= 3 else Vector3(x=d, y=d, z=BODY_HEIGHT_M)
        self._place_size = Vector3(x=d, y=d, z=d)
        self._estimate_size = Vector3(x=e, y=e, z=e)
        self._robot_ids = [f"robot-{i}" for i in range(1, self.n + 1)]
        self._estimate_ids = [f"estimate-{j}" for j in range(1, self.n + 1)]
        self._robot_meta = [KeyValuePair(key="robot", value=str(i)) for i in range(1, self.n + 1)]
        self._estimate_meta = [KeyValuePair(key="of_robot", value=str(j)) for j in range(1, self.n + 1)]
        self._down_meta = {True: KeyValuePair(key="down", value="true"), False: KeyValuePair(key="down", value="false")}
        self._origin = _pose(np.zeros(3))
        self._ring_size = Vector3(x=FLAG_RING_SCALE * d, y=FLAG_RING_SCALE * d, z=0.1 * BODY_HEIGHT_M)
        self._flag_colour = _color(FLAG_COLOUR[:3], FLAG_COLOUR[3])

    def points(self, p: np.ndarray) -> np.ndarray:
        return _xyz(np.asarray(p, dtype=np.float64), self.lift)

    def _rows(self, p: np.ndarray) -> tuple[list[list[float]], list[bool]]:
        """The scene points of (N, n) positions as float triples, and which are finite."""
        pts = self.points(p)
        return pts.tolist(), np.isfinite(pts).all(axis=1).tolist()

    def robots(self, x: np.ndarray, down: frozenset[int], stamp: Timestamp,
               theta: np.ndarray | None = None, flags: dict[int, str] | None = None) -> SceneUpdate:
        """The bodies at ``x`` (N, n); with ``theta`` (N,) headings [rad] (unicycles), each gets an arrow;
        a robot in ``flags`` (fault detection: "isolated" or "excluded") gets a red ring and its label says so."""
        rows, ok = self._rows(x)
        heads = None if theta is None or self.dim != 2 else np.asarray(theta, dtype=np.float64).tolist()
        entities, deletions = [], []
        for i in range(1, self.n + 1):
            eid = self._robot_ids[i - 1]
            if not ok[i - 1]:
                deletions.append(SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.MatchingId,
                                                     id=eid))
                continue
            px, py, pz = rows[i - 1]
            is_down = i in down
            flag = flags.get(i) if flags else None
            text = f"{i} down" if is_down else str(i)
            if flag is not None:
                text += f" {flag}"
            label = TextPrimitive(pose=_pose_at(px, py, pz + TEXT_HEIGHT_M), billboard=True,
                                  font_size=14.0, scale_invariant=True, color=self.text_colour, text=text)
            colour = self.faint_body_colour[i - 1] if is_down else self.body_colour[i - 1]
            pose = _pose_at(px, py, pz)
            if self.dim >= 3:
                body = {"spheres": [SpherePrimitive(pose=pose, size=self._body_size, color=colour)]}
            else:
                body = {"cylinders": [CylinderPrimitive(pose=pose, size=self._body_size, bottom_scale=1.0,
                                                        top_scale=1.0, color=colour)]}
            if flag is not None:
                ring = CylinderPrimitive(pose=_pose_at(px, py, pz - 0.45 * BODY_HEIGHT_M), size=self._ring_size,
                                         bottom_scale=1.0, top_scale=1.0, color=self._flag_colour)
                body.setdefault("cylinders", []).append(ring)
            if heads is not None and math.isfinite(heads[i - 1]):
                h = 0.5 * heads[i - 1]  # the heading as a rotation about z: the arrow's +x points along it
                body["arrows"] = [ArrowPrimitive(
                    pose=Pose(position=Vector3(x=px, y=py, z=pz + 0.5 * BODY_HEIGHT_M),
                              orientation=Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h))),
                    shaft_length=HEADING_SHAFT_M, shaft_diameter=0.012, head_length=0.03, head_diameter=0.03,
                    color=self.text_colour)]
            entities.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id=eid, texts=[label],
                                        metadata=[self._robot_meta[i - 1], self._down_meta[is_down]], **body))
        return SceneUpdate(deletions=deletions, entities=entities)

    def estimate(self, xhat_i: np.ndarray | None, stamp: Timestamp) -> SceneUpdate:
        """One robot's estimate of everyone (N, n); None or all NaN: delete every marker."""
        if xhat_i is None or not np.any(np.isfinite(xhat_i)):
            return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)])
        rows, ok = self._rows(xhat_i)
        entities, deletions = [], []
        for j in range(self.n):
            eid = self._estimate_ids[j]
            if not ok[j]:
                deletions.append(SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.MatchingId,
                                                     id=eid))
                continue
            px, py, pz = rows[j]
            sphere = SpherePrimitive(pose=_pose_at(px, py, pz), size=self._estimate_size,
                                     color=self.estimate_colour[j])
            entities.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id=eid, spheres=[sphere],
                                        metadata=[self._estimate_meta[j]]))
        return SceneUpdate(deletions=deletions, entities=entities)

    def path(self, sigma1: np.ndarray, stamp: Timestamp) -> SceneEntity:
        pts = self.points(sigma1)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=self._origin,
                             thickness=PATH_PIXELS, scale_invariant=True,
                             points=[Point3(x=px, y=py, z=pz) for px, py, pz in pts.tolist()],
                             color=_color((1.0, 1.0, 1.0), 0.6))
        return SceneEntity(timestamp=stamp, frame_id=FRAME, id="centroid-path", lines=[line])

    def formation(self, sigma1: np.ndarray, places: np.ndarray, stamp: Timestamp) -> list[SceneEntity]:
        """Entities ``centroid`` (the desired centroid now) and ``formation`` (desired places, spokes)."""
        c = self.points(sigma1)
        rows, ok = self._rows(places)
        out = []
        centre_ok = bool(np.all(np.isfinite(c)))
        if centre_ok:
            dot = SpherePrimitive(pose=_pose(c), size=Vector3(x=0.04, y=0.04, z=0.04),
                                  color=_color((1.0, 1.0, 1.0), 0.9))
            out.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id="centroid", spheres=[dot]))
        centre = _point(c) if centre_ok else None
        spheres, spokes = [], []
        for i in range(self.n):
            if not ok[i]:
                continue
            px, py, pz = rows[i]
            spheres.append(SpherePrimitive(pose=_pose_at(px, py, pz), size=self._place_size,
                                           color=self.desired_colour[i]))
            if centre is not None:
                spokes += [centre, Point3(x=px, y=py, z=pz)]
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._origin,
                               thickness=SPOKE_PIXELS, scale_invariant=True, points=spokes,
                               color=_color((1.0, 1.0, 1.0), 0.5))] if spokes else []
        out.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id="formation", spheres=spheres, lines=lines))
        return out

    def desired(self, sigma1: np.ndarray, places: np.ndarray, stamp: Timestamp,
                path: np.ndarray | None = None) -> SceneUpdate:
        """A ``/desired`` message; with ``path`` (the centroid path's points, (S, n)), entity ``centroid-path`` too."""
        entities = self.formation(sigma1, places, stamp)
        if path is not None:
            entities.insert(0, self.path(path, stamp))
        return SceneUpdate(entities=entities)

    def links(self, x: np.ndarray, state: LinkState, stamp: Timestamp) -> SceneUpdate:
        rows, ok = self._rows(x)
        points = [Point3(x=px, y=py, z=pz) for px, py, pz in rows]
        by_state: dict[str, list[Point3]] = {}
        meta = []
        for (a, b), what in sorted(link_states(state).items()):
            meta.append(KeyValuePair(key=f"{a}-{b}", value=what))
            if ok[a - 1] and ok[b - 1]:
                by_state.setdefault(what, []).extend([points[a - 1], points[b - 1]])
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._origin,
                               thickness=LINK_PIXELS, scale_invariant=True, points=pts_,
                               color=self.link_colour[what])
                 for what, pts_ in by_state.items()]
        return SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id=FRAME, id="links", lines=lines,
                                                 metadata=meta)])


def recorded_headings(recording: Path, n_steps: int, n_agents: int) -> np.ndarray | None:
    """Every robot's true heading per step, (n_steps, N) [rad], from a run's ``world/truth`` messages.

    NaN where a step has no truth; None when there is no recording (a sim: the
    reference simulator has no headings) or it holds no truth at all.
    """
    if not recording.is_file():
        return None
    out = np.full((n_steps, n_agents), np.nan)
    found = False
    try:
        for m in read_recording(recording):
            if not m.key.endswith("/world/truth"):
                continue
            try:
                msg = wire.decode(m.payload, kind="truth", n_agents=n_agents)
            except wire.MessageError:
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
    scene = _Scene(scenario, int(trace.x.shape[-1]))
    places = desired_positions(trace)
    xhat_step = np.atleast_1d(np.asarray(trace.xhat_step, dtype=np.int64))[: len(trace.xhat)]
    errors = trace.errors
    headings = recorded_headings(run_dir / "recording.mcap", len(trace.t), n) if scenario.world.robot == "unicycle" \
        else None

    ctx = foxglove.Context()  # a context of our own: nothing else logs into this file, nor we elsewhere
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx) as writer:
        robots_ch = SceneUpdateChannel(ROBOTS_TOPIC, context=ctx)
        estimate_ch = [SceneUpdateChannel(estimate_topic(i), context=ctx) for i in range(1, n + 1)]
        desired_ch = SceneUpdateChannel(DESIRED_TOPIC, context=ctx)
        links_ch = SceneUpdateChannel(LINKS_TOPIC, context=ctx)
        errors_ch = foxglove.Channel(ERRORS_TOPIC, schema=ERRORS_SCHEMA, message_encoding="json", context=ctx)
        faults_ch = LogChannel(FAULTS_TOPIC, context=ctx)
        fdi_on = trace.fdi_z is not None and scenario.fdi is not None
        fdi_ch = (foxglove.Channel(FDI_TOPIC, schema=FDI_SCHEMA, message_encoding="json", context=ctx)
                  if fdi_on else None)
        fdi_events_ch = LogChannel(FDI_EVENTS_TOPIC, context=ctx) if fdi_on and fdi_events else None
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

        def log_fdi(until_step: float) -> None:
            nonlocal next_fdi
            while next_fdi is not None and next_fdi[1].step <= until_step:
                line, e = next_fdi
                t_ns = _ns(scenario.time(e.step))
                fdi_events_ch.log(fdi_log(t_ns, fdi_event_text(e), line), log_time=t_ns)
                next_fdi = next(pending_fdi, None)

        ns = 0
        for count, k in enumerate(steps):
            k = int(k)
            ns = _ns(trace.t[k])
            stamp = _stamp(ns)
            log_faults(ns)
            state = scenario.schedule.state_at(scenario.time(k))
            flags = fdi_flags(fdi_events, k) if fdi_on else None
            robots_ch.log(scene.robots(trace.x[k], state.down, stamp,
                                       None if headings is None else headings[k], flags), log_time=ns)
            m = int(np.searchsorted(xhat_step, k, side="right")) - 1
            if fdi_ch is not None:
                if fdi_events_ch is not None:
                    log_fdi(k)
                fdi_ch.log(fdi_json(trace.t[k], trace.fdi_z[max(m, 0)],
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
            log_fdi(math.inf)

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


# --------------------------------------------------------------------------- reading back


class _ProtobufDecoder:
    def __init__(self, topic: str, schema: Any) -> None:
        try:
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in _dependency_order(fds.file):
                pool.Add(fd)
            self.cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        except (DecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{topic}: schema {schema.name!r} is not a usable protobuf FileDescriptorSet: {exc}"
                             ) from exc
        self.topic = topic

    def __call__(self, data: bytes) -> Message:
        try:
            msg = self.cls.FromString(data)
        except DecodeError as exc:
            raise ValueError(f"{self.topic}: a message does not decode as {self.cls.DESCRIPTOR.full_name}: {exc}"
                             ) from exc
        bad = _non_finite(msg)
        if bad is not None:
            raise ValueError(f"{self.topic}: a message carries a non-finite number in {bad}")
        return msg


def _dependency_order(files: Iterable[descriptor_pb2.FileDescriptorProto]) -> list[descriptor_pb2.FileDescriptorProto]:
    by_name = {f.name: f for f in files}
    done: dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def visit(name: str) -> None:
        if name in done or name not in by_name:
            return
        for dep in by_name[name].dependency:
            visit(dep)
        done[name] = by_name[name]

    for name in by_name:
        visit(name)
    return list(done.values())


def _repeated(field: FieldDescriptor) -> bool:
    flag = getattr(field, "is_repeated", None)
    if flag is not None:
        return bool(flag)
    return field.label == FieldDescriptor.LABEL_REPEATED  # protobuf < 5.29


def _non_finite(msg: Message, where: str = "") -> str | None:
    """The path of the first NaN or infinite float in ``msg``, or None."""
    for field, value in msg.ListFields():
        name = f"{where}.{field.name}" if where else field.name
        values = value if _repeated(field) else [value]
        if field.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            for v in values:
                if not math.isfinite(v):
                    return name
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            if hasattr(values, "values") and not isinstance(values, list):
                values = list(values.values())  # a map field
            for v in values:
                if isinstance(v, Message) and (bad := _non_finite(v, name)) is not None:
                    return bad
    return None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,), "array": (list,), "string": (str,), "boolean": (bool,), "null": (type(None),),
    "number": (int, float), "integer": (int,),
}


def _json_check(value: Any, schema: dict[str, Any], where: str) -> None:
    """A light JSON-schema check: ``type``, ``required``, ``properties``, ``items``, ``additionalProperties``."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else list(kinds)
        ok = any(isinstance(value, _JSON_TYPES.get(k, object)) and not (k in ("number", "integer")
                                                                          and isinstance(value, bool))
                 for k in kinds)
        if not ok:
            raise ValueError(f"{where}: expected {' or '.join(kinds)}, got {json.dumps(value)[:60]}")
    if isinstance(value, dict):
        missing = [k for k in schema.get("required", []) if k not in value]
        if missing:
            raise ValueError(f"{where}: required {', '.join(missing)} missing")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        for k, v in value.items():
            sub = props.get(k, extra if isinstance(extra, dict) else None)
            if sub is not None:
                _json_check(v, sub, f"{where}.{k}")
    elif isinstance(value, list) and isinstance(schema.get("items"), dict):
        for idx, v in enumerate(value):
            _json_check(v, schema["items"], f"{where}[{idx}]")


class _JsonDecoder:
    def __init__(self, topic: str, schema: Any) -> None:
        try:
            self.schema = json.loads(schema.data) if schema.data else {}
        except ValueError as exc:
            raise ValueError(f"{topic}: schema {schema.name!r} is not JSON: {exc}") from exc
        if not isinstance(self.schema, dict) or not self.schema:
            raise ValueError(f"{topic}: schema {schema.name!r} is an empty or non-object JSON schema")
        self.topic = topic

    def __call__(self, data: bytes) -> Any:
        try:
            doc = json.loads(data, parse_constant=_reject_constant)
        except ValueError as exc:
            raise ValueError(f"{self.topic}: a message is not JSON (NaN and Infinity are not): {exc}") from exc
        _json_check(doc, self.schema, self.topic)
        return doc


def _decoder(topic: str, message_encoding: str, schema: Any) -> _ProtobufDecoder | _JsonDecoder:
    if schema is None:
        raise ValueError(f"{topic}: channel has no schema (Foxglove cannot decode it)")
    if schema.encoding == "protobuf" and message_encoding == "protobuf":
        return _ProtobufDecoder(topic, schema)
    if schema.encoding == "jsonschema" and message_encoding == "json":
        return _JsonDecoder(topic, schema)
    raise ValueError(f"{topic}: unknown schema encoding {schema.encoding!r} with message encoding "
                     f"{message_encoding!r} (expected protobuf or jsonschema + json)")


def iter_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, int, Any]]:
    """Every message of a Foxglove MCAP file in file order, decoded: ``(topic, log_time_ns, message)``.

    A protobuf message is an instance of the class its schema's
    FileDescriptorSet describes (``msg.entities[0].spheres[0].pose.position.x``),
    a JSON message a dict. Raises ValueError as :func:`check` does.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: no summary section (not a complete MCAP file)")
        decoders: dict[int, _ProtobufDecoder | _JsonDecoder] = {}
        for cid, ch in summary.channels.items():
            decoders[cid] = _decoder(ch.topic, ch.message_encoding, summary.schemas.get(ch.schema_id)
                                     if ch.schema_id else None)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            decode = decoders.get(channel.id)
            if decode is None:
                raise ValueError(f"{channel.topic}: channel missing from the summary")
            yield channel.topic, message.log_time, decode(message.data)


def check(path: str | os.PathLike[str]) -> dict[str, int]:
    """Verify that Foxglove can decode every message of an MCAP file, and count them per topic.

    Every channel must have a schema of a known encoding: ``protobuf`` (its
    data a FileDescriptorSet naming the schema's message) with protobuf
    messages, or ``jsonschema`` with JSON messages. Every message is decoded:
    protobuf through the FileDescriptorSet, JSON with :func:`json.loads` and a
    light check against its schema (types, required properties). No message may
    carry NaN or infinity, and a channel's log times may not decrease.

    Returns
    -------
    dict of str to int
        Message count per topic, for every channel of the file (sorted by topic).

    Raises
    ------
    ValueError
        Naming the topic: a channel without a schema or with an unknown
        encoding, a message that does not decode or breaks its schema, a
        non-finite number, a log time going back.
    """
    counts: dict[str, int] = {}
    last: dict[str, int] = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is not None:
        counts = {ch.topic: 0 for ch in summary.channels.values()}
    for topic, log_time, _msg in iter_messages(path):
        if log_time < last.get(topic, 0):
            raise ValueError(f"{topic}: log time {log_time} ns goes back (after {last[topic]} ns)")
        last[topic] = log_time
        counts[topic] = counts.get(topic, 0) + 1
    return dict(sorted(counts.items()))


# --------------------------------------------------------------------------- a picture of the scene


def _snapshot_indices(times: Sequence[int], centroid: Sequence[tuple[int, np.ndarray]]) -> list[int]:
    """Indices into ``times``: the first, the middle of the desired centroid's motion, and the last."""
    last = len(times) - 1
    if len(centroid) > 1:
        pos = np.array([c for _, c in centroid])
        moving = np.nonzero(np.any(np.abs(pos - pos[-1]) > 1e-9, axis=1))[0]
        if moving.size:
            t_mid = centroid[min(int(moving[-1]) + 1, len(centroid) - 1)][0] / 2
            mid = int(np.argmin(np.abs(np.asarray(times, dtype=np.float64) - t_mid)))
            return sorted({0, mid, last})
    return sorted({0, last // 2, last})


def fault_instants(scenario: Scenario) -> tuple[list[float], list[str]] | None:
    """Three instants around the run's first fault [s], with what each shows; None when nothing is faulty.

    Just before it starts, in the middle of it, and just after it ends (or the
    run's end, when it lasts to the end): what ``formation export --png``
    draws for a run with faults, instead of the start, middle and end.
    """
    spans = [w for w in figure_windows(scenario) if w[1] > w[0]]  # faults and crashes; switches are instants
    if not spans:
        return None
    start, end, label = min(spans)
    kind, _, target = label.partition(": ")
    what = {"robot down": f"robot {target} down"}.get(kind, f"{kind} {target}" if kind.startswith("link")
                                                      else f"{kind} of robot {target}")
    lasts = end >= scenario.duration
    return ([max(0.0, start - FAULT_MARGIN_S), (start + end) / 2,
             scenario.duration if lasts else min(end + FAULT_MARGIN_S, scenario.duration)],
            [f"just before {what}", f"during {what}", f"the end, {what} still on" if lasts else f"just after {what}"])


def draw_scene(mcap_path: str | os.PathLike[str], png: str | os.PathLike[str], *, observer: int = 1,
               times_s: Sequence[float] | None = None, title: str | None = None,
               captions: Sequence[str] | None = None) -> Path:
    """Draw an exported file's 3-D scene, seen from above (x, y), at a few instants side by side.

    Everything is read back with :func:`iter_messages`, so the picture shows
    what Foxglove gets: robot bodies with their ids (``/world/robots``), robot
    ``observer``'s estimate markers (``/robots/<observer>/estimate``), the
    desired centroid path, centroid and formation (``/desired``) and the links
    coloured by state (``/links``). ``times_s``: the instants [s] (the
    newest message at or before each is drawn); default: the start, the middle
    of the desired centroid's motion, and the end (:func:`fault_instants` picks
    them around a fault). ``captions``: a line under each instant's time.
    ``title``: the figure's title (default: the file's name).
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    observer_topic = estimate_topic(observer)
    frames: dict[str, list[tuple[int, Any]]] = {t: [] for t in ("/world/robots", observer_topic, "/desired", "/links")}
    centroid: list[tuple[int, np.ndarray]] = []
    path_xy = np.zeros((0, 2))
    for topic, t, msg in iter_messages(mcap_path):
        if topic not in frames:
            continue
        frames[topic].append((t, msg))
        if topic == "/desired":
            for e in msg.entities:
                if e.id == "centroid-path" and e.lines:
                    path_xy = np.array([[p.x, p.y] for p in e.lines[0].points]).reshape(-1, 2)
                elif e.id == "centroid" and e.spheres:
                    centroid.append((t, np.array([e.spheres[0].pose.position.x, e.spheres[0].pose.position.y])))
    times = [t for t, _ in frames["/world/robots"]]
    if not times:
        raise ValueError(f"{mcap_path}: no message on {ROBOTS_TOPIC!r} to draw")
    if times_s is None:
        picks = _snapshot_indices(times, centroid)
    else:
        picks = [max(0, int(np.searchsorted(times, _ns(t), side="right")) - 1) for t in times_s]

    def newest(topic: str, idx: int) -> Any:
        best = None
        for t, msg in frames[topic]:
            if t > times[idx]:
                break
            best = msg
        return best

    def body(e: Any) -> Any:
        return (list(e.cylinders) + list(e.spheres))[0]

    def segments(line: Any) -> np.ndarray:
        return np.array([[p.x, p.y] for p in line.points]).reshape(-1, 2, 2)

    xy = [path_xy]
    for _, msg in frames["/world/robots"]:
        xy.append(np.array([[body(e).pose.position.x, body(e).pose.position.y] for e in msg.entities]).reshape(-1, 2))
    for idx in picks:
        est = newest(observer_topic, idx)
        if est is not None:
            xy.append(np.array([[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y]
                                for e in est.entities]).reshape(-1, 2))
    pts = np.concatenate(xy)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * float(max(hi - lo)) + 0.15
    lo, hi = lo - pad, hi + pad

    width = 4.0 * len(picks) * min(1.6, max(0.7, (hi[0] - lo[0]) / (hi[1] - lo[1]) * 1.3))
    fig = Figure(figsize=(width, 6.4), dpi=120)
    axes = fig.subplots(1, len(picks), squeeze=False)[0]
    for ax, idx in zip(axes, picks, strict=True):
        ax.set_facecolor("#1e1e22")
        if len(path_xy):
            ax.plot(path_xy[:, 0], path_xy[:, 1], color="white", alpha=0.45, lw=1.2, zorder=1)
        desired = newest("/desired", idx)
        for e in desired.entities if desired is not None else []:
            if e.id == "formation":
                for line in e.lines:
                    for a, b in segments(line):
                        ax.plot([a[0], b[0]], [a[1], b[1]], color="white", alpha=0.4, lw=0.8, zorder=2)
                for sph in e.spheres:
                    rgb = (sph.color.r, sph.color.g, sph.color.b)
                    ax.add_patch(Circle((sph.pose.position.x, sph.pose.position.y), sph.size.x / 2, facecolor=rgb,
                                        alpha=0.35, edgecolor=rgb, lw=1.0, ls="--", zorder=2))
            elif e.id == "centroid":
                c = e.spheres[0].pose.position
                ax.plot([c.x], [c.y], marker="+", color="white", ms=9, mew=1.5, zorder=2)
        links = newest("/links", idx)
        for e in links.entities if links is not None else []:
            for line in e.lines:
                colour = (line.color.r, line.color.g, line.color.b)
                for a, b in segments(line):
                    ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=2.2, alpha=0.9, zorder=3)
        for e in newest("/world/robots", idx).entities:
            prim = body(e)
            p = prim.pose.position
            ax.add_patch(Circle((p.x, p.y), prim.size.x / 2, facecolor=(prim.color.r, prim.color.g, prim.color.b),
                                alpha=prim.color.a, edgecolor="white", lw=0.8, zorder=4))
            for arrow in e.arrows:  # a unicycle's heading
                q = arrow.pose.orientation
                th = 2.0 * math.atan2(q.z, q.w)
                length = arrow.shaft_length + arrow.head_length
                ax.annotate("", xy=(p.x + length * math.cos(th), p.y + length * math.sin(th)), xytext=(p.x, p.y),
                            arrowprops={"arrowstyle": "-|>", "color": "white", "lw": 1.2}, zorder=6)
            if e.texts:
                ax.annotate(e.texts[0].text, (p.x, p.y), xytext=(6, 6), textcoords="offset points",
                            color="white", fontsize=10, fontweight="bold", zorder=6)
        est = newest(observer_topic, idx)
        marks = np.array([[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y]
                          for e in (est.entities if est is not None else [])]).reshape(-1, 2)
        for e in est.entities if est is not None else []:
            sph = e.spheres[0]
            ax.add_patch(Circle((sph.pose.position.x, sph.pose.position.y), sph.size.x / 2,
                                facecolor=(sph.color.r, sph.color.g, sph.color.b), alpha=0.85,
                                edgecolor="black", lw=0.7, zorder=5))
        if len(marks) > 1 and float(np.ptp(marks, axis=0).max()) < 0.01:
            ax.annotate(f"robot {observer}'s {len(marks)} estimates, all here", tuple(marks[0]), xytext=(10, -4),
                        textcoords="offset points", color="white", fontsize=9, zorder=6)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        caption = captions[picks.index(idx)] if captions is not None and picks.count(idx) == 1 else None
        ax.set_title(f"t = {times[idx] / 1e9:.4g} s" + (f"\n{caption}" if caption else ""))
        ax.set_xlabel("x [m]")
        ax.grid(True, color="#45454a", lw=0.5)
        ax.set_axisbelow(True)
    axes[0].set_ylabel("y [m]")
    grey = "#9a9a9a"
    handles = [
        Line2D([], [], marker="o", ls="", mfc=grey, mec="white", ms=10, label="robot body (true position)"),
        Line2D([], [], marker="o", ls="", mfc=grey, mec="black", ms=6, label=f"robot {observer}'s estimates"),
        Line2D([], [], marker="o", ls="", mfc=(0.6, 0.6, 0.6, 0.35), mec=grey, ms=10, label="desired place"),
        Line2D([], [], color=grey, lw=1.2, label="desired centroid path (+: now)"),
        *(Line2D([], [], color=LINK_COLOURS[k][:3], lw=2.2, label=f"link {k}")
          for k in ("up", "dropped", "lossy", "delayed", "down")),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=9, frameon=False)
    fig.suptitle(f"{title or Path(mcap_path).name}: Foxglove's 3D scene seen from above "
                 "(frame \"world\", metres); colour = robot", fontsize=11)
    fig.tight_layout(rect=(0, 0.09, 1, 0.96))
    out = Path(png)
    fig.savefig(out)
    return out
