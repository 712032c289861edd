"""Scenario files (TOML) and their validation: the experiment.

Floor 2: it knows the agents' references, the topology's schedules and the
world's sensing model (floor 1), nothing above; no Zenoh, no files but the
scenario itself. The schema is documented in README.md ("Scenario files"); the
keys and their meanings are fixed because other tools read them. Unknown keys
and bad values fail with a :class:`ScenarioError` that names the key and the
file; a topology that breaks the paper's stability condition only warns
(:class:`TopologyWarning`) so that it can be studied.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import tomllib
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

from agents.controller import Desired, Gains
from agents.fdi import ACTIONS as FDI_ACTIONS
from agents.fdi import FdiParams, default_horizon, diameter_steps
from agents.references import (
    CentroidPath,
    CirclePath,
    Formation,
    OffsetFormation,
    StaticPoint,
    Waypoints,
    circle_offsets,
    desired,
    u_path,
)
from agents.tasks import FloatArray
from topology.crng import STREAM_SENSOR_NOISE, normal
from topology.graph import Graph, GraphError
from topology.schedule import LINK_FAULT_KINDS, Crash, LinkFault, LinkState, Schedule, Switch, grid_time
from world.sensing import measured_positions

BUILTIN = ("paper",)
#: The keys of the fault tables' entries that hold times [s].
_TIME_KEYS = ("start", "end", "at", "restart")
ROBOT_MODELS = ("unicycle", "point")


class ScenarioError(ValueError):
    """A scenario file is malformed: names the file and the key."""


class TopologyWarning(UserWarning):
    """A topology in the schedule breaks the paper's condition (Remark 6.1)."""


@dataclass(frozen=True)
class ActuatorFault:
    """A fault on robot ``agent``'s applied input while ``start <= t < end`` [s]."""

    agent: int
    start: float
    end: float
    kind: Literal["stuck", "bias"]
    bias: tuple[float, ...] = ()

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def apply(self, u: FloatArray) -> FloatArray:
        """The applied input of the faulty robot, from its commanded input ``u`` (n,)."""
        if self.kind == "stuck":
            return np.zeros_like(u)
        return u + np.asarray(self.bias)


ROBOT_FAULT_KINDS = ("sensor_bias", "sensor_drift", "noise_burst", "lie")


@dataclass(frozen=True)
class RobotFault:
    """A fault of robot ``agent`` besides its actuators, while ``start <= t < end`` [s].

    ``sensor_bias``: its measured position is off by ``vector`` [m];
    ``sensor_drift``: off by ``vector`` [m/s] times the time since ``start``;
    ``noise_burst``: more Gaussian noise, ``std`` [m] per coordinate (counter-based,
    as the scenario's own noise); the robot's observer sees these, the truth
    does not. ``lie``: the estimate it publishes is off by ``vector`` [m] on
    the blocks of the robots ``blocks``; its own estimate is not.
    """

    agent: int
    start: float
    end: float
    kind: Literal["sensor_bias", "sensor_drift", "noise_burst", "lie"]
    vector: tuple[float, ...] = ()
    std: float = 0.0
    blocks: tuple[int, ...] = ()

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def measurement_offset(self, t: float, step: int, seed: int, dim: int) -> FloatArray:
        """What a sensor fault adds to the robot's measured position at ``t`` = t_step [m]."""
        if self.kind == "sensor_bias":
            return np.asarray(self.vector)
        if self.kind == "sensor_drift":
            return np.asarray(self.vector) * (t - self.start)
        return self.std * normal(seed, STREAM_SENSOR_NOISE, self.agent, step, np.arange(dim))


@dataclass(frozen=True)
class WorldSpec:
    """``[world]``: the physics model used by ``formation run`` (not by ``formation sim``)."""

    robot: Literal["unicycle", "point"] = "unicycle"
    avoidance: bool | None = None  # default: on for unicycle, off for point
    avoidance_threshold: float | None = None  # [m]; None: the module default
    sensing_radius: float = 0.6  # [m] proximity ("laser") range
    substeps: int = 10
    collisions: bool | None = None  # default: on for unicycle, off for point
    initial_heading: float = 0.0  # [rad] of every robot at t = 0

    @property
    def avoidance_on(self) -> bool:
        return self.robot == "unicycle" if self.avoidance is None else self.avoidance


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Robot ids in every user-facing field are 1-based."""

    name: str
    n_agents: int
    dim: int
    duration: float
    dt: float
    seed: int
    tolerance: float
    gains: Gains
    schedule: Schedule
    centroid: CentroidPath
    formation: Formation
    initial_positions: FloatArray
    initial_estimates: Literal["zero", "own"]
    position_std: float
    actuator_faults: tuple[ActuatorFault, ...] = ()
    world: WorldSpec = field(default_factory=WorldSpec)
    #: Fault detection and isolation (``[fdi]``); None: off.
    fdi: FdiParams | None = None
    #: Sensor faults and lies (``[[robot_faults]]``).
    robot_faults: tuple[RobotFault, ...] = ()
    source: str = "<memory>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    #: The TOML text it was parsed from ("" when built from a document).
    text: str = field(default="", repr=False, compare=False)

    @property
    def n_steps(self) -> int:
        """K = round(duration / dt); the trace holds t_0 .. t_K."""
        return int(round(self.duration / self.dt))

    def time(self, step: int) -> float:
        """t_k = k dt, computed the same way everywhere."""
        return step * self.dt

    def times(self) -> FloatArray:
        return np.arange(self.n_steps + 1) * self.dt

    def desired(self, t: float | FloatArray) -> Desired:
        return desired(self.centroid, self.formation, t)

    def desired_team(self, t: float | FloatArray, excluded: frozenset[int] | set[int]) -> Desired:
        """The desired tasks with the robots ``excluded`` (0-based) out of the team: the centroid path
        as it is, the formation re-planned over the others (:meth:`OffsetFormation.for_team`); their
        offsets are 0."""
        if not excluded:
            return self.desired(t)
        team = np.ones(self.n_agents, dtype=bool)
        team[sorted(excluded)] = False
        return desired(self.centroid, self.formation.for_team(team), t)

    def with_fdi(self, action: str) -> Scenario:
        """The same scenario with fault detection on and ``[fdi] action`` set (the table's other keys, or
        their defaults, kept), or with ``"off"`` without its ``[fdi]``: what ``--fdi ACTION`` runs. Its text
        is the document written out."""
        if action not in (*FDI_ACTIONS, "off"):
            raise ScenarioError(f"fdi action must be one of {', '.join(FDI_ACTIONS)} or off; got {action!r}")
        doc = dict(self.raw)
        if action == "off":
            doc.pop("fdi", None)
        else:
            table = dict(doc.get("fdi", {})) if isinstance(doc.get("fdi"), dict) else {}
            table["action"] = action
            doc["fdi"] = table
        out = parse(doc, self.source, self.world.robot)
        return dataclasses.replace(out, text=dumps(doc))

    def measured(self, x: FloatArray, step: int) -> FloatArray:
        """What every robot's localization reports at ``step`` (:func:`world.sensing.measured_positions`),
        with the sensor faults in force (``[[robot_faults]]``; the world and the simulator both call this)."""
        y = measured_positions(x, step, seed=self.seed, std=self.position_std)
        if not self.robot_faults:
            return y
        t = self.time(step)
        out = None
        for f in self.robot_faults:
            if f.kind != "lie" and f.active(t):
                if out is None:
                    out = np.array(y, dtype=np.float64)
                out[f.agent - 1] += f.measurement_offset(t, step, self.seed, self.dim)
        return y if out is None else out

    def lies(self, step: int) -> list[RobotFault]:
        """The lies in force at ``step``."""
        t = self.time(step)
        return [f for f in self.robot_faults if f.kind == "lie" and f.active(t)]

    def published(self, estimate: FloatArray, agent: int, step: int) -> FloatArray:
        """What robot ``agent`` (1-based) publishes at ``step``: its estimate, off on the blocks it lies about."""
        lies = [f for f in self.lies(step) if f.agent == agent] if self.robot_faults else []
        if not lies:
            return estimate
        out = np.array(estimate, dtype=np.float64)
        for f in lies:
            out[[b - 1 for b in f.blocks]] += np.asarray(f.vector)
        return out

    def published_all(self, estimates: FloatArray, step: int) -> FloatArray:
        """Every robot's published estimate at ``step`` (N, N, n): ``estimates`` itself when nobody lies."""
        lies = self.lies(step) if self.robot_faults else []
        if not lies:
            return estimates
        out = estimates.copy()
        for f in lies:
            out[f.agent - 1, [b - 1 for b in f.blocks]] += np.asarray(f.vector)
        return out

    def initial_estimate_array(self) -> FloatArray:
        """(N, N, n): every robot's starting estimate (zeros, or each knowing its own position)."""
        n, d = self.n_agents, self.dim
        xhat = np.zeros((n, n, d))
        if self.initial_estimates == "own":
            xhat[np.arange(n), np.arange(n)] = self.initial_positions
        return xhat

    def cold_estimate(self, agent: int, own_position: Callable[[], FloatArray]) -> FloatArray:
        """(N, n): robot ``agent``'s (1-based) estimate after a cold restart: the initial rule again, its own
        block its measured position under ``"own"``.

        ``own_position`` is called only under ``"own"``: a robot process may have to wait for its pose.
        The simulator and the robot process both restart through here.
        """
        fresh = np.zeros((self.n_agents, self.dim))
        if self.initial_estimates == "own":
            fresh[agent - 1] = own_position()
        return fresh

    def applied_inputs(self, commands: FloatArray, t: float) -> FloatArray:
        """The inputs the bodies get: actuator faults act here only (the observers never see them),
        and a crashed robot's input is 0 (its body stops)."""
        out = commands
        for f in self.actuator_faults:
            if f.active(t):
                if out is commands:
                    out = commands.copy()
                out[f.agent - 1] = f.apply(out[f.agent - 1])
        if self.schedule.crashes:
            down = self.schedule.state_at(t).down
            if down:
                if out is commands:
                    out = commands.copy()
                out[[i - 1 for i in down]] = 0.0
        return out

    def with_fault_tables(self, doc: dict[str, Any], source: str = "<fault tables>") -> Scenario:
        """The same scenario with its ``[[faults]]``, ``[[crashes]]`` and ``[[actuator_faults]]`` replaced by ``doc``'s.

        ``doc`` holds those three tables (any may be missing: none), in the
        scenario schema; they are validated as in a scenario file.

        Raises
        ------
        ScenarioError
            On a bad entry (naming the table, the entry and the key).
        """
        faults, crashes, actuator, robot = check_fault_tables(doc, source, self.n_agents, self.dim)
        try:
            schedule = Schedule(self.schedule.initial, self.schedule.switches, tuple(faults), tuple(crashes))
        except GraphError as exc:
            raise ScenarioError(f"{source}: {exc}") from exc
        return dataclasses.replace(self, schedule=schedule, actuator_faults=tuple(actuator),
                                   robot_faults=tuple(robot))

    def fault_tables(self) -> dict[str, list[dict[str, Any]]]:
        """The scenario's fault tables in its own schema (what :meth:`with_fault_tables` reads back)."""
        def finite(entry: dict[str, Any], key: str, value: float) -> None:
            if np.isfinite(value):
                entry[key] = value

        faults = []
        for f in self.schedule.faults:
            entry: dict[str, Any] = {"link": list(f.link), "kind": f.kind, "start": f.start}
            finite(entry, "end", f.end)
            if f.kind == "loss":
                entry["p"] = f.p
            elif f.kind == "delay":
                entry["steps"] = f.steps
            elif f.kind == "burst":
                entry.update(zip(BURST_KEYS, f.burst, strict=True))
            elif f.kind == "jitter":
                entry["max_ms"] = f.max_ms
            faults.append(entry)
        crashes = []
        for c in self.schedule.crashes:
            entry = {"agent": c.agent, "at": c.at}
            finite(entry, "restart", c.restart)
            entry["warm"] = c.warm
            crashes.append(entry)
        actuator = []
        for a in self.actuator_faults:
            entry = {"agent": a.agent, "kind": a.kind, "start": a.start}
            finite(entry, "end", a.end)
            if a.kind == "bias":
                entry["bias"] = [float(v) for v in a.bias]
            actuator.append(entry)
        robot = []
        for r in self.robot_faults:
            entry = {"agent": r.agent, "kind": r.kind, "start": r.start}
            finite(entry, "end", r.end)
            if r.kind == "noise_burst":
                entry["std"] = r.std
            else:
                entry[_ROBOT_FAULT_VECTOR[r.kind]] = [float(v) for v in r.vector]
            if r.kind == "lie":
                entry["blocks"] = list(r.blocks)
            robot.append(entry)
        return {"faults": faults, "crashes": crashes, "actuator_faults": actuator, "robot_faults": robot}

    def to_doc(self) -> dict[str, Any]:
        """The scenario as a TOML document: its source document with the fault tables and robot model in force.

        Fault times are written short (:func:`topology.schedule.grid_time`: ``26.4``, not the
        ``26.400000000000002`` of 528 x 0.05), each acting at the very step it acts at here.
        """
        doc = {k: v for k, v in self.raw.items() if k not in FAULT_TABLES}
        for table, entries in self.fault_tables().items():
            for entry in entries:
                entry.update({k: grid_time(entry[k], self.dt) for k in _TIME_KEYS if k in entry})
            if entries:
                doc[table] = entries
        world = dict(doc.get("world", {}))
        world["robot"] = self.world.robot
        doc["world"] = world
        return doc

    def windows(self) -> list[tuple[float, float, LinkState]]:
        """``(start, end, state)`` of every link-state window of the run, switches and link faults together."""
        return self.schedule.windows(self.duration + self.dt / 2)

    def check_topologies(self) -> list[str]:
        """One message per window of the schedule whose graph in force breaks Remark 6.1's condition.

        The graph in force is the topology of the window minus the links its
        faults drop, among the robots that are up
        (:meth:`topology.schedule.LinkState.up_graph`).
        """
        out = []
        for start, end, state in self.windows():
            _, g = state.up_graph()
            bad = g.violations() if g is not None else []
            if bad:
                out.append(
                    f"{self.source}: {describe_window(start, end, state, self.duration)} is "
                    f"{' and '.join(bad)}; the paper's convergence guarantee (Remark 6.1) "
                    "does not hold"
                )
        return out


def describe_window(start: float, end: float, state: LinkState, duration: float) -> str:
    """``"the undirected graph in force from t = 5 to 8 s (links dropped: [1, 2])"``."""
    kind = "directed" if state.graph.directed else "undirected"
    until = "the end" if end >= duration else f"{end:g} s"
    text = f"the {kind} graph in force from t = {start:g} s to {until}"
    notes = []
    if state.dropped:
        notes.append("links dropped: " + ", ".join(f"[{a}, {b}]" for a, b in sorted(state.dropped)))
    if state.loss:
        notes.append("lossy: " + ", ".join(f"[{a}, {b}] p = {p:g}" for (a, b), p in state.loss))
    if state.delays:
        notes.append("delayed: " + ", ".join(f"{a} -> {b} by {m} step{'s' if m > 1 else ''}"
                                             for (a, b), m in state.delays))
    if state.bursts:
        notes.append("bursty loss: " + ", ".join(f"[{a}, {b}]" for (a, b), _ in state.bursts))
    if state.jitter:
        notes.append("jitter: " + ", ".join(f"[{a}, {b}] up to {m:g} ms" for (a, b), m in state.jitter))
    if state.down:
        notes.append("down: " + ", ".join(f"robot {i}" for i in sorted(state.down)))
    return text + (f" ({'; '.join(notes)})" if notes else "")


# ---------------------------------------------------------------------------- parsing
#: Every key each table may hold (for every kind of it), by the table's place with its indices
#: dropped: what a misspelt key is told apart from, and where its nearest valid name comes from.
TABLE_KEYS: dict[str, frozenset[str]] = {
    "": frozenset({"name", "n_agents", "dim", "duration", "dt", "seed", "tolerance", "gains", "topology",
                   "centroid", "formation", "initial", "noise", "faults", "crashes", "actuator_faults",
                   "robot_faults", "world", "fdi"}),
    "gains": frozenset({"ko", "k1c", "k2c"}),
    "topology": frozenset({"directed", "edges", "switch"}),
    "topology.switch[]": frozenset({"at", "edges"}),
    "centroid": frozenset({"kind", "point", "points", "cruise_speed", "accel", "center", "radius", "period"}),
    "formation": frozenset({"kind", "offsets", "radius", "rotation_rate", "scale_rate"}),
    "initial": frozenset({"positions", "random_box", "estimates"}),
    "noise": frozenset({"position_std"}),
    "world": frozenset({"robot", "avoidance", "avoidance_threshold", "sensing_radius", "substeps", "collisions",
                        "initial_heading"}),
    "faults[]": frozenset({"link", "kind", "start", "end", "p", "steps", "p_good_to_bad", "p_bad_to_good",
                           "loss_good", "loss_bad", "max_ms"}),
    "crashes[]": frozenset({"agent", "at", "restart", "warm"}),
    "actuator_faults[]": frozenset({"agent", "kind", "start", "end", "bias"}),
    "robot_faults[]": frozenset({"agent", "kind", "start", "end", "bias", "rate", "std", "offset", "blocks"}),
    "fdi": frozenset({"action", "filter", "threshold_own", "threshold_other", "persistence", "dominance",
                      "arm_after", "give_up", "compensation_gain", "max_compensation", "horizon"}),
}


class _Table:
    """A TOML table whose keys are checked: unknown keys and wrong types name the key.

    A misspelt required key is reported as the unknown key it is, with the
    nearest valid name (``unknown key 'gains.k1cc' (did you mean 'k1c'?)``),
    not as the valid key that is missing.
    """

    def __init__(self, data: Any, where: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: {where} must be a table")
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()
        self.keys = TABLE_KEYS.get(re.sub(r"\[\d+\]", "[]", where), frozenset())

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def err(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: '{self._name(key)}' {msg}")

    def unknown(self, key: str) -> ScenarioError:
        """``unknown key 'gains.k1cc' (did you mean 'k1c'?)``."""
        near = difflib.get_close_matches(key, sorted((self.keys | self.used) - {key}), n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        return ScenarioError(f"{self.source}: unknown key '{self._name(key)}'{hint}")

    def missing(self, key: str, what: str = "is required") -> ScenarioError:
        """A required key is absent: a key of the table that is no valid one and reads like it is the error."""
        strangers = [k for k in self.data if k not in self.keys and k not in self.used]
        typo = difflib.get_close_matches(key, strangers, n=1)
        return self.unknown(typo[0]) if typo else self.err(key, what)

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default: Any = ..., kind: type | tuple[type, ...] | None = None) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.missing(key)
            return default
        value = self.data[key]
        if kind is not None:
            ok = isinstance(value, kind) and not (isinstance(value, bool) and bool not in (
                kind if isinstance(kind, tuple) else (kind,)))
            if not ok:
                raise self.err(key, f"must be of type {_typename(kind)}; got {value!r}")
        return value

    def number(self, key: str, default: Any = ..., positive: bool = False,
               nonneg: bool = False) -> float:
        value = self.get(key, default, (int, float))
        if value is None:
            return value
        value = float(value)
        if not np.isfinite(value):
            raise self.err(key, f"must be finite; got {value}")
        if positive and value <= 0:
            raise self.err(key, f"must be > 0; got {value:g}")
        if nonneg and value < 0:
            raise self.err(key, f"must be >= 0; got {value:g}")
        return value

    def sub(self, key: str, required: bool = False) -> _Table:
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self.missing(key, "table is required")
            return _Table({}, self._name(key), self.source)
        return _Table(self.data[key], self._name(key), self.source)

    def array(self, key: str, default: Any = ..., shape: tuple[int | None, ...] | None = None):
        value = self.get(key, default)
        if value is None:
            return None
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise self.err(key, f"must be an array of numbers; got {value!r}") from exc
        if shape is not None and (arr.ndim != len(shape) or any(
                s is not None and s != a for s, a in zip(shape, arr.shape, strict=True))):
            want = "x".join("?" if s is None else str(s) for s in shape)
            raise self.err(key, f"must have shape {want}; got {list(arr.shape)}")
        if not np.all(np.isfinite(arr)):
            raise self.err(key, "must hold finite numbers")
        return arr

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if len(extra) == 1:
            raise self.unknown(extra[0])
        if extra:
            names = ", ".join(f"'{self._name(k)}'" for k in extra)
            raise ScenarioError(f"{self.source}: unknown keys {names}")


def _typename(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def _edges(table: _Table, key: str, n_agents: int, directed: bool, at: str) -> Graph:
    edges = table.get(key, kind=list)
    try:
        return Graph.from_edges(n_agents, edges, directed)
    except (GraphError, TypeError, ValueError) as exc:
        raise table.err(key, f"({at}): {exc}") from exc


def _centroid(t: _Table, dim: int) -> CentroidPath:
    kind = t.get("kind", kind=str)
    try:
        if kind == "static":
            path: CentroidPath = StaticPoint(tuple(t.array("point", shape=(dim,))))
        elif kind == "waypoints":
            pts = t.array("points", shape=(None, dim))
            path = Waypoints(tuple(map(tuple, pts)), t.number("cruise_speed", positive=True),
                             t.number("accel", positive=True))
        elif kind == "u_path":
            if dim != 2:
                raise t.err("kind", f"'u_path' is planar and needs dim = 2; got dim = {dim}")
            path = u_path()
        elif kind == "circle":
            path = CirclePath(tuple(t.array("center", shape=(dim,))),
                              t.number("radius", positive=True), t.number("period", positive=True))
        else:
            raise t.err("kind", f"must be one of 'static', 'waypoints', 'u_path', 'circle'; got {kind!r}")
    except ScenarioError:
        raise
    except ValueError as exc:
        raise ScenarioError(f"{t.source}: [{t.where}] {exc}") from exc
    t.done()
    return path


def _formation(t: _Table, n_agents: int, dim: int) -> Formation:
    kind = t.get("kind", kind=str)
    radius = None
    if kind == "offsets":
        offsets = t.get("offsets", kind=list)
        try:
            base = np.asarray(offsets, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise t.err("offsets", f"must be an array of numbers; got {offsets!r}") from exc
        if base.ndim != 2 or base.shape != (n_agents, dim):
            raise t.err("offsets", f"must hold {n_agents} offsets (one per robot) of dimension "
                                   f"{dim}; got shape {list(base.shape)}")
        if not np.all(np.isfinite(base)):
            raise t.err("offsets", "must hold finite numbers")
    elif kind == "circle":
        if dim < 2:
            raise t.err("kind", f"'circle' needs dim >= 2; got dim = {dim}")
        radius = t.number("radius", positive=True)
        base = circle_offsets(n_agents, radius, dim)
    else:
        raise t.err("kind", f"must be 'offsets' or 'circle'; got {kind!r}")
    rot = t.number("rotation_rate", 0.0)
    if rot != 0.0 and dim < 2:
        raise t.err("rotation_rate", "needs dim >= 2")
    formation = OffsetFormation(base, rot, t.number("scale_rate", 0.0), circle_radius=radius)
    t.done()
    return formation


def _initial(t: _Table, n_agents: int, dim: int, seed: int) -> tuple[FloatArray, str]:
    if t.has("positions") and t.has("random_box"):
        raise t.err("positions", "and 'random_box' are exclusive; give one")
    if t.has("positions"):
        pos = t.array("positions", shape=(n_agents, dim))
    elif t.has("random_box"):
        box = t.array("random_box", shape=(2, dim))
        if np.any(box[1] < box[0]):
            raise t.err("random_box", "must be [[lo...], [hi...]] with lo <= hi")
        pos = np.random.default_rng(seed).uniform(box[0], box[1], size=(n_agents, dim))
    else:
        raise t.err("positions", "(or 'random_box') is required")
    est = t.get("estimates", "zero", str)
    if est not in ("zero", "own"):
        raise t.err("estimates", f"must be 'zero' or 'own'; got {est!r}")
    t.done()
    return pos, est


def _int(table: _Table, key: str, default: Any = ...) -> int:
    return table.get(key, default, int)


def _robot_id(table: _Table, key: str, n_agents: int) -> int:
    value = _int(table, key)
    if not 1 <= value <= n_agents:
        raise table.err(key, f"names robot {value}, which does not exist (robots are 1..{n_agents})")
    return value


def _end(table: _Table, start: float, key: str = "end") -> float:
    end = table.number(key, None)
    if end is None:  # no end: it lasts to the end of the run (the finite check is for given values)
        return float("inf")
    if end <= start:
        raise table.err(key, f"({end:g}) must be > {'at' if key == 'restart' else 'start'!r} ({start:g})")
    return end


def _link_fault(ft: _Table, n_agents: int) -> LinkFault:
    link = ft.get("link", kind=list)
    if len(link) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in link):
        raise ft.err("link", f"must be [a, b] robot ids; got {link!r}")
    for v in link:
        if not 1 <= v <= n_agents:
            raise ft.err("link", f"names robot {v}, which does not exist (robots are 1..{n_agents})")
    if link[0] == link[1]:
        raise ft.err("link", f"is a self loop [{link[0]}, {link[1]}]")
    kind = ft.get("kind", kind=str)
    if kind not in LINK_FAULT_KINDS:
        raise ft.err("kind", f"must be one of {', '.join(repr(k) for k in LINK_FAULT_KINDS)}; got {kind!r}")
    start = ft.number("start", nonneg=True)
    end = _end(ft, start)
    p = ft.number("p") if kind == "loss" else 1.0
    if not 0.0 <= p <= 1.0:
        raise ft.err("p", f"must be in [0, 1]; got {p:g}")
    steps = 0
    if kind == "delay":
        steps = _int(ft, "steps")
        if steps < 1:
            raise ft.err("steps", f"must be an integer >= 1; got {steps}")
    burst: tuple[float, ...] = ()
    if kind == "burst":
        burst = (ft.number("p_good_to_bad"), ft.number("p_bad_to_good"), ft.number("loss_good", 0.0),
                 ft.number("loss_bad", 1.0))
        for key, value in zip(BURST_KEYS, burst, strict=True):
            if not 0.0 <= value <= 1.0:
                raise ft.err(key, f"must be in [0, 1]; got {value:g}")
    max_ms = ft.number("max_ms", positive=True) if kind == "jitter" else 0.0
    ft.done()
    return LinkFault((link[0], link[1]), start, end, kind, p, steps, burst, max_ms)  # type: ignore[arg-type]


#: The keys of a bursty link fault, in ``LinkFault.burst``'s order.
BURST_KEYS = ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad")


def _crash(ct: _Table, n_agents: int) -> Crash:
    agent = _robot_id(ct, "agent", n_agents)
    at = ct.number("at", nonneg=True)
    restart = _end(ct, at, "restart")
    warm = ct.get("warm", True, bool)
    ct.done()
    return Crash(agent, at, restart, warm)


def _actuator_fault(ft: _Table, n_agents: int, dim: int) -> ActuatorFault:
    agent = _robot_id(ft, "agent", n_agents)
    start = ft.number("start", nonneg=True)
    end = _end(ft, start)
    kind = ft.get("kind", kind=str)
    bias: tuple[float, ...] = ()
    if kind == "bias":
        bias = tuple(ft.array("bias", shape=(dim,)))
    elif kind != "stuck":
        raise ft.err("kind", f"must be 'stuck' or 'bias'; got {kind!r}")
    ft.done()
    return ActuatorFault(agent, start, end, kind, bias)


def fdi_defaults(dt: float, schedule: Schedule, gains: Gains, position_std: float, tau: float = 1.0
                 ) -> dict[str, Any]:
    """The ``[fdi]`` keys a scenario leaves out (``docs/equations.md``, "Fault detection and isolation").

    The thresholds stand above the filtered residual's floor under the
    measurement noise: the own block carries the correction ``ko (y - x^)``,
    whose white noise of std ``position_std`` per coordinate a filter of time
    constant tau leaves at ``ko std sqrt(n dt / (2 tau))``; the other blocks see it only through the
    consensus, damped by the graph.
    """
    noise = gains.ko * position_std * math.sqrt(dt / (2 * tau))
    return {
        "action": "report", "filter": tau,
        "threshold_own": max(0.01, 12.0 * noise), "threshold_other": max(0.005, 6.0 * noise),
        "persistence": max(1, int(round(0.5 / dt))), "dominance": 2.0, "arm_after": 20.0, "give_up": 5.0,
        "compensation_gain": 0.5, "max_compensation": 0.3, "horizon": default_horizon(schedule, dt),
    }


def _fdi(t: _Table, dt: float, schedule: Schedule, gains: Gains, position_std: float) -> FdiParams:
    tau = t.number("filter", 1.0, positive=True)
    d = fdi_defaults(dt, schedule, gains, position_std, tau)
    action = t.get("action", d["action"], str)
    if action not in FDI_ACTIONS:
        raise t.err("action", f"must be one of {', '.join(repr(a) for a in FDI_ACTIONS)}; got {action!r}")
    values: dict[str, Any] = {"action": action}
    for key in ("filter", "threshold_own", "threshold_other", "compensation_gain", "max_compensation"):
        values[key] = t.number(key, d[key], positive=True)
    for key in ("arm_after", "give_up"):
        values[key] = t.number(key, d[key], nonneg=True)
    values["dominance"] = t.number("dominance", d["dominance"])
    if values["dominance"] < 1:
        raise t.err("dominance", f"must be >= 1; got {values['dominance']:g}")
    for key in ("persistence", "horizon"):
        values[key] = _int(t, key, d[key])
        if values[key] < 1:
            raise t.err(key, f"must be an integer >= 1; got {values[key]}")
    if values["horizon"] < diameter_steps(schedule):
        raise t.err("horizon", f"({values['horizon']} steps) must be at least the graph's diameter "
                               f"({diameter_steps(schedule)} hops): an exclusion must reach every robot first")
    t.done()
    return FdiParams(**values)


#: The key of each robot fault's vector.
_ROBOT_FAULT_VECTOR = {"sensor_bias": "bias", "sensor_drift": "rate", "lie": "offset"}


def _robot_fault(ft: _Table, n_agents: int, dim: int) -> RobotFault:
    agent = _robot_id(ft, "agent", n_agents)
    start = ft.number("start", nonneg=True)
    end = _end(ft, start)
    kind = ft.get("kind", kind=str)
    if kind not in ROBOT_FAULT_KINDS:
        raise ft.err("kind", f"must be one of {', '.join(repr(k) for k in ROBOT_FAULT_KINDS)}; got {kind!r}")
    vector: tuple[float, ...] = ()
    std = 0.0
    blocks: tuple[int, ...] = ()
    if kind == "noise_burst":
        std = ft.number("std", positive=True)
    else:
        vector = tuple(ft.array(_ROBOT_FAULT_VECTOR[kind], shape=(dim,)))
    if kind == "lie":
        given = ft.get("blocks", [agent], list)
        if not given or not all(isinstance(b, int) and not isinstance(b, bool) for b in given):
            raise ft.err("blocks", f"must be a non-empty list of robot ids; got {given!r}")
        for b in given:
            if not 1 <= b <= n_agents:
                raise ft.err("blocks", f"names robot {b}, which does not exist (robots are 1..{n_agents})")
        if len(set(given)) != len(given):
            raise ft.err("blocks", f"names a robot twice: {given!r}")
        blocks = tuple(given)
    ft.done()
    return RobotFault(agent, start, end, kind, vector, std, blocks)  # type: ignore[arg-type]


#: The tables of a scenario that schedule faults, in the order they are parsed.
FAULT_TABLES = ("faults", "crashes", "actuator_faults", "robot_faults")


def parse_fault_tables(top: _Table, n_agents: int, dim: int
                       ) -> tuple[list[LinkFault], list[Crash], list[ActuatorFault], list[RobotFault]]:
    """The ``[[faults]]``, ``[[crashes]]``, ``[[actuator_faults]]`` and ``[[robot_faults]]`` of a scenario, a
    script or a schedule."""
    faults = [_link_fault(_Table(f, f"faults[{k}]", top.source), n_agents)
              for k, f in enumerate(top.get("faults", [], list))]
    crashes = [_crash(_Table(c, f"crashes[{k}]", top.source), n_agents)
               for k, c in enumerate(top.get("crashes", [], list))]
    actuator = [_actuator_fault(_Table(f, f"actuator_faults[{k}]", top.source), n_agents, dim)
                for k, f in enumerate(top.get("actuator_faults", [], list))]
    robot = [_robot_fault(_Table(f, f"robot_faults[{k}]", top.source), n_agents, dim)
             for k, f in enumerate(top.get("robot_faults", [], list))]
    return faults, crashes, actuator, robot


def check_fault_tables(doc: Any, source: str, n_agents: int, dim: int
                       ) -> tuple[list[LinkFault], list[Crash], list[ActuatorFault], list[RobotFault]]:
    """A document holding only fault tables (a panel's script, a run's schedule), validated as in a scenario.

    Raises
    ------
    ScenarioError
        On an unknown key (with the nearest valid name) or a bad entry, naming the table, the entry and the key.
    """
    top = _Table(doc, "", source)
    top.keys = frozenset(FAULT_TABLES)
    tables = parse_fault_tables(top, n_agents, dim)
    top.done()
    return tables


def parse(data: dict[str, Any], source: str = "<memory>", robot: str | None = None) -> Scenario:
    """Validate a scenario given as a parsed TOML document.

    ``robot`` overrides ``[world] robot`` (the command line's ``--robot``),
    before the world's defaults and checks are applied.
    """
    robot_override = robot
    top = _Table(data, "", source)
    name = top.get("name", Path(source).stem, str)
    n_agents = _int(top, "n_agents")
    if n_agents < 2:
        raise top.err("n_agents", f"must be >= 2; got {n_agents}")
    dim = _int(top, "dim", 2)
    if dim < 1:
        raise top.err("dim", f"must be >= 1; got {dim}")
    duration = top.number("duration", positive=True)
    dt = top.number("dt", positive=True)
    if dt > duration:
        raise top.err("dt", f"({dt:g} s) is longer than 'duration' ({duration:g} s)")
    seed = _int(top, "seed", 0)
    tolerance = top.number("tolerance", 0.01, positive=True)

    g = top.sub("gains", required=True)
    try:
        gains = Gains(g.number("ko"), g.number("k1c"), g.number("k2c"))
    except ValueError as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"{source}: [gains] {exc}") from exc
    g.done()

    topo = top.sub("topology", required=True)
    directed = topo.get("directed", False, bool)
    graph = _edges(topo, "edges", n_agents, directed, "t=0")
    switches = []
    for k, sw in enumerate(topo.get("switch", [], list)):
        st = _Table(sw, f"topology.switch[{k}]", source)
        at = st.number("at", nonneg=True)
        switches.append(Switch(at, _edges(st, "edges", n_agents, directed, f"t={at:g}")))
        st.done()
    topo.done()

    centroid = _centroid(top.sub("centroid", required=True), dim)
    if centroid.dim != dim:
        raise top.err("centroid", f"has dimension {centroid.dim}, not dim = {dim}")
    formation = _formation(top.sub("formation", required=True), n_agents, dim)
    positions, estimates = _initial(top.sub("initial", required=True), n_agents, dim, seed)

    noise = top.sub("noise")
    position_std = noise.number("position_std", 0.0, nonneg=True)
    noise.done()

    faults, crashes, actuator, robot_faults = parse_fault_tables(top, n_agents, dim)

    w = top.sub("world")
    # Unicycles live on the plane: the default robot follows the dimension.
    robot = w.get("robot", "unicycle" if dim == 2 else "point", str)
    if robot not in ROBOT_MODELS:
        raise w.err("robot", f"must be one of {', '.join(ROBOT_MODELS)}; got {robot!r}")
    if robot_override is not None:
        if robot_override not in ROBOT_MODELS:
            raise ScenarioError(f"robot model must be one of {', '.join(ROBOT_MODELS)}; got {robot_override!r}")
        robot = robot_override
    world = WorldSpec(
        robot=robot,
        avoidance=w.get("avoidance", None, bool),
        avoidance_threshold=w.number("avoidance_threshold", None, positive=True),
        sensing_radius=w.number("sensing_radius", 0.6, positive=True),
        substeps=w.get("substeps", 10, int),
        collisions=w.get("collisions", None, bool),
        initial_heading=w.number("initial_heading", 0.0),
    )
    if world.substeps < 1:
        raise w.err("substeps", f"must be >= 1; got {world.substeps}")
    if dim != 2:
        where = "--robot" if robot_override == "unicycle" else "'world.robot'"
        if robot == "unicycle":
            raise ScenarioError(f"{source}: {where} 'unicycle' is planar and needs dim = 2; got dim = {dim}")
        if world.collisions:
            raise w.err("collisions", f"needs dim = 2 (robot bodies live in a planar pymunk space); got dim = {dim}")
        if world.avoidance_on:
            raise w.err("avoidance", f"needs dim = 2 (the range sensor is planar); got dim = {dim}")
    w.done()

    try:
        schedule = Schedule(graph, tuple(switches), tuple(faults), tuple(crashes))
    except GraphError as exc:
        raise ScenarioError(f"{source}: {exc}") from exc
    fdi = _fdi(top.sub("fdi"), dt, schedule, gains, position_std) if "fdi" in data else None
    top.done()
    scenario = Scenario(
        name=name, n_agents=n_agents, dim=dim, duration=duration, dt=dt, seed=seed,
        tolerance=tolerance, gains=gains, schedule=schedule, centroid=centroid,
        formation=formation, initial_positions=positions, initial_estimates=estimates,
        position_std=position_std, actuator_faults=tuple(actuator), world=world, fdi=fdi,
        robot_faults=tuple(robot_faults), source=source, raw=data,
    )
    for msg in scenario.check_topologies():
        warnings.warn(msg, TopologyWarning, stacklevel=2)
    return scenario


def read_text(name_or_path: str | Path | None = None) -> tuple[str, str]:
    """The text of a built-in scenario (by name, default ``paper``) or of a TOML file, and its source name."""
    spec = "paper" if name_or_path is None else str(name_or_path)
    if spec in BUILTIN:
        return resources.files("experiment.scenarios").joinpath(f"{spec}.toml").read_text(), f"<builtin:{spec}>"
    path = Path(spec)
    if not path.is_file():
        raise ScenarioError(
            f"scenario {spec!r}: no such file, and not a built-in scenario ({', '.join(BUILTIN)})"
        )
    try:
        return path.read_text(), str(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario {spec!r}: cannot read it: {exc}") from exc


def load(name_or_path: str | Path | None = None, robot: str | None = None) -> Scenario:
    """Load a built-in scenario by name (default ``paper``) or a TOML file by path.

    ``robot`` overrides ``[world] robot`` (see :func:`parse`).
    """
    text, source = read_text(name_or_path)
    return loads(text, source, robot)


def loads(text: str, source: str = "<string>", robot: str | None = None) -> Scenario:
    """Parse and validate a scenario given as TOML text (``robot``: see :func:`parse`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    return dataclasses.replace(parse(data, source, robot), text=text)


# ---------------------------------------------------------------------------- writing


def _toml_value(value: Any) -> str:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not np.isfinite(value):
            raise ValueError(f"TOML value {value!r} is not finite")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as a TOML value")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dumps(doc: dict[str, Any], _prefix: str = "") -> str:
    """A document of tables, arrays of tables and plain values as TOML text (floats exactly: ``repr``)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not _is_table_array(v)]
    for k, v in doc.items():
        name = f"{_prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", dumps(v, name + ".").rstrip("\n")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", dumps(item, name + ".").rstrip("\n")]
    return "\n".join(lines) + "\n"
