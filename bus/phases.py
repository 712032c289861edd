"""Where a real-time loop's period goes: the CPU time of the loop's own thread, per phase (opt-in).

Floor 3 (plumbing), no Zenoh: set ``FORMATION_PHASES=1`` in the environment of ``formation run`` (its
children inherit it) and each real-time robot's last log line (its counters) carries them::

    robot 3: step 600, counters {...}, ...; phases over 600 periods, CPU of the loop's thread a period [us]:
    wake+mail 270.1, inputs 52.0, step 85.3, ..., all 630.0

``benchmarks/bench_phases.py`` runs a ring that way and tabulates the lines.
The clock is :func:`time.thread_time` (user + system time of the calling
thread): a sleep costs nothing but its system call, and Zenoh's own threads
are not counted. Off (the default), the loop holds ``None`` and makes no call.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Final

#: The environment variable that turns the phase clock on ("1").
ENV: Final = "FORMATION_PHASES"
HEAD: Final = "phases"
UNIT: Final = "CPU of the loop's thread a period [us]"


class Phases:
    """Accumulates the thread's CPU time between consecutive :meth:`mark` calls, per phase name.

    :meth:`mark` charges the time since the previous mark (the first: since the object was made) to
    ``name``; :meth:`period` counts one period.
    """

    def __init__(self, names: Sequence[str]) -> None:
        if not names or len(set(names)) != len(names):
            raise ValueError(f"phase names must be distinct and not empty, got {list(names)!r}")
        self.names = tuple(names)
        self.cpu_s = dict.fromkeys(self.names, 0.0)
        self.periods = 0
        self._last = time.thread_time()

    def mark(self, name: str) -> None:
        now = time.thread_time()
        self.cpu_s[name] += now - self._last
        self._last = now

    def period(self) -> None:
        self.periods += 1

    def per_period_us(self) -> dict[str, float]:
        """Each phase's mean CPU a period [us], and ``all`` (their sum); zeros before the first period."""
        n = max(self.periods, 1)
        out = {name: 1e6 * cpu / n for name, cpu in self.cpu_s.items()}
        out["all"] = sum(out.values())
        return out

    def line(self) -> str:
        """``phases over P periods, CPU of the loop's thread a period [us]: NAME US, ..., all US``."""
        per = self.per_period_us()
        return (f"{HEAD} over {self.periods} periods, {UNIT}: "
                + ", ".join(f"{name} {us:.1f}" for name, us in per.items()))


def from_env(names: Sequence[str]) -> Phases | None:
    """A :class:`Phases` when ``FORMATION_PHASES=1`` is set, else None."""
    return Phases(names) if os.environ.get(ENV) == "1" else None


def parse_line(text: str) -> dict[str, float] | None:
    """The phases (and ``periods``) in a log line that holds :meth:`Phases.line`, up to a ``;`` or the line's
    end; None if it holds none."""
    at = text.find(HEAD + " over ")
    if at < 0:
        return None
    rest = text[at + len(HEAD) + len(" over "):].split(";", 1)[0].strip()
    periods, sep, body = rest.partition(f" periods, {UNIT}: ")
    if not sep:
        return None
    out: dict[str, float] = {}
    try:
        out["periods"] = float(periods)
        for part in body.split(", "):
            name, _, value = part.rpartition(" ")
            if not name:
                return None
            out[name] = float(value)
    except ValueError:
        return None
    return out
