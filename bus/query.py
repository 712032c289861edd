"""Query rounds: one home for asking a key and taking its answers, blocking or not.

Floor 3 (the bus). Two forms of one query:

- :func:`ask` blocks: it yields each answer as it comes, until every queryable
  answered or the timeout ran out (a caller that has what it wants returns
  early; the rest are dropped with the query's handler);
- :class:`Round` does not: started in a loop that must never wait (the
  orchestrator's monitor), it is polled with :meth:`Round.take`, which hands
  over what came since the last poll and says when the round is over.

Either way an answer is the ``ok`` sample of a reply; an error reply is no
answer and is skipped, as every caller did. :func:`decode` reads an answer as
:func:`bus.wire.decode` does (raising :class:`bus.wire.MessageError` for a
malformed one), :func:`decoded` gives None instead.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import zenoh

from bus import wire

__all__ = ["Round", "ask", "decode", "decoded"]


def ask(session: zenoh.Session, selector: str, *, timeout: float, target: zenoh.QueryTarget | None = None,
        payload: bytes | None = None) -> Iterator[zenoh.Sample]:
    """The answers to one query of ``selector``, as they come, within ``timeout`` [s] (blocking)."""
    for reply in session.get(selector, target=target, payload=payload, timeout=timeout):
        if reply.ok is not None:
            yield reply.ok


def decode(sample: zenoh.Sample, kind: str, **kw: Any) -> dict[str, Any]:
    """An answer's message (:func:`bus.wire.decode` of its payload; raises :class:`bus.wire.MessageError`)."""
    return wire.decode(sample.payload.to_bytes(), kind=kind, **kw)


def decoded(sample: zenoh.Sample, kind: str, **kw: Any) -> dict[str, Any] | None:
    """An answer's message, or None if it is malformed."""
    try:
        return decode(sample, kind, **kw)
    except wire.MessageError:
        return None


class Round:
    """One query in flight, read without waiting.

    Its answers wait in a FIFO channel of ``depth`` (room for every answer
    expected: a full channel would hold Zenoh's network thread); the round is
    over when the channel closes (every queryable answered, or ``timeout``).

    Attributes
    ----------
    started : float
        Monotonic time the query was sent [s].
    done : bool
        The round is over: :meth:`take` has handed over its last answer.
    """

    def __init__(self, session: zenoh.Session, selector: str, *, timeout: float,
                 target: zenoh.QueryTarget | None = None, depth: int = 64) -> None:
        self._handler = session.get(selector, target=target, timeout=timeout,
                                    handler=zenoh.handlers.FifoChannel(depth))
        self.started = time.monotonic()
        self.done = False

    def take(self) -> list[zenoh.Sample]:
        """The answers that came since the last call (nothing waits); sets :attr:`done` once the round is over."""
        out: list[zenoh.Sample] = []
        if self.done:
            return out
        try:
            while (reply := self._handler.try_recv()) is not None:
                if reply.ok is not None:
                    out.append(reply.ok)
        except zenoh.ZError:  # the channel closed: every queryable answered, or the round timed out
            self.done = True
        return out
