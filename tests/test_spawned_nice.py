"""The nice a spawned real-time robot runs at (agents.node.spawned_robot_nice): issue 30 §2."""

from __future__ import annotations

from agents.node import (
    FITTING_ROBOT_NICE,
    FITTING_SHARE,
    MAX_ROBOT_NICE,
    ROBOT_CPU_A_PERIOD_S,
    robot_nice,
    spawned_robot_nice,
)


def test_robots_that_fit_the_machine_are_niced_no_more_than_the_fitting_nice() -> None:
    """At N = 60 on 2 cores at 20 Hz the robots want 1.2 of the 2 cores: robot_nice's 9 cost them 63 % of their
    periods (docs/performance.md, issue 30 §2), FITTING_ROBOT_NICE 0.1 %."""
    assert robot_nice(60, 2) == 9
    assert spawned_robot_nice(60, 2, 0.05) == FITTING_ROBOT_NICE
    for n in range(1, 65):
        assert spawned_robot_nice(n, 2, 0.05) == min(robot_nice(n, 2), FITTING_ROBOT_NICE)


def test_robots_that_want_most_of_the_machine_leave_the_world_its_guarantee() -> None:
    """Past FITTING_SHARE of the cores (N = 65 on 2 cores at 20 Hz) robot_nice again: at N = 80 nice 3 let the
    world fall 31-40 ticks behind under other load."""
    assert 64 * ROBOT_CPU_A_PERIOD_S < FITTING_SHARE * 2 * 0.05 <= 65 * ROBOT_CPU_A_PERIOD_S
    for n in range(65, 100):
        assert spawned_robot_nice(n, 2, 0.05) == robot_nice(n, 2) > FITTING_ROBOT_NICE


def test_few_robots_keep_the_machines_own_priority() -> None:
    assert [spawned_robot_nice(n, 2, 0.05) for n in (1, 5, 10, 20)] == [0, 0, 0, 0]


def test_robots_that_want_more_than_the_machine_has_keep_the_worlds_guarantee() -> None:
    """Then every robot is runnable at once, robot_nice's assumption: the world keeps its share."""
    for n in (100, 120, 200):
        assert n * ROBOT_CPU_A_PERIOD_S >= FITTING_SHARE * 2 * 0.05
        assert spawned_robot_nice(n, 2, 0.05) == robot_nice(n, 2)
    assert spawned_robot_nice(200, 2, 0.05) == MAX_ROBOT_NICE
    # a shorter period: the robots want the machine sooner
    assert spawned_robot_nice(60, 2, 0.02) == robot_nice(60, 2)
    # more cores: they fit longer
    assert spawned_robot_nice(100, 8, 0.05) == min(robot_nice(100, 8), FITTING_ROBOT_NICE)
    assert spawned_robot_nice(50, None, 0.05) == spawned_robot_nice(50, 1, 0.05)


def test_the_nice_never_falls_as_n_grows() -> None:
    niced = [spawned_robot_nice(n, 2, 0.05) for n in range(1, 201)]
    assert niced == sorted(niced)


def test_with_the_world_above_them_every_robot_keeps_nice_0() -> None:
    """Where the world runs at world.node.WORLD_NICE (the machine lets its processes raise their priority), no
    robot need give way to it, at any N."""
    assert all(spawned_robot_nice(n, cores, dt, world_above=True) == 0
               for n in (1, 5, 60, 65, 90, 120, 200) for cores in (1, 2, 8, None) for dt in (0.02, 0.05))
    assert spawned_robot_nice(90, 2, 0.05, world_above=False) == robot_nice(90, 2) > 0


def test_who_may_raise_its_priority_is_read_from_its_capabilities(monkeypatch) -> None:
    """CAP_SYS_NICE in the effective set (root outside a container), else RLIMIT_NICE above 20."""
    import resource

    from bus.process import CAP_SYS_NICE, may_raise_priority

    monkeypatch.setattr(resource, "getrlimit", lambda which: (0, 0))
    with_cap = f"Name:\tpython\nCapEff:\t{1 << CAP_SYS_NICE | 0x3:016x}\n"
    without = f"Name:\tpython\nCapEff:\t{((1 << 41) - 1) & ~(1 << CAP_SYS_NICE):016x}\n"  # root in a container
    assert may_raise_priority(with_cap) and not may_raise_priority(without)
    assert not may_raise_priority("") and not may_raise_priority("CapEff:\tzz\n")
    monkeypatch.setattr(resource, "getrlimit", lambda which: (30, 30))  # nice down to -10 allowed
    assert may_raise_priority(without)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (20, 20))  # down to 0 only
    assert not may_raise_priority(without)
