"""``bus.wire``'s byte-level paths for the plain estimate, the command and the pose (what a robot and the world
decode and encode every period) give the bytes of ``msgpack.packb`` of the map, decode to what msgpack unpacks,
and refuse what the checks refuse, with the same reasons."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from bus import wire


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _estimate_map(rid: int, step: int, t: float, epoch: int, x: np.ndarray) -> bytes:
    return msgpack.packb({"v": 1, "kind": "estimate", "id": rid, "step": step, "t": t, "epoch": epoch,
                          "shape": list(x.shape), "data": x.tobytes()}, use_bin_type=True)


STEPS = (0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63)


@pytest.mark.parametrize(("n", "dim"), [(1, 1), (5, 2), (20, 2), (40, 3), (100, 2)])
def test_an_estimate_is_msgpacks_map_and_decodes_on_the_byte_path(n: int, dim: int) -> None:
    x = np.random.default_rng(n).normal(size=(n, dim))
    for rid in sorted({1, n}):
        for step in STEPS:
            for epoch in (0, 127, 128, 70000):
                p = wire.encode_estimate(rid, step, 2.5, epoch, x)
                assert p == _estimate_map(rid, step, 2.5, epoch, x)
                e = wire.decode_estimate(p, sender=rid, n_agents=n, dim=dim)
                assert (e.id, e.step, e.t, e.epoch, e.fdi, e.res) == (rid, step, 2.5, epoch, None, None)
                assert _same(np.ascontiguousarray(e.array), x) and not e.array.flags.writeable
                assert e.array.base is p  # a view of the payload itself


def test_an_estimate_on_the_byte_path_is_refused_as_the_checks_refuse_it() -> None:
    x = np.ones((5, 2))
    p = wire.encode_estimate(2, 10, 0.5, 0, x)
    with pytest.raises(wire.MessageError) as e:
        wire.decode_estimate(p, sender=2, n_agents=5, dim=2, last_step=11)
    assert e.value.reason == "step_backwards"
    with pytest.raises(wire.MessageError) as e:
        wire.decode_estimate(p, sender=3, n_agents=5, dim=2)
    assert e.value.reason == "sender"
    with pytest.raises(wire.MessageError) as e:
        wire.decode_estimate(p, sender=2, n_agents=4, dim=2)
    assert e.value.reason in ("shape", "id_range")
    for bad in (_estimate_map(2, 10, float("nan"), 0, x), _estimate_map(2, 10, 0.5, 0, x * np.inf)):
        with pytest.raises(wire.MessageError) as e:
            wire.decode_estimate(bad, sender=2, n_agents=5, dim=2)
        assert e.value.reason == "nonfinite"
    with pytest.raises(wire.MessageError) as e:
        wire.decode_estimate(p + b"\x00", sender=2, n_agents=5, dim=2)
    assert e.value.reason == "decode"
    with pytest.raises(wire.MessageError) as e:
        wire.decode_estimate(p, sender=2, n_agents=5, dim=2, max_bytes=len(p) - 1)
    assert e.value.reason == "too_large"
    with pytest.raises(wire.MessageError) as e:
        wire.encode_estimate(2, 10, 0.5, 0, x * np.nan)
    assert e.value.reason == "nonfinite"


@pytest.mark.parametrize("dim", [1, 2, 3, 16])
def test_a_command_and_a_pose_are_msgpacks_maps_and_decode_to_them(dim: int) -> None:
    u = np.linspace(-1.0, 2.0, dim)
    for rid in (1, 5, 200, 70000):
        for step in STEPS:
            p = wire.encode_cmd(rid, step, 0.75, u)
            assert p == msgpack.packb({"v": 1, "kind": "cmd", "id": rid, "step": step, "t": 0.75, "u": u.tolist()},
                                      use_bin_type=True)
            got = wire.decode_cmd(p, sender=rid, n_agents=70000, dim=dim)
            assert got == msgpack.unpackb(p) and list(got) == list(msgpack.unpackb(p))
            q = wire.encode_pose(rid, step, 0.75, u, -0.5)
            got = wire.decode_pose(q, sender=rid, n_agents=70000, dim=dim)
            assert got == msgpack.unpackb(q) and list(got) == list(msgpack.unpackb(q))


def test_a_command_or_a_pose_on_the_byte_path_is_refused_as_the_checks_refuse_it() -> None:
    nan = float("nan")
    cases = [
        (wire.decode_cmd, {"v": 1, "kind": "cmd", "id": 2, "step": 3, "t": 0.5, "u": [0.1, nan]}, "nonfinite"),
        (wire.decode_cmd, {"v": 1, "kind": "cmd", "id": 2, "step": 3, "t": float("inf"), "u": [0.1, 0.2]},
         "nonfinite"),
        (wire.decode_cmd, {"v": 1, "kind": "cmd", "id": 3, "step": 3, "t": 0.5, "u": [0.1, 0.2]}, "sender"),
        (wire.decode_cmd, {"v": 1, "kind": "cmd", "id": 2, "step": 3, "t": 0.5, "u": [0.1]}, "shape"),
        (wire.decode_pose, {"v": 1, "kind": "pose", "id": 2, "step": 3, "t": 0.5, "pos": [0.1, 0.2],
                            "theta": nan}, "nonfinite"),
        (wire.decode_pose, {"v": 1, "kind": "pose", "id": 2, "step": 3, "t": 0.5, "pos": [0.1, 0.2, 0.3],
                            "theta": 0.0}, "shape"),
    ]
    for decode, msg, reason in cases:
        with pytest.raises(wire.MessageError) as e:
            decode(msgpack.packb(msg, use_bin_type=True), sender=2, n_agents=5, dim=2)
        assert e.value.reason == reason, (msg, e.value)
    huge = msgpack.packb({"v": 1, "kind": "cmd", "id": 2, "step": 3, "t": 0.5, "u": [1e308, 1e308]})
    assert wire.decode_cmd(huge, sender=2, n_agents=5, dim=2)["u"] == [1e308, 1e308]  # the sum overflows: kept


@pytest.mark.parametrize(("n", "dim"), [(1, 1), (5, 2), (20, 2), (7, 3)])
def test_a_ticks_poses_are_msgpacks_maps(n: int, dim: int) -> None:
    rng = np.random.default_rng(n)
    for step in (0, 5, 300, 2**40):
        x, th = rng.normal(size=(n, dim)), rng.normal(size=n)
        got = wire.encode_poses(step, 0.05 * step, x, th)
        assert got == [msgpack.packb({"v": 1, "kind": "pose", "id": i + 1, "step": step, "t": 0.05 * step,
                                      "pos": x[i].tolist(), "theta": float(th[i])}, use_bin_type=True)
                       for i in range(n)]
        assert got == [wire.encode_pose(i + 1, step, 0.05 * step, x[i], th[i]) for i in range(n)]


# ----------------------------------------------------------------------------- the step in Python floats
