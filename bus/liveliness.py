"""Liveliness tokens as a set that waits: the start-up handshake's eyes.

Floor 3 (plumbing). Seeing a peer's token means a direct link to it exists and
every declaration it made before the token has arrived (``docs/protocol.md``,
start-up handshake).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

import zenoh

__all__ = ["Presence", "TokenWatch"]


class TokenWatch:
    """The set of liveliness tokens currently alive under a pattern (history included)."""

    def __init__(self, session: zenoh.Session, pattern: str,
                 on_change: Callable[[], None] | None = None) -> None:
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.left: list[str] = []
        self._left_at: dict[str, float] = {}
        self.version = 0  # counts changes: a reader compares it to see whether anything happened
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(pattern, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                self._left_at.pop(key, None)
            else:
                self.alive.discard(key)
                self.left.append(key)
                self._left_at[key] = time.monotonic()
            self.version += 1
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change()  # e.g. wake a waiting main thread; it must not do more

    def __contains__(self, key: str) -> bool:
        return key in self.alive

    def gone_since(self, key: str) -> float | None:
        """When ``key`` left (``time.monotonic()``), if it was seen and is gone now; else None."""
        with self._cond:
            return self._left_at.get(key)

    def wait_for(self, keys: Iterable[str], timeout: float,
                 abort: Callable[[], bool] | None = None, progress: bool = False) -> set[str]:
        """Wait until every key is alive; returns the missing ones (empty on success).

        ``progress``: the timeout counts from the last key that came, not from the call (peers that start one
        after another on a loaded machine are all waited for; one that never comes is given up ``timeout``
        after the others)."""
        want = set(keys)
        deadline = time.monotonic() + timeout
        left = len(want) + 1
        with self._cond:
            while True:
                missing = want - self.alive
                if progress and len(missing) < left:
                    left, deadline = len(missing), time.monotonic() + timeout
                remaining = deadline - time.monotonic()
                if not missing or remaining <= 0 or (abort is not None and abort()):
                    return missing
                self._cond.wait(min(remaining, 0.2))

    def close(self) -> None:
        self._sub.undeclare()


class Presence:
    """Which of some peers' tokens are present, and since when (at which step) the others have been away.

    A peer cut off by a partition loses its token one lease after the cut and
    gets it back once a link is dialled again; :meth:`update` reports both
    changes, so a process can say in its log whom it lost and whom it has back.

    Parameters
    ----------
    watch : TokenWatch
    labels : dict
        Token key -> the peer's name in messages (``"robot 3"``).
    """

    def __init__(self, watch: TokenWatch, labels: dict[str, str]) -> None:
        self.watch, self.labels = watch, dict(labels)
        self._seen: set[str] = set()  # present at the last update
        self.away: dict[str, tuple[int, float]] = {}  # key -> (step, time.monotonic()) it went at
        self._version = -1

    def update(self, step: int) -> tuple[list[str], list[tuple[str, int, float]]]:
        """Changes since the last call: peers gone (seen before, absent now) and peers back (label, step they
        went at, seconds away). Peers never seen are neither."""
        if self.watch.version == self._version:
            return [], []
        self._version = self.watch.version
        now = time.monotonic()
        present = {k for k in self.labels if k in self.watch}
        gone = sorted(self._seen - present, key=list(self.labels).index)
        back = []
        for k in sorted(present - self._seen, key=list(self.labels).index):
            if k in self.away:
                went, at = self.away.pop(k)
                back.append((self.labels[k], went, now - at))
        for k in gone:
            self.away[k] = (step, now)
        self._seen = present
        return [self.labels[k] for k in gone], back

    def absent(self) -> dict[str, tuple[int, float]]:
        """Label -> (step it went at, seconds away) of every peer seen once and absent now."""
        now = time.monotonic()
        return {self.labels[k]: (step, now - at) for k, (step, at) in self.away.items()}

