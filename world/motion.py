"""Low-level motion controller of a differential-drive robot (Khepera III).

Floor 1 (pure): numpy in, numpy out; no Zenoh, no clock.

The formation controller (17) treats every robot as a single integrator
:math:`\\dot x_i = u_i`. A differential-drive robot is a unicycle, so the
state point :math:`x_i` is taken to be the *offset point* at distance
:math:`d` ahead of the wheel-axle centre :math:`c_i` along the heading
:math:`\\theta_i`:

.. math::

    x_i = c_i + d \\begin{bmatrix} \\cos\\theta_i \\\\ \\sin\\theta_i \\end{bmatrix},
    \\qquad
    \\dot x_i = \\underbrace{\\begin{bmatrix}
        \\cos\\theta_i & -d\\sin\\theta_i \\\\
        \\sin\\theta_i & d\\cos\\theta_i
    \\end{bmatrix}}_{M(\\theta_i)}
    \\begin{bmatrix} v_i \\\\ \\omega_i \\end{bmatrix}.

:math:`M(\\theta)` is invertible for :math:`d > 0`, so any velocity of the
offset point can be produced exactly (near-identity / feedback
linearization): the single-integrator model of the paper holds for
:math:`x_i` as long as the wheel speeds do not saturate.

Everything here is pure numpy and vectorized over robots: arrays of shape
``(N, 2)`` for planar vectors and ``(N,)`` for headings and speeds.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MAX_WHEEL_SPEED_M_S",
    "OFFSET_M",
    "ROBOT_RADIUS_M",
    "WHEEL_BASE_M",
    "axle_from_offset",
    "offset_point",
    "offset_point_velocity",
    "unicycle_command",
    "wheel_speeds",
]

#: Khepera III body radius (12 cm diameter), metres.
ROBOT_RADIUS_M = 0.06
#: Khepera III distance between the two wheels, metres.
WHEEL_BASE_M = 0.0884
#: Wheel rim speed limit, m/s. A chosen limit, not a datasheet figure: it is
#: well above the 0.22 m/s cruise speed of the experiment, so saturation only
#: bites during transients (large initial errors, collision avoidance).
MAX_WHEEL_SPEED_M_S = 0.5
#: Distance d of the controlled offset point ahead of the axle centre, metres.
#: Small enough to stay inside the 6 cm body, large enough that the angular
#: velocity w = (...)/d it asks for stays moderate.
OFFSET_M = 0.05


def _as_vectors(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _as_scalars(name: str, value: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _check_positive(name: str, value: float, allow_inf: bool = False) -> float:
    value = float(value)
    if not (value > 0.0) or (np.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


def _heading_vectors(theta: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def offset_point(
    axle_xy: ArrayLike, theta: ArrayLike, offset: float = OFFSET_M
) -> NDArray[np.float64]:
    """Offset points of robots given their axle centres and headings.

    .. math:: x_i = c_i + d\\,(\\cos\\theta_i, \\sin\\theta_i)

    Parameters
    ----------
    axle_xy : array_like, shape (N, 2)
        Wheel-axle centres :math:`c_i`, metres.
    theta : array_like, shape (N,)
        Headings :math:`\\theta_i`, radians.
    offset : float, optional
        Offset distance :math:`d`, metres.

    Returns
    -------
    numpy.ndarray, shape (N, 2)
        Offset points :math:`x_i`, metres.
    """
    c = _as_vectors("axle_xy", axle_xy)
    th = _as_scalars("theta", theta, c.shape[0])
    return c + float(offset) * _heading_vectors(th)


def axle_from_offset(
    point: ArrayLike, theta: ArrayLike, offset: float = OFFSET_M
) -> NDArray[np.float64]:
    """Axle centres of robots given their offset points and headings.

    Inverse of :func:`offset_point`:
    :math:`c_i = x_i - d\\,(\\cos\\theta_i, \\sin\\theta_i)`.

    Parameters
    ----------
    point : array_like, shape (N, 2)
        Offset points :math:`x_i`, metres.
    theta : array_like, shape (N,)
        Headings :math:`\\theta_i`, radians.
    offset : float, optional
        Offset distance :math:`d`, metres.

    Returns
    -------
    numpy.ndarray, shape (N, 2)
        Axle centres :math:`c_i`, metres.
    """
    x = _as_vectors("point", point)
    th = _as_scalars("theta", theta, x.shape[0])
    return x - float(offset) * _heading_vectors(th)


def wheel_speeds(
    v: ArrayLike, w: ArrayLike, wheel_base: float = WHEEL_BASE_M
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Left and right wheel rim speeds of a differential drive.

    .. math:: v_l = v - \\omega b / 2, \\qquad v_r = v + \\omega b / 2

    Parameters
    ----------
    v : array_like, shape (N,)
        Linear speeds of the axle centres, m/s.
    w : array_like, shape (N,)
        Angular velocities, rad/s (counter-clockwise positive).
    wheel_base : float, optional
        Distance :math:`b` between the wheels, metres.

    Returns
    -------
    vl, vr : numpy.ndarray, shape (N,)
        Left and right wheel speeds, m/s.
    """
    v_arr = np.asarray(v, dtype=float)
    w_arr = np.asarray(w, dtype=float)
    if v_arr.shape != w_arr.shape:
        raise ValueError(f"v and w must have the same shape, got {v_arr.shape} and {w_arr.shape}")
    half = 0.5 * _check_positive("wheel_base", wheel_base)
    return v_arr - w_arr * half, v_arr + w_arr * half


def unicycle_command(
    u: ArrayLike,
    theta: ArrayLike,
    offset: float = OFFSET_M,
    wheel_base: float = WHEEL_BASE_M,
    max_wheel_speed: float = MAX_WHEEL_SPEED_M_S,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Linear and angular velocity that move the offset point with velocity ``u``.

    Exact inversion of the offset-point kinematics, :math:`(v, \\omega) =
    M(\\theta)^{-1} u`:

    .. math::

        v = \\cos\\theta\\, u_x + \\sin\\theta\\, u_y, \\qquad
        \\omega = \\frac{-\\sin\\theta\\, u_x + \\cos\\theta\\, u_y}{d}.

    The wheel speeds :math:`v_{l,r} = v \\mp \\omega b/2` are then saturated
    by scaling *both* by the same factor
    :math:`s = \\min(1, v_{max} / \\max(|v_l|, |v_r|))`, i.e.
    :math:`(v, \\omega) \\leftarrow s\\,(v, \\omega)`. This keeps the
    curvature :math:`\\omega / v` (the robot follows the same arc, only
    slower), so the offset point still moves along ``u``, at reduced speed.

    Parameters
    ----------
    u : array_like, shape (N, 2)
        Commanded velocities of the offset points, m/s (the single-integrator
        input of (1), produced by the controller (17)).
    theta : array_like, shape (N,)
        Current headings, radians.
    offset : float, optional
        Offset distance :math:`d > 0`, metres.
    wheel_base : float, optional
        Wheel base :math:`b > 0`, metres.
    max_wheel_speed : float, optional
        Wheel speed limit :math:`v_{max} > 0`, m/s; ``numpy.inf`` disables
        saturation.

    Returns
    -------
    v : numpy.ndarray, shape (N,)
        Linear speeds of the axle centres, m/s.
    w : numpy.ndarray, shape (N,)
        Angular velocities, rad/s.
    """
    u_arr = _as_vectors("u", u)
    th = _as_scalars("theta", theta, u_arr.shape[0])
    d = _check_positive("offset", offset)
    limit = _check_positive("max_wheel_speed", max_wheel_speed, allow_inf=True)
    c, s = np.cos(th), np.sin(th)
    v = c * u_arr[:, 0] + s * u_arr[:, 1]
    w = (-s * u_arr[:, 0] + c * u_arr[:, 1]) / d
    vl, vr = wheel_speeds(v, w, wheel_base)
    peak = np.maximum(np.abs(vl), np.abs(vr))
    # Only shrink, never amplify; peak == 0 leaves a zero command untouched.
    scale = np.where(peak > limit, limit / np.maximum(peak, np.finfo(float).tiny), 1.0)
    return v * scale, w * scale


def offset_point_velocity(
    v: ArrayLike, w: ArrayLike, theta: ArrayLike, offset: float = OFFSET_M
) -> NDArray[np.float64]:
    """Velocity of the offset point produced by a unicycle command.

    .. math::

        \\dot x = v\\,(\\cos\\theta, \\sin\\theta) + d\\,\\omega\\,(-\\sin\\theta, \\cos\\theta)

    The forward map :math:`M(\\theta)` inverted by :func:`unicycle_command`.

    Parameters
    ----------
    v : array_like, shape (N,)
        Linear speeds of the axle centres, m/s.
    w : array_like, shape (N,)
        Angular velocities, rad/s.
    theta : array_like, shape (N,)
        Headings, radians.
    offset : float, optional
        Offset distance :math:`d`, metres.

    Returns
    -------
    numpy.ndarray, shape (N, 2)
        Velocities of the offset points, m/s.
    """
    th = np.asarray(theta, dtype=float)
    if th.ndim != 1:
        raise ValueError(f"theta must have shape (N,), got {th.shape}")
    v_arr = _as_scalars("v", v, th.shape[0])
    w_arr = _as_scalars("w", w, th.shape[0])
    c, s = np.cos(th), np.sin(th)
    d = float(offset)
    return np.stack([v_arr * c - d * w_arr * s, v_arr * s + d * w_arr * c], axis=-1)
