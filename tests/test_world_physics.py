"""Tests of the motion controller (world.motion) and the pymunk world (world.physics)."""

from __future__ import annotations

import numpy as np
import pytest

from world.motion import (
    MAX_WHEEL_SPEED_M_S,
    OFFSET_M,
    ROBOT_RADIUS_M,
    WHEEL_BASE_M,
    axle_from_offset,
    offset_point,
    offset_point_velocity,
    unicycle_command,
    wheel_speeds,
)
from world.physics import World

DT = 0.05  # s, a typical control period


def _min_centre_distance(world: World) -> float:
    c = world.centres()
    d = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return float(d.min())


# -- motion controller --------------------------------------------------------


@pytest.mark.timeout(60)
def test_inversion_reproduces_commanded_offset_velocity() -> None:
    rng = np.random.default_rng(42)
    u = rng.uniform(-0.1, 0.1, size=(200, 2))
    theta = rng.uniform(-np.pi, np.pi, size=200)
    v, w = unicycle_command(u, theta, max_wheel_speed=np.inf)
    np.testing.assert_allclose(offset_point_velocity(v, w, theta), u, rtol=0, atol=1e-12)
    # Small commands are not saturated by the default limit either.
    v2, w2 = unicycle_command(u * 0.1, theta)
    np.testing.assert_allclose(offset_point_velocity(v2, w2, theta), u * 0.1, rtol=0, atol=1e-12)


@pytest.mark.timeout(60)
def test_saturation_keeps_curvature_and_respects_limit() -> None:
    rng = np.random.default_rng(7)
    direction = rng.uniform(-np.pi, np.pi, size=100)
    u = 2.0 * np.stack([np.cos(direction), np.sin(direction)], axis=1)  # m/s, beyond the wheels
    theta = rng.uniform(-np.pi, np.pi, size=100)
    v_free, w_free = unicycle_command(u, theta, max_wheel_speed=np.inf)
    v, w = unicycle_command(u, theta)
    vl, vr = wheel_speeds(v, w)
    peak = np.maximum(np.abs(vl), np.abs(vr))
    np.testing.assert_allclose(peak, MAX_WHEEL_SPEED_M_S, rtol=1e-12)
    # Both components scaled by one factor in (0, 1): same curvature, same
    # turning direction, and the offset point still moves along u.
    scale = v / v_free
    assert np.all((scale > 0) & (scale < 1))
    np.testing.assert_allclose(w, scale * w_free, rtol=1e-12, atol=1e-15)
    assert np.all(np.sign(w) == np.sign(w_free))
    np.testing.assert_allclose(
        offset_point_velocity(v, w, theta), scale[:, None] * u, rtol=1e-12, atol=1e-15
    )


@pytest.mark.timeout(60)
def test_zero_command_is_zero_and_wheel_speeds_formula() -> None:
    v, w = unicycle_command(np.zeros((3, 2)), np.zeros(3))
    assert np.all(v == 0) and np.all(w == 0)
    vl, vr = wheel_speeds(np.array([0.1]), np.array([2.0]))
    np.testing.assert_allclose([vl[0], vr[0]], [0.1 - WHEEL_BASE_M, 0.1 + WHEEL_BASE_M])


@pytest.mark.timeout(60)
def test_offset_point_round_trip() -> None:
    rng = np.random.default_rng(1)
    c = rng.normal(size=(10, 2))
    theta = rng.uniform(-np.pi, np.pi, size=10)
    p = offset_point(c, theta)
    np.testing.assert_allclose(np.linalg.norm(p - c, axis=1), OFFSET_M, rtol=1e-12)
    np.testing.assert_allclose(axle_from_offset(p, theta), c, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: unicycle_command(np.zeros((2, 3)), np.zeros(2)), "u"),
        (lambda: unicycle_command(np.zeros((2, 2)), np.zeros(3)), "theta"),
        (lambda: unicycle_command([[np.nan, 0.0]], [0.0]), "u"),
        (lambda: unicycle_command([[0.0, 0.0]], [0.0], offset=0.0), "offset"),
        (lambda: unicycle_command([[0.0, 0.0]], [0.0], max_wheel_speed=-1), "max_wheel_speed"),
        (lambda: offset_point(np.zeros(2), np.zeros(1)), "axle_xy"),
    ],
)
@pytest.mark.timeout(60)
def test_motion_bad_inputs_name_the_argument(call, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        call()


# -- point robots -------------------------------------------------------------


@pytest.mark.timeout(60)
def test_point_robots_move_exactly_dt_times_u() -> None:
    rng = np.random.default_rng(3)
    x0 = rng.uniform(0, 3, size=(5, 2))
    world = World(x0, robot="point")
    assert not world.collisions
    reference = x0.copy()  # a pure-numpy single-integrator simulator (1)
    for _ in range(500):
        before = world.positions()
        u = rng.normal(scale=0.3, size=(5, 2))
        world.step(u, DT)
        np.testing.assert_allclose(world.positions(), before + DT * u, rtol=0, atol=1e-12)
        reference = reference + DT * u
    np.testing.assert_allclose(world.positions(), reference, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(world.centres(), world.positions())


@pytest.mark.timeout(60)
@pytest.mark.parametrize("dim", [1, 3, 4])
def test_point_robots_live_in_any_dimension_without_collisions(dim: int) -> None:
    rng = np.random.default_rng(dim)
    x0 = rng.uniform(0, 3, size=(4, dim))
    world = World(x0, robot="point", dim=dim)
    assert world.dim == dim and not world.collisions
    reference = x0.copy()
    for _ in range(50):
        u = rng.normal(scale=0.3, size=(4, dim))
        world.step(u, DT)
        reference = reference + DT * u
    np.testing.assert_array_equal(world.positions(), reference)  # exactly the Euler step, bit for bit
    np.testing.assert_array_equal(world.headings(), np.zeros(4))
    with pytest.raises(ValueError, match="commands must have shape"):
        world.step(np.zeros((4, 2)), DT)
    with pytest.raises(ValueError, match="proximity readings are planar"):
        world.proximity(1.0)
    with pytest.raises(ValueError, match="dim must be 2 for robot-robot collisions"):
        World(x0, robot="point", dim=dim, collisions=True)
    with pytest.raises(ValueError, match="dim must be 2 for unicycle robots"):
        World(x0, robot="unicycle", dim=dim)


@pytest.mark.timeout(60)
def test_point_robots_without_collisions_pass_through_each_other() -> None:
    world = World([[0.0, 0.0], [1.0, 0.0]], robot="point")
    u = np.array([[0.2, 0.0], [-0.2, 0.0]])
    closest = np.inf
    for _ in range(100):  # 5 s: they meet at 2.5 s and swap sides
        world.step(u, DT)
        closest = min(closest, _min_centre_distance(world))
    assert closest < 1e-9
    np.testing.assert_allclose(world.positions(), [[1.0, 0.0], [0.0, 0.0]], atol=1e-12)


@pytest.mark.timeout(60)
def test_point_robots_with_collisions_do_not_tunnel_on_a_coarse_step() -> None:
    # 1 m/s each for a 1 s step: a single substep would jump 2 m, far past
    # the other body. The world must subdivide and stop them at contact.
    world = World([[0.0, 0.0], [0.5, 0.0]], robot="point", collisions=True, substeps=1)
    world.step([[1.0, 0.0], [-1.0, 0.0]], 1.0)
    x = world.positions()
    assert x[0, 0] < x[1, 0]
    assert _min_centre_distance(world) >= 2 * ROBOT_RADIUS_M - 0.005


# -- unicycle robots ----------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, np.pi / 2, np.pi, -2.5])
@pytest.mark.timeout(60)
def test_unicycle_reaches_goal_with_proportional_command(heading: float) -> None:
    goal = np.array([1.0, -0.5])
    world = World([[0.0, 0.0]], initial_headings=[heading])
    for _ in range(600):  # 30 s
        world.step(1.0 * (goal - world.positions()), DT)
    assert np.linalg.norm(world.positions()[0] - goal) < 0.01


@pytest.mark.timeout(60)
def test_unicycle_state_is_offset_point_of_body() -> None:
    world = World([[0.3, 0.4], [1.0, 1.0]], initial_headings=[0.5, -2.0])
    np.testing.assert_allclose(world.positions(), [[0.3, 0.4], [1.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(world.headings(), [0.5, -2.0], atol=1e-15)
    for _ in range(20):
        world.step([[0.1, 0.05], [-0.1, 0.2]], DT)
    h = world.headings()
    assert np.all((h >= -np.pi) & (h < np.pi))
    expected = world.centres() + OFFSET_M * np.stack([np.cos(h), np.sin(h)], axis=1)
    np.testing.assert_allclose(world.positions(), expected, atol=1e-12)


@pytest.mark.timeout(60)
def test_unicycle_offset_point_follows_unsaturated_command() -> None:
    world = World([[0.0, 0.0]], initial_headings=[1.0])
    u = np.array([[0.1, -0.05]])
    start = world.positions()
    for _ in range(40):
        world.step(u, DT)
    # Euler substeps of the rotating body leave a small O(dt/substeps) drift.
    np.testing.assert_allclose(world.positions(), start + 40 * DT * u, atol=2e-3)


@pytest.mark.timeout(60)
def test_unicycle_head_on_collision_never_overlaps() -> None:
    # Offset points 0.9 m apart, facing each other, driving at each other at
    # the wheel limit for 6 s: they meet after about 1 s and keep pushing.
    world = World([[0.05, 0.0], [0.95, 0.0]], initial_headings=[0.0, np.pi])
    u = np.array([[1.0, 0.0], [-1.0, 0.0]])
    closest = np.inf
    for _ in range(120):
        world.step(u, DT)
        closest = min(closest, _min_centre_distance(world))
    assert closest >= 2 * ROBOT_RADIUS_M - 0.005
    assert closest < 2 * ROBOT_RADIUS_M + 0.005  # they did touch
    c = world.centres()
    assert c[0, 0] < c[1, 0]  # and did not swap sides


@pytest.mark.timeout(60)
def test_unicycle_without_collisions_overlap() -> None:
    world = World([[0.05, 0.0], [0.95, 0.0]], initial_headings=[0.0, np.pi], collisions=False)
    closest = np.inf
    for _ in range(80):
        world.step([[0.3, 0.0], [-0.3, 0.0]], DT)
        closest = min(closest, _min_centre_distance(world))
    assert closest < 0.05


# -- proximity ----------------------------------------------------------------


@pytest.mark.timeout(60)
def test_proximity_lists_one_based_ids_and_relative_positions() -> None:
    world = World([[0.0, 0.0], [0.3, 0.0], [0.0, 0.5], [2.0, 2.0]], robot="point")
    seen = world.proximity(0.5)
    assert [[j for j, _, _ in row] for row in seen] == [[2, 3], [1], [1], []]
    assert seen[0][0] == (2, pytest.approx(0.3), pytest.approx(0.0))
    assert seen[1][0] == (1, pytest.approx(-0.3), pytest.approx(0.0))
    assert seen[2][0] == (1, pytest.approx(0.0), pytest.approx(-0.5))  # boundary included


# -- validation ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"initial_positions": np.zeros(4)}, "initial_positions"),
        ({"initial_positions": np.zeros((2, 3))}, "initial_positions"),
        ({"initial_positions": [[0.0, np.nan]]}, "initial_positions"),
        ({"initial_positions": np.zeros((0, 2))}, "initial_positions"),
        ({"robot": "car"}, "robot"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
        ({"initial_headings": [0.0]}, "initial_headings"),
        ({"initial_headings": [0.0, np.inf]}, "initial_headings"),
        ({"dim": 3}, "dim"),
        ({"collisions": "yes"}, "collisions"),
    ],
)
@pytest.mark.timeout(60)
def test_world_bad_inputs_name_the_argument(kwargs: dict, name: str) -> None:
    args = {"initial_positions": [[0.0, 0.0], [1.0, 0.0]], **kwargs}
    with pytest.raises(ValueError, match=name):
        World(**args)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda w: w.step(np.zeros((3, 2)), DT), "commands"),
        (lambda w: w.step([[np.nan, 0.0], [0.0, 0.0]], DT), "commands"),
        (lambda w: w.step(np.zeros((2, 2)), 0.0), "dt"),
        (lambda w: w.step(np.zeros((2, 2)), np.nan), "dt"),
        (lambda w: w.proximity(-1.0), "sensing_radius"),
    ],
)
@pytest.mark.timeout(60)
def test_world_bad_call_arguments_name_the_argument(call, name: str) -> None:
    world = World([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match=name):
        call(world)
