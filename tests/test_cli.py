"""The command line as a new user meets it: help, version, errors in one line, directories, progress.

In-process (click's CliRunner) where nothing is spawned; ``run`` and the
process commands are exercised end to end in ``test_runtime*.py``.
"""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from e2e_helpers import noiseless_doc, scenario_doc, to_toml, write_scenario

from experiment.scenario import ScenarioError, parse
from formation.cli import main
from formation.progress import Progress
from formation.results.rundir import KNOWN_OUTPUTS, OutDirError, prepare_out_dir


def invoke(*args: object) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.stdout, result.stderr


def commands() -> list[list[str]]:
    return [[], *([name] for name in main.commands)]


# --------------------------------------------------------------------------- help and version

@pytest.mark.parametrize("command", commands(), ids=lambda c: " ".join(c) or "formation")
def test_every_help_works_and_every_option_has_help(command: list[str]) -> None:
    code, out, _ = invoke(*command, "--help")
    assert code == 0 and "Usage:" in out
    cmd = main if not command else main.commands[command[0]]
    for param in cmd.params:
        if getattr(param, "hidden", False) or param.param_type_name != "option" or param.name == "help":
            continue
        assert param.help, f"formation {' '.join(command)}: option {param.opts} has no help"


def test_version() -> None:
    code, out, _ = invoke("--version")
    assert code == 0 and re.fullmatch(r"formation, version \d+\.\d+\.\d+\S*\n", out), out


def test_processes_default_to_the_same_clock_as_run() -> None:
    defaults = {name: next(p.default for p in main.commands[name].params if p.name == "clock")
                for name in ("run", "agent", "world")}
    assert set(defaults.values()) == {"real"}, defaults


# --------------------------------------------------------------------------- scenarios in other dimensions

@pytest.mark.parametrize("dim", [1, 3])
def test_the_default_robot_follows_the_dimension(dim: int) -> None:
    doc = noiseless_doc(dim=dim, centroid={"kind": "static", "point": [1.0] * dim},
                        formation={"kind": "offsets", "offsets": [[float(i)] * dim for i in range(4)]},
                        initial={"positions": [[float(i), 0.5] + [0.0] * (dim - 2) if dim > 1 else [float(i)]
                                               for i in range(4)]})
    doc.pop("world")
    sc = parse(doc, "dim.toml")
    assert sc.world.robot == "point" and not sc.world.avoidance_on and not sc.world.collisions
    with pytest.raises(ScenarioError, match=r"'world.robot' 'unicycle' is planar and needs dim = 2"):
        parse({**doc, "world": {"robot": "unicycle"}}, "dim.toml")
    with pytest.raises(ScenarioError, match=r"--robot 'unicycle' is planar"):
        parse(doc, "dim.toml", robot="unicycle")
    assert parse({**doc, "world": {"robot": "unicycle"}}, "dim.toml", robot="point").world.robot == "point"
    with pytest.raises(ScenarioError, match=r"'world.collisions' needs dim = 2"):
        parse({**doc, "world": {"collisions": True}}, "dim.toml")
    with pytest.raises(ScenarioError, match=r"'world.avoidance' needs dim = 2"):
        parse({**doc, "world": {"avoidance": True}}, "dim.toml")


def _dim3(tmp_path: Path) -> Path:
    doc = scenario_doc(dim=3, centroid={"kind": "static", "point": [1.0, 1.0, 1.0]},
                       formation={"kind": "circle", "radius": 0.5},
                       initial={"positions": [[0, 0, 0], [2, 0, 1], [2, 2, 0], [0, 2, 1]]})
    doc.pop("world")
    return write_scenario(tmp_path / "dim3.toml", doc)


def test_check_and_sim_take_a_3d_scenario_without_a_world_section(tmp_path: Path) -> None:
    path = _dim3(tmp_path)
    code, out, err = invoke("check", path)
    assert code == 0 and "n = 3" in out, (out, err)
    code, out, err = invoke("sim", path, "--out", tmp_path / "out")
    assert code == 0, err
    assert (tmp_path / "out" / "fig3_paths.png").is_file()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["dim"] == 3


# --------------------------------------------------------------------------- check sees link faults

def test_check_judges_the_graph_with_its_faults(tmp_path: Path) -> None:
    doc = scenario_doc(topology={"directed": True, "edges": [[1, 2], [2, 3], [3, 4], [4, 1]]},
                       faults=[{"link": [1, 2], "kind": "drop", "start": 0.0}])
    code, out, err = invoke("check", write_scenario(tmp_path / "s.toml", doc))
    assert code == 0
    assert "directed graph in force from t = 0 s to the end (links dropped: [1, 2])" in out, out
    assert "strongly connected: False" in out and "BROKEN" in out and "Remark 6.1" in out, out
    assert "warning:" in err and "not strongly connected" in err and "Remark 6.1" in err, err
    assert "60.05" not in out and "5.05" not in out  # no change after the end

    # a drop window in the middle of an undirected ring: three windows, the middle one still connected
    doc = scenario_doc(faults=[{"link": [1, 2], "kind": "drop", "start": 1.0, "end": 2.0}])
    code, out, err = invoke("check", write_scenario(tmp_path / "s2.toml", doc))
    windows = re.findall(r"^the undirected graph in force from t = (\S+) s to (.+?)(?: \(|:)", out, re.M)
    assert windows == [("0", "1 s"), ("1", "2 s"), ("2", "the end")], out
    assert "BROKEN" not in out and not err


# --------------------------------------------------------------------------- output directories

def test_a_directory_with_foreign_files_is_refused_and_kept(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "summary.json").write_text("{}")
    code, _, err = invoke("sim", write_scenario(tmp_path / "s.toml"), "--out", out)
    assert code == 1 and "notes.txt" in err and "formation did not write" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert (out / "notes.txt").read_text() == "mine" and (out / "summary.json").read_text() == "{}"


def test_a_rerun_replaces_every_output_of_the_earlier_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "logs").mkdir(parents=True)
    for name in KNOWN_OUTPUTS - {"logs"}:
        (out / name).write_text("old")
    (out / "logs" / "agent_1.log").write_text("old")
    code, _, err = invoke("sim", write_scenario(tmp_path / "s.toml"), "--out", out, "--no-figures")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["scenario.toml", "summary.json", "trace.npz"]


def test_prepare_out_dir_refuses_a_file(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    with pytest.raises(OutDirError, match="is a file"):
        prepare_out_dir(tmp_path / "f")


def test_no_figures_does_not_claim_figures(tmp_path: Path) -> None:
    code, out, _ = invoke("sim", write_scenario(tmp_path / "s.toml"), "--out", tmp_path / "o", "--no-figures")
    assert code == 0 and "wrote summary.json and trace.npz to" in out and "figures" not in out.split(" to ")[0], out
    code, out, _ = invoke("sim", write_scenario(tmp_path / "s.toml"), "--out", tmp_path / "p")
    assert code == 0 and "and figures" in out, out


# --------------------------------------------------------------------------- progress and summaries

def test_progress_prints_lines_without_a_terminal() -> None:
    stream = io.StringIO()
    bar = Progress("run (sim clock)", 1200, stream=stream, every_s=0.0)
    for _ in range(3):
        bar.update(400)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert lines[-1].startswith("run (sim clock): step 1200 of 1200 (100 %)"), lines
    assert len(lines) == 3


def test_summary_times_are_rounded_to_the_step(tmp_path: Path) -> None:
    code, _, err = invoke("sim", "paper", "--out", tmp_path / "o", "--no-figures")
    assert code == 0, err
    text = (tmp_path / "o" / "summary.json").read_text()
    settling = json.loads(text)["settling_time"]
    for value in settling.values():
        assert value is not None and np.isclose(value / 0.05, round(value / 0.05))
        assert re.search(rf"\b{re.escape(repr(value))}\b", text) and len(repr(value)) <= 6, text


def test_plot_of_a_directory_that_is_not_a_run_says_so(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    code, _, err = invoke("plot", tmp_path / "empty")
    assert code == 1 and "no trace.npz" in err and len(err.strip().splitlines()) == 1, err


def test_scenario_written_beside_the_results_is_the_input(tmp_path: Path) -> None:
    src = write_scenario(tmp_path / "s.toml")
    code, _, _ = invoke("sim", src, "--out", tmp_path / "o", "--no-figures")
    assert code == 0 and (tmp_path / "o" / "scenario.toml").read_text() == src.read_text()
    assert to_toml(scenario_doc()) == src.read_text()
    assert not os.path.exists(tmp_path / "o" / "run.json")


def test_bad_endpoints_and_unusable_directories_are_one_line_errors(tmp_path: Path) -> None:
    code, _, err = invoke("agent", "--id", "1", "--connect", "foo")
    assert code == 2 and "Invalid value for '--connect'" in err and "'foo' is not an endpoint" in err, err
    (tmp_path / "file").write_text("")
    code, _, err = invoke("sim", "paper", "--out", tmp_path / "file" / "sub")
    assert code == 1 and "cannot use it as the output directory" in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_check_names_crashes_and_delays_window_by_window(tmp_path: Path) -> None:
    doc = scenario_doc(crashes=[{"agent": 3, "at": 1.0, "restart": 2.0}],
                       faults=[{"link": [1, 2], "kind": "delay", "steps": 3, "start": 0.5, "end": 4.0}])
    code, out, err = invoke("check", write_scenario(tmp_path / "s.toml", doc))
    assert code == 0, err
    assert "from t = 1 s to 2 s (delayed: 1 -> 2 by 3 steps, 2 -> 1 by 3 steps; down: robot 3): 2 edges among " \
           "the 3 robots up" in out, out
    assert "1 link fault(s), 1 crash(es)" in out
    # robots 1, 2, 4 on the ring without 3 are the path 4-1-2: still connected
    assert "BROKEN" not in out and not err


# --------------------------------------------------------------------------- warnings, the same clean way everywhere

@pytest.mark.timeout(120)
def test_every_command_prints_warnings_as_one_clean_line(tmp_path: Path) -> None:
    from e2e_helpers import run_cli

    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(topology={"edges": [[1, 2], [3, 4]]}, duration=1.0))
    sim_dir = tmp_path / "sim"
    want = "warning: " + str(scenario) + ": the undirected graph in force from t = 0 s to the end is not connected"
    for args in (["check", scenario], ["sim", scenario, "--out", sim_dir, "--no-figures"], ["export", sim_dir],
                 ["plot", sim_dir], ["compose", scenario, "--out", tmp_path / "c"]):
        r = run_cli(args, timeout=60)
        assert r.returncode == 0, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        warned = [line for line in lines if "not connected" in line]
        assert len(warned) == 1 and warned[0].startswith("warning: "), (args, lines)  # once, clean
        assert want.split(": ", 2)[2] in warned[0], (args, warned)
        assert "TopologyWarning" not in r.stderr and ".py:" not in r.stderr, (args, r.stderr)
    assert "slowest decay rate of the estimation error: 0 1/s" in run_cli(["check", scenario]).stdout
    # and the robots and the world a run spawns (python -m agents / world) write it the same way in their logs
    r = run_cli(["run", scenario, "--out", tmp_path / "run", "--clock", "sim", "--no-figures", "--no-export",
                 "--namespace", f"w{os.getpid()}"], timeout=100)
    assert r.returncode == 0 and r.stderr.count("warning: ") == 1, r.stderr
    for log in (tmp_path / "run" / "logs").glob("*.log"):
        text = log.read_text()
        assert "warning: " in text and "TopologyWarning" not in text and ".py:" not in text, (log, text)


# --------------------------------------------------------------------------- the panel's arguments, the help texts

def test_the_panels_options_may_follow_its_command_and_numbers_are_values(tmp_path: Path) -> None:
    nowhere = tmp_path / "nowhere"
    for args in (["panel", "drop", "1", "2", "--run", nowhere], ["panel", "--run", nowhere, "drop", "1", "2"],
                 ["panel", "status", "--json", f"--run={nowhere}", "--timeout", "1"],
                 ["panel", "bias", "1", "-0.1", "0.2", "--run", nowhere]):  # a negative bias is a number
        code, _, err = invoke(*args)
        assert code == 1 and err.strip().splitlines() == [
            f"Error: {nowhere}/run.json: cannot read it ([Errno 2] No such file or directory: "
            f"'{nowhere}/run.json'); give --run DIR of a running `formation run`, or --connect ENDPOINT and "
            "--namespace"], (args, err)
    code, _, err = invoke("panel", "delay", "1", "2", "-3")
    assert code == 2 and "Invalid value for 'STEPS': -3 is not in the range x>=1" in err, err
    code, _, err = invoke("panel", "kill", "0")
    assert code == 2 and "Invalid value for 'I': 0 is not in the range x>=1" in err, err


def test_a_panel_without_run_finds_the_newest_running_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from formation.panel.client import find_run

    monkeypatch.chdir(tmp_path)
    assert find_run() == Path("runs/latest")  # nothing: its error says so
    for name, state, started in [("latest", "completed", "2026-12-15T10:00:00+00:00"),
                                 ("secure", "running", "2026-12-15T10:05:00+00:00"),
                                 ("old", "running", "2026-12-15T09:00:00+00:00")]:
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "run.json").write_text(json.dumps({"state": state, "started": started}))
    assert find_run() == Path("runs/secure")
    code, _, err = invoke("panel", "status")
    assert code == 1 and "runs/secure/run.json: no endpoint or namespace yet" in err, err


def test_the_docker_backends_project_is_the_folders_name_as_compose_names_it(tmp_path: Path) -> None:
    from formation.deploy.containers import ContainerError, default_project

    (tmp_path / "My Proj.2").mkdir()
    assert default_project(tmp_path / "My Proj.2") == "myproj2"
    (tmp_path / "__").mkdir()
    with pytest.raises(ContainerError, match="give --project"):
        default_project(tmp_path / "__")


def _all_commands() -> list[tuple[str, object]]:
    import click

    out = []

    def walk(cmd: click.Command, path: str) -> None:
        out.append((path, cmd))
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, f"{path} {name}")
    walk(main, "formation")
    return out


def test_help_texts_read_as_plain_text_and_usage_lines_use_the_texts_names() -> None:
    for path, _cmd in _all_commands():
        code, out, _ = invoke(*path.split()[1:], "--help")
        assert code == 0 and "``" not in out, (path, out)
    for command, usage in [("kill", "kill [OPTIONS] I\n"), ("restart", "restart [OPTIONS] I\n"),
                           ("wait-step", "wait-step [OPTIONS] K\n"), ("bias", "bias [OPTIONS] I BX BY ...\n")]:
        assert usage in invoke("panel", command, "--help")[1], command
    _, listing, _ = invoke("panel", "--help")
    partition = next(line for line in listing.splitlines() if line.strip().startswith("partition "))
    assert "e.g." not in partition and "1,2 3,4,5" in partition, partition


def test_sim_and_run_both_have_a_default_out() -> None:
    defaults = {name: next(p.default for p in main.commands[name].params if p.name == "out")
                for name in ("sim", "run")}
    assert defaults == {"sim": Path("runs/sim"), "run": Path("runs/latest")}, defaults


def test_a_run_stopped_after_its_last_step_is_described_without_a_traceback(tmp_path: Path) -> None:
    """A SIGTERM while a completed run writes its Foxglove export: the summary has no ``partial`` entry."""
    import types

    from formation.runtime.orchestrator import describe_partial

    sc = types.SimpleNamespace(n_steps=600)
    orch = types.SimpleNamespace(outcome=types.SimpleNamespace(summary={"final": {}}, last_step=600, note=None),
                                 sc=sc, out=tmp_path, opts=types.SimpleNamespace(figures=True))
    assert describe_partial(orch) == f"every one of its 600 steps was done: trace.npz, summary.json and figures " \
                                     f"in {tmp_path}"
    orch.outcome.summary = {"partial": {"t": 4.95}}
    orch.outcome.last_step = 99
    assert describe_partial(orch).startswith("reached step 99 of 600 (t = 4.95 s): partial")
