"""The scenario (floor 2): :class:`Scenario`, validated, and the functions that make one from a document, a
text, a file or a built-in name (:func:`parse`, :func:`loads`, :func:`load`).

:func:`parse` lives here beside the class rather than in :mod:`experiment.scenario.parser`: a scenario
re-parses its own document (:meth:`Scenario.with_fdi`), so the whole-document step must sit above the class,
and the table parsers below it.

It may import numpy, the pure floor and the other modules of :mod:`experiment.scenario`.
"""
from __future__ import annotations

import dataclasses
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
from agents.fdi import FdiParams
from agents.references import (
    CentroidPath,
    OffsetFormation,
    desired,
)
from agents.tasks import FloatArray
from experiment.scenario.parser import (
    _centroid,
    _edges,
    _fdi,
    _formation,
    _initial,
    _int,
    _resilience,
    _Table,
    check_fault_tables,
    parse_fault_tables,
)
from experiment.scenario.parts import (
    _ROBOT_FAULT_VECTOR,
    BURST_KEYS,
    FAULT_TABLES,
    RESILIENCE_MODES,
    ROBOT_MODELS,
    ActuatorFault,
    Resilience,
    RobotFault,
    ScenarioError,
    TopologyWarning,
    WorldSpec,
    describe_window,
    is_robot_model,
)
from experiment.scenario.writer import dumps
from topology.graph import GraphError
from topology.schedule import LinkState, Schedule, Switch, grid_time
from world.sensing import measured_positions

BUILTIN = ("paper", "dense")


#: The keys of the fault tables' entries that hold times [s].
_TIME_KEYS = ("start", "end", "at", "restart")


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
    formation: OffsetFormation
    initial_positions: FloatArray
    initial_estimates: Literal["zero", "own"]
    position_std: float
    actuator_faults: tuple[ActuatorFault, ...] = ()
    world: WorldSpec = field(default_factory=WorldSpec)
    #: Fault detection and isolation (``[fdi]``); None: off.
    fdi: FdiParams | None = None
    #: Sensor faults and lies (``[[robot_faults]]``).
    robot_faults: tuple[RobotFault, ...] = ()
    #: Standing up to lying robots (``[resilience]``); None: off.
    resilience: Resilience | None = None
    source: str = "<memory>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    #: The TOML text it was parsed from ("" when built from a document).
    text: str = field(default="", repr=False, compare=False)

    @property
    def n_steps(self) -> int:
        """K = round(duration / dt); the trace holds t_0 .. t_K."""
        return int(round(self.duration / self.dt))

    @property
    def fdi_quorum(self) -> int | None:
        """The quorum of the FDI exclusions (``agents.fdi.Detector``'s ``quorum``), the same in the simulator and
        every robot process: F with ``[resilience]``'s blocklist (``mode = "blocklist"`` or ``"both"``), so that F
        liars announcing exclusions exclude nobody; None (one announcement excludes) otherwise."""
        res = self.resilience
        return res.f if res is not None and res.blocklist else None

    @property
    def liars(self) -> frozenset[int]:
        """The robots (1-based) that a ``[[robot_faults]] kind = "lie"`` makes liars. What the team's summaries
        report (``fdi.excluded``, ``resilience.blocklisted``, the team of the error metrics) is the view of the
        other robots: a liar's own view may take its own forgeries."""
        return frozenset(f.agent for f in self.robot_faults if f.kind == "lie")

    def time(self, step: int) -> float:
        """t_k = k dt, computed the same way everywhere."""
        return step * self.dt

    def times(self) -> FloatArray:
        return np.arange(self.n_steps + 1, dtype=np.float64) * self.dt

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

    def with_resilience(self, mode: str) -> Scenario:
        """The same scenario with ``[resilience] mode`` set (the table's other keys kept), or with ``"off"``
        without its ``[resilience]``: what ``--resilience MODE`` runs. Its text is the document written out."""
        doc = with_resilience_mode(self.raw, mode)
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

    def published(self, estimate: FloatArray, agent: int, step: int,
                  frozen: dict[RobotFault, FloatArray] | None = None) -> FloatArray:
        """What robot ``agent`` (1-based) publishes at ``step``: its estimate, changed on the blocks it lies about
        (:meth:`RobotFault.lie_rows`; ``frozen`` is the caller's memory of its ``frozen`` lies)."""
        lies = [f for f in self.lies(step) if f.agent == agent] if self.robot_faults else []
        if not lies:
            return estimate
        out = np.array(estimate, dtype=np.float64)
        t = self.time(step)
        for f in lies:
            f.lie_rows(out, estimate, t, step, self.seed, frozen)
        return out

    def published_all(self, estimates: FloatArray, step: int,
                      frozen: dict[RobotFault, FloatArray] | None = None) -> FloatArray:
        """Every robot's published estimate at ``step`` (N, N, n): ``estimates`` itself when nobody lies."""
        lies = self.lies(step) if self.robot_faults else []
        if not lies:
            return estimates
        out = estimates.copy()
        t = self.time(step)
        for f in lies:
            f.lie_rows(out[f.agent - 1], estimates[f.agent - 1], t, step, self.seed, frozen)
        return out

    def false_accusations(self, step: int) -> list[tuple[int, int]]:
        """``(liar, accused)`` (1-based) of the lies that announce accusations at ``step``: their first step."""
        if not self.robot_faults:
            return []
        t, before = self.time(step), self.time(step - 1)
        return [(f.agent, a) for f in self.robot_faults if f.kind == "lie" and f.accuse
                and f.active(t) and (step == 0 or not f.active(before)) for a in f.accuse]

    def false_exclusions(self, step: int) -> list[tuple[int, int]]:
        """``(liar, target)`` (1-based) of the lies that announce FDI exclusions at ``step`` (``false_fdi``): their
        first step, as :meth:`false_accusations`."""
        if not self.robot_faults:
            return []
        t, before = self.time(step), self.time(step - 1)
        return [(f.agent, v) for f in self.robot_faults if f.kind == "lie" and f.false_fdi
                and f.active(t) and (step == 0 or not f.active(before)) for v in f.false_fdi]

    def forged_accusations(self, step: int) -> list[tuple[int, int, int]]:
        """``(liar, accuser, accused)`` (1-based) of the lies that make up accusations in other robots' names at
        ``step`` (``forge``): their first step, as :meth:`false_accusations`."""
        if not self.robot_faults:
            return []
        t, before = self.time(step), self.time(step - 1)
        return [(f.agent, a, v) for f in self.robot_faults if f.kind == "lie" and f.forge
                and f.active(t) and (step == 0 or not f.active(before)) for a, v in f.forge]

    def forged_exclusions(self, step: int) -> list[tuple[int, int, int]]:
        """``(liar, announcer, target)`` (1-based) of the FDI announcements the lies make up in other robots'
        names at ``step`` (``forge_fdi``): at their first step, as :meth:`false_accusations`, F + 1 announcers
        per target (F of ``[resilience]``, 1 without it), the lowest-numbered robots other than the liar and
        the target."""
        if not self.robot_faults:
            return []
        t, before = self.time(step), self.time(step - 1)
        quorum = (self.resilience.f if self.resilience is not None else 1) + 1
        out = []
        for f in self.robot_faults:
            if f.kind == "lie" and f.forge_fdi and f.active(t) and (step == 0 or not f.active(before)):
                for v in f.forge_fdi:
                    names = [a for a in range(1, self.n_agents + 1) if a not in (f.agent, v)][:quorum]
                    out += [(f.agent, a, v) for a in names]
        return out

    def claimed_scores(self, agent: int, step: int) -> tuple[tuple[int, float], tuple[int, float]] | None:
        """What robot ``agent`` (1-based) carries as its two largest scores at ``step`` when a lie in force then
        has it lie about them (``excuse``): ``((a, z), (b, z))``, a and b (0-based) the two lowest-numbered robots
        other than itself; None when it reports its own (its detector's)."""
        if not self.robot_faults:
            return None
        t = self.time(step)
        for f in self.robot_faults:
            if f.kind == "lie" and f.agent == agent and f.excuse is not None and f.active(t):
                a, b = [j for j in range(self.n_agents) if j != agent - 1][:2]
                return ((a, f.excuse), (b, f.excuse))
        return None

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
            if r.kind == "noise_burst" or (r.kind == "lie" and r.mode == "noise"):
                entry["std"] = r.std
            elif r.kind != "lie":
                entry[_ROBOT_FAULT_VECTOR[r.kind]] = [float(v) for v in r.vector]
            elif r.mode in ("offset", "drift"):
                entry["offset" if r.mode == "offset" else "rate"] = [float(v) for v in r.vector]
            if r.kind == "lie":
                if r.mode != "offset":
                    entry["mode"] = r.mode
                entry["blocks"] = list(r.blocks)
                if r.accuse:
                    entry["accuse"] = list(r.accuse)
                if r.forge:
                    entry["forge"] = [list(p) for p in r.forge]
                if r.excuse is not None:
                    entry["excuse"] = r.excuse
                if r.false_fdi:
                    entry["false_fdi"] = list(r.false_fdi)
                if r.forge_fdi:
                    entry["forge_fdi"] = list(r.forge_fdi)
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


def with_resilience_mode(doc: dict[str, Any], mode: str) -> dict[str, Any]:
    """A copy of the scenario document ``doc`` with ``[resilience] mode`` set to ``mode`` (its other keys
    kept), or without its ``[resilience]`` for ``"off"``: what ``--resilience`` does to a scenario or a sweep.

    Raises
    ------
    ScenarioError
        For a mode that is none of :data:`~experiment.scenario.parts.RESILIENCE_MODES` or ``"off"``.
    """
    if mode not in (*RESILIENCE_MODES, "off"):
        raise ScenarioError(f"resilience mode must be one of {', '.join(RESILIENCE_MODES)} or off; got {mode!r}")
    out = dict(doc)
    if mode == "off":
        out.pop("resilience", None)
    else:
        table = dict(out["resilience"]) if isinstance(out.get("resilience"), dict) else {}
        table["mode"] = mode
        out["resilience"] = table
    return out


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
    if not is_robot_model(robot):
        raise w.err("robot", f"must be one of {', '.join(ROBOT_MODELS)}; got {robot!r}")
    if robot_override is not None:
        if not is_robot_model(robot_override):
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
    resilience = _resilience(top.sub("resilience"), n_agents) if "resilience" in data else None
    top.done()
    scenario = Scenario(
        name=name, n_agents=n_agents, dim=dim, duration=duration, dt=dt, seed=seed,
        tolerance=tolerance, gains=gains, schedule=schedule, centroid=centroid,
        formation=formation, initial_positions=positions, initial_estimates=estimates,
        position_std=position_std, actuator_faults=tuple(actuator), world=world, fdi=fdi,
        robot_faults=tuple(robot_faults), resilience=resilience, source=source, raw=data,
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
