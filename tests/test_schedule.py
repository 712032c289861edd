"""Link schedules (switches, drop windows, seeded loss) and the counter-based random numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from topology import crng
from topology.generators import complete, line, ring, star
from topology.graph import GraphError
from topology.schedule import LinkFault, LinkState, Schedule, Switch, first_step


def test_graph_in_force_is_last_with_at_le_t() -> None:
    g0, g1, g2 = ring(5), line(5), star(5)
    sched = Schedule(g0, (Switch(7.0, g2), Switch(3.0, g1)))  # given out of order
    assert [at for at, _ in sched.graphs()] == [0.0, 3.0, 7.0]
    for t, want in [(-1.0, g0), (0.0, g0), (2.999, g0), (3.0, g1), (6.99, g1), (7.0, g2), (100.0, g2)]:
        assert sched.graph_at(t) == want, t
        assert sched.state_at(t).graph == want, t


def test_drop_window_half_open_and_both_directions() -> None:
    sched = Schedule(ring(4), faults=(LinkFault((2, 1), 2.0, 5.0, "drop"),))
    for t, dropped in [(1.999, False), (2.0, True), (4.999, True), (5.0, False), (9.0, False)]:
        st = sched.state_at(t)
        a = st.adjacency(step=0, seed=0)
        assert st.delivered(1, 2, 0, 0) is (not dropped), t
        assert st.delivered(2, 1, 0, 0) is (not dropped), t
        assert a[0, 1] == a[1, 0] == (0.0 if dropped else 1.0), t
        assert st.delivered(2, 3, 0, 0) and a[2, 1] == 1.0  # other links untouched
    assert LinkFault((1, 2), 2.0, 5.0, "drop").active(2.0)
    assert not LinkFault((1, 2), 2.0, 5.0, "drop").active(5.0)


def _loss_state(p: float, link: tuple[int, int] = (1, 2)) -> LinkState:
    return Schedule(ring(4), faults=(LinkFault(link, 0.0, 1e9, "loss", p),)).state_at(1.0)


def test_loss_is_deterministic() -> None:
    st = _loss_state(0.5)
    first = [st.delivered(1, 2, k, 7) for k in range(500)]
    again = [st.delivered(1, 2, k, 7) for k in range(500)]
    assert first == again
    assert [_loss_state(0.5).delivered(1, 2, k, 7) for k in range(500)] == first
    other_seed = [st.delivered(1, 2, k, 8) for k in range(500)]
    assert other_seed != first
    reverse = [st.delivered(2, 1, k, 7) for k in range(500)]
    assert reverse != first  # each direction draws its own loss
    for k in range(0, 500, 50):
        np.testing.assert_array_equal(st.adjacency(k, 7), st.adjacency(k, 7))


@pytest.mark.parametrize("p", [0.1, 0.3, 0.75])
def test_loss_rate_is_p(p: float) -> None:
    st = _loss_state(p, (3, 2))
    steps = 10_000
    lost = sum(not st.delivered(2, 3, k, 11) for k in range(steps))
    tol = 5 * math.sqrt(p * (1 - p) / steps)  # 5 binomial sigmas
    assert abs(lost / steps - p) < tol
    # vectorized draw agrees
    vec = crng.message_lost(11, 2, 3, np.arange(steps), p)
    assert int(vec.sum()) == lost


def test_loss_extremes() -> None:
    assert all(_loss_state(0.0).delivered(1, 2, k, 0) for k in range(200))
    assert not any(_loss_state(1.0).delivered(1, 2, k, 0) for k in range(200))


def test_two_loss_faults_on_one_link_combine() -> None:
    sched = Schedule(ring(4), faults=(LinkFault((1, 2), 0.0, 10.0, "loss", 0.5),
                                      LinkFault((2, 1), 0.0, 10.0, "loss", 0.5)))
    assert sched.state_at(1.0).loss_p(1, 2) == pytest.approx(0.75)
    assert sched.state_at(1.0).loss_p(2, 3) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 42])
def test_delivered_agrees_with_adjacency(seed: int) -> None:
    sched = Schedule(
        complete(5),
        faults=(LinkFault((1, 2), 0.0, 10.0, "drop"), LinkFault((3, 1), 0.0, 10.0, "loss", 0.4),
                LinkFault((4, 5), 0.0, 10.0, "loss", 0.7), LinkFault((5, 4), 0.0, 10.0, "loss", 0.2),
                LinkFault((2, 3), 0.0, 10.0, "loss", 0.5)),
    )
    st = sched.state_at(5.0)
    g = st.graph
    for step in range(100):
        a = st.adjacency(step, seed)
        for i in range(1, 6):
            for j in range(1, 6):
                want = j in g.neighbours(i) and st.delivered(j, i, step, seed)
                assert a[i - 1, j - 1] == float(want), (step, i, j)


def test_delivered_agrees_with_adjacency_on_a_sparse_graph() -> None:
    # a loss fault on a link that is not in the graph must not create a link
    st = Schedule(line(4), faults=(LinkFault((1, 3), 0.0, 5.0, "loss", 0.5),
                                   LinkFault((1, 2), 0.0, 5.0, "loss", 0.5))).state_at(0.0)
    for step in range(50):
        a = st.adjacency(step, 3)
        assert a[0, 2] == a[2, 0] == 0.0
        assert a[0, 1] == float(st.delivered(2, 1, step, 3))
        assert a[1, 0] == float(st.delivered(1, 2, step, 3))
    assert st.senders(2) == (1, 3)


def test_epochs_change_exactly_at_change_times() -> None:
    sched = Schedule(
        ring(5),
        switches=(Switch(4.0, line(5)), Switch(10.0, star(5))),
        faults=(LinkFault((1, 2), 2.0, 6.0, "drop"), LinkFault((3, 4), 6.0, 8.5, "loss", 0.2)),
    )
    times = sched.change_times
    assert times == (0.0, 2.0, 4.0, 6.0, 8.5, 10.0)
    for epoch, c in enumerate(times):
        assert sched.state_at(c).epoch == epoch
        if epoch > 0:
            assert sched.state_at(math.nextafter(c, -math.inf)).epoch == epoch - 1
        mid = c + 0.5 * ((times[epoch + 1] if epoch + 1 < len(times) else c + 2.0) - c)
        assert sched.state_at(mid).epoch == epoch
    assert sched.state_at(-3.0).epoch == 0
    assert sched.state_at(5.0).dropped == frozenset({(1, 2)})
    assert sched.state_at(5.0).graph == line(5)
    assert sched.state_at(7.0).loss == (((3, 4), 0.2),)
    assert sched.state_at(7.0).dropped == frozenset()
    assert sched.state_at(9.0).loss == ()
    assert Schedule.static(ring(5)).change_times == (0.0,)


def test_schedule_validation() -> None:
    with pytest.raises(GraphError, match="names robot 6, which does not exist"):
        Schedule(ring(5), faults=(LinkFault((1, 6), 0.0, 1.0, "drop"),))
    with pytest.raises(GraphError, match="4 robots, not 5"):
        Schedule(ring(5), switches=(Switch(1.0, ring(4)),))
    with pytest.raises(ValueError, match="end"):
        LinkFault((1, 2), 3.0, 3.0, "drop")
    with pytest.raises(ValueError, match="p must be in"):
        LinkFault((1, 2), 0.0, 3.0, "loss", 1.5)
    with pytest.raises(ValueError, match="kind"):
        LinkFault((1, 2), 0.0, 3.0, "jam")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ crng
def test_uniform_moments() -> None:
    u = crng.uniform(5, 9, np.arange(200_000))
    assert u.shape == (200_000,)
    assert u.min() >= 0.0 and u.max() < 1.0
    n = u.size
    assert abs(u.mean() - 0.5) < 5 * math.sqrt(1 / 12 / n)
    assert abs(u.var() - 1 / 12) < 5 * math.sqrt(1 / 180 / n)  # var of (U - 1/2)^2 is 1/180


def test_uniform_is_a_pure_function_of_keys() -> None:
    a = crng.uniform(1, 2, np.arange(10), 3)
    np.testing.assert_array_equal(a, crng.uniform(1, 2, np.arange(10), 3))
    assert float(crng.uniform(1, 2, 4, 3)) == a[4]
    assert not np.array_equal(a, crng.uniform(1, 2, np.arange(10), 4))
    assert not np.array_equal(crng.uniform(1, 2), crng.uniform(2, 1))


def test_normal_moments() -> None:
    z = crng.normal(3, np.arange(200_000))
    n = z.size
    assert abs(z.mean()) < 5 / math.sqrt(n)
    assert abs(z.std() - 1.0) < 5 * math.sqrt(0.5 / n)
    assert np.all(np.isfinite(z))
    assert abs(np.mean(np.abs(z) < 1.0) - 0.6827) < 0.01


def test_position_noise_deterministic_and_scaled() -> None:
    robots = np.arange(1, 6)
    a = crng.position_noise(4, robots, 17, 3, 0.02)
    assert a.shape == (5, 3)
    np.testing.assert_array_equal(a, crng.position_noise(4, robots, 17, 3, 0.02))
    np.testing.assert_array_equal(crng.position_noise(4, 2, 17, 3, 0.02), a[1])
    np.testing.assert_allclose(crng.position_noise(4, robots, 17, 3, 0.04), 2 * a, rtol=1e-15)
    assert not np.array_equal(a, crng.position_noise(4, robots, 18, 3, 0.02))
    assert not np.array_equal(a, crng.position_noise(5, robots, 17, 3, 0.02))
    assert len({tuple(row) for row in a}) == 5  # robots draw independently
    many = crng.position_noise(4, 1, np.arange(50_000)[:, None], 2, 0.1)  # type: ignore[arg-type]
    assert abs(many.std() - 0.1) < 0.002


def test_measured_positions_drawn_in_blocks_equal_one_step_draws() -> None:
    """The world's block of noise is, element for element, what one step's draw gives (across block edges)."""
    from world.sensing import NOISE_BLOCK_STEPS, measured_positions

    rng = np.random.default_rng(0)
    for n_agents, dim in ((1, 2), (5, 2), (7, 3)):
        x = rng.normal(size=(n_agents, dim))
        for k in (0, 1, NOISE_BLOCK_STEPS - 1, NOISE_BLOCK_STEPS, 5 * NOISE_BLOCK_STEPS + 3, 0):
            got = measured_positions(x, k, seed=9, std=0.03)
            np.testing.assert_array_equal(got, x + crng.position_noise(9, np.arange(1, n_agents + 1), k, dim, 0.03))
    x = rng.normal(size=(4, 2))
    assert measured_positions(x, 3, seed=9, std=0.0) is x


def test_first_step_is_the_first_t_k_at_or_after_t() -> None:
    """What a crash's restart, a fault's start and a joiner use: the naive scan over t_k = k dt, exactly."""
    from topology.schedule import first_step

    for dt in (0.05, 0.1, 0.033, 1.0):
        for t in (0.0, -1.0, dt, 3 * dt, 25.0, 25.0 + 1e-12, 7.3, 0.15, 59.95, 1e-300):
            naive = next(k for k in range(10**5) if k * dt >= t)
            assert first_step(t, dt) == naive, (t, dt)


@settings(max_examples=300, deadline=None)
@given(k=st.integers(0, 10**6), dt=st.sampled_from([0.05, 0.01, 0.1, 0.02, 0.001, 1 / 3, 0.07, 0.25]))
def test_grid_times_are_short_and_act_at_the_same_step(k: int, dt: float) -> None:
    from topology.schedule import grid_time

    t = k * dt
    short = grid_time(t, dt)
    assert first_step(short, dt) == k == first_step(t, dt)
    assert len(repr(short)) <= max(len(repr(t)), 17)


def test_grid_times_as_people_read_them() -> None:
    from topology.schedule import grid_time

    assert repr(528 * 0.05) == "26.400000000000002" and repr(grid_time(528 * 0.05, 0.05)) == "26.4"
    assert repr(grid_time(981 * 0.05, 0.05)) == "49.05" and grid_time(math.inf, 0.05) == math.inf
