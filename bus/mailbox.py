"""Where a process's Zenoh callbacks put what they receive, and step-indexed buffers.

Floor 3 (plumbing). Callbacks do no work (``docs/zenoh.md``, head-of-line
blocking): they copy the bytes into a bounded per-source queue and, at most,
wake the main thread; decoding, validation and the maths run on the main
thread.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

__all__ = ["MAILBOX_DEPTH", "Mailbox", "Message", "StepBuffer"]

# A mailbox keeps at most this many messages per source; older ones are dropped
# (ring semantics), so a flood on one key can neither block Zenoh nor evict
# another key's messages.
MAILBOX_DEPTH = 64


@dataclass(slots=True)
class Message:
    source: str
    payload: bytes
    recv_ns: int
    attachment: bytes | None


def _arrival(m: Message) -> int:
    return m.recv_ns


class Mailbox:
    """Per-source bounded queues filled by Zenoh callbacks that do no work.

    The callback only checks the payload size (no copy when it is too big),
    copies the bytes and appends to a ``deque`` (thread-safe, no lock); decoding
    and validation happen on the process's main thread.

    Waking the main thread costs more than the rest of a lockstep step (a GIL
    hand-off each time), so :meth:`wait` takes the numbers of messages still
    needed per source and the callbacks wake the waiter only once they are all
    queued (or at once for an ``urgent`` source such as ``control``). Queues only
    grow while the waiter sleeps, so a message that lands while it arms is
    never missed; a wake-up too early is harmless, the waiter checks again.
    """

    def __init__(self, depth: int = MAILBOX_DEPTH, urgent: Iterable[str] = ("control",)) -> None:
        self.depth = depth
        self.urgent = frozenset(urgent)
        self._queues: dict[str, deque[Message]] = {}
        self._ready: Callable[[], bool] | None = None
        self._event = threading.Event()
        self.oversize: Counter[str] = Counter()

    def _queue(self, source: str) -> deque[Message]:
        return self._queues.setdefault(source, deque(maxlen=self.depth))

    def handler(self, source: str, max_bytes: int) -> Callable[[zenoh.Sample], None]:
        q = self._queue(source)
        urgent = source in self.urgent

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if len(sample.payload) > max_bytes:
                self.oversize[source] += 1
                return
            att = sample.attachment
            q.append(Message(source, sample.payload.to_bytes(), time.time_ns(),
                             att.to_bytes() if att is not None else None))
            ready = self._ready
            if urgent or (ready is not None and ready()):
                self._event.set()

        return on_sample

    def poke(self) -> None:
        """Wake the waiter now (something it may be waiting for changed elsewhere, e.g. a peer left)."""
        self._event.set()

    def drain(self) -> list[Message]:
        """Everything received so far, in arrival order."""
        out: list[Message] = []
        filled = 0
        for q in list(self._queues.values()):
            if q:
                filled += 1
                while q:
                    out.append(q.popleft())
        if filled > 1:  # one queue is in arrival order already
            out.sort(key=_arrival)
        return out

    def take_oversize(self) -> Counter[str]:
        out, self.oversize = self.oversize, Counter()
        return out

    def wait(self, timeout: float, wanted: dict[str, int] | None = None) -> bool:
        """Block until ``wanted`` messages are queued, or ``timeout`` [s] passes.

        ``wanted`` maps a source to the number of messages needed from it; None
        means any one message. Returns whether that many are queued.
        """
        if timeout <= 0 and not wanted:  # a poll (real time, each period): nothing to arm
            return any(self._queues.values())
        if wanted:
            queues = [(self._queue(src), n) for src, n in wanted.items()]

            def ready() -> bool:
                return all(len(q) >= n for q, n in queues)
        else:
            queues_all = self._queues

            def ready() -> bool:
                return any(queues_all.values())

        self._event.clear()
        self._ready = ready
        try:
            if ready():
                return True
            self._event.wait(max(timeout, 0.0))
            return ready()
        finally:
            self._ready = None


class StepBuffer:
    """Values by step, kept in a window around the owner's own step.

    A step more than ``ahead`` past the owner's is refused (a real peer is never
    that far ahead; a forged one must not push real data out), and pruning is
    relative to the owner's step, never to what arrived.
    """

    def __init__(self, ahead: int, keep: int = 2) -> None:
        self.ahead, self.keep = ahead, keep
        self.items: dict[int, Any] = {}

    def put(self, step: int, value: Any, current: int) -> bool:
        """Store ``value`` for ``step``; False (nothing stored) if it is too far ahead."""
        if step > current + self.ahead:
            return False
        self.items[step] = value
        if len(self.items) > self.ahead + self.keep + 1:
            for old in [s for s in self.items if s < current - self.keep]:
                del self.items[old]
        return True

    def __contains__(self, step: int) -> bool:
        return step in self.items

    def __getitem__(self, step: int) -> Any:
        return self.items[step]

    def __bool__(self) -> bool:
        return bool(self.items)

    def latest(self) -> Any:
        return self.items[max(self.items)]

    def latest_step(self) -> int:
        return max(self.items)
