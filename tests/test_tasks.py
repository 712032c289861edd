"""Tasks (3)-(6), the closed-form J2^+ (34)-(37) and the control law (17)-(20) against dense matrices."""

from __future__ import annotations

import numpy as np
import pytest

from agents.controller import Desired, Gains, centralized_input, control_input, input_estimates
from agents.tasks import (
    ShapeError,
    j2_dense,
    j2_pinv_apply,
    j2_pinv_dense,
    j2_pinv_row,
    sigma1,
    sigma2,
)

SIZES = [(n_agents, dim) for n_agents in range(2, 21) for dim in (2, 3)]


def j1_dense(n_agents: int, dim: int) -> np.ndarray:
    return np.kron(np.ones((1, n_agents)), np.eye(dim)) / n_agents


def j1_pinv_dense(n_agents: int, dim: int) -> np.ndarray:
    return np.kron(np.ones((n_agents, 1)), np.eye(dim))


@pytest.mark.parametrize(("n_agents", "dim"), SIZES)
def test_j2_pinv_closed_form_equals_numpy_pinv(n_agents: int, dim: int) -> None:
    ref = np.linalg.pinv(j2_dense(n_agents, dim))
    np.testing.assert_allclose(j2_pinv_dense(n_agents, dim), ref, atol=1e-12)

    rng = np.random.default_rng(n_agents * 10 + dim)
    v = rng.normal(size=(n_agents - 1, dim))
    want = (ref @ v.ravel()).reshape(n_agents, dim)
    np.testing.assert_allclose(j2_pinv_apply(v), want, atol=1e-12)
    for i in range(n_agents):
        np.testing.assert_allclose(j2_pinv_row(v, i), want[i], atol=1e-12)


@pytest.mark.parametrize(("n_agents", "dim"), SIZES)
def test_identities_9_and_j2_pinv(n_agents: int, dim: int) -> None:
    j1, j1p = j1_dense(n_agents, dim), j1_pinv_dense(n_agents, dim)
    j2, j2p = j2_dense(n_agents, dim), j2_pinv_dense(n_agents, dim)
    np.testing.assert_allclose(np.linalg.pinv(j1), j1p, atol=1e-12)
    # (9): the tasks do not interfere
    np.testing.assert_allclose(j1 @ j2p, 0.0, atol=1e-12)
    np.testing.assert_allclose(j2 @ j1p, 0.0, atol=1e-12)
    # sum_i J2^+_i = 0 (row blocks)
    np.testing.assert_allclose(j2p.reshape(n_agents, dim, -1).sum(axis=0), 0.0, atol=1e-12)
    # J2^+ J2 removes the mean; J2 J2^+ = I (J2 has full row rank)
    mean_removal = np.eye(n_agents * dim) - np.kron(np.ones((n_agents, n_agents)), np.eye(dim)) / n_agents
    np.testing.assert_allclose(j2p @ j2, mean_removal, atol=1e-12)
    np.testing.assert_allclose(j2 @ j2p, np.eye((n_agents - 1) * dim), atol=1e-12)


@pytest.mark.parametrize(("n_agents", "dim"), [(2, 2), (5, 2), (7, 3)])
def test_sigma_tasks_equal_dense_j1_j2(n_agents: int, dim: int) -> None:
    x = np.random.default_rng(3).normal(size=(n_agents, dim))
    np.testing.assert_allclose(sigma1(x), j1_dense(n_agents, dim) @ x.ravel(), atol=1e-13)
    np.testing.assert_allclose(sigma2(x).ravel(), j2_dense(n_agents, dim) @ x.ravel(), atol=1e-13)


def test_j2_pinv_of_formation_gives_mean_removed_offsets() -> None:
    rng = np.random.default_rng(4)
    p = rng.normal(size=(6, 2))
    p -= p.mean(axis=0)
    np.testing.assert_allclose(j2_pinv_apply(sigma2(p)), p, atol=1e-12)
    y = rng.normal(size=(6, 2))
    np.testing.assert_allclose(j2_pinv_apply(sigma2(p) - sigma2(y)), p - (y - y.mean(axis=0)), atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_batch_shapes(dim: int) -> None:
    n_agents = 5
    rng = np.random.default_rng(5)
    x = rng.normal(size=(3, 4, n_agents, dim))
    assert sigma1(x).shape == (3, 4, dim)
    assert sigma2(x).shape == (3, 4, n_agents - 1, dim)
    v = rng.normal(size=(3, 4, n_agents - 1, dim))
    out = j2_pinv_apply(v)
    assert out.shape == (3, 4, n_agents, dim)
    for a in range(3):
        for b in range(4):
            np.testing.assert_allclose(sigma1(x)[a, b], sigma1(x[a, b]), atol=1e-13)
            np.testing.assert_allclose(sigma2(x)[a, b], sigma2(x[a, b]), atol=1e-13)
            np.testing.assert_allclose(out[a, b], j2_pinv_apply(v[a, b]), atol=1e-13)
    for i in range(n_agents):
        row = j2_pinv_row(v, i)
        assert row.shape == (3, 4, dim)
        np.testing.assert_allclose(row, out[..., i, :], atol=1e-12)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((1, 2)), np.zeros((3, 0))])
def test_shape_errors(bad: np.ndarray) -> None:
    with pytest.raises(ShapeError):
        sigma1(bad)
    with pytest.raises(ShapeError):
        sigma2(bad)


def test_j2_pinv_apply_rejects_bad_shape() -> None:
    with pytest.raises(ShapeError):
        j2_pinv_apply(np.zeros(4))
    with pytest.raises(ShapeError):
        j2_pinv_apply(np.zeros((0, 2)))


def _random_desired(rng: np.random.Generator, n_agents: int, dim: int) -> Desired:
    return Desired(rng.normal(size=dim), rng.normal(size=dim),
                   rng.normal(size=(n_agents - 1, dim)), rng.normal(size=(n_agents - 1, dim)))


@pytest.mark.parametrize(("n_agents", "dim"), [(2, 2), (5, 2), (6, 3)])
def test_control_law_equals_dense_formula(n_agents: int, dim: int) -> None:
    """(17)-(20) and (7)-(8) evaluated with dense J1^+, J2^+ from numpy."""
    rng = np.random.default_rng(6)
    gains = Gains(ko=0.7, k1c=0.4, k2c=1.3)
    des = _random_desired(rng, n_agents, dim)
    z = rng.normal(size=(n_agents, dim))
    j1, j2 = j1_dense(n_agents, dim), j2_dense(n_agents, dim)
    u = (np.linalg.pinv(j1) @ (des.sigma1_dot + gains.k1c * (des.sigma1 - j1 @ z.ravel()))
         + np.linalg.pinv(j2) @ (des.sigma2_dot.ravel() + gains.k2c * (des.sigma2.ravel() - j2 @ z.ravel())))
    u = u.reshape(n_agents, dim)
    np.testing.assert_allclose(input_estimates(z, des, gains), u, atol=1e-12)
    np.testing.assert_allclose(centralized_input(z, des, gains), u, atol=1e-12)
    for i in range(n_agents):
        np.testing.assert_allclose(control_input(z, i, des, gains), u[i], atol=1e-12)


def test_input_estimates_batch_over_robots() -> None:
    rng = np.random.default_rng(7)
    gains = Gains(1.0, 0.5, 0.5)
    des = _random_desired(rng, 4, 2)
    zs = rng.normal(size=(4, 4, 2))
    batch = input_estimates(zs, des, gains)
    for i in range(4):
        np.testing.assert_allclose(batch[i], input_estimates(zs[i], des, gains), atol=1e-13)


@pytest.mark.parametrize("bad", [dict(ko=0.0), dict(k1c=-1.0), dict(k2c=float("nan")), dict(ko=float("inf"))])
def test_gains_must_be_positive_and_finite(bad: dict[str, float]) -> None:
    values = dict(ko=1.0, k1c=1.0, k2c=1.0) | bad
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        Gains(**values)


def test_positions_of_tasks_have_those_tasks() -> None:
    """sigma1 and sigma2 of the positions built from (s1, s2) give back s1 and s2 (any batch shape, n = 1..3)."""
    from agents.tasks import positions_of_tasks, sigma1, sigma2

    rng = np.random.default_rng(7)
    for n_agents, dim in ((2, 1), (5, 2), (7, 3)):
        s1, s2 = rng.normal(size=(4, dim)), rng.normal(size=(4, n_agents - 1, dim))
        x = positions_of_tasks(s1, s2)
        assert x.shape == (4, n_agents, dim)
        for k in range(4):
            np.testing.assert_allclose(sigma1(x[k]), s1[k], atol=1e-12)
            np.testing.assert_allclose(sigma2(x[k]).reshape(n_agents - 1, dim), s2[k], atol=1e-12)
