"""Standard communication graphs. Robot ids are 1-based.

Floor 1 (pure).
"""

from __future__ import annotations

import numpy as np

from topology.graph import Graph, GraphError


def _check(n_agents: int, minimum: int = 2) -> None:
    if n_agents < minimum:
        raise GraphError(f"need n_agents >= {minimum}; got {n_agents}")


def ring(n_agents: int, directed: bool = False) -> Graph:
    """1-2-...-N-1. Directed: i sends to i+1 (balanced and strongly connected)."""
    _check(n_agents, 3 if not directed else 2)
    return Graph.from_edges(n_agents, [(i, i % n_agents + 1) for i in range(1, n_agents + 1)],
                            directed)


def line(n_agents: int) -> Graph:
    """1-2-...-N, undirected."""
    _check(n_agents)
    return Graph.from_edges(n_agents, [(i, i + 1) for i in range(1, n_agents)])


def star(n_agents: int, center: int = 1) -> Graph:
    """Every robot linked to ``center``, undirected."""
    _check(n_agents)
    return Graph.from_edges(n_agents, [(center, j) for j in range(1, n_agents + 1) if j != center])


def complete(n_agents: int) -> Graph:
    _check(n_agents)
    return Graph.from_edges(
        n_agents, [(i, j) for i in range(1, n_agents + 1) for j in range(i + 1, n_agents + 1)]
    )


def random_connected(n_agents: int, p: float, seed: int) -> Graph:
    """A random spanning tree (seeded) plus each other edge with probability ``p``; undirected."""
    _check(n_agents)
    if not 0.0 <= p <= 1.0:
        raise GraphError(f"edge probability p must be in [0, 1]; got {p}")
    rng = np.random.default_rng(seed)
    order = rng.permutation(n_agents) + 1
    edges = [(int(order[k]), int(order[rng.integers(0, k)])) for k in range(1, n_agents)]
    iu, ju = np.triu_indices(n_agents, 1)
    extra = rng.random(iu.size) < p
    edges += [(int(a) + 1, int(b) + 1) for a, b in zip(iu[extra], ju[extra], strict=True)]
    return Graph.from_edges(n_agents, edges)
