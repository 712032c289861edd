"""Nothing touches a live run's directory (issue 28 §2): ``DIR/.lock`` and the commands that honour it.

The lock (:mod:`formation.results.owner`) is tested with a real holder process, SIGKILLed too. End to end, a
real lockstep run (``formation run`` and its processes) is held at a step by stopping one robot (SIGSTOP: the
team waits for it, as behind a partition), and meanwhile ``plot`` draws a snapshot elsewhere while ``merge``,
``export``, ``sim --out`` and ``run --out`` refuse in one line naming the orchestrator's pid. The run then
completes, and its results equal those of a run nobody touched (lockstep is deterministic), bit for bit.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from e2e_helpers import (
    FormationProcess,
    TickWatch,
    cmdline,
    listening_peer,
    run_args,
    run_cli,
    scenario_doc,
    unique_ns,
    write_scenario,
)

from formation.cli.commands import main
from formation.results.owner import LOCK_NAME, DirBusy, hold, holder
from formation.results.rundir import KNOWN_OUTPUTS, OutDirError, prepare_out_dir
from formation.results.trace import Trace

# A process that holds DIR's lock (as COMMAND) until its standard input closes.
HOLDER = ("import sys\nfrom pathlib import Path\nfrom formation.results.owner import hold\n"
          "with hold(Path(sys.argv[1]), sys.argv[2]):\n    print('held', flush=True)\n    sys.stdin.read()\n")


@pytest.fixture
def held(tmp_path: Path) -> Iterator[Callable[[Path, str], subprocess.Popen[str]]]:
    """Start holders of a directory's lock; each is SIGKILLed (by pid) at teardown if still there."""
    started: list[subprocess.Popen[str]] = []

    def start(directory: Path, command: str = "run") -> subprocess.Popen[str]:
        proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory), command], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        started.append(proc)
        assert proc.stdout is not None and proc.stdout.readline() == "held\n"
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def test_the_lock_is_known_to_run_directories() -> None:
    assert LOCK_NAME in KNOWN_OUTPUTS


@pytest.mark.timeout(30)
def test_a_held_directory_is_refused_naming_its_holder_and_a_sigkilled_holder_leaves_no_stale_lock(
        tmp_path: Path, held: Callable[[Path, str], subprocess.Popen[str]]) -> None:
    out = tmp_path / "run"
    proc = held(out, "run")
    who = holder(out)
    assert who is not None and who["pid"] == proc.pid and who["command"] == "run", who
    with pytest.raises(DirBusy, match=rf"is live: `formation run` \(pid {proc.pid} on .*\) is writing it") as busy:
        with hold(out, "sim"):
            pass
    assert busy.value.pid == proc.pid
    with pytest.raises(DirBusy, match=f"pid {proc.pid}"):
        prepare_out_dir(out)  # never clears a live directory
    assert (out / LOCK_NAME).is_file()
    proc.kill()  # SIGKILL: no clean-up of its own
    proc.wait(10)
    assert (out / LOCK_NAME).is_file()  # the file stays, its lock went with the process
    assert holder(out) is None
    prepare_out_dir(out)  # a stale lock file is neither refused nor in the way
    with hold(out, "run"):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()
        prepare_out_dir(out)  # this process's own lock: it is about to write
        assert (out / LOCK_NAME).is_file()
        with hold(out, "run"):  # held again by its holder: the same lock
            pass
        assert holder(out) is None  # this process's own
    assert not (out / LOCK_NAME).exists()  # a holder that ends well takes its file away


@pytest.mark.timeout(30)
def test_a_holder_that_ends_well_leaves_nothing_and_a_refused_directory_gets_no_lock_file(
        tmp_path: Path, held: Callable[[Path, str], subprocess.Popen[str]]) -> None:
    out = tmp_path / "sim"
    proc = held(out, "sim")
    assert proc.stdin is not None
    proc.stdin.close()
    assert proc.wait(10) == 0
    assert list(out.iterdir()) == []
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutDirError, match="holds files that formation did not write"), hold(foreign, "run"):
        prepare_out_dir(foreign)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


@pytest.mark.timeout(30)
def test_plot_of_a_live_sim_draws_nothing_and_says_so_in_one_line(
        tmp_path: Path, held: Callable[[Path, str], subprocess.Popen[str]]) -> None:
    out = tmp_path / "sim"
    proc = held(out, "sim")
    into = tmp_path / "peek"
    r = CliRunner().invoke(main, ["plot", str(out), "--into", str(into)])
    assert r.exit_code == 1, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and f"`formation sim` (pid {proc.pid}" in lines[0], r.output
    assert "no snapshot drawn" in lines[0] and "its files are untouched" in lines[0], r.output
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


# --------------------------------------------------------------------------- end to end

STARTUP_S = 40.0
#: 2,000 lockstep steps of 4 point robots: seconds, and far more than the ticks between the watch and the stop.
SCENARIO = scenario_doc(duration=100.0)
HOLD_AT = 40


def _child(proc: FormationProcess, *argv: str) -> int:
    for c in proc.descendants():
        args = cmdline(c.pid)
        if any(args[k:k + len(argv)] == list(argv) for k in range(len(args))):
            return c.pid
    raise AssertionError(f"no child with {argv}: {[cmdline(c.pid) for c in proc.descendants()]}")


def _start(launch: Callable[..., FormationProcess], scenario: Path, out: Path) -> FormationProcess:
    ns = unique_ns("live")
    with listening_peer(ns) as (session, endpoint):
        ticks = TickWatch(session, ns)
        proc = launch([*run_args(scenario, out, namespace=ns), "--connect", endpoint], name=out.name)
        try:
            ticks.wait_for_step(HOLD_AT, STARTUP_S, proc)
        finally:
            ticks.close()
    return proc


def _one_line_refusal(r: subprocess.CompletedProcess[str], out: Path, pid: int) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, (r.returncode, r.stdout, r.stderr)
    assert lines[0].startswith(f"Error: {out} is live: `formation run` (pid {pid} on "), lines[0]


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(150)
def test_commands_on_a_live_run_leave_it_alone_and_it_equals_an_untouched_run(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", SCENARIO)
    out = tmp_path / "live"
    proc = _start(launch, scenario, out)
    robot = _child(proc, "--id", "2")
    os.kill(robot, signal.SIGSTOP)  # the team holds at the step until robot 2 goes on
    try:
        assert proc.poll() is None, proc.describe()
        before = (out / "run.json").read_text()
        assert json.loads(before)["state"] == "running"
        lock = json.loads((out / LOCK_NAME).read_text())
        assert lock["pid"] == proc.pid and lock["command"] == "run", lock

        r = run_cli(["plot", out], timeout=90)
        said = re.fullmatch(rf"{re.escape(str(out))} is live \(orchestrator pid {proc.pid}\): drew a snapshot "
                            r"from step (\d+) of 2000 into (\S+); the run's files are untouched\n", r.stdout)
        assert r.returncode == 0 and said is not None, (r.returncode, r.stdout, r.stderr)
        peek = Path(said.group(2))
        try:
            assert out.resolve() not in peek.resolve().parents
            step = int(said.group(1))
            assert HOLD_AT <= step < 2000, step
            info = json.loads((peek / "run.json").read_text())
            assert info["state"] == "snapshot" and info["last_step"] == step and not info["completed"], info
            summ = json.loads((peek / "summary.json").read_text())
            assert summ["partial"]["last_step"] == step, summ
            assert (peek / "errors.png").is_file() and Trace.load(peek / "trace.npz").t.shape == (step + 1,)
        finally:
            shutil.rmtree(peek, ignore_errors=True)
        r = run_cli(["plot", out, "--into", out / "peek"], timeout=60)
        assert r.returncode == 1 and "is inside" in r.stderr and "untouched" in r.stderr, r.stderr

        for args in (["merge", out], ["export", out], ["export", out, "--out", tmp_path / "elsewhere.mcap"],
                     ["sim", scenario, "--out", out],
                     run_args(scenario, out, namespace=unique_ns("live"))):
            _one_line_refusal(run_cli(args, timeout=60), out, proc.pid)

        assert proc.poll() is None, proc.describe()
        assert (out / "run.json").read_text() == before
        written = {"recording.mcap", "trace.npz", "summary.json", "foxglove.mcap", "peek", *(
            p.name for p in out.iterdir() if p.suffix == ".png")} & {p.name for p in out.iterdir()}
        assert not written, written  # what a command would have written into the live run
    finally:
        os.kill(robot, signal.SIGCONT)
    assert proc.wait(120) == 0, proc.describe()
    assert not (out / LOCK_NAME).exists() and not (tmp_path / "elsewhere.mcap").exists()
    assert json.loads((out / "run.json").read_text())["state"] == "completed"

    untouched = tmp_path / "untouched"
    other = _start(launch, scenario, untouched)
    assert other.wait(120) == 0, other.describe()
    got, want = (json.loads((d / "summary.json").read_text()) for d in (out, untouched))
    for s in (got, want):
        s.pop("wall_time")
    assert got == want
    a, b = Trace.load(out / "trace.npz"), Trace.load(untouched / "trace.npz")
    assert np.array_equal(a.x, b.x) and np.array_equal(a.xhat, b.xhat)
    print(f"held at step {step} while plot, merge, export, sim and run looked at it; final errors {got['final']}")
