"""A robot's reports (floor 3): ``fdi`` (one event of its fault detection) and ``status`` (its answer to a
status query: neighbours, subscriptions, counters, latency, FDI state, overload).

It may import the standard library, msgpack, numpy and :mod:`bus.wire._base`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

import numpy as np

from bus.wire._base import (
    FDI_EVENTS,
    SCHEMA_VERSION,
    MessageError,
    _describe,
    _float,
    _floats,
    _index,
    _int,
    _list,
    _num,
    _pack,
    _robot,
    _stamp,
    _validate_stamp,
    _vector,
)

_COUNTERS: Final = frozenset({"received", "rejected", "stale", "missing"})

_COUNTERS_OPTIONAL: Final = frozenset({"lost", "deadline_missed", "queried", "down", "blind"})

_LATENCY_KEYS: Final = frozenset({"p50", "p99"})

_OVERLOAD_KEYS: Final = frozenset({"periods", "missed", "window_share", "worst"})

_OVERLOAD_OPTIONAL: Final = frozenset({"runs", "span"})  # where it missed (bus.overload.MissedPeriods.doc)

#: The most stretches of missed steps a status's ``overload.runs`` may list (bus.overload.MAX_RUNS).
_OVERLOAD_MAX_RUNS: Final = 512


def _validate_fdi(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)
    if obj["event"] not in FDI_EVENTS:
        raise MessageError("field", f"event: expected one of {FDI_EVENTS}, got {_describe(obj['event'])}")
    _robot("target", obj["target"], n_agents)
    for name in ("z", "residual"):
        obj[name] = _float(name, obj[name])
        if obj[name] < 0:
            raise MessageError("field", f"{name}: expected >= 0, got {obj[name]!r}")
    if "fhat" in obj:
        obj["fhat"] = _floats("fhat", obj["fhat"])


def encode_fdi(robot_id: int, step: int, t: float, event: str, target: int, z: float, residual: float,
               fhat: Sequence[float] | np.ndarray | None = None) -> bytes:
    """Encode one FDI event of robot `robot_id` (``agents.fdi.FdiEvent``) for ``<ns>/agent/<i>/fdi``."""
    rid, k, tt = _stamp(robot_id, step, t)
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": "fdi", "id": rid, "step": k, "t": tt, "event": event,
                           "target": _index(target, "target"), "z": _num(z, "z"),
                           "residual": _num(residual, "residual")}
    if fhat is not None and len(fhat):
        msg["fhat"] = _vector("fhat", fhat)
    return _pack(msg, _validate_fdi)


def _validate_status_fdi(value: object, n_agents: int | None) -> dict[str, Any]:
    if type(value) is not dict or value.keys() != {"isolated", "excluded", "fhat"}:
        raise MessageError("field", f"fdi: expected {{'isolated', 'excluded', 'fhat'}}, got {_describe(value)}")
    out: dict[str, Any] = {}
    for name in ("isolated", "excluded"):
        out[name] = [_robot(f"fdi.{name}[{k}]", j, n_agents) for k, j in enumerate(_list(f"fdi.{name}", value[name]))]
    out["fhat"] = None if value["fhat"] is None else _floats("fdi.fhat", value["fhat"])
    return out


def _validate_status(obj: dict[str, Any], n_agents: int | None) -> None:
    obj["neighbours"] = [
        _robot(f"neighbours[{k}]", j, n_agents) for k, j in enumerate(_list("neighbours", obj["neighbours"]))
    ]
    for k, key in enumerate(_list("subscriptions", obj["subscriptions"])):
        if type(key) is not str:
            raise MessageError("field", f"subscriptions[{k}]: expected str, got {_describe(key)}")
    if obj["last_step"] is not None:
        _int("last_step", obj["last_step"], 0)
    counters = obj["counters"]
    if type(counters) is not dict:
        raise MessageError("field", f"counters: expected map, got {_describe(counters)}")
    if not _COUNTERS <= counters.keys() <= _COUNTERS | _COUNTERS_OPTIONAL:
        raise MessageError("field", f"counters: keys {sorted(map(repr, counters))}")
    for name in ("received", "stale", "missing", *(_COUNTERS_OPTIONAL & counters.keys())):
        _int(f"counters.{name}", counters[name], 0)
    if "latency_us" in obj:
        lat = obj["latency_us"]
        if type(lat) is not dict or lat.keys() != _LATENCY_KEYS:
            raise MessageError("field", f"latency_us: expected {{'p50', 'p99'}}, got {_describe(lat)}")
        obj["latency_us"] = {q: _float(f"latency_us.{q}", lat[q]) for q in sorted(_LATENCY_KEYS)}
    if "fdi" in obj:
        obj["fdi"] = _validate_status_fdi(obj["fdi"], n_agents)
    if "overload" in obj:
        over = obj["overload"]
        if type(over) is not dict or not _OVERLOAD_KEYS <= over.keys() <= _OVERLOAD_KEYS | _OVERLOAD_OPTIONAL \
                or len(_OVERLOAD_OPTIONAL & over.keys()) == 1:
            raise MessageError("field", f"overload: expected {sorted(_OVERLOAD_KEYS)} (and both of "
                                        f"{sorted(_OVERLOAD_OPTIONAL)}), got {_describe(over)}")
        for name in ("periods", "missed"):
            _int(f"overload.{name}", over[name], 0)
        if "runs" in over:
            runs = _list("overload.runs", over["runs"])
            if len(runs) > _OVERLOAD_MAX_RUNS:
                raise MessageError("field", f"overload.runs: {len(runs)} stretches, at most {_OVERLOAD_MAX_RUNS}")
            for k, run in enumerate(runs):
                if type(run) is not list or len(run) != 2:
                    raise MessageError("field", f"overload.runs[{k}]: expected [first step, count], got "
                                                f"{_describe(run)}")
                _int(f"overload.runs[{k}][0]", run[0], 0)
                _int(f"overload.runs[{k}][1]", run[1], 1)
            span = _list("overload.span", over["span"])
            if len(span) != 2:
                raise MessageError("field", f"overload.span: expected [first step, newest step], got {span!r}")
            _int("overload.span[0]", span[0], 0)
            _int("overload.span[1]", span[1], 0)
        for name in ("window_share", "worst"):
            if not 0.0 <= _float(f"overload.{name}", over[name]) <= 1.0:
                raise MessageError("field", f"overload.{name} = {over[name]!r}: a share, in [0, 1]")
    rejected = counters["rejected"]
    if type(rejected) is not dict:
        raise MessageError("field", f"counters.rejected: expected map, got {_describe(rejected)}")
    for reason, count in rejected.items():
        if type(reason) is not str:
            raise MessageError("field", f"counters.rejected: key {_describe(reason)}")
        _int(f"counters.rejected[{reason!r}]", count, 0)


def encode_status(
    robot_id: int,
    neighbours: Iterable[int],
    subscriptions: Iterable[str],
    last_step: int | None,
    counters: Mapping[str, Any],
    latency_us: Mapping[str, float] | None = None,
    fdi: Mapping[str, Any] | None = None,
    overload: Mapping[str, Any] | None = None,
) -> bytes:
    """Encode robot `robot_id`'s status reply.

    ``counters`` = ``{"received": int, "rejected": {reason: int}, "stale": int,
    "missing": int}``; ``fdi`` = ``{"isolated": [ids], "excluded": [ids], "fhat": [floats] | None}``.
    """
    norm: dict[Any, Any] = {}
    for key, value in counters.items():
        if key == "rejected" and isinstance(value, Mapping):
            norm[key] = {r: _index(c, f"counters.rejected[{r!r}]") for r, c in value.items()}
        elif key in ("received", "stale", "missing", *_COUNTERS_OPTIONAL):
            norm[key] = _index(value, f"counters.{key}")
        else:
            norm[key] = value  # rejected by the validation below
    msg = {
        "v": SCHEMA_VERSION,
        "kind": "status",
        "id": _index(robot_id, "id"),
        "neighbours": [_index(j, "neighbours") for j in neighbours],
        "subscriptions": list(subscriptions),
        "last_step": None if last_step is None else _index(last_step, "last_step"),
        "counters": norm,
    }
    if latency_us is not None:
        msg["latency_us"] = {q: float(v) for q, v in latency_us.items()}
    if fdi is not None:
        msg["fdi"] = {"isolated": [_index(j, "fdi.isolated") for j in fdi["isolated"]],
                      "excluded": [_index(j, "fdi.excluded") for j in fdi["excluded"]],
                      "fhat": None if fdi.get("fhat") is None else [float(v) for v in fdi["fhat"]]}
    if overload is not None:
        over: dict[str, Any] = {"periods": _index(overload["periods"], "overload.periods"),
                                "missed": _index(overload["missed"], "overload.missed"),
                                "window_share": float(overload["window_share"]), "worst": float(overload["worst"])}
        if "runs" in overload and "span" in overload:
            over["runs"] = [[_index(v, "overload.runs") for v in r] for r in overload["runs"]]
            over["span"] = [_index(v, "overload.span") for v in overload["span"]]
        msg["overload"] = over
    return _pack(msg, _validate_status)
