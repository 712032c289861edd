"""What every part of a run shares: its options, how it ended, its error, and the state it is in.

Floor 5 (the application), :mod:`formation.runtime`.

:class:`RunState` is handed to each collaborator of the orchestrator (children, presence, the fault bridge,
status rounds, the overload watch): the scenario, the directory and the network it runs with, and the few
values the monitor loop moves on (the newest step, the permit, the start) that they all read.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh

from bus.net import NetOptions
from experiment.scenario import Scenario
from formation.faults.desk import FaultDesk

__all__ = ["Outcome", "RunError", "RunOptions", "RunState"]


class RunError(RuntimeError):
    """The run failed: a child crashed, did not come up, or the run stalled."""


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """Settings of ``formation run`` besides the scenario, the directory and the network."""

    clock: Literal["sim", "real"] = "real"
    robot: Literal["unicycle", "point"] | None = None
    step_timeout: float = 2.0
    startup_timeout: float = 30.0
    max_age: float | None = None
    figures: bool = True
    stall_timeout: float = 30.0  # no new tick for this long: say the run holds, and for whom [s]
    links: Literal["auto", "mesh", "neighbours"] = "auto"  # auto: bus.net.resolve_links, by the scenario's N
    restart: Literal["never", "on-failure"] = "never"
    max_restarts: int = 3
    spawn: Literal["local", "none"] = "local"
    foxglove: tuple[str, int] | None = None  # (host, port) of the live Foxglove WebSocket view
    fdi: Literal["report", "exclude", "accommodate", "off"] | None = None  # --fdi: [fdi] action set, or removed
    resilience: Literal["blocklist", "trimmed", "both", "off"] | None = None  # --resilience: mode set, or removed
    orphan_timeout: float | None = None  # [s] see bus.node.orphan_timeout; None: its default
    export: bool = True  # write DIR/foxglove.mcap with the results (what Foxglove decodes)


@dataclass
class Outcome:
    """How a run ended, for ``run.json`` and the command line."""

    state: Literal["completed", "interrupted", "failed"]
    summary: dict[str, Any] | None = None
    last_step: int = -1
    error: str | None = None
    note: str | None = None  # why no partial results could be written


@dataclass(eq=False)
class RunState:
    """One run's settings and the values its monitor loop moves on, shared by the orchestrator's parts."""

    sc: Scenario
    out: Path
    opts: RunOptions
    net: NetOptions
    spec: str  # what the children are given as the scenario (DIR/scenario.toml once --fdi or --resilience rewrote it)
    desk: FaultDesk
    last_step: int = -1  # the newest tick seen
    permit: int = -1  # lockstep: the step the team may run to
    t0: float | None = None  # the start (Unix time), once the run started
    stopping: bool = False  # the children were told to stop: one that ends is no failure
    session: zenoh.Session | None = None  # the orchestrator's, once open
    # [resilience] blocklist, from the robots' fdi events: target -> {robot: step} of its accusations (the
    # earliest per accuser) and of its blocklistings (formation.runtime.bridge.take_fdi; the panel's status)
    accused: dict[int, dict[int, int]] = field(default_factory=dict)
    blocklisted: dict[int, dict[int, int]] = field(default_factory=dict)

    @property
    def ns(self) -> str:
        return self.net.namespace

    def require_session(self) -> zenoh.Session:
        """The orchestrator's session; a part that asks before the orchestrator opened it is a bug.

        Raises
        ------
        RuntimeError
            If the session is not open yet.
        """
        if self.session is None:
            raise RuntimeError("the orchestrator's Zenoh session is not open yet (Orchestrator.run opens it)")
        return self.session
