r"""Decentralized control law (17)-(20) and the centralized baseline (7)-(8).

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock.

The desired task values and their derivatives at one instant are passed in as a
:class:`Desired`; the time itself never enters here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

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
        """Instant ``k`` of a batch evaluated over many times."""
        offsets, offsets_dot = self.offsets, self.offsets_dot
        if offsets is None or offsets_dot is None:  # they come as a pair
            return Desired(self.sigma1[k], self.sigma1_dot[k], self.sigma2[k], self.sigma2_dot[k])
        return Desired(self.sigma1[k], self.sigma1_dot[k], self.sigma2[k], self.sigma2_dot[k],
                       offsets[k], offsets_dot[k])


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
