"""The fault messages (floor 3): ``schedule`` (the fault tables in force) and ``fault`` (one applied fault, for
the record).

It may import the standard library, msgpack and :mod:`bus.wire._base`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final

from bus.wire._base import (
    FAULT_TABLES,
    RECORD_TABLES,
    SCHEMA_VERSION,
    MessageError,
    _describe,
    _float,
    _index,
    _int,
    _list,
    _map,
    _num,
    _pack,
)

_FAULT_EVENTS: Final = frozenset({"apply", "end"})


def _validate_tables(name: str, tables: object) -> dict[str, list[dict[str, object]]]:
    tables = _map(name, tables)
    unknown = set(tables) - set(FAULT_TABLES)
    if unknown:
        raise MessageError("field", f"{name}: unknown table(s) {sorted(unknown)}")
    out = {}
    for table, entries in tables.items():
        rows = _list(f"{name}.{table}", entries)
        if not all(type(row) is dict for row in rows):
            raise MessageError("field", f"{name}.{table}: every entry must be a map")
        out[table] = rows
    return out


def _validate_schedule(obj: dict[str, Any], n_agents: int | None = None) -> None:
    _int("version", obj["version"], 0)
    obj["tables"] = _validate_tables("tables", obj["tables"])


def encode_schedule(version: int, tables: Mapping[str, Sequence[Mapping[str, Any]]]) -> bytes:
    """The fault tables in force (the scenario's schema), as version ``version`` of the run's schedule."""
    return _pack({"v": SCHEMA_VERSION, "kind": "schedule", "version": _index(version, "version"),
                  "tables": {name: list(entries) for name, entries in tables.items()}},
                 _validate_schedule)


def _validate_fault(obj: dict[str, Any], n_agents: int | None = None) -> None:
    _int("serial", obj["serial"], 0)
    _int("step", obj["step"], 0)
    obj["t"] = _float("t", obj["t"])
    obj["wall"] = _float("wall", obj["wall"])
    if obj["event"] not in _FAULT_EVENTS:
        raise MessageError("field", f"event: expected 'apply' or 'end', got {_describe(obj['event'])}")
    if type(obj["source"]) is not str:
        raise MessageError("field", f"source: expected str, got {_describe(obj['source'])}")
    if obj["table"] not in RECORD_TABLES:
        raise MessageError("field", f"table: expected one of {RECORD_TABLES}, got {_describe(obj['table'])}")
    obj["entry"] = _map("entry", obj["entry"])


def encode_fault(fault_id: int, event: str, source: str, table: str, entry: Mapping[str, Any], step: int,
                 t: float, wall: float) -> bytes:
    """One applied fault (``event`` "apply") or its end (``"end"``), for the record."""
    return _pack({"v": SCHEMA_VERSION, "kind": "fault", "serial": _index(fault_id, "serial"), "event": event,
                  "source": source, "table": table, "entry": dict(entry), "step": _index(step, "step"),
                  "t": _num(t, "t"), "wall": _num(wall, "wall")}, _validate_fault)
