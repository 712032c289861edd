"""The ``estimate`` message (floor 3): a robot's estimate of every robot, and its optional ``fdi`` and ``res`` fields.

The hot path and the security boundary (any peer can publish on a robot's key): :func:`decode_estimate`
checks the payload size before unpacking and unpacks with tight msgpack limits, so a hostile payload costs
little memory, and takes a well-formed estimate on a short path of inline checks. Every name that path uses
is imported into this module, so it costs no attribute lookup per message.

It may import the standard library, msgpack, numpy and :mod:`bus.wire._base`.
"""

from __future__ import annotations

import functools
import math
import re
import struct
import sys
from typing import Any, Final, NamedTuple

import msgpack
import numpy as np

from bus.wire._base import (
    _BE_F64,
    _F64,
    _I64,
    _PACK_UINT,
    _REQUIRED,
    _UINT,
    SCHEMA_VERSION,
    MessageError,
    _check_fields,
    _describe,
    _float,
    _header,
    _index,
    _int,
    _num,
    _robot,
    _size_check,
    _uint,
    _unpack,
)

#: Upper bound of an estimate's bytes besides its data (the map, field names,
#: ints, the float and the bin header take ~60 B; the rest is slack).
ESTIMATE_OVERHEAD_BYTES: Final = 256


#: What an estimate's optional ``fdi`` field may add: z (8 N), exclusions (16 N) or announcements (24 N (N - 1)),
#: fhat (8 n) and the map.
def _fdi_extra(n_agents: int, dim: int) -> int:
    return 8 * n_agents + max(16 * n_agents, 24 * n_agents * (n_agents - 1)) + 8 * dim + 72


_ESTIMATE_FIELDS: Final = _REQUIRED["estimate"]

_FDI_KEYS: Final = frozenset({"z", "excl", "fhat", "exq", "exs", "exc"})

_ESTIMATE_FIELDS_FDI: Final = _ESTIMATE_FIELDS | {"fdi"}

_ESTIMATE_FIELDS_RES: Final = _ESTIMATE_FIELDS | {"res"}

_ESTIMATE_FIELDS_BOTH: Final = _ESTIMATE_FIELDS | {"fdi", "res"}


#: What an estimate's optional ``res`` field may add: every (accuser, accused) pair once (24 N (N - 1)), the two
#: top scores (32) and the map.
def _res_extra(n_agents: int) -> int:
    return 24 * n_agents * (n_agents - 1) + 32 + 64


# msgpack limits of an estimate besides the bin: field names are <= 8 chars,
# the only array is `shape`, the map has 8 entries. Some slack so that an extra
# field is reported as "field" rather than "decode".
_EST_MAX_STR: Final = 64

_EST_MAX_ARRAY: Final = 16

_EST_MAX_MAP: Final = 16


_LITTLE: Final = sys.byteorder == "little"  # a memoryview cast to "d" reads the wire's little-endian floats


@functools.lru_cache(maxsize=1024)
def _canonical(n_agents: int, dim: int) -> re.Pattern[bytes]:
    """The bytes :func:`encode_estimate` makes of a plain estimate (no ``fdi``, no ``res``) of shape (N, n), up
    to the data: the map of the 8 fields in its order, with the id, the step, t and the epoch as groups (one
    pattern for every sender: a period touches one).
    A payload that matches and has exactly 8 N n bytes after it unpacks to a map :func:`decode_estimate`'s
    checks see as well-formed in every field but the values they check for range (its short path)."""
    data_head = msgpack.packb(bytes(8 * n_agents * dim), use_bin_type=True)[:-8 * n_agents * dim]
    return re.compile(
        re.escape(b"\x88\xa1v" + msgpack.packb(SCHEMA_VERSION) + b"\xa4kind\xa8estimate\xa2id") + _UINT
        + rb"\xa4step" + _UINT + rb"\xa1t\xcb(.{8})\xa5epoch" + _UINT
        + re.escape(b"\xa5shape" + msgpack.packb([n_agents, dim]) + b"\xa4data" + data_head), re.DOTALL)


@functools.lru_cache(maxsize=1024)
def _canonical_parts(robot_id: int, n_agents: int, dim: int) -> tuple[bytes, bytes]:
    """What :func:`encode_estimate` writes of a plain estimate before its step, and between its epoch and its
    data: the bytes ``msgpack.packb`` makes of those fields (tests/test_wire.py checks the whole message)."""
    head = b"\x88\xa1v" + msgpack.packb(SCHEMA_VERSION) + b"\xa4kind\xa8estimate\xa2id" + msgpack.packb(robot_id)
    data_head = msgpack.packb(bytes(8 * n_agents * dim), use_bin_type=True)[:-8 * n_agents * dim]
    return head + b"\xa4step", b"\xa5shape" + msgpack.packb([n_agents, dim]) + b"\xa4data" + data_head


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
    res: EstimateRes | None = None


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
    claims : tuple of (int, int, int)
        With ``[resilience]``'s blocklist (an exclusion then takes F + 1 announcers, ``agents.fdi``): the
        announcements it knows, (announcer, robot, effect step), 1-based, each (announcer, robot) once, sorted
        (``excl`` is then empty).
    sig : tuple of bytes
        Under ``--secure`` with the quorum: each announcement's signature by its announcer, in ``claims``' order
        (:data:`ACCUSATION_SIG_BYTES` each, the accusations' keys under another tag:
        ``bus.security.AccusationSigner.sign(..., what="announcement")``); on the wire ``exs``; empty: unsigned.
    certs : tuple of (int, bytes)
        Under ``--secure`` with the quorum: the announcers' certificates (1-based robot, DER), one per announcer
        of ``claims``; on the wire ``exc``, the records of ``res.cert``.
    """

    z: np.ndarray
    excl: tuple[tuple[int, int], ...] = ()
    fhat: np.ndarray | None = None
    claims: tuple[tuple[int, int, int], ...] = ()
    sig: tuple[bytes, ...] = ()
    certs: tuple[tuple[int, bytes], ...] = ()


class EstimateRes(NamedTuple):
    """The optional ``res`` field of an estimate (``agents.accuse``, ``[resilience]`` blocklist): what the
    sender's accusation detector holds.

    Attributes
    ----------
    acc : tuple of (int, int, int)
        The accusations it knows, (accuser, accused, step), 1-based robots, sorted: its own (accuser = the
        sender) and those it carries on (a flood, as the exclusions of ``fdi``).
    top : ((int, float), (int, float))
        Its two largest scores with their senders (1-based; 0: none), of the step before the estimate's.
    sig : tuple of bytes
        Under ``--secure``: each accusation's signature by its accuser, in ``acc``'s order
        (:data:`ACCUSATION_SIG_BYTES` each, ECDSA P-256 r || s; ``bus.security.AccusationSigner``); empty: unsigned.
    certs : tuple of (int, bytes)
        Under ``--secure``: the accusers' certificates (1-based robot, DER), one per accuser of ``acc``, so that a
        receiver anywhere in the team can check a signature against the CA (``bus.security.AccusationVerifier``).
    """

    acc: tuple[tuple[int, int, int], ...] = ()
    top: tuple[tuple[int, float], tuple[int, float]] = ((0, 0.0), (0, 0.0))
    sig: tuple[bytes, ...] = ()
    certs: tuple[tuple[int, bytes], ...] = ()


#: One accusation's signature on the wire: ECDSA P-256's r and s, 32 bytes each, big-endian.
ACCUSATION_SIG_BYTES: Final = 64

#: The largest certificate an estimate may carry for an accuser (DER) [bytes]; ``formation certs`` mints ~0.6 kB.
MAX_CERT_BYTES: Final = 2048


def estimate_max_bytes(n_agents: int, dim: int, fdi: bool = True, res: bool = False, signed: bool = False) -> int:
    """Default size limit of an estimate: ``8 N n + ESTIMATE_OVERHEAD_BYTES``, plus
    ``8 N + max(16 N, 24 N (N - 1)) + 8 n + 72`` for the optional ``fdi`` field (its exclusions, or with the
    quorum its announcements) unless ``fdi`` is False (a robot of a run without FDI expects none), plus
    ``24 N (N - 1) + 96`` for the optional ``res`` field with ``res`` (a robot of a run with the blocklist),
    plus ``64 N (N - 1) + N (4 + MAX_CERT_BYTES) + 32`` for its signatures and certificates with ``signed``
    (``--secure``), and as much again for the signed announcements of ``fdi`` with ``fdi``, ``res`` and
    ``signed`` (the quorum is on with the blocklist)."""
    return (8 * n_agents * dim + ESTIMATE_OVERHEAD_BYTES + (_fdi_extra(n_agents, dim) if fdi else 0)
            + (_res_extra(n_agents) if res else 0) + (_sig_extra(n_agents) if res and signed else 0)
            + (_sig_extra(n_agents) if fdi and res and signed else 0))


def _sig_extra(n_agents: int) -> int:
    return ACCUSATION_SIG_BYTES * n_agents * (n_agents - 1) + n_agents * (4 + MAX_CERT_BYTES) + 32


_estimate_limit: Final = functools.lru_cache(maxsize=64)(estimate_max_bytes)  # decode_estimate's default, once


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
    if fdi.claims:
        out["exq"] = np.asarray(fdi.claims, dtype=_I64).reshape(-1, 3).tobytes()
    if fdi.sig:
        out["exs"] = b"".join(fdi.sig)
    if fdi.certs:
        out["exc"] = _encode_certs(fdi.certs)
    return out


def _decode_estimate_fdi(value: object, n_agents: int, dim: int) -> EstimateFdi:
    """An estimate's ``fdi`` field, checked: z finite and >= 0, exclusions of robots 1..N at steps >= 0."""
    if type(value) is not dict or not {"z", "excl"} <= value.keys() <= _FDI_KEYS:
        raise MessageError("field", f"fdi: expected a map of z, excl and optionally fhat, exq, exs and exc, got "
                                    f"{_describe(value)}")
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
    claims: tuple[tuple[int, int, int], ...] = ()
    exq = value.get("exq")
    if exq is not None:  # the announcements of a team with the quorum (agents.fdi)
        if type(exq) is not bytes or len(exq) % 24 or len(exq) > 24 * n_agents * max(1, n_agents - 1):
            raise MessageError("shape", "fdi.exq must be bin of int64 triples for at most N (N - 1) pairs")
        triples = np.frombuffer(exq, dtype=_I64).reshape(-1, 3)
        if triples.size and not ((triples[:, :2] >= 1).all() and (triples[:, :2] <= n_agents).all()):
            raise MessageError("id_range", f"fdi.exq names a robot outside 1..{n_agents}")
        if (triples[:, 2] < 0).any() or len({(a, v) for a, v, _ in triples.tolist()}) != triples.shape[0]:
            raise MessageError("field", "fdi.exq: steps must be >= 0 and each (announcer, robot) pair named once")
        claims = tuple((a, v, e) for a, v, e in triples.tolist())
    sigs: tuple[bytes, ...] = ()
    certs: tuple[tuple[int, bytes], ...] = ()
    if "exs" in value or "exc" in value:  # --secure: the announcers' signatures and certificates
        exs, exc = value.get("exs", b""), value.get("exc", b"")
        if type(exs) is not bytes or type(exc) is not bytes:
            raise MessageError("field", "fdi: exs and exc must be bin")
        if "exs" in value:
            w = ACCUSATION_SIG_BYTES
            if len(exs) != w * len(claims):
                raise MessageError("shape", f"fdi.exs has {len(exs)} bytes, expected {w} per announcement "
                                            f"({len(claims)} announcements: {w * len(claims)})")
            sigs = tuple(exs[w * m:w * (m + 1)] for m in range(len(claims)))
        certs = _decode_certs(exc, n_agents, "fdi.exc") if exc else ()
    return EstimateFdi(zs, known, comp, claims, sigs, certs)


def _encode_estimate_res(res: EstimateRes) -> dict[str, bytes]:
    (i1, z1), (i2, z2) = res.top
    acc = np.asarray(res.acc, dtype=_I64).reshape(-1, 3).tobytes() if res.acc else b""
    out = {"acc": acc, "tid": np.asarray([i1, i2], dtype=_I64).tobytes(),
           "tz": np.asarray([z1, z2], dtype=_F64).tobytes()}
    if res.sig:
        out["sig"] = b"".join(res.sig)
    if res.certs:
        out["cert"] = _encode_certs(res.certs)
    return out


def _encode_certs(certs: tuple[tuple[int, bytes], ...]) -> bytes:
    """Records: robot (uint16 BE), length (uint16 BE), DER."""
    return b"".join(struct.pack(">HH", robot, len(der)) + der for robot, der in certs)


def _decode_certs(blob: bytes, n_agents: int, name: str = "res.cert") -> tuple[tuple[int, bytes], ...]:
    """``res.cert`` (or ``fdi.exc``, ``name``): (robot, DER) records, robots 1..N each once, each certificate at
    most MAX_CERT_BYTES."""
    out: list[tuple[int, bytes]] = []
    at = 0
    while at < len(blob):
        if len(blob) - at < 4:
            raise MessageError("shape", f"{name}: a record header is cut at byte {at}")
        robot, size = struct.unpack_from(">HH", blob, at)
        if not 1 <= robot <= n_agents:
            raise MessageError("id_range", f"{name} names a robot outside 1..{n_agents}")
        if not 0 < size <= MAX_CERT_BYTES or at + 4 + size > len(blob):
            raise MessageError("shape", f"{name}: robot {robot}'s certificate has a bad length ({size} bytes)")
        out.append((robot, blob[at + 4:at + 4 + size]))
        at += 4 + size
    if len({r for r, _ in out}) != len(out):
        raise MessageError("field", f"{name}: each robot's certificate must be carried once")
    return tuple(out)


def _decode_estimate_res(value: object, n_agents: int) -> EstimateRes:
    """An estimate's ``res`` field, checked: accusations of robots 1..N by another robot at steps >= 0, each pair
    once; the top scores' senders in 0..N, their scores finite and >= 0."""
    if type(value) is not dict or not {"acc", "tid", "tz"} <= value.keys() <= {"acc", "tid", "tz", "sig", "cert"}:
        raise MessageError("field", f"res: expected a map of acc, tid and tz (and optionally sig and cert), "
                                    f"got {_describe(value)}")
    acc, tid, tz = value["acc"], value["tid"], value["tz"]
    sig, cert = value.get("sig", b""), value.get("cert", b"")
    if any(type(b) is not bytes for b in (acc, tid, tz, sig, cert)):
        raise MessageError("field", "res: acc, tid and tz must be bin (and sig and cert)")
    if len(acc) % 24 or len(acc) > 24 * n_agents * (n_agents - 1):
        raise MessageError("shape", f"res.acc has {len(acc)} bytes, not int64 triples for at most N (N - 1) pairs")
    if len(tid) != 16 or len(tz) != 16:
        raise MessageError("shape", f"res.tid and res.tz must hold 2 values each; got {len(tid)} and {len(tz)} bytes")
    ids = np.frombuffer(tid, dtype=_I64)
    if not ((ids >= 0).all() and (ids <= n_agents).all()):
        raise MessageError("id_range", f"res.tid names a robot outside 0..{n_agents} (0: none)")
    zs = np.frombuffer(tz, dtype=_F64)
    if np.count_nonzero(np.isfinite(zs)) != 2 or np.count_nonzero(zs >= 0) != 2:
        raise MessageError("nonfinite", "res.tz must hold finite values >= 0")
    known: tuple[tuple[int, int, int], ...] = ()
    if acc:  # most estimates carry no accusation
        rows = np.frombuffer(acc, dtype=_I64).reshape(-1, 3)
        who = rows[:, :2]
        if not ((who >= 1).all() and (who <= n_agents).all()):
            raise MessageError("id_range", f"res.acc names a robot outside 1..{n_agents}")
        if (rows[:, 0] == rows[:, 1]).any():
            raise MessageError("field", "res.acc: a robot accuses itself")
        if (rows[:, 2] < 0).any():
            raise MessageError("field", "res.acc: steps must be >= 0")
        if np.unique(rows[:, 0] * (n_agents + 1) + rows[:, 1]).size != rows.shape[0]:
            raise MessageError("field", "res.acc: each (accuser, accused) pair must be named once")
        known = tuple((a, v, s) for a, v, s in rows.tolist())
    sigs: tuple[bytes, ...] = ()
    if "sig" in value:
        if len(sig) != ACCUSATION_SIG_BYTES * len(known):
            raise MessageError("shape", f"res.sig has {len(sig)} bytes, expected {ACCUSATION_SIG_BYTES} per "
                                        f"accusation ({len(known)} accusations: {ACCUSATION_SIG_BYTES * len(known)})")
        w = ACCUSATION_SIG_BYTES
        sigs = tuple(sig[w * m:w * (m + 1)] for m in range(len(known)))
    certs = _decode_certs(cert, n_agents) if cert else ()
    a1, a2 = ids.tolist()
    s1, s2 = zs.tolist()
    return EstimateRes(known, ((a1, s1), (a2, s2)), sigs, certs)


def encode_estimate(robot_id: int, step: int, t: float, epoch: int, estimate: np.ndarray,
                    fdi: EstimateFdi | None = None, res: EstimateRes | None = None) -> bytes:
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
    res : EstimateRes, optional
        The sender's accusations and top scores (a run with the blocklist on).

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
    if fdi is None and res is None:  # a plain estimate: msgpack's bytes of the map, written by parts
        data = arr.tobytes()
        if (not (_LITTLE and math.isfinite(sum(memoryview(data).cast("d"))))
                and np.count_nonzero(np.isfinite(arr)) != arr.size):
            raise MessageError("nonfinite", "estimate contains NaN or inf")  # (a finite sum may overflow)
        head, shape_head = _canonical_parts(robot_id, n_agents, dim)
        return b"".join((head, _PACK_UINT(step), b"\xa1t\xcb", _BE_F64.pack(t), b"\xa5epoch", _PACK_UINT(epoch),
                         shape_head, data))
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
    if res is not None:
        msg["res"] = _encode_estimate_res(res)
        _decode_estimate_res(msg["res"], n_agents)  # never emit what a receiver rejects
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
    (``t`` and the data), then the optional ``fdi`` and ``res`` fields (each names what is wrong).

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
        Size limit; default :func:`estimate_max_bytes` ``(n_agents, dim, fdi=True, res=True, signed=True)``, the
        largest estimate any run sends (what a reader that does not know the run's tables takes: the
        orchestrator, the replay, the live view; a robot passes its own run's limit).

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
    limit = _estimate_limit(n_agents, dim, True, True, True) if max_bytes is None else max_bytes
    # The shortest path: the bytes this module's encoder makes of a plain estimate, matched in one call; only
    # the values are checked (the ranges, the step, finiteness), as the short path below checks them.
    if (type(payload) is bytes and len(payload) <= limit and type(sender) is int and type(n_agents) is int
            and type(dim) is int and 1 <= sender <= n_agents):
        m = _canonical(n_agents, dim).match(payload)
        if m is not None and len(payload) - m.end() == 8 * n_agents * dim:
            ib, kb, tb, eb = m.groups()
            step, t = _uint(kb), _BE_F64.unpack(tb)[0]
            # finite t and data: their sum is (or it overflows, and the checks below decide); summed as
            # Python floats, no numpy call: what a period touches for the first time is what it costs
            if (_uint(ib) == sender and (last_step is None or step >= last_step) and _LITTLE
                    and math.isfinite(t + sum(memoryview(payload)[m.end():].cast("d")))):
                return Estimate(sender, step, t, _uint(eb),
                                np.ndarray((n_agents, dim), dtype=_F64, buffer=payload, offset=m.end()))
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
        if type(obj) is dict and ((fields := obj.keys()) == _ESTIMATE_FIELDS or fields == _ESTIMATE_FIELDS_FDI
                                  or fields == _ESTIMATE_FIELDS_RES or fields == _ESTIMATE_FIELDS_BOTH):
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
                    res = _decode_estimate_res(obj["res"], n_agents) if "res" in obj else None
                    return Estimate(rid, step, t, epoch, arr.reshape(n_agents, dim), fdi, res)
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
    res = _decode_estimate_res(obj["res"], n_agents) if "res" in obj else None
    return Estimate(id=rid, step=step, t=t, epoch=epoch, array=arr, fdi=fdi, res=res)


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
    if "res" in obj:
        _decode_estimate_res(obj["res"], shape[0])
