# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""``bare.py --work cy``: :class:`benchmarks._kernel.FastRobot`'s period compiled (issue 30, target 3; a prototype).

Built from source into a scratch directory by ``python -m benchmarks._kernel_build`` (Cython and the machine's C
compiler, ``-ffp-contract=off`` so that no multiply-add is fused), not by the package build. The same messages
(benchmarks/_kernel.py's layout) and the same operations in the same order, each rounded as numpy rounds it;
sigma1 is the same ``numpy.matmul`` call (its BLAS sums in its own order), so the bits are FastRobot's, which
are ``--work core``'s (``tests/test_bare_work.py`` checks both).
"""

from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE
from libc.math cimport isfinite
from libc.stdint cimport int64_t, uint8_t, uint16_t, uint32_t
from libc.string cimport memcpy, memset

import sys

import numpy as np

from benchmarks import _kernel as kn
from bus.wire import MessageError

if sys.byteorder != "little":
    raise ImportError("benchmarks._kernel_cy reads the little-endian layout natively")

cdef int HEAD_SIZE = 16
cdef int VERSION = kn.VERSION
cdef int KIND_ESTIMATE = kn.KIND_ESTIMATE
cdef int KIND_CMD = kn.KIND_CMD
cdef int KIND_POSE = kn.KIND_POSE
cdef Py_ssize_t POSE_SIZE = kn.POSE.size
cdef Py_ssize_t CMD_SIZE = kn.CMD.size


cdef inline void _head(const char* p, uint8_t* v, uint8_t* kind, uint32_t* rid, int64_t* step) noexcept:
    v[0] = <uint8_t> p[0]
    kind[0] = <uint8_t> p[1]
    memcpy(rid, p + 4, 4)
    memcpy(step, p + 8, 8)


cdef inline void _put_head(char* q, int kind, uint32_t rid, int64_t step) noexcept:
    cdef uint16_t epoch = 0
    q[0] = <char> VERSION
    q[1] = <char> kind
    memcpy(q + 2, &epoch, 2)
    memcpy(q + 4, &rid, 4)
    memcpy(q + 8, &step, 8)


cdef class CyRobot:
    """:class:`benchmarks._kernel.FastRobot`, compiled: the same constructor, :meth:`estimate` and :meth:`period`."""

    cdef public int robot, idx, n, nb, block, est_len, full
    cdef public list neighbours
    cdef double ko, k1c, k2c, kk, c, dt, yx, yy
    cdef double[::1] decay, times, nsum, xhat, nxt, m
    cdef double[:, ::1] w_own, base, feed_dt
    cdef object weights, xhat_a, nxt_a, m_a
    cdef list latest
    cdef int64_t[::1] last_step

    def __init__(self, sc, int robot, neighbours):
        py = kn.FastRobot(sc, robot, neighbours)  # the precomputed tables, made once the same way
        self.robot, self.idx, self.n = robot, robot - 1, sc.n_agents
        self.neighbours = py.neighbours
        self.nb = len(self.neighbours)
        self.ko, self.k1c, self.k2c, self.kk, self.c, self.dt = py.ko, py.k1c, py.k2c, py.kk, py.c, py.dt
        self.decay = np.array(py.decay)
        self.times = np.array(py.times)
        self.w_own = np.ascontiguousarray(py.w_own, dtype=np.float64)
        self.base = np.ascontiguousarray(py.base, dtype=np.float64)
        self.feed_dt = np.ascontiguousarray(py.feed_dt.reshape(py.feed_dt.shape[0], -1))
        self.weights = py.weights
        self.block, self.est_len = py.block, py.est_len
        self.nsum = np.zeros(2 * self.n)
        self.xhat_a, self.nxt_a, self.m_a = py.xhat, py.nxt, py.m
        self.xhat, self.nxt, self.m = self.xhat_a.reshape(-1), self.nxt_a.reshape(-1), self.m_a
        self.latest = [None] * self.nb
        self.last_step = np.full(self.nb, -1, dtype=np.int64)
        self.full = self.nb == 0
        self.yx, self.yy = py.pos

    def estimate(self, int64_t k):
        """The message of the estimate held, as step ``k``'s."""
        cdef Py_ssize_t j, size = 2 * self.n
        out = PyBytes_FromStringAndSize(NULL, self.est_len)
        cdef char* q = PyBytes_AS_STRING(out)
        cdef double t = self.times[k]
        cdef double* x = &self.xhat[0]
        _put_head(q, KIND_ESTIMATE, self.robot, k)
        memcpy(q + HEAD_SIZE, &t, 8)
        memcpy(q + HEAD_SIZE + 8, x, 8 * size)
        if not isfinite(t):
            raise MessageError("nonfinite", "estimate contains NaN or inf")
        for j in range(size):
            if not isfinite(x[j]):
                raise MessageError("nonfinite", "estimate contains NaN or inf")
        return out

    cdef int _estimate_in(self, int s, bytes payload) except -1:
        cdef int sender = self.neighbours[s]
        cdef uint8_t v, kind
        cdef uint32_t rid
        cdef int64_t step
        cdef Py_ssize_t j
        cdef double f
        cdef const char* p
        if PyBytes_GET_SIZE(payload) != self.est_len:
            raise MessageError("shape", f"estimate of robot {sender}: {len(payload)} bytes, expected {self.est_len}")
        p = PyBytes_AS_STRING(payload)
        _head(p, &v, &kind, &rid, &step)
        if not (v == VERSION and kind == KIND_ESTIMATE and rid == <uint32_t> sender and step >= 0):
            kn._check_head(v, kind, KIND_ESTIMATE, rid, sender, step, "estimate")
        if step < self.last_step[s]:
            raise MessageError("step_backwards", f"estimate of robot {sender}: step {step} < {self.last_step[s]}")
        for j in range(self.block):
            memcpy(&f, p + HEAD_SIZE + 8 * j, 8)
            if not isfinite(f):
                raise MessageError("nonfinite", f"estimate of robot {sender} contains NaN or inf")
        self.latest[s] = payload
        self.last_step[s] = step
        if not self.full:
            self.full = all(b is not None for b in self.latest)
        return 0

    cdef int _pose_in(self, bytes payload) except -1:
        cdef uint8_t v, kind
        cdef uint32_t rid
        cdef int64_t step
        cdef double f[4]
        cdef const char* p
        if PyBytes_GET_SIZE(payload) != POSE_SIZE:
            raise MessageError("shape", f"pose: {len(payload)} bytes, expected {POSE_SIZE}")
        p = PyBytes_AS_STRING(payload)
        _head(p, &v, &kind, &rid, &step)
        if not (v == VERSION and kind == KIND_POSE and rid == <uint32_t> self.robot and step >= 0):
            kn._check_head(v, kind, KIND_POSE, rid, self.robot, step, "pose")
        memcpy(f, p + HEAD_SIZE, 32)
        if not (isfinite(f[0]) and isfinite(f[1]) and isfinite(f[2]) and isfinite(f[3])):
            raise MessageError("nonfinite", "pose contains NaN or inf")
        self.yx, self.yy = f[1], f[2]
        return 0

    def period(self, int64_t k, pose, estimates):
        """As :meth:`benchmarks._kernel.FastRobot.period`."""
        cdef Py_ssize_t j, r, s, size = 2 * self.n, d = 0
        cdef double a, mx, my, shx, shy, wx, wy, ox, oy, ux, uy, ax, ay, c = self.c, k2c = self.k2c, nb_j
        cdef double* total = &self.nsum[0]
        cdef double* est
        cdef double* nxt
        cdef const double* feed
        cdef const char* p
        if pose is not None:
            self._pose_in(pose)
        for s in range(self.nb):
            payload = estimates[s]
            if payload is not None:
                self._estimate_in(s, payload)
        # the neighbour sum, in increasing id (agents.observer.sum_neighbours)
        for s in range(self.nb):
            held = self.latest[s]
            if held is None:
                continue
            p = PyBytes_AS_STRING(held) + HEAD_SIZE + 8  # the data after t
            if d == 0:
                memcpy(total, p, 8 * size)
            else:
                for j in range(size):
                    memcpy(&nb_j, p + 8 * j, 8)
                    total[j] = total[j] + nb_j
            d += 1
        if d == 0:
            memset(total, 0, 8 * size)
        # agents.observer._one_robot_step, planar path: every rounding as there, in the same order
        est, nxt, feed = &self.xhat[0], &self.nxt[0], &self.feed_dt[k, 0]
        np.matmul(self.weights, self.xhat_a, out=self.m_a)  # sigma1 (3): the same BLAS call
        mx, my = self.m[0], self.m[1]
        shx, shy = self.base[k, 0] + self.kk * mx, self.base[k, 1] + self.kk * my
        wx, wy = self.w_own[k, 0], self.w_own[k, 1]
        ox, oy = est[2 * self.idx], est[2 * self.idx + 1]
        ux, uy = (wx + shx) - k2c * ox, (wy + shy) - k2c * oy
        a = self.decay[d]
        ax, ay = self.dt * shx, self.dt * shy
        for r in range(self.n):
            j = 2 * r
            nxt[j] = ((est[j] * a + feed[j]) + ax) + total[j] * c
            nxt[j + 1] = ((est[j + 1] * a + feed[j + 1]) + ay) + total[j + 1] * c
        nxt[2 * self.idx] += c * (self.yx - ox)
        nxt[2 * self.idx + 1] += c * (self.yy - oy)
        self.xhat, self.nxt = self.nxt, self.xhat
        self.xhat_a, self.nxt_a = self.nxt_a, self.xhat_a
        if not (isfinite(ux) and isfinite(uy)):
            raise MessageError("nonfinite", f"command of robot {self.robot} contains NaN or inf")
        cmd = PyBytes_FromStringAndSize(NULL, CMD_SIZE)
        cdef char* q = PyBytes_AS_STRING(cmd)
        cdef double t = self.times[k]
        _put_head(q, KIND_CMD, self.robot, k)
        memcpy(q + 16, &t, 8)
        memcpy(q + 24, &ux, 8)
        memcpy(q + 32, &uy, 8)
        return cmd, self.estimate(k + 1)
