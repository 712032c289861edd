"""The orchestrator's and the panel's messages (floor 3): ``control`` (start, stop, permit), ``request`` (a
panel's) and ``reply`` (the orchestrator's answer).

It may import the standard library, msgpack and :mod:`bus.wire._base`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

from bus.wire._base import (
    SCHEMA_VERSION,
    MessageError,
    _describe,
    _float,
    _index,
    _int,
    _map,
    _num,
    _pack,
)

_CONTROL_CMDS: Final = frozenset({"start", "stop", "permit"})


def _validate_control(obj: dict[str, Any], n_agents: int | None = None) -> None:
    cmd = obj["cmd"]
    if type(cmd) is not str or cmd not in _CONTROL_CMDS:
        raise MessageError("field", f"cmd: expected 'start', 'stop' or 'permit', got {_describe(cmd)}")
    if "t" in obj:
        obj["t"] = _float("t", obj["t"])
    if "step" in obj:
        _int("step", obj["step"], 0)
    elif cmd == "permit":
        raise MessageError("field", "permit: missing 'step'")
    if "reason" in obj and type(obj["reason"]) is not str:
        raise MessageError("field", f"reason: expected str, got {_describe(obj['reason'])}")
    if "params" in obj:
        params = obj["params"]
        if type(params) is not dict:
            raise MessageError("field", f"params: expected map, got {_describe(params)}")
        for key, value in params.items():
            if type(key) is not str:
                raise MessageError("field", f"params: key {_describe(key)} is not a str")
            if type(value) is float:
                _float(f"params[{key!r}]", value)
            elif value is not None and type(value) not in (int, str, bool):
                raise MessageError("field", f"params[{key!r}]: {_describe(value)} not a scalar")


def encode_control(
    cmd: str,
    *,
    t: float | None = None,
    step: int | None = None,
    reason: str | None = None,
    params: Mapping[str, int | float | str | bool | None] | None = None,
) -> bytes:
    """Encode a ``"start"`` or ``"stop"`` command; extra settings go in `params`."""
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": "control", "cmd": cmd}
    if t is not None:
        msg["t"] = _num(t, "t")
    if step is not None:
        msg["step"] = _index(step, "step")
    if reason is not None:
        msg["reason"] = reason
    if params is not None:
        msg["params"] = dict(params)
    return _pack(msg, _validate_control)


def _validate_request(obj: dict[str, Any], n_agents: int | None = None) -> None:
    if type(obj["op"]) is not str or not obj["op"]:
        raise MessageError("field", f"op: expected a non-empty str, got {_describe(obj['op'])}")
    obj["args"] = _map("args", obj["args"])


def encode_request(op: str, **args: Any) -> bytes:
    """A panel's request ``op`` with its arguments."""
    return _pack({"v": SCHEMA_VERSION, "kind": "request", "op": op, "args": args}, _validate_request)


def _validate_reply(obj: dict[str, Any], n_agents: int | None = None) -> None:
    if type(obj["ok"]) is not bool:
        raise MessageError("field", f"ok: expected bool, got {_describe(obj['ok'])}")
    if "reason" in obj and type(obj["reason"]) is not str:
        raise MessageError("field", f"reason: expected str, got {_describe(obj['reason'])}")
    if "step" in obj:
        _int("step", obj["step"], 0)
    if "data" in obj:
        obj["data"] = _map("data", obj["data"])


def encode_reply(ok: bool, *, reason: str | None = None, step: int | None = None,
                 data: Mapping[str, Any] | None = None) -> bytes:
    """The orchestrator's answer to a request: acknowledged (``ok``) or refused with a ``reason``."""
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": "reply", "ok": ok}
    if reason is not None:
        msg["reason"] = reason
    if step is not None:
        msg["step"] = _index(step, "step")
    if data is not None:
        msg["data"] = dict(data)
    return _pack(msg, _validate_reply)
