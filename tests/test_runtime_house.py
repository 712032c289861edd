"""End-to-end: what a new user ran into, fixed: other dimensions, interrupted and failed runs, lone processes.

Every test runs the real CLI as OS processes with real Zenoh peers on
loopback and waits on ticks, tokens or exit codes, never on a sleep.
"""

from __future__ import annotations

import json
import signal
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import (
    FormationProcess,
    TickWatch,
    listening_peer,
    reference_trace,
    run_args,
    run_cli,
    scenario_doc,
    still_running,
    unique_ns,
    write_scenario,
)
from test_figures import png_title

from bus.recording import read_recording
from formation.sim.simulator import Trace

pytestmark = pytest.mark.e2e

STARTUP_S = 40.0




def scenario_in(dim: int, **overrides: object) -> dict:
    """The small 4-robot scenario in dimension `dim`, with no [world] section (point robots by default)."""
    positions = {1: [[0.0], [2.0], [1.5], [-0.5]],
                 2: [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]],
                 3: [[0.0, 0.0, 0.0], [2.0, 0.0, 1.0], [2.0, 2.0, 0.0], [0.0, 2.0, 1.0]]}[dim]
    doc = scenario_doc(dim=dim, centroid={"kind": "static", "point": [1.0] * dim},
                       formation={"kind": "offsets", "offsets": [[0.6 * (i - 1.5)] * dim for i in range(4)]},
                       initial={"positions": positions}, **overrides)
    doc.pop("world", None)
    return doc


# --------------------------------------------------------------------------- other dimensions

@pytest.mark.timeout(180)
@pytest.mark.parametrize("dim", [1, 3])
def test_point_robots_off_the_plane_run_in_lockstep_and_equal_the_simulator(tmp_path: Path, dim: int) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_in(dim))
    out = tmp_path / "run"
    r = run_cli([*run_args(scenario, out, robot=None, namespace=unique_ns("hd"))], timeout=150)
    assert r.returncode == 0, r.stderr
    got, ref = Trace.load(out / "trace.npz"), reference_trace(scenario, robot=None)
    assert got.x.shape == ref.x.shape == (101, 4, dim)
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    assert json.loads((out / "run.json").read_text())["robot"] == "point"
    assert not (out / "foxglove.mcap").exists()  # --no-export


@pytest.mark.timeout(120)
def test_point_robots_in_3d_run_in_real_time(tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_in(3, duration=3.0))
    out = tmp_path / "run"
    r = run_cli(["run", scenario, "--out", out, "--clock", "real", "--namespace", unique_ns("hr")], timeout=100)
    assert r.returncode == 0, r.stderr
    trace = Trace.load(out / "trace.npz")
    assert trace.x.shape == (61, 4, 3) and np.isfinite(trace.x).all()
    assert trace.formation_error[-1] < 0.5 * trace.formation_error[0]
    assert (out / "fig3_paths.png").is_file()
    from formation.foxglove.export import check

    assert check(out / "foxglove.mcap")["/world/robots"] == 61  # written by the run, every message decodes


@pytest.mark.timeout(60)
def test_what_the_world_cannot_do_is_refused_before_anything_is_spawned(tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", {**scenario_in(3), "world": {"collisions": True}})
    r = run_cli(["run", scenario, "--out", tmp_path / "run", "--clock", "sim"], timeout=30)
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"Error: {scenario}: 'world.collisions' needs dim = 2 (robot bodies live in a planar pymunk space); "
        "got dim = 3"], r.stderr
    assert not (tmp_path / "run").exists()
    r = run_cli(["run", write_scenario(tmp_path / "t.toml", scenario_in(3)), "--out", tmp_path / "run",
                 "--robot", "unicycle"], timeout=30)
    assert r.returncode == 1 and "--robot 'unicycle' is planar and needs dim = 2" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- interrupted and failed runs

def _start_long_run(launch: Callable[..., FormationProcess], tmp_path: Path, ns: str,
                    until_step: int) -> tuple[FormationProcess, Path]:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=120.0))
    out = tmp_path / "run"
    with listening_peer(ns) as (session, endpoint):
        ticks = TickWatch(session, ns)
        proc = launch(run_args(scenario, out, clock="sim", namespace=ns, connect=[endpoint]))
        try:
            ticks.wait_for_step(until_step, STARTUP_S, proc)
        finally:
            ticks.close()
    return proc, out


@pytest.mark.timeout(120)
def test_an_interrupted_run_leaves_partial_results_and_says_how_far_it_got(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, out = _start_long_run(launch, tmp_path, unique_ns("hi"), until_step=100)
    proc.proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130, proc.describe()
    err = proc.stderr()
    summary = json.loads((out / "summary.json").read_text())
    last = summary["partial"]["last_step"]
    assert 100 <= last < 2400 and summary["partial"]["n_steps"] == 2400, summary
    assert f"reached step {last} of 2400" in err and "partial trace.npz, summary.json" in err, err
    assert "Traceback" not in err
    trace = Trace.load(out / "trace.npz")
    assert trace.x.shape[0] == last + 1 and np.isfinite(trace.x).all() and np.isfinite(trace.xhat).all()
    # the steps it reached are the simulator's
    ref = reference_trace(out / "scenario.toml")
    np.testing.assert_allclose(trace.x, ref.x[: last + 1], rtol=0, atol=1e-9)
    run = json.loads((out / "run.json").read_text())
    assert run["state"] == "interrupted" and run["last_step"] == last and run["completed"] is False
    assert summary["partial"]["t"] == float(f"{last * 0.05:.12g}")  # on the step grid, no float noise
    # the robots' counters are kept: what they answered when the run was stopped
    status = json.loads((out / "status.json").read_text())
    assert set(status) == {"1", "2", "3", "4"} and status == run["status"], status
    assert all(r["last_step"] >= 100 and r["counters"]["received"] > 0 for r in status.values()), status


@pytest.mark.timeout(120)
def test_a_killed_orchestrator_leaves_a_recording_that_plot_rebuilds(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, out = _start_long_run(launch, tmp_path, unique_ns("hk"), until_step=100)
    children = proc.descendants()
    proc.proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert not still_running(children, timeout=15.0), "children outlived their killed parent"
    assert not (out / "trace.npz").exists() and not (out / "recording.mcap").exists()  # it never merged
    # every process's own record is there: the orchestrator's cut short by the SIGKILL (no summary section),
    # the children's closed when they saw their parent gone
    reader = read_recording(out / "records" / "orchestrator.mcap")
    assert sum(1 for _ in reader) > 0 and reader.truncated, "a SIGKILL leaves no MCAP summary section"
    world = read_recording(out / "records" / "world.mcap")
    assert sum(1 for _ in world) > 100 and not world.truncated

    r = run_cli(["plot", out], timeout=60)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    last = summary["partial"]["last_step"]
    assert 100 <= last < 2400, summary  # the records lose nothing that was published
    assert f"reached step {last} of 2400" in r.stdout, r.stdout
    assert "orchestrator.mcap was cut short" in r.stdout, r.stdout
    assert Trace.load(out / "trace.npz").x.shape[0] == last + 1
    assert (out / "errors.png").is_file()
    # the figures say the run did not complete, and where they end (also when drawn again)
    assert f"the run was interrupted at step {last} of 2400" in png_title(out / "errors.png")
    assert run_cli(["plot", out], timeout=60).returncode == 0
    assert f"interrupted at step {last} of 2400" in png_title(out / "fig3_paths.png")
    run = json.loads((out / "run.json").read_text())
    assert run["state"] == "interrupted" and run["rebuilt"] is True


@pytest.mark.timeout(120)
def test_a_failed_rerun_leaves_nothing_of_the_earlier_run(tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=1.0))
    out = tmp_path / "run"
    r = run_cli(["run", scenario, "--out", out, "--clock", "sim", "--namespace", unique_ns("ha")], timeout=100)
    assert r.returncode == 0, r.stderr
    assert (out / "fig3_paths.png").is_file() and (out / "summary.json").is_file()

    # the same directory again, with a start-up that cannot succeed
    r = run_cli(["run", scenario, "--out", out, "--clock", "sim", "--namespace", unique_ns("hb"),
                 "--startup-timeout", "0.01"], timeout=100)
    assert r.returncode == 1, r.stderr
    assert "did not come alive within 0.01 s" in r.stderr and "robot 1" in r.stderr, r.stderr
    assert "no results written" in r.stderr, r.stderr
    left = sorted(p.name for p in out.iterdir())
    assert not {"summary.json", "trace.npz", "fig3_paths.png", "status.json"} & set(left), left
    run = json.loads((out / "run.json").read_text())
    assert run["state"] == "failed" and "did not come alive" in run["error"]


# --------------------------------------------------------------------------- lone processes

@pytest.mark.timeout(60)
@pytest.mark.parametrize("command", [["agent", "--id", "2"], ["world"]], ids=["agent", "world"])
def test_a_lone_process_that_times_out_says_why_in_one_line(command: list[str]) -> None:
    ns = unique_ns("hl")
    r = run_cli([*command, "paper", "--namespace", ns, "--startup-timeout", "1"], timeout=40)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    label = "robot 2" if command[0] == "agent" else "world"
    assert lines[0].startswith(f"{label}: pid ") and len(lines) == 2, lines
    # the first thing a process asks for is the orchestrator's scenario (to check its own against it)
    assert lines[1] == (f"{label}: error: no sign of the orchestrator after 1 s (nothing answered on "
                        f"{ns}/scenario)"), lines


@pytest.mark.timeout(60)
def test_a_listen_port_in_use_is_one_line(tmp_path: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = run_cli(["run", "paper", "--clock", "sim", "--out", tmp_path / "run", "--namespace", unique_ns("hp"),
                     "--listen", f"tcp/127.0.0.1:{port}"], timeout=40)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    first = r.stderr.strip().splitlines()[0]
    assert first.startswith("Error: cannot open the orchestrator's Zenoh session") and "in use" in first, r.stderr
