"""``formation sim`` as a new user met it (issue 29, items 2 and 8).

``--centralized`` on the built-in scenario (whose ``[fdi]`` table is on) runs
with fault detection off and says so once; fault windows in ``summary.json``
read as ``faults.jsonl`` writes their times; the estimation error the
simulator writes is the one a run's recording gives from the same x and xhat,
bit for bit.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from agents.references import team_desired_sigma2
from experiment.scenario import load, parse
from formation.cli import main
from formation.results import metrics
from formation.sim.simulator import run_fdi, simulate_fdi

pytestmark = pytest.mark.timeout(180)


def invoke(*args: object) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def test_centralized_on_the_builtin_scenario_turns_fault_detection_off_and_says_so_once(tmp_path: Path) -> None:
    code, out, err = invoke("sim", "--centralized", "--out", tmp_path / "central", "--no-figures")
    assert code == 0, err
    said = [line for line in err.splitlines() if "fault detection" in line]
    assert len(said) == 1 and "--centralized" in said[0] and "off" in said[0], err
    summary = json.loads((tmp_path / "central" / "summary.json").read_text())
    assert summary.get("fdi") is None and not (tmp_path / "central" / "fdi.jsonl").exists()
    assert "final errors" in out
    # asked for explicitly, detection and the centralized baseline still contradict each other
    code, _, err = invoke("sim", "--centralized", "--fdi", "report", "--out", tmp_path / "both", "--no-figures")
    assert code == 2 and "--centralized runs no observer" in err, err
    code, _, err = invoke("sim", "--centralized", "--fdi", "off", "--out", tmp_path / "off", "--no-figures")
    assert code == 0 and "fault detection" not in err, err  # off as asked: nothing to say


def faulty_paper(**fdi: Any) -> Any:
    """The paper's scenario with a link fault starting at step 102 (t = 102 dt, as a panel puts it in), robot 2
    down a while and robot 3 stuck from 18 s."""
    doc = copy.deepcopy(load("paper").raw)
    dt = doc["dt"]
    doc["fdi"].update(fdi)
    doc["faults"] = [{"link": [1, 2], "kind": "drop", "start": 102 * dt, "end": 202 * dt}]
    doc["crashes"] = [{"agent": 2, "at": 161 * dt, "restart": 241 * dt}]
    doc["actuator_faults"] = [{"agent": 3, "kind": "stuck", "start": 18.0}]
    return parse(doc, "faulty-paper")


def test_summary_windows_read_as_the_fault_log_writes_them() -> None:
    sc = faulty_paper()
    assert sc.raw["faults"][0]["start"] == 5.1000000000000005  # the exact t_k the runtime compares
    _, summ, _ = run_fdi(sc)
    by_table = {w["table"]: w for w in summ["windows"]}
    logged = float(f"{102 * sc.dt:.12g}")  # faultdesk's faults.jsonl "t"
    assert by_table["faults"]["start"] == logged == 5.1 and by_table["faults"]["end"] == 10.1
    assert by_table["crashes"]["start"] == 8.05 and by_table["crashes"]["end"] == 12.05
    assert by_table["actuator_faults"]["start"] == 18.0


@pytest.mark.parametrize("action", ["report", "exclude"])
def test_the_estimation_error_is_the_one_the_recording_gives_bit_for_bit(action: str) -> None:
    """A lockstep run's error series is computed from its recorded x and xhat (replay: metrics.team_errors);
    those equal the simulator's bit for bit, so the simulator's own series must come out of the same sums."""
    sc = faulty_paper(action=action)
    trace, fdi = simulate_fdi(sc)
    assert trace.xhat.shape[0] == trace.t.size  # every step kept: the recomputation sees what a recording holds
    team = trace.team
    sigma2_d = (sc.desired(trace.t).sigma2 if team is None
                else team_desired_sigma2(sc.desired_team, trace.t, team, sc.dim))
    again = metrics.team_errors(trace.x, trace.xhat, trace.sigma1_d, sigma2_d, team)
    if action == "exclude":
        assert team is not None and not team.all()  # robot 3 left the team
    for name, series in again.items():
        np.testing.assert_array_equal(getattr(trace, name), series, err_msg=name)


def test_the_progress_of_a_completed_run_ends_at_its_last_step(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """The orchestrator reported steps up to 1199 (its last tick still queued when the run ended): the bar
    still ends at 1200 of 1200, the step the recording reached."""
    import formation.progress as progress
    import formation.runtime.orchestrator as orchestrator
    from formation.sim.simulator import run as simulate_run

    ended: list[tuple[int, int | None]] = []

    class Recorded(progress.Progress):
        def close(self) -> None:
            if self.total is not None:
                ended.append((self.done, self.total))
            super().close()

    sc = load("paper")
    _, summ = simulate_run(sc)

    def fake_run(spec: str, out: Path, opts: Any, net: Any, report: Any) -> Any:
        report(0, sc.n_steps)
        for _ in range(sc.n_steps - 1):
            report(1, sc.n_steps)
        return type("Orch", (), {"outcome": orchestrator.Outcome("completed", summ, sc.n_steps)})()

    monkeypatch.setattr(orchestrator, "run", fake_run)
    monkeypatch.setattr(progress, "Progress", Recorded)
    code, out, err = invoke("run", "--fdi", "exclude", "--clock", "sim", "--out", tmp_path / "fdi", "--no-figures")
    assert code == 0, err
    assert ended == [(sc.n_steps, sc.n_steps)], ended
