"""Graphs: adjacency convention, the paper's conditions, lambda_m against the N^2 n matrix, bound (33)."""

from __future__ import annotations

import numpy as np
import pytest

from topology import generators
from topology.graph import Graph, GraphError, ko_bound, satisfies_bound


def big_matrix(graph: Graph, dim: int) -> np.ndarray:
    r"""Dense :math:`L \otimes I_{Nn} + \Pi^\star`, indexed (estimating robot i, estimated robot j, coordinate)."""
    n = graph.n_agents
    big = np.kron(graph.laplacian(), np.eye(n * dim))
    pi_star = np.zeros((n, n, dim))
    pi_star[np.arange(n), np.arange(n), :] = 1.0  # Pi_i keeps block i of robot i's estimate
    return big + np.diag(pi_star.ravel())


NAMED = [
    *[("ring", n) for n in (3, 4, 5, 7)],
    *[("line", n) for n in (2, 3, 5, 7)],
    *[("star", n) for n in (2, 4, 6)],
    *[("complete", n) for n in (2, 3, 5, 6)],
]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("kind", "n_agents"), NAMED)
def test_lambda_m_named_graphs(kind: str, n_agents: int, dim: int) -> None:
    g = getattr(generators, kind)(n_agents)
    want = float(np.linalg.eigvalsh(big_matrix(g, dim))[0])
    assert g.lambda_m() == pytest.approx(want, abs=1e-10)
    assert want > 0  # positive definite for connected undirected graphs
    assert g.slowest_decay_rate(0.7) == pytest.approx(0.7 * want, abs=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", range(6))
def test_lambda_m_random_connected(seed: int, dim: int) -> None:
    rng = np.random.default_rng(seed)
    g = generators.random_connected(int(rng.integers(3, 8)), float(rng.uniform(0.0, 0.6)), seed)
    assert g.is_connected()
    want = float(np.linalg.eigvalsh(big_matrix(g, dim))[0])
    assert g.lambda_m() == pytest.approx(want, abs=1e-10)


def test_lambda_m_and_decay_directed_ring() -> None:
    g = generators.ring(5, directed=True)
    big = big_matrix(g, 2)
    # lambda_m uses the symmetric part (Lyapunov argument); the decay rate the real spectrum
    assert g.lambda_m() == pytest.approx(float(np.linalg.eigvalsh(0.5 * (big + big.T))[0]), abs=1e-10)
    assert g.slowest_decay_rate(0.6) == pytest.approx(0.6 * float(np.linalg.eigvals(big).real.min()), abs=1e-10)
    assert g.lambda_m() > 0


def test_ko_bound_by_hand() -> None:
    # kc = 1: (2*5*1 + 1/(4*0.5) + 5*1/(2*0.5)) / 0.5 = (10 + 0.5 + 5) / 0.5
    assert ko_bound(0.5, 5, 0.5, 0.5) == pytest.approx(31.0, rel=1e-14)
    # kc = 1: (2*4 + 1/0.8 + 4/1.6) / 0.25 = 11.75 / 0.25
    assert ko_bound(0.25, 4, 0.2, 0.8) == pytest.approx(47.0, rel=1e-14)
    # kc = 3: (2*3*3 + 9/4 + 3*9/4) / 2 = (18 + 2.25 + 6.75) / 2
    assert ko_bound(2.0, 3, 1.0, 2.0) == pytest.approx(13.5, rel=1e-14)
    assert ko_bound(0.0, 3, 1.0, 1.0) == float("inf")


def test_satisfies_bound_is_strict() -> None:
    bound = ko_bound(0.5, 5, 0.5, 0.5)
    assert satisfies_bound(bound + 1e-9, 0.5, 5, 0.5, 0.5)
    assert not satisfies_bound(bound, 0.5, 5, 0.5, 0.5)
    assert not satisfies_bound(30.0, 0.5, 5, 0.5, 0.5)
    assert not satisfies_bound(1e9, 0.0, 5, 0.5, 0.5)


def test_paper_gains_do_not_meet_the_conservative_bound() -> None:
    g = generators.ring(5)
    lam = g.lambda_m()
    assert ko_bound(lam, 5, 0.5, 0.5) > 0.6
    assert not satisfies_bound(0.6, lam, 5, 0.5, 0.5)


def test_directed_ring_is_balanced_and_strongly_connected() -> None:
    g = generators.ring(4, directed=True)
    assert g.directed and g.is_balanced() and g.is_strongly_connected() and g.is_connected()
    assert g.violations() == []


def test_directed_line_is_neither_strongly_connected_nor_balanced() -> None:
    g = Graph.from_edges(4, [(1, 2), (2, 3), (3, 4)], directed=True)
    assert g.is_connected()  # weakly
    assert not g.is_strongly_connected()
    assert not g.is_balanced()
    assert g.violations() == ["not strongly connected", "not balanced"]


def test_directed_strongly_connected_but_unbalanced() -> None:
    g = Graph.from_edges(3, [(1, 2), (2, 3), (3, 1), (1, 3)], directed=True)
    assert g.is_strongly_connected()
    assert not g.is_balanced()
    assert g.violations() == ["not balanced"]


def test_disconnected_undirected_graph() -> None:
    g = Graph.from_edges(4, [(1, 2), (3, 4)])
    assert not g.is_connected()
    assert g.violations() == ["not connected"]
    assert g.lambda_m() == pytest.approx(float(np.linalg.eigvalsh(big_matrix(g, 2))[0]), abs=1e-10)
    assert g.lambda_m() < 1e-12  # the pair not holding robot j never corrects its estimate of j


@pytest.mark.parametrize("kind", ["ring", "line", "star", "complete"])
def test_named_undirected_graphs_are_connected(kind: str) -> None:
    g = getattr(generators, kind)(5)
    assert not g.directed and g.is_connected() and g.is_balanced() and g.violations() == []


def test_adjacency_convention_directed() -> None:
    # directed edge [a, b]: b receives from a, so a_ba = 1
    g = Graph.from_edges(3, [(1, 2), (3, 2)], directed=True)
    a = g.adjacency()
    want = np.zeros((3, 3))
    want[1, 0] = want[1, 2] = 1.0
    np.testing.assert_array_equal(a, want)
    assert g.neighbours(2) == (1, 3)
    assert g.neighbours(1) == ()
    np.testing.assert_array_equal(g.laplacian(), np.diag(a.sum(axis=1)) - a)
    assert g.links() == ((1, 2), (3, 2))


def test_adjacency_convention_undirected() -> None:
    g = Graph.from_edges(3, [(2, 1), (1, 2), (2, 3)])
    assert g.edges == ((1, 2), (2, 3))  # normalized, duplicates removed
    np.testing.assert_array_equal(g.adjacency(), [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    assert g.links() == ((1, 2), (2, 1), (2, 3), (3, 2))
    np.testing.assert_allclose(g.laplacian().sum(axis=1), 0.0)


def test_adjacency_is_a_copy() -> None:
    g = generators.ring(3)
    g.adjacency()[0, 1] = 5.0
    assert g.adjacency()[0, 1] == 1.0


def test_from_adjacency_convention() -> None:
    a = np.zeros((3, 3))
    a[2, 0] = 1.0  # robot 3 receives from robot 1
    g = Graph.from_adjacency(a)
    assert g.directed
    assert g.edges == ((1, 3),)
    assert g.neighbours(3) == (1,)


@pytest.mark.parametrize("seed", range(5))
def test_from_adjacency_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = (rng.random((5, 5)) < 0.4).astype(float)
    np.fill_diagonal(a, 0.0)
    g = Graph.from_adjacency(a)
    np.testing.assert_array_equal(g.adjacency(), a)
    assert Graph.from_edges(5, g.edges, g.directed) == g
    u = generators.random_connected(6, 0.3, seed)
    back = Graph.from_adjacency(u.adjacency())
    assert not back.directed
    np.testing.assert_array_equal(back.adjacency(), u.adjacency())
    assert set(back.edges) == set(u.edges)


def test_from_adjacency_directed_symmetric_matrix() -> None:
    g = Graph.from_adjacency(generators.ring(4).adjacency(), directed=True)
    assert g.directed and len(g.edges) == 8
    np.testing.assert_array_equal(g.adjacency(), generators.ring(4).adjacency())


@pytest.mark.parametrize("edge", [(1, 4), (0, 2), (-1, 2), (2, 9)])
def test_edge_naming_missing_robot(edge: tuple[int, int]) -> None:
    bad = next(v for v in edge if not 1 <= v <= 3)
    with pytest.raises(GraphError, match=f"names robot {bad}, which does not exist"):
        Graph.from_edges(3, [(1, 2), edge])


@pytest.mark.parametrize("edge", [(1, 2.5), (1.0, 2), ("1", 2), (True, 2)])
def test_edge_ids_must_be_integers(edge: tuple[object, object]) -> None:
    with pytest.raises(GraphError, match="robot ids must be integers"):
        Graph.from_edges(3, [edge])  # type: ignore[list-item]
    assert Graph.from_edges(3, [(np.int64(1), np.int64(3))]).edges == ((1, 3),)


@pytest.mark.parametrize("directed", [False, True])
def test_self_loop(directed: bool) -> None:
    with pytest.raises(GraphError, match="self loop"):
        Graph.from_edges(3, [(1, 2), (2, 2)], directed)


def test_malformed_edges_and_matrices() -> None:
    with pytest.raises(GraphError, match="exactly two"):
        Graph.from_edges(3, [(1, 2, 3)])
    with pytest.raises(GraphError, match="n_agents"):
        Graph.from_edges(0, [])
    with pytest.raises(GraphError, match="square"):
        Graph.from_adjacency(np.zeros((2, 3)))
    with pytest.raises(GraphError, match="self loop"):
        Graph.from_adjacency(np.eye(3))
    with pytest.raises(GraphError, match="0 or 1"):
        Graph.from_adjacency(2 * (1 - np.eye(3)))
    with pytest.raises(GraphError, match="not symmetric"):
        Graph.from_adjacency([[0, 1], [0, 0]], directed=False)


@pytest.mark.parametrize("seed", range(20))
def test_random_connected_is_connected_and_seeded(seed: int) -> None:
    n = 3 + seed % 6
    g = generators.random_connected(n, 0.2, seed)
    assert g.is_connected() and not g.directed and g.n_agents == n
    assert generators.random_connected(n, 0.2, seed) == g


def test_random_connected_extremes() -> None:
    tree = generators.random_connected(8, 0.0, 3)
    assert len(tree.edges) == 7 and tree.is_connected()
    full = generators.random_connected(6, 1.0, 3)
    np.testing.assert_array_equal(full.adjacency(), generators.complete(6).adjacency())
    with pytest.raises(GraphError, match="probability"):
        generators.random_connected(4, 1.5, 0)


def test_generator_shapes() -> None:
    assert generators.ring(5).edges == ((1, 2), (2, 3), (3, 4), (4, 5), (1, 5))
    assert generators.line(4).edges == ((1, 2), (2, 3), (3, 4))
    assert generators.star(4, center=2).neighbours(2) == (1, 3, 4)
    assert len(generators.complete(5).edges) == 10
    with pytest.raises(GraphError):
        generators.ring(2)
    with pytest.raises(GraphError):
        generators.line(1)


@pytest.mark.parametrize("edges", [[[1, 2], [2, 3]], [[1, 2], [2, 3], [3, 1]], [[2, 3], [3, 4], [4, 2]]])
def test_a_disconnected_graph_has_exactly_zero_rate_not_float_noise(edges: list[list[int]]) -> None:
    # LAPACK gives -6.7e-17 or 2e-17 here: `check` printed "slowest decay rate ... -1.33227e-16 1/s"
    g = Graph.from_edges(5, edges, False)
    assert g.lambda_m() == 0.0 and g.slowest_decay_rate(0.6) == 0.0
    assert ko_bound(g.lambda_m(), 5, 0.5, 0.5) == float("inf")
    assert Graph.from_edges(5, edges, True).slowest_decay_rate(0.6) == 0.0  # robots 4 and 5 (or 1, 5) hear nobody
