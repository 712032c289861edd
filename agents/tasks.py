r"""Task functions of the paper and the closed-form pseudoinverse :math:`J_2^\dagger`.

Floor 1 (pure): numpy in, numpy out.

Every function works on positions laid out as an array of shape ``(..., N, n)``
(robot-major, the stacked vector :math:`x \in \mathbb{R}^{Nn}` reshaped), so the
same code serves one robot's estimate ``(N, n)`` and the reference simulator's
whole estimate array ``(N, N, n)``. Nothing here ever forms :math:`J_1`,
:math:`J_2`, :math:`J_2^\dagger` or any :math:`Nn \times Nn` matrix; the dense
forms exist only for tests and benchmarks (:func:`j2_dense`, :func:`j2_pinv_dense`).
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class ShapeError(ValueError):
    """An array argument has the wrong shape for the paper's stacked layout."""


def _positions(x: ArrayLike, name: str = "x") -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2] < 2 or arr.shape[-1] < 1:
        raise ShapeError(f"{name} must have shape (..., N, n) with N >= 2, n >= 1; got {arr.shape}")
    return arr


def sigma1(x: ArrayLike) -> FloatArray:
    r"""Centroid task (3): :math:`\sigma_1(x) = \frac1N \sum_i x_i = J_1 x`.

    Parameters
    ----------
    x : array_like, shape (..., N, n)
        Stacked positions [m].

    Returns
    -------
    ndarray, shape (..., n)
    """
    x = _positions(x)
    n_agents = x.shape[-2]
    # A product with ones: numpy's axis=-2 reduction with a short last axis is
    # an order of magnitude slower, einsum a few times slower.
    m: FloatArray = (ones(n_agents) @ x) / n_agents
    return m


@functools.lru_cache(maxsize=64)
def mean_weights(n: int) -> FloatArray:
    """A shared read-only vector of n values 1/n: ``mean_weights(N) @ x`` is sigma1 (3)."""
    out = np.full(n, 1.0 / n)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def ones(n: int) -> FloatArray:
    """A shared read-only vector of n ones (sums over robots as one BLAS product)."""
    out = np.ones(n)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def row_tiling(n: int, dim: int) -> FloatArray:
    r"""A shared read-only (dim, n dim) matrix :math:`1_n^T \otimes I_{dim}`.

    ``(v @ row_tiling(n, dim)).reshape(n, dim)`` repeats the vector v on every
    one of n rows, also for a stack of vectors (shape (..., dim)). One BLAS
    product does it several times faster than a broadcast ``x + v[..., None, :]``,
    whose inner loop is only ``dim`` long.
    """
    out: FloatArray = np.kron(np.ones((1, n)), np.eye(dim)).astype(np.float64, copy=False)
    out.setflags(write=False)
    return out


def sigma2(x: ArrayLike) -> FloatArray:
    r"""Formation task (5): :math:`\sigma_2(x) = [x_2 - x_1; \dots; x_N - x_{N-1}] = J_2 x`.

    Parameters
    ----------
    x : array_like, shape (..., N, n)

    Returns
    -------
    ndarray, shape (..., N-1, n)
    """
    return np.diff(_positions(x), axis=-2)


def j2_pinv_apply(v: ArrayLike) -> FloatArray:
    r"""Apply :math:`J_2^\dagger` (34)-(37) to ``v`` in :math:`O(Nn)`.

    :math:`J_2^\dagger v` is the minimum-norm solution ``z`` of :math:`J_2 z = v`:
    the cumulative sum :math:`y_1 = 0,\ y_i = \sum_{k<i} v_k` solves it, and
    removing its mean makes it the minimum-norm one. Row block ``i`` of the
    result equals :math:`\sum_k c_{ik} v_k` with the paper's coefficients
    :math:`c_{ik} = k/N` (k < i), :math:`-(N-k)/N` (k >= i).

    Parameters
    ----------
    v : array_like, shape (..., N-1, n)

    Returns
    -------
    ndarray, shape (..., N, n)
    """
    v = np.asarray(v, dtype=np.float64)
    if v.ndim < 2 or v.shape[-2] < 1:
        raise ShapeError(f"v must have shape (..., N-1, n) with N >= 2; got {v.shape}")
    y: FloatArray = np.empty(v.shape[:-2] + (v.shape[-2] + 1, v.shape[-1]))
    y[..., 0, :] = 0.0
    np.cumsum(v, axis=-2, out=y[..., 1:, :])
    mean: FloatArray = ones(y.shape[-2]) @ y / y.shape[-2]
    y -= mean[..., None, :]
    return y


def positions_of_tasks(s1: ArrayLike, s2: ArrayLike) -> FloatArray:
    r"""The positions whose tasks are ``s1`` and ``s2``: :math:`1 \otimes \sigma_1 + J_2^\dagger \sigma_2`.

    Mean ``s1``, consecutive differences ``s2``: for the desired tasks, every
    robot's desired place. ``s1`` (..., n), ``s2`` (..., N-1, n) -> (..., N, n).
    """
    return np.asarray(s1, dtype=np.float64)[..., None, :] + j2_pinv_apply(s2)


def j2_pinv_row(v: ArrayLike, i: int) -> FloatArray:
    r"""Row block ``i`` (0-based) of :math:`J_2^\dagger v`, i.e. :math:`J^\dagger_{2,i+1} v` (35)-(37)."""
    v = np.asarray(v, dtype=np.float64)
    n_agents = v.shape[-2] + 1
    k = np.arange(1, n_agents, dtype=np.float64)
    c = np.where(k < i + 1, k / n_agents, -(n_agents - k) / n_agents)
    return np.tensordot(c, v, axes=([0], [-2]))


def j2_dense(n_agents: int, dim: int) -> FloatArray:
    """Dense :math:`J_2` (6), shape ((N-1) n, N n). For tests and benchmarks only."""
    d = np.zeros((n_agents - 1, n_agents))
    idx = np.arange(n_agents - 1)
    d[idx, idx] = -1.0
    d[idx, idx + 1] = 1.0
    return np.kron(d, np.eye(dim)).astype(np.float64, copy=False)


def j2_pinv_dense(n_agents: int, dim: int) -> FloatArray:
    """Dense :math:`J_2^\\dagger` from the closed form (35)-(37). For tests and benchmarks only."""
    i = np.arange(1, n_agents + 1)[:, None]
    k = np.arange(1, n_agents)[None, :]
    c = np.where(k < i, k / n_agents, -(n_agents - k) / n_agents)
    return np.kron(c, np.eye(dim)).astype(np.float64, copy=False)
