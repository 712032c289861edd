"""Scenario files: the paper's scenario, named validation errors, topology warnings (Remark 6.1)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import noiseless_doc

from agents.references import Waypoints
from experiment.scenario import ScenarioError, TopologyWarning, dumps, load, loads, parse
from formation.sim import simulator as sim
from topology.generators import ring
from topology.schedule import LinkFault


def test_paper_scenario() -> None:
    sc = load("paper")
    assert sc is not None and sc.name == "paper"
    assert (sc.n_agents, sc.dim, sc.duration, sc.dt) == (5, 2, 60.0, 0.05)
    assert (sc.gains.ko, sc.gains.k1c, sc.gains.k2c) == (0.6, 0.5, 0.5)
    assert sc.schedule.initial == ring(5)
    assert sc.schedule.switches == () and sc.schedule.faults == ()
    assert isinstance(sc.centroid, Waypoints) and sc.centroid.length == pytest.approx(5.2)
    assert sc.initial_estimates == "zero"
    np.testing.assert_array_equal(sc.initial_estimate_array(), 0.0)
    assert sc.n_steps == 1200 and sc.times().shape == (1201,)
    assert load().raw == sc.raw


def test_parse_fields() -> None:
    doc = noiseless_doc(
        faults=[{"link": [2, 1], "kind": "drop", "start": 1.0, "end": 2.0},
                {"link": [3, 4], "kind": "loss", "start": 0.5, "p": 0.25}],
        actuator_faults=[{"agent": 2, "kind": "bias", "start": 1.0, "end": 3.0, "bias": [0.1, -0.2]}],
        noise={"position_std": 0.01},
    )
    doc["topology"]["switch"] = [{"at": 2.5, "edges": [[1, 2], [2, 3], [3, 4]]}]
    doc["initial"]["estimates"] = "own"
    sc = parse(doc, "doc.toml")
    assert sc.source == "doc.toml" and sc.position_std == 0.01 and sc.seed == 3
    assert sc.tolerance == 0.01  # default
    assert sc.schedule.faults == (LinkFault((2, 1), 1.0, 2.0, "drop"),
                                  LinkFault((3, 4), 0.5, float("inf"), "loss", 0.25))
    assert [at for at, _ in sc.schedule.graphs()] == [0.0, 2.5]
    assert sc.schedule.graph_at(3.0).edges == ((1, 2), (2, 3), (3, 4))
    (f,) = sc.actuator_faults
    assert (f.agent, f.kind, f.start, f.end, f.bias) == (2, "bias", 1.0, 3.0, (0.1, -0.2))
    xhat = sc.initial_estimate_array()
    np.testing.assert_array_equal(xhat[np.arange(4), np.arange(4)], sc.initial_positions)
    xhat[np.arange(4), np.arange(4)] = 0.0
    np.testing.assert_array_equal(xhat, 0.0)


def test_actuator_fault_without_end_lasts_to_the_end() -> None:
    sc = parse(noiseless_doc(actuator_faults=[{"agent": 1, "kind": "stuck", "start": 2.0}]))
    (f,) = sc.actuator_faults
    assert f.end == float("inf") and f.active(1e9) and not f.active(1.99)
    with pytest.raises(ScenarioError, match=r"'actuator_faults\[0\]\.end' must be finite"):
        parse(noiseless_doc(actuator_faults=[{"agent": 1, "kind": "stuck", "start": 2.0, "end": float("inf")}]))


def test_random_box_is_seeded() -> None:
    doc = noiseless_doc(initial={"random_box": [[0.0, 1.0], [2.0, 3.0]]})
    a, b = parse(doc), parse(doc)
    np.testing.assert_array_equal(a.initial_positions, b.initial_positions)
    assert a.initial_positions.shape == (4, 2)
    assert np.all(a.initial_positions >= [0.0, 1.0]) and np.all(a.initial_positions <= [2.0, 3.0])
    c = parse(noiseless_doc(initial={"random_box": [[0.0, 1.0], [2.0, 3.0]]}, seed=4))
    assert not np.array_equal(a.initial_positions, c.initial_positions)


# ------------------------------------------------------------------------- bad input
def _set(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    *heads, last = path.split(".")
    node = doc
    for h in heads:
        node = node[h]
    node[last] = value
    return doc


BAD: list[tuple[str, Any, str]] = [
    # (dotted key to set, value, regex the message must contain after the source)
    ("speed", 1.0, r"unknown key 'speed'"),
    ("gains.kx", 1.0, r"unknown key 'gains\.kx'"),
    ("centroid.radius", 1.0, r"unknown key 'centroid\.radius'"),
    ("n_agents", 1, r"'n_agents' must be >= 2"),
    ("n_agents", "4", r"'n_agents' must be of type int"),
    ("n_agents", True, r"'n_agents' must be of type int"),
    ("dim", 0, r"'dim' must be >= 1"),
    ("gains.ko", 0.0, r"\[gains\] gain ko must be a finite number > 0"),
    ("gains.k1c", -0.5, r"\[gains\] gain k1c must be a finite number > 0"),
    ("gains.k2c", 0, r"\[gains\] gain k2c must be a finite number > 0"),
    ("topology.edges", [[1, 2], [2, 5]], r"'topology\.edges' \(t=0\): edge \[2, 5\] names robot 5"),
    ("topology.edges", [[1, 2.7], [2, 3]], r"'topology\.edges' \(t=0\): edge \[1, 2\.7\]: robot ids must be integers"),
    ("topology.edges", [[1, 1]], r"'topology\.edges' \(t=0\): edge \[1, 1\] is a self loop"),
    ("topology.switch", [{"at": 2.0, "edges": [[0, 1]]}],
     r"'topology\.switch\[0\]\.edges' \(t=2\): edge \[0, 1\] names robot 0"),
    ("topology.switch", [{"at": 2.0, "edges": [[1, 2]], "when": 1}], r"unknown key 'topology\.switch\[0\]\.when'"),
    ("formation", {"kind": "offsets", "offsets": [[0, 0], [1, 0], [0, 1]]},
     r"'formation\.offsets' must hold 4 offsets .* of dimension 2; got shape \[3, 2\]"),
    ("formation", {"kind": "offsets", "offsets": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]},
     r"'formation\.offsets' must hold 4 offsets .* of dimension 2; got shape \[4, 3\]"),
    ("formation", {"kind": "offsets", "offsets": [[0, 0], [1], [0, 1], [1, 1]]}, r"'formation\.offsets'"),
    ("formation.kind", "square", r"'formation\.kind' must be 'offsets' or 'circle'"),
    ("dt", 0.0, r"'dt' must be > 0"),
    ("dt", -0.01, r"'dt' must be > 0"),
    ("dt", 10.0, r"'dt' \(10 s\) is longer than 'duration'"),
    ("duration", 0.0, r"'duration' must be > 0"),
    ("faults", [{"link": [1, 9], "kind": "drop", "start": 0.0}],
     r"'faults\[0\]\.link' names robot 9, which does not exist"),
    ("faults", [{"link": [1, 2], "kind": "jam", "start": 0.0}], r"'faults\[0\]\.kind'"),
    ("faults", [{"link": [1, 2], "kind": "loss", "start": 0.0, "p": 1.5}], r"'faults\[0\]\.p' must be in \[0, 1\]"),
    ("faults", [{"link": [1, 2], "kind": "drop", "start": 2.0, "end": 1.0}], r"'faults\[0\]\.end'"),
    ("actuator_faults", [{"agent": 5, "kind": "stuck", "start": 0.0}],
     r"'actuator_faults\[0\]\.agent' names robot 5, which does not exist"),
    ("actuator_faults", [{"agent": 0, "kind": "stuck", "start": 0.0}], r"'actuator_faults\[0\]\.agent'"),
    ("actuator_faults", [{"agent": 1, "kind": "bias", "start": 0.0, "bias": [1.0]}],
     r"'actuator_faults\[0\]\.bias' must have shape 2"),
    ("actuator_faults", [{"agent": 1, "kind": "spin", "start": 0.0}], r"'actuator_faults\[0\]\.kind'"),
    ("centroid.kind", "spiral", r"'centroid\.kind' must be one of"),
    ("centroid", {"kind": "static", "point": [1.0, 2.0, 3.0]}, r"'centroid\.point' must have shape 2"),
    ("initial.positions", [[0.0, 0.0]], r"'initial\.positions' must have shape 4x2"),
    ("initial.estimates", "guess", r"'initial\.estimates'"),
    ("noise.position_std", -1.0, r"'noise\.position_std' must be >= 0"),
    ("world.robot", "tank", r"'world\.robot'"),
    ("tolerance", float("nan"), r"'tolerance' must be finite"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD, ids=[f"{k}={v!r}"[:40] for k, v, _ in BAD])
def test_bad_input_names_key_and_source(key: str, value: Any, message: str) -> None:
    doc = noiseless_doc()
    if key.startswith("noise."):
        doc["noise"] = {}
    _set(doc, key, value)
    with pytest.raises(ScenarioError, match=r"^bad\.toml: .*" + message):
        parse(doc, "bad.toml")


def test_missing_required_table() -> None:
    doc = noiseless_doc()
    del doc["gains"]
    with pytest.raises(ScenarioError, match=r"x\.toml: 'gains' table is required"):
        parse(doc, "x.toml")
    doc = noiseless_doc()
    del doc["gains"]["k2c"]
    with pytest.raises(ScenarioError, match=r"x\.toml: 'gains\.k2c' is required"):
        parse(doc, "x.toml")


def test_bad_toml() -> None:
    with pytest.raises(ScenarioError, match=r"^broken\.toml: not valid TOML"):
        loads("n_agents = \n[gains", source="broken.toml")


def test_errors_from_a_file_name_the_file(tmp_path: Path) -> None:
    text = (Path(__file__).parent.parent / "experiment" / "scenarios" / "paper.toml").read_text()
    bad = tmp_path / "typo.toml"
    bad.write_text(text.replace("\nk2c = 0.5", "\nk2c = 0.5\nkx = 1.0"))
    with pytest.raises(ScenarioError, match=re.escape(str(bad)) + r": unknown key 'gains\.kx'"):
        load(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text(text + "\n[gains\n")
    with pytest.raises(ScenarioError, match=re.escape(str(broken)) + ": not valid TOML"):
        load(str(broken))
    good = tmp_path / "good.toml"
    good.write_text(text)
    assert load(good).source == str(good)
    with pytest.raises(ScenarioError, match="no such file, and not a built-in scenario"):
        load(tmp_path / "missing.toml")


# -------------------------------------------------------------------------- warnings
def _parse_warning(doc: dict[str, Any], message: str):
    with pytest.warns(TopologyWarning, match=message) as record:
        sc = parse(doc, "warn.toml")
    assert len([w for w in record if issubclass(w.category, TopologyWarning)]) == 1
    return sc


def _still_runs(sc) -> None:
    trace = sim.simulate(sc)
    assert trace.x.shape == (sc.n_steps + 1, sc.n_agents, sc.dim)
    assert np.all(np.isfinite(trace.x)) and np.all(np.isfinite(trace.estimation_error))


def test_warning_disconnected_at_start() -> None:
    doc = noiseless_doc(topology={"edges": [[1, 2], [3, 4]]})
    sc = _parse_warning(
        doc, r"warn\.toml: the undirected graph in force from t = 0 s to the end is not connected.*Remark 6\.1")
    _still_runs(sc)


def test_warning_disconnected_at_switch() -> None:
    doc = noiseless_doc()
    doc["topology"]["switch"] = [{"at": 2.5, "edges": [[1, 2], [3, 4]]}, {"at": 4.0, "edges": [[1, 2], [2, 3], [3, 4]]}]
    sc = _parse_warning(doc, r"undirected graph in force from t = 2\.5 s to 4 s is not connected.*Remark 6\.1")
    _still_runs(sc)


def test_warning_directed_unbalanced_at_start() -> None:
    doc = noiseless_doc(topology={"directed": True, "edges": [[1, 2], [2, 3], [3, 4]]})
    sc = _parse_warning(
        doc, r"directed graph in force from t = 0 s to the end is not strongly connected and not balanced.*Remark 6\.1")
    _still_runs(sc)
    doc = noiseless_doc(topology={"directed": True, "edges": [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]})
    sc = _parse_warning(doc, r"directed graph in force from t = 0 s to the end is not balanced.*Remark 6\.1")
    _still_runs(sc)


def test_warning_directed_unbalanced_at_switch() -> None:
    doc = noiseless_doc(topology={"directed": True, "edges": [[1, 2], [2, 3], [3, 4], [4, 1]],
                                  "switch": [{"at": 1.5, "edges": [[1, 2], [2, 3], [3, 4], [4, 1], [2, 4]]}]})
    sc = _parse_warning(doc, r"directed graph in force from t = 1\.5 s to the end is not balanced.*Remark 6\.1")
    _still_runs(sc)


def test_no_warning_for_good_topologies() -> None:
    docs = [noiseless_doc(), noiseless_doc(topology={"directed": True, "edges": [[1, 2], [2, 3], [3, 4], [4, 1]]})]
    docs[0]["topology"]["switch"] = [{"at": 1.0, "edges": [[1, 2], [2, 3], [3, 4]]}]
    with warnings.catch_warnings():
        warnings.simplefilter("error", TopologyWarning)
        for doc in docs:
            assert parse(doc).check_topologies() == []
        load("paper")


# ------------------------------------------------------------------ misspelt keys (what a new user met)
TYPOS: list[tuple[str, str, str]] = [
    # (dotted key to rename, its misspelling, the one line expected)
    ("gains.k1c", "k1cc", "unknown key 'gains.k1cc' (did you mean 'k1c'?)"),
    ("n_agents", "n_agnets", "unknown key 'n_agnets' (did you mean 'n_agents'?)"),
    ("gains", "gain", "unknown key 'gain' (did you mean 'gains'?)"),
    ("centroid.point", "piont", "unknown key 'centroid.piont' (did you mean 'point'?)"),
    ("topology.edges", "edgse", "unknown key 'topology.edgse' (did you mean 'edges'?)"),
]


@pytest.mark.parametrize(("key", "typo", "message"), TYPOS, ids=[t for _, t, _ in TYPOS])
def test_a_misspelt_required_key_is_the_unknown_key_with_the_nearest_valid_name(
        key: str, typo: str, message: str) -> None:
    doc = noiseless_doc()
    *heads, last = key.split(".")
    table = doc
    for h in heads:
        table = table[h]
    table[typo] = table.pop(last)
    with pytest.raises(ScenarioError) as err:
        parse(doc, "typo.toml")
    assert str(err.value) == f"typo.toml: {message}"


def test_a_missing_key_beside_a_valid_one_is_still_missing() -> None:
    # k2c reads like k1c, but it is a valid key: k1c is what is missing
    doc = noiseless_doc()
    del doc["gains"]["k1c"]
    with pytest.raises(ScenarioError, match=r"^x\.toml: 'gains\.k1c' is required$"):
        parse(doc, "x.toml")
    doc = noiseless_doc()
    doc["gains"]["kx"] = 1.0  # nothing it could stand for: the nearest name, if any, is not made up
    with pytest.raises(ScenarioError, match=r"^x\.toml: unknown key 'gains\.kx'$"):
        parse(doc, "x.toml")


def test_a_script_misspelling_names_its_own_entry() -> None:
    from experiment.scenario import check_fault_tables

    with pytest.raises(ScenarioError) as err:
        check_fault_tables({"crashes": [{"agnet": 4, "at": 2.0}]}, "faults.toml", 5, 2)
    assert str(err.value) == "faults.toml: unknown key 'crashes[0].agnet' (did you mean 'agent'?)"
    with pytest.raises(ScenarioError, match=r"unknown key 'fault' \(did you mean 'faults'\?\)"):
        check_fault_tables({"fault": []}, "faults.toml", 5, 2)
    faults, crashes, _, _ = check_fault_tables({"crashes": [{"agent": 4, "at": 2.0}]}, "faults.toml", 5, 2)
    assert not faults and crashes[0].agent == 4


@pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")
def test_replay_times_are_written_short_and_act_at_the_same_steps() -> None:
    sc = parse(noiseless_doc(duration=60.0))
    k_start, k_end = 528, 981  # 528 x 0.05 = 26.400000000000002
    sc = sc.with_fault_tables({"faults": [{"link": [1, 2], "kind": "drop", "start": k_start * sc.dt,
                                           "end": k_end * sc.dt}],
                               "crashes": [{"agent": 3, "at": k_start * sc.dt, "restart": k_end * sc.dt}]})
    text = dumps(sc.to_doc())
    assert "start = 26.4\n" in text and "end = 49.05\n" in text and "at = 26.4\n" in text, text
    assert "restart = 49.05\n" in text and not re.search(r"\d\.\d{10,}", text), text
    again = loads(text)
    for t in (k_start - 1, k_start, k_end - 1, k_end):
        assert again.schedule.state_at(again.time(t)) == sc.schedule.state_at(sc.time(t)), t
