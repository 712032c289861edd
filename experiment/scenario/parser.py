"""Reading a scenario's TOML tables (floor 2): a table whose keys are checked (:class:`_Table`: an unknown key
names its nearest valid one), the parser of each table, and the fault tables on their own (a panel's script, a
run's schedule: :func:`check_fault_tables`).

It may import numpy, the pure floor and :mod:`experiment.scenario.parts`; the whole document becomes a
:class:`~experiment.scenario.model.Scenario` in :func:`experiment.scenario.model.parse`.
"""
from __future__ import annotations

import difflib
import math
import re
from types import EllipsisType
from typing import Any, Literal, overload

import numpy as np

from agents.controller import Gains
from agents.fdi import ACTIONS as FDI_ACTIONS
from agents.fdi import FdiParams, default_horizon, diameter_steps
from agents.references import (
    CentroidPath,
    CirclePath,
    OffsetFormation,
    StaticPoint,
    Waypoints,
    circle_offsets,
    u_path,
)
from agents.tasks import FloatArray
from experiment.scenario.parts import (
    _ROBOT_FAULT_VECTOR,
    BURST_KEYS,
    FAULT_TABLES,
    LIE_MODES,
    RESILIENCE_MODES,
    ROBOT_FAULT_KINDS,
    ActuatorFault,
    Resilience,
    RobotFault,
    ScenarioError,
)
from topology.graph import Graph, GraphError
from topology.schedule import LINK_FAULT_KINDS, Crash, LinkFault, Schedule

#: Every key each table may hold (for every kind of it), by the table's place with its indices
#: dropped: what a misspelt key is told apart from, and where its nearest valid name comes from.
TABLE_KEYS: dict[str, frozenset[str]] = {
    "": frozenset({"name", "n_agents", "dim", "duration", "dt", "seed", "tolerance", "gains", "topology",
                   "centroid", "formation", "initial", "noise", "faults", "crashes", "actuator_faults",
                   "robot_faults", "world", "fdi", "resilience"}),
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
    "robot_faults[]": frozenset({"agent", "kind", "start", "end", "bias", "rate", "std", "offset", "blocks",
                                     "mode", "accuse", "forge", "excuse", "false_fdi",
                                     "forge_fdi"}),
    "fdi": frozenset({"action", "filter", "threshold_own", "threshold_other", "persistence", "dominance",
                      "arm_after", "give_up", "compensation_gain", "max_compensation", "horizon"}),
    "resilience": frozenset({"mode", "f", "anchor", "threshold", "persistence_s", "authenticated"}),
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

    @overload
    def number(self, key: str, default: float | EllipsisType = ..., positive: bool = ...,
               nonneg: bool = ...) -> float: ...

    @overload
    def number(self, key: str, default: None, positive: bool = ..., nonneg: bool = ...) -> float | None: ...

    def number(self, key: str, default: float | EllipsisType | None = ..., positive: bool = False,
               nonneg: bool = False) -> float | None:
        """The number ``key`` as a float (checked finite, and > 0 or >= 0 if asked); ``default`` when absent
        (None: it may be absent)."""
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

    @overload
    def array(self, key: str, default: None, shape: tuple[int | None, ...] | None = None) -> FloatArray | None: ...

    @overload
    def array(self, key: str, default: Any = ..., shape: tuple[int | None, ...] | None = None) -> FloatArray: ...

    def array(self, key: str, default: Any = ..., shape: tuple[int | None, ...] | None = None
              ) -> FloatArray | None:
        """The array ``key`` as float64 (checked finite, of ``shape`` with None for any length); ``default``
        when absent (None: it may be absent)."""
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


def _formation(t: _Table, n_agents: int, dim: int) -> OffsetFormation:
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


def _initial(t: _Table, n_agents: int, dim: int, seed: int) -> tuple[FloatArray, Literal["zero", "own"]]:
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
    value: int = table.get(key, default, int)
    return value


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


def _robot_ids(ft: _Table, key: str, given: Any, n_agents: int) -> tuple[int, ...]:
    """A non-empty list of distinct robot ids under ``key``."""
    if not isinstance(given, list) or not given or not all(isinstance(b, int) and not isinstance(b, bool)
                                                            for b in given):
        raise ft.err(key, f"must be a non-empty list of robot ids; got {given!r}")
    for b in given:
        if not 1 <= b <= n_agents:
            raise ft.err(key, f"names robot {b}, which does not exist (robots are 1..{n_agents})")
    if len(set(given)) != len(given):
        raise ft.err(key, f"names a robot twice: {given!r}")
    return tuple(given)


def _others(ft: _Table, key: str, liar: int, n_agents: int, does: str) -> tuple[int, ...]:
    """A lie's robot id or list of ids under ``key`` (``false_fdi``, ``forge_fdi``), the liar not among them
    (``does``: what the key makes the liar do, for the error)."""
    given = ft.get(key)
    ids = _robot_ids(ft, key, [given] if isinstance(given, int) and not isinstance(given, bool) else given, n_agents)
    if liar in ids:
        raise ft.err(key, f"names the liar itself (robot {liar}): it {does}")
    return ids


#: The key of each lie mode's parameter (``frozen`` and ``accuse`` take none).
_LIE_PARAM = {"offset": "offset", "drift": "rate", "noise": "std"}


def _resilience(t: _Table, n_agents: int) -> Resilience:
    """``[resilience]``: ``mode`` (required), ``f`` (an integer >= 0 with 2 f < N: the honest robots are a
    majority), ``anchor`` (the trimmed observer's), and the blocklist's detector settings, None when left out
    (computed where they are used)."""
    mode = t.get("mode", kind=str)
    if mode not in RESILIENCE_MODES:
        raise t.err("mode", f"must be one of {', '.join(repr(m) for m in RESILIENCE_MODES)}; got {mode!r}")
    f = _int(t, "f", 1)
    if f < 0:
        raise t.err("f", f"must be an integer >= 0; got {f}")
    if 2 * f >= n_agents:
        raise t.err("f", f"({f}) must be below half the team (N = {n_agents}): the honest robots must be a majority")
    anchor = t.get("anchor", False, bool)
    threshold = t.number("threshold", None, positive=True)
    persistence_s = t.number("persistence_s", None, positive=True)
    authenticated = t.get("authenticated", False, bool)
    t.done()
    return Resilience(mode, f, anchor, threshold, persistence_s, authenticated)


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
    mode = "offset"
    accuse: tuple[int, ...] = ()
    forge: tuple[tuple[int, int], ...] = ()
    excuse: float | None = None
    false_fdi: tuple[int, ...] = ()
    forge_fdi: tuple[int, ...] = ()
    if kind == "noise_burst":
        std = ft.number("std", positive=True)
    elif kind != "lie":
        vector = tuple(ft.array(_ROBOT_FAULT_VECTOR[kind], shape=(dim,)))
    else:
        mode = ft.get("mode", "offset", str)
        if mode not in LIE_MODES:
            raise ft.err("mode", f"must be one of {', '.join(repr(m) for m in LIE_MODES)}; got {mode!r}")
        for m, key in _LIE_PARAM.items():
            if m != mode and key in ft.data:
                raise ft.err(key, f"is not a key of a lie of mode {mode!r} (it takes "
                                  f"{repr(_LIE_PARAM[mode]) if mode in _LIE_PARAM else 'no parameter'})")
        if mode == "noise":
            std = ft.number("std", positive=True)
        elif mode in ("offset", "drift"):
            vector = tuple(ft.array(_LIE_PARAM[mode], shape=(dim,)))
        given = ft.get("blocks", [agent])
        if given == "all":
            blocks = tuple(range(1, n_agents + 1))
        elif isinstance(given, str):
            raise ft.err("blocks", f"must be a non-empty list of robot ids or \"all\"; got {given!r}")
        else:
            blocks = _robot_ids(ft, "blocks", given, n_agents)
        if "forge" in ft.data:
            forge = _forged(ft, ft.get("forge"), agent, n_agents)
        if "false_fdi" in ft.data:
            false_fdi = _others(ft, "false_fdi", agent, n_agents, "announces another robot's exclusion")
        if "forge_fdi" in ft.data:
            forge_fdi = _others(ft, "forge_fdi", agent, n_agents, "forges announcements of another robot's exclusion")
            if n_agents < 3:
                raise ft.err("forge_fdi", f"needs a robot besides the liar and the target to forge an announcer "
                                          f"(N = {n_agents})")
        if "accuse" in ft.data or (mode == "accuse" and not forge and not false_fdi and not forge_fdi):
            accuse = _robot_ids(ft, "accuse", ft.get("accuse"), n_agents)
            if agent in accuse:
                raise ft.err("accuse", f"names the liar itself (robot {agent}): a robot does not accuse itself")
        if "excuse" in ft.data:
            excuse = ft.number("excuse", positive=True)
            if n_agents < 3:
                raise ft.err("excuse", f"needs two robots besides the liar to claim scores for (N = {n_agents})")
    ft.done()
    return RobotFault(agent, start, end, kind, vector, std, blocks, mode, accuse,  # type: ignore[arg-type]
                      forge, excuse, false_fdi, forge_fdi)


def _forged(ft: _Table, given: Any, liar: int, n_agents: int) -> tuple[tuple[int, int], ...]:
    """A lie's ``forge``: a non-empty list of distinct [accuser, accused] pairs of robot ids, the accuser another
    robot than the liar (its own accusations are ``accuse``) and than the accused."""
    def pair(p: Any) -> bool:
        return (isinstance(p, list) and len(p) == 2
                and all(isinstance(b, int) and not isinstance(b, bool) for b in p))
    if not isinstance(given, list) or not given or not all(pair(p) for p in given):
        raise ft.err("forge", f"must be a non-empty list of [accuser, accused] pairs of robot ids; got {given!r}")
    for a, v in given:
        for b in (a, v):
            if not 1 <= b <= n_agents:
                raise ft.err("forge", f"names robot {b}, which does not exist (robots are 1..{n_agents})")
        if a == liar:
            raise ft.err("forge", f"names the liar itself (robot {liar}) as an accuser: its own accusations "
                                  "are 'accuse'")
        if a == v:
            raise ft.err("forge", f"has robot {a} accuse itself: a robot does not accuse itself")
    if len({(a, v) for a, v in given}) != len(given):
        raise ft.err("forge", f"names a pair twice: {given!r}")
    return tuple((a, v) for a, v in given)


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
