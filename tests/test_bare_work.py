"""``bare.py --work fast`` computes the bits of ``--work core`` (benchmarks/_kernel.py), and refuses what it should.

Fast: no processes, no Zenoh; the kernel's period against :class:`benchmarks._common.RobotStepWork` on random
estimates and poses, message by message.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from benchmarks import _kernel as kn
from benchmarks import bare
from benchmarks._common import RobotFdiStepWork, RobotStepWork
from benchmarks.bare import _work_scenario
from bus import keys, wire
from bus.recording import read_recording
from bus.wire import MessageError
from experiment.scenario import load

DT = 0.05


def _core_period(work: RobotStepWork, latest: dict[int, np.ndarray], xhat: np.ndarray, k: int,
                 pos: list[float], arrived: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What ``bare.py --work core``'s robot does with the messages of one period: decode, step, encode."""
    n = work.n
    for j, arr in arrived.items():
        payload = wire.encode_estimate(j, k, work.sc.time(k), 0, arr)
        latest[j] = work.decode_estimate(j, payload).array
    _, y = work.decode_pose(wire.encode_pose(work.robot, k, work.sc.time(k), pos, 0.25))
    got = [latest[j] for j in sorted(latest)]
    nxt, u = work.step(xhat, got, y, work.desired(k))
    cmd = wire.decode_cmd(work.encode_cmd(k, u), sender=work.robot, n_agents=n, dim=2)["u"]
    est = wire.decode_estimate(work.encode_estimate(k + 1, nxt), sender=work.robot, n_agents=n, dim=2).array
    return est, np.asarray(cmd)


@pytest.mark.parametrize(("n", "robot", "neighbours"), [(5, 1, [2, 5]), (20, 7, [6, 8]), (12, 4, [1, 3, 9]),
                                                         (6, 2, [])])
def test_fast_period_gives_the_bits_of_core(n: int, robot: int, neighbours: list[int]) -> None:
    steps = 40
    sc = _work_scenario(n, steps, DT)
    rng = np.random.default_rng(robot * 100 + n)
    work, fast = RobotStepWork(sc, robot), kn.FastRobot(sc, robot, neighbours)
    xhat = sc.initial_estimate_array()[robot - 1]
    assert fast.estimate(0) == kn.encode_estimate(robot, 0, 0.0, xhat)
    latest: dict[int, np.ndarray] = {}
    for k in range(steps):
        # some periods a neighbour's estimate does not come: both go on with its newest (none before the first)
        arrived = {j: rng.normal(scale=10.0 ** rng.integers(-3, 4), size=(n, 2))
                   for j in neighbours if k < 2 or rng.random() < 0.7}
        pos = rng.normal(size=2).tolist()
        est_core, u_core = _core_period(work, latest, xhat, k, pos, arrived)
        xhat = est_core.copy()
        t = sc.time(k)
        cmd, est = fast.period(k, kn.POSE.pack(kn.VERSION, kn.KIND_POSE, 0, robot, k, t, *pos, 0.25),
                               [kn.encode_estimate(j, k, t, arrived[j]) if j in arrived else None
                                for j in sorted(neighbours)])
        v, kind, _e, rid, step, t_cmd, ux, uy = kn.CMD.unpack(cmd)
        assert (v, kind, rid, step, t_cmd) == (kn.VERSION, kn.KIND_CMD, robot, k, t)
        assert np.array([ux, uy]).tobytes() == u_core.tobytes(), f"command of step {k}"
        assert est[kn.HEAD.size + 8:] == est_core.tobytes(), f"estimate of step {k + 1}"
        assert kn.step_of(est) == k + 1


def _fast(n: int = 5) -> tuple[kn.FastRobot, np.ndarray]:
    sc = _work_scenario(n, 10, DT)
    return kn.FastRobot(sc, 1, [2, n]), np.zeros((n, 2))


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda p: p[:-8], "shape"),
    (lambda p: bytes([0x88]) + p[1:], "schema"),  # a msgpack map's first byte
    (lambda p: p[:1] + bytes([kn.KIND_CMD]) + p[2:], "kind"),
    (lambda p: p[:4] + struct.pack("<I", 3) + p[8:], "sender"),
    (lambda p: p[:-8] + struct.pack("<d", float("nan")), "nonfinite"),
    (lambda p: p[:16] + struct.pack("<d", float("inf")) + p[24:], "nonfinite"),  # the time is in the block
])
def test_fast_estimate_refused(mutate, reason: str) -> None:  # noqa: ANN001 - a lambda
    fast, x = _fast()
    good = kn.encode_estimate(2, 3, 0.15, x)
    with pytest.raises(MessageError) as err:
        fast.period(3, None, [mutate(good), None])
    assert err.value.reason == reason
    assert "robot 2" in str(err.value) or reason in ("schema", "kind")


def test_fast_estimate_step_backwards_refused() -> None:
    fast, x = _fast()
    fast.period(3, None, [kn.encode_estimate(2, 5, 0.25, x), None])
    with pytest.raises(MessageError) as err:
        fast.period(4, None, [kn.encode_estimate(2, 4, 0.2, x), None])
    assert err.value.reason == "step_backwards"


def test_fast_pose_refused() -> None:
    fast, _ = _fast()
    with pytest.raises(MessageError) as err:
        fast.period(0, kn.POSE.pack(kn.VERSION, kn.KIND_POSE, 0, 1, 0, 0.0, 1.0, float("inf"), 0.0), [None, None])
    assert err.value.reason == "nonfinite"
    with pytest.raises(MessageError) as err:
        fast.period(0, kn.POSE.pack(kn.VERSION, kn.KIND_POSE, 0, 2, 0, 0.0, 1.0, 2.0, 0.0), [None, None])
    assert err.value.reason == "sender"


def test_fast_world_round_trip() -> None:
    n = 6
    sc = _work_scenario(n, 10, DT)
    world = kn.FastWorld(sc)
    rng = np.random.default_rng(3)
    u = rng.normal(size=(n, 2))
    for i in range(1, n + 1):
        assert world.command_in(i, kn.CMD.pack(kn.VERSION, kn.KIND_CMD, 0, i, 4, 0.2, *u[i - 1])) == 4
    assert world.commands().tobytes() == u.tobytes()
    with pytest.raises(MessageError) as err:
        world.command_in(2, kn.CMD.pack(kn.VERSION, kn.KIND_CMD, 0, 2, 4, 0.2, float("nan"), 0.0))
    assert err.value.reason == "nonfinite"
    y, x, th = rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.normal(size=n)
    poses, truth, tick = world.encode(4, y, x, th)
    assert len(poses) == n and len(truth) == kn.TICK.size + 8 * 3 * n and kn.step_of(tick) == 4
    for i, p in enumerate(poses, start=1):
        v, kind, _e, rid, step, t, px, py, pth = kn.POSE.unpack(p)
        assert (v, kind, rid, step, t) == (kn.VERSION, kn.KIND_POSE, i, 4, sc.time(4))
        assert [px, py, pth] == [*y[i - 1].tolist(), th[i - 1]]
    y[2, 1] = np.nan
    with pytest.raises(MessageError):
        world.encode(5, y, x, th)


@pytest.fixture(scope="module")
def cy_kernel(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201 - the compiled module
    """``benchmarks/_kernel_cy.pyx`` built from source (skipped where Cython is not installed)."""
    pytest.importorskip("Cython")
    import importlib
    import sys

    from benchmarks._kernel_build import build

    out = build(tmp_path_factory.mktemp("kernel_cy"))
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module("_kernel_cy")
    finally:
        sys.path.remove(str(out))
        sys.modules.pop("_kernel_cy", None)


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("n", "robot", "neighbours"), [(5, 1, [2, 5]), (20, 7, [6, 8]), (12, 4, [1, 3, 9]),
                                                         (6, 2, [])])
def test_compiled_period_gives_the_bits_of_fast(cy_kernel, n: int, robot: int,  # noqa: ANN001
                                                neighbours: list[int]) -> None:
    steps = 40
    sc = _work_scenario(n, steps, DT)
    rng = np.random.default_rng(robot * 7 + n)
    fast, cy = kn.FastRobot(sc, robot, neighbours), cy_kernel.CyRobot(sc, robot, neighbours)
    assert cy.estimate(0) == fast.estimate(0)
    for k in range(steps):
        t = sc.time(k)
        pose = kn.POSE.pack(kn.VERSION, kn.KIND_POSE, 0, robot, k, t, *rng.normal(size=2).tolist(), 0.25)
        ests = [kn.encode_estimate(j, k, t, rng.normal(scale=10.0 ** rng.integers(-3, 4), size=(n, 2)))
                if k < 2 or rng.random() < 0.7 else None for j in sorted(neighbours)]
        assert cy.period(k, pose, ests) == fast.period(k, pose, ests), f"step {k}"


def test_compiled_period_refuses_as_fast(cy_kernel) -> None:  # noqa: ANN001
    sc = _work_scenario(5, 10, DT)
    cy = cy_kernel.CyRobot(sc, 1, [2, 5])
    good = kn.encode_estimate(2, 3, 0.15, np.zeros((5, 2)))
    for bad, reason in ((good[:-8], "shape"), (good[:-8] + struct.pack("<d", float("nan")), "nonfinite"),
                        (good[:4] + struct.pack("<I", 3) + good[8:], "sender")):
        with pytest.raises(MessageError) as err:
            cy.period(3, None, [bad, None])
        assert err.value.reason == reason
    cy.period(3, None, [good, None])
    with pytest.raises(MessageError) as err:
        cy.period(4, None, [kn.encode_estimate(2, 2, 0.1, np.zeros((5, 2))), None])
    assert err.value.reason == "step_backwards"


class _Kept:
    """A TemporaryDirectory stand-in that keeps the pattern's records in the test's own directory."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> str:
        return str(self.path)

    def __exit__(self, *exc: object) -> None:
        return None


@pytest.mark.beside
@pytest.mark.e2e
def test_lockstep_fast_records_the_estimates_of_core(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real processes and Zenoh: a lockstep run of ``--work fast`` puts, step for step, the estimates and
    commands that ``--work core`` puts (their float blocks, bit for bit), and the world's poses alike."""
    n, steps = 3, 20
    blocks: dict[str, dict[str, list[bytes]]] = {}
    for work in ("core", "fast"):
        out = tmp_path / work
        out.mkdir()
        monkeypatch.setattr(bare.tempfile, "TemporaryDirectory", lambda prefix="", out=out: _Kept(out))
        ns = f"test-bare-work-{work}"
        res = bare.run_bare(n, steps, "sim", bare.ring_neighbours(n), links="neighbours", inbox="ring", work=work,
                            timeout_s=90.0, ns=ns)
        assert res.ok, res.error
        got: dict[str, list[bytes]] = {}
        for i in range(1, n + 1):
            for m in read_recording(out / f"agent-{i}.mcap"):
                if m.key == keys.estimate_key(ns, i):
                    arr = (wire.decode_estimate(m.payload, sender=i, n_agents=n, dim=2).array if work == "core"
                           else np.frombuffer(m.payload, dtype=np.float64, offset=kn.HEAD.size + 8))
                    got.setdefault(f"estimate {i}", []).append(arr.tobytes())
                elif m.key == keys.cmd_key(ns, i):
                    u = (wire.decode_cmd(m.payload, sender=i, n_agents=n, dim=2)["u"] if work == "core"
                         else list(kn.CMD.unpack(m.payload)[6:]))
                    got.setdefault(f"command {i}", []).append(np.asarray(u).tobytes())
        for m in read_recording(out / "world.mcap"):
            if m.key == keys.pose_key(ns, 1):
                pos = (wire.decode_pose(m.payload, sender=1, n_agents=n, dim=2)["pos"] if work == "core"
                       else list(kn.POSE.unpack(m.payload)[6:8]))
                got.setdefault("pose 1", []).append(np.asarray(pos).tobytes())
        blocks[work] = got
    assert blocks["core"].keys() == blocks["fast"].keys() and len(blocks["core"]) == 2 * n + 1
    for what, seq in blocks["core"].items():
        assert len(seq) == steps + (what.startswith("estimate") or what.startswith("pose"))
        assert blocks["fast"][what] == seq, what


def _fdi_work(n: int, robot: int, steps: int) -> tuple[RobotStepWork, RobotFdiStepWork]:
    plain, fdi = _work_scenario(n, steps, DT), _work_scenario(n, steps, DT, fdi=True)
    assert plain.fdi is None and fdi.fdi is not None and fdi.fdi == load("paper").fdi
    return RobotStepWork(plain, robot), RobotFdiStepWork(fdi, robot)


def test_core_fdi_gives_the_bits_of_core_and_carries_the_detector() -> None:
    """``--work core-fdi``: where nothing is excluded (no fault, before and after arming) the step gives core's
    bits, and the estimate it encodes carries the detector's z of the step before, as a runtime robot's does."""
    n, robot, nb, steps = 5, 1, [2, 5], 460  # arm_after 20 s: judging from step 400
    core, fdi = _fdi_work(n, robot, steps)
    rng = np.random.default_rng(5)
    x_core = x_fdi = core.sc.initial_estimate_array()[robot - 1]
    first = wire.decode_estimate(fdi.encode_estimate(0, x_fdi), sender=robot, n_agents=n, dim=2)
    assert first.fdi is not None and not first.fdi.z.any() and first.fdi.excl == ()
    truth = rng.normal(size=(n, 2))
    for k in range(steps):
        got = [truth + rng.normal(scale=1e-3, size=(n, 2)) for _ in nb]  # neighbours that agree: no fault
        pos = truth[robot - 1] + rng.normal(scale=1e-3, size=2)
        x_core, u_core = core.step(x_core, got, pos, core.desired(k))
        x_fdi, u_fdi = fdi.fdi_step(k, x_fdi, got, [(), ()], pos)
        assert x_fdi.tobytes() == x_core.tobytes() and u_fdi.tobytes() == u_core.tobytes(), f"step {k}"
        assert fdi.z_prev.tobytes() == fdi.det.z[0].tobytes()
        msg = wire.decode_estimate(fdi.encode_estimate(k + 1, x_fdi), sender=robot, n_agents=n, dim=2)
        assert msg.fdi is not None and msg.fdi.z.tobytes() == fdi.det.z[0].tobytes()
    assert fdi.events == [] and fdi.det.z[0].any()


def test_core_fdi_isolates_a_neighbour_that_lies_and_merges_what_estimates_carry() -> None:
    """The detector decides: a team of five ``--work core-fdi`` robots in lockstep (point bodies, the measured
    positions exact) whose robot 5 publishes its own block 0.5 m off from step 300 on; after arming (step
    400) its neighbours 1 and 4 isolate it, and nobody isolates anyone before. An exclusion an estimate carries
    is merged and sent on."""
    n, steps = 5, 520
    sc = _work_scenario(n, steps, DT, fdi=True)
    team = [RobotFdiStepWork(sc, i) for i in range(1, n + 1)]
    nbrs = bare.ring_neighbours(n)
    xhat = sc.initial_estimate_array().copy()
    x = np.array(sc.initial_positions, dtype=float)
    for k in range(steps):
        sent = xhat.copy()
        if k >= 300:
            sent[4, 4] += 0.5  # robot 5 lies about itself
        carried = [w.det.carried(0) for w in team]
        u = np.zeros((n, 2))
        for i, w in enumerate(team, start=1):
            got = [sent[j - 1] for j in nbrs[i]]
            xhat[i - 1], u[i - 1] = w.fdi_step(k, xhat[i - 1], got, [carried[j - 1] for j in nbrs[i]], x[i - 1])
        x += DT * u
    isolated = {(e.observer, e.target) for w in team for e in w.events if e.event == "isolated"}
    assert {(1, 5), (4, 5)} <= isolated, [e for w in team for e in w.events]
    assert all(e.step >= 400 for w in team for e in w.events)  # not before arming
    fdi, last = team[0], steps
    fdi.fdi_step(last, xhat[0], [sent[1], sent[4]], [((2, last + 60),), ()], x[0])  # robot 3 (0-based 2) out later
    msg = wire.decode_estimate(fdi.encode_estimate(last + 1, xhat[0]), sender=1, n_agents=n, dim=2)
    assert msg.fdi is not None and (3, last + 60) in msg.fdi.excl


@pytest.mark.e2e
def test_lockstep_core_fdi_runs_and_records_fdi_estimates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real processes: ``--work core-fdi`` runs in lockstep, and the estimates its robots record carry the fdi field."""
    n, steps = 3, 20
    monkeypatch.setattr(bare.tempfile, "TemporaryDirectory", lambda prefix="": _Kept(tmp_path))
    ns = "test-bare-work-core-fdi"
    res = bare.run_bare(n, steps, "sim", bare.ring_neighbours(n), links="neighbours", inbox="ring", work="core-fdi",
                        timeout_s=90.0, ns=ns)
    assert res.ok, res.error
    ests = [wire.decode_estimate(m.payload, sender=2, n_agents=n, dim=2)
            for m in read_recording(tmp_path / "agent-2.mcap") if m.key == keys.estimate_key(ns, 2)]
    assert len(ests) == steps + 1 and all(e.fdi is not None for e in ests)
