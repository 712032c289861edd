"""bus.overload: missed periods over a sliding window, and the run's ``overloaded`` verdict."""

from __future__ import annotations

import random

import pytest

from bus.overload import SHARE, WINDOW_S, MissedPeriods, overload_entry, overload_line


def test_a_loop_that_keeps_every_period_is_never_over() -> None:
    m = MissedPeriods(0.05)
    assert m.size == round(WINDOW_S / 0.05) == 40
    assert all(m.add(0) is None for _ in range(500))
    assert (m.periods, m.missed, m.worst, m.episodes, m.over) == (500, 0, 0.0, 0, False)


def test_more_than_5_percent_of_a_window_is_over_once_and_under_after_a_clean_window() -> None:
    m = MissedPeriods(0.05)
    for _ in range(40):
        assert m.add(0) is None
    assert m.add(2, 0) is None  # 2 of 40 = 5 %: not past it
    assert m.window_share == pytest.approx(2 / 40)
    assert m.add(1, 0) == "over"  # 3 of 40
    assert m.add(5, 0) is None  # said once per episode
    said = [m.add(0) for _ in range(40)]
    assert said.count("under") == 1 and said[-1] == "under" and m.window_share == 0.0
    assert (m.episodes, m.missed, m.periods) == (1, 8, 88)
    assert m.worst == pytest.approx(8 / 40)
    assert m.doc() == {"periods": 88, "missed": 8, "window_share": 0.0, "worst": 0.2}


def test_nothing_is_judged_before_a_full_window() -> None:
    m = MissedPeriods(0.05)
    assert m.add(10, 0) is None and not m.over  # 10 periods skipped at once, fewer than a window
    assert m.add(0, 30) == "over"  # the window is full now: 10 of 40


def test_a_skip_longer_than_the_window_fills_it_and_counts_every_period() -> None:
    m = MissedPeriods(0.05)
    assert m.add(1000, 0) == "over"
    assert m.missed == m.periods == 1000 and m.window_share == 1.0


def test_every_pass_agrees_with_a_plain_sliding_window() -> None:
    """The kept-period short path of add() changes nothing: share, worst and what it says, pass by pass, against
    a window recomputed from the whole history each time."""
    rng = random.Random(7)
    m = MissedPeriods(0.05)
    history: list[int] = []
    worst, over = 0.0, False
    for _ in range(3000):
        missed, kept = rng.choice([(0, 1)] * 12 + [(1, 0), (2, 0), (1, 1), (0, 2), (50, 1)])
        history += [1] * missed + [0] * kept
        said = m.add(missed, kept)
        window = history[-m.size:]
        expected = None
        if len(window) == m.size:
            share = sum(window) / m.size
            worst = max(worst, share)
            if not over and share > SHARE:
                over, expected = True, "over"
            elif over and share == 0:
                over, expected = False, "under"
        assert said == expected
        assert m.window_share == pytest.approx(sum(window) / len(window))
        assert m.worst == pytest.approx(worst) and m.periods == len(history)


def test_the_verdict_names_the_worst_process_and_is_none_for_a_clean_run() -> None:
    clean = {"periods": 100, "missed": 1, "window_share": 0.0, "worst": 0.025}
    assert overload_entry({"world": clean, "robot 1": clean}) is None
    assert overload_entry({}) is None
    bad = {"periods": 100, "missed": 30, "window_share": 0.1, "worst": 0.6}
    lesser = {"periods": 100, "missed": 9, "window_share": 0.0, "worst": 0.1}
    got = overload_entry({"robot 10": lesser, "robot 2": bad, "world": clean})
    assert got == {"missed_share": 0.1333, "worst": {"process": "robot 2", "missed_share": 0.3, "window_share": 0.6},
                   "processes": ["robot 2", "robot 10"]}
    assert SHARE == 0.05


def test_the_log_line_says_who_what_share_and_the_load() -> None:
    line = overload_line("robot 3", 0.125, (6.5, 3.0, 1.0), 2)
    assert line == ("robot 3: overloaded: missed 12 % of its periods over the last 2 s (load average 6.5 on "
                    "2 cores); the machine does not keep up")
