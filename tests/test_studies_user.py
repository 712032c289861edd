"""``formation calibrate`` and ``formation sweep`` as a new user met them (issue 29, items 4 and 5).

calibrate runs the reference simulator unless asked for the runtime, with a line per run; the
sweep's report says what its numbers are, and sweep.png names the scenario, what was swept and
the units, in type large enough to read.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from experiment.scenario import dumps, load
from formation.cli import main

pytestmark = pytest.mark.timeout(180)


def invoke(*args: object) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def test_calibrate_runs_the_reference_simulator_by_default_with_a_line_per_run(monkeypatch: pytest.MonkeyPatch
                                                                              ) -> None:
    import formation.studies.calibrate as calibrate

    def no_runtime(*args: Any) -> Any:
        raise AssertionError("calibrate started a runtime run")

    monkeypatch.setattr(calibrate, "_runtime_run", no_runtime)
    code, out, err = invoke("calibrate", "--runs", "2")  # the paper's unicycles: the simulator's point robots
    assert code == 0, err
    assert "reference simulator" in out and "<- arm_after" in out, out
    lines = err.strip().splitlines()
    assert "reference simulator" in lines[0] and "2 fault-free run" in lines[0], lines
    runs = [line for line in lines if "fault-free run" in line and " of 2" in line]
    assert len(runs) == 2 and "seed 1" in runs[0] and "seed 2" in runs[1], lines
    assert all(line.rstrip().endswith(" s") for line in runs), runs  # how long each took
    # the same numbers as the simulator's own with --robot point (what calibrate printed before)
    _, same, _ = invoke("calibrate", "--runs", "2", "--robot", "point")
    assert same.splitlines()[1:] == out.splitlines()[1:]  # the first names the scenario's unicycles
    # the runtime only when asked for (and a unicycle cannot go to the point-robot simulator)
    code, _, err = invoke("calibrate", "--robot", "unicycle")
    assert code == 2 and "--runtime" in err, err
    with pytest.raises(AssertionError, match="runtime run"):
        invoke("calibrate", "--runs", "1", "--runtime")


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished sweep of a short paper scenario over two noise levels and two seeds."""
    from formation.studies import sweep as sw

    tmp = tmp_path_factory.mktemp("sweep")
    doc = copy.deepcopy(load("paper").raw)
    doc["duration"] = 25.0
    doc["faults"] = [{"link": [1, 2], "start": 10.0, "end": 15.0, "kind": "drop"}]
    doc["actuator_faults"] = [{"agent": 3, "start": 18.0, "kind": "stuck"}]
    (tmp / "short.toml").write_text(dumps(doc))
    sw.sweep(str(tmp / "short.toml"), tmp / "out", [sw.parse_set("noise.position_std=0.005,0.02")], [1, 2], jobs=1)
    return tmp / "out"


def test_the_sweep_report_says_what_its_cells_are_and_their_units(swept: Path) -> None:
    code, out, err = invoke("sweep", "--report", swept)
    assert code == 0, err
    assert "median (p10, p90)" in out, out
    header = next(line for line in out.splitlines() if line.startswith("| noise.position_std"))
    assert "final.estimation_error [m]" in header and ".first [s]" in header, header
    assert "| 0.005 | 2 |" in out


def test_sweep_png_names_the_scenario_and_the_swept_key_with_units_in_readable_type(swept: Path) -> None:
    from formation.studies import sweep as sw

    rows = [dict(r) for r in sw.read_csv(swept / "sweep.csv")]
    fig = sw.build_figure(rows, ["noise.position_std"], "short")
    title = fig.get_suptitle()
    assert "short" in title and "noise.position_std" in title, title
    for ax in fig.axes:
        label = ax.get_ylabel()
        assert label.endswith("[m]") or label.endswith("[s]"), label
        for tick in [*ax.get_xticklabels(), *ax.get_yticklabels(), ax.xaxis.label, ax.yaxis.label]:
            assert tick.get_fontsize() >= 9, (label, tick.get_text(), tick.get_fontsize())
    assert (swept / "sweep.png").is_file()
