"""bus.phases: the opt-in phase clock of the real-time loops (thread CPU per phase), and its log line."""

from __future__ import annotations

import time

import pytest

from bus import phases


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_each_mark_charges_the_cpu_since_the_last_one_and_a_sleep_costs_next_to_nothing() -> None:
    ph = phases.Phases(["busy", "asleep"])
    for _ in range(3):
        _spin(0.004)
        ph.mark("busy")
        time.sleep(0.02)
        ph.mark("asleep")
        ph.period()
    per = ph.per_period_us()
    assert ph.periods == 3
    assert 4000 <= per["busy"] < 20000, per
    assert per["asleep"] < 2000, per  # 20 ms of sleep: a system call's worth of CPU
    assert per["all"] == pytest.approx(per["busy"] + per["asleep"])


def test_the_line_reads_back_from_a_log_line_between_other_fields() -> None:
    ph = phases.Phases(["wake+mail", "step"])
    ph.cpu_s.update({"wake+mail": 0.0003, "step": 0.0001})
    ph.periods = 1
    line = f"robot 3: step 600, counters {{'received': 1}}; {ph.line()}; cpu user 1.25 s, sys 0.92 s"
    assert phases.parse_line(line) == {"periods": 1.0, "wake+mail": 300.0, "step": 100.0, "all": 400.0}
    assert phases.parse_line("robot 3: step 600, counters {}; cpu user 1.25 s") is None
    assert phases.parse_line("phases over x periods, CPU of the loop's thread a period [us]: a 1.0") is None


def test_off_unless_the_environment_says_1(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(phases.ENV, raising=False)
    assert phases.from_env(["a"]) is None
    monkeypatch.setenv(phases.ENV, "yes")
    assert phases.from_env(["a"]) is None
    monkeypatch.setenv(phases.ENV, "1")
    got = phases.from_env(["a", "b"])
    assert got is not None and got.names == ("a", "b")


def test_phase_names_must_be_distinct() -> None:
    with pytest.raises(ValueError, match="distinct"):
        phases.Phases(["a", "a"])
    with pytest.raises(ValueError, match="distinct"):
        phases.Phases([])
