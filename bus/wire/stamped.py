"""The other per-step messages (floor 3): ``cmd``, ``pose``, ``proximity``, ``tick`` and ``truth``.

A well-formed ``cmd`` or ``pose`` is taken on a short path of inline checks; anything else (and only then)
goes through the generic validation, which names the problem. The short path accepts a subset of what the
generic one accepts, so the verdict and the reason are the generic decoder's either way. The hot encoders
(cmd, pose, tick, truth, every step) check their fields inline, with the decoders' rules and reasons,
instead of building the map and running the generic validation on it: tests/test_wire.py decodes what
they emit.

It may import the standard library, msgpack, numpy and :mod:`bus.wire._base`.
"""

from __future__ import annotations

import functools
import math
import re
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

import msgpack
import numpy as np

from bus.wire._base import (
    _BE_F64,
    _F64,
    _PACK_UINT,
    _REQUIRED,
    _UINT,
    DEFAULT_MAX_BYTES,
    SCHEMA_VERSION,
    MessageError,
    _checked,
    _describe,
    _float,
    _floats,
    _header,
    _index,
    _list,
    _num,
    _pack,
    _robot,
    _size_check,
    _stamp,
    _uint,
    _unpack,
    _validate_stamp,
    _vector,
)

#: A command is a map of 6 fields and n floats: a few hundred bytes at most.
CMD_MAX_BYTES: Final = 4096


def _validate_cmd(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)
    obj["u"] = _floats("u", obj["u"])


def _validate_pose(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)
    obj["pos"] = _floats("pos", obj["pos"])
    obj["theta"] = _float("theta", obj["theta"])


def _validate_tick(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)


def _validate_proximity(obj: dict[str, Any], n_agents: int | None) -> None:
    _validate_stamp(obj)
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


def _finite_floats(value: object, dim: int) -> bool:
    return (type(value) is list and len(value) == dim and all(type(x) is float for x in value)
            and all(map(math.isfinite, value)))


@functools.lru_cache(maxsize=1024)
def _canonical(kind: str, dim: int) -> tuple[re.Pattern[bytes], struct.Struct]:
    """The bytes :func:`encode_cmd` or :func:`encode_pose` make with ``dim`` components, the id and the step a
    group each and the floats (t, the vector, theta) one group; and the struct that unpacks that group.
    A payload that matches in full unpacks to a map whose every field :func:`_decode_stamped`'s checks see
    as well-formed but for the floats' finiteness, which is then all there is left to check."""
    vector = b"\xa1u" if kind == "cmd" else b"\xa3pos"
    tail = b"" if kind == "cmd" else b"\xa5theta\xcb"
    head = (bytes([0x86 if kind == "cmd" else 0x87]) + b"\xa1v" + msgpack.packb(SCHEMA_VERSION) + b"\xa4kind"
            + msgpack.packb(kind) + b"\xa2id")
    floats = rb"\xa1t\xcb.{8}" + re.escape(vector + msgpack.packb([0] * dim)[:-dim]) + rb"(?:\xcb.{8})" * dim
    pattern = (re.escape(head) + _UINT + rb"\xa4step" + _UINT + b"(" + floats + re.escape(tail)
               + (rb".{8}" if tail else b"") + rb")\Z")
    fmt = ">3xd" + f"{len(vector) + len(msgpack.packb([0] * dim)) - dim}x" + "xd" * dim + ("7xd" if tail else "")
    return re.compile(pattern, re.DOTALL), struct.Struct(fmt)


def _decode_stamped(payload: bytes, kind: str, vector: str, scalars: tuple[str, ...], *, sender: int,
                    n_agents: int, dim: int, max_bytes: int) -> dict[str, Any]:
    """Decode a ``cmd`` or ``pose`` on robot `sender`'s key: `vector` has `dim` floats, `scalars` are floats."""
    # The shortest path: the bytes this module's encoders make, matched in one call; only finiteness is left.
    if (type(payload) is bytes and len(payload) <= max_bytes and type(sender) is int and type(dim) is int
            and type(n_agents) is int and 1 <= sender <= n_agents and dim >= 1):
        pattern, layout = _canonical(kind, dim)
        m = pattern.match(payload)
        if m is not None:
            ib, kb, fb = m.groups()
            values = layout.unpack(fb)
            if _uint(ib) == sender and math.isfinite(sum(values)):  # all finite (or the sum overflows: see below)
                step = _uint(kb)
                if kind == "cmd":
                    return {"v": SCHEMA_VERSION, "kind": kind, "id": sender, "step": step, "t": values[0],
                            "u": list(values[1:])}
                return {"v": SCHEMA_VERSION, "kind": kind, "id": sender, "step": step, "t": values[0],
                        "pos": list(values[1:-1]), "theta": values[-1]}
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
    _checked(obj, kind, n_agents, _validate_cmd if kind == "cmd" else _validate_pose)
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


@functools.lru_cache(maxsize=1024)
def _cmd_parts(robot_id: int, dim: int) -> tuple[bytes, bytes, struct.Struct]:
    """What :func:`encode_cmd` writes before the step, between t and the floats of u, and the layout of what
    follows the step: the bytes ``msgpack.packb`` makes of the map (tests/test_wire.py checks the whole
    message)."""
    head = b"\x86\xa1v" + msgpack.packb(SCHEMA_VERSION) + b"\xa4kind\xa3cmd\xa2id" + msgpack.packb(robot_id)
    mid = b"\xa1u" + msgpack.packb([0] * dim)[:-dim]
    return head + b"\xa4step", mid, struct.Struct(f">3sd{len(mid)}s" + "Bd" * dim)


def encode_cmd(robot_id: int, step: int, t: float, u: Sequence[float] | np.ndarray) -> bytes:
    """Encode the velocity command `u` (n floats) robot `robot_id` applied at `step`."""
    rid, k, tf = _stamp(robot_id, step, t)
    values = _vector("u", u)
    head, mid, layout = _cmd_parts(rid, len(values))
    items: list[object] = [b"\xa1t\xcb", tf, mid]
    for v in values:
        items += (0xCB, v)
    return head + _PACK_UINT(k) + layout.pack(*items)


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
    n_agents, dim = pos.shape
    heads, layout = _pose_parts(n_agents, dim)
    common = b"\xa4step" + _PACK_UINT(k) + b"\xa1t\xcb" + _BE_F64.pack(tf)
    pack, mid, tail = layout.pack, _POSE_MID[dim], b"\xa5theta\xcb"
    if dim == 2:
        return [head + common + pack(mid, 0xCB, x, 0xCB, y, tail, h)
                for head, (x, y), h in zip(heads, pos.tolist(), th.tolist(), strict=True)]
    out = []
    for head, p, h in zip(heads, pos.tolist(), th.tolist(), strict=True):
        items: list[object] = [mid]
        for v in p:
            items += (0xCB, v)
        out.append(head + common + pack(*items, tail, h))
    return out


class _PoseMid(dict[int, bytes]):
    """``pos`` and the array header of ``dim`` floats, by ``dim``."""

    def __missing__(self, dim: int) -> bytes:
        got = self[dim] = b"\xa3pos" + msgpack.packb([0] * dim)[:-dim]
        return got


_POSE_MID: Final = _PoseMid()


@functools.lru_cache(maxsize=64)
def _pose_parts(n_agents: int, dim: int) -> tuple[list[bytes], struct.Struct]:
    """What :func:`encode_poses` writes of robot i's pose before its step, for every robot, and the layout of
    the pose's position and heading: the bytes ``msgpack.packb`` makes of the map (tests check the message)."""
    heads = [b"\x87\xa1v" + msgpack.packb(SCHEMA_VERSION) + b"\xa4kind\xa4pose\xa2id" + msgpack.packb(i)
             for i in range(1, n_agents + 1)]
    return heads, struct.Struct(f">{len(_POSE_MID[dim])}s" + "Bd" * dim + "7sd")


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
        },
        _validate_proximity,
    )


def encode_tick(step: int, t: float) -> bytes:
    """Encode the world clock's tick `step` at time `t` [s]."""
    _, k, tf = _stamp(1, step, t)
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "tick", "step": k, "t": tf}, use_bin_type=True)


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
