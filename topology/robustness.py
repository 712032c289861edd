r"""r-robustness of a graph, and whether it stays connected without any F robots (floor 1, pure).

What the resilient observer and the blocklist need of the graph (``docs/resilience.md``):

- The W-MSR consensus (LeBlanc, Zhang, Koutsoukos, Sundaram, "Resilient
  asymptotic consensus in robust networks", IEEE JSAC 31(4), 2013) reaches
  agreement among the honest robots despite at most F liars in every
  neighbourhood when the graph is (2F+1)-robust.
- The blocklist leaves the blocklisted robots' estimates out; the honest team
  still agrees if the graph without any F robots is connected.

**Definition.** A nonempty set S of robots is *r-reachable* if some robot in S
receives from at least r robots outside S. The graph is *r-robust* if, for
every pair of nonempty disjoint sets S1, S2, at least one of them is
r-reachable. :func:`robustness` is the largest such r.

**How it is computed, exactly.** With ``reach(S)`` the largest number of
in-neighbours outside S of a robot of S, the graph's robustness is

.. math::
    r(G) = \min_{S_1 \cap S_2 = \emptyset} \max(\mathrm{reach}(S_1), \mathrm{reach}(S_2))
         = \min_{S_1} \max\big(\mathrm{reach}(S_1),\; g(V \setminus S_1)\big),
    \qquad g(T) = \min_{\emptyset \ne S_2 \subseteq T} \mathrm{reach}(S_2)

and g over all 2^N sets is one sum-over-subsets pass (a minimum instead of a
sum), so the whole is O(N 2^N) instead of the 3^N pairs: about 1 M operations
(a few milliseconds in numpy) at N = 16. Beyond :data:`MAX_EXACT` robots it
is not computed.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from topology.graph import Graph

#: The largest team whose robustness :func:`robustness` computes (2^N sets).
MAX_EXACT = 16

#: The most subsets of F robots :func:`connected_without_any` tries.
MAX_REMOVALS = 200_000


def _popcount(v: np.ndarray) -> np.ndarray:
    """Set bits of every entry (uint32 masks of at most 16 robots)."""
    v = v - ((v >> 1) & 0x55555555)
    v = (v & 0x33333333) + ((v >> 2) & 0x33333333)
    v = (v + (v >> 4)) & 0x0F0F0F0F
    out: np.ndarray = ((v * 0x01010101) & 0xFFFFFFFF) >> 24
    return out


def reach_table(graph: Graph) -> np.ndarray:
    """``reach[S]`` for every set S (bit i-1 for robot i): the largest number of in-neighbours outside S
    of a robot of S; 0 for the empty set. Shape (2^N,)."""
    n = graph.n_agents
    a = graph.adjacency()  # a_ij = 1: robot i receives from robot j
    sets = np.arange(1 << n, dtype=np.uint32)
    full = np.uint32((1 << n) - 1)
    outside = full & ~sets
    reach = np.zeros(1 << n, dtype=np.int64)
    for i in range(n):
        inbound = np.uint32(sum(1 << j for j in np.flatnonzero(a[i]).tolist()))
        count = _popcount(inbound & outside).astype(np.int64)
        member = (sets >> np.uint32(i)) & np.uint32(1)
        np.maximum(reach, np.where(member == 1, count, 0), out=reach)
    return reach


def robustness(graph: Graph) -> int:
    """The largest r for which ``graph`` is r-robust (module docstring); 0 for a graph that is not
    connected (two parts reach nothing outside them), and for one robot (no pair of sets).

    Raises
    ------
    ValueError
        For more than :data:`MAX_EXACT` robots.
    """
    n = graph.n_agents
    if n > MAX_EXACT:
        raise ValueError(f"r-robustness is computed exactly for at most {MAX_EXACT} robots; got {n}")
    if n < 2:
        return 0
    reach = reach_table(graph)
    big = np.iinfo(np.int64).max
    g = reach.copy()
    g[0] = big  # S2 must be nonempty
    for b in range(n):  # g[T] = min over nonempty subsets of T (sum over subsets, with min)
        view = g.reshape(-1, 2, 1 << b)
        np.minimum(view[:, 1, :], view[:, 0, :], out=view[:, 1, :])
    full = (1 << n) - 1
    s1 = np.arange(1, full, dtype=np.int64)  # nonempty, with a nonempty complement
    return int(np.maximum(reach[s1], g[full ^ s1]).min())


def is_robust(graph: Graph, r: int) -> bool:
    """Whether ``graph`` is r-robust (every graph is 0-robust)."""
    return robustness(graph) >= r


def connected_without_any(graph: Graph, f: int) -> tuple[bool, tuple[int, ...] | None]:
    """Whether the graph stays connected (directed: strongly connected) with any ``f`` robots taken out,
    and the first set (1-based ids, lexicographic) that breaks it (None when none does).

    Taking out fewer than f robots is covered: a graph that some k < f removals disconnect is
    disconnected by adding any other robots to them, unless nothing but one robot is left (connected).

    Raises
    ------
    ValueError
        When there are more than :data:`MAX_REMOVALS` sets of ``f`` robots to try.
    """
    n = graph.n_agents
    if f < 0:
        raise ValueError(f"f must be >= 0; got {f}")
    if f == 0:
        ok = graph.is_strongly_connected() if graph.directed else graph.is_connected()
        return ok, None if ok else ()
    if n - f <= 1:
        return True, None
    if math.comb(n, f) > MAX_REMOVALS:
        raise ValueError(f"{math.comb(n, f)} sets of {f} robots among {n} are too many to try")
    robots = range(1, n + 1)
    for out in itertools.combinations(robots, f):
        rest = [i for i in robots if i not in out]
        sub = graph.induced(rest)
        if not (sub.is_strongly_connected() if graph.directed else sub.is_connected()):
            return False, out
    return True, None
