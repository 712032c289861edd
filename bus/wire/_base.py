"""What every message family of the wire format shares (floor 3): the schema version, the kinds and their
field sets, :class:`MessageError` and its reasons, and the checks and conversions the decoders and encoders of
every family use (:mod:`bus.wire` tells the format).

It may import the standard library, msgpack, numpy and ``experiment.scenario`` (the fault tables).
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable, Sequence
from typing import Any, Final, SupportsIndex, cast

import msgpack
import numpy as np

# the tables of a fault schedule: the scenario's schema owns them; re-exported (`as`) for the codecs beside this
from experiment.scenario import FAULT_TABLES as FAULT_TABLES

SCHEMA_VERSION: Final = 1

KINDS: Final = ("estimate", "cmd", "pose", "proximity", "tick", "schedule", "fault", "control", "status", "truth",
                "request", "reply", "fdi")


#: The events of an ``fdi`` message (``agents.fdi.EVENTS``, then ``agents.accuse.EVENTS``).
FDI_EVENTS: Final = ("isolated", "excluded", "compensating", "recovered", "accused", "blocklisted")


#: The tables a ``fault`` record may name: a schedule's, and ``network`` for a fault a panel applied to the
#: real network or containers (``formation panel --backend docker``), recorded but not scheduled.
RECORD_TABLES: Final = (*FAULT_TABLES, "network")


#: Every value :attr:`MessageError.reason` can take.
REASONS: Final = frozenset(
    {
        "too_large",  # payload longer than the limit, rejected before unpacking
        "decode",  # not msgpack, trailing bytes, over a msgpack limit, or not a map
        "schema",  # missing or unsupported "v"
        "kind",  # missing, unknown or unexpected "kind"
        "field",  # missing, extra or wrong-typed field (name in the detail)
        "id_range",  # robot id outside 1..N
        "sender",  # id differs from the robot the key belongs to
        "shape",  # estimate shape != [N, n] or data length mismatch
        "nonfinite",  # NaN or infinity
        "step_backwards",  # step < last accepted step
    }
)


#: Default size limit of :func:`decode` for the non-estimate kinds.
DEFAULT_MAX_BYTES: Final = 1 << 20


#: A message whose step is more than this far ahead of the receiver's own step
#: is refused (``step_ahead``): no real peer runs that far ahead in lockstep, and
#: a forged far-future step must not push real data out of a receiver's window.
MAX_STEP_AHEAD: Final = 4


_F64: Final = np.dtype("<f8")

_I64: Final = np.dtype("<i8")


# Field names per kind; `v` and `kind` are checked before the field sets.
_REQUIRED: Final[dict[str, frozenset[str]]] = {
    "estimate": frozenset({"v", "kind", "id", "step", "t", "epoch", "shape", "data"}),
    "cmd": frozenset({"v", "kind", "id", "step", "t", "u"}),
    "pose": frozenset({"v", "kind", "id", "step", "t", "pos", "theta"}),
    "proximity": frozenset({"v", "kind", "id", "step", "t", "others"}),
    "tick": frozenset({"v", "kind", "step", "t"}),
    "schedule": frozenset({"v", "kind", "version", "tables"}),
    "fault": frozenset({"v", "kind", "serial", "event", "source", "table", "entry", "step", "t", "wall"}),
    "request": frozenset({"v", "kind", "op", "args"}),
    "reply": frozenset({"v", "kind", "ok"}),
    "control": frozenset({"v", "kind", "cmd"}),
    "status": frozenset({"v", "kind", "id", "neighbours", "subscriptions", "last_step", "counters"}),
    "truth": frozenset({"v", "kind", "step", "t", "shape", "data", "theta"}),
    "fdi": frozenset({"v", "kind", "id", "step", "t", "event", "target", "z", "residual"}),
}

_OPTIONAL: Final[dict[str, frozenset[str]]] = {
    "estimate": frozenset({"fdi", "res"}),
    "fdi": frozenset({"fhat"}),
    "control": frozenset({"t", "step", "reason", "params"}),
    "status": frozenset({"latency_us", "fdi", "overload"}),
    "reply": frozenset({"reason", "step", "data"}),
}


class MessageError(ValueError):
    """A message was rejected.

    Parameters
    ----------
    reason : str
        Short stable code, one of :data:`REASONS` (use it as a counter name).
    detail : str
        Human-readable explanation, e.g. the offending field's name.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}" if self.detail else self.reason


def _describe(value: object) -> str:
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def _int(name: str, value: object, minimum: int | None = None) -> int:
    # `type(...) is int` on purpose: rejects bool (an int subclass).
    if type(value) is not int:
        raise MessageError("field", f"{name}: expected int, got {_describe(value)}")
    if minimum is not None and value < minimum:
        raise MessageError("field", f"{name}: must be >= {minimum}, got {value}")
    return value


def _float(name: str, value: object) -> float:
    if type(value) is float:
        out = value
    elif type(value) is int:
        out = float(value)
    else:
        raise MessageError("field", f"{name}: expected float, got {_describe(value)}")
    if not math.isfinite(out):
        raise MessageError("nonfinite", f"{name} = {out}")
    return out


def _robot(name: str, value: object, n_agents: int | None) -> int:
    if type(value) is not int:
        raise MessageError("field", f"{name}: expected int, got {_describe(value)}")
    if value < 1 or (n_agents is not None and value > n_agents):
        bound = f"1..{n_agents}" if n_agents is not None else ">= 1"
        raise MessageError("id_range", f"{name} = {value} not in {bound}")
    return value


def _list(name: str, value: object) -> list[Any]:
    if type(value) is not list:
        raise MessageError("field", f"{name}: expected array, got {_describe(value)}")
    return value


def _floats(name: str, value: object) -> list[float]:
    items = _list(name, value)
    if not items:
        raise MessageError("field", f"{name}: empty")
    return [_float(f"{name}[{k}]", x) for k, x in enumerate(items)]


def _check_fields(kind: str, obj: dict[Any, Any]) -> None:
    required = _REQUIRED[kind]
    keys = obj.keys()
    if keys == required:
        return
    missing = required - keys
    if missing:
        raise MessageError("field", f"{kind}: missing {sorted(missing)}")
    extra = keys - required - _OPTIONAL.get(kind, frozenset())
    if extra:
        raise MessageError("field", f"{kind}: unknown {sorted(map(repr, extra))}")


def _unpack(payload: bytes, limit: int, *, max_str: int, max_array: int, max_map: int) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=limit,
            max_str_len=max_str,
            max_array_len=max_array,
            max_map_len=max_map,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several unrelated types; all mean "decode"
        raise MessageError("decode", f"{type(exc).__name__}: {exc}"[:200]) from None


def _header(obj: object, expected_kind: str | None) -> str:
    if type(obj) is not dict:
        raise MessageError("decode", f"expected a map, got {type(obj).__name__}")
    if "v" not in obj:
        raise MessageError("schema", "missing 'v'")
    v = obj["v"]
    if type(v) is not int or v != SCHEMA_VERSION:
        raise MessageError("schema", f"v = {_describe(v)}, supported: {SCHEMA_VERSION}")
    kind = obj.get("kind")
    if type(kind) is not str or kind not in _REQUIRED:
        raise MessageError("kind", f"unknown kind {_describe(kind)}")
    if expected_kind is not None and kind != expected_kind:
        raise MessageError("kind", f"expected {expected_kind!r}, got {kind!r}")
    return kind


def _size_check(payload: bytes, limit: int) -> None:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise TypeError(f"payload must be bytes-like, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > limit:
        raise MessageError("too_large", f"{size} bytes > limit {limit}")


def _index(value: object, name: str) -> int:
    if isinstance(value, bool):
        raise MessageError("field", f"{name}: expected int, got bool")
    try:
        return operator.index(cast(SupportsIndex, value))  # accepts numpy integers; raises for the rest
    except TypeError:
        raise MessageError("field", f"{name}: expected int, got {_describe(value)}") from None


def _num(value: object, name: str) -> float:
    if isinstance(value, bool):
        raise MessageError("field", f"{name}: expected float, got bool")
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise MessageError("field", f"{name}: expected float, got {_describe(value)}") from None


def _stamp(robot_id: object, step: object, t: object) -> tuple[int, int, float]:
    """An encoder's id (>= 1), step (>= 0) and finite t, with the decoders' reasons."""
    if (type(robot_id) is int and type(step) is int and type(t) is float and robot_id >= 1 and step >= 0
            and math.isfinite(t)):
        return robot_id, step, t  # what every caller passes: no conversion to make
    rid, k, tf = _index(robot_id, "id"), _index(step, "step"), _num(t, "t")
    if rid < 1:
        raise MessageError("id_range", f"id = {rid} not in >= 1")
    if k < 0:
        raise MessageError("field", f"step: must be >= 0, got {k}")
    if not math.isfinite(tf):
        raise MessageError("nonfinite", f"t = {tf}")
    return rid, k, tf


def _vector(name: str, value: Sequence[float] | np.ndarray) -> list[float]:
    """A non-empty list of finite floats from a vector (a float64 array goes through one ``tolist``)."""
    if type(value) is np.ndarray and value.dtype == _F64 and value.ndim == 1:
        out = value.tolist()
    else:
        out = [_num(x, name) for x in np.asarray(value).ravel()]
    if not out:
        raise MessageError("field", f"{name}: empty")
    if not all(map(math.isfinite, out)):
        raise MessageError("nonfinite", f"{name} = {out}")
    return out


def _validate_stamp(obj: dict[str, Any]) -> None:
    _int("step", obj["step"], 0)
    obj["t"] = _float("t", obj["t"])


def _value(name: str, value: object, depth: int = 0) -> object:
    """A plain value of a fault entry or a request: scalar, list, or (in data) nested map."""
    if value is None or type(value) in (bool, int, str):
        return value
    if type(value) is float:
        return _float(name, value)
    if type(value) is list:
        return [_value(f"{name}[{k}]", v, depth) for k, v in enumerate(value)]
    if type(value) is dict and depth < 8:
        return _map(name, value, depth + 1)
    raise MessageError("field", f"{name}: {_describe(value)} is not a plain value")


def _map(name: str, value: object, depth: int = 0) -> dict[str, object]:
    if type(value) is not dict:
        raise MessageError("field", f"{name}: expected map, got {_describe(value)}")
    out = {}
    for key, item in value.items():
        if type(key) is not str:
            raise MessageError("field", f"{name}: key {_describe(key)} is not a str")
        out[key] = _value(f"{name}.{key}", item, depth)
    return out


#: A family's validation of a message whose fields are checked: it normalizes the values in place and raises
#: :class:`MessageError`; ``n_agents`` (or None) bounds the robot ids.
Validator = Callable[[dict[str, Any], "int | None"], None]


def _checked(obj: dict[str, Any], kind: str, n_agents: int | None, validate: Validator) -> None:
    """The generic validation of one kind: field names, the sender's id, then the family's ``validate``."""
    _check_fields(kind, obj)
    if "id" in _REQUIRED[kind]:
        _robot("id", obj["id"], n_agents)
    validate(obj, n_agents)


def _pack(msg: dict[str, Any], validate: Validator) -> bytes:
    """``msg`` packed, once the decoders' validation of its kind (``validate``) passes: an encoder never emits
    what a decoder would reject."""
    _checked(msg, msg["kind"], None, validate)
    return msgpack.packb(msg, use_bin_type=True)


# The byte-level paths of the plain estimate, the command and the pose (bus.wire.estimate, bus.wire.stamped):
#: A msgpack uint (what msgpack packs an int >= 0 as): fixint, or uint 8, 16, 32 or 64, as a regex group.
_UINT: Final = rb"([\x00-\x7f]|\xcc.|\xcd..|\xce.{4}|\xcf.{8})"
#: msgpack's float 64 (after its 0xcb marker): big-endian.
_BE_F64: Final = struct.Struct(">d")
#: An int >= 0 as msgpack.packb packs it, without a Packer a call.
_PACK_UINT: Final = msgpack.Packer().pack


def _uint(b: bytes) -> int:
    """The value of a msgpack uint matched by :data:`_UINT`."""
    return b[0] if len(b) == 1 else int.from_bytes(b[1:], "big")
