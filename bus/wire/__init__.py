"""Wire format of every message: msgpack maps with a schema version and a kind.

Floor 3 (the communication contract): bytes in, Python objects out; no Zenoh
session, no clock. ``docs/protocol.md`` is the prose version of this package.

A package of one module per message family, each family's validator beside
its encoder and decoder, and this facade that re-exports the public names
(``from bus.wire import X``, ``bus.wire.X``), so no importer needs to know
the layout: :mod:`bus.wire._base` (what every family shares: the schema, the
field sets, :class:`MessageError`, the checks), :mod:`~bus.wire.estimate`,
:mod:`~bus.wire.stamped` (cmd, pose, proximity, tick, truth),
:mod:`~bus.wire.reports` (fdi, status), :mod:`~bus.wire.faults` (schedule,
fault), :mod:`~bus.wire.control` (control, request, reply) and
:mod:`~bus.wire.generic` (:func:`decode`, any kind). A package rather than a
facade module beside the family modules, so that ``bus/`` keeps one entry
for the contract.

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
              ``fhat`` bytes (n float64: its own compensation [m/s])};
              optional ``res`` {``acc`` bytes (int64 triples [accuser,
              accused, step]: the accusations it knows), ``tid`` bytes
              (2 int64: the senders of its two largest scores, 0: none),
              ``tz`` bytes (2 float64 >= 0: those scores)}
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
              ``table`` one of :data:`RECORD_TABLES` (a schedule's four tables or
              ``network``), ``entry`` {...}, ``step`` int,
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

# The codec, re-exported as it was when this was one module (tests patch bus.wire.msgpack.unpackb).
import msgpack as msgpack

from bus.wire._base import (
    DEFAULT_MAX_BYTES,
    FAULT_TABLES,
    FDI_EVENTS,
    KINDS,
    MAX_STEP_AHEAD,
    REASONS,
    RECORD_TABLES,
    SCHEMA_VERSION,
    MessageError,
)
from bus.wire.control import encode_control, encode_reply, encode_request
from bus.wire.estimate import (
    _ESTIMATE_FIELDS as _ESTIMATE_FIELDS,  # the field set a property test draws from
)
from bus.wire.estimate import (
    ACCUSATION_SIG_BYTES,
    ESTIMATE_OVERHEAD_BYTES,
    Estimate,
    EstimateFdi,
    EstimateRes,
    decode_estimate,
    encode_estimate,
    estimate_max_bytes,
)
from bus.wire.faults import encode_fault, encode_schedule
from bus.wire.generic import decode
from bus.wire.reports import encode_fdi, encode_status
from bus.wire.stamped import (
    CMD_MAX_BYTES,
    decode_cmd,
    decode_pose,
    encode_cmd,
    encode_pose,
    encode_poses,
    encode_proximity,
    encode_tick,
    encode_truth,
    truth_arrays,
)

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
    "EstimateRes",
    "ACCUSATION_SIG_BYTES",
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
