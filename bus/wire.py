"""Wire format of every message: msgpack maps with a schema version and a kind.

Floor 3 (the communication contract): bytes in, Python objects out; no Zenoh
session, no clock. ``docs/protocol.md`` is the prose version of this module.

Every message is a msgpack map with at least ``"v"`` (:data:`SCHEMA_VERSION`)
and ``"kind"``. The kinds and their fields:

============  =================================================================
kind          fields (besides ``v`` and ``kind``)
============  =================================================================
estimate      ``id`` int (1-based robot), ``step`` int >= 0, ``t`` float [s],
              ``epoch`` int >= 0, ``shape`` [N, n], ``data`` bytes
              (float64 little-endian, row-major, N n values); optional
              ``fdi`` {``z`` bytes (N float64 >= 0: the sender's z of every
              robot at the step before), ``excl`` bytes (int64 pairs
              [robot, effect step]: the exclusions it knows), and optionally
              ``fhat`` bytes (n float64: its own compensation [m/s])}
fdi           ``id``, ``step``, ``t``, ``event`` "isolated" | "excluded" |
              "compensating" | "recovered", ``target`` int (robot), ``z``
              float >= 0, ``residual`` float >= 0 [m/s]; optional ``fhat``
              [n floats]: one FDI event of the sender's
cmd           ``id``, ``step``, ``t``, ``u`` [n floats] (applied velocity)
pose          ``id``, ``step``, ``t``, ``pos`` [n floats] [m], ``theta`` [rad]
proximity     ``id``, ``step``, ``t``, ``others`` [[j, dx, dy], ...] [m]
tick          ``step``, ``t``
schedule      ``version`` int >= 0, ``tables`` {``faults``, ``crashes``,
              ``actuator_faults``, ``robot_faults``: [entry, ...]}: the fault tables in force,
              in the scenario's schema (orchestrator -> every process)
fault         ``serial`` int (the fault's number in the run), ``event``
              "apply" | "end", ``source`` str,
              ``table`` one of the three, ``entry`` {...}, ``step`` int,
              ``t`` float [s], ``wall`` float [s since the epoch]: one
              applied fault, for the record
control       ``cmd`` "start" | "stop" | "permit"; optional ``t``, ``step``
              (required by permit), ``reason`` str, ``params`` {str: int |
              float | str | bool | None}
request       ``op`` str, ``args`` {str: value}: a panel's request
reply         ``ok`` bool; optional ``reason`` str, ``step`` int, ``data``
              {str: value}: the orchestrator's answer
status        ``id``, ``neighbours`` [ids], ``subscriptions`` [key exprs],
              ``last_step`` int >= 0 or None, ``counters`` {``received`` int,
              ``rejected`` {reason: int}, ``stale`` int, ``missing`` int, and
              optionally ``lost``, ``deadline_missed``, ``queried`` int};
              optional ``latency_us`` {``p50``, ``p99``} float [us] of
              the estimates received (publish to arrival in
              the callback); optional ``fdi`` {``isolated``, ``excluded``
              [ids], ``fhat`` [n floats] or None}
truth         ``step``, ``t``, ``shape`` [N, n], ``data`` bytes (the true
              positions, float64 as in estimate), ``theta`` bytes (N float64
              headings [rad]); world -> recorder, not used by the robots
============  =================================================================

Decoders are strict: a missing, extra or wrong-typed field is an error, ``bool``
is never accepted where an ``int`` is expected, floats must be finite. Every
rejection raises :class:`MessageError` whose :attr:`~MessageError.reason` is one
of :data:`REASONS`, short and stable so it can be used as a counter name.

:func:`decode_estimate` is the hot path and the security boundary (any peer can
publish on a robot's key): it checks the payload size before unpacking and
unpacks with tight msgpack limits, so a hostile payload costs little memory.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final, NamedTuple

import msgpack
import numpy as np

from experiment.scenario import FAULT_TABLES  # the tables of a fault schedule: the scenario's schema owns them

__all__ = [
    "CMD_MAX_BYTES",
    "DEFAULT_MAX_BYTES",
    "ESTIMATE_OVERHEAD_BYTES",
    "KINDS",
    "MAX_STEP_AHEAD",
    "REASONS",
    "SCHEMA_VERSION",
    "Estimate",
    "EstimateFdi",
    "FDI_EVENTS",
    "MessageError",
    "decode",
    "decode_cmd",
    "decode_estimate",
    "decode_pose",
    "encode_cmd",
    "encode_control",
    "encode_estimate",
    "encode_fdi",
    "encode_pose",
    "encode_poses",
    "encode_proximity",
    "encode_status",
    "encode_tick",
    "encode_fault",
    "encode_reply",
    "encode_request",
    "encode_schedule",
    "encode_truth",
    "estimate_max_bytes",
    "FAULT_TABLES",
    "RECORD_TABLES",
    "truth_arrays",
]

SCHEMA_VERSION: Final = 1

KINDS: Final = ("estimate", "cmd", "pose", "proximity", "tick", "schedule", "fault", "control", "status", "truth",
                "request", "reply", "fdi")

#: The events of an ``fdi`` message (``agents.fdi.EVENTS``).
FDI_EVENTS: Final = ("isolated", "excluded", "compensating", "recovered")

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

#: Upper bound of an estimate's bytes besides its data (the map, field names,
#: ints, the float and the bin header take ~60 B; the rest is slack).
ESTIMATE_OVERHEAD_BYTES: Final = 256

#: What an estimate's optional ``fdi`` field may add: z (8 N), exclusions (16 N), fhat (8 n) and the map.
def _fdi_extra(n_agents: int, dim: int) -> int:
    return 24 * n_agents + 8 * dim + 64


#: Default size limit of :func:`decode` for the non-estimate kinds.
DEFAULT_MAX_BYTES: Final = 1 << 20

#: A command is a map of 6 fields and n floats: a few hundred bytes at most.
CMD_MAX_BYTES: Final = 4096

#: A message whose step is more than this far ahead of the receiver's own step
#: is refused (``step_ahead``): no real peer runs that far ahead in lockstep, and
#: a forged far-future step must not push real data out of a receiver's window.
MAX_STEP_AHEAD: Final = 4

_F64: Final = np.dtype("<f8")
_CONTROL_CMDS: Final = frozenset({"start", "stop", "permit"})
_FAULT_EVENTS: Final = frozenset({"apply", "end"})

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
    "estimate": frozenset({"fdi"}),
    "fdi": frozenset({"fhat"}),
    "control": frozenset({"t", "step", "reason", "params"}),
    "status": frozenset({"latency_us", "fdi", "overload"}),
    "reply": frozenset({"reason", "step", "data"}),
}
_COUNTERS: Final = frozenset({"received", "rejected", "stale", "missing"})
_COUNTERS_OPTIONAL: Final = frozenset({"lost", "deadline_missed", "queried", "down"})
_LATENCY_KEYS: Final = frozenset({"p50", "p99"})
_OVERLOAD_KEYS: Final = frozenset({"periods", "missed", "window_share", "worst"})
_ESTIMATE_FIELDS: Final = _REQUIRED["estimate"]
_ESTIMATE_FIELDS_FDI: Final = _ESTIMATE_FIELDS | {"fdi"}

# msgpack limits of an estimate besides the bin: field names are <= 8 chars,
# the only array is `shape`, the map has 8 entries. Some slack so that an extra
# field is reported as "field" rather than "decode".
_EST_MAX_STR: Final = 64
_EST_MAX_ARRAY: Final = 16
_EST_MAX_MAP: Final = 16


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


class Estimate(NamedTuple):
    """A decoded estimate message (a named tuple: a robot makes one per neighbour per period, for a fraction
    of a frozen dataclass's cost).

    Attributes
    ----------
    id : int
        Sender robot id, 1-based.
    step : int
        Sender's step counter.
    t : float
        Sender's time [s].
    epoch : int
        Topology epoch the sender was in.
    array : numpy.ndarray
        Shape (N, n), float64. A **read-only view** of the received bytes (no
        copy); call ``.copy()`` to get a writable array.
    """

    id: int
    step: int
    t: float
    epoch: int
    array: np.ndarray
    fdi: EstimateFdi | None = None


class EstimateFdi(NamedTuple):
    """The optional ``fdi`` field of an estimate (``agents.fdi``): what the sender's detector holds.

    Attributes
    ----------
    z : numpy.ndarray
        (N,) the sender's z of every robot at the step before the estimate's (read-only).
    excl : tuple of (int, int)
        The exclusions it knows: (robot, 1-based; effect step), by robot.
    fhat : numpy.ndarray or None
        (n,) its compensation of its own fault [m/s], when it compensates.
    """

    z: np.ndarray
    excl: tuple[tuple[int, int], ...] = ()
    fhat: np.ndarray | None = None


# ---------------------------------------------------------------------------
# helpers shared by decoders and encoders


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


# ---------------------------------------------------------------------------
# estimate: the hot path


def estimate_max_bytes(n_agents: int, dim: int, fdi: bool = True) -> int:
    """Default size limit of an estimate: ``8 N n + ESTIMATE_OVERHEAD_BYTES``, plus ``24 N + 8 n + 64`` for
    the optional ``fdi`` field unless ``fdi`` is False (a robot of a run without FDI expects none)."""
    return 8 * n_agents * dim + ESTIMATE_OVERHEAD_BYTES + (_fdi_extra(n_agents, dim) if fdi else 0)


_estimate_limit: Final = functools.lru_cache(maxsize=64)(estimate_max_bytes)  # decode_estimate's default, once


_I64: Final = np.dtype("<i8")


def _encode_estimate_fdi(fdi: EstimateFdi, n_agents: int, dim: int) -> dict[str, bytes]:
    z = np.ascontiguousarray(fdi.z, dtype=_F64)
    if z.shape != (n_agents,):
        raise MessageError("shape", f"fdi.z must have {n_agents} values, got shape {z.shape}")
    out = {"z": z.tobytes(), "excl": np.asarray(fdi.excl, dtype=_I64).reshape(-1, 2).tobytes() if fdi.excl else b""}
    if fdi.fhat is not None:
        fhat = np.ascontiguousarray(fdi.fhat, dtype=_F64)
        if fhat.shape != (dim,):
            raise MessageError("shape", f"fdi.fhat must have {dim} values, got shape {fhat.shape}")
        out["fhat"] = fhat.tobytes()
    return out


def _decode_estimate_fdi(value: object, n_agents: int, dim: int) -> EstimateFdi:
    """An estimate's ``fdi`` field, checked: z finite and >= 0, exclusions of robots 1..N at steps >= 0."""
    if type(value) is not dict or not {"z", "excl"} <= value.keys() <= {"z", "excl", "fhat"}:
        raise MessageError("field", f"fdi: expected a map of z, excl and optionally fhat, got {_describe(value)}")
    z, excl, fhat = value["z"], value["excl"], value.get("fhat")
    if type(z) is not bytes or type(excl) is not bytes or (fhat is not None and type(fhat) is not bytes):
        raise MessageError("field", "fdi: z, excl and fhat must be bin")
    if len(z) != 8 * n_agents:
        raise MessageError("shape", f"fdi.z has {len(z)} bytes, expected {8 * n_agents}")
    if len(excl) % 16 or len(excl) > 16 * n_agents:
        raise MessageError("shape", f"fdi.excl has {len(excl)} bytes, not pairs of int64 for at most N robots")
    zs = np.frombuffer(z, dtype=_F64)
    # count_nonzero of a comparison: a third of ndarray.all()'s cost (every robot decodes one per neighbour)
    if np.count_nonzero(np.isfinite(zs)) != n_agents or np.count_nonzero(zs >= 0) != n_agents:
        raise MessageError("nonfinite", "fdi.z must hold finite values >= 0")
    known: tuple[tuple[int, int], ...] = ()
    if excl:  # most estimates carry no exclusion
        pairs = np.frombuffer(excl, dtype=_I64).reshape(-1, 2)
        if not ((pairs[:, 0] >= 1).all() and (pairs[:, 0] <= n_agents).all()):
            raise MessageError("id_range", f"fdi.excl names a robot outside 1..{n_agents}")
        if (pairs[:, 1] < 0).any() or np.unique(pairs[:, 0]).size != pairs.shape[0]:
            raise MessageError("field", "fdi.excl: steps must be >= 0 and each robot named once")
        known = tuple((a, b) for a, b in pairs.tolist())
    comp = None
    if fhat is not None:
        if len(fhat) != 8 * dim:
            raise MessageError("shape", f"fdi.fhat has {len(fhat)} bytes, expected {8 * dim}")
        comp = np.frombuffer(fhat, dtype=_F64)
        if np.count_nonzero(np.isfinite(comp)) != dim:
            raise MessageError("nonfinite", "fdi.fhat contains NaN or inf")
    return EstimateFdi(zs, known, comp)


def encode_estimate(robot_id: int, step: int, t: float, epoch: int, estimate: np.ndarray,
                    fdi: EstimateFdi | None = None) -> bytes:
    """Encode robot `robot_id`'s estimate of all N agents.

    Parameters
    ----------
    robot_id : int
        Sender, 1-based.
    step : int
        Step counter, >= 0.
    t : float
        Time [s].
    epoch : int
        Topology epoch, >= 0.
    estimate : numpy.ndarray
        Shape (N, n), converted to float64.
    fdi : EstimateFdi, optional
        The sender's FDI state (a run with fault detection on).

    Returns
    -------
    bytes
        The msgpack message.

    Raises
    ------
    MessageError
        If an argument would make the message invalid (reason ``"field"``,
        ``"id_range"``, ``"shape"`` or ``"nonfinite"``).
    """
    arr = np.ascontiguousarray(estimate, dtype=_F64)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise MessageError("shape", f"estimate must be (N, n) with N, n >= 1, got {arr.shape}")
    n_agents, dim = arr.shape
    if not (type(robot_id) is int and type(step) is int and type(t) is float and type(epoch) is int
            and 1 <= robot_id <= n_agents and step >= 0 and epoch >= 0 and math.isfinite(t)):
        # anything but plain in-range ints and a finite float: converted and checked with the reasons
        robot_id = _robot("id", _index(robot_id, "id"), n_agents)
        step = _int("step", _index(step, "step"), 0)
        t = _float("t", _num(t, "t"))
        epoch = _int("epoch", _index(epoch, "epoch"), 0)
    msg = {
        "v": SCHEMA_VERSION,
        "kind": "estimate",
        "id": robot_id,
        "step": step,
        "t": t,
        "epoch": epoch,
        "shape": [n_agents, dim],
        "data": arr.tobytes(),
    }
    if np.count_nonzero(np.isfinite(arr)) != arr.size:
        raise MessageError("nonfinite", "estimate contains NaN or inf")
    if fdi is not None:
        msg["fdi"] = _encode_estimate_fdi(fdi, n_agents, dim)
        _decode_estimate_fdi(msg["fdi"], n_agents, dim)  # never emit what a receiver rejects
    return msgpack.packb(msg, use_bin_type=True)


def decode_estimate(
    payload: bytes,
    *,
    sender: int,
    n_agents: int,
    dim: int,
    last_step: int | None = None,
    max_bytes: int | None = None,
) -> Estimate:
    """Decode and validate an estimate received on robot `sender`'s key.

    Checks run in this order, cheapest first: size (before unpacking),
    ``decode``, ``schema``, ``kind``, ``field`` (names and types of all fields),
    ``id_range``, ``sender``, ``shape``, ``step_backwards``, ``nonfinite``
    (``t`` and the data).

    Parameters
    ----------
    payload : bytes
        Received bytes (``sample.payload.to_bytes()``).
    sender : int
        Robot id implied by the key the sample arrived on.
    n_agents, dim : int
        Expected shape (N, n) of the estimate.
    last_step : int or None
        Step of the last accepted estimate from `sender`; a smaller step is
        rejected, an equal one (a duplicate) is accepted.
    max_bytes : int or None
        Size limit; default :func:`estimate_max_bytes` ``(n_agents, dim)``.

    Returns
    -------
    Estimate
        With ``array`` a read-only (N, n) float64 view of the payload.

    Raises
    ------
    MessageError
        With ``reason`` one of :data:`REASONS`.
    TypeError
        If `payload` is not bytes-like (a bug in the caller, not a bad message).
    """
    limit = _estimate_limit(n_agents, dim) if max_bytes is None else max_bytes
    # The short path: a well-formed estimate passes inline checks, a handful of calls in all (a robot decodes
    # one per neighbour per period). It accepts a subset of what the checks below accept; anything else
    # goes through them, so the verdict and the reason are theirs either way.
    if type(payload) is bytes and len(payload) <= limit:
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=limit,
                                  max_str_len=_EST_MAX_STR, max_array_len=_EST_MAX_ARRAY,
                                  max_map_len=_EST_MAX_MAP, max_ext_len=0)
        except Exception:  # noqa: BLE001 - the checks below say what it is
            obj = None
        if type(obj) is dict and ((fields := obj.keys()) == _ESTIMATE_FIELDS or fields == _ESTIMATE_FIELDS_FDI):
            v, rid, step, t, epoch, shape, data = (obj["v"], obj["id"], obj["step"], obj["t"], obj["epoch"],
                                                   obj["shape"], obj["data"])
            if (type(v) is int and v == SCHEMA_VERSION and obj["kind"] == "estimate"
                    and type(rid) is int and rid == sender and 1 <= rid <= n_agents
                    and type(step) is int and step >= 0 and (last_step is None or step >= last_step)
                    and type(epoch) is int and epoch >= 0 and type(t) is float and math.isfinite(t)
                    and type(shape) is list and len(shape) == 2 and type(shape[0]) is int
                    and type(shape[1]) is int and shape[0] == n_agents and shape[1] == dim
                    and type(data) is bytes and len(data) == 8 * n_agents * dim):
                arr = np.frombuffer(data, dtype=_F64)
                if np.count_nonzero(np.isfinite(arr)) == arr.size:
                    fdi = _decode_estimate_fdi(obj["fdi"], n_agents, dim) if "fdi" in obj else None
                    return Estimate(rid, step, t, epoch, arr.reshape(n_agents, dim), fdi)
    _size_check(payload, limit)
    obj = _unpack(payload, limit, max_str=_EST_MAX_STR, max_array=_EST_MAX_ARRAY, max_map=_EST_MAX_MAP)
    _header(obj, "estimate")
    if obj.keys() != _ESTIMATE_FIELDS:
        _check_fields("estimate", obj)
    rid, step, t, epoch = obj["id"], obj["step"], obj["t"], obj["epoch"]
    shape, data = obj["shape"], obj["data"]
    if type(rid) is not int:
        raise MessageError("field", f"id: expected int, got {_describe(rid)}")
    _int("step", step, 0)
    _int("epoch", epoch, 0)
    if type(t) is not float:
        t = _float("t", t)  # an int is accepted; anything else raises "field"
    if type(shape) is not list or len(shape) != 2 or any(type(x) is not int for x in shape):
        raise MessageError("field", f"shape: expected [int, int], got {_describe(shape)}")
    if type(data) is not bytes:
        raise MessageError("field", f"data: expected bin, got {type(data).__name__}")
    if not 1 <= rid <= n_agents:
        raise MessageError("id_range", f"id = {rid} not in 1..{n_agents}")
    if rid != sender:
        raise MessageError("sender", f"id = {rid} on robot {sender}'s key")
    if shape[0] != n_agents or shape[1] != dim:
        raise MessageError("shape", f"shape = {shape}, expected [{n_agents}, {dim}]")
    if len(data) != 8 * n_agents * dim:
        raise MessageError("shape", f"data has {len(data)} bytes, expected {8 * n_agents * dim}")
    if last_step is not None and step < last_step:
        raise MessageError("step_backwards", f"step {step} < last step {last_step}")
    if not math.isfinite(t):
        raise MessageError("nonfinite", f"t = {t}")
    arr = np.frombuffer(data, dtype=_F64).reshape(n_agents, dim)
    # Not `math.isfinite(arr.sum())`: the sum of large finite values overflows
    # (a false rejection, and a RuntimeWarning).
    if not np.isfinite(arr).all():
        raise MessageError("nonfinite", "estimate contains NaN or inf")
    fdi = _decode_estimate_fdi(obj["fdi"], n_agents, dim) if "fdi" in obj else None
    return Estimate(id=rid, step=step, t=t, epoch=epoch, array=arr, fdi=fdi)


# ---------------------------------------------------------------------------
# cmd and pose: the other per-step messages
#
# A well-formed message is taken on a short path of inline checks; anything
# else (and only then) goes through the generic validation, which names the
# problem. The short path accepts a subset of what the generic one accepts, so
# the verdict and the reason are the generic decoder's either way.


def _finite_floats(value: object, dim: int) -> bool:
    return (type(value) is list and len(value) == dim and all(type(x) is float for x in value)
            and all(map(math.isfinite, value)))


def _decode_stamped(payload: bytes, kind: str, vector: str, scalars: tuple[str, ...], *, sender: int,
                    n_agents: int, dim: int, max_bytes: int) -> dict[str, Any]:
    """Decode a ``cmd`` or ``pose`` on robot `sender`'s key: `vector` has `dim` floats, `scalars` are floats."""
    obj = None
    if type(payload) is bytes and len(payload) <= max_bytes:  # _size_check and _unpack, inline
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=max_bytes,
                                  max_str_len=max_bytes, max_array_len=max_bytes, max_map_len=max_bytes // 2,
                                  max_ext_len=0)
        except Exception:  # noqa: BLE001 - _unpack below says what it is
            obj = None
    if obj is None:
        _size_check(payload, max_bytes)
        obj = _unpack(payload, max_bytes, max_str=max_bytes, max_array=max_bytes, max_map=max_bytes // 2)
    if (type(obj) is dict and obj.keys() == _REQUIRED[kind] and type(obj["v"]) is int
            and obj["v"] == SCHEMA_VERSION and obj["kind"] == kind and type(obj["id"]) is int
            and obj["id"] == sender and 1 <= sender <= n_agents and type(obj["step"]) is int and obj["step"] >= 0
            and type(obj["t"]) is float and math.isfinite(obj["t"]) and _finite_floats(obj[vector], dim)
            and all(type(obj[f]) is float and math.isfinite(obj[f]) for f in scalars)):
        return obj
    # The generic path: it names the problem.
    _header(obj, kind)
    _validate(obj, kind, n_agents)
    if obj["id"] != sender:
        raise MessageError("sender", f"id = {obj['id']} on robot {sender}'s key")
    if len(obj[vector]) != dim:
        raise MessageError("shape", f"{vector} has {len(obj[vector])} entries, expected {dim}")
    return obj


def decode_cmd(payload: bytes, *, sender: int, n_agents: int, dim: int,
               max_bytes: int = CMD_MAX_BYTES) -> dict[str, Any]:
    """A command received on robot `sender`'s key: :func:`decode` (kind ``cmd``) plus ``len(u) == dim``.

    Raises
    ------
    MessageError
        As :func:`decode`; ``"shape"`` when ``u`` has not ``dim`` components.
    """
    return _decode_stamped(payload, "cmd", "u", (), sender=sender, n_agents=n_agents, dim=dim, max_bytes=max_bytes)


def decode_pose(payload: bytes, *, sender: int, n_agents: int, dim: int,
                max_bytes: int = DEFAULT_MAX_BYTES) -> dict[str, Any]:
    """A pose received on robot `sender`'s key: :func:`decode` (kind ``pose``) plus ``len(pos) == dim``.

    Raises
    ------
    MessageError
        As :func:`decode`; ``"shape"`` when ``pos`` has not ``dim`` coordinates.
    """
    return _decode_stamped(payload, "pose", "pos", ("theta",), sender=sender, n_agents=n_agents, dim=dim,
                           max_bytes=max_bytes)


# ---------------------------------------------------------------------------
# generic decoder for every kind


def _validate_estimate(obj: dict[str, Any], n_agents: int | None) -> None:
    _int("step", obj["step"], 0)
    _int("epoch", obj["epoch"], 0)
    obj["t"] = _float("t", obj["t"])
    shape = obj["shape"]
    if type(shape) is not list or len(shape) != 2 or any(type(x) is not int for x in shape):
        raise MessageError("field", f"shape: expected [int, int], got {_describe(shape)}")
    if shape[0] < 1 or shape[1] < 1 or (n_agents is not None and shape[0] != n_agents):
        raise MessageError("shape", f"shape = {shape}")
    data = obj["data"]
    if type(data) is not bytes:
        raise MessageError("field", f"data: expected bin, got {type(data).__name__}")
    if len(data) != 8 * shape[0] * shape[1]:
        raise MessageError("shape", f"data has {len(data)} bytes for shape {shape}")
    if not np.isfinite(np.frombuffer(data, dtype=_F64)).all():
        raise MessageError("nonfinite", "estimate contains NaN or inf")
    if "fdi" in obj:
        _decode_estimate_fdi(obj["fdi"], shape[0], shape[1])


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


def _validate_status_fdi(value: object, n_agents: int | None) -> dict[str, Any]:
    if type(value) is not dict or value.keys() != {"isolated", "excluded", "fhat"}:
        raise MessageError("field", f"fdi: expected {{'isolated', 'excluded', 'fhat'}}, got {_describe(value)}")
    out: dict[str, Any] = {}
    for name in ("isolated", "excluded"):
        out[name] = [_robot(f"fdi.{name}[{k}]", j, n_agents) for k, j in enumerate(_list(f"fdi.{name}", value[name]))]
    out["fhat"] = None if value["fhat"] is None else _floats("fdi.fhat", value["fhat"])
    return out


def _validate_stamp(obj: dict[str, Any]) -> None:
    _int("step", obj["step"], 0)
    obj["t"] = _float("t", obj["t"])


def _validate_proximity(obj: dict[str, Any], n_agents: int | None) -> None:
    others = []
    for k, item in enumerate(_list("others", obj["others"])):
        entry = _list(f"others[{k}]", item)
        if len(entry) != 3:
            raise MessageError("field", f"others[{k}]: expected [j, dx, dy]")
        j = _robot(f"others[{k}][0]", entry[0], n_agents)
        if j == obj["id"]:
            raise MessageError("field", f"others[{k}]: robot {j} sees itself")
        others.append([j, _float(f"others[{k}][1]", entry[1]), _float(f"others[{k}][2]", entry[2])])
    obj["others"] = others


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


def _validate_schedule(obj: dict[str, Any]) -> None:
    _int("version", obj["version"], 0)
    obj["tables"] = _validate_tables("tables", obj["tables"])


def _validate_fault(obj: dict[str, Any]) -> None:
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


def _validate_request(obj: dict[str, Any]) -> None:
    if type(obj["op"]) is not str or not obj["op"]:
        raise MessageError("field", f"op: expected a non-empty str, got {_describe(obj['op'])}")
    obj["args"] = _map("args", obj["args"])


def _validate_reply(obj: dict[str, Any]) -> None:
    if type(obj["ok"]) is not bool:
        raise MessageError("field", f"ok: expected bool, got {_describe(obj['ok'])}")
    if "reason" in obj and type(obj["reason"]) is not str:
        raise MessageError("field", f"reason: expected str, got {_describe(obj['reason'])}")
    if "step" in obj:
        _int("step", obj["step"], 0)
    if "data" in obj:
        obj["data"] = _map("data", obj["data"])


def _validate_control(obj: dict[str, Any]) -> None:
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
        if type(over) is not dict or over.keys() != _OVERLOAD_KEYS:
            raise MessageError("field", f"overload: expected {sorted(_OVERLOAD_KEYS)}, got {_describe(over)}")
        for name in ("periods", "missed"):
            _int(f"overload.{name}", over[name], 0)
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


def _validate_truth(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)
    shape = obj["shape"]
    if type(shape) is not list or len(shape) != 2 or any(type(x) is not int for x in shape):
        raise MessageError("field", f"shape: expected [int, int], got {_describe(shape)}")
    if shape[0] < 1 or shape[1] < 1 or (n_agents is not None and shape[0] != n_agents):
        raise MessageError("shape", f"shape = {shape}")
    for name, count in (("data", shape[0] * shape[1]), ("theta", shape[0])):
        value = obj[name]
        if type(value) is not bytes:
            raise MessageError("field", f"{name}: expected bin, got {type(value).__name__}")
        if len(value) != 8 * count:
            raise MessageError("shape", f"{name} has {len(value)} bytes, expected {8 * count}")
        if not np.isfinite(np.frombuffer(value, dtype=_F64)).all():
            raise MessageError("nonfinite", f"truth {name} contains NaN or inf")


def truth_arrays(msg: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, n) and headings (N,) of a decoded ``truth`` message (read-only views)."""
    n_agents, dim = msg["shape"]
    return (np.frombuffer(msg["data"], dtype=_F64).reshape(n_agents, dim),
            np.frombuffer(msg["theta"], dtype=_F64))


def _validate(obj: dict[str, Any], kind: str, n_agents: int | None) -> None:
    _check_fields(kind, obj)
    if "id" in _REQUIRED[kind]:
        _robot("id", obj["id"], n_agents)
    if kind == "estimate":
        _validate_estimate(obj, n_agents)
    elif kind in ("cmd", "pose", "proximity", "tick"):
        _validate_stamp(obj)
        if kind == "cmd":
            obj["u"] = _floats("u", obj["u"])
        elif kind == "pose":
            obj["pos"] = _floats("pos", obj["pos"])
            obj["theta"] = _float("theta", obj["theta"])
        elif kind == "proximity":
            _validate_proximity(obj, n_agents)
    elif kind == "schedule":
        _validate_schedule(obj)
    elif kind == "fault":
        _validate_fault(obj)
    elif kind == "request":
        _validate_request(obj)
    elif kind == "reply":
        _validate_reply(obj)
    elif kind == "control":
        _validate_control(obj)
    elif kind == "truth":
        _validate_truth(obj, n_agents)
    elif kind == "fdi":
        _validate_fdi(obj, n_agents)
    else:
        _validate_status(obj, n_agents)


def decode(
    payload: bytes,
    *,
    kind: str | None = None,
    sender: int | None = None,
    n_agents: int | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> dict[str, Any]:
    """Decode and validate a message of any kind.

    Parameters
    ----------
    payload : bytes
        Received bytes.
    kind : str or None
        If given, any other kind is rejected (reason ``"kind"``).
    sender : int or None
        If given, a message whose ``id`` differs is rejected (``"sender"``); use
        it with the robot id implied by the key (e.g. ``cmd_key(ns, i)``).
    n_agents : int or None
        If given, every robot id in the message must be in 1..N (``"id_range"``)
        and an estimate must have N rows.
    max_bytes : int
        Size limit checked before unpacking. msgpack containers are limited by
        it too; a hostile payload can still expand ~60x in Python objects, so
        keep it small.

    Returns
    -------
    dict
        The message; floats normalized to ``float``. An estimate keeps its raw
        ``data`` bytes (use :func:`decode_estimate` for the array).

    Raises
    ------
    MessageError
        With ``reason`` one of :data:`REASONS`.
    """
    _size_check(payload, max_bytes)
    obj = _unpack(payload, max_bytes, max_str=max_bytes, max_array=max_bytes, max_map=max_bytes // 2)
    found = _header(obj, kind)
    _validate(obj, found, n_agents)
    if sender is not None:
        if "id" not in obj:
            raise MessageError("sender", f"{found} message carries no id")
        if obj["id"] != sender:
            raise MessageError("sender", f"id = {obj['id']} on robot {sender}'s key")
    return obj


# ---------------------------------------------------------------------------
# encoders of the other kinds: each builds the map and runs the decoder's
# validation on it, so an encoder never emits what a decoder would reject.


def _index(value: object, name: str) -> int:
    if isinstance(value, bool):
        raise MessageError("field", f"{name}: expected int, got bool")
    try:
        return operator.index(value)  # accepts numpy integers
    except TypeError:
        raise MessageError("field", f"{name}: expected int, got {_describe(value)}") from None


def _num(value: object, name: str) -> float:
    if isinstance(value, bool):
        raise MessageError("field", f"{name}: expected float, got bool")
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise MessageError("field", f"{name}: expected float, got {_describe(value)}") from None


def _pack(msg: dict[str, Any]) -> bytes:
    _validate(msg, msg["kind"], None)
    return msgpack.packb(msg, use_bin_type=True)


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


# The hot encoders (cmd, pose, tick, truth, every step) check their fields
# inline, with the decoders' rules and reasons, instead of building the map and
# running the generic validation on it: tests/test_wire.py decodes what they emit.


def encode_cmd(robot_id: int, step: int, t: float, u: Sequence[float] | np.ndarray) -> bytes:
    """Encode the velocity command `u` (n floats) robot `robot_id` applied at `step`."""
    rid, k, tf = _stamp(robot_id, step, t)
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "cmd", "id": rid, "step": k, "t": tf, "u": _vector("u", u)},
                         use_bin_type=True)


def encode_pose(robot_id: int, step: int, t: float, pos: Sequence[float] | np.ndarray, theta: float) -> bytes:
    """Encode robot `robot_id`'s measured position `pos` [m] and heading `theta` [rad]."""
    rid, k, tf = _stamp(robot_id, step, t)
    th = _num(theta, "theta")
    if not math.isfinite(th):
        raise MessageError("nonfinite", f"theta = {th}")
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "pose", "id": rid, "step": k, "t": tf,
                          "pos": _vector("pos", pos), "theta": th}, use_bin_type=True)


def encode_poses(step: int, t: float, positions: np.ndarray, theta: np.ndarray) -> list[bytes]:
    """Every robot's pose of one step at once: ``[encode_pose(i, step, t, positions[i-1], theta[i-1]), ...]``.

    The same bytes as N calls of :func:`encode_pose`, with one finiteness check
    and one conversion of the arrays instead of N.
    """
    pos = np.asarray(positions, dtype=_F64)
    th = np.asarray(theta, dtype=_F64)
    if pos.ndim != 2 or pos.shape[1] < 1 or th.shape != (pos.shape[0],):
        raise MessageError("shape", f"positions {pos.shape} and theta {th.shape} do not match")
    _, k, tf = _stamp(1, step, t)
    if not (np.isfinite(pos).all() and np.isfinite(th).all()):
        raise MessageError("nonfinite", "a pose contains NaN or inf")
    pack = msgpack.packb
    return [pack({"v": SCHEMA_VERSION, "kind": "pose", "id": i, "step": k, "t": tf, "pos": p, "theta": h},
                 use_bin_type=True)
            for i, (p, h) in enumerate(zip(pos.tolist(), th.tolist(), strict=True), start=1)]


def encode_proximity(robot_id: int, step: int, t: float, others: Iterable[Sequence[float]]) -> bytes:
    """Encode the robots robot `robot_id` senses: ``others`` = ``[(j, dx, dy), ...]`` [m]."""
    rows = []
    for row in others:
        j, dx, dy = row
        rows.append([_index(j, "others.j"), _num(dx, "others.dx"), _num(dy, "others.dy")])
    return _pack(
        {
            "v": SCHEMA_VERSION,
            "kind": "proximity",
            "id": _index(robot_id, "id"),
            "step": _index(step, "step"),
            "t": _num(t, "t"),
            "others": rows,
        }
    )


def encode_tick(step: int, t: float) -> bytes:
    """Encode the world clock's tick `step` at time `t` [s]."""
    _, k, tf = _stamp(1, step, t)
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "tick", "step": k, "t": tf}, use_bin_type=True)


def encode_schedule(version: int, tables: Mapping[str, Sequence[Mapping[str, Any]]]) -> bytes:
    """The fault tables in force (the scenario's schema), as version ``version`` of the run's schedule."""
    return _pack({"v": SCHEMA_VERSION, "kind": "schedule", "version": _index(version, "version"),
                  "tables": {name: list(entries) for name, entries in tables.items()}})


def encode_fault(fault_id: int, event: str, source: str, table: str, entry: Mapping[str, Any], step: int,
                 t: float, wall: float) -> bytes:
    """One applied fault (``event`` "apply") or its end (``"end"``), for the record."""
    return _pack({"v": SCHEMA_VERSION, "kind": "fault", "serial": _index(fault_id, "serial"), "event": event,
                  "source": source, "table": table, "entry": dict(entry), "step": _index(step, "step"),
                  "t": _num(t, "t"), "wall": _num(wall, "wall")})


def encode_request(op: str, **args: Any) -> bytes:
    """A panel's request ``op`` with its arguments."""
    return _pack({"v": SCHEMA_VERSION, "kind": "request", "op": op, "args": args})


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
    return _pack(msg)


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
    return _pack(msg)


def encode_truth(step: int, t: float, positions: np.ndarray, theta: np.ndarray) -> bytes:
    """Encode the world's true state at `step`: positions (N, n) [m] and headings (N,) [rad]."""
    pos = np.ascontiguousarray(positions, dtype=_F64)
    th = np.ascontiguousarray(theta, dtype=_F64)
    if pos.ndim != 2 or pos.shape[0] < 1 or pos.shape[1] < 1 or th.shape != (pos.shape[0],):
        raise MessageError("shape", f"positions {pos.shape} and theta {th.shape} do not match")
    _, k, tf = _stamp(1, step, t)
    if not np.isfinite(pos).all():
        raise MessageError("nonfinite", "truth data contains NaN or inf")
    if not np.isfinite(th).all():
        raise MessageError("nonfinite", "truth theta contains NaN or inf")
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "truth", "step": k, "t": tf,
                          "shape": [int(pos.shape[0]), int(pos.shape[1])], "data": pos.tobytes(),
                          "theta": th.tobytes()}, use_bin_type=True)


def encode_fdi(robot_id: int, step: int, t: float, event: str, target: int, z: float, residual: float,
               fhat: Sequence[float] | np.ndarray | None = None) -> bytes:
    """Encode one FDI event of robot `robot_id` (``agents.fdi.FdiEvent``) for ``<ns>/agent/<i>/fdi``."""
    rid, k, tt = _stamp(robot_id, step, t)
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": "fdi", "id": rid, "step": k, "t": tt, "event": event,
                           "target": _index(target, "target"), "z": _num(z, "z"),
                           "residual": _num(residual, "residual")}
    if fhat is not None and len(fhat):
        msg["fhat"] = _vector("fhat", fhat)
    return _pack(msg)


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
        msg["overload"] = {"periods": _index(overload["periods"], "overload.periods"),
                           "missed": _index(overload["missed"], "overload.missed"),
                           "window_share": float(overload["window_share"]), "worst": float(overload["worst"])}
    return _pack(msg)
