"""The newest message of a few keys, subscribed only while someone looks (the orchestrator's thin live stream).

Floor 3 (plumbing). With local records (:mod:`bus.records`) the orchestrator
no longer hears every message of a run; what it shows live (the panel's
errors, the Foxglove live view) reads the newest payload of a key from here.
Each key is a Zenoh subscriber with a native ring of one: no Python runs per
sample, and :meth:`LatestFeed.latest` takes what the ring holds when asked.
:meth:`LatestFeed.want` declares or undeclares a key's subscriber, so the
N estimates (8 N n bytes each, N a step: the part of the traffic that grows
as N squared) reach the orchestrator only while a live view shows them.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Any

import zenoh

__all__ = ["LatestFeed"]


class LatestFeed:
    """Newest payload per key from rings of one; thread-safe (the live view's thread and the main loop)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._subs: dict[str, zenoh.Subscriber[Any]] = {}
        self._latest: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._closed = False

    def want(self, key_list: Iterable[str], on: bool) -> None:
        """Subscribe to (``on``) or drop the subscription of every key of ``key_list``; a dropped key keeps
        its newest payload."""
        with self._lock:
            if self._closed:
                return
            for key in key_list:
                sub = self._subs.get(key)
                if on and sub is None:
                    self._subs[key] = self._session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
                elif not on and sub is not None:
                    del self._subs[key]
                    try:
                        sub.undeclare()
                    except zenoh.ZError:
                        pass

    def subscribed(self, key: str) -> bool:
        return key in self._subs

    def latest(self, key: str) -> bytes | None:
        """The newest payload seen on ``key`` (the same object until a newer one comes), or None."""
        with self._lock:
            sub = self._subs.get(key)
            if sub is not None:
                try:
                    sample = sub.handler.try_recv()
                except zenoh.ZError:
                    sample = None
                if sample is not None and sample.kind == zenoh.SampleKind.PUT:
                    self._latest[key] = sample.payload.to_bytes()
            return self._latest.get(key)

    def note(self, key: str, payload: bytes) -> None:
        """A payload of ``key`` learnt otherwise (a query's answer), kept until a newer one comes."""
        with self._lock:
            self._latest[key] = payload

    def close(self) -> None:
        with self._lock:
            self._closed = True
            subs, self._subs = list(self._subs.values()), {}
        for sub in subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
