r"""``bare.py --work fast``: the work of ``--work core`` with a fixed binary layout, preallocated buffers and one
call per period (issue 30, target 3). A prototype to decide what the runtime should adopt, not a wire format.

Not a script. What changes against ``--work core`` (:class:`benchmarks._common.RobotStepWork`), each a
letter of the issue:

(a) **A fixed binary layout.** Every per-step message is a 16-byte header ``<BBHIq`` (version byte
    :data:`VERSION`, kind, epoch, sender id, step) and a float64 block: ``[t, data...]``. An estimate is
    decoded by one :func:`numpy.frombuffer` over the block (its time and its N x n values) and validated by
    one :func:`numpy.isfinite` into a preallocated mask; a command or a pose, a few floats, by one
    ``struct`` unpack and one arithmetic check (``v - v`` is 0 for every finite ``v``, NaN otherwise). The
    version byte is ``0xc1``, the one byte msgpack never uses, so neither format can be taken for the other.
(b) **No per-period dicts or arrays.** The estimate's sum, the next estimate, the mask and the outgoing
    message are buffers made once; the feedforward :math:`dt\,W_k` and the centroid term
    :math:`\dot\sigma_{1,d} + k_{1,c}\sigma_{1,d}` are computed for every step at start (elementwise, so the
    same bits as per step); each numpy operation writes into its buffer (``out=``).
(c) **One call per period.** :meth:`FastRobot.period` decodes what arrived, steps (11) and (17) and encodes
    the command and the next estimate. The loop only stores the payloads it takes.

The step is :func:`agents.observer._one_robot_step`'s planar path operation for operation (the same
roundings in the same order, the neighbour sum as :func:`agents.observer.sum_neighbours` adds it), so it
gives the same bits as ``--work core``: ``tests/test_bare_work.py`` checks that on random inputs, and the
rejections (size, version, kind, sender, step backwards, NaN) beside it.

It may import numpy, the standard library, ``agents``, ``bus.wire`` (for :class:`bus.wire.MessageError`) and
``experiment``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Final, cast

import numpy as np

from agents.controller import formation_feedforward
from agents.tasks import FloatArray, mean_weights
from bus.wire import MessageError
from experiment.scenario import Scenario

VERSION: Final = 0xC1  # never a msgpack first byte
KIND_ESTIMATE, KIND_CMD, KIND_POSE, KIND_TICK, KIND_TRUTH = 1, 2, 3, 4, 5
HEAD: Final = struct.Struct("<BBHIq")  # version, kind, epoch, id, step: 16 bytes, then float64 [t, ...]
CMD: Final = struct.Struct("<BBHIqddd")  # ... t, u (n = 2)
POSE: Final = struct.Struct("<BBHIqdddd")  # ... t, pos (n = 2), theta
TICK: Final = struct.Struct("<BBHIqd")  # ... t
STEP_AT: Final = struct.Struct("<q")  # the step, at byte 8 of every message
_F64: Final = np.dtype("<f8")
POSE_DTYPE: Final = np.dtype([("v", "u1"), ("kind", "u1"), ("epoch", "<u2"), ("id", "<u4"), ("step", "<i8"),
                              ("t", "<f8"), ("pos", "<f8", (2,)), ("theta", "<f8")])


def step_of(payload: bytes) -> int:
    """The step of any message of this layout (unchecked: :meth:`FastRobot.period` checks it)."""
    return int(STEP_AT.unpack_from(payload, 8)[0])


def estimate_bytes(n_agents: int, dim: int) -> int:
    return HEAD.size + 8 * (1 + n_agents * dim)


def encode_estimate(robot_id: int, step: int, t: float, estimate: FloatArray, epoch: int = 0) -> bytes:
    """An estimate in this layout, for tests and for a robot's first estimate (the loop uses its buffers)."""
    arr = np.ascontiguousarray(estimate, dtype=_F64)
    if not (np.isfinite(arr).all() and math.isfinite(t)):
        raise MessageError("nonfinite", "estimate contains NaN or inf")
    return HEAD.pack(VERSION, KIND_ESTIMATE, epoch, robot_id, step) + struct.pack("<d", t) + arr.tobytes()


def _check_head(v: int, kind: int, want: int, rid: int, sender: int, step: int, what: str) -> None:
    """Why a header is refused (called only once the short check failed)."""
    if v != VERSION:
        raise MessageError("schema", f"{what}: version byte {v:#x}, expected {VERSION:#x}")
    if kind != want:
        raise MessageError("kind", f"{what}: kind {kind}, expected {want}")
    if rid != sender:
        raise MessageError("sender", f"{what}: id = {rid} on robot {sender}'s key")
    if step < 0:
        raise MessageError("field", f"{what}: step {step} < 0")


class FastRobot:
    """One robot's period in one call: decode what arrived, step, encode (module docstring).

    Parameters
    ----------
    sc : Scenario
        Planar (n = 2), as the paper's.
    robot : int
        1-based id.
    neighbours : sequence of int
        The robots it receives estimates from; slot s of :meth:`period`'s ``estimates`` is the s-th of
        them in increasing id (the order ``--work core`` sums them in).
    """

    def __init__(self, sc: Scenario, robot: int, neighbours: Sequence[int]) -> None:
        if sc.dim != 2:
            raise ValueError(f"bare --work fast: the prototype steps the planar case only, dim = {sc.dim}")
        n, dim = sc.n_agents, sc.dim
        self.robot, self.idx, self.n, self.dt = robot, robot - 1, n, sc.dt
        self.neighbours = sorted(neighbours)
        g = sc.gains
        self.ko, self.k1c, self.k2c, self.kk, self.c = g.ko, g.k1c, g.k2c, g.k2c - g.k1c, sc.dt * g.ko
        # 1 - dt (ko d + k2c) for each count d of neighbour estimates held: as _one_robot_step computes it
        self.decay = [1.0 - sc.dt * (g.ko * d + g.k2c) for d in range(len(self.neighbours) + 1)]
        self.times = sc.times().tolist()
        des = sc.desired(sc.times())
        feed = formation_feedforward(des, g)  # W for every step, (K, N, n): elementwise, the bits of each step's
        self.w_own = feed[:, self.idx, :].tolist()  # W_i of every step, Python floats
        feed *= sc.dt
        self.feed_dt = feed  # dt W_k
        self.base = (des.sigma1_dot + g.k1c * des.sigma1).tolist()  # sigma1d' + k1c sigma1d, per step
        self.weights = mean_weights(n)
        self.est_len = estimate_bytes(n, dim)
        self.block = 1 + n * dim
        self.mask = np.empty(self.block, dtype=bool)
        self.sum_block = np.empty(self.block)  # [t sums, neighbour sum...]: summed whole, so no slice a message
        self.nsum = self.sum_block[1:].reshape(n, dim)
        self.xhat = np.array(sc.initial_estimate_array()[self.idx])  # numpy-owned, as --work core's
        self.nxt = np.empty_like(self.xhat)
        self.m = np.empty(dim)
        self.latest: list[np.ndarray | None] = [None] * len(self.neighbours)  # each neighbour's newest block
        self.last_step = [-1] * len(self.neighbours)
        self.full = not self.neighbours  # every slot holds an estimate: `latest` is summed as it is
        self.pos = [float(v) for v in sc.initial_positions[self.idx]]
        self.out = bytearray(self.est_len)  # the outgoing estimate
        self.out_block = np.frombuffer(self.out, dtype=_F64, offset=HEAD.size)
        self.out_x = self.out_block[1:].reshape(n, dim)

    def estimate(self, k: int) -> bytes:
        """The message of the estimate held, as step ``k``'s."""
        HEAD.pack_into(self.out, 0, VERSION, KIND_ESTIMATE, 0, self.robot, k)
        self.out_block[0] = self.times[k]
        np.copyto(self.out_x, self.xhat)
        if np.count_nonzero(np.isfinite(self.out_block, out=self.mask)) != self.block:
            raise MessageError("nonfinite", "estimate contains NaN or inf")
        return bytes(self.out)

    def _estimate_in(self, s: int, payload: bytes) -> None:
        """Slot ``s``'s estimate, decoded and checked: a read-only view of the payload's float block."""
        sender = self.neighbours[s]
        if len(payload) != self.est_len:
            raise MessageError("shape", f"estimate of robot {sender}: {len(payload)} bytes, expected {self.est_len}")
        v, kind, _epoch, rid, step = HEAD.unpack_from(payload)
        if not (v == VERSION and kind == KIND_ESTIMATE and rid == sender and step >= 0):
            _check_head(v, kind, KIND_ESTIMATE, rid, sender, step, "estimate")
        if step < self.last_step[s]:
            raise MessageError("step_backwards", f"estimate of robot {sender}: step {step} < {self.last_step[s]}")
        block = np.frombuffer(payload, dtype=_F64, offset=HEAD.size)
        if np.count_nonzero(np.isfinite(block, out=self.mask)) != self.block:
            raise MessageError("nonfinite", f"estimate of robot {sender} contains NaN or inf")
        self.latest[s], self.last_step[s] = block, step
        if not self.full:
            self.full = all(b is not None for b in self.latest)

    def _pose_in(self, payload: bytes) -> None:
        if len(payload) != POSE.size:
            raise MessageError("shape", f"pose: {len(payload)} bytes, expected {POSE.size}")
        v, kind, _epoch, rid, step, t, x, y, th = POSE.unpack(payload)
        if not (v == VERSION and kind == KIND_POSE and rid == self.robot and step >= 0):
            _check_head(v, kind, KIND_POSE, rid, self.robot, step, "pose")
        if (t - t) + (x - x) + (y - y) + (th - th) != 0.0:  # NaN unless all four are finite
            raise MessageError("nonfinite", "pose contains NaN or inf")
        self.pos = [x, y]

    def period(self, k: int, pose: bytes | None, estimates: Sequence[bytes | None]) -> tuple[bytes, bytes]:
        """Step ``k``: take the pose and the estimates that arrived (None: nothing new in that slot, the
        newest before is used, as ``--work core`` does), step (11) and (17), and return the command of ``k``
        and the estimate of ``k + 1``, encoded."""
        if pose is not None:
            self._pose_in(pose)
        for s, payload in enumerate(estimates):
            if payload is not None:
                self._estimate_in(s, payload)
        # the neighbour sum, in increasing id (agents.observer.sum_neighbours)
        got = cast("list[np.ndarray]", self.latest if self.full else [b for b in self.latest if b is not None])
        d, total = len(got), self.sum_block
        if d == 0:
            total.fill(0.0)
        elif d == 1:
            np.copyto(total, got[0])
        else:
            np.add(got[0], got[1], out=total)
            for b in got[2:]:
                np.add(total, b, out=total)
        # agents.observer._one_robot_step, planar path, operation for operation
        est, nxt, i, dt, k2c, c = self.xhat, self.nxt, self.idx, self.dt, self.k2c, self.c
        np.multiply(est, self.decay[d], out=nxt)
        mx, my = np.matmul(self.weights, est, out=self.m).tolist()  # sigma1 (3)
        bx, by = self.base[k]
        shx, shy = bx + self.kk * mx, by + self.kk * my
        wx, wy = self.w_own[k]
        ox, oy = est[i].tolist()
        ux, uy = (wx + shx) - k2c * ox, (wy + shy) - k2c * oy
        np.add(nxt, self.feed_dt[k], out=nxt)
        rows = nxt.view(np.complex128)
        np.add(rows, complex(dt * shx, dt * shy), out=rows)
        nsum = self.nsum
        np.multiply(nsum, c, out=nsum)
        np.add(nxt, nsum, out=nxt)
        yx, yy = self.pos
        rows[i, 0] += complex(c * (yx - ox), c * (yy - oy))
        self.xhat, self.nxt = nxt, est
        if (ux - ux) + (uy - uy) != 0.0:
            raise MessageError("nonfinite", f"command of robot {self.robot} contains NaN or inf")
        return CMD.pack(VERSION, KIND_CMD, 0, self.robot, k, self.times[k], ux, uy), self.estimate(k + 1)


class FastWorld:
    """The world's side of ``--work fast``: the commands decoded from their fixed layout in one batch, the
    poses of a tick encoded from one preallocated record array (the physics and the sensor noise as
    ``--work core``)."""

    def __init__(self, sc: Scenario) -> None:
        if sc.dim != 2:
            raise ValueError(f"bare --work fast: the prototype's messages are planar, dim = {sc.dim}")
        n = sc.n_agents
        self.n, self.times = n, sc.times().tolist()
        self.u = np.zeros((n, 2))
        self.u_list = [0.0] * (2 * n)
        self.u_flat = self.u.reshape(-1)
        self.poses = np.zeros(n, dtype=POSE_DTYPE)
        self.poses["v"], self.poses["kind"], self.poses["id"] = VERSION, KIND_POSE, np.arange(1, n + 1)
        self.pose_len = POSE_DTYPE.itemsize

    def command_in(self, robot: int, payload: bytes) -> int:
        """Robot ``robot``'s command, decoded and checked; its step."""
        if len(payload) != CMD.size:
            raise MessageError("shape", f"command of robot {robot}: {len(payload)} bytes, expected {CMD.size}")
        v, kind, _epoch, rid, step, t, ux, uy = CMD.unpack(payload)
        if not (v == VERSION and kind == KIND_CMD and rid == robot and step >= 0):
            _check_head(v, kind, KIND_CMD, rid, robot, step, "command")
        if (t - t) + (ux - ux) + (uy - uy) != 0.0:
            raise MessageError("nonfinite", f"command of robot {robot} contains NaN or inf")
        j = 2 * (robot - 1)
        self.u_list[j], self.u_list[j + 1] = ux, uy
        return int(step)

    def commands(self) -> FloatArray:
        """The commands taken, (N, 2), in the one buffer."""
        self.u_flat[:] = self.u_list
        return self.u

    def encode(self, k: int, measured: FloatArray, x: FloatArray, theta: FloatArray) -> tuple[list[bytes], bytes,
                                                                                               bytes]:
        """Step k's poses, truth and tick."""
        if not (np.isfinite(measured).all() and np.isfinite(x).all() and np.isfinite(theta).all()):
            raise MessageError("nonfinite", "a pose contains NaN or inf")
        t = self.times[k]
        rec = self.poses
        rec["step"], rec["t"], rec["pos"], rec["theta"] = k, t, measured, theta
        raw, size = rec.tobytes(), self.pose_len
        each = [raw[j:j + size] for j in range(0, len(raw), size)]
        truth = (TICK.pack(VERSION, KIND_TRUTH, 0, 0, k, t) + np.ascontiguousarray(x, dtype=_F64).tobytes()
                 + np.ascontiguousarray(theta, dtype=_F64).tobytes())
        return each, truth, TICK.pack(VERSION, KIND_TICK, 0, 0, k, t)
