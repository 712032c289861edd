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

__all__ = ["TokenWatch"]


class TokenWatch:
    """The set of liveliness tokens currently alive under a pattern (history included)."""

    def __init__(self, session: zenoh.Session, pattern: str,
                 on_change: Callable[[], None] | None = None) -> None:
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.left: list[str] = []
        self._left_at: dict[str, float] = {}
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
                 abort: Callable[[], bool] | None = None) -> set[str]:
        """Wait until every key is alive; returns the missing ones (empty on success)."""
        want = set(keys)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = want - self.alive
                remaining = deadline - time.monotonic()
                if not missing or remaining <= 0 or (abort is not None and abort()):
                    return missing
                self._cond.wait(min(remaining, 0.2))

    def close(self) -> None:
        self._sub.undeclare()
