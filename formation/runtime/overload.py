"""The overload watch (real time): whether the machine keeps up with the team, during the run and at its end.

Floor 5 (the application), :mod:`formation.runtime`.

Every process counts the periods it missed (:mod:`bus.overload`); the watch asks the robots and the world
for their counts without waiting in the monitor loop, says once when one of them missed more than
:data:`OVERLOAD_FLAG_SHARE` of its periods, and judges the run from the final counts (``summary.json``'s
``overloaded``).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

from bus import keys
from bus.overload import SHARE as OVERLOAD_FLAG_SHARE
from bus.overload import label_order, overload_entry
from bus.query import Round
from formation.runtime.state import RunState
from formation.runtime.status import STATUS_QUERY_S, StatusRounds, reply_data

__all__ = ["OVERLOAD_FLAG_SHARE", "OVERLOAD_POLL_S", "OverloadWatch", "machine_load"]

#: Real time: how often the orchestrator asks the robots and the world how many periods they miss [s]
#: (without waiting in its loop; a warning line the first time one is past OVERLOAD_FLAG_SHARE).
OVERLOAD_POLL_S = 2.0


def machine_load() -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"load average {load:.1f} on {os.cpu_count()} cores"


class OverloadWatch:
    """The world's newest status and its round in flight, whether the warning was said, and the verdict."""

    def __init__(self, run: RunState, status: StatusRounds) -> None:
        self.run, self.status = run, status
        self.world_live: dict[str, Any] | None = None
        self.world_round: Round | None = None
        self.world_at = -float("inf")
        self.said = False
        self.overloaded: dict[str, Any] | None = None  # summary.json's "overloaded"

    def watch(self) -> None:
        """Real time: every :data:`OVERLOAD_POLL_S`, the robots' and the world's status, without waiting in the
        loop; one warning line the first time any of them missed more than ``bus.overload.SHARE`` of its
        periods over its last window (they each log one line of their own too)."""
        run, status = self.run, self.status
        now = time.monotonic()
        if status.status_round is not None or now - status.status_at >= OVERLOAD_POLL_S:
            status.poll_robot_status()
        if self.world_round is None and now - self.world_at >= OVERLOAD_POLL_S:
            self.world_round = Round(run.require_session(), keys.world_status_key(run.ns), timeout=STATUS_QUERY_S,
                                     depth=4)
        elif (rnd := self.world_round) is not None:
            for answer in rnd.take():
                self.world_live = reply_data(answer) or self.world_live
            if rnd.done:
                self.world_round, self.world_at = None, rnd.started
        if self.said:
            return
        shares = {f"robot {rid}": st["overload"]["window_share"] for rid, st in status.robot_status.items()
                  if isinstance(st.get("overload"), dict)}
        if isinstance(self.world_live, dict) and isinstance(self.world_live.get("overload"), dict):
            shares["world"] = self.world_live["overload"].get("window_share", 0.0)
        over = {label: v for label, v in shares.items() if isinstance(v, float) and v > OVERLOAD_FLAG_SHARE}
        if over:
            self.said = True
            ordered = sorted(over.items(), key=lambda kv: label_order(kv[0]))
            print(f"orchestrator: warning: the machine does not keep up at step {max(run.last_step, 0)}: "
                  + ", ".join(f"{label} missed {100 * v:.0f} %" for label, v in ordered)
                  + f" of its periods over the last 2 s ({machine_load()}); the results measure the machine, "
                  "not only the team (README, \"When the machine cannot keep up\")", file=sys.stderr, flush=True)

    def judge(self, status: dict[str, Any], world_status: dict[str, Any] | None) -> None:
        """Real time, at the end: ``overloaded`` from every process's final counts, said once more if so."""
        if self.run.opts.clock != "real":
            return
        docs: dict[str, Any] = {f"robot {rid}": st.get("overload") for rid, st in status.items()}
        docs["world"] = (world_status or {}).get("overload")
        self.overloaded = overload_entry({k: v for k, v in docs.items() if isinstance(v, dict)})
        if self.overloaded is not None:
            w = self.overloaded["worst"]
            print(f"orchestrator: warning: overloaded run: {100 * self.overloaded['missed_share']:.1f} % of all "
                  f"periods missed, worst {w['process']} ({100 * w['window_share']:.0f} % over 2 s; "
                  f"{', '.join(self.overloaded['processes'])} past 5 %; {machine_load()}): "
                  "summary.json says so and the figures are titled so; run it in lockstep (--clock sim), with a "
                  "larger dt, fewer robots, --links neighbours or on more cores", file=sys.stderr, flush=True)
