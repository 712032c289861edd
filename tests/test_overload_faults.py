"""Overload said only when it is the machine: the periods a process misses inside a fault window of its own
(paused, down and restarted) are the fault's, and the flag and the warnings count only the rest.

The attribution is pure (``bus.overload.split_missed``, ``formation.runtime.overload.process_spans``) and
tested on made-up counts; two real-time runs (real processes, Zenoh, pymunk) test it both ways: a robot
SIGSTOPped for 2 s, the pause on the record as ``formation panel pause`` (docker backend) puts it, is not
flagged and its missed periods are the pause's; a run the machine cannot keep up with, with a pause in it
too, is still flagged.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from e2e_helpers import FormationProcess, cmdline, unique_ns, wait_until

from bus import wire
from bus.net import NetOptions
from bus.overload import (
    FAULT_LEAD_S,
    FAULT_SETTLE_S,
    MAX_RUNS,
    SHARE,
    MissedPeriods,
    overload_entry,
    split_missed,
)
from formation.runtime.overload import fault_label, process_spans

DT = 0.05  # 20 Hz: a 2 s window is 40 periods, the margins 10 (lead) and 20 (settle) steps


def counted(passes: list[tuple[int, int, int]], dt: float = DT) -> dict[str, Any]:
    """The doc of a counter given ``(step, missed, kept)`` passes."""
    m = MissedPeriods(dt)
    for step, missed, kept in passes:
        m.add(missed, kept, step)
    return m.doc()


def steps(first: int, last: int, missed: set[int]) -> dict[str, Any]:
    """A world-like counter over steps first..last, one pass a step, the steps in ``missed`` late."""
    return counted([(k, int(k in missed), int(k not in missed)) for k in range(first, last + 1)])


# --------------------------------------------------------------------------- where the misses were


def test_a_counter_given_steps_keeps_the_stretches_it_missed() -> None:
    m = MissedPeriods(DT)
    m.add(0, 1, 0)
    m.add(0, 1, 1)
    m.add(3, 1, 5)  # woke late: skipped 2, 3, 4, ran 5
    m.add(1, 0, 6)  # step 6 ended late
    m.add(2, 1, 9)  # skipped 7, 8 (joins the stretch), ran 9
    m.add(0, 1, 10)
    doc = m.doc()
    assert doc["runs"] == [[2, 3], [6, 3]] and doc["span"] == [0, 10]  # 6 late, then 7 and 8 skipped: one stretch
    assert doc["periods"] == 11 and doc["missed"] == 6
    # 2, 3, 4 and 6, 7, 8: two stretches with a kept step between
    m2 = MissedPeriods(DT)
    for step, missed, kept in [(0, 0, 1), (5, 4, 1), (6, 0, 1), (9, 2, 1)]:
        m2.add(missed, kept, step)
    assert m2.doc()["runs"] == [[1, 4], [7, 2]] and m2.doc()["span"] == [0, 9]
    # without steps (an old caller) the doc is as it was
    m3 = MissedPeriods(DT)
    m3.add(2, 1)
    assert set(m3.doc()) == {"periods", "missed", "window_share", "worst"}


def test_a_counter_keeps_at_most_max_runs_stretches_and_then_none_of_its_misses_are_placed() -> None:
    m = MissedPeriods(DT)
    for k in range(2 * MAX_RUNS + 10):
        m.add(k % 2, 1 - k % 2, k)  # every other step late
    doc = m.doc()
    assert len(doc["runs"]) == MAX_RUNS and doc["missed"] > MAX_RUNS
    fault, rest = split_missed(doc, [("pause", 0, None)], DT)
    assert fault == {} and rest == doc  # not all placed: the machine's, whatever the faults


def test_the_wire_carries_where_a_robot_missed_and_rejects_a_bad_stretch() -> None:
    over = counted([(0, 0, 1), (5, 4, 1), (6, 0, 1)])
    msg = wire.decode(wire.encode_status(2, [1, 3], [], 6, {"received": 1, "rejected": {}, "stale": 0, "missing": 0},
                                         overload=over), kind="status")
    assert msg["overload"] == over
    most = {**over, "runs": [[2 * k, 1] for k in range(MAX_RUNS)]}  # as many as a counter keeps
    wire.encode_status(2, [], [], 6, {"received": 1, "rejected": {}, "stale": 0, "missing": 0}, overload=most)
    for bad in ({**over, "runs": [[1, 0]]}, {**over, "runs": [[1]]}, {**over, "span": [0]},
                {**over, "runs": [[0, 1]] * (MAX_RUNS + 1)}):
        with pytest.raises(wire.MessageError, match="overload"):
            wire.encode_status(2, [], [], 6, {"received": 1, "rejected": {}, "stale": 0, "missing": 0}, overload=bad)


# --------------------------------------------------------------------------- split by fault windows


def test_a_pause_s_missed_periods_are_the_pause_s_and_the_rest_kept_its_periods() -> None:
    # 20 Hz, 600 steps; paused from step 200 to 240: the world runs the 40 it owes late, back to back
    doc = steps(0, 600, set(range(200, 240)))
    assert doc["worst"] == 1.0 and doc["missed"] == 40
    fault, rest = split_missed(doc, [("pause", 201, 240)], DT)
    assert fault == {"pause": 40}
    assert rest["missed"] == 0 and rest["worst"] == 0.0 and rest["window_share"] == 0.0
    assert rest["periods"] == doc["periods"] - (240 + 20 - (201 - 10) + 1)
    entry = overload_entry({"world": rest, "robot 1": steps(0, 600, set())}, {"world": fault})
    assert entry == {"missed_share": 0.0, "worst": None, "processes": [], "fault_missed": {"world": {"pause": 40}}}


def test_misses_past_the_settling_margin_and_before_the_lead_are_the_machine_s() -> None:
    lead, settle = round(FAULT_LEAD_S / DT), round(FAULT_SETTLE_S / DT)
    inside = {100 - lead, 140 + settle}
    outside = {100 - lead - 1, 140 + settle + 1}
    doc = steps(0, 400, inside | outside)
    fault, rest = split_missed(doc, [("pause", 100, 140)], DT)
    assert fault == {"pause": 2} and rest["missed"] == 2
    assert rest["worst"] == pytest.approx(2 / 40)  # the two are one window apart once the window is left out


def test_a_machine_that_does_not_keep_up_is_flagged_with_a_pause_in_it_and_the_pause_counted_apart() -> None:
    late = {k for k in range(0, 600) if k % 5 == 0} | set(range(300, 340))  # 20 % late, and a pause
    doc = steps(0, 600, late)
    fault, rest = split_missed(doc, [("pause", 300, 340)], DT)
    assert fault["pause"] == len(set(range(300 - 10, 340 + 21)) & late)
    assert rest["worst"] == pytest.approx(0.2) and rest["missed"] == doc["missed"] - fault["pause"]
    entry = overload_entry({"robot 2": rest}, {"robot 2": fault})
    assert entry is not None and entry["processes"] == ["robot 2"] and entry["worst"]["window_share"] > SHARE
    assert entry["fault_missed"] == {"robot 2": fault}
    assert entry["missed_share"] == pytest.approx(rest["missed"] / rest["periods"], abs=1e-4)


def test_a_rest_shorter_than_a_window_is_judged_as_one_window() -> None:
    # 2 kHz, 4 s: paused 0.5 s from step 2000 with its margins, 4,000 steps leave; fewer than a 2 s window
    dt = 0.0005
    doc = counted([(k, 1, 0) for k in range(8000)], dt)  # the machine: every step late
    fault, rest = split_missed(doc, [("pause", 2000, 3000)], dt)
    assert fault == {"pause": 4001} and rest["periods"] == 3999 < round(2.0 / dt)
    assert rest["worst"] == round(3999 / 4000, 4) and rest["window_share"] == 1.0
    assert overload_entry({"robot 2": rest}, {"robot 2": fault})["processes"] == ["robot 2"]
    # a few late steps left of a short rest do not flag it
    late = (10, 2500, 7000)
    doc = counted([(k, int(k in late), int(k not in late)) for k in range(8000)], dt)
    assert split_missed(doc, [("pause", 2000, 3000)], dt)[1]["worst"] == pytest.approx(2 / 4000)


def test_without_a_fault_of_its_own_a_process_s_counts_are_its_own() -> None:
    doc = steps(0, 300, set(range(100, 130)))
    assert split_missed(doc, [], DT) == ({}, doc)
    assert split_missed(doc, [("pause", 250, 260)], DT) == ({}, doc)  # its misses are outside the window
    old = {"periods": 300, "missed": 30, "window_share": 0.0, "worst": 0.75}  # a doc without runs
    assert split_missed(old, [("pause", 100, 130)], DT) == ({}, old)
    assert overload_entry({"robot 1": doc}) == overload_entry({"robot 1": doc}, {})
    assert "fault_missed" not in (overload_entry({"robot 1": doc}) or {})


def test_a_crash_to_its_restart_and_an_open_window_count_for_that_process_only() -> None:
    # a restarted robot counts from its join step (150); its first passes ran late
    doc = steps(150, 500, {151, 152, 153, 300})
    fault, rest = split_missed(doc, [("crash", 100, 150)], DT)
    assert fault == {"crash": 3} and rest["missed"] == 1
    # a pause still on (no end yet): to the newest step counted
    doc = steps(0, 260, set(range(200, 261)))
    assert split_missed(doc, [("pause", 200, None)], DT)[0] == {"pause": 61}
    # overlapping windows: each missed step is the earliest window's
    doc = steps(0, 400, set(range(100, 200)))
    fault, _ = split_missed(doc, [("crash", 150, 200), ("pause", 100, 150)], DT)
    assert fault == {"pause": 71, "crash": 29}  # the pause's window runs to 150 + its settling margin


# --------------------------------------------------------------------------- windows from faults.jsonl


def test_the_fault_windows_of_each_process_from_the_records() -> None:
    def rec(event: str, kind: str, step: int, *targets: Any, **more: Any) -> dict[str, Any]:
        return {"event": event, "kind": kind, "step": step, "targets": list(targets), **more}

    records = [
        rec("apply", "pause", 40, 2, level="network"),  # formation panel --backend docker pause 2
        rec("apply", "stuck", 45, 3),  # an actuator fault: the robot's loop runs on
        rec("apply", "drop", 50, 1, 2),  # a link: nobody stops
        rec("end", "pause", 80, 2),
        rec("apply", "crash", 90, 4, end=6.0),  # kill 4 --for 1.5
        rec("end", "restart", 120, 4),
        rec("apply", "pause", 130, "world"),
        rec("apply", "pause", 140, "orchestrator"),  # counts no periods
        rec("apply", "crash", 150, 1, end=9.0),  # the run ended before its restart was recorded
        rec("end", "heal", 160, "orchestrator", "world", 2, 3),  # docker heal: unpauses everyone
        rec("apply", "pause", 170, 3),  # still paused at the end
    ]
    assert process_spans(records, DT) == {
        "robot 2": [("pause", 40, 80)], "robot 4": [("crash", 90, 120)], "world": [("pause", 130, 160)],
        "robot 1": [("crash", 150, 180)], "robot 3": [("pause", 170, None)]}
    assert [fault_label(t) for t in (3, "3", "world", "orchestrator", True, [1, 2])] == [
        "robot 3", "robot 3", "world", None, None, None]


def test_the_live_warning_leaves_out_a_paused_robot_s_periods_and_names_a_starved_one(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The watch's decision on the statuses it has (stubs for the run and its status rounds: no Zenoh)."""
    from types import SimpleNamespace

    from formation.runtime.overload import OverloadWatch

    sc = SimpleNamespace(dt=DT, time=lambda k: k * DT)
    run = SimpleNamespace(out=tmp_path, sc=sc, last_step=300, opts=SimpleNamespace(clock="real"))
    paused = steps(0, 260, set(range(201, 241)))  # robot 2 just back from 2 s paused at step 201
    status = SimpleNamespace(status_round=None, status_at=time.monotonic(), poll_robot_status=lambda: None,
                             robot_status={1: {"overload": steps(0, 260, set())}, 2: {"overload": paused}})

    def watch() -> str:
        w = OverloadWatch(run, status)  # type: ignore[arg-type]
        w.world_at = time.monotonic()  # no world round (it needs a session)
        w.watch()
        return capsys.readouterr().err

    assert "robot 2 missed 50 %" in watch()  # no pause on the record: the machine's, as before
    (tmp_path / "faults.jsonl").write_text(
        json.dumps({"wall": 0.0, "t": 10.05, "step": 201, "event": "apply", "kind": "pause", "targets": [2],
                    "params": {}, "source": "panel", "id": 1000001, "table": "network", "level": "network"}) + "\n")
    assert watch() == ""  # on the record (not yet ended): the pause's
    status.robot_status[3] = {"overload": steps(0, 260, set(range(230, 250)))}  # robot 3 starved meanwhile
    said = watch()
    assert "robot 3 missed 50 %" in said and "robot 2" not in said, said


# --------------------------------------------------------------------------- real time, end to end

FAST = """
name = "short"
n_agents = 4
duration = {duration}
dt = {dt}
seed = 3
[gains]
ko = 2.0
k1c = 1.0
k2c = 1.0
[topology]
edges = [[1, 2], [2, 3], [3, 4], [4, 1]]
[centroid]
kind = "static"
point = [0.5, 0.5]
[formation]
kind = "circle"
radius = 0.5
[initial]
positions = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
estimates = "own"
[world]
robot = "point"
"""


def robot_pid(proc: FormationProcess, robot: int) -> int:
    for c in proc.descendants():
        args = cmdline(c.pid)
        if any(args[k:k + 2] == ["--id", str(robot)] for k in range(len(args))):
            return c.pid
    raise AssertionError(f"no robot {robot} among {[cmdline(c.pid) for c in proc.descendants()]}")


def paused_run(launch: Callable[..., FormationProcess], tmp_path: Path, dt: float, duration: float,
               at_step: int, pause_s: float) -> tuple[Path, str]:
    """A real-time run in which robot 2 is SIGSTOPped for ``pause_s`` from step ``at_step`` on, the pause on
    the record as ``formation panel --backend docker pause 2`` / ``unpause 2`` put it (a ``record`` request
    whose wall time is when the process was frozen, resp. went on); returns the run directory and its stderr."""
    from formation.panel.client import connect

    spec = tmp_path / "scenario.toml"
    spec.write_text(FAST.format(duration=duration, dt=dt))
    out = tmp_path / "run"
    proc = launch(["run", spec, "--out", out, "--clock", "real", "--no-figures", "--no-export",
                   "--namespace", unique_ns("o")])
    wait_until(lambda: proc.poll() is None and (out / "run.json").is_file()
               and json.loads((out / "run.json").read_text()).get("endpoint"), 60.0, what="the run's endpoint")
    with connect(NetOptions(), out, timeout=30.0) as client:
        wait_until(lambda: client.request("status")["step"] >= at_step, 60.0, interval=0.05,
                   what=f"step {at_step}")
        pid = robot_pid(proc, 2)
        os.kill(pid, signal.SIGSTOP)
        frozen = time.time()
        reply = client.request("record", event="apply", kind="pause", targets=[2], params={}, wall=frozen)
        assert reply["ok"], reply
        wait_until(lambda: time.time() - frozen >= pause_s, pause_s + 10, interval=0.01, what="the pause")
        os.kill(pid, signal.SIGCONT)
        reply = client.request("record", event="end", kind="pause", targets=[2], params={}, wall=time.time())
        assert reply["ok"], reply
    assert proc.wait(120) == 0, proc.describe()
    return out, proc.stderr()


@pytest.mark.e2e
@pytest.mark.timeout(150)
def test_a_robot_paused_for_2_s_is_not_flagged_and_its_missed_periods_are_the_pause_s(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """Robot 2 SIGSTOPped for 2 s of a 10 s run at 20 Hz: its 40 or so missed periods are the pause's, and the
    verdict is the one of the rest. The machine here is shared: when robots 1, 3, 4 or the world (not paused)
    missed their periods too, the run is rightly flagged by them, and only the verdict's arithmetic is checked."""
    out, err = paused_run(launch, tmp_path, dt=0.05, duration=10.0, at_step=60, pause_s=2.0)
    summary = json.loads((out / "summary.json").read_text())
    run = json.loads((out / "run.json").read_text())
    over = summary["overloaded"]
    assert over is not None and run["overloaded"] == over, summary
    missed = over["fault_missed"]["robot 2"]["pause"]
    print(f"robot 2 paused 2 s at 20 Hz: {missed} periods missed, the pause's; the verdict {over}")
    # 2 s at 20 Hz: 40, give or take the step the record names; at most the window with its margins
    assert 38 <= missed <= 40 + round((FAULT_LEAD_S + FAULT_SETTLE_S) / 0.05), over
    # the verdict is the rest's: that of status.json's counts split by faults.jsonl's windows
    status = json.loads((out / "status.json").read_text())
    docs = {f"robot {i}": st["overload"] for i, st in status.items()} | {"world": run["world"]["overload"]}
    spans = process_spans(map(json.loads, (out / "faults.jsonl").read_text().splitlines()), 0.05)
    assert set(spans) == {"robot 2"} and spans["robot 2"][0][0] == "pause", spans
    split = {label: split_missed(doc, spans.get(label, ()), 0.05) for label, doc in docs.items()}
    assert overload_entry({k: r for k, (_, r) in split.items()}, {k: f for k, (f, _) in split.items() if f}) == over
    assert split["robot 2"][1]["missed"] == docs["robot 2"]["missed"] - missed
    # robot 2 itself cannot tell a pause from a machine that starved it: its own counts have them all
    assert docs["robot 2"]["worst"] > SHARE, docs["robot 2"]
    machine = {label: doc["worst"] for label, doc in docs.items() if label != "robot 2" and doc["worst"] > SHARE}
    if machine:
        print(f"the machine did not keep up for the processes not paused ({machine}): flagged by them, rightly")
        assert set(machine) <= set(over["processes"]), (machine, over)
        return
    assert over["worst"] is None and over["processes"] == [], over  # the machine kept up: not flagged
    assert "does not keep up" not in err and "overloaded run" not in err, err
    assert "the faults' and not the machine's (summary.json's overloaded.fault_missed): robot 2 pause " in err, err
    from formation.results.rundir import partial_note
    assert partial_note(summary, None) is None  # no OVERLOADED in the figures' titles


@pytest.mark.e2e
@pytest.mark.timeout(150)
def test_a_run_the_machine_cannot_keep_up_with_is_still_flagged_with_a_pause_in_it(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """2 kHz (as test_runtime's overloaded run): every process misses many of its periods, robot 2 paused for
    0.5 s too; the flag, both warnings and the figures' OVERLOADED stay."""
    out, err = paused_run(launch, tmp_path, dt=0.0005, duration=4.0, at_step=2000, pause_s=0.5)
    assert err.count("orchestrator: warning: the machine does not keep up at step ") == 1, err
    assert err.count("orchestrator: warning: overloaded run: ") == 1, err
    summary = json.loads((out / "summary.json").read_text())
    over = summary["overloaded"]
    print(f"overloaded at 2 kHz with robot 2 paused 0.5 s: {over}")
    assert over is not None and over["missed_share"] > SHARE and over["worst"]["window_share"] > SHARE, over
    assert over["worst"]["process"] in over["processes"], over
    assert "robot 2" in over["processes"], over  # paused, and starved by the machine the rest of the run
    from formation.results.rundir import partial_note
    assert "OVERLOADED" in (partial_note(summary, None) or "")
