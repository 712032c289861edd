"""``formation.foxglove.export``: the Foxglove channels of a run or sim directory, and the checker that reads them back.

Directories are built in-process as ``formation sim`` builds them (trace.npz,
summary.json, scenario.toml), plus hand-written faults.jsonl and status.json
for the run-only inputs. Each test is fast (no processes, no sleeps).
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.well_known import SchemaEncoding
from mcap.writer import Writer

from experiment.scenario import Scenario, dumps, load, loads
from formation.foxglove import export as fx
from formation.results.recovery import figure_windows
from formation.results.rundir import OutDirError, write_json, write_scenario
from formation.sim.simulator import Trace, run

ROOT = Path(__file__).resolve().parent.parent
SCENE_TOPICS = ("/world/robots", "/desired", "/links")
LOG_INFO = 2  # foxglove.LogLevel.INFO


def scenario_from(doc: dict[str, Any], name: str) -> Scenario:
    """A scenario parsed from TOML text, so it has the text that scenario.toml gets."""
    return loads(dumps(doc), f"{name}.toml")


def sim_dir(path: Path, scenario: Scenario) -> tuple[Path, Trace]:
    """What ``formation sim SCENARIO --out path --no-figures`` writes."""
    path.mkdir(parents=True, exist_ok=True)
    trace, summ = run(scenario)
    trace.save(path / "trace.npz")
    write_json(path / "summary.json", summ)
    write_scenario(path, scenario)
    return path, trace


def base_doc(dim: int, n: int = 4, **extra: Any) -> dict[str, Any]:
    rng = np.random.default_rng(7 + dim)
    doc: dict[str, Any] = {
        "name": f"dim{dim}", "n_agents": n, "dim": dim, "duration": 4.0, "dt": 0.05, "seed": 5,
        "gains": {"ko": 1.5, "k1c": 0.5, "k2c": 0.8},
        "topology": {"edges": [[i, i % n + 1] for i in range(1, n + 1)]},
        "centroid": {"kind": "static", "point": [1.0] * dim},
        "formation": {"kind": "offsets", "offsets": rng.uniform(-0.6, 0.6, size=(n, dim)).round(3).tolist()},
        "initial": {"positions": rng.uniform(-1.0, 2.0, size=(n, dim)).round(3).tolist()},
        "noise": {"position_std": 0.005},
    }
    doc.update(extra)
    return doc


# A 2-D team with every kind of link fault, a crash with a restart and a crash for good.
FAULTS = [
    {"link": [1, 2], "kind": "drop", "start": 0.5, "end": 1.0},
    {"link": [2, 3], "kind": "loss", "p": 0.5, "start": 1.0, "end": 1.5},
    {"link": [3, 4], "kind": "delay", "steps": 2, "start": 1.5, "end": 2.0},
]
CRASHES = [{"agent": 2, "at": 2.0, "restart": 2.5, "warm": True}, {"agent": 4, "at": 3.0}]


@pytest.fixture(scope="module")
def dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Scenario, Trace]]:
    root = tmp_path_factory.mktemp("foxglove")
    scenarios = {
        "paper": load("paper"),
        "dim3": scenario_from(base_doc(3), "dim3"),
        # 1-D, and every robot down at once for a while: the estimation error is undefined (NaN) there
        "dim1": scenario_from(base_doc(1, 3, crashes=[{"agent": i, "at": 1.0, "restart": 1.5, "warm": False}
                                                      for i in (1, 2, 3)]), "dim1"),
        "faulty": scenario_from(base_doc(2, faults=FAULTS, crashes=CRASHES,
                                         actuator_faults=[{"agent": 1, "kind": "stuck", "start": 0.2,
                                                           "end": 0.4}]), "faulty"),
    }
    out = {}
    for name, sc in scenarios.items():
        path, trace = sim_dir(root / name, sc)
        fx.export(path)
        out[name] = (path, sc, trace)
    return out


def messages(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log_time, decoded message)] (decoded once per file version; callers do not mutate them)."""
    return _messages(str(path), path.stat().st_mtime_ns)


@functools.cache
def _messages(path: str, _mtime_ns: int) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    for topic, t, msg in fx.iter_messages(path):
        out.setdefault(topic, []).append((t, msg))
    return out


def channel_schemas(path: Path) -> dict[str, tuple[str, str, str]]:
    """topic -> (message encoding, schema name, schema encoding), from the file's summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {ch.topic: (ch.message_encoding, summary.schemas[ch.schema_id].name, summary.schemas[ch.schema_id].encoding)
            for ch in summary.channels.values()}


def body_xyz(entity: Any) -> np.ndarray:
    prim = (list(entity.cylinders) + list(entity.spheres))[0]
    p = prim.pose.position
    return np.array([p.x, p.y, p.z])


# --------------------------------------------------------------------------- every channel decodes


@pytest.mark.parametrize("name", ["paper", "dim3", "dim1", "faulty"])
def test_every_channel_has_a_schema_and_every_message_decodes(dirs, name: str) -> None:
    path, sc, trace = dirs[name]
    out = path / fx.OUTPUT
    counts = fx.check(out)
    steps = len(fx.exported_steps(len(trace.t)))
    expected = {t: steps for t in (*SCENE_TOPICS, "/errors")}
    expected |= {f"/robots/{i}/estimate": steps for i in range(1, sc.n_agents + 1)}
    if fx.scenario_fault_events(sc):
        expected["/faults"] = len(fx.scenario_fault_events(sc))
    if sc.fdi is not None:  # the paper's scenario reports fault detection: z of every robot, every step
        expected["/fdi"] = steps
    assert counts == dict(sorted(expected.items()))

    schemas = channel_schemas(out)
    for topic, (encoding, schema, schema_encoding) in schemas.items():
        if topic == "/errors":
            assert (encoding, schema, schema_encoding) == ("json", "formation.Errors", SchemaEncoding.JSONSchema)
        elif topic == "/fdi":
            assert (encoding, schema, schema_encoding) == ("json", "formation.Fdi", SchemaEncoding.JSONSchema)
        elif topic == "/faults":
            assert (encoding, schema, schema_encoding) == ("protobuf", "foxglove.Log", SchemaEncoding.Protobuf)
        else:
            assert (encoding, schema, schema_encoding) == ("protobuf", "foxglove.SceneUpdate",
                                                           SchemaEncoding.Protobuf), topic


def test_the_paper_sim_has_all_its_steps_and_no_faults(dirs) -> None:
    path, sc, trace = dirs["paper"]
    counts = {topic: len(items) for topic, items in messages(path / fx.OUTPUT).items()}
    assert counts["/world/robots"] == sc.n_steps + 1 == len(trace.t)  # 1201 steps: not decimated
    assert "/faults" not in counts and not any(t.endswith("/counters") for t in counts)  # a sim: no status.json


# --------------------------------------------------------------------------- the scene


@pytest.mark.parametrize("name", ["paper", "dim3", "dim1", "faulty"])
def test_one_body_per_robot_in_frame_world_at_the_true_position(dirs, name: str) -> None:
    path, sc, trace = dirs[name]
    msgs = messages(path / fx.OUTPUT)
    steps = fx.exported_steps(len(trace.t))
    assert len(msgs["/world/robots"]) == len(steps)
    for k, (_t, update) in zip(steps, msgs["/world/robots"], strict=True):
        assert len(update.entities) == sc.n_agents and not update.deletions
        assert [e.id for e in update.entities] == [f"robot-{i}" for i in range(1, sc.n_agents + 1)]
        xyz = np.array([body_xyz(e) for e in update.entities])
        truth = trace.x[k]
        np.testing.assert_allclose(xyz[:, : min(sc.dim, 3)], truth[:, :3], atol=1e-12)
        if sc.dim == 1:
            assert np.all(xyz[:, 1] == 0.0)
        if sc.dim <= 2:
            assert np.all(xyz[:, 2] == fx.PLANAR_Z)  # bodies stand on the ground plane
        for i, e in enumerate(update.entities, 1):
            assert e.texts[0].text in (str(i), f"{i} down")
            prim = (list(e.cylinders) + list(e.spheres))[0]
            assert math.isclose(prim.size.x, 0.12) and math.isclose(prim.size.y, 0.12)
            assert (len(e.spheres) == 1) == (sc.dim == 3)  # a sphere in 3-D, a cylinder on the plane
    for topic, items in msgs.items():
        if topic in ("/errors", "/faults", "/fdi", "/fdi/events"):
            continue
        for _t, update in items:
            assert all(e.frame_id == fx.FRAME == "world" for e in update.entities), topic


@pytest.mark.parametrize("name", ["paper", "faulty"])
def test_log_times_are_the_run_time_and_increase(dirs, name: str) -> None:
    path, _sc, trace = dirs[name]
    steps = fx.exported_steps(len(trace.t))
    want = [round(float(trace.t[k]) * 1e9) for k in steps]
    by_topic: dict[str, list[tuple[int, int]]] = {}
    with open(path / fx.OUTPUT, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, message.publish_time))
    for topic, times in by_topic.items():
        log = [t for t, _ in times]
        assert log == sorted(log), topic
        assert all(lt == pt for lt, pt in times), topic
        if topic not in ("/faults", "/fdi/events"):
            assert log == want, topic  # one message per exported step, at t_k in ns since 0
            assert np.all(np.diff(log) > 0), topic
    # the timestamps inside the messages agree with the log times
    for topic, items in messages(path / fx.OUTPUT).items():
        for t, msg in items:
            if topic in ("/errors", "/fdi"):
                assert round(msg["t"] * 1e9) == t
            elif topic in ("/faults", "/fdi/events"):
                assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == t
            else:
                for e in msg.entities:
                    assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == t, topic


def test_the_paper_run_estimates_slide_onto_the_bodies(dirs) -> None:
    path, sc, _trace = dirs["paper"]
    msgs = messages(path / fx.OUTPUT)
    bodies_first = np.array([body_xyz(e) for e in msgs["/world/robots"][0][1].entities])
    bodies_last = np.array([body_xyz(e) for e in msgs["/world/robots"][-1][1].entities])
    for i in range(1, sc.n_agents + 1):
        items = msgs[f"/robots/{i}/estimate"]
        first, last = items[0][1], items[-1][1]
        assert [e.id for e in last.entities] == [f"estimate-{j}" for j in range(1, sc.n_agents + 1)]
        est_first = np.array([body_xyz(e) for e in first.entities])
        est_last = np.array([body_xyz(e) for e in last.entities])
        assert np.linalg.norm(est_first - bodies_first, axis=1).min() > 0.5  # every estimate starts at 0
        assert np.linalg.norm(est_last - bodies_last, axis=1).max() < 0.01  # converged within 1 cm
        for e in last.entities:  # semi-transparent, in the colour of the robot it estimates
            j = int(e.id.split("-")[1])
            c = e.spheres[0].color
            assert 0 < c.a < 1 and np.allclose((c.r, c.g, c.b), fx.robot_colour(j, sc.n_agents))


def test_desired_path_once_and_formation_every_step(dirs) -> None:
    path, sc, trace = dirs["paper"]
    items = messages(path / fx.OUTPUT)["/desired"]
    ids = [[e.id for e in update.entities] for _t, update in items]
    assert ids[0] == ["centroid-path", "centroid", "formation"]
    assert all(i == ["centroid", "formation"] for i in ids[1:])
    route = np.array([[p.x, p.y] for p in items[0][1].entities[0].lines[0].points])
    np.testing.assert_allclose(route, trace.sigma1_d[fx.exported_steps(len(trace.t))], atol=1e-12)
    k = len(trace.t) // 2
    places = fx.desired_positions(trace)[k]
    formation = items[k][1].entities[1]
    np.testing.assert_allclose([[s.pose.position.x, s.pose.position.y] for s in formation.spheres], places,
                               atol=1e-12)
    np.testing.assert_allclose(places.mean(axis=0), trace.sigma1_d[k], atol=1e-12)
    centre = items[k][1].entities[0].spheres[0].pose.position
    np.testing.assert_allclose([centre.x, centre.y], trace.sigma1_d[k], atol=1e-12)
    assert len(formation.lines[0].points) == 2 * sc.n_agents  # a spoke per robot


def test_links_are_coloured_by_the_schedule(dirs) -> None:
    path, sc, trace = dirs["faulty"]
    msgs = messages(path / fx.OUTPUT)["/links"]
    steps = fx.exported_steps(len(trace.t))

    def at(t: float) -> dict[str, str]:
        k = int(np.argmin(np.abs(trace.t[steps] - t)))
        return {kv.key: kv.value for kv in msgs[k][1].entities[0].metadata}

    assert at(0.1) == {"1-2": "up", "2-3": "up", "3-4": "up", "1-4": "up"}
    assert at(0.7)["1-2"] == "dropped"
    assert at(1.2)["2-3"] == "lossy"
    assert at(1.7)["3-4"] == "delayed"
    assert at(2.2) == {"1-2": "down", "2-3": "down", "3-4": "up", "1-4": "up"}
    assert at(3.5) == {"1-2": "up", "2-3": "up", "3-4": "down", "1-4": "down"}
    # the lines: each state's links as one line list in its colour, between the true positions
    update = msgs[int(np.argmin(np.abs(trace.t[steps] - 0.7)))][1]
    colours = {(round(ln.color.r, 3), round(ln.color.g, 3), round(ln.color.b, 3)): len(ln.points) // 2
               for ln in update.entities[0].lines}
    assert colours == {tuple(round(c, 3) for c in fx.LINK_COLOURS["dropped"][:3]): 1,
                       tuple(round(c, 3) for c in fx.LINK_COLOURS["up"][:3]): 3}
    assert {f"{a}-{b}": v for (a, b), v in fx.link_states(sc.schedule.state_at(0.7)).items()} == at(0.7)


def test_link_states_name_every_state() -> None:
    sc = scenario_from(base_doc(2, faults=FAULTS, crashes=CRASHES), "links")
    states = [fx.link_states(sc.schedule.state_at(t)) for t in (0.0, 0.7, 1.2, 1.7, 2.2)]
    assert states[0] == {(1, 2): "up", (2, 3): "up", (3, 4): "up", (1, 4): "up"}
    assert (states[1][(1, 2)], states[2][(2, 3)], states[3][(3, 4)]) == ("dropped", "lossy", "delayed")
    assert states[4][(1, 2)] == states[4][(2, 3)] == "down"


# --------------------------------------------------------------------------- down robots, NaN


def test_a_down_robot_has_no_markers_and_nothing_is_nan(dirs) -> None:
    path, sc, trace = dirs["faulty"]
    out = path / fx.OUTPUT
    msgs = messages(out)
    steps = fx.exported_steps(len(trace.t))
    assert np.isnan(trace.xhat).any()  # the trace has NaN estimates: robots 2 and 4 were down
    for idx, k in enumerate(steps):
        down = sc.schedule.state_at(sc.time(int(k))).down
        for i in range(1, sc.n_agents + 1):
            update = msgs[f"/robots/{i}/estimate"][idx][1]
            if i in down:
                assert not update.entities and [d.type for d in update.deletions] == [1]  # delete ALL
            else:
                assert len(update.entities) == sc.n_agents and not update.deletions
        bodies = msgs["/world/robots"][idx][1].entities
        assert [e.texts[0].text.endswith("down") for e in bodies] == [i in down for i in range(1, 5)]
    assert any(sc.schedule.state_at(sc.time(int(k))).down for k in steps)
    with open(out, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                assert b"NaN" not in message.data and b"Infinity" not in message.data


def test_an_undefined_error_is_null(dirs) -> None:
    path, sc, trace = dirs["dim1"]
    assert np.isnan(trace.estimation_error).any()  # every robot down from 1.0 to 1.5 s
    errors = [msg for _t, msg in messages(path / fx.OUTPUT)["/errors"]]
    nulls = [e["t"] for e in errors if e["estimation_error"] is None]
    assert nulls and all(1.0 <= t < 1.5 for t in nulls)
    assert all(isinstance(e["centroid_error"], float) for e in errors)
    np.testing.assert_allclose([e["formation_error"] for e in errors], trace.formation_error, atol=0)


# --------------------------------------------------------------------------- faults


def test_scenario_fault_windows_become_logs_without_faults_jsonl(dirs) -> None:
    path, sc, _trace = dirs["faulty"]
    logs = messages(path / fx.OUTPUT)["/faults"]
    times = sorted(t for t, _ in logs)
    windows = figure_windows(sc)
    want = sorted([round(s * 1e9) for s, _e, _label in windows]
                  + [round(e * 1e9) for s, e, _label in windows if e > s and e < sc.duration])
    assert times == want
    assert all(msg.level == LOG_INFO and msg.name == "faults" and msg.file == "scenario" for _t, msg in logs)
    texts = [msg.message for _t, msg in logs]
    assert texts[0] == "robot 1: actuator stuck starts"
    assert "link [1, 2]: drop starts" in texts and "link [2, 3]: loss p=0.5 ends" in texts
    assert "robot 2: restart (warm)" in texts and texts[-1] == "robot 4: crash"  # robot 4 never restarts


def test_faults_jsonl_lines_become_logs(tmp_path: Path, dirs) -> None:
    src, sc, _trace = dirs["faulty"]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("trace.npz", "summary.json", "scenario.toml"):
        (run_dir / name).write_bytes((src / name).read_bytes())
    lines = [
        {"wall": 1.7e9, "t": 0.5, "step": 10, "event": "apply", "kind": "drop", "targets": [1, 2], "params": {},
         "source": "scenario", "id": 0, "table": "faults"},
        {"wall": 1.7e9, "t": 1.0, "step": 20, "event": "end", "kind": "drop", "targets": [1, 2], "params": {},
         "source": "scenario", "id": 0, "table": "faults"},
        {"wall": 1.7e9, "t": 2.0, "step": 40, "event": "apply", "kind": "crash", "targets": [2], "params": {},
         "source": "panel", "id": 1, "table": "crashes"},
        {"wall": 1.7e9, "t": 2.5, "step": 50, "event": "end", "kind": "restart", "targets": [2],
         "params": {"warm": False}, "source": "panel", "id": 1, "table": "crashes"},
        {"wall": 1.7e9, "t": 2.5, "step": 50, "event": "apply", "kind": "isolate", "targets": [3], "params": {},
         "source": "panel", "id": 1000001, "table": "network", "level": "network"},
    ]
    text = "".join(json.dumps(rec) + "\n" for rec in lines) + '{"wall": 1.7e9, "t": 3.0, "st'  # killed mid-line
    (run_dir / "faults.jsonl").write_text(text)
    out = fx.export(run_dir)
    assert out == run_dir / "foxglove.mcap"
    logs = messages(out)["/faults"]
    assert [t for t, _ in logs] == [round(sc.time(rec["step"]) * 1e9) for rec in lines]
    assert [msg.line for _t, msg in logs] == [1, 2, 3, 4, 5]
    assert all(msg.level == LOG_INFO and msg.name == "faults" and msg.file == "faults.jsonl" for _t, msg in logs)
    assert [msg.message for _t, msg in logs] == [
        "link [1, 2]: drop starts (source scenario, fault #0, step 10)",
        "link [1, 2]: drop ends (source scenario, fault #0, step 20)",
        "robot 2: crash (source panel, fault #1, step 40)",
        "robot 2: restart (cold) (source panel, fault #1, step 50)",
        "network: isolate [3] (applied in the containers) (source panel, fault #1000001, step 50)",
    ]
    # a bad line that is not the cut last one is an error naming the file and the line
    (run_dir / "faults.jsonl").write_text("not json\n" + text)
    with pytest.raises(OutDirError, match=r"faults\.jsonl:1: not a fault record"):
        fx.export(run_dir)


def test_status_json_gives_each_robot_its_final_counters(tmp_path: Path, dirs) -> None:
    src, sc, trace = dirs["dim3"]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("trace.npz", "summary.json", "scenario.toml"):
        (run_dir / name).write_bytes((src / name).read_bytes())
    status = {str(i): {"id": i, "neighbours": [i % 4 + 1], "subscriptions": [f"ns/agent/{i % 4 + 1}/estimate"],
                       "last_step": sc.n_steps,
                       "counters": {"received": 100 + i, "rejected": {"stale": i}, "stale": 0, "missing": 1,
                                    "lost": 0, "deadline_missed": 0, "queried": 0, "down": 0},
                       "latency_us": {"p50": 400.0 + i, "p99": float("nan")}}
              for i in range(1, 5)}
    (run_dir / "status.json").write_text(json.dumps(status))
    (run_dir / "run.json").write_text(json.dumps({"state": "completed", "robot": "point"}))
    out = fx.export(run_dir)
    counts = fx.check(out)
    assert all(counts[f"/robots/{i}/counters"] == 1 for i in range(1, 5))
    assert channel_schemas(out)["/robots/2/counters"] == ("json", "formation.RobotCounters", "jsonschema")
    msgs = messages(out)
    t_end = msgs["/world/robots"][-1][0]
    for i in range(1, 5):
        [(t, doc)] = msgs[f"/robots/{i}/counters"]
        assert t == t_end
        assert doc == {"robot": i, "last_step": sc.n_steps, "neighbours": [i % 4 + 1],
                       "counters": status[str(i)]["counters"], "latency_us": {"p50": 400.0 + i, "p99": None}}


# --------------------------------------------------------------------------- the file around the messages


def test_scenario_text_is_attached_and_metadata_names_the_conventions(dirs) -> None:
    path, sc, trace = dirs["faulty"]
    with open(path / fx.OUTPUT, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a for a in reader.iter_attachments()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert set(attachments) == {"scenario.toml"}
    assert attachments["scenario.toml"].data == (path / "scenario.toml").read_bytes()
    assert attachments["scenario.toml"].media_type == "application/toml"
    assert loads(attachments["scenario.toml"].data.decode()).schedule == sc.schedule
    meta = metadata["formation"]
    assert meta["frame"] == "world" and meta["units"] == "m" and meta["n_agents"] == "4"
    assert meta["steps_exported"] == str(len(fx.exported_steps(len(trace.t))))


def test_export_decimates_to_at_most_max_steps_and_keeps_the_last(tmp_path: Path, monkeypatch, dirs) -> None:
    assert list(fx.exported_steps(5, 2)) == [0, 3, 4]
    assert list(fx.exported_steps(4, 2)) == [0, 2, 3]
    assert list(fx.exported_steps(3)) == [0, 1, 2]
    assert len(fx.exported_steps(100_001)) <= fx.MAX_STEPS + 1 and fx.exported_steps(100_001)[-1] == 100_000
    src, _sc, trace = dirs["dim3"]
    monkeypatch.setattr(fx, "MAX_STEPS", 7)
    out = fx.export(src, tmp_path / "small.mcap")
    times = [t for t, _ in messages(out)["/world/robots"]]
    steps = fx.exported_steps(len(trace.t))
    assert len(steps) <= 8 and steps[-1] == len(trace.t) - 1
    assert times == [round(float(trace.t[k]) * 1e9) for k in steps]


def test_export_replaces_its_file_and_refuses_a_directory_without_a_trace(tmp_path: Path, dirs) -> None:
    path, _sc, _trace = dirs["dim1"]
    first = (path / fx.OUTPUT).read_bytes()
    assert fx.export(path) == path / fx.OUTPUT and fx.check(path / fx.OUTPUT)
    assert len((path / fx.OUTPUT).read_bytes()) == len(first)
    assert not (path / (fx.OUTPUT + ".tmp")).exists()
    with pytest.raises(OutDirError, match="no scenario.toml"):
        fx.export(tmp_path)
    (tmp_path / "scenario.toml").write_text((path / "scenario.toml").read_text())
    with pytest.raises(OutDirError, match="no trace.npz"):
        fx.export(tmp_path)
    with pytest.raises(OutDirError, match="not a directory"):
        fx.export(tmp_path / "nothing-here")


# --------------------------------------------------------------------------- check fails loudly


def _mcap(path: Path, topic: str, schema: tuple[str, str, bytes] | None, encoding: str, data: bytes) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema_id = w.register_schema(*schema) if schema else 0
        ch = w.register_channel(topic, encoding, schema_id)
        w.add_message(ch, log_time=0, data=data, publish_time=0)
        w.finish()
    return path


def test_check_refuses_a_channel_without_a_schema(tmp_path: Path) -> None:
    bad = _mcap(tmp_path / "raw.mcap", "formation/agent/1/estimate", None, "msgpack", b"\x80")
    with pytest.raises(ValueError, match="formation/agent/1/estimate: channel has no schema"):
        fx.check(bad)
    bad = _mcap(tmp_path / "cbor.mcap", "/x", ("X", "flatbuffer", b"\x00"), "flatbuffer", b"\x00")
    with pytest.raises(ValueError, match="/x: unknown schema encoding 'flatbuffer'"):
        fx.check(bad)


def test_check_decodes_json_against_its_schema(tmp_path: Path) -> None:
    schema = ("formation.Errors", "jsonschema", json.dumps(fx.ERRORS_SCHEMA).encode())
    good = _mcap(tmp_path / "good.mcap", "/errors", schema, "json",
                 b'{"t": 0.0, "estimation_error": null, "centroid_error": 1.0, "formation_error": 2}')
    assert fx.check(good) == {"/errors": 1}
    for data, why in [(b'{"t": 0.0, "estimation_error": 1.0}', "/errors: required centroid_error, formation_error"),
                      (b'{"t": "0", "estimation_error": 1, "centroid_error": 1, "formation_error": 1}',
                       r"/errors\.t: expected number"),
                      (b'{"t": 0, "estimation_error": NaN, "centroid_error": 1, "formation_error": 1}',
                       "/errors: a message is not JSON"),
                      (b"[1, 2]", "/errors: expected object")]:
        with pytest.raises(ValueError, match=why):
            fx.check(_mcap(tmp_path / "bad.mcap", "/errors", schema, "json", data))


def test_check_decodes_protobuf_and_refuses_nan(tmp_path: Path, dirs) -> None:
    path, _sc, _trace = dirs["dim3"]
    with open(path / fx.OUTPUT, "rb") as f:
        summary = make_reader(f).get_summary()
    schema = next(s for s in summary.schemas.values() if s.name == "foxglove.SceneUpdate")
    decoded = next(msg for topic, _t, msg in fx.iter_messages(path / fx.OUTPUT) if topic == "/world/robots")
    decoded.entities[0].spheres[0].pose.position.x = float("nan")
    bad = _mcap(tmp_path / "nan.mcap", "/world/robots", (schema.name, schema.encoding, schema.data), "protobuf",
                decoded.SerializeToString())
    with pytest.raises(ValueError, match=r"/world/robots: .*non-finite number in entities\.spheres\.pose\.position\.x"):
        fx.check(bad)
    garbage = _mcap(tmp_path / "garbage.mcap", "/world/robots", (schema.name, schema.encoding, schema.data),
                    "protobuf", b"\xff\xff\xff")
    with pytest.raises(ValueError, match="/world/robots: a message does not decode as foxglove.SceneUpdate"):
        fx.check(garbage)
    no_fds = _mcap(tmp_path / "nofds.mcap", "/world/robots", (schema.name, "protobuf", b"\x0a\x03abc"),
                   "protobuf", b"")
    with pytest.raises(ValueError, match="/world/robots: schema 'foxglove.SceneUpdate' is not a usable protobuf"):
        fx.check(no_fds)


# --------------------------------------------------------------------------- docs


def test_the_layout_shows_the_exported_topics() -> None:
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    panels = layout["configById"]

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert three_d["followTf"] == fx.FRAME
    assert {t for t, s in three_d["topics"].items() if s["visible"]} == {
        "/world/robots", "/robots/1/estimate", "/desired", "/links"}
    plot = next(v for k, v in panels.items() if k.startswith("Plot!"))
    fields = [p["value"].removeprefix("/errors.") for p in plot["paths"]]
    assert fields == ["estimation_error", "centroid_error", "formation_error"]
    assert set(fields) <= set(fx.ERRORS_SCHEMA["properties"])
    log = next(v for k, v in panels.items() if k.startswith("RosOut!"))
    assert log["topicToRender"] == "/faults"


def test_draw_scene_draws_the_exported_channels(tmp_path: Path, dirs) -> None:
    path, _sc, _trace = dirs["faulty"]
    png = fx.draw_scene(path / fx.OUTPUT, tmp_path / "scene.png", times_s=[0.0, 0.7, 3.5])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
