"""The cheaper per-step paths give the bits and the verdicts of the paths they shortcut.

- :func:`agents.controller.step_terms` (W, dt W and the centroid term for a block of steps at once): a robot's
  :func:`agents.observer.agent_step` and the simulator's :func:`agents.observer.observer_controller_step` on an
  instant of a batch equal the same step on the same instant as a plain :class:`agents.controller.Desired`,
  and the step as it was written before (a reference kept here), bit for bit.
- ``bus.wire``'s byte-level paths for the plain estimate, the command and the pose: the bytes of
  ``msgpack.packb`` of the map, and decoding gives what msgpack unpacks, with the same rejections.
"""

from __future__ import annotations

import gc

import msgpack
import numpy as np
import pytest

from agents.controller import Desired, Gains, _Instant, formation_feedforward, step_terms
from agents.observer import agent_step, sum_neighbours, team_step
from agents.tasks import mean_weights
from bus import wire
from experiment.scenario import load

GAINS = Gains(ko=0.6, k1c=0.5, k2c=0.5)


def _reference_step(estimate, neighbours, index, measured, desired, gains, dt):
    """agents.observer.agent_step as written before step_terms (planar path), for the bits."""
    ko, k1c, k2c = gains.ko, gains.k1c, gains.k2c
    neighbour_sum = sum_neighbours(estimate, neighbours)
    n_agents, _ = estimate.shape
    feed = desired.offsets_dot + k2c * desired.offsets
    nxt = estimate * (1.0 - dt * (ko * len(neighbours) + k2c))
    c = dt * ko
    kk = k2c - k1c
    mx, my = (mean_weights(n_agents) @ estimate).tolist()
    sdx, sdy = desired.sigma1_dot.tolist()
    s1x, s1y = desired.sigma1.tolist()
    shx, shy = (sdx + k1c * s1x) + kk * mx, (sdy + k1c * s1y) + kk * my
    wx, wy = feed[index].tolist()
    ox, oy = estimate[index].tolist()
    command = np.array([(wx + shx) - k2c * ox, (wy + shy) - k2c * oy])
    feed *= dt
    nxt += feed
    rows = nxt.view(np.complex128)
    rows += complex(dt * shx, dt * shy)
    neighbour_sum *= c
    nxt += neighbour_sum
    yx, yy = [float(v) for v in measured]
    rows[index, 0] += complex(c * (yx - ox), c * (yy - oy))
    return nxt, command


def _plain(d: Desired) -> Desired:
    return Desired(*(None if a is None else np.array(a) for a in d))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("n", [3, 0, 20])
def test_a_robots_step_on_an_instant_of_a_batch_has_the_bits_of_the_step_before(n: int) -> None:
    sc = load("paper") if n == 0 else None  # 0: the paper's
    rng = np.random.default_rng(n)
    if sc is not None:
        batch, dt, n = sc.desired(sc.times()), sc.dt, sc.n_agents
    else:
        from benchmarks.bare import _work_scenario

        w = _work_scenario(n, 300, 0.05)
        batch, dt = w.desired(w.times()), w.dt
    steps = batch.sigma1.shape[0]
    for k in [0, 1, 63, 64, 65, 127, 128, steps - 2, steps - 1, *rng.integers(0, steps, 20).tolist()]:
        dk = batch.at(k)
        assert type(dk) is _Instant and dk == dk  # a tuple like any Desired
        for _ in range(3):
            x = rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-3, 4)
            got = [rng.normal(size=(n, 2)) for _ in range(int(rng.integers(0, 4)))]
            y = rng.normal(size=2)
            i = int(rng.integers(0, n))
            a = agent_step(x, got, i, y, dk, GAINS, dt)
            b = agent_step(x, got, i, y, _plain(dk), GAINS, dt)
            c = _reference_step(x, got, i, y, _plain(dk), GAINS, dt)
            for u, v, w in zip(a, b, c, strict=True):
                assert _same(u, v) and _same(u, w), (k, i)


def test_the_simulators_step_on_an_instant_of_a_batch_has_the_bits_of_a_plain_instant() -> None:
    sc = load("paper")
    batch, n = sc.desired(sc.times()), sc.n_agents
    rng = np.random.default_rng(7)
    adjacency = (rng.random((n, n)) < 0.5).astype(float)
    np.fill_diagonal(adjacency, 0.0)
    for k in (0, 5, 64, 200, sc.n_steps):
        x, y = rng.normal(size=(n, n, 2)), rng.normal(size=(n, 2))
        a = team_step(x, adjacency, y, batch.at(k), GAINS, sc.dt)
        b = team_step(x, adjacency, y, _plain(batch.at(k)), GAINS, sc.dt)
        assert all(_same(u, v) for u, v in zip(a, b, strict=True))


def test_step_terms_of_an_instant_are_its_own_computed_alone_across_blocks_and_batches() -> None:
    sc = load("paper")
    one, two = sc.desired(sc.times()), sc.desired_team(sc.times(), frozenset({2}))
    other = Gains(ko=0.7, k1c=0.4, k2c=0.3)
    for k in (0, 63, 64, sc.n_steps, 3, 130):
        for batch in (one, two):  # two batches in turn: each its own block
            for gains, dt in ((GAINS, sc.dt), (other, 0.01)):
                got, want = step_terms(batch.at(k), gains, dt), step_terms(_plain(batch.at(k)), gains, dt)
                assert all(_same(a, b) for a, b in zip(got, want, strict=True))
                assert _same(want.feed, formation_feedforward(_plain(batch.at(k)), gains))
    for excluded in ({1}, {4}, {1, 4}, {0}):  # batches made and freed in turn (an id may come again)
        batch = sc.desired_team(sc.times(), frozenset(excluded))
        got, want = step_terms(batch.at(70), GAINS, sc.dt), step_terms(_plain(batch.at(70)), GAINS, sc.dt)
        assert all(_same(a, b) for a, b in zip(got, want, strict=True))
        del batch
        gc.collect()


def test_a_batch_without_offsets_and_a_negative_step_compute_their_terms_alone() -> None:
    sc = load("paper")
    batch = sc.desired(sc.times())
    no_offsets = Desired(batch.sigma1, batch.sigma1_dot, batch.sigma2, batch.sigma2_dot)
    assert type(no_offsets.at(3)) is Desired
    got = step_terms(batch.at(-1), GAINS, sc.dt)
    assert _same(got.feed, formation_feedforward(_plain(batch.at(-1)), GAINS))


# ----------------------------------------------------------------------------- wire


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
                assert e.array.base is not None and e.array.base.base is p  # a view of the payload itself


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
