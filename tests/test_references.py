"""Reference paths and formations: profiles, exact derivatives (against finite differences), the paper's U."""

from __future__ import annotations

import numpy as np
import pytest

from agents.references import (
    U_PATH_CRUISE_M_S,
    CirclePath,
    OffsetFormation,
    StaticPoint,
    TrapezoidalProfile,
    Waypoints,
    circle_offsets,
    desired,
    u_path,
)
from agents.tasks import j2_pinv_apply

H = 1e-6  # finite-difference step [s]


def central_difference(f, t: np.ndarray) -> np.ndarray:
    return (f(t + H) - f(t - H)) / (2 * H)


def test_trapezoid_phases() -> None:
    prof = TrapezoidalProfile(length=5.0, cruise_speed=1.0, accel=0.5)
    assert prof.peak_speed == 1.0 and prof.ramp_time == pytest.approx(2.0)
    # 1 m in each ramp, 3 m at cruise speed
    assert prof.duration == pytest.approx(2.0 + 3.0 + 2.0)
    t = np.linspace(0.0, 7.0, 701)
    s, v = prof(t)
    accel, cruise, decel = t < 2.0, (t > 2.0) & (t < 5.0), t > 5.0
    np.testing.assert_allclose(v[accel], 0.5 * t[accel], atol=1e-12)
    np.testing.assert_allclose(s[accel], 0.25 * t[accel] ** 2, atol=1e-12)
    np.testing.assert_allclose(v[cruise], 1.0, atol=1e-12)
    np.testing.assert_allclose(s[cruise], 1.0 + (t[cruise] - 2.0), atol=1e-12)
    np.testing.assert_allclose(v[decel], 0.5 * (7.0 - t[decel]), atol=1e-12)
    np.testing.assert_allclose(s[decel], 5.0 - 0.25 * (7.0 - t[decel]) ** 2, atol=1e-12)
    assert np.all(np.diff(s) >= 0)
    end_s, end_v = prof(prof.duration)
    assert float(end_s) == 5.0 and float(end_v) == 0.0


def test_trapezoid_at_rest_outside() -> None:
    prof = TrapezoidalProfile(length=5.0, cruise_speed=1.0, accel=0.5)
    s, v = prof(np.array([-10.0, -1e-9, 0.0]))
    np.testing.assert_array_equal(s, 0.0)
    np.testing.assert_array_equal(v, 0.0)
    s, v = prof(np.array([7.0 + 1e-9, 8.0, 1e6]))
    np.testing.assert_array_equal(s, 5.0)
    np.testing.assert_array_equal(v, 0.0)


def test_triangular_when_too_short() -> None:
    prof = TrapezoidalProfile(length=2.0, cruise_speed=5.0, accel=0.5)
    peak = np.sqrt(0.5 * 2.0)
    assert prof.peak_speed == pytest.approx(peak)
    assert prof.duration == pytest.approx(2 * peak / 0.5)
    t = np.linspace(0.0, prof.duration, 2001)
    s, v = prof(t)
    assert v.max() == pytest.approx(peak, rel=1e-3)
    assert v.max() <= peak + 1e-12
    assert float(prof(prof.duration)[0]) == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(v, np.minimum(0.5 * t, 0.5 * (prof.duration - t)), atol=1e-12)


def test_zero_length_and_validation() -> None:
    s, v = TrapezoidalProfile(0.0, 1.0, 1.0)(np.array([-1.0, 0.0, 3.0]))
    np.testing.assert_array_equal(s, 0.0)
    np.testing.assert_array_equal(v, 0.0)
    for bad in [(1.0, 0.0, 1.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 1.0)]:
        with pytest.raises(ValueError):
            TrapezoidalProfile(*bad)


@pytest.mark.parametrize("args", [(5.0, 1.0, 0.5), (2.0, 5.0, 0.5), (5.2, 0.22, 0.1)])
def test_profile_derivative_exact(args: tuple[float, float, float]) -> None:
    prof = TrapezoidalProfile(*args)
    kinks = np.array([0.0, prof.ramp_time, prof.duration - prof.ramp_time, prof.duration])
    t = np.linspace(-1.0, prof.duration + 1.0, 997)
    t = t[np.min(np.abs(t[:, None] - kinks[None, :]), axis=1) > 1e-3]
    s_dot = central_difference(lambda tt: prof(tt)[0], t)
    np.testing.assert_allclose(prof(t)[1], s_dot, atol=1e-6)
    # second derivative is +a, 0 or -a
    v_dot = central_difference(lambda tt: prof(tt)[1], t)
    a = args[2]
    assert np.all(np.min(np.abs(v_dot[:, None] - np.array([a, 0.0, -a])[None, :]), axis=1) < 1e-6)


def test_u_path() -> None:
    path = u_path()
    assert path.dim == 2
    assert path.length == pytest.approx(5.2, abs=1e-12)
    assert path.profile.peak_speed == pytest.approx(0.22) and U_PATH_CRUISE_M_S == 0.22
    end = path.profile.duration
    start_pos, start_vel = path(np.array([-5.0, 0.0]))
    np.testing.assert_allclose(start_pos, [[1.4, 1.4], [1.4, 1.4]], atol=1e-12)
    np.testing.assert_array_equal(start_vel, 0.0)
    end_pos, end_vel = path(np.array([end, end + 10.0]))
    np.testing.assert_allclose(end_pos, [[2.0, 1.4], [2.0, 1.4]], atol=1e-12)
    np.testing.assert_array_equal(end_vel, 0.0)
    # cruise at 0.22 m/s in the middle, speed never above it
    t = np.linspace(0.0, end, 2001)
    pos, vel = path(t)
    speed = np.linalg.norm(vel, axis=-1)
    assert speed.max() == pytest.approx(0.22, abs=1e-12)
    assert float(np.linalg.norm(path(end / 2)[1])) == pytest.approx(0.22, abs=1e-12)
    # arc length travelled is 5.2 m, and the path is the U polyline
    assert float(path.profile(end)[0]) == pytest.approx(5.2, abs=1e-12)
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).sum() == pytest.approx(5.2, abs=5e-3)  # chords cut 2 corners
    assert pos[:, 0].min() >= 1.4 - 1e-12 and pos[:, 0].max() <= 2.0 + 1e-12
    assert pos[:, 1].max() == pytest.approx(3.7, abs=1e-3)
    on_leg = np.isclose(pos[:, 0], 1.4) | np.isclose(pos[:, 0], 2.0) | np.isclose(pos[:, 1], 3.7)
    assert on_leg.all()


def test_waypoints_derivative_exact_away_from_corners() -> None:
    path = Waypoints(((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 2.0, 2.0)), cruise_speed=0.5, accel=0.25)
    assert path.dim == 3 and path.length == pytest.approx(1.0 + np.sqrt(8.0))
    prof = path.profile
    t = np.linspace(0.0, prof.duration, 1201)
    s, _ = prof(t)
    corner_t = np.interp(1.0, s, t)  # when the centroid turns the corner
    kinks = np.array([0.0, prof.ramp_time, prof.duration - prof.ramp_time, prof.duration, corner_t])
    t = t[np.min(np.abs(t[:, None] - kinks[None, :]), axis=1) > 1e-2]
    np.testing.assert_allclose(path(t)[1], central_difference(lambda tt: path(tt)[0], t), atol=1e-6)


def test_waypoints_validation() -> None:
    with pytest.raises(ValueError, match="at least two"):
        Waypoints(((0.0, 0.0),), 1.0, 1.0)
    with pytest.raises(ValueError, match="equal"):
        Waypoints(((0.0, 0.0), (0.0, 0.0)), 1.0, 1.0)


def test_static_point() -> None:
    p, v = StaticPoint((1.0, 2.0, 3.0))(np.array([0.0, 5.0]))
    np.testing.assert_array_equal(p, [[1, 2, 3], [1, 2, 3]])
    np.testing.assert_array_equal(v, 0.0)


@pytest.mark.parametrize("center", [(1.0, -2.0), (0.5, 0.5, 1.0)])
def test_circle_path(center: tuple[float, ...]) -> None:
    path = CirclePath(center, radius=0.8, period=12.0)
    t = np.linspace(-3.0, 30.0, 777)
    pos, vel = path(t)
    c = np.asarray(center)
    np.testing.assert_allclose(np.linalg.norm(pos[:, :2] - c[:2], axis=-1), 0.8, atol=1e-12)
    np.testing.assert_allclose(pos[:, 2:], np.broadcast_to(c[2:], pos[:, 2:].shape), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(vel, axis=-1), 0.8 * 2 * np.pi / 12.0, atol=1e-12)
    np.testing.assert_allclose(vel, central_difference(lambda tt: path(tt)[0], t), atol=1e-6)
    np.testing.assert_allclose(path(12.0)[0], path(0.0)[0], atol=1e-12)
    np.testing.assert_allclose(path(0.0)[0][:2], c[:2] + [0.8, 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        CirclePath((0.0,), 1.0, 1.0)
    with pytest.raises(ValueError):
        CirclePath((0.0, 0.0), 0.0, 1.0)


@pytest.mark.parametrize("n_agents", [2, 3, 5, 8])
def test_circle_offsets_formula(n_agents: int) -> None:
    r = 0.3
    p = circle_offsets(n_agents, r)
    for i in range(1, n_agents + 1):
        ang = 2 * np.pi * (i - 1) / n_agents
        np.testing.assert_allclose(p[i - 1], [r * np.cos(ang), r * np.sin(ang)], atol=1e-15)
    np.testing.assert_allclose(p.sum(axis=0), 0.0, atol=1e-14)
    p3 = circle_offsets(n_agents, r, dim=3)
    np.testing.assert_array_equal(p3[:, :2], p)
    np.testing.assert_array_equal(p3[:, 2], 0.0)
    with pytest.raises(ValueError):
        circle_offsets(n_agents, r, dim=1)
    with pytest.raises(ValueError):
        circle_offsets(n_agents, 0.0)


def test_offsets_are_mean_removed() -> None:
    base = np.array([[1.0, 2.0], [3.0, 2.0], [2.0, 5.0]])
    f = OffsetFormation(base)
    np.testing.assert_allclose(f.base, base - base.mean(axis=0))
    p, p_dot = f(np.array([0.0, 4.0]))
    np.testing.assert_allclose(p.sum(axis=-2), 0.0, atol=1e-14)
    np.testing.assert_allclose(p, np.broadcast_to(f.base, p.shape))
    np.testing.assert_array_equal(p_dot, 0.0)
    assert f.n_agents == 3 and f.dim == 2


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("rotation_rate", "scale_rate"), [(0.0, 0.0), (0.4, 0.0), (0.0, -0.03), (-0.7, 0.05)])
def test_formation_derivatives_exact(dim: int, rotation_rate: float, scale_rate: float) -> None:
    base = np.random.default_rng(dim).normal(size=(4, dim))
    f = OffsetFormation(base, rotation_rate, scale_rate)
    t = np.linspace(-2.0, 15.0, 301)
    p, p_dot = f(t)
    assert p.shape == p_dot.shape == (301, 4, dim)
    np.testing.assert_allclose(p_dot, central_difference(lambda tt: f(tt)[0], t), atol=1e-6)
    np.testing.assert_allclose(p.sum(axis=-2), 0.0, atol=1e-12)
    # s(t) R(theta(t)) p0: distances scale by s, rotation keeps the norm of the planar part
    s = 1.0 + scale_rate * t
    np.testing.assert_allclose(np.linalg.norm(p[..., :2], axis=-1),
                               s[:, None] * np.linalg.norm(f.base[:, :2], axis=-1), rtol=1e-12)
    if dim == 3:
        np.testing.assert_allclose(p[..., 2], s[:, None] * f.base[:, 2], atol=1e-12)
    if rotation_rate:
        ang = rotation_rate * 3.0
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        np.testing.assert_allclose(f(3.0)[0][:, :2], (1 + 3.0 * scale_rate) * f.base[:, :2] @ rot.T, atol=1e-12)


def test_formation_validation() -> None:
    with pytest.raises(ValueError, match="dim >= 2"):
        OffsetFormation(np.array([[0.0], [1.0]]), rotation_rate=0.1)
    with pytest.raises(ValueError, match="shape"):
        OffsetFormation(np.zeros((1, 2)))
    f = OffsetFormation(np.array([[0.0], [1.0], [3.0]]), scale_rate=0.1)  # dim 1 is fine without rotation
    assert f(2.0)[0].shape == (3, 1)


def test_desired_is_j2_of_offsets() -> None:
    f = OffsetFormation(circle_offsets(5, 0.3), rotation_rate=0.2, scale_rate=0.01)
    c = CirclePath((1.0, 1.0), 0.5, 20.0)
    t = np.linspace(0.0, 10.0, 11)
    des = desired(c, f, t)
    p, p_dot = f(t)
    np.testing.assert_allclose(des.sigma1, c(t)[0])
    np.testing.assert_allclose(des.sigma1_dot, c(t)[1])
    np.testing.assert_allclose(des.sigma2, np.diff(p, axis=-2))
    np.testing.assert_allclose(des.sigma2_dot, np.diff(p_dot, axis=-2))
    np.testing.assert_allclose(j2_pinv_apply(des.sigma2), p, atol=1e-12)
    assert des.at(3).sigma2.shape == (4, 2)
