"""Reading ``/proc`` without psutil: a process's stat line and command line, the machine's CPU counters.

Floor 3 (bus, plumbing): the standard library only; no Zenoh. The one reader
of ``/proc`` that the benchmarks (a run's CPU per process, the machine's busy
share) and the end-to-end tests (a run's process tree, what is left running)
share. Linux only: elsewhere every reader answers "no such process" / None.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class ProcStat:
    """The fields of ``/proc/<pid>/stat`` we use; ``starttime`` tells a reused pid apart.

    ``utime`` and ``stime`` are the process's CPU in clock ticks (``os.sysconf("SC_CLK_TCK")`` a second).
    """

    pid: int
    comm: str
    state: str
    ppid: int
    pgid: int
    sid: int
    starttime: int
    utime: int = field(default=0, compare=False)  # they change while it runs: not part of which process it is
    stime: int = field(default=0, compare=False)


def proc_stat(pid: int) -> ProcStat | None:
    """``/proc/<pid>/stat`` parsed, or None if there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # comm may hold spaces and parentheses: it ends at the last ')'.
    left, right = text.index("("), text.rindex(")")
    rest = text[right + 2:].split()
    return ProcStat(pid=pid, comm=text[left + 1:right], state=rest[0], ppid=int(rest[1]),
                    pgid=int(rest[2]), sid=int(rest[3]), starttime=int(rest[19]), utime=int(rest[11]),
                    stime=int(rest[12]))


def pids() -> list[int]:
    """The pids of every process now."""
    return [int(entry) for entry in os.listdir("/proc") if entry.isdigit()]


def all_processes() -> list[ProcStat]:
    """The stat of every process now (those that exit while we read are left out)."""
    out = []
    for pid in pids():
        st = proc_stat(pid)
        if st is not None:
            out.append(st)
    return out


def cmdline(pid: int) -> list[str]:
    """The process's argv ([] if it is gone or a zombie)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def machine_jiffies() -> tuple[int, int] | None:
    """The machine-wide CPU counters of ``/proc/stat``: (busy, total) clock ticks over every core, or None."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    total = sum(fields[:8])  # guest time is already counted in user
    return total - idle, total


def machine_steal() -> tuple[int, int] | None:
    """``/proc/stat``'s steal column (the time a hypervisor ran something else while a vCPU wanted to run) and
    the total, clock ticks over every core; None where the kernel does not report steal."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7], sum(fields[:8])) if len(fields) >= 8 else None


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of the CPU time stolen between two :func:`machine_steal` readings (None if either is)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])
