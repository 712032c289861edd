"""End-to-end: Ctrl-C on a real-time run says at once what it does; a second one leaves no temporary file.

Every test runs the real CLI as OS processes with real Zenoh peers on loopback and waits on ticks, log
lines or exit codes, never on a sleep.
"""

from __future__ import annotations

import re
import signal
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
from e2e_helpers import FormationProcess, TickWatch, listening_peer, run_args, scenario_doc, wait_until, write_scenario

pytestmark = pytest.mark.e2e

STARTUP_S = 40.0
#: Before: nothing for ~10 s after the SIGINT. The line comes from the monitor loop, which polls every 20 ms.
SAID_WITHIN_S = 5.0


def _start_real_time_run(launch: Callable[..., FormationProcess], tmp_path: Path, *, figures: bool
                         ) -> tuple[FormationProcess, Path]:
    ns = f"int{uuid.uuid4().hex[:8]}"
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=120.0))
    out = tmp_path / "run"
    args = run_args(scenario, out, clock="real", namespace=ns)
    if figures:  # drawing them makes writing the results long enough to interrupt it
        args.remove("--no-figures")
    with listening_peer(ns) as (session, endpoint):
        ticks = TickWatch(session, ns)
        proc = launch([*args, "--connect", endpoint])
        try:
            ticks.wait_for_step(40, STARTUP_S, proc)
        finally:
            ticks.close()
    return proc, out


@pytest.mark.timeout(120)
def test_ctrl_c_says_at_once_what_it_does_and_how_far_it_got(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, out = _start_real_time_run(launch, tmp_path, figures=False)
    sent = time.monotonic()
    proc.proc.send_signal(signal.SIGINT)
    wait_until(lambda: "asking the robots for their records" in proc.stderr(), SAID_WITHIN_S,
               what="the stopping line")
    assert time.monotonic() - sent < SAID_WITHIN_S
    assert proc.wait(60) == 130, proc.describe()
    err = proc.stderr()
    said = re.search(r"stopping at step (\d+): asking the robots for their records, then writing the results \.\.\.",
                     err)
    # the test's own watch saw tick 40; the orchestrator's newest may trail it by the tick in flight
    assert said is not None and int(said.group(1)) >= 39, err
    reached = re.search(r"reached step (\d+) of", err)
    assert reached is not None and int(reached.group(1)) >= int(said.group(1)), err
    lines = ["asking the robots for their records", "stopping: every process stopped; merging the records ...",
             "stopping: records merged; writing the results ...", "partial trace.npz, summary.json"]
    at = [err.find(line) for line in lines]
    assert all(i >= 0 for i in at) and at == sorted(at), err  # progress in the order it happens
    assert "Traceback" not in err
    assert not sorted(out.rglob("*.tmp")), sorted(out.rglob("*.tmp"))


@pytest.mark.timeout(180)
def test_a_second_ctrl_c_writes_no_results_and_leaves_no_temporary_file(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, out = _start_real_time_run(launch, tmp_path, figures=True)
    proc.proc.send_signal(signal.SIGINT)
    wait_until(lambda: "stopping: records merged; writing the results" in proc.stderr(), 60.0, interval=0.005,
               what="the results being written")
    proc.proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130, proc.describe()
    err = proc.stderr()
    assert "no results written (interrupted again; `formation plot" in err, err
    assert "Traceback" not in err
    assert not sorted(out.rglob("*.tmp")), sorted(out.rglob("*.tmp"))
    assert (out / "recording.mcap").is_file()  # what `formation plot DIR` rebuilds the results from
