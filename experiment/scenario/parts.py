"""The parts of a scenario besides its maths (floor 2): its errors and warning, its fault entries (actuator and
robot faults; link faults and crashes are ``topology.schedule``'s), its world's settings, and the names of its
fault tables.

It may import numpy and the pure floor (``agents``, ``topology``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypeGuard

import numpy as np

from agents.tasks import FloatArray
from topology.crng import STREAM_LIE_NOISE, STREAM_SENSOR_NOISE, normal
from topology.schedule import LinkState

#: The robot models of ``[world] robot`` (and ``--robot``).
RobotModel = Literal["unicycle", "point"]
ROBOT_MODELS: tuple[RobotModel, ...] = ("unicycle", "point")


def is_robot_model(value: object) -> TypeGuard[RobotModel]:
    """Whether ``value`` names a robot model (:data:`ROBOT_MODELS`)."""
    return value in ROBOT_MODELS


class ScenarioError(ValueError):
    """A scenario file is malformed: names the file and the key."""


class TopologyWarning(UserWarning):
    """A topology in the schedule breaks the paper's condition (Remark 6.1)."""


@dataclass(frozen=True)
class ActuatorFault:
    """A fault on robot ``agent``'s applied input while ``start <= t < end`` [s]."""

    agent: int
    start: float
    end: float
    kind: Literal["stuck", "bias"]
    bias: tuple[float, ...] = ()

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def apply(self, u: FloatArray) -> FloatArray:
        """The applied input of the faulty robot, from its commanded input ``u`` (n,)."""
        if self.kind == "stuck":
            return np.zeros_like(u)
        return u + np.asarray(self.bias, dtype=np.float64)


ROBOT_FAULT_KINDS = ("sensor_bias", "sensor_drift", "noise_burst", "lie")

#: How a lie changes what the liar publishes (``[[robot_faults]] kind = "lie"``, key ``mode``).
LIE_MODES = ("offset", "drift", "noise", "frozen", "accuse")


@dataclass(frozen=True)
class RobotFault:
    """A fault of robot ``agent`` besides its actuators, while ``start <= t < end`` [s].

    ``sensor_bias``: its measured position is off by ``vector`` [m];
    ``sensor_drift``: off by ``vector`` [m/s] times the time since ``start``;
    ``noise_burst``: more Gaussian noise, ``std`` [m] per coordinate (counter-based,
    as the scenario's own noise); the robot's observer sees these, the truth
    does not. ``lie``: the estimate it publishes is off by ``vector`` [m] on
    the blocks of the robots ``blocks``; its own estimate is not.

    A lie's ``mode`` says how the published blocks ``blocks`` (its own unless
    told; ``blocks = "all"`` is every block) differ from its estimate:
    ``offset``: plus ``vector`` [m]; ``drift``: plus ``vector`` [m/s] times
    the time since ``start``; ``noise``: plus Gaussian noise, ``std`` [m] per
    coordinate (counter-based, the scenario's seed: the simulator and a robot
    process draw the same); ``frozen``: those blocks of the estimate of its
    first step in force, kept; ``accuse``: none (it only accuses). Any lie may
    also announce false accusations of the robots ``accuse`` at its first
    step (:mod:`agents.accuse`), and carry on *forged* ones, ``forge``:
    (accuser, accused) pairs in other robots' names, made up at its first step
    (dropped by every receiver when accusations are authenticated:
    ``[resilience] authenticated``, what ``--secure`` gives). With ``excuse``
    (a score, > 0) it also lies about its own scores while in force: the two
    largest its estimates carry (the input of the receivers' relay test,
    :mod:`agents.accuse`) are ``excuse`` each, for the two lowest-numbered
    robots other than itself, so that every receiver sees it excused. With
    ``false_fdi`` (robot ids) it announces, at its first step, the FDI
    exclusion of those robots (:mod:`agents.fdi`, with ``[fdi]`` only), as if
    its detector had isolated them. With ``forge_fdi`` (robot ids) it carries
    on, from its first step, *forged* FDI announcements of those robots'
    exclusion in other robots' names: F + 1 of them (``[resilience] f``, 1
    without the table), the lowest-numbered robots other than itself and the
    target (:meth:`Scenario.forged_exclusions`), enough for the quorum where
    announcements are not authenticated (dropped by every receiver where they
    are, as forged accusations).
    """

    agent: int
    start: float
    end: float
    kind: Literal["sensor_bias", "sensor_drift", "noise_burst", "lie"]
    vector: tuple[float, ...] = ()
    std: float = 0.0
    blocks: tuple[int, ...] = ()
    mode: Literal["offset", "drift", "noise", "frozen", "accuse"] = "offset"
    accuse: tuple[int, ...] = ()
    forge: tuple[tuple[int, int], ...] = ()
    excuse: float | None = None
    false_fdi: tuple[int, ...] = ()
    forge_fdi: tuple[int, ...] = ()

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def lie_rows(self, published: FloatArray, estimate: FloatArray, t: float, step: int, seed: int,
                 frozen: dict[RobotFault, FloatArray] | None) -> None:
        """A lie in force at ``t`` = t_step: the liar's ``published`` (N, n) rows of ``blocks``, in place.

        ``estimate`` is what its observer computed; ``frozen`` keeps a ``frozen`` lie's blocks from its
        first step (None: the blocks of this step, as on a first step).
        """
        rows = [b - 1 for b in self.blocks]
        if self.mode == "offset":
            published[rows] += np.asarray(self.vector)
        elif self.mode == "drift":
            published[rows] += np.asarray(self.vector, dtype=np.float64) * (t - self.start)
        elif self.mode == "noise":
            dim = published.shape[-1]
            keys = (np.asarray(rows)[:, None] * dim + np.arange(dim)[None, :])
            published[rows] += self.std * normal(seed, STREAM_LIE_NOISE, self.agent, step, keys)
        elif self.mode == "frozen":
            kept = frozen.get(self) if frozen is not None else None
            if kept is None:
                kept = np.array(estimate[rows], dtype=np.float64)
                if frozen is not None:
                    frozen[self] = kept
            published[rows] = kept

    def measurement_offset(self, t: float, step: int, seed: int, dim: int) -> FloatArray:
        """What a sensor fault adds to the robot's measured position at ``t`` = t_step [m]."""
        if self.kind == "sensor_bias":
            return np.asarray(self.vector)
        if self.kind == "sensor_drift":
            return np.asarray(self.vector, dtype=np.float64) * (t - self.start)
        return self.std * normal(seed, STREAM_SENSOR_NOISE, self.agent, step, np.arange(dim))


@dataclass(frozen=True)
class WorldSpec:
    """``[world]``: the physics model used by ``formation run`` (not by ``formation sim``)."""

    robot: RobotModel = "unicycle"
    avoidance: bool | None = None  # default: on for unicycle, off for point
    avoidance_threshold: float | None = None  # [m]; None: the module default
    sensing_radius: float = 0.6  # [m] proximity ("laser") range
    substeps: int = 10
    collisions: bool | None = None  # default: on for unicycle, off for point
    initial_heading: float = 0.0  # [rad] of every robot at t = 0

    @property
    def avoidance_on(self) -> bool:
        return self.robot == "unicycle" if self.avoidance is None else self.avoidance


#: The tables of a scenario that schedule faults, in the order they are parsed.
FAULT_TABLES = ("faults", "crashes", "actuator_faults", "robot_faults")


#: The keys of a bursty link fault, in ``LinkFault.burst``'s order.
BURST_KEYS = ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad")


#: The key of each robot fault's vector.
_ROBOT_FAULT_VECTOR = {"sensor_bias": "bias", "sensor_drift": "rate", "lie": "offset"}


def describe_window(start: float, end: float, state: LinkState, duration: float) -> str:
    """``"the undirected graph in force from t = 5 to 8 s (links dropped: [1, 2])"``."""
    kind = "directed" if state.graph.directed else "undirected"
    until = "the end" if end >= duration else f"{end:g} s"
    text = f"the {kind} graph in force from t = {start:g} s to {until}"
    notes = []
    if state.dropped:
        notes.append("links dropped: " + ", ".join(f"[{a}, {b}]" for a, b in sorted(state.dropped)))
    if state.loss:
        notes.append("lossy: " + ", ".join(f"[{a}, {b}] p = {p:g}" for (a, b), p in state.loss))
    if state.delays:
        notes.append("delayed: " + ", ".join(f"{a} -> {b} by {m} step{'s' if m > 1 else ''}"
                                             for (a, b), m in state.delays))
    if state.bursts:
        notes.append("bursty loss: " + ", ".join(f"[{a}, {b}]" for (a, b), _ in state.bursts))
    if state.jitter:
        notes.append("jitter: " + ", ".join(f"[{a}, {b}] up to {m:g} ms" for (a, b), m in state.jitter))
    if state.down:
        notes.append("down: " + ", ".join(f"robot {i}" for i in sorted(state.down)))
    return text + (f" ({'; '.join(notes)})" if notes else "")


#: The modes of ``[resilience] mode`` (and ``--resilience``).
RESILIENCE_MODES = ("blocklist", "trimmed", "both")


@dataclass(frozen=True)
class Resilience:
    """``[resilience]``: how the team stands up to at most ``f`` robots that lie (``docs/resilience.md``).

    ``mode``: ``"trimmed"``, the W-MSR consensus term in every observer
    (:func:`agents.observer.trimmed_consensus`); ``"blocklist"``, accusations
    and a quorum of ``f + 1`` accusers; ``"both"``. ``threshold`` [m] and
    ``persistence_s`` [s] are the accusation detector's (the blocklist mode's;
    None: computed from the noise and the step). ``anchor``: the trimmed
    observer never trims an owner's value of its own block
    (:func:`agents.observer.trimmed_consensus`). ``authenticated``: carried
    accusations are signed by their accusers and checked by every receiver
    (what ``--secure`` gives a robot process); ``formation sim`` then drops a
    liar's forged ones (``[[robot_faults]] forge``), as the robots do.
    """

    mode: Literal["blocklist", "trimmed", "both"]
    f: int = 1
    anchor: bool = False
    threshold: float | None = None
    persistence_s: float | None = None
    authenticated: bool = False

    @property
    def trimmed(self) -> bool:
        """Whether the observer's consensus term is trimmed (mode ``trimmed`` or ``both``)."""
        return self.mode in ("trimmed", "both")

    @property
    def blocklist(self) -> bool:
        """Whether accusations and the blocklist run (mode ``blocklist`` or ``both``)."""
        return self.mode in ("blocklist", "both")
