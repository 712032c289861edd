r"""Desired centroid paths and formations with exact time derivatives.

Floor 1 (pure): numpy in, numpy out; time is an argument, no clock.

Every reference is a pure function of time ``t`` (a float or an array of times,
shape ``(T,)``); nothing reads a clock. A centroid path returns
:math:`\sigma_{1,d}(t), \dot\sigma_{1,d}(t)` of shape ``(..., n)``; a formation
returns offsets :math:`p_i(t)` from the centroid and their derivatives, shape
``(..., N, n)``, with :math:`\sum_i p_i = 0`, so :math:`\sigma_{2,d} = J_2 p` and
:math:`J_2^\dagger\sigma_{2,d} = p` (``docs/equations.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from agents.controller import Desired
from agents.tasks import FloatArray

# The paper's experiment, section VII: a U from [1.4, 1.4] m to [2.0, 1.4] m,
# 5.2 m long. Two 2.3 m legs along +y joined by a 0.6 m base at y = 3.7 m, so the
# U opens towards -y (an upside-down U, as seen with +y up).
U_PATH_POINTS = ((1.4, 1.4), (1.4, 3.7), (2.0, 3.7), (2.0, 1.4))
U_PATH_CRUISE_M_S = 0.22
U_PATH_ACCEL_M_S2 = 0.1  # not given in the paper; 2.2 s ramps


class CentroidPath(Protocol):
    # read-only, so that the frozen dataclasses below (whose ``dim`` is a property) are CentroidPaths
    @property
    def dim(self) -> int: ...

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]: ...


class Formation(Protocol):
    @property
    def n_agents(self) -> int: ...

    @property
    def dim(self) -> int: ...

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]: ...


def _times(t: ArrayLike) -> FloatArray:
    return np.asarray(t, dtype=np.float64)


@dataclass(frozen=True)
class StaticPoint:
    """A centroid at rest at ``point`` [m]."""

    point: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.point)

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        t = _times(t)
        p = np.broadcast_to(np.asarray(self.point, float), t.shape + (self.dim,)).copy()
        return p, np.zeros_like(p)


@dataclass(frozen=True)
class TrapezoidalProfile:
    r"""Arc length :math:`s(t)` over a path of ``length`` [m], at rest at both ends.

    Accelerates at ``accel`` [m/s^2] up to ``cruise_speed`` [m/s], cruises, and
    decelerates at ``accel`` to stop exactly at ``length``. When the path is too
    short to reach cruise speed the profile is triangular with peak speed
    :math:`\sqrt{a L}`. Before ``t = 0`` it rests at 0, after the end at ``length``.
    """

    length: float
    cruise_speed: float
    accel: float

    def __post_init__(self) -> None:
        if self.cruise_speed <= 0 or self.accel <= 0 or self.length < 0:
            raise ValueError(
                "trapezoidal profile needs cruise_speed > 0, accel > 0, length >= 0; got "
                f"{self.cruise_speed}, {self.accel}, {self.length}"
            )

    @property
    def peak_speed(self) -> float:
        return min(self.cruise_speed, float(np.sqrt(self.accel * self.length)))

    @property
    def ramp_time(self) -> float:
        return self.peak_speed / self.accel

    @property
    def duration(self) -> float:
        vp = self.peak_speed
        if vp == 0:
            return 0.0
        cruise = (self.length - vp * vp / self.accel) / vp
        return 2 * self.ramp_time + max(cruise, 0.0)

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        t = _times(t)
        a, vp, ta, total = self.accel, self.peak_speed, self.ramp_time, self.duration
        tc = np.clip(t, 0.0, total)
        t_dec = total - ta
        s = np.where(
            tc < ta,
            0.5 * a * tc**2,
            np.where(
                tc <= t_dec,
                0.5 * a * ta**2 + vp * (tc - ta),
                self.length - 0.5 * a * (total - tc) ** 2,
            ),
        )
        v = np.where(tc < ta, a * tc, np.where(tc <= t_dec, vp, a * (total - tc)))
        v = np.where((t < 0) | (t > total), 0.0, v)
        return s, v


@dataclass(frozen=True)
class Waypoints:
    """A polyline through ``points`` traversed with a :class:`TrapezoidalProfile` along arc length."""

    points: tuple[tuple[float, ...], ...]
    cruise_speed: float
    accel: float
    _cum: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2:
            raise ValueError(f"waypoints need at least two points of equal dimension; got {pts.shape}")
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(seg == 0):
            raise ValueError("waypoints: two consecutive points are equal")
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(seg)]))
        TrapezoidalProfile(float(self._cum[-1]), self.cruise_speed, self.accel)

    @property
    def dim(self) -> int:
        return len(self.points[0])

    @property
    def length(self) -> float:
        return float(self._cum[-1])

    @property
    def profile(self) -> TrapezoidalProfile:
        return TrapezoidalProfile(self.length, self.cruise_speed, self.accel)

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        pts = np.asarray(self.points, dtype=np.float64)
        s, v = self.profile(t)
        seg = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(pts) - 2)
        seg_len = self._cum[seg + 1] - self._cum[seg]
        direction = (pts[seg + 1] - pts[seg]) / seg_len[..., None]
        pos = pts[seg] + direction * (s - self._cum[seg])[..., None]
        return pos, direction * v[..., None]


def u_path() -> Waypoints:
    """The paper's U-shaped centroid path (section VII); see :data:`U_PATH_POINTS`."""
    return Waypoints(U_PATH_POINTS, U_PATH_CRUISE_M_S, U_PATH_ACCEL_M_S2)


@dataclass(frozen=True)
class CirclePath:
    """Centroid on a circle of ``radius`` [m] about ``center``, one lap every ``period`` [s]."""

    center: tuple[float, ...]
    radius: float
    period: float

    def __post_init__(self) -> None:
        if len(self.center) < 2:
            raise ValueError("circle centroid path needs dim >= 2")
        if self.radius <= 0 or self.period <= 0:
            raise ValueError(f"circle needs radius > 0 and period > 0; got {self.radius}, {self.period}")

    @property
    def dim(self) -> int:
        return len(self.center)

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        t = _times(t)
        w = 2 * np.pi / self.period
        pos = np.broadcast_to(np.asarray(self.center, float), t.shape + (self.dim,)).copy()
        vel = np.zeros_like(pos)
        pos[..., 0] += self.radius * np.cos(w * t)
        pos[..., 1] += self.radius * np.sin(w * t)
        vel[..., 0] = -self.radius * w * np.sin(w * t)
        vel[..., 1] = self.radius * w * np.cos(w * t)
        return pos, vel


@dataclass(frozen=True)
class OffsetFormation:
    r"""Offsets :math:`p_i(t) = s(t) R(\theta(t)) p_i^0` from the centroid.

    ``base`` is mean-removed on construction. :math:`\theta = \omega t` with
    ``rotation_rate`` :math:`\omega` [rad/s] rotates in the plane of the first
    two coordinates; :math:`s = 1 + \dot s\, t` with ``scale_rate`` :math:`\dot s`
    [1/s]. Derivatives are exact:
    :math:`\dot p_i = \dot s R p_i^0 + s \omega R' p_i^0`.
    """

    base: FloatArray
    rotation_rate: float = 0.0
    scale_rate: float = 0.0
    #: The radius when the base is the circle of :func:`circle_offsets` (a team re-planned over fewer
    #: robots then takes the M-robot circle, :meth:`for_team`); None for offsets given one by one.
    circle_radius: float | None = None

    def __post_init__(self) -> None:
        base = np.asarray(self.base, dtype=np.float64)
        if base.ndim != 2 or base.shape[0] < 2 or base.shape[1] < 1:
            raise ValueError(f"formation offsets must have shape (N >= 2, n >= 1); got {base.shape}")
        if self.rotation_rate != 0.0 and base.shape[1] < 2:
            raise ValueError("formation rotation_rate needs dim >= 2")
        object.__setattr__(self, "base", base - base.mean(axis=0))

    @property
    def n_agents(self) -> int:
        return int(self.base.shape[0])

    @property
    def dim(self) -> int:
        return int(self.base.shape[1])

    def for_team(self, team: ArrayLike) -> OffsetFormation:
        """The formation re-planned over the robots of ``team`` ((N,) bool), the others' offsets 0.

        A circle gives the M team robots, in id order, the slots of the M-robot
        circle of the same radius; offsets given one by one keep the team's,
        re-centred on their mean. Rotation and scale rates carry over.
        """
        team = np.asarray(team, dtype=bool)
        if team.shape != (self.n_agents,):
            raise ValueError(f"team must be {self.n_agents} booleans; got shape {team.shape}")
        base = np.zeros_like(self.base)
        m = int(team.sum())
        if m:
            if self.circle_radius is not None:
                part = circle_offsets(m, self.circle_radius, self.dim)
            else:
                part = self.base[team]
            base[team] = part - part.mean(axis=0)
        return OffsetFormation(base, self.rotation_rate, self.scale_rate, self.circle_radius)

    def __call__(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        t = _times(t)
        tt = t[..., None, None]
        scale = 1.0 + self.scale_rate * tt
        p0 = np.broadcast_to(self.base, t.shape + self.base.shape)
        if self.rotation_rate == 0.0:
            return scale * p0, self.scale_rate * p0 + np.zeros_like(scale)
        th = self.rotation_rate * tt
        c, s = np.cos(th), np.sin(th)
        rot = p0.copy()
        drot = np.zeros_like(p0)
        x, y = p0[..., 0], p0[..., 1]
        rot[..., 0] = (c[..., 0] * x - s[..., 0] * y)
        rot[..., 1] = (s[..., 0] * x + c[..., 0] * y)
        drot[..., 0] = self.rotation_rate * (-s[..., 0] * x - c[..., 0] * y)
        drot[..., 1] = self.rotation_rate * (c[..., 0] * x - s[..., 0] * y)
        return scale * rot, self.scale_rate * rot + scale * drot


def circle_offsets(n_agents: int, radius: float, dim: int = 2) -> FloatArray:
    r"""The circular formation :math:`p_i = r[\cos(2\pi(i-1)/N), \sin(2\pi(i-1)/N)]`."""
    if dim < 2:
        raise ValueError("a circle formation needs dim >= 2")
    if radius <= 0:
        raise ValueError(f"circle formation radius must be > 0; got {radius}")
    ang = 2 * np.pi * np.arange(n_agents) / n_agents
    p = np.zeros((n_agents, dim))
    p[:, 0] = radius * np.cos(ang)
    p[:, 1] = radius * np.sin(ang)
    return p


def desired(centroid: CentroidPath, formation: Formation, t: ArrayLike) -> Desired:
    r"""Evaluate both references at ``t``.

    Returns :math:`\sigma_{1,d}, \dot\sigma_{1,d}, \sigma_{2,d} = J_2 p, \dot\sigma_{2,d} = J_2 \dot p`.
    """
    s1, s1_dot = centroid(t)
    p, p_dot = formation(t)
    return Desired(s1, s1_dot, np.diff(p, axis=-2), np.diff(p_dot, axis=-2), p, p_dot)


def team_segments(team: np.ndarray | None, steps: int) -> list[tuple[int, int, np.ndarray | None]]:
    """``(start, end, members)`` of every run of steps with the same team (members None: everyone)."""
    if team is None:
        return [(0, steps, None)]
    team = team[:steps]
    change = np.flatnonzero((team[1:] != team[:-1]).any(axis=1)) + 1
    bounds = [0, *change.tolist(), steps]
    return [(a, b, team[a]) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def team_sigma2(p: FloatArray, members: np.ndarray | None) -> FloatArray:
    """Consecutive differences of positions ``p`` (T, N, n) over the team's robots in id order,
    padded with NaN to N-1 rows: the formation task of the team."""
    if members is None or members.all():
        return np.diff(p, axis=1)
    out = np.full((p.shape[0], p.shape[1] - 1, p.shape[2]), np.nan)
    part = np.diff(p[:, members], axis=1)
    out[:, : part.shape[1]] = part
    return out


def team_desired_sigma2(desired_team: Callable[[FloatArray, frozenset[int]], Desired], t: FloatArray,
                        team: np.ndarray, dim: int) -> FloatArray:
    """The desired formation task of the team at every t_k (:func:`team_sigma2` of the re-planned offsets).

    ``team`` is ``(K+1, N)`` bool, who is in the team at each step; ``desired_team(t, excluded)`` the
    references re-planned without the ``excluded`` robots (``experiment.scenario.Scenario.desired_team``).
    """
    out = np.empty((t.size, team.shape[1] - 1, dim))
    for a, b, members in team_segments(team, t.size):
        excluded = frozenset() if members is None else frozenset(np.flatnonzero(~members).tolist())
        offsets = desired_team(t[a:b], excluded).offsets
        if offsets is None:
            raise ValueError("desired_team gave references without the robots' offsets: no team formation")
        out[a:b] = team_sigma2(offsets, members)
    return out
