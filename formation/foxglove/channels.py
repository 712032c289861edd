"""The Foxglove channels' contract: their topics, JSON schemas and message encoders (shared by export and live).

Floor 5 (the application), second rank of ``formation/``: what every channel
of ``foxglove.mcap`` and of the live view is called and how its messages are
built from plain numbers (:mod:`formation.foxglove.export` describes them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from foxglove.messages import Log, LogLevel, Timestamp

__all__ = [
    "COUNTERS_SCHEMA", "DESIRED_TOPIC", "ERRORS_SCHEMA", "ERRORS_TOPIC", "FAULTS_TOPIC", "FDI_EVENTS_TOPIC",
    "FDI_SCHEMA", "FDI_TOPIC", "FRAME", "LINKS_TOPIC", "OUTPUT", "ROBOTS_TOPIC", "errors_json",
    "estimate_topic", "fault_log", "fdi_flags", "fdi_json", "fdi_log", "fold_fdi_flag",
]

#: The file :func:`formation.foxglove.export.export` writes into the run directory by default.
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


def estimate_topic(i: int) -> str:
    """The topic of robot ``i``'s estimate of everyone (1-based): ``/robots/<i>/estimate``."""
    return f"/robots/{int(i)}/estimate"


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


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


def fdi_log(ns: int, text: str, line: int) -> Log:
    """One ``/fdi/events`` message: a WARNING log named ``fdi`` at ``ns`` [ns]."""
    return Log(timestamp=_stamp(ns), level=LogLevel.Warning, message=text, name="fdi", file="fdi.jsonl", line=line)


def fold_fdi_flag(flags: dict[int, str], e: Any, blockers: dict[int, set[int]] | None = None,
                  quorum: int = 1) -> None:
    """Update ``{robot: "isolated" | "excluded" | "blocklisted"}`` with one FDI event (an exclusion stays; a
    recovery ends an isolation), in place: the live view folds its events one by one, :func:`fdi_flags` a run's.

    A ``"blocklisted"`` event (``[resilience]`` blocklist, ``agents.accuse``) is noted in ``blockers``
    (target -> the robots that blocklisted it); the target is flagged ``"blocklisted"`` once ``quorum``
    distinct robots have (F + 1: then at least one honest robot has, so a liar's own view never flags an
    honest robot). An ``"accused"`` event flags nothing."""
    if e.event == "excluded":
        flags[e.target] = "excluded"
    elif e.event == "isolated":
        flags.setdefault(e.target, "isolated")
    elif e.event == "recovered" and flags.get(e.target) == "isolated":
        del flags[e.target]
    elif e.event == "blocklisted" and blockers is not None:
        by = blockers.setdefault(e.target, set())
        by.add(e.observer)
        if len(by) >= quorum:
            flags[e.target] = "blocklisted"


def fdi_flags(events: Iterable[Any], step: int, quorum: int = 1) -> dict[int, str]:
    """``{robot: "isolated" | "excluded" | "blocklisted"}`` for the robots someone isolated or excluded, or
    ``quorum`` robots blocklisted (:func:`fold_fdi_flag`), at or before ``step``."""
    flags: dict[int, str] = {}
    blockers: dict[int, set[int]] = {}
    for e in events:
        if e.step <= step:
            fold_fdi_flag(flags, e, blockers, quorum)
    return flags
