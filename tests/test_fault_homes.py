"""The one homes of issue 27 §1: fault windows (``formation.results.recovery``), fault texts
(``formation.faults.texts``), the ``faults.jsonl`` reader (``formation.faults.log``), FDI event texts and flags
(``agents.fdi``, ``formation.foxglove.channels``), and the recording reader (``formation.results.replay``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import noiseless_doc

from agents.fdi import FdiEvent
from bus import keys, wire
from bus.recording import Recorder
from experiment.scenario import parse
from formation.faults.log import FaultLogError, read_faults_jsonl, record_time
from formation.faults.texts import describe_fault, record_text, switch_text, window_text
from formation.foxglove.channels import fdi_flags, fold_fdi_flag
from formation.results.recovery import fault_windows, figure_windows, scenario_without, schedule_windows
from formation.results.replay import RunMessages

pytestmark = pytest.mark.timeout(60)


def _faulty():
    return parse(noiseless_doc(
        duration=10.0,
        faults=[{"link": [1, 2], "start": 1.0, "end": 2.0, "kind": "loss", "p": 0.25},
                {"link": [2, 3], "start": 1.5, "kind": "delay", "steps": 3}],
        crashes=[{"agent": 3, "at": 4.0, "restart": 5.0, "warm": False}, {"agent": 4, "at": 8.0}],
        actuator_faults=[{"agent": 1, "start": 3.0, "end": 3.5, "kind": "bias", "bias": [0.05, 0.0]}],
        robot_faults=[{"agent": 2, "start": 6.0, "end": 7.0, "kind": "noise_burst", "std": 0.05},
                      {"agent": 1, "start": 6.5, "end": 12.0, "kind": "sensor_bias", "bias": [0.1, 0.0]}],
    ))


def test_one_walk_gives_the_summary_windows_and_the_figure_shading() -> None:
    sc = _faulty()
    typed = schedule_windows(sc)
    assert [w.table for w in typed] == ["faults", "faults", "actuator_faults", "crashes", "crashes",
                                        "robot_faults", "robot_faults"]
    assert typed[0].targets == (1, 2) and typed[0].params == {"p": 0.25}
    assert typed[3].params == {"warm": False} and math.isinf(typed[4].end)
    rows = fault_windows(sc)
    assert [r["start"] for r in rows] == sorted(r["start"] for r in rows)
    assert {r["end"] for r in rows if r["table"] == "crashes"} == {5.0, None}
    assert [r for r in rows if r["kind"] == "delay"][0]["end"] is None  # to the end of the run
    labels = [label for _, _, label in figure_windows(sc)]
    assert labels == ["link loss: 1-2", "link delay: 2-3", "actuator bias: 1", "robot down: 3", "robot down: 4",
                      "noise burst: 2", "sensor bias: 1"]
    assert all(end <= sc.duration for _, end, _ in figure_windows(sc))


def test_window_sentences() -> None:
    sc = _faulty()
    said = [window_text(w.table, w.kind, w.targets, w.params, starts=s) for w in schedule_windows(sc)
            for s in (True, False)]
    assert said == [
        "link [1, 2]: loss p=0.25 starts", "link [1, 2]: loss p=0.25 ends",
        "link [2, 3]: delay steps=3 starts", "link [2, 3]: delay steps=3 ends",
        "robot 1: actuator bias bias=[0.05, 0.0] starts", "robot 1: actuator bias bias=[0.05, 0.0] ends",
        "robot 3: crash", "robot 3: restart (cold)", "robot 4: crash", "robot 4: restart (warm)",
        "robot 2: noise_burst std=0.05 starts", "robot 2: noise_burst std=0.05 ends",
        "robot 1: sensor_bias [0.1, 0.0] starts", "robot 1: sensor_bias [0.1, 0.0] ends",
    ]
    assert switch_text([(1, 2), (2, 3)]) == "topology switch: [[1, 2], [2, 3]]"
    assert switch_text([(1, j) for j in range(2, 16)]) == "topology switch: 14 links"


def test_record_and_desk_entry_sentences() -> None:
    rec = {"t": 1.0, "step": 20, "table": "faults", "event": "apply", "kind": "loss", "targets": [1, 2],
           "params": {"p": 0.3}, "source": "panel", "id": 4}
    assert record_text(rec) == "link [1, 2]: loss p=0.3 starts (source panel, fault #4, step 20)"
    crash = {"t": 2.0, "table": "crashes", "event": "end", "kind": "crash", "targets": [3], "params": {"warm": False}}
    assert record_text(crash) == "robot 3: restart (cold) ()"
    assert describe_fault("faults", {"link": [1, 2], "kind": "drop", "start": 4.95}) == "drop 1-2 from 4.95 s"
    assert describe_fault("crashes", {"agent": 3, "at": 17.0, "restart": 24.35}) == "crash 3 17-24.35 s"


def test_faults_jsonl_reader(tmp_path: Path) -> None:
    sc = parse(noiseless_doc())
    path = tmp_path / "faults.jsonl"
    path.write_text('{"step": 4, "table": "faults"}\n\n{"t": 0.5}\n{"t": 0.7, "tab')  # a cut last line
    got = read_faults_jsonl(path, sc)
    assert [(t, line) for t, _, line in got] == [(sc.time(4), 1), (0.5, 3)]
    assert record_time({"step": True, "t": 0.25}, sc) == 0.25  # a bool is no step
    path.write_text('{"t": -1}\n{"t": 1}\n')
    with pytest.raises(FaultLogError, match=r"faults.jsonl:1: not a fault record: bad time"):
        read_faults_jsonl(path, sc)


def test_fdi_event_texts_and_flags() -> None:
    iso = FdiEvent(30, 1, "isolated", 2, 1.5, 0.03)
    exc = FdiEvent(32, 3, "excluded", 4, 1.7, 0.04)
    rec = FdiEvent(35, 1, "recovered", 2, 0.5, 0.01)
    assert iso.phrase() == "isolated robot 2" and exc.phrase() == "excludes robot 4 from the team"
    assert iso.sentence() == "robot 1 isolates robot 2 (z = 1.50, filtered residual 0.0300 m/s, step 30)"
    assert rec.sentence().startswith("robot 1: robot 2 recovered")
    assert fdi_flags([iso, exc, rec], 33) == {2: "isolated", 4: "excluded"}
    assert fdi_flags([iso, exc, rec], 40) == {4: "excluded"}
    flags: dict[int, str] = {}
    for e in (iso, exc, rec):
        fold_fdi_flag(flags, e)
    assert flags == {4: "excluded"}


def test_twin_and_calibration_reference_drop_their_tables() -> None:
    sc = _faulty()
    twin = scenario_without(sc, ("faults", "crashes", "actuator_faults", "robot_faults"))
    assert not schedule_windows(twin) and twin.seed == sc.seed
    ref = scenario_without(sc, ("crashes",), seed=7)
    assert ref.seed == 7 and [w.table for w in schedule_windows(ref)].count("crashes") == 0
    assert "seed = 7" in ref.text


def test_parse_truth_key() -> None:
    assert keys.parse_truth_key(keys.truth_key("lab/run1")) == "lab/run1"
    for bad in ("lab/world/truths", "world/truth", "/world/truth", "lab/agent/1/estimate"):
        with pytest.raises(ValueError):
            keys.parse_truth_key(bad)


def test_run_messages_tells_keys_apart_through_bus_keys(tmp_path: Path) -> None:
    path = tmp_path / "recording.mcap"
    x, th = np.zeros((2, 2)), np.array([0.5, -0.5])
    with Recorder(path) as rec:
        rec.record(keys.truth_key("ns"), wire.encode_truth(0, 0.0, x, th), log_time_ns=1)
        rec.record(keys.truth_key("other"), wire.encode_truth(1, 0.1, x, th), log_time_ns=2)
        rec.record(keys.truth_key("ns"), b"not msgpack", log_time_ns=3)
        rec.record(keys.fdi_key("ns", 2), wire.encode_fdi(2, 3, 0.3, "isolated", 1, 1.2, 0.02), log_time_ns=4)
        rec.record(keys.cmd_key("ns", 1), b"x", log_time_ns=5)
        rec.record("ns/world/truthy", b"x", log_time_ns=6)
    got = list(RunMessages(path, 2, 2, "ns"))
    assert [(kind, i, msg is None) for kind, i, msg in got] == [("truth", 0, False), ("truth", 0, True),
                                                               ("fdi", 2, False)]
    assert got[0][2]["step"] == 0 and got[2][2]["event"] == "isolated"
    anywhere = RunMessages(path, 2, 2, kinds=("truth",))
    assert [msg["step"] for _, _, msg in anywhere if msg is not None] == [0, 1]
    assert anywhere.truncated is False
