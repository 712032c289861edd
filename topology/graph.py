r"""Communication graphs, their Laplacian, the paper's conditions and the gain bound (33).

Floor 1 (pure): numpy in, numpy out.

Robots are 1-based wherever a user sees them (edges, ids); arrays are 0-based.
Edge ``[a, b]``: undirected, a and b exchange estimates; directed, information
flows from a to b (b receives from a), so :math:`a_{ba} = 1`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray


class GraphError(ValueError):
    """A graph is ill-formed: unknown robot, self loop, wrong matrix shape."""


@dataclass(frozen=True)
class Graph:
    """A communication graph over robots ``1..n_agents``.

    Attributes
    ----------
    n_agents : int
    directed : bool
    edges : tuple of (int, int)
        1-based, as given (undirected edges normalized to ``a < b``, duplicates removed).
    """

    n_agents: int
    directed: bool
    edges: tuple[tuple[int, int], ...]

    @classmethod
    def from_edges(
        cls, n_agents: int, edges: Iterable[Sequence[int]], directed: bool = False
    ) -> Graph:
        if n_agents < 1:
            raise GraphError(f"a graph needs n_agents >= 1; got {n_agents}")
        seen: list[tuple[int, int]] = []
        for e in edges:
            if len(e) != 2:
                raise GraphError(f"edge {list(e)} must have exactly two robot ids")
            # int() would read 2.7 as robot 2 and "3" as robot 3; a typo must fail loudly
            if any(isinstance(v, bool) or not isinstance(v, int | np.integer) for v in e):
                raise GraphError(f"edge {list(e)}: robot ids must be integers")
            a, b = (int(v) for v in e)
            for v in (a, b):
                if not 1 <= v <= n_agents:
                    raise GraphError(f"edge [{a}, {b}] names robot {v}, which does not exist "
                                     f"(robots are 1..{n_agents})")
            if a == b:
                raise GraphError(f"edge [{a}, {b}] is a self loop")
            key = (a, b) if directed else (min(a, b), max(a, b))
            if key not in seen:
                seen.append(key)
        return cls(n_agents, directed, tuple(seen))

    @classmethod
    def from_adjacency(cls, adjacency: ArrayLike, directed: bool | None = None) -> Graph:
        """From ``A`` with ``a_ij = 1`` iff robot i receives from robot j (paper's convention)."""
        a = np.asarray(adjacency)
        if a.ndim != 2 or a.shape[0] != a.shape[1]:
            raise GraphError(f"adjacency must be square; got shape {a.shape}")
        if np.any(np.diag(a) != 0):
            raise GraphError("adjacency has a non-zero diagonal (self loop)")
        if not np.all((a == 0) | (a == 1)):
            raise GraphError("adjacency entries must be 0 or 1")
        symmetric = bool(np.array_equal(a, a.T))
        if directed is None:
            directed = not symmetric
        if not directed and not symmetric:
            raise GraphError("adjacency is not symmetric but directed=False")
        recv, send = np.nonzero(a)
        edges = [(int(j) + 1, int(i) + 1) for i, j in zip(recv, send, strict=True)]
        return cls.from_edges(a.shape[0], edges, directed)

    def without(self, links: Iterable[Sequence[int]]) -> Graph:
        """The same graph with the given links removed, both directions (a link fault acts on both).

        ``links`` are ``[a, b]`` pairs in any order; pairs that are not edges are ignored.
        """
        cut = {(min(int(a), int(b)), max(int(a), int(b))) for a, b in links}
        if not cut:
            return self
        kept = [e for e in self.edges if (min(e), max(e)) not in cut]
        return Graph(self.n_agents, self.directed, tuple(kept))

    def induced(self, keep: Sequence[int]) -> Graph:
        """The subgraph on robots ``keep`` (1-based ids), relabelled 1..len(keep) in that order."""
        index = {int(v): k + 1 for k, v in enumerate(keep)}
        edges = [(index[a], index[b]) for a, b in self.edges if a in index and b in index]
        return Graph.from_edges(len(index), edges, self.directed)

    def adjacency(self) -> NDArray[np.float64]:
        """``A`` (N, N): ``a_ij = 1`` iff robot i receives from robot j (a fresh copy)."""
        return self._adjacency.copy()

    @cached_property
    def _adjacency(self) -> NDArray[np.float64]:
        a = np.zeros((self.n_agents, self.n_agents))
        for s, r in self.edges:
            a[r - 1, s - 1] = 1.0
            if not self.directed:
                a[s - 1, r - 1] = 1.0
        return a

    def laplacian(self) -> NDArray[np.float64]:
        """``L = diag(A 1) - A`` (in-degree Laplacian)."""
        a = self.adjacency()
        lap: NDArray[np.float64] = np.diag(a.sum(axis=1)) - a
        return lap

    def neighbours(self, robot: int) -> tuple[int, ...]:
        """1-based ids robot ``robot`` receives from, sorted."""
        row = self._adjacency[robot - 1]
        return tuple(int(j) + 1 for j in np.nonzero(row)[0])

    def links(self) -> tuple[tuple[int, int], ...]:
        """Every directed (sender, receiver) pair that carries messages, 1-based."""
        out = list(self.edges)
        if not self.directed:
            out += [(b, a) for a, b in self.edges]
        return tuple(sorted(out))

    # -- the paper's conditions (section II, Remark 6.1) --------------------------
    def _reach(self, a: NDArray[np.float64], start: int) -> set[int]:
        seen, stack = {start}, [start]
        while stack:
            v = stack.pop()
            for w in np.nonzero(a[:, v])[0]:  # v -> w: w receives from v
                if int(w) not in seen:
                    seen.add(int(w))
                    stack.append(int(w))
        return seen

    def is_connected(self) -> bool:
        """Undirected connectivity (for a directed graph: weak connectivity)."""
        a = self.adjacency()
        return len(self._reach(np.maximum(a, a.T), 0)) == self.n_agents

    def is_strongly_connected(self) -> bool:
        a = self.adjacency()
        return (len(self._reach(a, 0)) == self.n_agents
                and len(self._reach(a.T, 0)) == self.n_agents)

    def is_balanced(self) -> bool:
        """In-degree equals out-degree at every node."""
        a = self.adjacency()
        return bool(np.array_equal(a.sum(axis=0), a.sum(axis=1)))

    def violations(self) -> list[str]:
        """Which of the paper's conditions fail (empty when the scheme is guaranteed)."""
        if not self.directed:
            return [] if self.is_connected() else ["not connected"]
        out = []
        if not self.is_strongly_connected():
            out.append("not strongly connected")
        if not self.is_balanced():
            out.append("not balanced")
        return out

    def lambda_m(self) -> float:
        r""":math:`\lambda_m`, the smallest eigenvalue of :math:`L \otimes I_{Nn} + \Pi^\star`.

        The big matrix splits by which robot's block is estimated: its spectrum
        is the union over j of the spectra of :math:`L + e_j e_j^T` (each n
        times). For a directed graph the symmetric part is used, which is what
        the Lyapunov argument needs; for a balanced graph it is the Laplacian of
        the mirrored graph halved. Only N x N matrices are built.
        """
        lap = self.laplacian()
        sym = 0.5 * (lap + lap.T)
        best = np.inf
        for j in range(self.n_agents):
            m = sym.copy()
            m[j, j] += 1.0
            best = min(best, float(np.linalg.eigvalsh(m)[0]))
        return _exact_zero(best, lap)

    def slowest_decay_rate(self, ko: float) -> float:
        r"""Smallest decay rate of the linear estimation-error dynamics :math:`-k_o(L\otimes I + \Pi^\star)`.

        The real part of the slowest eigenvalue, :math:`k_o \min_j \min \mathrm{Re}\,
        \lambda(L + e_j e_j^T)` [1/s] (equal to :math:`k_o \lambda_m` for undirected graphs).
        """
        lap = self.laplacian()
        best = np.inf
        for j in range(self.n_agents):
            m = lap.copy()
            m[j, j] += 1.0
            best = min(best, float(np.linalg.eigvals(m).real.min()))
        return ko * _exact_zero(best, lap)


#: Eigenvalues this close to 0, relative to the matrix's size, are 0: a disconnected graph's
#: smallest one comes out of LAPACK as -6.7e-17 or 2e-17, which would read as a (tiny) rate.
EIGENVALUE_ZERO_TOL = 1e-12


def _exact_zero(value: float, lap: np.ndarray) -> float:
    scale = max(1.0, float(np.abs(lap).sum(axis=1).max()) + 1.0)  # bounds every eigenvalue of L + e_j e_j^T
    return 0.0 if abs(value) <= EIGENVALUE_ZERO_TOL * scale else value


def ko_bound(lambda_m: float, n_agents: int, k1c: float, k2c: float) -> float:
    r"""Right-hand side of the sufficient condition (33).

    .. math::
        k_o > \frac{1}{\lambda_m}\Big(2 N k_c + \frac{k_c^2}{4 k_{1,c}} + \frac{N k_c^2}{2 k_{2,c}}\Big),
        \quad k_c = k_{1,c} + k_{2,c}
    """
    kc = k1c + k2c
    if lambda_m <= 0:
        return float("inf")
    return (2 * n_agents * kc + kc**2 / (4 * k1c) + n_agents * kc**2 / (2 * k2c)) / lambda_m


def satisfies_bound(ko: float, lambda_m: float, n_agents: int, k1c: float, k2c: float) -> bool:
    """Whether ``ko`` meets (33) (sufficient, not necessary)."""
    return ko > ko_bound(lambda_m, n_agents, k1c, k2c)
