"""Pure physics core of the world process: robots as bodies in a pymunk space.

Floor 1 (pure): numpy and pymunk, no Zenoh and no clock. :meth:`World.step`
takes the time step as an argument, so the world process, a lockstep test and
a replay all advance it the same way.

Two robot models are offered:

``"unicycle"``
    Khepera III differential drive. The state point seen by the formation
    controller is the offset point (see :mod:`world.motion`); its commanded
    velocity is turned into :math:`(v, \\omega)` by the low-level motion
    controller at every substep. Robots are dynamic circles, so robot-robot
    contacts are real rigid-body collisions.
``"point"``
    Ideal single integrators (1), :math:`x_i^+ = x_i + \\Delta t\\, u_i`.
    Without collisions the positions are integrated here in numpy, so the
    result is bit-for-bit the explicit Euler step a pure-numpy reference
    simulator computes; they may then live in any dimension n >= 1 (pymunk,
    which is planar, only mirrors them when n = 2).

Robots are numbered from 1 for users (messages, logs, :meth:`World.proximity`)
and from 0 in the arrays returned by the methods.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from world.motion import (
    MAX_WHEEL_SPEED_M_S,
    OFFSET_M,
    ROBOT_RADIUS_M,
    WHEEL_BASE_M,
    axle_from_offset,
    offset_point,
    unicycle_command,
)

__all__ = [
    "COLLISION_SLOP_M",
    "CONTACT_FRICTION",
    "MAX_SUBSTEP_TRAVEL_M",
    "ROBOT_MASS_KG",
    "RobotModel",
    "World",
]

RobotModel = Literal["unicycle", "point"]

#: Khepera III mass (about 690 g), kg. Only ratios matter between equal robots;
#: a realistic value keeps impulses in physical units.
ROBOT_MASS_KG = 0.69
#: Coulomb friction coefficient of robot-robot contacts (plastic shells).
CONTACT_FRICTION = 0.5
#: Overlap pymunk tolerates before pushing shapes apart, metres. pymunk's
#: default (0.1) assumes pixels; in metres it would allow 10 cm of overlap.
COLLISION_SLOP_M = 1e-4
#: Upper bound on how far two robots may approach each other within one
#: substep, metres. Collision detection is discrete, so this bounds the overlap
#: at first contact and rules out tunnelling (it is far below a diameter);
#: :meth:`World.step` adds substeps when the commanded speeds would exceed it.
MAX_SUBSTEP_TRAVEL_M = 0.002

_NO_CONTACT_GROUP = 1  # shapes sharing a non-zero group never collide


def _wrap_angle(theta: NDArray[np.float64]) -> NDArray[np.float64]:
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


class World:
    """N circular robots on the plane, advanced by an explicit time step.

    Parameters
    ----------
    initial_positions : array_like, shape (N, dim)
        Initial *state points* in metres: offset points for ``"unicycle"``,
        centres for ``"point"``.
    robot : {"unicycle", "point"}, optional
        Robot model, see the module docstring.
    initial_headings : array_like, shape (N,), optional
        Initial headings in radians; default 0 (facing +x).
    substeps : int, optional
        Minimum number of physics substeps per :meth:`step` (>= 1). More are
        taken when needed to keep the approach per substep below
        :data:`MAX_SUBSTEP_TRAVEL_M` with collisions on.
    collisions : bool or None, optional
        Whether robots collide. Default: on for ``"unicycle"``, off for
        ``"point"`` (the paper's model has no bodies).
    dim : int, optional
        Dimension of the workspace: 2, or any n >= 1 for ``"point"`` robots
        without collisions.
    offset : float, optional
        Offset distance d of the unicycle state point, metres.
    wheel_base : float, optional
        Unicycle wheel base, metres.
    max_wheel_speed : float, optional
        Unicycle wheel speed limit, m/s.

    Raises
    ------
    ValueError
        On a bad shape, non-finite value, unknown robot model, ``substeps < 1``
        or a ``dim`` the model cannot live in; the message names the argument.
    """

    def __init__(
        self,
        initial_positions: ArrayLike,
        robot: RobotModel = "unicycle",
        initial_headings: ArrayLike | None = None,
        substeps: int = 10,
        collisions: bool | None = None,
        *,
        dim: int = 2,
        offset: float = OFFSET_M,
        wheel_base: float = WHEEL_BASE_M,
        max_wheel_speed: float = MAX_WHEEL_SPEED_M_S,
    ) -> None:
        if robot not in get_args(RobotModel):
            raise ValueError(f"robot must be one of {get_args(RobotModel)}, got {robot!r}")
        if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if collisions is not None and not isinstance(collisions, bool | np.bool_):
            raise ValueError(f"collisions must be True, False or None, got {collisions!r}")
        for name, value in (("offset", offset), ("wheel_base", wheel_base)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not max_wheel_speed > 0:
            raise ValueError(f"max_wheel_speed must be positive, got {max_wheel_speed!r}")

        pos = np.asarray(initial_positions, dtype=float)
        if pos.ndim != 2 or pos.shape[0] < 1:
            raise ValueError(f"initial_positions must have shape (N, {dim}), got {pos.shape}")
        if pos.shape[1] != dim:
            raise ValueError(
                f"initial_positions must have shape (N, {dim}) for dim={dim}, got {pos.shape}"
            )
        if not np.all(np.isfinite(pos)):
            raise ValueError("initial_positions must be finite (no NaN or inf)")
        n = pos.shape[0]
        if initial_headings is None:
            theta = np.zeros(n)
        else:
            theta = np.asarray(initial_headings, dtype=float)
            if theta.shape != (n,):
                raise ValueError(f"initial_headings must have shape ({n},), got {theta.shape}")
            if not np.all(np.isfinite(theta)):
                raise ValueError("initial_headings must be finite (no NaN or inf)")

        self._robot: RobotModel = robot
        self._n: int = n
        self._dim = int(dim)
        self._substeps = int(substeps)
        self._collisions = bool(robot == "unicycle" if collisions is None else collisions)
        if dim != 2 and (robot == "unicycle" or self._collisions):
            what = "unicycle robots" if robot == "unicycle" else "robot-robot collisions"
            raise ValueError(f"dim must be 2 for {what} (pymunk is planar), got {dim}")
        self._offset = float(offset)
        self._wheel_base = float(wheel_base)
        self._max_wheel_speed = float(max_wheel_speed)
        self._commands = np.zeros((n, self._dim))
        # Point robots without contacts are integrated here, exactly; pymunk
        # only mirrors their positions (for drawing) when they are planar.
        self._manual = robot == "point" and not self._collisions
        self._x = pos.copy() if self._manual else None

        centres = axle_from_offset(pos, theta, self._offset) if robot == "unicycle" else pos
        self._space = pymunk.Space()
        self._bodies: list[pymunk.Body] = []
        if self._dim != 2:
            return
        self._space.gravity = (0.0, 0.0)
        self._space.damping = 1.0
        self._space.collision_slop = COLLISION_SLOP_M
        for i in range(n):
            body = self._make_body(i)
            body.position = (float(centres[i, 0]), float(centres[i, 1]))
            body.angle = float(theta[i])
            shape = pymunk.Circle(body, ROBOT_RADIUS_M)
            shape.elasticity = 0.0
            shape.friction = CONTACT_FRICTION
            if not self._collisions:
                shape.filter = pymunk.ShapeFilter(group=_NO_CONTACT_GROUP)
            self._space.add(body, shape)
            self._bodies.append(body)

    def _make_body(self, i: int) -> pymunk.Body:
        if self._manual:
            return pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        # Point robots do not turn: infinite moment keeps contacts from spinning them.
        moment = (
            pymunk.moment_for_circle(ROBOT_MASS_KG, 0.0, ROBOT_RADIUS_M)
            if self._robot == "unicycle"
            else math.inf
        )
        body = pymunk.Body(ROBOT_MASS_KG, moment)

        # pymunk integrates positions *before* it solves contacts, then
        # velocities, then applies contact impulses. Setting the wheel velocity
        # from outside before space.step() would therefore overwrite the
        # contact impulses before they are ever used, and robots would drive
        # through each other. Setting it in the velocity callback, which runs
        # just before the contact solver, lets the solver correct it.
        def motor(body: pymunk.Body, gravity: object, damping: float, dt: float) -> None:
            self._drive(i, body)

        body.velocity_func = motor
        return body

    def _drive(self, i: int, body: pymunk.Body) -> None:
        """Set body i's velocity from its command and current heading."""
        u = self._commands[i]
        if self._robot == "point":
            body.velocity = (float(u[0]), float(u[1]))
            body.angular_velocity = 0.0
            return
        v, w = unicycle_command(
            u[None, :],
            np.array([body.angle]),
            offset=self._offset,
            wheel_base=self._wheel_base,
            max_wheel_speed=self._max_wheel_speed,
        )
        body.velocity = (float(v[0] * math.cos(body.angle)), float(v[0] * math.sin(body.angle)))
        body.angular_velocity = float(w[0])

    # -- properties -------------------------------------------------------

    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return self._n

    @property
    def robot(self) -> RobotModel:
        """Robot model, ``"unicycle"`` or ``"point"``."""
        return self._robot

    @property
    def dim(self) -> int:
        """Dimension n of the positions."""
        return self._dim

    @property
    def collisions(self) -> bool:
        """Whether robot-robot contacts are simulated."""
        return self._collisions

    @property
    def space(self) -> pymunk.Space:
        """The underlying pymunk space (for drawing; do not step it directly)."""
        return self._space

    # -- stepping ---------------------------------------------------------

    def step(self, commands: ArrayLike, dt: float) -> None:
        """Advance the world by ``dt`` seconds under constant commands.

        Parameters
        ----------
        commands : array_like, shape (N, dim)
            Single-integrator velocities of the state points, m/s (row i is
            robot i+1's output of the controller (17)).
        dt : float
            Time step, seconds (> 0).

        Notes
        -----
        ``"point"`` without collisions: :math:`x_i \\leftarrow x_i + \\Delta t\\,
        u_i`, exactly. Otherwise pymunk takes ``k >= substeps`` substeps of
        :math:`\\Delta t / k`; at each one, every robot's velocity is recomputed
        from its current heading (unicycle: the motion controller of
        :mod:`world.motion`), and then corrected by the contact solver.
        """
        u = np.asarray(commands, dtype=float)
        if u.shape != (self._n, self._dim):
            raise ValueError(f"commands must have shape ({self._n}, {self._dim}), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("commands must be finite (no NaN or inf)")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        self._commands = u.copy()

        if self._manual:
            self._x = self._x + dt * u
            for body, x in zip(self._bodies, self._x, strict=False):  # no bodies off the plane
                body.position = (float(x[0]), float(x[1]))
            return

        k = self._substeps
        if self._collisions:
            speed = np.linalg.norm(u, axis=1)
            if self._robot == "unicycle":
                # |v| <= |u| and <= the wheel limit: the centre never moves faster.
                speed = np.minimum(speed, self._max_wheel_speed)
            approach = 2.0 * float(speed.max()) * dt
            k = max(k, math.ceil(approach / MAX_SUBSTEP_TRAVEL_M))

        # The first substep integrates positions with the velocity left by the
        # previous step; give it the new command, except where a contact is
        # holding the body back (its corrected velocity must be kept).
        for i, body in enumerate(self._bodies):
            touching: list[bool] = []
            body.each_arbiter(lambda _arb, flag=touching: flag.append(True))
            if not touching:
                self._drive(i, body)

        h = dt / k
        for _ in range(k):
            self._space.step(h)

    # -- observation ------------------------------------------------------

    def centres(self) -> NDArray[np.float64]:
        """Body centres (wheel-axle centres for unicycles), shape (N, dim), metres."""
        if self._x is not None:
            return self._x.copy()
        return np.array([tuple(b.position) for b in self._bodies], dtype=float)

    def headings(self) -> NDArray[np.float64]:
        """Headings in radians, wrapped to [-pi, pi), shape (N,); 0 for robots off the plane."""
        if not self._bodies:
            return np.zeros(self._n)
        return _wrap_angle(np.array([b.angle for b in self._bodies], dtype=float))

    def positions(self) -> NDArray[np.float64]:
        """State points the formation controller sees, shape (N, dim), metres.

        Offset points for ``"unicycle"``, centres for ``"point"``.
        """
        centres = self.centres()
        if self._robot == "point":
            return centres
        angles = np.array([b.angle for b in self._bodies], dtype=float)
        return offset_point(centres, angles, self._offset)

    def proximity(self, sensing_radius: float) -> list[list[tuple[int, float, float]]]:
        """Relative positions of nearby robots, as a range finder would see them.

        Parameters
        ----------
        sensing_radius : float
            Range in metres (> 0); robot j is seen by i when
            :math:`\\|x_j - x_i\\| \\le` ``sensing_radius`` (state points).

        Returns
        -------
        list of list of (int, float, float)
            Entry i (0-based, robot i+1) lists ``(j, dx, dy)`` for every other
            robot j (1-based id) in range, with :math:`(dx, dy) = x_j - x_i`,
            in increasing j. Noise-free.
        """
        if self._dim != 2:
            raise ValueError(f"proximity readings are planar (dim = 2); this world has dim = {self._dim}")
        r = float(sensing_radius)
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"sensing_radius must be a positive finite number, got {r!r}")
        x = self.positions()
        rel = x[None, :, :] - x[:, None, :]  # rel[i, j] = x_j - x_i
        seen = np.hypot(rel[..., 0], rel[..., 1]) <= r
        np.fill_diagonal(seen, False)
        return [
            [(int(j) + 1, float(rel[i, j, 0]), float(rel[i, j, 1])) for j in np.flatnonzero(row)]
            for i, row in enumerate(seen)
        ]
