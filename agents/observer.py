r"""The distributed observer (11), one forward-Euler step at a time.

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock.

Agent ``i`` keeps :math:`{}^i\hat x \in \mathbb{R}^{Nn}` as an array ``(N, n)``.
Its rate is

.. math::
    {}^i\dot{\hat x} = k_o\Big(\sum_{j\in N_i} ({}^j\hat x - {}^i\hat x)
        + \Pi_i (x - {}^i\hat x)\Big) + {}^i\hat u ,

where :math:`\Pi_i` keeps only block ``i``: the correction uses the robot's own
measured position.

:func:`consensus_sum`, :func:`consensus_sum_graph` and :func:`observer_rate`
state (11) term by term; they are the specification. Both the robot process
(:func:`agent_step`) and the reference simulator (:func:`team_step`) run the
fused :func:`observer_controller_step`: batched over robots for the simulator,
in its one-robot form (the same operations in the same order, with the
n-vectors as Python floats) for a robot. Besides that, they differ only in how
the neighbour estimates are summed: a list of received estimates for one robot,
a graph over the whole estimate array for the simulator. The tests check the
fused step against ``x + dt * observer_rate(...)`` and a robot's step against
its row of the simulator's.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.controller import Desired, Gains, formation_feedforward
from agents.tasks import FloatArray, mean_weights, row_tiling


def consensus_sum(own: FloatArray, neighbours: Sequence[FloatArray] | FloatArray) -> FloatArray:
    r""":math:`\sum_{j\in N_i} ({}^j\hat x - {}^i\hat x)` for one robot, shape (N, n).

    ``neighbours`` holds the estimates that actually arrived this step (an empty
    sequence when none did: the term is then zero, the neighbour is left out,
    never taken as a zero estimate).
    """
    if len(neighbours) == 0:
        return np.zeros_like(own)
    out = own * -float(len(neighbours))
    for nb in neighbours:
        out += nb
    return out


_INTEGER = (int, np.integer)

# Above this share of present links a dense product beats gathering neighbours.
_DENSE_GRAPH_FILL = 0.25


def neighbour_sum_graph(estimates: FloatArray, adjacency: FloatArray) -> tuple[FloatArray, np.ndarray]:
    r"""For every robot i, :math:`\sum_{j \in N_i} {}^j\hat x` and :math:`|N_i|` from the adjacency.

    Parameters
    ----------
    estimates : ndarray, shape (N, N, n)
        ``[i, j]`` is robot i's estimate of robot j.
    adjacency : ndarray, shape (N, N)
        ``a_ij = 1`` if robot i receives from robot j at this step.

    Returns
    -------
    sums : ndarray, shape (N, N, n)
    degree : int ndarray, shape (N,)

    Notes
    -----
    Sparse graphs gather each robot's neighbours' estimates (O(E N n), one
    gather per neighbour slot); dense ones use one matrix product. Gathering
    avoids multi-threaded BLAS on sparse graphs, which stalls when the machine
    has more runnable processes than cores.
    """
    n_agents = estimates.shape[0]
    recv, send = np.nonzero(adjacency)
    deg = np.bincount(recv, minlength=n_agents)
    if recv.size > _DENSE_GRAPH_FILL * n_agents * n_agents:
        return (adjacency @ estimates.reshape(n_agents, -1)).reshape(estimates.shape), deg
    out = np.zeros_like(estimates)
    if recv.size == 0:
        return out, deg
    # Slot k of robot i holds its k-th neighbour; robots with fewer neighbours
    # point past the end, at a block of zeros.
    slot = np.arange(recv.size) - np.repeat(np.cumsum(deg) - deg, deg)
    table = np.full((n_agents, int(deg.max())), n_agents)
    table[recv, slot] = send
    padded = np.concatenate([estimates, np.zeros((1,) + estimates.shape[1:])])
    for k in range(table.shape[1]):
        out += padded[table[:, k]]
    return out, deg


def consensus_sum_graph(estimates: FloatArray, adjacency: FloatArray) -> FloatArray:
    r"""The neighbour sum of (11) for every robot at once: :math:`-(L \otimes I_{Nn})\hat x^\star` (14)."""
    sums, deg = neighbour_sum_graph(estimates, adjacency)
    out: FloatArray = sums - deg[:, None, None] * estimates
    return out


def observer_rate(
    estimate: FloatArray,
    consensus: FloatArray,
    index: int | NDArray[np.intp],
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
    rate = consensus * ko
    rate += uhat
    if np.ndim(index) == 0:
        rate[..., index, :] += ko * (measured - estimate[..., index, :])
    else:
        rows = np.arange(np.shape(index)[0])
        rate[rows, index, :] += ko * (measured - estimate[rows, index, :])
    return rate


def observer_controller_step(
    estimate: FloatArray,
    neighbour_sum: FloatArray,
    n_neighbours: int | np.ndarray,
    index: int | np.ndarray,
    measured: FloatArray,
    desired: Desired,
    gains: Gains,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    r"""One forward-Euler step of (11) with the input estimate (20), and the own command (17).

    The shared core of :func:`team_step` (the reference simulator, batched
    over robots) and, in its one-robot form :func:`_one_robot_step` (a scalar
    ``index``; the same operations in the same order), of :func:`agent_step`. With :math:`m = \sigma_1(\hat x)`,
    :math:`W` of :func:`agents.controller.formation_feedforward` and
    :math:`s = \dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - m) + k_{2,c} m`, (20) is
    :math:`\hat u = W + s - k_{2,c}\hat x` (:func:`agents.controller.input_estimates`), so

    .. math::
        \hat x^+ = \hat x\,(1 - dt(k_o d + k_{2,c})) + dt\,(W + s) + dt\,k_o \textstyle\sum_{j} {}^j\hat x
            + dt\,k_o\,\Pi_i(y - \hat x)

    with d the number of neighbour estimates received: a few element-wise
    passes over the estimate, which is what makes a robot's step at N = 1000
    cost tens of microseconds.

    Parameters
    ----------
    estimate : ndarray, shape (N, n) with a scalar ``index``, (R, N, n) with an index array
    neighbour_sum : ndarray, shape like ``estimate``
        Sum of the neighbour estimates received (zeros when none). Scratch:
        it is scaled in place.
    n_neighbours : int or int ndarray, shape (...)
    index : int or int ndarray, shape (...)
        0-based id of the robot owning each estimate.
    measured : ndarray, shape (..., n)
        The owner's measured position [m].

    Returns
    -------
    next_estimate : ndarray, shape like ``estimate``
    command : ndarray, shape (..., n)
        The owner's own component of (20), i.e. (17) [m/s].
    """
    if isinstance(index, _INTEGER):
        return _one_robot_step(estimate, neighbour_sum, cast(int, n_neighbours), int(index), measured, desired,
                               gains, dt)
    ko, k1c, k2c = gains.ko, gains.k1c, gains.k2c
    n_agents = estimate.shape[-2]
    m = mean_weights(n_agents) @ estimate  # sigma1 (3), without re-validating the shape
    # s = s1d' + k1c (s1d - m) + k2c m, with one small operation fewer
    shift = (desired.sigma1_dot + k1c * desired.sigma1) + (k2c - k1c) * m  # (R, n)
    feed = formation_feedforward(desired, gains)  # W (N, n), a fresh array
    rows = np.arange(np.shape(index)[0])
    own = estimate[rows, index, :]
    command = (feed[index] + shift) - k2c * own
    deg = np.asarray(n_neighbours, dtype=np.float64)
    nxt = estimate * (1.0 - dt * (ko * deg + k2c))[..., None, None]
    feed *= dt
    nxt += feed
    _add_on_every_row(nxt, dt * shift)
    neighbour_sum *= dt * ko  # the caller's scratch sum, not an input estimate
    nxt += neighbour_sum
    nxt[rows, index, :] += (dt * ko) * (measured - own)
    return nxt, command


def _add_on_every_row(out: FloatArray, v: FloatArray) -> None:
    """``out[..., j, :] += v`` for every row j; out (..., N, n) C-contiguous, v (..., n).

    A plain broadcast runs numpy's inner loop n elements at a time, several
    times slower than a contiguous pass. For n = 2 the rows are viewed as
    complex numbers (the same two additions per row, bit for bit); otherwise
    v is repeated on every row by one BLAS product.
    """
    n_rows, dim = out.shape[-2:]
    if dim == 2 and out.flags.c_contiguous:
        rows = out.view(np.complex128)  # (..., N, 1)
        rows += np.ascontiguousarray(v).view(np.complex128)[..., None, :]  # (..., 1, 1)
    else:
        out += (v @ row_tiling(n_rows, dim)).reshape(out.shape)


def _floats(v: ArrayLike) -> list[float]:
    return v.tolist() if isinstance(v, np.ndarray) else [float(a) for a in cast("Iterable[float]", v)]


def _one_robot_step(
    estimate: FloatArray,
    neighbour_sum: FloatArray,
    n_neighbours: int,
    index: int,
    measured: ArrayLike,
    desired: Desired,
    gains: Gains,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    """:func:`observer_controller_step` for one robot (estimate (N, n)): what a robot process runs.

    The same operations in the same order as the batched path, so a robot and
    the simulator agree to the bit, but the n-vectors (sigma1, the shift s, the
    own row, the command, the correction) are Python floats: on (n,) arrays
    numpy's fixed per-call cost would outweigh the whole N x n passes even
    at N = 1000. The planar case (n = 2, the paper's) unpacks them as pairs and
    adds them through a complex view of the rows.
    """
    ko, k1c, k2c = gains.ko, gains.k1c, gains.k2c
    n_agents, dim = estimate.shape
    feed = formation_feedforward(desired, gains)  # W (N, n), a fresh array
    nxt = estimate * (1.0 - dt * (ko * n_neighbours + k2c))
    c = dt * ko
    kk = k2c - k1c
    if dim == 2 and nxt.flags.c_contiguous:
        mx, my = (mean_weights(n_agents) @ estimate).tolist()  # sigma1 (3)
        sdx, sdy = _floats(desired.sigma1_dot)
        s1x, s1y = _floats(desired.sigma1)
        shx, shy = (sdx + k1c * s1x) + kk * mx, (sdy + k1c * s1y) + kk * my
        wx, wy = feed[index].tolist()
        ox, oy = estimate[index].tolist()
        command = np.array([(wx + shx) - k2c * ox, (wy + shy) - k2c * oy])
        feed *= dt
        nxt += feed
        rows = nxt.view(np.complex128)  # (N, 1): row j is x_j + i y_j
        rows += complex(dt * shx, dt * shy)
        neighbour_sum *= c  # the caller's scratch sum, not an input estimate
        nxt += neighbour_sum
        yx, yy = _floats(measured)
        rows[index, 0] += complex(c * (yx - ox), c * (yy - oy))
        return nxt, command
    m = (mean_weights(n_agents) @ estimate).tolist()
    shift = [(sd + k1c * s1) + kk * mi
             for sd, s1, mi in zip(_floats(desired.sigma1_dot), _floats(desired.sigma1), m, strict=True)]
    own = estimate[index].tolist()
    command = np.array([(w + s) - k2c * o for w, s, o in zip(feed[index].tolist(), shift, own, strict=True)])
    feed *= dt
    nxt += feed
    _add_on_every_row(nxt, np.array([dt * s for s in shift]))
    neighbour_sum *= c
    nxt += neighbour_sum
    own_row = nxt[index]
    own_row += [c * (y - o) for y, o in zip(_floats(measured), own, strict=True)]
    return nxt, command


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
    total = sum_neighbours(estimate, neighbours)
    return _one_robot_step(estimate, total, len(neighbours), int(index), measured, desired, gains, dt)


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
    sums, deg = neighbour_sum_graph(estimates, adjacency)
    return observer_controller_step(estimates, sums, deg, np.arange(estimates.shape[0]), measured,
                                    desired, gains, dt)


def sum_neighbours(estimate: FloatArray, neighbours: Sequence[FloatArray] | FloatArray) -> FloatArray:
    """The sum of the neighbour estimates that arrived, in the order given (zeros when none): what
    :func:`agent_step` adds up before its step (a fresh array)."""
    if len(neighbours) == 0:
        return np.zeros_like(estimate)
    if isinstance(neighbours, np.ndarray):
        total: FloatArray = neighbours.sum(axis=0)
        return total
    if len(neighbours) == 1:
        return neighbours[0].copy()
    total = neighbours[0] + neighbours[1]
    for nb in neighbours[2:]:
        total += nb
    return total


def excluding_step(
    estimate: FloatArray,
    innovation: FloatArray,
    index: int | np.ndarray,
    team: np.ndarray,
    desired: Desired,
    gains: Gains,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    r"""One step of (11) and (17)-(20) with some robots excluded from the team (fault accommodation).

    The controller is the paper's over the team T (the robots of ``team``):
    :math:`\sigma_1` is the mean over T, the formation is ``desired`` (already
    re-planned over T: the excluded robots' offsets are 0), and the input
    estimate of an excluded robot is 0 (it parks):

    .. math::
        {}^i\hat u_j = [j \in T]\,\big(W_j + \dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - m_T)
            - k_{2,c}({}^i\hat x_j - m_T)\big), \qquad
        {}^i\hat x^+ = {}^i\hat x + dt\,(r^i + {}^i\hat u)

    with :math:`m_T` the mean of the team's rows and :math:`r^i` the innovation
    of (11) (:func:`agents.fdi.residual`), so the observer still estimates all N.

    Parameters
    ----------
    estimate : ndarray, shape (N, n) with a scalar ``index``, (R, N, n) with an index array
    innovation : ndarray, shape like ``estimate``
    index : int or int ndarray (R,)
    team : ndarray, shape (N,) or (R, N), bool
        Who is in the team, as each robot sees it.
    desired : Desired
        With ``offsets`` re-planned over the team (:meth:`experiment.scenario.Scenario.desired_team`).

    Returns
    -------
    next_estimate, command : as :func:`observer_controller_step` (the command of an excluded robot is 0)
    """
    k1c, k2c = gains.k1c, gains.k2c
    member = np.asarray(team, dtype=np.float64)
    size = member.sum(axis=-1)
    weights = member / np.maximum(size, 1.0)[..., None]
    m = (estimate * weights[..., :, None]).sum(axis=-2)  # sigma1 over the team, (..., n)
    shift = (desired.sigma1_dot + k1c * desired.sigma1) + (k2c - k1c) * m
    uhat = formation_feedforward(desired, gains) - k2c * estimate
    uhat += shift[..., None, :]
    uhat *= member[..., :, None]
    nxt = estimate + dt * (innovation + uhat)
    if np.ndim(index) == 0:
        return nxt, uhat[index].copy()
    return nxt, uhat[np.arange(np.shape(index)[0]), index]


def neighbour_stack(
    estimates: FloatArray,
    adjacency: FloatArray,
    extra: Sequence[tuple[int, int, FloatArray]] = (),
) -> tuple[FloatArray, NDArray[np.intp]]:
    r"""Every robot's received neighbour estimates side by side, for :func:`trimmed_consensus`.

    Parameters
    ----------
    estimates : ndarray, shape (N, N, n)
        What every robot publishes at this step.
    adjacency : ndarray, shape (N, N)
        ``a_ij = 1`` if robot i receives robot j's estimate of this step.
    extra : sequence of (receiver, sender, estimate (N, n))
        Further estimates a robot receives (0-based ids): a delayed link's older estimate.

    Returns
    -------
    stack : ndarray, shape (N, D, N, n)
        Slot k of robot i holds its k-th received estimate; D is the largest number received, and the
        slots past a robot's own count hold +inf (never kept).
    senders : int ndarray, shape (N, D)
        The 0-based sender of each slot, -1 past a robot's count.
    """
    n_agents = estimates.shape[0]
    recv, send = np.nonzero(adjacency)
    deg = np.bincount(recv, minlength=n_agents)
    slot = np.arange(recv.size) - np.repeat(np.cumsum(deg) - deg, deg)
    count = deg.copy()
    extra_slot = []
    for receiver, _sender, _est in extra:
        extra_slot.append(int(count[receiver]))
        count[receiver] += 1
    width = int(count.max(initial=0))
    stack = np.full((n_agents, width) + estimates.shape[1:], np.inf)
    senders = np.full((n_agents, width), -1, dtype=np.intp)
    stack[recv, slot] = estimates[send]
    senders[recv, slot] = send
    for (receiver, sender, est), k in zip(extra, extra_slot, strict=True):
        stack[receiver, k] = est
        senders[receiver, k] = sender
    return stack, senders


def trimmed_consensus(own: FloatArray, stack: FloatArray, senders: NDArray[np.intp], f: int,
                      anchor: bool = False) -> FloatArray:
    r"""The consensus term of (11) with W-MSR trimming, for R robots at once, shape (R, N, n).

    For every component (robot i's estimate of robot b's coordinate c), of the
    values its neighbours sent, the ``f`` largest *above* its own value and the
    ``f`` smallest *below* it are left out (all of them when fewer are there;
    LeBlanc, Zhang, Koutsoukos, Sundaram, IEEE JSAC 31(4), 2013), and the rest enter as in (11):

    .. math::
        c^i_{b} = \sum_{j \in K^i_b} ({}^j\hat x_b - {}^i\hat x_b)

    with :math:`K^i_b` the senders kept. The term is the sum of the kept
    differences, so its weight grows with the number kept (at most the degree:
    forward Euler's ``dt ko d < 1`` is as stable as the plain observer's);
    the measurement term of (11) is untouched.

    With ``anchor``, robot b's value of its own block (when b is a neighbour)
    is never trimmed nor counted among the values trimmed, and is added after
    the kept ones: the one value tied to a measurement always gets through,
    which converges much faster from the paper's zero start, but lets a lie
    on the liar's own block through (``docs/resilience.md``).

    The values are sorted before they are summed, in ascending order: the sum
    does not depend on the order the estimates arrived in, so a robot process
    (one row, its neighbours in any order) and the simulator (every row, slots
    padded with +inf) get the same bits.

    Parameters
    ----------
    own : ndarray, shape (R, N, n)
        Each robot's own estimate.
    stack : ndarray, shape (R, D, N, n)
        The received estimates (:func:`neighbour_stack`); unused slots +inf.
    senders : int ndarray, shape (R, D)
        Each slot's 0-based sender; -1 for an unused slot.
    f : int
        F, the number of liars to tolerate (>= 0; 0 is the plain consensus sum, in sorted order).
    anchor : bool
        Never trim an owner's value of its own block.

    Returns
    -------
    ndarray, shape (R, N, n), a fresh array
    """
    n_rows, width = senders.shape
    out = np.zeros_like(own)
    if width == 0:
        return out
    n_agents = own.shape[1]
    valid = np.repeat((senders >= 0).sum(axis=1)[:, None], n_agents, axis=1)  # (R, N): values to trim among
    if anchor:
        blocks = np.arange(n_agents)
        owner = senders[:, :, None] == blocks[None, None, :]  # (R, D, N): slot k carries block b's owner
        has_owner = owner.any(axis=1)  # (R, N)
        # The owner's own-block value, set aside: never sorted, never trimmed.
        kept = stack[np.arange(n_rows)[:, None], owner.argmax(axis=1), blocks[None, :]]  # (R, N, n)
        values = np.where(owner[..., None], np.inf, stack)
        valid -= has_owner
    else:
        values = stack.copy()
    values.sort(axis=1)
    below = (values < own[:, None]).sum(axis=1)  # (R, N, n)
    above = valid[..., None] - (values <= own[:, None]).sum(axis=1)
    lo = np.minimum(below, f)
    hi = valid[..., None] - np.minimum(above, f)  # keep slots lo <= k < hi
    for k in range(width):
        keep = (lo <= k) & (k < hi)
        out += np.where(keep, values[:, k] - own, 0.0)
    if anchor:
        out += np.where(has_owner[..., None], kept - own, 0.0)
    return out


def trimmed_consensus_one(own: FloatArray, neighbours: Sequence[FloatArray], senders: Sequence[int],
                          f: int, anchor: bool = False) -> FloatArray:
    """:func:`trimmed_consensus` for one robot: its estimate (N, n), the estimates that arrived and their
    0-based senders (any order); shape (N, n). What a robot process runs."""
    if len(neighbours) == 0:
        return np.zeros_like(own)
    stack = np.stack(neighbours)[None]
    out: FloatArray = trimmed_consensus(own[None], stack, np.asarray([senders], dtype=np.intp), f, anchor)[0]
    return out


def trimmed_agent_step(
    estimate: ArrayLike,
    neighbours: Sequence[FloatArray],
    senders: Sequence[int],
    index: int,
    measured: ArrayLike,
    desired: Desired,
    gains: Gains,
    dt: float,
    f: int,
    anchor: bool = False,
) -> tuple[FloatArray, FloatArray]:
    """:func:`agent_step` with the W-MSR consensus term (:func:`trimmed_consensus_one`; ``senders`` are the
    0-based ids of ``neighbours``): what a robot process runs under ``[resilience] mode = "trimmed"``.

    The fused step takes the trimmed sum of differences as its neighbour term with no neighbour counted
    (d = 0 in :func:`observer_controller_step`'s regrouping), so it is ``x + dt * observer_rate(...)`` with
    the trimmed term in place of the plain one.
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    term = trimmed_consensus_one(estimate, neighbours, senders, f, anchor)
    return _one_robot_step(estimate, term, 0, int(index), measured, desired, gains, dt)

