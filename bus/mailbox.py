"""Where a process's Zenoh callbacks put what they receive, and step-indexed buffers.

Floor 3 (plumbing). Callbacks do no work (``docs/zenoh.md``, head-of-line
blocking): they copy the bytes into a bounded per-source queue and, at most,
wake the main thread; decoding, validation and the maths run on the main
thread.
"""

from __future__ import annotations

import operator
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


_arrival = operator.attrgetter("recv_ns")  # a message's arrival time (a sort key with no Python call per message)


class _Wake:
    """A wake-up flag for the one thread that waits on a mailbox, on a bare lock (held: not set).

    What :class:`threading.Event` does here, in C calls only: ``Event.set`` and ``Event.wait`` run the Python
    code of :class:`threading.Condition` on every wake-up, on both threads (the callback's and the waiter's), at
    every lockstep step of every process. :meth:`wait` consumes the flag; the mailbox clears it before it arms
    anyway. A lock may be released by any thread (``threading.Lock``).
    """

    __slots__ = ("_lock",)

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()

    def set(self) -> None:
        try:
            self._lock.release()
        except RuntimeError:  # already set
            pass

    def clear(self) -> None:
        self._lock.acquire(False)

    def wait(self, timeout: float) -> bool:
        """Until set or ``timeout`` [s] passed (>= 0); whether it was set."""
        return self._lock.acquire(True, timeout)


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
        self._event = _Wake()
        self.oversize: Counter[str] = Counter()

    def _queue(self, source: str) -> deque[Message]:
        q = self._queues.get(source)
        if q is None:  # not setdefault: that would build a deque on every call (each wait, for each source)
            q = self._queues[source] = deque(maxlen=self.depth)
        return q

    def handler(self, source: str, max_bytes: int) -> Callable[[zenoh.Sample], None]:
        q = self._queue(source)
        urgent = source in self.urgent
        put, now_ns, event = zenoh.SampleKind.PUT, time.time_ns, self._event

        def on_sample(sample: zenoh.Sample) -> None:  # on Zenoh's thread, with the GIL: as little as it can
            if sample.kind != put:
                return
            payload = sample.payload
            if len(payload) > max_bytes:
                self.oversize[source] += 1
                return
            att = sample.attachment
            q.append(Message(source, payload.to_bytes(), now_ns(), att.to_bytes() if att is not None else None))
            ready = self._ready
            if urgent or (ready is not None and ready()):
                event.set()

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

            def ready() -> bool:  # called by every callback while armed: a plain loop, no generator
                for q, n in queues:
                    if len(q) < n:
                        return False
                return True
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
    relative to the owner's step, never to what arrived. The newest step is kept
    as the values come (:meth:`latest` and :meth:`latest_step` are read every
    period, for every neighbour: no pass over the window).
    """

    __slots__ = ("ahead", "items", "keep", "newest")

    def __init__(self, ahead: int, keep: int = 2) -> None:
        self.ahead, self.keep = ahead, keep
        self.items: dict[int, Any] = {}
        self.newest: int | None = None  # the largest step held (None: empty)

    def put(self, step: int, value: Any, current: int) -> bool:
        """Store ``value`` for ``step``; False (nothing stored) if it is too far ahead."""
        if step > current + self.ahead:
            return False
        items = self.items
        items[step] = value
        newest = self.newest
        if newest is None or step > newest:
            self.newest = newest = step
        if len(items) > self.ahead + self.keep + 1:
            low = current - self.keep
            for old in [s for s in items if s < low]:
                del items[old]
            if newest < low:  # the newest went with the old ones: the window is empty
                self.newest = max(items) if items else None
        return True

    def __contains__(self, step: int) -> bool:
        return step in self.items

    def __getitem__(self, step: int) -> Any:
        return self.items[step]

    def __bool__(self) -> bool:
        return bool(self.items)

    def latest(self) -> Any:
        newest = self.newest
        if newest is None:
            raise ValueError("latest() of an empty StepBuffer")
        return self.items[newest]

    def latest_step(self) -> int:
        newest = self.newest
        if newest is None:
            raise ValueError("latest_step() of an empty StepBuffer")
        return newest
