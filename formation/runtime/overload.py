"""The overload watch (real time): whether the machine keeps up with the team, during the run and at its end.

Floor 5 (the application), :mod:`formation.runtime`.

Every process counts the periods it missed (:mod:`bus.overload`); the watch asks the robots and the world
for their counts without waiting in the monitor loop, says once when one of them missed more than
:data:`OVERLOAD_FLAG_SHARE` of its periods, and judges the run from the final counts (``summary.json``'s
``overloaded``).

Both judge the machine only: the periods a process missed inside a fault window of its own (it was paused,
or down and restarted: :data:`PROCESS_FAULTS`, read from ``DIR/faults.jsonl`` as the bridge writes it) are
the fault's (:func:`bus.overload.split_missed`), in ``overloaded``'s ``fault_missed``, and the share, the
flag and the warning count only the rest.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterable, Mapping
from typing import Any

from bus import keys
from bus.overload import SHARE as OVERLOAD_FLAG_SHARE
from bus.overload import FaultSpan, label_order, overload_entry, split_missed
from bus.query import Round
from formation.faults.log import FaultLogError, read_faults_jsonl
from formation.runtime.state import RunState
from formation.runtime.status import STATUS_QUERY_S, StatusRounds, reply_data
from topology.schedule import first_step

__all__ = ["OVERLOAD_FLAG_SHARE", "OVERLOAD_POLL_S", "PROCESS_FAULTS", "OverloadWatch", "fault_label",
           "machine_load", "process_spans"]

#: Real time: how often the orchestrator asks the robots and the world how many periods they miss [s]
#: (without waiting in its loop; a warning line the first time one is past OVERLOAD_FLAG_SHARE).
OVERLOAD_POLL_S = 2.0

#: The faults that stop a process's own loop, so that the periods it misses meanwhile are theirs: its pause
#: (``formation panel pause``, docker backend: the container frozen) to its unpause, and its crash (the
#: panel's ``kill``, a scheduled or supervised one) to its restart; each ``faults.jsonl`` kind that ends one.
#: The rest do not stop it: a robot whose actuator is stuck or biased, whose sensor or links fail, or that
#: lies, runs its loop at its pace (the world applies the frozen input), and the periods it misses then are
#: the machine's.
PROCESS_FAULTS: dict[str, tuple[str, ...]] = {"pause": ("pause",), "crash": ("restart",)}
_ENDED_BY = {"pause": ("pause",), "restart": ("crash",), "heal": ("pause", "crash")}  # docker heal unpauses, starts


def fault_label(target: Any) -> str | None:
    """The process label (``bus.overload.label_order``) of a record's target: a robot id, ``"world"``; else None."""
    if isinstance(target, bool):
        return None
    if isinstance(target, int):
        return f"robot {target}"
    if isinstance(target, str):
        return "world" if target == "world" else f"robot {int(target)}" if target.isdigit() else None
    return None


def process_spans(records: Iterable[Mapping[str, Any]], dt: float) -> dict[str, list[FaultSpan]]:
    """The fault windows of each process (label -> ``(kind, first step, end step or None)``) in the records of
    ``faults.jsonl``, in file order: each :data:`PROCESS_FAULTS` apply opens one for its targets, the end of
    that kind (or a heal) closes it; one still open ends at its record's ``end`` when it has one."""
    opened: dict[tuple[str, str], tuple[int, int | None]] = {}
    out: dict[str, list[FaultSpan]] = {}
    for rec in records:
        step, event, kind = rec.get("step"), rec.get("event"), rec.get("kind")
        targets = rec.get("targets")
        if not isinstance(step, int) or isinstance(step, bool) or not isinstance(targets, list):
            continue
        labels = [label for t in targets if (label := fault_label(t)) is not None]
        if event == "apply" and kind in PROCESS_FAULTS:
            end = rec.get("end")
            until = first_step(float(end), dt) if isinstance(end, int | float) and not isinstance(end, bool) \
                and math.isfinite(end) else None
            for label in labels:
                opened.setdefault((label, kind), (step, until))
        elif event == "end":
            for label in labels:
                for fault in _ENDED_BY.get(str(kind), ()):
                    if (label, fault) in opened:
                        start, _ = opened.pop((label, fault))
                        out.setdefault(label, []).append((fault, start, step))
    for (label, fault), (start, until) in opened.items():
        out.setdefault(label, []).append((fault, start, until))
    return out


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
        self.faults_path = run.out / "faults.jsonl"
        self.spans: dict[str, list[FaultSpan]] = {}  # each process's fault windows so far (process_spans)
        self._faults_size = -1
        self._rest: dict[str, tuple[Any, Any, float]] = {}  # label -> (its doc, the spans, the rest's share)

    def read_spans(self) -> dict[str, list[FaultSpan]]:
        """Each process's fault windows in ``DIR/faults.jsonl`` (read again when it grew)."""
        try:
            size = self.faults_path.stat().st_size
        except OSError:
            return self.spans
        if size != self._faults_size:
            try:
                records = read_faults_jsonl(self.faults_path, self.run.sc)
            except (OSError, FaultLogError):
                return self.spans
            self._faults_size = size
            self.spans = process_spans((rec for _, rec, _ in records), self.run.sc.dt)
        return self.spans

    def _share(self, label: str, doc: dict[str, Any]) -> Any:
        """The newest window share of a process's periods, those inside its own fault windows left out."""
        spans = self.spans.get(label)
        if not spans:
            return doc.get("window_share", 0.0)
        seen = self._rest.get(label)
        if seen is not None and seen[0] is doc and seen[1] is spans:
            return seen[2]
        share = split_missed(doc, spans, self.run.sc.dt)[1]["window_share"]
        self._rest[label] = (doc, spans, share)
        return share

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
        docs = {f"robot {rid}": st["overload"] for rid, st in status.robot_status.items()
                if isinstance(st.get("overload"), dict)}
        if isinstance(self.world_live, dict) and isinstance(self.world_live.get("overload"), dict):
            docs["world"] = self.world_live["overload"]
        shares = {label: self._share(label, doc) for label, doc in docs.items()}
        over = {label: v for label, v in shares.items() if isinstance(v, float) and v > OVERLOAD_FLAG_SHARE}
        if over:  # before a warning, the faults applied up to now (a pause's; a stat when none came)
            self.read_spans()
            over = {label: v for label in over if isinstance(v := self._share(label, docs[label]), float)
                    and v > OVERLOAD_FLAG_SHARE}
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
        spans = self.read_spans()
        rest: dict[str, dict[str, Any]] = {}
        theirs: dict[str, dict[str, int]] = {}
        for label, doc in docs.items():
            if isinstance(doc, dict):
                fault, rest[label] = split_missed(doc, spans.get(label, ()), self.run.sc.dt)
                if fault:
                    theirs[label] = fault
        self.overloaded = overload_entry(rest, theirs)
        if theirs:
            print("orchestrator: periods missed inside a fault window of their own process, the faults' and not "
                  "the machine's (summary.json's overloaded.fault_missed): "
                  + "; ".join(f"{label} " + ", ".join(f"{kind} {n}" for kind, n in f.items())
                              for label, f in sorted(theirs.items(), key=lambda kv: label_order(kv[0]))),
                  file=sys.stderr, flush=True)
        if self.overloaded is not None and self.overloaded["worst"] is not None:
            w = self.overloaded["worst"]
            print(f"orchestrator: warning: overloaded run: {100 * self.overloaded['missed_share']:.1f} % of all "
                  f"periods missed, worst {w['process']} ({100 * w['window_share']:.0f} % over 2 s; "
                  f"{', '.join(self.overloaded['processes'])} past 5 %; {machine_load()}): "
                  "summary.json says so and the figures are titled so; run it in lockstep (--clock sim), with a "
                  "larger dt, fewer robots, --links neighbours or on more cores", file=sys.stderr, flush=True)
