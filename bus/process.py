"""What a node process needs besides the node (floor 3, plumbing): how it ends (:class:`StopRun`, a normal end;
:class:`NodeError`, an expected failure in one line), its parent watch, its priority, its CPU and memory report,
its log (a copy of stderr in a file, warnings as one line each, UTC times).

It may import the standard library, click and ``experiment.scenario`` (its warning class).
"""

from __future__ import annotations

import contextlib
import gc
import os
import resource
import sys
import time
import warnings
from collections.abc import Iterator
from typing import Any, TextIO

import click

from experiment.scenario import TopologyWarning


class StopRun(Exception):
    """A node was told to stop, or its parent is gone: a normal end."""

    def __init__(self, message: str, *, requested: bool = False) -> None:
        super().__init__(message)
        self.requested = requested  # the orchestrator said stop (rather than going away)


class NodeError(RuntimeError):
    """An expected failure of a node, reported in one line (exit code 1)."""


class ParentWatch:
    """Notices when the process that spawned us is gone (so a SIGKILLed orchestrator leaves no orphans)."""

    def __init__(self, parent_pid: int | None) -> None:
        self.parent_pid = parent_pid

    def gone(self) -> bool:
        return self.parent_pid is not None and os.getppid() != self.parent_pid


def peak_rss_mib() -> float:
    """This process's peak resident set size [MiB], since its program started.

    ``VmHWM`` of ``/proc/self/status``. Not ``getrusage().ru_maxrss``: Linux
    carries that across ``exec``, so a child would report its parent's size
    at the fork if the parent was larger.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def lower_priority(nice: int) -> None:
    """Run this process at ``nice`` (0..19) against the others of the machine, before any thread starts.

    Linux's scheduler shares the CPU between *autogroups* (one per session:
    the orchestrator starts every child in its own), so a plain ``nice`` only
    orders threads inside the process; the autogroup's nice
    (``/proc/self/autogroup``) is what ranks it against the world and the
    orchestrator. Both are set; either may be unavailable (no autogroups, a
    container's read-only /proc), which changes nothing else.
    """
    try:
        own = max(nice, os.getpriority(os.PRIO_PROCESS, 0))
    except OSError:
        own = nice
    _renice(nice, own)


def _renice(autogroup: int, own: int) -> bool:
    """Set this process's autogroup's nice (``/proc/self/autogroup``) and its own; whether both took (a kernel
    without autogroups counts as taken: the process's own nice is all there is)."""
    took = True
    try:
        with open("/proc/self/autogroup", "w") as fh:
            fh.write(str(autogroup))
    except FileNotFoundError:
        pass
    except OSError:
        took = False
    try:
        os.setpriority(os.PRIO_PROCESS, 0, own)
    except OSError:
        took = False
    return took


#: CAP_SYS_NICE's bit in a capability set (linux/capability.h): it lets a process run below nice 0.
CAP_SYS_NICE = 23


def may_raise_priority(status: str | None = None) -> bool:
    """Whether this process may run below nice 0: it holds ``CAP_SYS_NICE`` (root outside a container; a
    container's root has it only if given ``--cap-add SYS_NICE``), or its ``RLIMIT_NICE`` allows it.

    ``status``: the text of ``/proc/self/status`` (read when None). Every process an orchestrator spawns has
    its credentials, so the world and the robots answer this alike."""
    if status is None:
        try:
            with open("/proc/self/status") as fh:
                status = fh.read()
        except OSError:
            status = ""
    for line in status.splitlines():
        if line.startswith("CapEff:"):
            try:
                if int(line.split()[1], 16) >> CAP_SYS_NICE & 1:
                    return True
            except (IndexError, ValueError):
                pass
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_NICE)  # the lowest nice allowed is 20 - soft
    except (AttributeError, OSError, ValueError):
        return False
    return soft == resource.RLIM_INFINITY or soft > 20


def raise_priority(nice: int) -> bool:
    """Run this process at ``nice`` (below 0) against the others of the machine, before any thread starts:
    the autogroup's nice (what ranks it against the other sessions, :func:`lower_priority`) and its own.
    Whether both took (False: not allowed, nothing changed that matters)."""
    return _renice(nice, nice)


def freeze_heap() -> None:
    """Once start-up is over, before the loop: collect once, then move every object alive to the permanent
    generation (``gc.freeze``), which no collection scans again.

    A process's heap after its imports (numpy, Zenoh, msgpack, the scenario) holds some 3 x 10^4 objects
    that live as long as it does; an automatic collection of the oldest generation walks them all, a pause
    of 4 ms hot on the 2-core VM (``docs/performance.md``, 2026-12-24), in the middle of some period. The
    loop's own garbage (a period's dicts and tuples) is still collected as before."""
    gc.collect()
    gc.freeze()



def drop_before(history: dict[int, Any], lowest: int) -> None:
    """Forget every entry of ``history`` (a step -> message dict filled in step order) whose step is below
    ``lowest``. Popping the one step that just fell out of the window, as the robots and the world did, leaves
    behind every step a real-time process skipped (a late wake runs the newest slot), so a long run's history
    grew with its skipped slots (the 30-minute soak, benchmarks/soak.py)."""
    while history:
        first = next(iter(history))
        if first >= lowest:
            return
        del history[first]

def cpu_report() -> str:
    """This process's CPU time and peak RSS, for the end of its log."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return (f"cpu user {ru.ru_utime:.2f} s, sys {ru.ru_stime:.2f} s (main thread {time.thread_time():.2f} s), "
            f"max rss {peak_rss_mib():.1f} MiB")


class _Tee:
    """A text stream that writes to two: stderr and a log file."""

    def __init__(self, first: Any, second: Any) -> None:
        self.first, self.second = first, second

    def write(self, text: str) -> int:
        self.first.write(text)
        self.second.write(text)
        return len(text)

    def flush(self) -> None:
        self.first.flush()
        self.second.flush()

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.first, name)


def tee_stderr(path: str | os.PathLike[str] | None) -> None:
    """Also write everything this process prints on stderr to ``path`` (appended; its folder created).

    For processes whose stderr is not kept (a container's): their log lands beside the run's results.
    """
    if path is None:
        return
    target = os.fspath(path)
    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
    # Appended: a container started again (a restart) keeps its earlier process's lines; each process's
    # lines start with this one, and once it knows its run, with the run's start (Node._on_control).
    log = open(target, "a", buffering=1)  # noqa: SIM115 - lives as long as the process
    log.write(f"--- pid {os.getpid()}, started {utc_time(time.time())}\n")
    sys.stderr = _Tee(sys.stderr, log)


@contextlib.contextmanager
def clean_warnings() -> Iterator[None]:
    """Every warning while a command runs as one line, ``warning: ...``, each message once.

    Not Python's ``file.py:641: TopologyWarning: ...`` and the source line: a
    scenario loaded twice (``run`` checks it, then the orchestrator loads it)
    warns once. Every ``formation`` command runs in it, and so do the robot and
    world processes ``formation run`` spawns (``python -m agents``, ``python -m world``).
    """
    shown: set[str] = set()

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        text = str(message)
        if text not in shown:
            shown.add(text)
            click.secho(f"warning: {text}", fg="yellow", err=True)

    with warnings.catch_warnings():
        warnings.simplefilter("always", TopologyWarning)  # each window's own warning, every time it is loaded
        warnings.showwarning = show
        yield


def utc_time(t: float) -> str:
    """A Unix time as ``2026-12-15T10:02:03.250Z``."""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"
