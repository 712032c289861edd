"""What every node is given (floor 3, plumbing): :class:`NodeOptions`, the same settings as command-line
options (:func:`child_options`, for ``python -m agents`` and ``python -m world``), and the orphan timeout they
default to.

It may import the standard library, click and ``experiment.scenario``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import click

from experiment.scenario import Scenario, ScenarioError, load

Clock = Literal["sim", "real"]


#: The orphan timeout's margin beyond the time left in the scenario [s] (:func:`orphan_timeout`).
ORPHAN_MARGIN_S = 60.0


def orphan_timeout(sc: Scenario, step: int, given: float | None = None) -> float:
    """How long a process waits for a peer it lost before it gives up on it [s]: ``given``, else the time
    left in the scenario after ``step`` plus :data:`ORPHAN_MARGIN_S`.

    A node with no parent process (on another host, in a container) leaves
    once the orchestrator's alive token has been gone this long; the
    orchestrator fails the run once no tick has come for this long. By
    default it outlasts the run, so a partition of any length within the run
    ends with everyone still there (``docs/protocol.md``, "Partitions").
    """
    if given is not None:
        return given
    return max(sc.n_steps - max(step, 0), 0) * sc.dt + ORPHAN_MARGIN_S


@dataclass(frozen=True, kw_only=True)
class NodeOptions:
    """Settings every node has.

    Parameters
    ----------
    clock : {"sim", "real"}
        ``sim``: lockstep, deterministic; ``real``: fixed-rate loops on the wall clock.
    step_timeout : float
        Lockstep: a wait for a message of the current step longer than this is said in the log (a hold:
        the wait goes on until the message comes or the schedule takes its sender out) [s].
    startup_timeout : float
        Longest wait for the peers (from the last that came), the start command (from when the orchestrator,
        which times the start-up itself, was last seen), and for ``stop`` after the last step [s].
    parent_pid : int or None
        The process that spawned this one; the node stops when it is gone.
    join_step : int or None
        A restarted process: join the running team at this step (lockstep; in
        real time at the current step) instead of waiting for the start.
    warm : bool
        With ``join_step``: start from a neighbour's estimate (else the scenario's initial rule).
    orphan_timeout : float or None
        With no parent process: leave once the orchestrator has been gone this long [s]; None: the
        orchestrator's (its start command carries it), else :func:`orphan_timeout`'s default.
    record_dir : str or None
        Where the node writes its local record of what it publishes (:mod:`bus.records`); None: a
        directory of the run under the system's temporary directory, served to the orchestrator.
    """

    clock: Clock = "real"
    step_timeout: float = 2.0
    startup_timeout: float = 30.0
    parent_pid: int | None = None
    join_step: int | None = None
    warm: bool = True
    orphan_timeout: float | None = None
    record_dir: str | None = None

    def __post_init__(self) -> None:
        if self.clock not in ("sim", "real"):
            raise ValueError(f"clock must be 'sim' or 'real'; got {self.clock!r}")
        for name in ("step_timeout", "startup_timeout"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be > 0 s; got {value!r}")
        if self.orphan_timeout is not None and not self.orphan_timeout > 0:
            raise ValueError(f"orphan_timeout must be > 0 s; got {self.orphan_timeout!r}")


def child_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """The command-line options every node (robot, world) shares, besides the Zenoh ones."""
    options = [
        click.argument("scenario", required=False, default=None),
        click.option("--clock", type=click.Choice(["sim", "real"]), default="real", show_default=True,
                     help="sim: lockstep, deterministic; real: wall-clock fixed-rate loops (as `formation run`)."),
        click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
                     help="Robot model (overrides the scenario's [world] robot and its defaults)."),
        click.option("--step-timeout", type=click.FloatRange(min=0.0, min_open=True), default=2.0,
                     show_default=True, help="Lockstep: a wait for the current step's messages longer than this "
                                             "is said in the log (the wait goes on) [s]."),
        click.option("--startup-timeout", type=click.FloatRange(min=0.0, min_open=True), default=30.0,
                     show_default=True,
                     help="Longest wait for the other processes and the start command, and for stop "
                          "after the last step [s]."),
        click.option("--parent-pid", type=int, default=None, hidden=True),
        click.option("--join-step", type=click.IntRange(min=0), default=None,
                     help="Join a running team (a restarted process) at this step instead of waiting for "
                          "the start: lockstep joins at that step, real time at the current one."),
        click.option("--cold", is_flag=True,
                     help="With --join-step: start from the scenario's initial estimate, not a neighbour's."),
        click.option("--log-file", type=click.Path(dir_okay=False), default=None,
                     help="Also write this process's log to this file (in a container: beside the results)."),
        click.option("--record-dir", type=click.Path(file_okay=False), default=None,
                     help="Write this process's record of what it publishes here (default: a directory of the "
                          "run under the system's temporary directory); the orchestrator fetches it at the end."),
        click.option("--orphan-timeout", type=click.FloatRange(min=0.0, min_open=True), default=None,
                     help="With no parent process: leave once the orchestrator has been out of sight this long "
                          "[s] (default: the orchestrator's, else the time left in the scenario + "
                          f"{ORPHAN_MARGIN_S:g} s, so a partition never makes a process leave)."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def load_child_scenario(spec: str | None, robot: str | None) -> Scenario | None:
    """A node's scenario file, with the command line's robot override, read before anything opens (None:
    it will come from the orchestrator); errors become one-line click errors."""
    if spec is None:
        return None
    try:
        return load(spec, robot=robot)
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from exc
