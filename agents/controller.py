r"""Decentralized control law (17)-(20) and the centralized baseline (7)-(8).

The desired task values and their derivatives at one instant are passed in as a
:class:`Desired`; the time itself never enters here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from agents.tasks import FloatArray, j2_pinv_apply, j2_pinv_row, sigma1, sigma2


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

    def at(self, k: int) -> Desired:
        """Instant ``k`` of a batch evaluated over many times."""
        return Desired(self.sigma1[k], self.sigma1_dot[k], self.sigma2[k], self.sigma2_dot[k])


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


def _task_velocities(estimate: FloatArray, desired: Desired, gains: Gains):
    # (18) without the J2+ part, and the argument of J2+ in (19)/(20)
    v1 = desired.sigma1_dot + gains.k1c * (desired.sigma1 - sigma1(estimate))
    v2 = desired.sigma2_dot + gains.k2c * (desired.sigma2 - sigma2(estimate))
    return v1, v2


def input_estimates(estimate: ArrayLike, desired: Desired, gains: Gains) -> FloatArray:
    r"""Every robot's input as estimated from one estimate: (20), stacked as (12).

    .. math::
        u_j(t, {}^i\hat x) = \dot\sigma_{1,d} + k_{1,c}(\sigma_{1,d} - \sigma_1({}^i\hat x))
            + J^\dagger_{2,j}\big(\dot\sigma_{2,d} + k_{2,c}(\sigma_{2,d} - \sigma_2({}^i\hat x))\big)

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
    v1, v2 = _task_velocities(estimate, desired, gains)
    return v1[..., None, :] + j2_pinv_apply(v2)


def control_input(estimate: ArrayLike, index: int, desired: Desired, gains: Gains) -> FloatArray:
    """Robot ``index`` (0-based)'s own command (17)-(19) from its estimate, shape (n,) [m/s]."""
    estimate = np.asarray(estimate, dtype=np.float64)
    v1, v2 = _task_velocities(estimate, desired, gains)
    return v1 + j2_pinv_row(v2, index)


def centralized_input(x: ArrayLike, desired: Desired, gains: Gains) -> FloatArray:
    r"""Centralized law (7)-(8) on the true state, shape (N, n).

    With :math:`J_1^\dagger = 1_N \otimes I_n` it is (20) evaluated on ``x``
    itself, so the two tasks decay as :math:`\dot{\tilde\sigma}_l = -k_{l,c}\tilde\sigma_l` (10).
    """
    return input_estimates(x, desired, gains)
