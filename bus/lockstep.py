"""The lockstep wait: how a process holds at a step until what the step needs has come (floor 3, plumbing).

A robot (``agents.node``: its neighbours' estimates, its pose, its proximity
reading) and the world (``world.node``: every robot's command) wait the same
way, once, here: check what has come, say once in the log what is lacking
past the step timeout (:meth:`bus.node.Node.holding`), ask the senders'
queryables for what is missing after :data:`QUERY_AFTER_S` and then every
``requery_s`` (a subscription that came up late, a joiner, a partition longer
than the lease that lost what was in flight), and otherwise wait for the mail
that is wanted. Only the schedule leaves a sender out: when a new one comes
(a crash, also one the supervisor records for a robot that died) the caller
re-reads who is down. The wait lasts however long it takes.

It may import the standard library and the node base (as a type only).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from bus.node import Node

__all__ = ["QUERY_AFTER_S", "hold_step"]

#: Lockstep: ask the senders' queryables for what a step still lacks after this long [s].
QUERY_AFTER_S: Final = 0.25


def hold_step(node: Node, k: int, *, ready: Callable[[], bool], lacking: Callable[[], str],
              ask: Callable[[], None], wanted: Callable[[], dict[str, int]], requery_s: float,
              rescheduled: Callable[[], None], version: int) -> None:
    """Return once ``ready()`` says step ``k`` has what it needs.

    Parameters
    ----------
    node : bus.node.Node
        The waiting process (its log, its mail and its schedule version).
    k : int
        The step.
    ready : callable
        True when the step has what it needs; called on every pass.
    lacking : callable
        What the step still lacks, for the hold's log line (called only when the log says it).
    ask : callable
        Asks the senders' queryables for what is missing.
    wanted : callable
        The mail to wait for (:meth:`bus.node.Node.wait_mail`'s ``wanted``).
    requery_s : float
        After the first query at :data:`QUERY_AFTER_S`, ask again this often [s].
    rescheduled : callable
        Called when the node's schedule version differs from ``version`` (a new schedule may take a sender
        out), before the next check.
    version : int
        The schedule version the caller's view was computed from (-1: call ``rescheduled`` first).
    """
    start = time.monotonic()
    next_query = start + QUERY_AFTER_S
    # No process_mail() first: the wait below returns at once when the
    # messages are already queued, and one decoding pass per step is
    # cheaper than two.
    while True:
        if node.schedule_version != version:
            version = node.schedule_version
            rescheduled()
        if ready():
            node.resumed(k, time.monotonic() - start)
            return
        now = time.monotonic()
        node.holding(k, now - start, lacking)
        if now >= next_query:
            ask()
            next_query = time.monotonic() + requery_s
            continue
        node.wait_mail(max(next_query - now, 0.001), wanted())
