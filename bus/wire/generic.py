"""The generic decoder (floor 3): :func:`decode` takes a message of any kind through its family's validation.

It may import the standard library and the family modules of :mod:`bus.wire`.
"""

from __future__ import annotations

from typing import Any, Final

from bus.wire._base import (
    DEFAULT_MAX_BYTES,
    MessageError,
    Validator,
    _checked,
    _header,
    _size_check,
    _unpack,
)
from bus.wire.control import _validate_control, _validate_reply, _validate_request
from bus.wire.estimate import _validate_estimate
from bus.wire.faults import _validate_fault, _validate_schedule
from bus.wire.reports import _validate_fdi, _validate_status
from bus.wire.stamped import _validate_cmd, _validate_pose, _validate_proximity, _validate_tick, _validate_truth

#: Each kind's validation (its family's module).
_VALIDATORS: Final[dict[str, Validator]] = {
    "estimate": _validate_estimate,
    "cmd": _validate_cmd,
    "pose": _validate_pose,
    "proximity": _validate_proximity,
    "tick": _validate_tick,
    "schedule": _validate_schedule,
    "fault": _validate_fault,
    "request": _validate_request,
    "reply": _validate_reply,
    "control": _validate_control,
    "truth": _validate_truth,
    "fdi": _validate_fdi,
    "status": _validate_status,
}


def _validate(obj: dict[str, Any], kind: str, n_agents: int | None) -> None:
    _checked(obj, kind, n_agents, _VALIDATORS[kind])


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
