"""``bench_runtime.py --targets``: the table, the verdicts, the counting of quiet runs and the N_max search
(pure: no processes, no timing)."""

from __future__ import annotations

import math

import pytest

from benchmarks import bench_runtime as br
from benchmarks.bench_runtime import Bisection, Budget, Target, TargetTry, target_rows, targets_table


def _try(part: str, case: str, pattern: str, n: int = 5, **kw: object) -> TargetTry:
    base: dict[str, object] = {"round": 1, "ok": True, "wall_s": 1.0, "load_start": 0.5, "load_max": 1.0,
                               "steal_pct": 0.0}
    base.update(kw)
    return TargetTry(part, case, pattern, n, **base)  # type: ignore[arg-type]


def test_target_verdicts() -> None:
    assert Target("1", "missed", "%", [0.0, 0.05, 0.3], "abs", "<", 0.1).met() is True  # median 0.05
    assert Target("1", "missed", "%", [0.2, 0.3], "abs", "<", 0.1).met() is False
    assert Target("1", "missed", "%", [], "abs", "<", 0.1).met() is None  # not measured
    assert Target("1", "missed", "%", [math.nan], "abs", "<", 0.1).met() is None
    lock = Target("2", "steps/s", "steps/s", [400, 420, 380], "ratio", ">=", 0.8, [500, 480, 520], "bare + work")
    assert lock.measured == 400 and lock.reference == 500 and lock.ratio == pytest.approx(0.8) and lock.met()
    assert "0.8 x bare + work (500) = 400 steps/s" in lock.bound_text()
    cpu = Target("2", "cpu", "ms", [1.3], "ratio", "<=", 1.2, [1.0], "bare + work")
    assert cpu.met() is False and cpu.ratio == pytest.approx(1.3)
    assert Target("2", "no reference", "ms", [1.0], "ratio", "<=", 1.2, [], "x").met() is None
    # past N_max: 0 % against 0 % is as good as the work pattern; 2 % against 0 % is not
    assert Target("2", "past", "%", [0.0], "ratio", "<=", 1.0, [0.0], "w").met() is True
    assert Target("2", "past", "%", [2.0], "ratio", "<=", 1.0, [0.0], "w").met() is False
    assert Target("4", "start-up", "s", [3.0], "info").met() is None


def test_targets_table_rows() -> None:
    rows = [Target("1", "missed", "%", [0.05], "abs", "<", 0.1),
            Target("2", "cpu", "ms", [1.3], "ratio", "<=", 1.2, [1.0], "bare + work"),
            Target("2", "n", "robots", [], "ratio", ">=", 0.8, [40.0], "bare"),
            Target("4", "start-up", "s", [3.0, 4.0, 5.0], "info", note="started 3 of 3")]
    lines = targets_table(rows)
    assert lines[0].startswith("| § | target | measured (median of tries) |") and len(lines) == 2 + len(rows)
    assert "**met**" in lines[2] and "< 0.1 %" in lines[2]
    assert "**MISSED**" in lines[3] and "| 1.30 |" in lines[3]
    assert "not measured" in lines[4]
    assert "started 3 of 3" in lines[5] and lines[5].endswith("| - |") and "| 4 s |" in lines[5]


def test_quiet_runs_count_below_two_and_a_half_loads_a_core() -> None:
    assert br.quiet_runs([1.7, 3.0, 4.99, 5.0, 29.0, None], 2) == [True, True, True, False, False, False]
    kept, flags, counted = br.counted_missed([0.0, 0.94, 0.19, None], [False, True, True, None], [1.7, 3.0, 29.0, 1.0],
                                             2)
    assert kept == [0.0, 0.94] and flags == 1 and counted == 2  # the third ran at a load of 29: not counted


def _search(holds_up_to: int, search: Bisection) -> list[int]:
    tried = []
    while (n := search.next_n()) is not None:
        tried.append(n)
        search.record(n, n <= holds_up_to)
    return tried


def test_bisection_keeps_bisect_nmax_sequence() -> None:
    """The sizes of the 2026-12-20 search (bare: 10, 20, 40, 80, 120 hold; 160, 140, 130, 125 do not)."""
    search = Bisection()  # the module's defaults: from 10, at most 400, to 5 %
    assert _search(120, search) == [10, 20, 40, 80, 160, 120, 140, 130, 125] and search.n_max == 120
    assert search.precision() == "120 <= N_max < 125 (to 4 %)"
    got = br.bisect_nmax(lambda n: br.ScaleTry("x", n, n <= 120, 0.0, 0.0, 1, 0))
    assert got[0] == 120 and [t.n_agents for t in got[1]] == [10, 20, 40, 80, 160, 120, 140, 130, 125]


def test_bisection_cheap_settings_failed_start_cap_and_stop() -> None:
    search = Bisection(20, 160, 0.125)
    assert _search(77, search) == [20, 40, 80, 60, 70, 75] and search.n_max == 75
    assert "75 <= N_max < 80" in search.precision()
    failed = Bisection(20, 160, 0.125)
    assert _search(10, failed) == [20] and failed.n_max is None and failed.precision().startswith("< 20")
    capped = Bisection(20, 40, 0.125)
    assert _search(1000, capped) == [20, 40] and capped.n_max == 40 and capped.precision().startswith(">= 40")
    stopped = Bisection(20, 160, 0.125)
    stopped.record(stopped.next_n() or 0, True)
    stopped.stop("the budget")
    assert stopped.next_n() is None and stopped.n_max == 20
    assert "held at every size" in stopped.precision() and "stopped early: the budget" in stopped.precision()


def test_budget_corrects_its_estimate_by_what_tries_took() -> None:
    b = Budget(40.0)
    prior = b.estimate("runtime-real", 20, 10.0)
    assert prior == pytest.approx(Budget.prior("runtime-real", 20, 10.0))
    b.note("runtime-real", 20, 10.0, 2 * prior)
    assert b.estimate("runtime-real", 50, 10.0) == pytest.approx(2 * Budget.prior("runtime-real", 50, 10.0))
    assert b.estimate("bare-real", 20, 10.0) == pytest.approx(Budget.prior("bare-real", 20, 10.0))  # its own kind
    b.drop("something")
    assert b.dropped == ["something"] and b.left() <= 40 * 60


def test_target_rows_from_tries() -> None:
    tries = [
        _try("paper", "formation run (defaults)", "runtime", missed_pct=0.0, flagged=False, load_max=1.8),
        _try("paper", "formation run (defaults)", "runtime", missed_pct=0.5, flagged=True, load_max=29.0),
        _try("paper", "formation run (defaults)", "runtime", missed_pct=0.02, flagged=False, load_max=3.0),
        _try("ring10", "ring 10, 20 Hz", "runtime", 10, missed_pct=0.1),
        *(_try("lockstep", "ring 5", p, steps_s=v) for p, v in (("bare", 1000.0), ("bare + work", 600.0),
                                                                  ("fast", 850.0), ("runtime", 500.0))),
        *(_try("lockstep", "paper + fdi", p, steps_s=v) for p, v in (("bare + work + fdi", 500.0),
                                                                       ("runtime", 300.0))),
        *(_try("cpu", "ring 5, 20 Hz", p, robot_ms=v) for p, v in (("bare", 0.5), ("bare + work", 0.55),
                                                                     ("runtime", 0.9))),
        _try("startup", "start-up, N = 100", "runtime", 100, all_ready_s=16.0),
        _try("startup", "start-up, N = 100", "runtime", 100, ok=False, all_ready_s=None),
    ]
    searches = {name: Bisection(20, 160, 0.125) for name in ("bare", "bare + work", "runtime")}
    for name, up_to in (("bare", 120), ("bare + work", 77), ("runtime", 45)):
        _search(up_to, searches[name])
    plan = br.TargetPlan(lockstep=((5, 1000),))
    rows = {(t.section, t.name): t for t in target_rows(tries, searches, plan, cores=2)}
    paper = rows[("1", "paper run (`formation run`, defaults): missed periods")]
    assert paper.values == [0.0, 0.02] and paper.met() is True and "2 of 3 runs counted" in paper.note
    assert rows[("1", "paper run: runs flagged overloaded, of those counted")].met() is True  # the flagged one: load 29
    assert rows[("1", "ring of 10 at 20 Hz: missed periods")].met() is True
    assert rows[("2", "lockstep ring 5: runtime steps/s")].ratio == pytest.approx(500 / 600)
    assert rows[("2", "lockstep paper + fdi: runtime steps/s")].against_name == "bare + work + fdi"
    assert rows[("2", "lockstep paper + fdi: runtime steps/s")].met() is False  # 0.6
    assert rows[("2", "N_max at 20 Hz: runtime")].ratio == pytest.approx(45 / 75)
    assert rows[("3", "N_max at 20 Hz: bare + work")].ratio == pytest.approx(75 / 120)
    assert rows[("2", "robot CPU a period at 20 Hz, N = 5: runtime")].met() is False  # 1.64 x
    assert rows[("3", "robot CPU a period at 20 Hz, N = 5: bare + work")].met() is True  # 1.1 x
    assert rows[("3", "lockstep ring 5: fast steps/s")].met() is True  # 0.85 x
    started = rows[("4", "N = 100: runs that started, of the tries")]
    assert started.values == [1.0] and started.limit == 2.0 and started.met() is False


def test_overload_flag_read_from_the_summary(tmp_path) -> None:  # noqa: ANN001 - pytest's tmp_path
    import json

    r = br.RunResult("paper", 5, "real", 1200, ok=True)
    assert br._overload(tmp_path, r) == (False, "")  # a run that worked but left no summary: not flagged
    assert br._overload(tmp_path, br.RunResult("paper", 5, "real", 1200))[0] is None  # failed: not known
    (tmp_path / "summary.json").write_text(json.dumps({"overloaded": None}))
    assert br._overload(tmp_path, r) == (False, "")
    (tmp_path / "summary.json").write_text(json.dumps({"overloaded": {"missed_share": 0.01, "worst": None,
                                                                      "processes": [], "fault_missed": {}}}))
    assert br._overload(tmp_path, r)[0] is False  # only a fault's misses
    (tmp_path / "summary.json").write_text(json.dumps({"overloaded": {"missed_share": 0.0019, "worst": {
        "process": "robot 1", "missed_share": 0.0094, "window_share": 0.1}, "processes": ["robot 1"]}}))
    flagged, why = br._overload(tmp_path, r)
    assert flagged is True and why == "overloaded: worst robot 1 (0.94 % missed, 10 % in its worst window)"
