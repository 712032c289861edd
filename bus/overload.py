"""Whether a real-time loop keeps its periods: missed periods over the run and over a sliding window.

Floor 3 (plumbing), no clock and no Zenoh: the loop says, once per pass, how
many of its periods it missed (slots it skipped, a step that ended late) and
how many it kept; :class:`MissedPeriods` answers when the share missed over the
last :data:`WINDOW_S` first passes :data:`SHARE` (the process then logs one
line) and when a whole window is clean again. A run in which any process
passed it is *overloaded*: the machine did not keep up and the results measure
the machine as much as the team (:func:`overload_entry`, ``summary.json``).

Given the step of each pass, the counter also keeps *where* it missed: the
stretches of missed steps (``runs``, at most :data:`MAX_RUNS`) and the steps it
counted (``span``). :func:`split_missed` then takes out of a process's counts
the periods that fall inside a fault window of that process (paused, down and
restarted: :data:`FAULT_LEAD_S` before its start to :data:`FAULT_SETTLE_S`
after its end): those are the fault's, and the share and the flag are judged
on the rest.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["FAULT_LEAD_S", "FAULT_SETTLE_S", "MAX_RUNS", "SHARE", "WINDOW_S", "FaultSpan", "MissedPeriods",
           "label_order", "overload_entry", "overload_line", "split_missed"]

#: A process that missed more than this share of its periods over a window of WINDOW_S is overloaded.
SHARE = 0.05
WINDOW_S = 2.0
#: The stretches of missed steps a counter keeps (beyond them its misses are counted, not placed: a process that
#: missed periods in more separate stretches than this is the machine's, whatever faults it had).
MAX_RUNS = 512
#: A fault window of a process, as the periods it makes that process miss: from FAULT_LEAD_S before the step
#: its record names (a container is frozen while ``docker pause`` runs, which records the moment it returned)
#: to FAULT_SETTLE_S after its end (a resumed world runs the steps it owes back to back; a resumed or restarted
#: robot's first passes take up what queued meanwhile: its status rounds, its record, a new session's start).
FAULT_LEAD_S = 0.5
FAULT_SETTLE_S = 1.0

#: A fault window of one process: (kind, first step, end step or None while it lasts).
FaultSpan = tuple[str, int, int | None]


class MissedPeriods:
    """A real-time loop's periods: how many it missed in all and over the last ``window_s``.

    Parameters
    ----------
    dt : float
        The loop's period [s].
    """

    def __init__(self, dt: float, window_s: float = WINDOW_S, share: float = SHARE) -> None:
        self.size = max(2, int(round(window_s / dt)))
        self.share = share
        self._window: deque[int] = deque(maxlen=self.size)  # per period: 1 missed, 0 kept
        self._in_window = 0
        self.periods = self.missed = 0
        self.worst = 0.0  # the largest share over a full window so far
        self.episodes = 0  # how often the share passed ``share``
        self.over = False
        self.first: int | None = None  # given the steps (add's ``step``): the first step counted, the newest
        self.last = -1
        self.runs: list[list[int]] = []  # [first step, count] of each stretch of missed steps (MAX_RUNS at most)

    def _push(self, missed: int) -> None:
        if len(self._window) == self.size:
            self._in_window -= self._window[0]
        self._window.append(missed)
        self._in_window += missed

    def add(self, missed: int, kept: int = 1, step: int | None = None) -> str | None:
        """One pass of the loop: ``missed`` periods missed, ``kept`` kept. Returns ``"over"`` when the window's
        share first passes ``share``, ``"under"`` when a whole window is back within it, else None.

        ``step``: the step the pass ran; the pass covers the ``missed + kept`` steps up to it, the first
        ``missed`` of them missed (a robot's skipped slots, then its step if it ended late)."""
        window = self._window
        if step is not None:
            start = max(step + 1 - missed - kept, 0)  # (a robot's skip is cut at its last step)
            if self.first is None:
                self.first = start
            self.last = step
            if missed:
                runs = self.runs
                if runs and runs[-1][0] + runs[-1][1] == start:
                    runs[-1][1] += missed
                elif len(runs) < MAX_RUNS:
                    runs.append([start, missed])
        if not missed and kept == 1 and not self.over and len(window) == self.size:
            # the common pass: in a full window a kept period cannot raise the share (worst already has it)
            self._in_window -= window[0]
            window.append(0)
            self.periods += 1
            return None
        for _ in range(min(missed, self.size)):
            self._push(1)
        for _ in range(kept):
            self._push(0)
        self.periods += missed + kept
        self.missed += missed
        if len(self._window) < self.size:
            return None
        now = self.window_share
        self.worst = max(self.worst, now)
        if not self.over and now > self.share:
            self.over = True
            self.episodes += 1
            return "over"
        if self.over and self._in_window == 0:
            self.over = False
            return "under"
        return None

    @property
    def window_share(self) -> float:
        return self._in_window / len(self._window) if self._window else 0.0

    def doc(self) -> dict[str, Any]:
        """The ``overload`` entry of a process's status (``docs/protocol.md``); with ``runs`` and ``span``
        (first and newest step counted) once :meth:`add` was given steps."""
        out: dict[str, Any] = {"periods": self.periods, "missed": self.missed,
                               "window_share": round(self.window_share, 4), "worst": round(self.worst, 4)}
        if self.first is not None:
            out["runs"] = [list(r) for r in self.runs]
            out["span"] = [self.first, self.last]
        return out


def overload_line(label: str, share: float, load: tuple[float, float, float] | None, cores: int | None,
                  steal: float | None = None) -> str:
    """The one line a process logs when it passes :data:`SHARE`; ``steal``: the share of the machine's CPU time
    its hypervisor took meanwhile (``/proc/stat``'s steal column, :func:`bus.procstat.steal_share`), where the
    kernel reports it."""
    said = ([f"load average {load[0]:.1f} on {cores} cores"] if load is not None else []) + (
        [f"CPU steal {100 * steal:.0f} %"] if steal is not None else [])
    machine = f" ({', '.join(said)})" if said else ""
    return (f"{label}: overloaded: missed {100 * share:.0f} % of its periods over the last {WINDOW_S:g} s"
            f"{machine}; the machine does not keep up")


def split_missed(doc: Mapping[str, Any], spans: Sequence[FaultSpan], dt: float, *, window_s: float = WINDOW_S,
                 lead_s: float = FAULT_LEAD_S, settle_s: float = FAULT_SETTLE_S
                 ) -> tuple[dict[str, int], dict[str, Any]]:
    """A process's ``overload`` doc split by its fault windows: (periods missed per fault kind, the doc of the rest).

    Each span counts from ``lead_s`` before its first step to ``settle_s`` after its end (None: still on, to
    the newest step counted); a missed step inside one is that fault's (the earliest span's, where they
    overlap), and every step inside one leaves the rest. The rest's ``periods``, ``missed``, ``window_share``
    (its newest ``window_s``) and ``worst`` (the largest share over a full ``window_s`` of its steps, the
    steps inside fault windows left out, as if they never were; a rest shorter than a window is judged as
    one, the steps it lacks kept) are those the process would have counted without them. A doc with no
    misses inside the spans, without ``runs`` (a process that counted no steps), or whose ``runs`` do not
    hold all its misses (more than :data:`MAX_RUNS` stretches) comes back as it is, nothing the faults'.
    """
    runs, span = doc.get("runs"), doc.get("span")
    if not spans or not doc.get("missed") or runs is None or span is None \
            or sum(n for _, n in runs) != doc["missed"]:
        return {}, dict(doc)
    first, last = int(span[0]), int(span[1])
    n = last - first + 1
    if n <= 0:
        return {}, dict(doc)
    missed = np.zeros(n, dtype=bool)
    for a, c in runs:
        missed[max(a - first, 0):max(min(a + c - first, n), 0)] = True
    lead, settle = int(round(lead_s / dt)), int(round(settle_s / dt))
    owner = np.full(n, -1)
    kinds: list[str] = []
    for kind, start, end in sorted(spans, key=lambda s: s[1]):
        lo = max(start - lead - first, 0)
        hi = min((last if end is None else end) + settle - first + 1, n)
        if lo >= hi:
            continue
        if kind not in kinds:
            kinds.append(kind)
        free = owner[lo:hi] < 0
        owner[lo:hi][free] = kinds.index(kind)
    inside = owner >= 0
    theirs = missed & inside
    if not theirs.any():
        return {}, dict(doc)
    fault = {kind: int(np.count_nonzero(theirs & (owner == k))) for k, kind in enumerate(kinds)}
    fault = {kind: c for kind, c in fault.items() if c}
    rest = missed[~inside].astype(np.int64)
    size = max(2, int(round(window_s / dt)))
    if rest.size >= size:
        c = np.concatenate(([0], np.cumsum(rest)))
        sums = c[size:] - c[:-size]  # the missed of every full window of the rest
        worst, share = float(sums.max()) / size, float(sums[-1]) / size
    else:  # less than a window left: judged as one window, the steps it lacks kept
        worst, share = float(rest.sum()) / size, float(rest.sum()) / rest.size if rest.size else 0.0
    periods = max(int(doc["periods"]) - int(np.count_nonzero(inside)), 0)
    out = {**doc, "periods": periods, "missed": max(int(doc["missed"]) - int(theirs.sum()), 0),
           "window_share": round(share, 4), "worst": round(worst, 4)}
    return fault, out


def overload_entry(docs: Mapping[str, Mapping[str, Any] | None],
                   fault_missed: Mapping[str, Mapping[str, int]] | None = None) -> dict[str, Any] | None:
    """``summary.json``'s ``overloaded``: from each process's ``overload`` status (label -> doc or None), the
    share of all periods missed and the worst process, or None when none ever passed :data:`SHARE` over a
    window (a clean run).

    ``fault_missed`` (label -> fault kind -> periods, :func:`split_missed`; ``docs`` then the rest) goes in as
    it is when any: a run whose only misses past :data:`SHARE` were the faults' is not overloaded, and says so
    with ``"worst": None`` and ``"processes": []``.
    """
    known = {label: d for label, d in docs.items() if d}
    faults = {label: dict(f) for label, f in sorted((fault_missed or {}).items(), key=lambda kv: label_order(kv[0]))
              if f}
    worst = max(known.items(), key=lambda kv: kv[1]["worst"], default=None)
    if worst is None or worst[1]["worst"] <= SHARE:
        if not faults:
            return None
        periods = sum(d["periods"] for d in known.values())
        missed = sum(d["missed"] for d in known.values())
        return {"missed_share": round(missed / periods, 4) if periods else 0.0, "worst": None, "processes": [],
                "fault_missed": faults}
    periods = sum(d["periods"] for d in known.values())
    missed = sum(d["missed"] for d in known.values())
    over = sorted((label for label, d in known.items() if d["worst"] > SHARE), key=label_order)
    label, d = worst
    out = {"missed_share": round(missed / periods, 4) if periods else 0.0,
           "worst": {"process": label, "missed_share": round(d["missed"] / d["periods"], 4) if d["periods"] else 0.0,
                     "window_share": d["worst"]},
           "processes": over}
    if faults:
        out["fault_missed"] = faults
    return out


def label_order(label: str) -> tuple[int, int]:
    """Sort key of process labels: the world, then the robots by id (``"robot 10"`` after ``"robot 2"``)."""
    head, _, tail = label.partition(" ")
    return (0, 0) if head == "world" else (1, int(tail) if tail.isdigit() else 0)
