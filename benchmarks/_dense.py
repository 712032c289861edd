r"""A dense, textbook implementation of one robot's observer-controller step.

This is the comparison baseline of ``bench_core.py``: the same step as
:func:`agents.observer.agent_step`, written straight from the paper with every
operator as an explicit matrix and every state as a flattened vector in
:math:`\mathbb{R}^{Nn}`:

.. math::
    {}^i\hat u &= J_1^\dagger\big(\dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - J_1\,{}^i\hat x)\big)
        + J_2^\dagger\big(\dot\sigma_{2,d} + k_{2,c}(\sigma_{2,d} - J_2\,{}^i\hat x)\big)
        \quad (12), (20) \\
    {}^i\dot{\hat x} &= k_o\Big(\sum_{j\in N_i}({}^j\hat x - {}^i\hat x)
        + \Pi_i (x - {}^i\hat x)\Big) + {}^i\hat u \quad (11)

:math:`J_1` is ``n x Nn``, :math:`J_2` is ``(N-1)n x Nn``, :math:`J_2^\dagger`
(from :func:`numpy.linalg.pinv`) is ``Nn x (N-1)n`` and :math:`\Pi_i` is an
``Nn x Nn`` selection matrix. The matrices are built once per N (not part of
the timed step); the step itself costs :math:`O((Nn)^2)`. Not for production
use: it exists to show what the closed forms of ``agents.tasks`` save.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agents.controller import Desired, Gains
from agents.tasks import FloatArray, j2_dense


class DenseAgentStep:
    """Robot ``index``'s step (11), (17)-(20) with explicit dense matrices.

    Parameters
    ----------
    n_agents : int
        N, the number of robots.
    dim : int
        n, the dimension of each robot's position.
    index : int
        0-based id of the robot running the step (selects :math:`\\Pi_i`).
    """

    def __init__(self, n_agents: int, dim: int, index: int) -> None:
        if n_agents < 2 or dim < 1 or not 0 <= index < n_agents:
            raise ValueError(f"need N >= 2, n >= 1, 0 <= index < N; got N={n_agents}, n={dim}, index={index}")
        self.n_agents, self.dim, self.index = n_agents, dim, index
        size = n_agents * dim
        eye = np.eye(dim)
        # (4) J1 = (1/N)(1_N^T kron I_n); (34) J1^+ = 1_N kron I_n
        self.j1: FloatArray = np.kron(np.ones((1, n_agents)), eye) / n_agents
        self.j1_pinv: FloatArray = np.kron(np.ones((n_agents, 1)), eye)
        # (6) J2 and its pseudoinverse by SVD, not the closed form (35)-(37)
        self.j2: FloatArray = j2_dense(n_agents, dim)
        self.j2_pinv: FloatArray = np.linalg.pinv(self.j2)
        # Pi_i: identity on block i, zero elsewhere
        self.pi: FloatArray = np.zeros((size, size))
        block = slice(index * dim, (index + 1) * dim)
        self.pi[block, block] = eye
        self._block = block

    def step(
        self,
        estimate: FloatArray,
        neighbours: Sequence[FloatArray],
        measured: FloatArray,
        desired: Desired,
        gains: Gains,
        dt: float,
    ) -> tuple[FloatArray, FloatArray]:
        """One forward-Euler step; same arguments and results as :func:`agents.observer.agent_step`.

        Returns
        -------
        next_estimate : ndarray, shape (N, n)
        command : ndarray, shape (n,)
        """
        xhat = estimate.reshape(-1)
        v1 = desired.sigma1_dot + gains.k1c * (desired.sigma1 - self.j1 @ xhat)
        v2 = desired.sigma2_dot.reshape(-1) + gains.k2c * (desired.sigma2.reshape(-1) - self.j2 @ xhat)
        uhat = self.j1_pinv @ v1 + self.j2_pinv @ v2
        command = uhat[self._block].copy()
        # The robot knows only its own position; Pi_i discards every other block.
        x = np.zeros_like(xhat)
        x[self._block] = measured
        consensus = np.zeros_like(xhat)
        for nb in neighbours:
            consensus += nb.reshape(-1) - xhat
        rate = gains.ko * (consensus + self.pi @ (x - xhat)) + uhat
        return (xhat + dt * rate).reshape(estimate.shape), command
