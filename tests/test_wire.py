"""Tests of bus.wire: round trips, every rejection reason, fuzzing."""

from __future__ import annotations

import pickle
import re
import time
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus import keys, wire
from bus.wire import (
    REASONS,
    SCHEMA_VERSION,
    Estimate,
    MessageError,
    decode,
    decode_estimate,
    encode_cmd,
    encode_control,
    encode_estimate,
    encode_fault,
    encode_pose,
    encode_proximity,
    encode_reply,
    encode_request,
    encode_schedule,
    encode_status,
    encode_tick,
)

pytestmark = pytest.mark.timeout(30)

N, DIM = 5, 2
X = np.arange(N * DIM, dtype=float).reshape(N, DIM) / 7.0


def _fields(**overrides: Any) -> dict[str, Any]:
    msg: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "kind": "estimate",
        "id": 3,
        "step": 10,
        "t": 0.5,
        "epoch": 1,
        "shape": [N, DIM],
        "data": X.astype("<f8").tobytes(),
    }
    msg.update(overrides)
    return msg


def _raw(drop: tuple[str, ...] = (), **overrides: Any) -> bytes:
    msg = _fields(**overrides)
    for key in drop:
        del msg[key]
    return msgpack.packb(msg, use_bin_type=True)


def _reject(payload: bytes, reason: str, **kwargs: Any) -> MessageError:
    args: dict[str, Any] = {"sender": 3, "n_agents": N, "dim": DIM}
    args.update(kwargs)
    with pytest.raises(MessageError) as info:
        decode_estimate(payload, **args)
    assert info.value.reason == reason, str(info.value)
    assert reason in REASONS
    return info.value


# --- round trips ------------------------------------------------------------


def test_estimate_round_trip() -> None:
    payload = encode_estimate(3, 10, 0.5, 1, X)
    est = decode_estimate(payload, sender=3, n_agents=N, dim=DIM, last_step=9)
    assert isinstance(est, Estimate)
    assert (est.id, est.step, est.t, est.epoch) == (3, 10, 0.5, 1)
    assert est.array.shape == (N, DIM) and est.array.dtype == np.float64
    np.testing.assert_array_equal(est.array, X)
    assert not est.array.flags.writeable  # documented: read-only view
    copy = est.array.copy()
    copy[0, 0] = 1.0  # the documented way to get a writable array


def test_estimate_accepts_numpy_scalars_and_other_dtypes() -> None:
    payload = encode_estimate(np.int64(2), np.int32(0), np.float64(1.25), np.uint8(0), X.T.T)
    est = decode_estimate(payload, sender=2, n_agents=N, dim=DIM)
    assert (est.id, est.step, est.t, est.epoch) == (2, 0, 1.25, 0)
    fortran = np.asfortranarray(X.astype(np.float32))
    est = decode_estimate(encode_estimate(2, 0, 0.0, 0, fortran), sender=2, n_agents=N, dim=DIM)
    np.testing.assert_array_equal(est.array, fortran.astype(np.float64))


def test_estimate_equal_step_is_accepted() -> None:
    est = decode_estimate(_raw(), sender=3, n_agents=N, dim=DIM, last_step=10)
    assert est.step == 10


def test_estimate_via_generic_decode() -> None:
    msg = decode(encode_estimate(3, 10, 0.5, 1, X), kind="estimate", sender=3, n_agents=N)
    assert msg["shape"] == [N, DIM]
    np.testing.assert_array_equal(np.frombuffer(msg["data"], "<f8").reshape(N, DIM), X)


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (
            encode_cmd(2, 7, 0.35, np.array([0.1, -0.2])),
            {"kind": "cmd", "id": 2, "step": 7, "t": 0.35, "u": [0.1, -0.2]},
        ),
        (
            encode_pose(4, 3, 1.0, [1.5, 2], 0.25),
            {"kind": "pose", "id": 4, "step": 3, "t": 1.0, "pos": [1.5, 2.0], "theta": 0.25},
        ),
        (
            encode_proximity(1, 2, 0.1, [(2, 0.5, -0.5), (5, 1.0, 0.0)]),
            {
                "kind": "proximity",
                "id": 1,
                "step": 2,
                "t": 0.1,
                "others": [[2, 0.5, -0.5], [5, 1.0, 0.0]],
            },
        ),
        (encode_tick(0, 0.0), {"kind": "tick", "step": 0, "t": 0.0}),
        (
            encode_schedule(3, {"faults": [{"link": [1, 2], "kind": "drop", "start": 2.5}],
                                "crashes": [{"agent": 2, "at": 1.0, "restart": 2.0, "warm": False}]}),
            {
                "kind": "schedule",
                "version": 3,
                "tables": {"faults": [{"link": [1, 2], "kind": "drop", "start": 2.5}],
                           "crashes": [{"agent": 2, "at": 1.0, "restart": 2.0, "warm": False}]},
            },
        ),
        (
            encode_fault(4, "apply", "panel", "faults", {"link": [1, 2], "kind": "delay", "steps": 3,
                                                          "start": 1.0}, 20, 1.0, 1.7e9),
            {"kind": "fault", "serial": 4, "event": "apply", "source": "panel", "table": "faults",
             "entry": {"link": [1, 2], "kind": "delay", "steps": 3, "start": 1.0}, "step": 20, "t": 1.0,
             "wall": 1.7e9},
        ),
        (
            encode_fault(1000001, "apply", "panel", "network", {"kind": "isolate", "targets": [3], "params": {},
                                                                 "level": "network"}, 200, 10.0, 1.7e9),
            {"kind": "fault", "serial": 1000001, "event": "apply", "source": "panel", "table": "network",
             "entry": {"kind": "isolate", "targets": [3], "params": {}, "level": "network"}, "step": 200,
             "t": 10.0, "wall": 1.7e9},
        ),
        (encode_control("permit", step=50), {"kind": "control", "cmd": "permit", "step": 50}),
        (encode_request("partition", groups=[[1, 2], [3]]),
         {"kind": "request", "op": "partition", "args": {"groups": [[1, 2], [3]]}}),
        (encode_reply(False, reason="robot 9 does not exist"),
         {"kind": "reply", "ok": False, "reason": "robot 9 does not exist"}),
        (encode_reply(True, step=7, data={"robots": {"1": {"down": False}}}),
         {"kind": "reply", "ok": True, "step": 7, "data": {"robots": {"1": {"down": False}}}}),
        (encode_control("stop"), {"kind": "control", "cmd": "stop"}),
        (
            encode_control("start", t=0.0, step=0, reason="go", params={"seed": 42, "dt": 0.02}),
            {
                "kind": "control",
                "cmd": "start",
                "t": 0.0,
                "step": 0,
                "reason": "go",
                "params": {"seed": 42, "dt": 0.02},
            },
        ),
        (
            encode_status(
                3,
                [2, 4],
                ["formation/agent/2/estimate", "formation/agent/4/estimate"],
                None,
                {"received": 10, "rejected": {"sender": 1}, "stale": 0, "missing": 2},
            ),
            {
                "kind": "status",
                "id": 3,
                "neighbours": [2, 4],
                "subscriptions": ["formation/agent/2/estimate", "formation/agent/4/estimate"],
                "last_step": None,
                "counters": {"received": 10, "rejected": {"sender": 1}, "stale": 0, "missing": 2},
            },
        ),
        (
            encode_status(1, [2], [], 7, {"received": 1, "rejected": {}, "stale": 0, "missing": 0},
                          overload={"periods": 40, "missed": 3, "window_share": 0.075, "worst": 0.1}),
            {
                "kind": "status",
                "id": 1,
                "neighbours": [2],
                "subscriptions": [],
                "last_step": 7,
                "counters": {"received": 1, "rejected": {}, "stale": 0, "missing": 0},
                "overload": {"periods": 40, "missed": 3, "window_share": 0.075, "worst": 0.1},
            },
        ),
    ],
    ids=lambda x: x["kind"] if isinstance(x, dict) else "",
)
def test_round_trip_other_kinds(payload: bytes, expected: dict[str, Any]) -> None:
    msg = decode(payload, kind=expected["kind"], n_agents=N)
    assert msg == {"v": SCHEMA_VERSION, **expected}


def test_generic_decode_normalizes_int_floats() -> None:
    raw = msgpack.packb({"v": 1, "kind": "tick", "step": 1, "t": 2})
    msg = decode(raw)
    assert msg["t"] == 2.0 and type(msg["t"]) is float


# --- estimate rejections ----------------------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_random_bytes_rejected(seed: int) -> None:
    payload = np.random.default_rng(seed).bytes(64)
    with pytest.raises(MessageError) as info:
        decode_estimate(payload, sender=3, n_agents=N, dim=DIM)
    assert info.value.reason in {"decode", "schema", "kind"}


@pytest.mark.parametrize("cut", [0, 1, 10, 50, -1])
def test_truncated_rejected(cut: int) -> None:
    payload = encode_estimate(3, 10, 0.5, 1, X)
    _reject(payload[:cut], "decode")


def test_trailing_bytes_rejected() -> None:
    _reject(encode_estimate(3, 10, 0.5, 1, X) + b"\x00", "decode")


@pytest.mark.parametrize("obj", [[1, 2], 3, "estimate", None, b"raw"])
def test_not_a_map_rejected(obj: object) -> None:
    _reject(msgpack.packb(obj, use_bin_type=True), "decode")


def test_non_string_map_key_rejected() -> None:
    _reject(b"\x81\x01\x02", "decode")  # {1: 2}


@pytest.mark.parametrize("v", [0, 2, True, 1.0, "1", None])
def test_wrong_schema_version(v: object) -> None:
    _reject(_raw(v=v), "schema")


def test_missing_schema_version() -> None:
    _reject(_raw(drop=("v",)), "schema")


@pytest.mark.parametrize("kind", ["cmd", "Estimate", "", 1, None])
def test_wrong_kind(kind: object) -> None:
    _reject(_raw(kind=kind), "kind")


def test_missing_kind() -> None:
    _reject(_raw(drop=("kind",)), "kind")


@pytest.mark.parametrize("field", ["id", "step", "t", "epoch", "shape", "data"])
def test_missing_field(field: str) -> None:
    err = _reject(_raw(drop=(field,)), "field")
    assert field in err.detail


def test_extra_field_rejected() -> None:
    err = _reject(_raw(extra=1), "field")
    assert "extra" in err.detail


def test_many_extra_fields_rejected() -> None:
    # Beyond the msgpack map limit it is rejected while unpacking.
    extras = {f"x{k}": k for k in range(40)}
    _reject(_raw(**extras), "decode")


@pytest.mark.parametrize("field", ["id", "step", "epoch"])
def test_bool_is_not_an_int(field: str) -> None:
    err = _reject(_raw(**{field: True}), "field")
    assert field in err.detail


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("id", 3.0),
        ("id", "3"),
        ("step", -1),
        ("step", 1.5),
        ("epoch", -1),
        ("t", "0.5"),
        ("t", True),
        ("t", None),
        ("shape", [N]),
        ("shape", [N, DIM, 1]),
        ("shape", [float(N), DIM]),
        ("shape", [True, DIM]),
        ("shape", "5x2"),
        ("data", list(X.ravel())),
        ("data", "text"),
    ],
)
def test_wrong_field_type(field: str, value: object) -> None:
    err = _reject(_raw(**{field: value}), "field")
    assert field in err.detail


def test_int_time_accepted() -> None:
    assert decode_estimate(_raw(t=2), sender=3, n_agents=N, dim=DIM).t == 2.0


@pytest.mark.parametrize("rid", [0, -1, N + 1, 2**40])
def test_id_out_of_range(rid: int) -> None:
    _reject(_raw(id=rid), "id_range", sender=rid)


def test_sender_mismatch() -> None:
    err = _reject(_raw(id=4), "sender", sender=3)
    assert "4" in err.detail


@pytest.mark.parametrize("shape", [[N + 1, DIM], [N, DIM + 1], [DIM, N], [0, DIM]])
def test_wrong_shape(shape: list[int]) -> None:
    _reject(_raw(shape=shape), "shape")


@pytest.mark.parametrize("nbytes", [0, 8, 8 * N * DIM - 1, 8 * N * DIM + 8])
def test_data_length_mismatch(nbytes: int) -> None:
    _reject(_raw(data=b"\x00" * nbytes), "shape")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_values(bad: float) -> None:
    x = X.copy()
    x[2, 1] = bad
    _reject(_raw(data=x.astype("<f8").tobytes()), "nonfinite")


def test_large_finite_values_overflowing_the_sum_are_accepted() -> None:
    x = np.full((N, DIM), 1.5e308)
    est = decode_estimate(_raw(data=x.tobytes()), sender=3, n_agents=N, dim=DIM)
    np.testing.assert_array_equal(est.array, x)


@pytest.mark.parametrize("t", [float("nan"), float("inf")])
def test_nonfinite_time(t: float) -> None:
    _reject(_raw(t=t), "nonfinite")


def test_step_backwards() -> None:
    _reject(_raw(step=9), "step_backwards", last_step=10)


def test_huge_payload_rejected_without_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    payload = b"\xc6" + (50 * 2**20).to_bytes(4, "big") + bytes(50 * 2**20)  # bin32, 50 MB

    def boom(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("unpackb called on an oversized payload")

    monkeypatch.setattr(wire.msgpack, "unpackb", boom)
    start = time.perf_counter()
    err = _reject(payload, "too_large")
    assert time.perf_counter() - start < 0.05
    assert str(50 * 2**20 + 5) in err.detail


def test_max_bytes_override() -> None:
    payload = encode_estimate(3, 10, 0.5, 1, X)
    _reject(payload, "too_large", max_bytes=len(payload) - 1)
    est = decode_estimate(payload, sender=3, n_agents=N, dim=DIM, max_bytes=len(payload))
    assert est.id == 3


def test_claimed_huge_bin_inside_small_payload() -> None:
    # A bin header claiming 4 GB in a 40-byte payload must not allocate.
    head = msgpack.packb({"v": 1, "kind": "estimate"})[:-1]
    _reject(b"\x88" + head[1:] + b"\xc6\xff\xff\xff\xff", "decode")
    _reject(b"\xdd\xff\xff\xff\xff", "decode")  # array32 claiming 4 G items


def test_memoryview_and_bytearray_payloads() -> None:
    payload = encode_estimate(3, 10, 0.5, 1, X)
    for buf in (bytearray(payload), memoryview(payload)):
        assert decode_estimate(buf, sender=3, n_agents=N, dim=DIM).step == 10


def test_non_bytes_payload_is_a_type_error() -> None:
    with pytest.raises(TypeError):
        decode_estimate("text", sender=3, n_agents=N, dim=DIM)  # type: ignore[arg-type]


def test_message_error_is_value_error_and_pickles() -> None:
    err = MessageError("shape", "shape = [1, 2]")
    assert isinstance(err, ValueError)
    assert str(err) == "shape: shape = [1, 2]"
    back = pickle.loads(pickle.dumps(err))
    assert (back.reason, back.detail) == ("shape", "shape = [1, 2]")


# --- encoder validation -----------------------------------------------------


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ((3, 10, 0.5, 1, X.ravel()), "shape"),
        ((3, 10, 0.5, 1, np.zeros((0, 2))), "shape"),
        ((True, 10, 0.5, 1, X), "field"),
        ((3, False, 0.5, 1, X), "field"),
        ((3, -1, 0.5, 1, X), "field"),
        ((3, 1.0, 0.5, 1, X), "field"),
        ((0, 10, 0.5, 1, X), "id_range"),
        ((N + 1, 10, 0.5, 1, X), "id_range"),
        ((3, 10, float("nan"), 1, X), "nonfinite"),
        ((3, 10, 0.5, 1, np.full((N, DIM), np.inf)), "nonfinite"),
    ],
)
def test_encode_estimate_rejects(args: tuple[Any, ...], reason: str) -> None:
    with pytest.raises(MessageError) as info:
        encode_estimate(*args)
    assert info.value.reason == reason


def test_encoders_reject_invalid_messages() -> None:
    cases = [
        (lambda: encode_cmd(1, 0, 0.0, []), "field"),
        (lambda: encode_cmd(1, 0, 0.0, [float("nan")]), "nonfinite"),
        (lambda: encode_pose(0, 0, 0.0, [0.0, 0.0], 0.0), "id_range"),
        (lambda: encode_proximity(2, 0, 0.0, [(2, 0.0, 0.0)]), "field"),
        (lambda: encode_tick(-1, 0.0), "field"),
        (lambda: encode_schedule(0, {"faults": [["drop"]]}), "field"),  # type: ignore[list-item]
        (lambda: encode_schedule(0, {"links": []}), "field"),
        (lambda: encode_schedule(-1, {}), "field"),
        (lambda: encode_fault(0, "begin", "panel", "faults", {}, 0, 0.0, 0.0), "field"),
        (lambda: encode_fault(0, "apply", "panel", "switches", {}, 0, 0.0, 0.0), "field"),
        (lambda: encode_fault(0, "apply", "panel", "faults", {"p": float("nan")}, 0, 0.0, 0.0), "nonfinite"),
        (lambda: encode_request(""), "field"),
        (lambda: encode_reply(True, step=-1), "field"),
        (lambda: encode_control("permit"), "field"),
        (lambda: encode_control("pause"), "field"),
        (lambda: encode_control("start", params={"x": [1]}), "field"),  # type: ignore[dict-item]
        (lambda: encode_status(1, [], [], 0, {"received": 0}), "field"),
        (lambda: encode_status(1, [], [], 0, {"received": 0, "rejected": {}, "stale": 0, "missing": 0},
                               overload={"periods": 4, "missed": 1, "window_share": 1.5, "worst": 0.0}), "field"),
        (lambda: encode_status(1, [], [], 0, {"received": 0, "rejected": {}, "stale": 0, "missing": 0},
                               overload={"periods": -1, "missed": 0, "window_share": 0.0, "worst": 0.0}), "field"),
        (
            lambda: encode_status(1, [], [], 0, {"received": 0, "rejected": {}, "stale": 0, "missing": 0, "x": 1}),
            "field",
        ),
    ]
    for make, reason in cases:
        with pytest.raises(MessageError) as info:
            make()
        assert info.value.reason == reason, info.value


# --- generic decode rejections ----------------------------------------------


def _pack(**msg: Any) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, **msg}, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "reason", "name"),
    [
        (_pack(kind="cmd", id=1, step=0, t=0.0, u="fast"), "field", "u"),
        (_pack(kind="cmd", id=1, step=0, t=0.0), "field", "u"),
        (_pack(kind="cmd", id=1, step=0, t=0.0, u=[1.0], extra=1), "field", "extra"),
        (_pack(kind="cmd", id=True, step=0, t=0.0, u=[1.0]), "field", "id"),
        (_pack(kind="pose", id=1, step=0, t=0.0, pos=[0.0, 0.0], theta=None), "field", "theta"),
        (_pack(kind="proximity", id=1, step=0, t=0.0, others=[[2, 0.0]]), "field", "others"),
        (_pack(kind="tick", step=0, t=float("inf")), "nonfinite", "t"),
        (_pack(kind="schedule", version=0, tables={"faults": "all"}), "field", "tables.faults"),
        (_pack(kind="schedule", version=0, tables={"faults": [{1: 2}]}), "decode", "map key"),
        (_pack(kind="schedule", version=True, tables={}), "field", "version"),
        (_pack(kind="topology", epoch=0, t=0.0, directed=True, edges=[], dropped=[], loss=[]), "kind", "topology"),
        (_pack(kind="reply", ok=1), "field", "ok"),
        (_pack(kind="control", cmd="start", when=3), "field", "when"),
        (_pack(kind="status", id=1), "field", "counters"),
        (_pack(kind="world"), "kind", "world"),
        (_pack(step=0, t=0.0), "kind", "None"),
    ],
)
def test_generic_decode_rejects(payload: bytes, reason: str, name: str) -> None:
    with pytest.raises(MessageError) as info:
        decode(payload, n_agents=N)
    assert info.value.reason == reason, str(info.value)
    assert name in info.value.detail


def test_generic_decode_kind_and_sender_checks() -> None:
    payload = encode_cmd(2, 0, 0.0, [0.0, 0.0])
    with pytest.raises(MessageError, match="kind"):
        decode(payload, kind="pose")
    with pytest.raises(MessageError) as info:
        decode(payload, sender=3)
    assert info.value.reason == "sender"
    with pytest.raises(MessageError) as info:
        decode(encode_tick(0, 0.0), sender=3)
    assert info.value.reason == "sender"
    with pytest.raises(MessageError) as info:
        decode(payload, max_bytes=len(payload) - 1)
    assert info.value.reason == "too_large"


# --- fuzzing ----------------------------------------------------------------

_FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)

_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=10)
    | st.binary(max_size=100)
)
_objects = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.sampled_from(sorted(wire._ESTIMATE_FIELDS) + ["x"]), inner, max_size=9)
    ),
    max_leaves=20,
)


def _only_message_errors(payload: bytes) -> None:
    for call in (
        lambda: decode_estimate(payload, sender=3, n_agents=N, dim=DIM, last_step=0),
        lambda: decode(payload),
        lambda: decode(payload, n_agents=N, sender=1),
    ):
        try:
            call()
        except MessageError as err:
            assert err.reason in REASONS


@_FUZZ
@given(st.binary(max_size=512))
def test_fuzz_arbitrary_bytes(payload: bytes) -> None:
    _only_message_errors(payload)


@_FUZZ
@given(_objects)
def test_fuzz_arbitrary_msgpack_objects(obj: object) -> None:
    _only_message_errors(msgpack.packb(obj, use_bin_type=True))


@_FUZZ
@given(
    st.dictionaries(st.sampled_from(sorted(wire._ESTIMATE_FIELDS)), _objects, min_size=6, max_size=8).map(
        lambda d: {**_fields(), **d}
    )
)
def test_fuzz_estimate_like_maps(msg: dict[str, Any]) -> None:
    _only_message_errors(msgpack.packb(msg, use_bin_type=True))


@_FUZZ
@given(st.integers(min_value=0), st.integers(min_value=0, max_value=255))
def test_fuzz_byte_flips(position: int, value: int) -> None:
    payload = bytearray(encode_estimate(3, 10, 0.5, 1, X))
    payload[position % len(payload)] = value
    _only_message_errors(bytes(payload))


# --- bus.keys (the keys the messages travel on) --------------------------

_BUILDERS = {
    "estimate": keys.estimate_key,
    "cmd": keys.cmd_key,
    "status": keys.status_key,
    "alive": lambda ns, i: keys.token_key(ns, "alive", keys.agent_role(i)),
    "pose": keys.pose_key,
    "proximity": keys.proximity_key,
}


def test_key_builders() -> None:
    assert keys.estimate_key("formation", 3) == "formation/agent/3/estimate"
    assert keys.cmd_key("f", 1) == "f/agent/1/cmd"
    assert keys.status_key("f", 2) == "f/agent/2/status"
    assert keys.token_key("f", "alive", keys.agent_role(4)) == "f/alive/agent/4"
    assert keys.token_key("f", "done", keys.WORLD_ROLE) == "f/done/world"
    assert keys.token_pattern("f", "ready") == "f/ready/**"
    assert keys.estimate_selector("f", 2, 7) == "f/agent/2/estimate?step=7"
    assert keys.status_pattern("f") == "f/agent/*/status"
    assert keys.truth_key("f") == "f/world/truth"
    assert keys.role_of_token("lab/a", "lab/a/ready/agent/12") == "agent/12"
    assert keys.role_label(keys.role_of_token("f", "f/alive/world")) == "world"
    assert keys.role_label("agent/3") == "robot 3"
    with pytest.raises(ValueError, match="token state"):
        keys.token_key("f", "gone", "world")
    with pytest.raises(ValueError, match="not in namespace"):
        keys.role_of_token("g", "f/alive/world")
    assert keys.pose_key("f", 5) == "f/world/pose/5"
    assert keys.proximity_key("f", 6) == "f/world/proximity/6"
    assert keys.tick_key("f") == "f/world/tick"
    assert keys.schedule_key("f") == "f/schedule" and keys.faults_key("f") == "f/faults"
    assert keys.panel_key("f") == "f/panel" and keys.run_key("f") == "f/run/*"
    assert keys.run_item_key("f", "permit") == "f/run/permit"
    assert keys.pose_selector("f", 2, 9) == "f/world/pose/2?step=9"
    assert keys.control_key("f") == "f/control"
    assert keys.all_key("f") == "f/**"
    assert keys.estimate_key("f", np.int64(7)) == "f/agent/7/estimate"


@pytest.mark.parametrize("kind", sorted(_BUILDERS))
@pytest.mark.parametrize("ns", ["formation", "lab/run-1", "agent", "a/agent/1"])
def test_parse_agent_key_round_trip(kind: str, ns: str) -> None:
    assert keys.parse_agent_key(_BUILDERS[kind](ns, 12)) == (ns, 12, kind)


@pytest.mark.parametrize(
    "key",
    [
        "f/agent/0/estimate",
        "f/agent/01/estimate",
        "f/agent/+1/estimate",
        "f/agent/x/estimate",
        "f/agent/1/other",
        "agent/1/estimate",
        "f/world/tick",
        "f/alive/world",
        "f/agent/*/estimate",
        "f//agent/1/cmd",
        "",
    ],
)
def test_parse_agent_key_rejects(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse_agent_key(key)


@pytest.mark.parametrize(
    ("ns", "problem"),
    [
        ("", "empty"),
        ("a/*", "'*'"),
        ("a$b", "'$'"),
        ("a#b", "'#'"),
        ("a?b", "'?'"),
        ("/a", "leading"),
        ("a/", "trailing"),
        ("a//b", "empty chunk"),
        ("@/a", "@"),
        (3, "str"),
    ],
)
def test_validate_namespace(ns: object, problem: str) -> None:
    with pytest.raises(ValueError, match=re.escape(problem)):
        keys.validate_namespace(ns)  # type: ignore[arg-type]


@pytest.mark.parametrize("rid", [0, -1, True, 1.0, "1"])
def test_key_builders_reject_bad_ids(rid: object) -> None:
    with pytest.raises(ValueError):
        keys.estimate_key("f", rid)  # type: ignore[arg-type]


# --- the per-step fast paths: the generic decoder's verdict, reason for reason ---


def _generic_stamped(payload: bytes, kind: str, sender: int, dim: int, max_bytes: int) -> dict[str, Any]:
    """What the robot and the world did before decode_pose/decode_cmd: decode() plus the length check."""
    msg = decode(payload, kind=kind, sender=sender, n_agents=N, max_bytes=max_bytes)
    name = "u" if kind == "cmd" else "pos"
    if len(msg[name]) != dim:
        raise MessageError("shape", f"{name} has {len(msg[name])} entries")
    return msg


_GOOD = {
    "cmd": {"v": 1, "kind": "cmd", "id": 2, "step": 7, "t": 0.35, "u": [0.5, -0.25]},
    "pose": {"v": 1, "kind": "pose", "id": 2, "step": 7, "t": 0.35, "pos": [1.0, 2.0], "theta": 0.1},
}
_MUTATIONS: list[tuple[str, Any]] = [
    ("v", 2), ("v", True), ("v", 1.0), ("kind", "tick"), ("kind", None), ("id", 3), ("id", 0), ("id", N + 1),
    ("id", True), ("id", 2.0), ("step", -1), ("step", True), ("step", 1.5), ("t", 1), ("t", float("nan")),
    ("t", "0"), ("t", float("inf")), ("theta", 0), ("theta", float("nan")), ("theta", None), ("u", [1.0]),
    ("u", [1, 2]), ("u", [1.0, float("nan")]), ("u", []), ("u", [True, 1.0]), ("u", "ab"), ("u", [1.0, 2.0, 3.0]),
    ("pos", [1.0]), ("pos", [0, 0]), ("pos", [float("inf"), 0.0]), ("pos", []), ("pos", None), ("extra", 1),
]


@pytest.mark.parametrize("kind", ["cmd", "pose"])
@pytest.mark.parametrize("mutation", [*_MUTATIONS, ("drop", "t"), ("drop", "v"), ("drop", "u"), ("drop", "pos")],
                         ids=repr)
def test_fast_decoders_agree_with_the_generic_one(kind: str, mutation: tuple[str, Any]) -> None:
    fast = wire.decode_cmd if kind == "cmd" else wire.decode_pose
    limit = wire.CMD_MAX_BYTES if kind == "cmd" else wire.DEFAULT_MAX_BYTES
    obj = dict(_GOOD[kind])
    field, value = mutation
    if field == "drop":
        obj.pop(value, None)
    elif field in obj or field == "extra":
        obj[field] = value
    payloads = [msgpack.packb(obj, use_bin_type=True), b"\xc1", msgpack.packb([1, 2]), b"x" * (limit + 1)]
    for payload in payloads:
        try:
            expected: Any = _generic_stamped(payload, kind, 2, DIM, limit)
        except MessageError as exc:
            expected = exc.reason
        try:
            got: Any = fast(payload, sender=2, n_agents=N, dim=DIM)
        except MessageError as exc:
            got = exc.reason
        assert got == expected, (obj, payload[:20])


_GOOD_ESTIMATE = {"v": 1, "kind": "estimate", "id": 2, "step": 7, "t": 0.35, "epoch": 0, "shape": [N, DIM],
                  "data": np.arange(N * DIM, dtype="<f8").tobytes()}
_ESTIMATE_MUTATIONS: list[tuple[str, Any]] = [
    ("v", 2), ("v", True), ("v", 1.0), ("kind", "cmd"), ("kind", None), ("kind", b"estimate"), ("id", 3),
    ("id", 0), ("id", N + 1), ("id", True), ("id", 2.0), ("step", -1), ("step", True), ("step", 1.5),
    ("step", 5), ("t", 1), ("t", float("nan")), ("t", "0"), ("t", float("inf")), ("epoch", -1),
    ("epoch", True), ("epoch", 0.0), ("shape", [N, DIM + 1]), ("shape", [N - 1, DIM]), ("shape", [True, DIM]),
    ("shape", [float(N), DIM]), ("shape", [N]), ("shape", (N, DIM)), ("shape", None),
    ("data", b"\x00" * (8 * N * DIM - 8)), ("data", "x" * (8 * N * DIM)), ("data", [0.0] * (N * DIM)),
    ("data", np.full(N * DIM, np.inf).tobytes()), ("data", np.r_[np.nan, np.zeros(N * DIM - 1)].tobytes()),
    ("data", np.full(N * DIM, 1e308).tobytes()), ("extra", 1), ("fdi", None), ("fdi", {"z": b"", "excl": b""}),
    ("fdi", {"z": np.zeros(N).tobytes(), "excl": b""}), ("fdi", {"z": np.full(N, -1.0).tobytes(), "excl": b""}),
    ("res", None), ("res", {"acc": b"", "tid": np.zeros(2, "<i8").tobytes(), "tz": np.zeros(2).tobytes()}),
    ("res", {"acc": np.array([[1, 3, 7]], "<i8").tobytes(), "tid": np.array([3, 0], "<i8").tobytes(),
             "tz": np.array([2.5, 0.0]).tobytes()}),
    ("res", {"acc": np.array([[1, 1, 7]], "<i8").tobytes(), "tid": np.zeros(2, "<i8").tobytes(),
             "tz": np.zeros(2).tobytes()}),
]


@pytest.mark.parametrize("mutation", [*_ESTIMATE_MUTATIONS, ("drop", "t"), ("drop", "v"), ("drop", "data"),
                                      ("drop", "shape")], ids=repr)
def test_the_estimate_short_path_agrees_with_the_checks(mutation: tuple[str, Any]) -> None:
    """decode_estimate's inline checks accept a subset of what its checks accept: the verdict (and the
    reason) is the checks' for every payload. A bytearray payload skips the short path."""
    obj = dict(_GOOD_ESTIMATE)
    field, value = mutation
    if field == "drop":
        obj.pop(value, None)
    else:
        obj[field] = value
    limit = wire.estimate_max_bytes(N, DIM)
    payloads = [msgpack.packb(obj, use_bin_type=True), b"\xc1", msgpack.packb([1, 2]), b"x" * (limit + 1)]
    for payload in payloads:
        outcomes = []
        for as_given in (payload, bytearray(payload)):
            try:
                est = wire.decode_estimate(as_given, sender=2, n_agents=N, dim=DIM, last_step=6)
                outcomes.append((est.id, est.step, est.t, est.epoch, est.array.tolist(),
                                 None if est.fdi is None else (est.fdi.z.tolist(), est.fdi.excl), est.res))
            except MessageError as exc:
                outcomes.append(exc.reason)
        assert outcomes[0] == outcomes[1], (mutation, payload[:20])


def test_encode_poses_is_every_encode_pose() -> None:
    pos, theta = X * 3.0, np.linspace(-3.0, 3.0, N)
    assert wire.encode_poses(4, 0.2, pos, theta) == [encode_pose(i + 1, 4, 0.2, pos[i], float(theta[i]))
                                                     for i in range(N)]
    for i, payload in enumerate(wire.encode_poses(4, 0.2, pos, theta)):
        msg = wire.decode_pose(payload, sender=i + 1, n_agents=N, dim=DIM)
        assert msg["pos"] == pos[i].tolist() and msg["theta"] == theta[i]
    bad = pos.copy()
    bad[1, 0] = np.nan
    with pytest.raises(MessageError, match="nonfinite"):
        wire.encode_poses(4, 0.2, bad, theta)
    with pytest.raises(MessageError, match="shape"):
        wire.encode_poses(4, 0.2, pos, theta[:-1])
    with pytest.raises(MessageError, match="field"):
        wire.encode_poses(-1, 0.2, pos, theta)


def test_hot_encoders_emit_what_the_decoders_accept() -> None:
    u = np.array([0.5, -0.25])
    assert wire.decode_cmd(encode_cmd(2, 7, 0.35, u), sender=2, n_agents=N, dim=DIM) == {**_GOOD["cmd"]}
    assert wire.decode_cmd(encode_cmd(2, 7, 0.35, [0.5, -0.25]), sender=2, n_agents=N, dim=DIM) == _GOOD["cmd"]
    assert decode(encode_tick(np.int64(3), 0.15)) == {"v": 1, "kind": "tick", "step": 3, "t": 0.15}
    truth = decode(wire.encode_truth(3, 0.15, X, np.zeros(N)), n_agents=N)
    assert np.array_equal(wire.truth_arrays(truth)[0], X)
    for make, reason in [
        (lambda: encode_cmd(2, 7, 0.35, u[:0]), "field"),
        (lambda: encode_cmd(2, 7, float("inf"), u), "nonfinite"),
        (lambda: encode_cmd(True, 7, 0.35, u), "field"),
        (lambda: encode_cmd(2, 7.5, 0.35, u), "field"),
        (lambda: encode_pose(2, 7, 0.35, [1.0, 2.0], float("nan")), "nonfinite"),
        (lambda: encode_pose(2, 7, 0.35, ["a", 2.0], 0.0), "field"),
        (lambda: wire.encode_truth(3, 0.15, X, np.full(N, np.inf)), "nonfinite"),
        (lambda: wire.encode_truth(3, 0.15, X[:0], np.zeros(0)), "shape"),
    ]:
        with pytest.raises(MessageError) as info:
            make()
        assert info.value.reason == reason, info.value


_NO_TOP = ((0, 0.0), (0, 0.0))


def test_an_estimate_carries_accusations_and_top_scores_and_a_bad_one_is_named() -> None:
    res = wire.EstimateRes(((1, 3, 40), (2, 3, 41), (3, 2, 39)), ((3, 4.5), (1, 0.25)))
    payload = wire.encode_estimate(2, 42, 2.1, 0, X, res=res)
    limit = wire.estimate_max_bytes(N, DIM, fdi=False, res=True)
    assert len(payload) <= limit
    est = wire.decode_estimate(payload, sender=2, n_agents=N, dim=DIM, max_bytes=limit)
    assert est.res == res and est.fdi is None
    both = wire.encode_estimate(2, 42, 2.1, 0, X, wire.EstimateFdi(np.zeros(N)), wire.EstimateRes((), _NO_TOP))
    got = wire.decode_estimate(both, sender=2, n_agents=N, dim=DIM, max_bytes=limit + 1000)
    assert got.res == wire.EstimateRes((), _NO_TOP) and got.fdi is not None
    # every pair of robots once: the most an estimate carries fits the limit
    every = tuple((a, v, 7) for a in range(1, N + 1) for v in range(1, N + 1) if a != v)
    assert len(wire.encode_estimate(2, 42, 2.1, 0, X, res=wire.EstimateRes(every, _NO_TOP))) <= limit
    bad = [(((0, 3, 1),), _NO_TOP, "id_range", "res.acc names a robot outside 1..5"),
           (((1, N + 1, 1),), _NO_TOP, "id_range", "res.acc names a robot outside 1..5"),
           (((2, 2, 1),), _NO_TOP, "field", "res.acc: a robot accuses itself"),
           (((2, 3, -1),), _NO_TOP, "field", "res.acc: steps must be >= 0"),
           (((2, 3, 1), (2, 3, 4)), _NO_TOP, "field", "res.acc: each (accuser, accused) pair must be named once"),
           ((), ((N + 1, 1.0), (0, 0.0)), "id_range", "res.tid names a robot outside 0..5 (0: none)"),
           ((), ((1, -1.0), (0, 0.0)), "nonfinite", "res.tz must hold finite values >= 0"),
           ((), ((1, float("nan")), (0, 0.0)), "nonfinite", "res.tz must hold finite values >= 0")]
    for acc, top, reason, detail in bad:
        with pytest.raises(MessageError) as info:  # never emitted
            wire.encode_estimate(2, 42, 2.1, 0, X, res=wire.EstimateRes(acc, top))
        assert (info.value.reason, str(info.value)) == (reason, f"{reason}: {detail}")
        obj = msgpack.unpackb(wire.encode_estimate(2, 42, 2.1, 0, X, res=wire.EstimateRes((), _NO_TOP)))
        (i1, z1), (i2, z2) = top
        obj["res"] = {"acc": np.asarray(acc, "<i8").reshape(-1, 3).tobytes(),
                      "tid": np.asarray([i1, i2], "<i8").tobytes(), "tz": np.asarray([z1, z2]).tobytes()}
        with pytest.raises(MessageError) as info:  # and refused when received
            wire.decode_estimate(msgpack.packb(obj, use_bin_type=True), sender=2, n_agents=N, dim=DIM,
                                 max_bytes=limit)
        assert info.value.reason == reason and detail in str(info.value)
    obj = msgpack.unpackb(payload)
    for value, detail in [({"acc": b""}, "res: expected a map of acc, tid and tz"),
                          ({"acc": "x", "tid": b"", "tz": b""}, "res: acc, tid and tz must be bin"),
                          ({"acc": b"\x00" * 23, "tid": b"\x00" * 16, "tz": b"\x00" * 16}, "res.acc has 23 bytes")]:
        obj["res"] = value
        with pytest.raises(MessageError, match=re.escape(detail)):
            wire.decode_estimate(msgpack.packb(obj, use_bin_type=True), sender=2, n_agents=N, dim=DIM,
                                 max_bytes=limit)
