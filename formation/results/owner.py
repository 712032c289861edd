"""Who owns a run or sim directory: a lock its writer holds for as long as it writes.

Floor 5 (the application), :mod:`formation.results`. Every command that writes into a run or sim directory
takes ``DIR/.lock`` first (:func:`hold`): ``formation run``'s orchestrator from before it clears the directory
to after its last file (the results, ``foxglove.mcap``), ``formation sim`` while it writes, ``formation plot``,
``merge`` and ``export`` while they rebuild or write. The lock is an ``flock`` on that file, which names its
holder (pid, host, command, start time); the kernel releases it when its holder ends in any way, a SIGKILL
included, so a stale ``.lock`` file blocks nobody (and a holder that ends well removes the file).

A second writer is refused with one line naming the holder (:class:`DirBusy`). ``formation plot DIR`` on a
live run writes nothing into ``DIR``: it copies what the run has written so far (its run.json, its scenario
and the records its processes append to) to a place of its own and draws the figures there
(:func:`formation.results.peek.snapshot`).

Not the orchestrator's pid in ``run.json``: a pid is reused once its process is gone, and a run in a
container has a pid of its container's namespace, while an ``flock`` on the bind-mounted directory is seen
from the host as from the container.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["LOCK_NAME", "DirBusy", "OutDirError", "describe", "hold", "holder"]

#: The lock file of a run or sim directory (in ``formation.results.rundir.KNOWN_OUTPUTS``).
LOCK_NAME = ".lock"
#: How long a lock held with no holder's line in it yet (its holder is writing it) is waited for [s].
_NAMELESS_WAIT_S = 1.0

#: The directories this process holds, by resolved path: the lock and how many :func:`hold` blocks are open.
_HELD: dict[str, list[int]] = {}


class OutDirError(ValueError):
    """The output directory cannot be used (it holds files this project did not write, is a file, or is live).

    Defined here, below :mod:`formation.results.rundir` (which names it too), so that :class:`DirBusy` is one."""


class DirBusy(OutDirError):
    """The directory is owned by a live writer (another process holds its lock); ``holder`` says who."""

    def __init__(self, out: Path, holder: dict[str, Any], command: str | None = None) -> None:
        self.out = out
        self.holder = holder
        if command in ("run", "sim", None):
            then = "give another --out directory, or wait for it to end"
        else:
            then = f"run `formation {command}` again once it has ended"
        super().__init__(f"{out} is live: {describe(holder)} is writing it; {then}")

    @property
    def pid(self) -> int | None:
        pid = self.holder.get("pid")
        return pid if isinstance(pid, int) else None


def describe(info: dict[str, Any]) -> str:
    """``formation run (pid 4242 on host, since 2026-12-24T10:00:00+00:00)``, from a lock file's line."""
    command = info.get("command")
    what = f"`formation {command}`" if isinstance(command, str) else "a formation command"
    where = f" on {info['host']}" if isinstance(info.get("host"), str) else ""
    since = f", since {info['started']}" if isinstance(info.get("started"), str) else ""
    return f"{what} (pid {info.get('pid', '?')}{where}{since})"


def _key(out: Path) -> str:
    return str(Path(out).resolve())


def _read_line(fd: int) -> dict[str, Any] | None:
    try:
        doc = json.loads(os.pread(fd, 4096, 0).decode())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("pid"), int) else None


def holder(out: Path) -> dict[str, Any] | None:
    """Who holds ``out``'s lock, when it is another process (its pid, host, command, start time); None when
    nobody does, or this process does."""
    if _key(out) in _HELD:
        return None
    try:
        fd = os.open(Path(out) / LOCK_NAME, os.O_RDONLY | os.O_CLOEXEC)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError:
        return None  # unreadable: no writer of this project made it (prepare_out_dir says what is wrong)
    try:
        deadline = time.monotonic() + _NAMELESS_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                line = _read_line(fd)
                if line is not None or time.monotonic() > deadline:
                    return line or {}
                time.sleep(0.02)  # its holder has just taken it and writes its line now
                continue
            fcntl.flock(fd, fcntl.LOCK_UN)
            return None
    finally:
        os.close(fd)


def _acquire(out: Path, command: str) -> int:
    path = out / LOCK_NAME
    deadline = time.monotonic() + _NAMELESS_WAIT_S
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            line = _read_line(fd)
            os.close(fd)
            if line is None and time.monotonic() < deadline:
                time.sleep(0.02)  # its holder writes its line now (or a reader looks for a moment)
                continue
            raise DirBusy(out, line or {}, command) from None
        except BaseException:
            os.close(fd)
            raise
        # The file locked must still be the one at the path: a holder that ends removes it while it holds it.
        try:
            here, locked = os.stat(path), os.fstat(fd)
            same = (here.st_dev, here.st_ino) == (locked.st_dev, locked.st_ino)
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        line = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "argv": sys.argv}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(line) + "\n").encode(), 0)
        return fd


def _release(out: Path, fd: int) -> None:
    with contextlib.suppress(FileNotFoundError):
        (out / LOCK_NAME).unlink()  # while it is held: nobody can have taken this file's lock meanwhile
    os.close(fd)


@contextlib.contextmanager
def hold(out: Path, command: str) -> Iterator[None]:
    """Hold ``out``'s lock for the block (``command``: what writes, ``run``, ``sim``, ``plot``, ...), creating
    ``out``; again in the same process: the lock already held.

    Raises
    ------
    DirBusy
        If another process holds it (nothing is written then).
    OutDirError
        If ``out`` is a file or cannot be created.
    """
    out = Path(out)
    key = _key(out)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{out} is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = _acquire(out, command)
    except OSError as exc:
        raise OutDirError(f"{out}: cannot use it as the output directory: {exc.strerror or exc}") from exc
    _HELD[key] = [fd, 1]
    try:
        yield
    finally:
        _HELD[key][1] -= 1
        if _HELD[key][1] == 0:
            del _HELD[key]
            _release(out, fd)
