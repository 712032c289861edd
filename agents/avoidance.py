"""Reactive collision avoidance, run by each robot on what its range finder sees.

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock.

The paper adds "a reactive collision avoidance [that] acts when two robots
come closer than a threshold" (section VII) on top of the controller (17).
Here it is a repulsive velocity added to the robot's command :math:`u_i`,
computed from the relative positions :math:`r_j = x_j - x_i` of the robots
it senses (state points, metres):

.. math::

    v_i^{rep} = \\operatorname{sat}_{v_{max}}\\Big(
        \\sum_{j:\\, 0 < \\|r_j\\| < \\rho}
        k \\Big(\\frac{1}{\\|r_j\\|} - \\frac{1}{\\rho}\\Big)
        \\Big(-\\frac{r_j}{\\|r_j\\|}\\Big) \\Big),

with threshold :math:`\\rho` (m), gain :math:`k` (m^2/s, so the term is a
speed in m/s) and :math:`\\operatorname{sat}_{v_{max}}` scaling the vector
down to norm :math:`v_{max}` when it is longer. Each term points from j to
i, is zero (and continuous) at :math:`\\|r_j\\| = \\rho` and grows like
:math:`k/\\|r_j\\|` as the robots close in.

The defaults below were tuned on two Khepera III unicycles (offset-point
control, :mod:`world.motion`) swapping places head-on at the 0.22 m/s cruise
speed: their centres stay about 17 cm apart (contact at 12 cm) and both
still reach their goals. At 0.35 m/s the closest approach is about 14 cm;
at 0.5 m/s it is no longer enough.

Pure numpy; it knows nothing of the graph, the observer or the clock.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AVOIDANCE_GAIN",
    "AVOIDANCE_MAX_SPEED_M_S",
    "AVOIDANCE_THRESHOLD_M",
    "repulsive_velocity",
]

#: Distance between state points below which a neighbour repels, metres.
#: Two Khepera III facing each other touch when their offset points are only
#: 2 (R - d) = 2 cm apart, so the threshold leaves room to turn away: about
#: 3 diameters, crossed about 0.9 s before contact when both drive at each
#: other at the 0.22 m/s cruise speed.
AVOIDANCE_THRESHOLD_M = 0.4
#: Gain k of the repulsion, m^2/s: at 10 cm the push from one robot is
#: k (1/0.1 - 1/0.4) = 0.45 m/s, twice the cruise speed, so it beats
#: goal seeking well before contact.
AVOIDANCE_GAIN = 0.06
#: Bound on the norm of the repulsive velocity, m/s (the wheel limit of
#: :data:`world.motion.MAX_WHEEL_SPEED_M_S`; more could not be executed).
AVOIDANCE_MAX_SPEED_M_S = 0.5


def repulsive_velocity(
    relative_positions: ArrayLike,
    threshold_m: float = AVOIDANCE_THRESHOLD_M,
    gain: float = AVOIDANCE_GAIN,
    max_speed: float = AVOIDANCE_MAX_SPEED_M_S,
) -> NDArray[np.float64]:
    """Velocity pushing robot i away from the robots it senses too close.

    .. math::

        v = \\operatorname{sat}_{v_{max}}\\Big(\\sum_{0 < d_j < \\rho}
            k \\big(1/d_j - 1/\\rho\\big)\\,(-r_j / d_j)\\Big),
        \\qquad d_j = \\|r_j\\|

    Parameters
    ----------
    relative_positions : array_like, shape (m, 2)
        :math:`r_j = x_j - x_i` for the m sensed robots, metres; ``m = 0``
        (shape ``(0, 2)``) is allowed.
    threshold_m : float, optional
        Threshold :math:`\\rho > 0`, metres.
    gain : float, optional
        Gain :math:`k \\ge 0`, m^2/s.
    max_speed : float, optional
        Bound :math:`v_{max} > 0` on the norm of the result, m/s
        (``numpy.inf`` for none).

    Returns
    -------
    numpy.ndarray, shape (2,)
        Repulsive velocity, m/s; zero when no robot is closer than the
        threshold. A neighbour at exactly the same point gives no direction
        and is ignored.

    Raises
    ------
    ValueError
        If ``relative_positions`` is not of shape (m, 2) or not finite, or a
        parameter is out of range.
    """
    r = np.asarray(relative_positions, dtype=float)
    if r.size == 0:
        r = r.reshape(0, 2)
    if r.ndim != 2 or r.shape[1] != 2:
        raise ValueError(f"relative_positions must have shape (m, 2), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("relative_positions must be finite (no NaN or inf)")
    rho = float(threshold_m)
    if not (math.isfinite(rho) and rho > 0.0):
        raise ValueError(f"threshold_m must be a positive finite number, got {threshold_m!r}")
    k = float(gain)
    if not (math.isfinite(k) and k >= 0.0):
        raise ValueError(f"gain must be a non-negative finite number, got {gain!r}")
    vmax = float(max_speed)
    if not vmax > 0.0:
        raise ValueError(f"max_speed must be positive, got {max_speed!r}")

    d = np.hypot(r[:, 0], r[:, 1])
    close = (d > 0.0) & (d < rho)
    if not np.any(close):
        return np.zeros(2)
    rc, dc = r[close], d[close]
    magnitude = k * (1.0 / dc - 1.0 / rho)
    v: NDArray[np.float64] = -np.sum((magnitude / dc)[:, None] * rc, axis=0)
    speed = float(np.hypot(v[0], v[1]))
    if speed > vmax:
        v *= vmax / speed
    return v
