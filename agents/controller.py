r"""Decentralized control law (17)-(20) and the centralized baseline (7)-(8).

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock.

The desired task values and their derivatives at one instant are passed in as a
:class:`Desired`; the time itself never enters here.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, cast

import numpy as np
from numpy.typing import ArrayLike

from agents.tasks import FloatArray, j2_pinv_apply, j2_pinv_row, sigma1


class Desired(NamedTuple):
    r"""Desired tasks at one instant (or a batch of instants, leading axes).

    Attributes
    ----------
    sigma1, sigma1_dot : ndarray, shape (..., n)
        :math:`\sigma_{1,d}` [m] and :math:`\dot\sigma_{1,d}` [m/s].
    sigma2, sigma2_dot : ndarray, shape (..., N-1, n)
        :math:`\sigma_{2,d}` [m] and :math:`\dot\sigma_{2,d}` [m/s].
    """

    sigma1: FloatArray
    sigma1_dot: FloatArray
    sigma2: FloatArray
    sigma2_dot: FloatArray
    #: Optional offsets p (..., N, n) with sum_i p_i = 0 and sigma2 = J2 p, and
    #: their derivative: then J2+ sigma2 = p exactly, with no cumulative sum.
    offsets: FloatArray | None = None
    offsets_dot: FloatArray | None = None

    def at(self, k: int) -> Desired:
        """Instant ``k`` of a batch evaluated over many times.

        With offsets, the instant also knows its batch and ``k`` (:class:`_Instant`), so that a step can
        take the feedforward of :func:`step_terms` from a table computed for a block of steps at once
        instead of computing it every step."""
        offsets, offsets_dot = self.offsets, self.offsets_dot
        if offsets is None or offsets_dot is None:  # they come as a pair
            return Desired(self.sigma1[k], self.sigma1_dot[k], self.sigma2[k], self.sigma2_dot[k])
        inst = _Instant(self.sigma1[k], self.sigma1_dot[k], self.sigma2[k], self.sigma2_dot[k],
                        offsets[k], offsets_dot[k])
        inst.batch, inst.k = self, k
        return inst


class _Instant(Desired):
    """An instant of a batch (:meth:`Desired.at`): the same tuple, and the batch and the step it was taken
    from (attributes, not fields: it unpacks, compares and replaces as a plain :class:`Desired`)."""

    batch: Desired
    k: int


@dataclass(frozen=True)
class Gains:
    """Observer and controller gains: ``ko`` in (11), ``k1c`` in (18), ``k2c`` in (19) [1/s]."""

    ko: float
    k1c: float
    k2c: float

    def __post_init__(self) -> None:
        for name in ("ko", "k1c", "k2c"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"gain {name} must be a finite number > 0; got {value!r}")


def formation_feedforward(desired: Desired, gains: Gains) -> FloatArray:
    r""":math:`W = J_2^\dagger(\dot\sigma_{2,d} + k_{2,c}\sigma_{2,d})`, shape (N, n), shared by every robot.

    With offsets given, :math:`W = \dot p + k_{2,c} p` (``docs/equations.md``: :math:`J_2^\dagger J_2 p = p`
    for mean-free p); otherwise (35)-(37) by cumulative sum.
    """
    offsets, offsets_dot = desired.offsets, desired.offsets_dot
    if offsets is not None and offsets_dot is not None:  # they come as a pair
        return offsets_dot + gains.k2c * offsets
    return j2_pinv_apply(desired.sigma2_dot + gains.k2c * desired.sigma2)


#: Steps of a batch whose feedforward :func:`step_terms` computes at once (a table of 2 x 64 x N x n floats).
_BLOCK = 64


class StepTerms(NamedTuple):
    r"""What a step of (11) and (20) takes from the desired tasks at one instant, for given gains and dt.

    Attributes
    ----------
    feed : ndarray, shape (N, n)
        :math:`W` of :func:`formation_feedforward`. **Read-only use**: it may be a row of a shared table.
    feed_dt : ndarray, shape (N, n)
        ``feed * dt``, the same bits (read-only use, as ``feed``).
    base : ndarray, shape (n,)
        :math:`\dot\sigma_{1,d} + k_{1,c}\sigma_{1,d}` (read-only use).
    """

    feed: FloatArray
    feed_dt: FloatArray
    base: FloatArray


class _Block(NamedTuple):
    gains: Gains
    dt: float
    start: int
    stop: int
    feed: FloatArray
    feed_dt: FloatArray
    base: FloatArray


# The newest block of each batch (a robot or the simulator steps through its batch in order), by the id of
# the batch's offsets array, held weakly with it: the entry goes with the array, and an id reused by another
# array is not taken for it.
_BLOCKS: dict[int, tuple[weakref.ref[FloatArray], _Block]] = {}


def _forget(key: int) -> Callable[[object], None]:
    def forget(_ref: object) -> None:
        _BLOCKS.pop(key, None)
    return forget


def step_terms(desired: Desired, gains: Gains, dt: float) -> StepTerms:
    r""":math:`W`, :math:`dt\,W` and :math:`\dot\sigma_{1,d} + k_{1,c}\sigma_{1,d}` at one instant.

    For an instant of a batch with offsets (:meth:`Desired.at`, what the simulator and every robot process
    step with), the rows of a table computed once for :data:`_BLOCK` steps of the batch: each element is the
    same operations on the same values as one instant's (elementwise, no reduction), so the same bits, for a
    fraction of the calls. Otherwise computed for the instant. The arrays are for reading only.
    """
    if type(desired) is _Instant and desired.k >= 0:
        k, offsets = desired.k, desired.batch.offsets
        entry = _BLOCKS.get(id(offsets))
        if entry is not None and entry[0]() is offsets:
            got = entry[1]
            if got.gains is gains and got.dt == dt and got.start <= k < got.stop:
                j = k - got.start
                return StepTerms(got.feed[j], got.feed_dt[j], got.base[j])
        key = id(offsets)
        got = _block(desired.batch, k - k % _BLOCK, gains, dt)
        _BLOCKS[key] = (weakref.ref(cast(FloatArray, offsets), _forget(key)), got)
        j = k - got.start
        return StepTerms(got.feed[j], got.feed_dt[j], got.base[j])
    feed = formation_feedforward(desired, gains)
    return StepTerms(feed, feed * dt, desired.sigma1_dot + gains.k1c * desired.sigma1)


def _block(batch: Desired, start: int, gains: Gains, dt: float) -> _Block:
    """:data:`_BLOCK` steps of a batch with offsets from ``start``: :func:`formation_feedforward`, times dt,
    and the centroid term, each computed as for one instant, over the block at once."""
    window = slice(start, start + _BLOCK)
    offsets, offsets_dot = batch.offsets, batch.offsets_dot
    assert offsets is not None and offsets_dot is not None  # an _Instant's batch has offsets
    feed = offsets_dot[window] + gains.k2c * offsets[window]
    return _Block(gains, dt, start, start + feed.shape[0], feed, feed * dt,
                  batch.sigma1_dot[window] + gains.k1c * batch.sigma1[window])


def input_estimates(estimate: ArrayLike, desired: Desired, gains: Gains) -> FloatArray:
    r"""Every robot's input as estimated from one estimate: (20), stacked as (12).

    .. math::
        u_j(t, {}^i\hat x) = \dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - \sigma_1({}^i\hat x))
            + J^\dagger_{2,j}\big(\dot\sigma_{2,d} + k_{2,c}(\sigma_{2,d} - \sigma_2({}^i\hat x))\big)

    computed as :math:`W_j + \dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - m) - k_{2,c}({}^i\hat x_j - m)`,
    with :math:`m = \sigma_1({}^i\hat x)` and :math:`W` of :func:`formation_feedforward`,
    since :math:`J_2^\dagger J_2 y = y - \bar y` (``docs/equations.md``): a handful of
    element-wise operations on the estimate, no cumulative sum over it.

    Parameters
    ----------
    estimate : array_like, shape (..., N, n)
        One robot's estimate :math:`{}^i\hat x` (or a stack of them).
    desired : Desired
    gains : Gains

    Returns
    -------
    ndarray, shape (..., N, n)
        :math:`{}^i\hat u`; row ``j`` is :math:`u_{j+1}(t, {}^i\hat x)` [m/s].
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    m = sigma1(estimate)
    k2c = gains.k2c
    shift = desired.sigma1_dot + gains.k1c * (desired.sigma1 - m) + k2c * m  # (..., n)
    out: FloatArray = estimate * -k2c
    out += formation_feedforward(desired, gains)
    out += shift[..., None, :]
    return out


def control_input(estimate: ArrayLike, index: int, desired: Desired, gains: Gains) -> FloatArray:
    """Robot ``index`` (0-based)'s own command (17)-(19) from its estimate, shape (n,) [m/s]."""
    estimate = np.asarray(estimate, dtype=np.float64)
    m = sigma1(estimate)
    offsets, offsets_dot = desired.offsets, desired.offsets_dot
    if offsets is not None and offsets_dot is not None:  # they come as a pair
        w = offsets_dot[index] + gains.k2c * offsets[index]
    else:
        w = j2_pinv_row(desired.sigma2_dot + gains.k2c * desired.sigma2, index)
    u: FloatArray = (desired.sigma1_dot + gains.k1c * (desired.sigma1 - m)
                     + w - gains.k2c * (estimate[..., index, :] - m))
    return u


def centralized_input(x: ArrayLike, desired: Desired, gains: Gains) -> FloatArray:
    r"""Centralized law (7)-(8) on the state ``x`` it is given, shape (N, n).

    With :math:`J_1^\dagger = 1_N \otimes I_n` it is (20) evaluated on ``x``
    itself, so on the true state the two tasks decay as
    :math:`\dot{\tilde\sigma}_l = -k_{l,c}\tilde\sigma_l` (10). The reference
    simulator gives it the measured positions, so with measurement noise on
    the errors settle at the noise level instead.
    """
    return input_estimates(x, desired, gains)
