"""Tests of the reactive collision avoidance (agents.avoidance), alone and in the world."""

from __future__ import annotations

import numpy as np
import pytest

from agents.avoidance import (
    AVOIDANCE_MAX_SPEED_M_S,
    AVOIDANCE_THRESHOLD_M,
    repulsive_velocity,
)
from world.motion import ROBOT_RADIUS_M
from world.physics import World

DT = 0.05  # s
CRUISE_M_S = 0.22  # the experiment's cruise speed


@pytest.mark.timeout(60)
def test_zero_when_nobody_is_closer_than_threshold() -> None:
    far = np.array([[AVOIDANCE_THRESHOLD_M, 0.0], [0.0, -1.0], [3.0, 4.0]])
    np.testing.assert_array_equal(repulsive_velocity(far), np.zeros(2))
    np.testing.assert_array_equal(repulsive_velocity(np.zeros((0, 2))), np.zeros(2))
    np.testing.assert_array_equal(repulsive_velocity([]), np.zeros(2))


@pytest.mark.timeout(60)
def test_pushes_directly_away_with_documented_magnitude() -> None:
    r = np.array([[0.12, -0.16]])  # 0.2 m away
    v = repulsive_velocity(r, threshold_m=0.4, gain=0.06, max_speed=np.inf)
    expected_speed = 0.06 * (1 / 0.2 - 1 / 0.4)
    np.testing.assert_allclose(v, -expected_speed * r[0] / 0.2, rtol=1e-12)
    # Closer means a stronger push.
    nearer = repulsive_velocity(r / 2, threshold_m=0.4, gain=0.06, max_speed=np.inf)
    assert np.linalg.norm(nearer) > np.linalg.norm(v)


@pytest.mark.timeout(60)
def test_contributions_add_and_are_bounded() -> None:
    symmetric = np.array([[0.1, 0.0], [-0.1, 0.0]])
    np.testing.assert_allclose(repulsive_velocity(symmetric), np.zeros(2), atol=1e-15)
    v = repulsive_velocity([[0.01, 0.0], [0.0, 0.01]])
    np.testing.assert_allclose(np.linalg.norm(v), AVOIDANCE_MAX_SPEED_M_S, rtol=1e-12)
    np.testing.assert_allclose(v / np.linalg.norm(v), -np.ones(2) / np.sqrt(2), rtol=1e-12)
    # A neighbour at the very same point gives no direction: ignored.
    np.testing.assert_array_equal(repulsive_velocity([[0.0, 0.0]]), np.zeros(2))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"relative_positions": np.zeros(3)}, "relative_positions"),
        ({"relative_positions": np.zeros((2, 3))}, "relative_positions"),
        ({"relative_positions": [[np.nan, 0.0]]}, "relative_positions"),
        ({"threshold_m": 0.0}, "threshold_m"),
        ({"gain": -1.0}, "gain"),
        ({"max_speed": 0.0}, "max_speed"),
    ],
)
@pytest.mark.timeout(60)
def test_bad_inputs_name_the_argument(kwargs: dict, name: str) -> None:
    args = {"relative_positions": [[0.1, 0.0]], **kwargs}
    with pytest.raises(ValueError, match=name):
        repulsive_velocity(**args)


def _head_on(lateral_m: float, avoid: bool, collisions: bool, seconds: float = 40.0):
    """Two unicycles swap places along x; return (min centre distance, final goal error)."""
    start = np.array([[0.0, 0.0], [1.2, lateral_m]])
    goal = start[::-1].copy()
    world = World(start, initial_headings=[0.0, np.pi], collisions=collisions)
    closest = np.inf
    for _ in range(int(seconds / DT)):
        x = world.positions()
        u = goal - x  # proportional goal seeking, capped at cruise speed
        speed = np.linalg.norm(u, axis=1, keepdims=True)
        u = np.where(speed > CRUISE_M_S, u * CRUISE_M_S / np.maximum(speed, 1e-12), u)
        if avoid:
            for i, seen in enumerate(world.proximity(AVOIDANCE_THRESHOLD_M)):
                rel = np.array([(dx, dy) for _, dx, dy in seen]).reshape(-1, 2)
                u[i] += repulsive_velocity(rel)
        world.step(u, DT)
        c = world.centres()
        closest = min(closest, float(np.linalg.norm(c[0] - c[1])))
    return closest, float(np.linalg.norm(world.positions() - goal, axis=1).max())


@pytest.mark.parametrize("collisions", [True, False])
@pytest.mark.parametrize("lateral_m", [0.01, -0.01, 0.03])
@pytest.mark.timeout(60)
def test_head_on_robots_keep_two_radii_apart_and_pass(lateral_m: float, collisions: bool) -> None:
    closest, goal_error = _head_on(lateral_m, avoid=True, collisions=collisions)
    # Above two radii: avoidance, not the contact solver, kept them apart
    # (with a margin of about 5 cm at the defaults).
    assert closest > 2 * ROBOT_RADIUS_M + 0.02
    # And the repulsion did not deadlock them: both got past and arrived.
    assert goal_error < 0.01


@pytest.mark.timeout(60)
def test_head_on_robots_collide_without_avoidance() -> None:
    # The scenario above is a real threat: without avoidance they touch.
    closest, _ = _head_on(0.01, avoid=False, collisions=True, seconds=10.0)
    assert closest < 2 * ROBOT_RADIUS_M + 0.001
