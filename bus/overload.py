"""Whether a real-time loop keeps its periods: missed periods over the run and over a sliding window.

Floor 3 (plumbing), no clock and no Zenoh: the loop says, once per pass, how
many of its periods it missed (slots it skipped, a step that ended late) and
how many it kept; :class:`MissedPeriods` answers when the share missed over the
last :data:`WINDOW_S` first passes :data:`SHARE` (the process then logs one
line) and when a whole window is clean again. A run in which any process
passed it is *overloaded*: the machine did not keep up and the results measure
the machine as much as the team (:func:`overload_entry`, ``summary.json``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

__all__ = ["SHARE", "WINDOW_S", "MissedPeriods", "label_order", "overload_entry", "overload_line"]

#: A process that missed more than this share of its periods over a window of WINDOW_S is overloaded.
SHARE = 0.05
WINDOW_S = 2.0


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

    def _push(self, missed: int) -> None:
        if len(self._window) == self.size:
            self._in_window -= self._window[0]
        self._window.append(missed)
        self._in_window += missed

    def add(self, missed: int, kept: int = 1) -> str | None:
        """One pass of the loop: ``missed`` periods missed, ``kept`` kept. Returns ``"over"`` when the window's
        share first passes ``share``, ``"under"`` when a whole window is back within it, else None."""
        window = self._window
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
        """The ``overload`` entry of a process's status (``docs/protocol.md``)."""
        return {"periods": self.periods, "missed": self.missed, "window_share": round(self.window_share, 4),
                "worst": round(self.worst, 4)}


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


def overload_entry(docs: Mapping[str, Mapping[str, Any] | None]) -> dict[str, Any] | None:
    """``summary.json``'s ``overloaded``: from each process's ``overload`` status (label -> doc or None), the
    share of all periods missed and the worst process, or None when none ever passed :data:`SHARE` over a
    window (a clean run)."""
    known = {label: d for label, d in docs.items() if d}
    worst = max(known.items(), key=lambda kv: kv[1]["worst"], default=None)
    if worst is None or worst[1]["worst"] <= SHARE:
        return None
    periods = sum(d["periods"] for d in known.values())
    missed = sum(d["missed"] for d in known.values())
    over = sorted((label for label, d in known.items() if d["worst"] > SHARE), key=label_order)
    label, d = worst
    return {"missed_share": round(missed / periods, 4) if periods else 0.0,
            "worst": {"process": label, "missed_share": round(d["missed"] / d["periods"], 4) if d["periods"] else 0.0,
                      "window_share": d["worst"]},
            "processes": over}


def label_order(label: str) -> tuple[int, int]:
    """Sort key of process labels: the world, then the robots by id (``"robot 10"`` after ``"robot 2"``)."""
    head, _, tail = label.partition(" ")
    return (0, 0) if head == "world" else (1, int(tail) if tail.isdigit() else 0)
