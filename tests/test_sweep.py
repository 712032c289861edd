"""``formation sweep``: the grid, the pool and a Dask cluster giving the same rows, resuming, lockstep cases."""

from __future__ import annotations

import copy
import csv
import json
from pathlib import Path

import pytest
from e2e_helpers import run_cli

from experiment.scenario import dumps, load
from formation.studies import sweep as sw

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")


def short_paper(tmp_path: Path, duration: float = 30.0) -> Path:
    """The paper's experiment, 30 s, a link dropped for 5 s and robot 3 stuck from 18 s (report)."""
    doc = copy.deepcopy(load("paper").raw)
    doc["duration"] = duration
    doc["faults"] = [{"link": [1, 2], "start": 10.0, "end": 15.0, "kind": "drop"}]
    doc["actuator_faults"] = [{"agent": 3, "start": 18.0, "kind": "stuck"}]
    path = tmp_path / "short.toml"
    path.write_text(dumps(doc))
    return path


def rows_of(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(fh)]


def test_the_grid_sets_dotted_keys_and_array_entries(tmp_path: Path) -> None:
    base = copy.deepcopy(load(short_paper(tmp_path)).raw)
    cases = sw.expand(base, [sw.parse_set("gains.ko=0.4,0.6"), sw.parse_set("faults[0].end=12.0,20.0")],
                      [1, 2], "s.toml")
    assert len(cases) == 8 and len({c.id for c in cases}) == 8
    first = cases[0]
    assert first.doc["gains"]["ko"] == 0.4 and first.doc["faults"][0]["end"] == 12.0 and first.doc["seed"] == 1
    assert base["gains"]["ko"] == 0.6  # the base document is not changed
    assert sw.parse_set("initial.positions=[[0, 0], [1, 1]],[[2, 2], [3, 3]]").values == (
        [[0, 0], [1, 1]], [[2, 2], [3, 3]])
    assert sw.parse_set('fdi.action="exclude",report').values == ("exclude", "report")
    assert sw.parse_seeds("1-3,7", 0) == [1, 2, 3, 7] and sw.parse_seeds(None, 5) == [5]


@pytest.mark.parametrize(("args", "message"), [
    (["--set", "gains.kx=1,2"], "unknown key 'gains.kx'"),
    (["--set", "gainz.ko=1"], "the scenario has no table 'gainz'"),
    (["--set", "faults[3].p=0.1"], "'faults' has no entry [3]"),
    (["--set", "gains.ko=-1"], "gain ko must be a finite number > 0"),
    (["--set", "gains.ko"], "expected KEY=V1,V2"),
    (["--set", "gains.ko=1", "--set", "gains.ko=2"], "a key is given twice"),
    (["--seeds", "3-1"], "'3-1' is not a range"),
])
def test_bad_sweep_arguments_fail_in_one_line_naming_the_key(tmp_path: Path, args: list[str], message: str) -> None:
    r = run_cli(["sweep", short_paper(tmp_path), "--out", tmp_path / "out", *args], timeout=60)
    assert r.returncode != 0
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_a_failing_case_is_a_row_not_an_exception() -> None:
    row = sw.run_case({"id": "x", "params": [["gains.ko", 0.5]], "seed": 1, "doc": {"n_agents": 1}, "clock": "sim",
                       "source": "s.toml", "dir": "."})
    assert row["status"] == "error" and "n_agents" in row["error"] and row["gains.ko"] == 0.5


@pytest.mark.timeout(300)
def test_the_pool_and_a_dask_cluster_give_the_same_rows(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    spec = short_paper(tmp_path)
    sets = [sw.parse_set("gains.ko=0.5,0.7")]
    pool = sw.sweep(str(spec), tmp_path / "pool", sets, [1, 2], jobs=2, figures=False)
    assert pool.engine == "a local process pool of 2" and pool.ran == 4 and not pool.failed
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        dask = sw.sweep(str(spec), tmp_path / "dask", sets, [1, 2], scheduler=cluster.scheduler_address,
                        figures=False)
    assert dask.engine.startswith("the Dask cluster at tcp://127.0.0.1") and dask.ran == 4
    assert rows_of(tmp_path / "pool" / "sweep.csv") == rows_of(tmp_path / "dask" / "sweep.csv")
    rows = rows_of(tmp_path / "pool" / "sweep.csv")
    assert [r["gains.ko"] for r in rows] == ["0.5", "0.5", "0.7", "0.7"] and [r["seed"] for r in rows] == [
        "1", "2", "1", "2"]
    for r in rows:  # the summary, flattened: errors, the fault windows' recovery, the detection delays
        assert float(r["final.formation_error"]) > 0 and r["windows[0].kind"] == "drop"
        assert float(r["windows[0].peak.formation"]) > 0 and r["windows[0].extra_formation_integral"] != ""
        assert r["fdi.detection_delay_s[0].first"] != "" and r["fdi.false_isolations.count"] == "0"
    grid = json.loads((tmp_path / "pool" / "sweep.json").read_text())
    assert grid["set"] == [{"key": "gains.ko", "values": [0.5, 0.7]}] and grid["seeds"] == [1, 2]
    assert "[fdi]" in grid["text"] and len(grid["sha256"]) == 64


@pytest.mark.timeout(300)
def test_an_interrupted_sweep_resumes_to_the_same_rows(tmp_path: Path) -> None:
    spec = short_paper(tmp_path)
    sets = [sw.parse_set("noise.position_std=0.005,0.02")]
    whole = sw.sweep(str(spec), tmp_path / "whole", sets, [1, 2], jobs=1, figures=False)

    def stop_after_two(done: int, total: int) -> None:
        if done >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.sweep(str(spec), tmp_path / "cut", sets, [1, 2], jobs=1, figures=False, progress=stop_after_two)
    assert len(rows_of(tmp_path / "cut" / "sweep.csv")) == 2  # what finished is kept
    resumed = sw.sweep(str(spec), tmp_path / "cut", sets, [1, 2], jobs=1)
    assert resumed.resumed == 2 and resumed.ran == 2 and whole.ran == 4
    assert rows_of(tmp_path / "cut" / "sweep.csv") == rows_of(tmp_path / "whole" / "sweep.csv")
    assert (tmp_path / "cut" / "sweep.png").is_file()
    r = run_cli(["sweep", "--report", tmp_path / "cut"], timeout=60)
    assert r.returncode == 0 and "## noise.position_std" in r.stdout and "| 0.005 | 2 |" in r.stdout, r.stdout
    with pytest.raises(sw.SweepError, match="holds another sweep"):
        sw.sweep(str(spec), tmp_path / "cut", sets, [1, 2, 3], jobs=1)


@pytest.mark.beside
@pytest.mark.e2e
@pytest.mark.timeout(300)
def test_lockstep_cases_are_the_real_processes_and_equal_the_simulator(tmp_path: Path) -> None:
    spec = short_paper(tmp_path, duration=20.0)
    sim = sw.sweep(str(spec), tmp_path / "sim", [], [1, 2], jobs=1, figures=False)
    lock = sw.sweep(str(spec), tmp_path / "lock", [], [1, 2], clock="lockstep", jobs=1, figures=False)
    assert not lock.failed, lock.failed
    for a, b in zip(sim.rows, lock.rows, strict=True):
        for key in ("final.estimation_error", "final.centroid_error", "final.formation_error"):
            assert abs(a[key] - b[key]) <= 1e-9, key
        assert a["fdi.isolations.count"] == b["fdi.isolations.count"]
    assert (tmp_path / "lock" / "cases" / lock.cases[0].id / "recording.mcap").is_file()
