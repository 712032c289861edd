r"""The distributed observer (11), one forward-Euler step at a time.

Agent ``i`` keeps :math:`{}^i\hat x \in \mathbb{R}^{Nn}` as an array ``(N, n)``.
Its rate is

.. math::
    {}^i\dot{\hat x} = k_o\Big(\sum_{j\in N_i} ({}^j\hat x - {}^i\hat x)
        + \Pi_i (x - {}^i\hat x)\Big) + {}^i\hat u ,

where :math:`\Pi_i` keeps only block ``i``: the correction uses the robot's own
measured position. The neighbour sum is the only part that differs between one
robot process (a list of received estimates) and the reference simulator (a
graph over the whole estimate array), so it is computed by two small functions
and everything else is shared.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from agents.controller import Desired, Gains, input_estimates
from agents.tasks import FloatArray


def consensus_sum(own: FloatArray, neighbours: Sequence[FloatArray] | FloatArray) -> FloatArray:
    r""":math:`\sum_{j\in N_i} ({}^j\hat x - {}^i\hat x)` for one robot, shape (N, n).

    ``neighbours`` holds the estimates that actually arrived this step (an empty
    sequence when none did: the term is then zero, the neighbour is left out,
    never taken as a zero estimate).
    """
    if len(neighbours) == 0:
        return np.zeros_like(own)
    nb = np.asarray(neighbours, dtype=np.float64)
    return nb.sum(axis=0) - nb.shape[0] * own


def consensus_sum_graph(estimates: FloatArray, adjacency: FloatArray) -> FloatArray:
    r"""The neighbour sum of (11) for every robot at once: :math:`-(L \otimes I_{Nn})\hat x^\star` (14).

    Parameters
    ----------
    estimates : ndarray, shape (N, N, n)
        ``[i, j]`` is robot i's estimate of robot j.
    adjacency : ndarray, shape (N, N)
        ``a_ij = 1`` if robot i receives from robot j at this step.
    """
    n_agents = estimates.shape[0]
    flat = estimates.reshape(n_agents, -1)
    # Dense A @ X costs O(N^2 Nn) but is one BLAS call; at N = 100 it is ~150 us.
    out = adjacency @ flat - adjacency.sum(axis=1)[:, None] * flat
    return out.reshape(estimates.shape)


def observer_rate(
    estimate: FloatArray,
    consensus: FloatArray,
    index: int | FloatArray,
    measured: FloatArray,
    uhat: FloatArray,
    ko: float,
) -> FloatArray:
    r"""Right-hand side of (11).

    Parameters
    ----------
    estimate : ndarray, shape (..., N, n)
        :math:`{}^i\hat x`; leading axes batch over robots.
    consensus : ndarray, shape like ``estimate``
        Neighbour sum (:func:`consensus_sum` or :func:`consensus_sum_graph`).
    index : int or int ndarray, shape (...)
        0-based id of the robot owning each estimate (selects :math:`\Pi_i`).
    measured : ndarray, shape (..., n)
        The owner's measured position [m].
    uhat : ndarray, shape like ``estimate``
        :math:`{}^i\hat u` from :func:`agents.controller.input_estimates` (12), (20).
    ko : float
        Observer gain.
    """
    rate = ko * consensus + uhat
    if np.ndim(index) == 0:
        rate[..., index, :] += ko * (measured - estimate[..., index, :])
    else:
        rows = np.arange(np.shape(index)[0])
        rate[rows, index, :] += ko * (measured - estimate[rows, index, :])
    return rate


def agent_step(
    estimate: ArrayLike,
    neighbours: Sequence[FloatArray] | FloatArray,
    index: int,
    measured: ArrayLike,
    desired: Desired,
    gains: Gains,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    r"""One robot's observer-controller step: what a robot process runs each tick.

    Computes :math:`{}^i\hat u` (20) from its own estimate, takes its own command
    :math:`u_i` (17) from it, and steps (11) by forward Euler with the
    neighbours' estimates and its own measured position of the same step.

    Parameters
    ----------
    estimate : array_like, shape (N, n)
        :math:`{}^i\hat x_k`.
    neighbours : sequence of ndarray (N, n)
        :math:`{}^j\hat x_k` of the neighbours whose estimate arrived.
    index : int
        0-based robot index ``i - 1``.
    measured : array_like, shape (n,)
        Measured own position at step k [m].
    desired : Desired
        Desired tasks at :math:`t_k`.
    gains : Gains
    dt : float
        Step [s].

    Returns
    -------
    next_estimate : ndarray, shape (N, n)
        :math:`{}^i\hat x_{k+1}`.
    command : ndarray, shape (n,)
        :math:`u_i(t_k, {}^i\hat x_k)` [m/s].
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    uhat = input_estimates(estimate, desired, gains)
    command = uhat[index].copy()
    rate = observer_rate(
        estimate, consensus_sum(estimate, neighbours), index,
        np.asarray(measured, dtype=np.float64), uhat, gains.ko,
    )
    return estimate + dt * rate, command


def team_step(
    estimates: FloatArray,
    adjacency: FloatArray,
    measured: FloatArray,
    desired: Desired,
    gains: Gains,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    """Every robot's :func:`agent_step` at once, vectorized (the reference simulator's step).

    Parameters
    ----------
    estimates : ndarray, shape (N, N, n)
    adjacency : ndarray, shape (N, N)
        Links that carry a message at this step.
    measured : ndarray, shape (N, n)

    Returns
    -------
    next_estimates : ndarray, shape (N, N, n)
    commands : ndarray, shape (N, n)
        Each robot's own command, the diagonal of the input estimates.
    """
    n_agents = estimates.shape[0]
    own = np.arange(n_agents)
    uhat = input_estimates(estimates, desired, gains)
    commands = uhat[own, own].copy()
    rate = observer_rate(
        estimates, consensus_sum_graph(estimates, adjacency), own, measured, uhat, gains.ko
    )
    return estimates + dt * rate, commands
