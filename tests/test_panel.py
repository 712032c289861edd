"""End-to-end: the fault panel against real runs, and every applied fault replayable by the simulator.

Each test runs ``formation run`` as real processes on loopback and drives it
with ``formation panel`` commands (real CLI processes) or the textual panel
under its headless pilot. Lockstep runs with live faults must be reproduced
by ``formation sim DIR/replay.toml``: the orchestrator applies every live
request beyond the steps it has already permitted, so the run is
deterministic whatever the wall-clock timing of the requests.
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import signal
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import (
    FormationProcess,
    cmdline,
    run_cli,
    run_panel,
    scenario_doc,
    unique_ns,
    wait_until,
    write_scenario,
)

from bus.net import NetOptions
from bus.node import utc_time
from experiment.scenario import load
from formation.panel.client import PanelClient, PanelError, connect
from formation.panel.commands import chaos_schedule
from formation.panel.tui import PanelApp, parse_command
from formation.sim.simulator import Trace, simulate

pytestmark = [pytest.mark.e2e, pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")]

STARTUP_S = 40.0
N = 4




def start_run(launch: Callable[..., FormationProcess], tmp_path: Path, *, duration: float, clock: str = "sim",
              extra: list[str] = (), **overrides: object) -> tuple[FormationProcess, Path, Path]:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=duration, **overrides))
    out = tmp_path / "run"
    proc = launch(["run", scenario, "--out", out, "--clock", clock, "--no-figures", "--no-export", "--namespace",
                   unique_ns(f"p{clock}"), *extra])
    # The run is reachable once run.json names its endpoint and its orchestrator answers.
    wait_until(lambda: json.loads((out / "run.json").read_text()).get("endpoint")
               if (out / "run.json").is_file() else None, STARTUP_S, what="run.json with the endpoint")
    return proc, scenario, out


def assert_replay_reproduces(out: Path) -> None:
    """formation sim DIR/replay.toml gives the run's own trace and summary (lockstep point robots)."""
    got = Trace.load(out / "trace.npz")
    ref = simulate(load(out / "replay.toml"))
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)
    run_summary = json.loads((out / "summary.json").read_text())
    sim_out = out.parent / "replayed"
    r = run_cli(["sim", out / "replay.toml", "--out", sim_out, "--no-figures"], timeout=120)
    assert r.returncode == 0, r.stderr
    sim_summary = json.loads((sim_out / "summary.json").read_text())
    for key in ("estimation_error", "centroid_error", "formation_error"):
        assert abs(run_summary["final"][key] - sim_summary["final"][key]) <= 1e-9, key
    assert run_summary["settling_time"] == sim_summary["settling_time"]


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_a_lockstep_run_driven_by_panel_commands_is_reproduced_by_its_replay(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    """Every kind of live fault, one-shot and timed, from panel processes (the CLI) and from a panel session of
    the test's own (PanelClient: cheaper than a process per command), in one lockstep run: each is on the record
    with its end, and ``formation sim DIR/replay.toml`` reproduces the run."""
    # 9000 steps: the commands land well before the end, also on a loaded machine (~3 s per panel process; on a
    # quiet 2-core machine the last one lands at step ~4700 of a run going ~150 steps/s)
    proc, _, out = start_run(launch, tmp_path, duration=450.0)

    def cli(*args: object) -> str:
        r = run_panel(out, *args)
        assert r.returncode == 0, (args, r.stdout, r.stderr)
        if args[0] != "wait-step":
            assert "acknowledged, takes effect at step" in r.stdout, r.stdout
        return r.stdout

    with connect(NetOptions(), out) as client:
        def request(op: str, **args: object) -> None:
            reply = client.request(op, **args)
            assert reply["ok"], (op, args, reply)

        cli("drop", 1, 2)
        client.wait_step(600, 120.0)
        # the status's live errors: the truth from the orchestrator's thin stream, each robot's newest estimate
        # asked for with the status round (nobody streams the estimates to the orchestrator)
        def errors() -> dict[str, object] | None:
            robots = client.status()["robots"]
            got = {rid: r["error"] for rid, r in robots.items()}
            return got if all(isinstance(v, float) and v >= 0 for v in got.values()) else None
        assert len(wait_until(errors, 30.0, interval=0.2, what="every robot's live error")) >= 4
        request("restore", a=1, b=2)
        cli("partition", "1,2", "3,4")
        client.wait_step(1200, 120.0)
        request("heal")
        cli("kill", 3)
        client.wait_step(1600, 120.0)
        cli("restart", 3)
        request("delay", a=2, b=3, steps=4)
        cli("loss", 3, 4, 0.5)
        request("stuck", robot=1)
        client.wait_step(2200, 120.0)
        request("release", robot=1)
        request("heal")
        # timed, and the new kinds: each ends by itself
        for args in (["sensor", 2, 0.05, 0, "--for", 3], ["burst", 1, 2, 0.1, 0.4, "--for", 5],
                     ["lie", 3, 0.1, 0, "--blocks", "3,1", "--for", 2]):
            assert "ends by itself at t = " in cli(*args), args
        r = run_panel(out, "jitter", 1, 2, 20)
        assert r.returncode == 1 and r.stderr.strip().splitlines() == [
            "Error: refused: jitter is real time only: a lockstep run delivers every message at its step"], r.stderr
        r = run_panel(out, "heal", "--for", 3)
        assert r.returncode == 2 and "No such option '--for'" in r.stderr, r.stderr
        for op, args in (("noise", {"robot": 4, "std": 0.05}), ("drift", {"robot": 1, "rate": [0.01, 0.0]}),
                         ("kill", {"robot": 3}), ("stuck", {"robot": 1}), ("bias", {"robot": 2, "bias": [0.03, 0.0]}),
                         ("delay", {"a": 2, "b": 3, "steps": 3}), ("isolate", {"robot": 4})):
            request(op, **args, **{"for": 1.5})
    assert proc.wait(180) == 0, proc.describe()

    lines = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    kinds = [(f["event"], f["kind"]) for f in lines]
    for expected in [("apply", "drop"), ("end", "drop"), ("apply", "crash"), ("end", "restart"),
                     ("apply", "delay"), ("apply", "loss"), ("apply", "stuck"), ("end", "stuck")]:
        assert expected in kinds, (expected, kinds)
    assert all(f["source"] == "panel" for f in lines)
    assert all(set(f) >= {"wall", "t", "step", "kind", "targets", "params", "source"} for f in lines)
    # the timed ones say their end, and it came by itself at that time
    ends = {f["id"]: f for f in lines if f["event"] == "end"}
    timed = [f for f in lines if f["event"] == "apply" and "end" in f]
    assert {f["kind"] for f in timed} == {"sensor_bias", "burst", "lie", "noise_burst", "sensor_drift", "crash",
                                          "stuck", "bias", "delay", "drop"}, timed
    for f in timed:
        assert f["id"] in ends and abs(ends[f["id"]]["t"] - f["end"]) < 1e-9, (f, ends.get(f["id"]))
    lie = next(f for f in timed if f["kind"] == "lie")
    assert lie["params"] == {"offset": [0.1, 0.0], "blocks": [3, 1]} and lie["end"] - lie["t"] == pytest.approx(2.0)
    # the orchestrator names the crash's step as the record does (not the tick it saw it at)
    crash = next(f for f in lines if f["kind"] == "crash")
    assert f"robot 3 crashed at step {crash['step']} (" in proc.stderr(), proc.stderr()
    # times written for people: 26.4, not 26.400000000000002 (and the replay below still reproduces the run)
    noisy = re.findall(r"= (\d+\.\d{10,})$", (out / "replay.toml").read_text(), re.M)
    assert not noisy, noisy
    # robot 3 really died (SIGKILL) and a fresh process joined at its restart step, twice
    for k in (1, 2):
        assert "warm restart at step" in (out / "logs" / f"agent_3.restart{k}.log").read_text()
    replay = load(out / "replay.toml")
    assert [c.agent for c in replay.schedule.crashes] == [3, 3] and len(replay.robot_faults) == 4
    assert_replay_reproduces(out)


CRASHES = [{"agent": 3, "at": 1.0, "restart": 2.0},
           {"agent": 2, "at": 2.5, "restart": 3.5, "warm": False},
           {"agent": 4, "at": 4.0}]


@pytest.mark.beside
@pytest.mark.timeout(180)
@pytest.mark.parametrize("estimates", ["zero", "own"])
def test_scheduled_crashes_with_warm_and_cold_restarts_equal_the_simulator(tmp_path: Path, estimates: str) -> None:
    doc = scenario_doc(duration=6.0, crashes=CRASHES,
                       faults=[{"link": [1, 2], "kind": "delay", "steps": 3, "start": 0.5, "end": 4.0}])
    doc["initial"]["estimates"] = estimates
    scenario = write_scenario(tmp_path / "s.toml", doc)
    out = tmp_path / "run"
    r = run_cli(["run", scenario, "--out", out, "--clock", "sim", "--no-figures", "--no-export", "--namespace",
                 unique_ns("pc")],
                timeout=150)
    assert r.returncode == 0, r.stderr
    got, ref = Trace.load(out / "trace.npz"), simulate(load(scenario))
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xhat, ref.xhat, rtol=0, atol=1e-9)  # NaN while down, in both
    assert np.isnan(got.xhat[25, 2]).all() and np.isnan(got.xhat[-1, 3]).all()
    logs = out / "logs"
    assert "warm restart at step 40 from robot" in (logs / "agent_3.restart1.log").read_text()
    assert "cold restart at step 70" in (logs / "agent_2.restart1.log").read_text()
    assert "down from step 80 by the schedule" in (logs / "agent_4.log").read_text()
    assert not (logs / "agent_4.restart1.log").exists()
    # each process names the run it joined by its start, the same for a restart: a log that several runs
    # append to (a container's) shows where each run begins
    started = f"--- the run started at {utc_time(json.loads((out / 'run.json').read_text())['t0'])} "
    for name in ("agent_1.log", "agent_3.log", "agent_3.restart1.log", "world.log"):
        assert (logs / name).read_text().count(started) == 1, name
    status = json.loads((out / "status.json").read_text())
    assert set(status) == {"1", "2", "3"}  # robot 4 is down at the end: no process to answer
    recorded = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert {(f["kind"], f["event"], f["source"]) for f in recorded} == {
        ("delay", "apply", "scenario"), ("delay", "end", "scenario"), ("crash", "apply", "scenario"),
        ("restart", "end", "scenario")}


@pytest.mark.timeout(180)
def test_a_robot_killed_from_outside_is_restarted_and_the_run_converges(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, _, out = start_run(launch, tmp_path, duration=12.0, clock="real",
                             extra=["--restart", "on-failure", "--max-restarts", "2"])
    with connect(NetOptions(), out) as client:
        client.wait_step(60, STARTUP_S)
        victim = next(c for c in proc.descendants()
                      if "--id" in (argv := cmdline(c.pid)) and argv[argv.index("--id") + 1] == "2")
        os.kill(victim.pid, signal.SIGKILL)
        # noticed through its liveliness token and the supervisor: robot 2 down, then a new process
        wait_until(lambda: client.status()["robots"]["2"]["restarts"] == 1, 20.0, what="the restart of robot 2")
    assert proc.wait(120) == 0, proc.describe()
    run = json.loads((out / "run.json").read_text())
    assert run["restarts"] == {"2": 1}
    assert run["deaths"][0]["robot"] == 2 and run["deaths"][0]["exit_code"] in (-9, 137)
    supervisor = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert {(f["kind"], f["source"]) for f in supervisor} == {("crash", "supervisor"), ("restart", "supervisor")}
    assert "warm restart at step" in (out / "logs" / "agent_2.restart1.log").read_text()
    # it converges as the simulator of the same schedule does (real time: a few percent apart)
    trace, ref = Trace.load(out / "trace.npz"), simulate(load(out / "replay.toml"))
    for name in ("estimation_error", "centroid_error", "formation_error"):
        got, want = trace.errors[name], ref.errors[name]
        assert got[-1] < 0.2 * got.max() and got[-1] < 1.5 * want[-1] + 0.01, (name, got[-1], want[-1], got.max())
    crash = load(out / "replay.toml").schedule.crashes[0]
    assert crash.agent == 2 and crash.warm and crash.restart - crash.at == pytest.approx(1.5)
    status = json.loads((out / "status.json").read_text())
    assert status["1"]["counters"]["down"] > 0 or status["3"]["counters"]["down"] > 0  # its neighbours noticed


@pytest.mark.timeout(120)
def test_refused_requests_say_why_in_one_line(launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    proc, _, out = start_run(launch, tmp_path, duration=1000.0)  # long: it is interrupted below
    for args, reason in [(["kill", 9], "robot 9 does not exist (robots are 1..4)"),
                         (["drop", 1, 3], "there is no link 1-3 in any graph of the scenario"),
                         (["restart", 2], "robot 2 is not down"),
                         (["restore", 1, 2], "no panel fault is in force on link 1-2"),
                         (["bias", 1, 0.1], "a bias needs 2 finite numbers")]:
        r = run_panel(out, *args)
        assert r.returncode == 1, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error: refused: ") and reason in lines[0], (args, lines)
    r = run_panel(tmp_path / "nowhere", "status")
    assert r.returncode == 1 and "run.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    proc.proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130
    r = run_panel(out, "status")
    assert r.returncode == 1 and "not running" in r.stderr, r.stderr


@pytest.mark.timeout(240)
def test_scripts_and_chaos_are_scheduled_and_replayable(launch: Callable[..., FormationProcess],
                                                         tmp_path: Path) -> None:
    proc, _, out = start_run(launch, tmp_path, duration=150.0)
    script = tmp_path / "faults.toml"
    script.write_text('[[faults]]\nlink = [2, 3]\nkind = "loss"\np = 0.4\nstart = 60.0\nend = 70.0\n\n'
                      '[[crashes]]\nagent = 4\nat = 72.0\nrestart = 75.0\nwarm = false\n\n'
                      '[[actuator_faults]]\nagent = 1\nkind = "bias"\nbias = [0.05, 0.0]\nstart = 76.0\nend = 80.0\n')
    r = run_panel(out, "--script", script)
    assert r.returncode == 0 and "3 faults scheduled" in r.stdout, (r.stdout, r.stderr)
    typo = tmp_path / "typo.toml"  # a misspelt required key is the unknown key it is, in the script's own terms
    typo.write_text('[[crashes]]\nagnet = 4\nat = 90.0\n')
    r = run_panel(out, "--script", typo)
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        f"Error: {typo}: unknown key 'crashes[0].agnet' (did you mean 'agent'?)"], r.stderr
    r = run_panel(out, "chaos", "--seed", 7, "--interval", 5, "--duration", 40, "--kinds", "drop,partition,delay,kill")
    assert r.returncode == 0 and "faults scheduled" in r.stdout, (r.stdout, r.stderr)
    # a fault in the past is refused with its reason
    late = tmp_path / "late.toml"
    late.write_text('[[faults]]\nlink = [1, 2]\nkind = "drop"\nstart = 0.5\n')
    r = run_panel(out, "--script", late)
    assert r.returncode == 1 and "before the first step still open to changes" in r.stderr, r.stderr
    assert proc.wait(180) == 0, proc.describe()
    recorded = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert {f["source"] for f in recorded} == {"script", "chaos"}
    # every fault of a script or of chaos ends within the run: a line for each end, at the end's own step
    ends = {f["id"]: f for f in recorded if f["event"] == "end"}
    replayed = load(out / "replay.toml")
    applied = [f for f in recorded if f["event"] == "apply"]
    assert applied and all(f["id"] in ends for f in applied), (applied, ends)
    assert len(ends) == len(applied) and len(recorded) == 2 * len(applied)
    script_end = {(f["kind"], f["step"]) for f in ends.values() if f["source"] == "script"}
    assert script_end == {("loss", 1400), ("restart", 1500), ("bias", 1600)}, script_end
    assert {f["kind"] for f in ends.values() if f["source"] == "chaos"} <= {"drop", "delay", "restart"}
    assert len(replayed.schedule.crashes) + len(replayed.schedule.faults) + len(replayed.actuator_faults) \
        == len(applied)
    assert_replay_reproduces(out)


def test_chaos_schedules_are_seeded_one_at_a_time_and_healed() -> None:
    links = [(1, 2), (2, 3), (3, 4), (1, 4)]
    a = chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                       links=links, n_agents=4, dt=0.05)
    b = chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                       links=links, n_agents=4, dt=0.05)
    assert a == b and len(a) == 6
    windows = sorted((e.get("start", e.get("at")), e.get("end", e.get("restart"))) for _, e in a)
    assert all(end <= nxt for (_, end), (nxt, _) in zip(windows, windows[1:], strict=False))  # one at a time
    assert max(end for _, end in windows) <= 40.0  # healed by the end
    assert chaos_schedule(seed=4, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                          links=links, n_agents=4, dt=0.05) != a


def test_chaos_kills_a_robot_that_is_up_rather_than_one_already_scheduled_down() -> None:
    """A kill drawn for a robot a script already crashes at that time goes to the next robot up; the seed's
    other faults are the same (found when a script's crash and chaos's kill overlapped and the desk refused it)."""
    links = [(1, 2), (2, 3), (3, 4), (1, 4)]
    free = chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                          links=links, n_agents=4, dt=0.05)
    kills = [e for table, e in free if table == "crashes"]
    assert kills
    first = kills[0]
    busy = {first["agent"]: [(first["at"] - 1.0, first["at"] + 0.5)]}
    moved = chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                           links=links, n_agents=4, dt=0.05, down=busy)
    again = [e for table, e in moved if table == "crashes"]
    assert again[0] == {**first, "agent": first["agent"] % 4 + 1} and again[1:] == kills[1:]
    assert [x for x in moved if x[0] != "crashes"] == [x for x in free if x[0] != "crashes"]
    everyone = {i: [(0.0, math.inf)] for i in range(1, 5)}  # all down for good: no kill at all
    assert not [t for t, _ in chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0,
                                             kinds=["drop", "kill", "delay"], links=links, n_agents=4, dt=0.05,
                                             down=everyone) if t == "crashes"]
    # the script's crash and chaos together make a valid scenario (the unmoved kill does not)
    from experiment.scenario import ScenarioError, dumps, loads
    from experiment.scenario import load as load_scenario

    ring = [(1, 2), (2, 3), (3, 4), (4, 5), (1, 5)]  # the paper's
    script = {"agent": 5, "at": 9.0, "restart": 11.0}  # seed 1 kills robot 5 at 10 s
    for down, ok in (({5: [(9.0, 11.0)]}, True), (None, False)):
        doc = load_scenario("paper").to_doc()
        doc["crashes"] = [dict(script)]
        for table, entry in chaos_schedule(seed=1, start=10.0, interval=5.0, duration=30.0, kinds=["kill"],
                                           links=ring, n_agents=5, dt=0.05, down=down):
            doc.setdefault(table, []).append(entry)
        if ok:
            loads(dumps(doc))
        else:
            with pytest.raises(ScenarioError, match="crashes of robot 5 overlap"):
                loads(dumps(doc))


def test_chaos_draws_every_fault_kind_in_the_scenarios_schema() -> None:
    from experiment.scenario import check_fault_tables
    from formation.panel.commands import CHAOS_KINDS

    links = [(1, 2), (2, 3), (3, 4), (1, 4)]
    for kind in CHAOS_KINDS:
        entries = chaos_schedule(seed=5, start=1.0, interval=2.0, duration=8.0, kinds=[kind], links=links,
                                 n_agents=4, dt=0.05, dim=2)
        assert len(entries) >= 4, kind
        doc: dict[str, list] = {}
        for table, entry in entries:
            doc.setdefault(table, []).append(entry)
        check_fault_tables(doc, f"chaos {kind}", 4, 2)  # every entry valid, as the desk will check it
    old = chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                         links=links, n_agents=4, dt=0.05)
    assert old == chaos_schedule(seed=3, start=10.0, interval=5.0, duration=30.0, kinds=["drop", "kill", "delay"],
                                 links=links, n_agents=4, dt=0.05, dim=3)  # the old kinds' draws are unchanged


def test_the_panel_command_line_parses_every_fault() -> None:
    assert parse_command("drop 1 2") == ("drop", {"a": 1, "b": 2}, "drop 1 2")
    assert parse_command("partition 1,2 3,4") == ("partition", {"groups": [[1, 2], [3, 4]]}, "partition 1,2 3,4")
    assert parse_command("restart 3 --cold")[1] == {"robot": 3, "cold": True}
    assert parse_command("bias 2 0.1 -0.2")[1] == {"robot": 2, "bias": [0.1, -0.2]}
    assert parse_command("loss 1 2 0.3")[1] == {"a": 1, "b": 2, "p": 0.3}
    assert parse_command("delay 1 2 4")[1] == {"a": 1, "b": 2, "steps": 4}
    assert parse_command("drop 1 2 --for 5") == ("drop", {"a": 1, "b": 2, "for": 5.0}, "drop 1 2 --for 5")
    assert parse_command("sensor 2 0.1 0")[1] == {"robot": 2, "bias": [0.1, 0.0]}
    assert parse_command("drift 2 0.01 0 --for 3")[1] == {"robot": 2, "rate": [0.01, 0.0], "for": 3.0}
    assert parse_command("noise 1 0.05")[1] == {"robot": 1, "std": 0.05}
    assert parse_command("lie 3 0.2 0 --blocks 3,1")[1] == {"robot": 3, "offset": [0.2, 0.0], "blocks": [3, 1]}
    assert parse_command("burst 1 2 0.1 0.4")[1] == {"a": 1, "b": 2, "p_good_to_bad": 0.1, "p_bad_to_good": 0.4}
    assert parse_command("jitter 1 2 20")[1] == {"a": 1, "b": 2, "max_ms": 20.0}
    for bad, why in [("heal --for 2", "heal takes no --for"), ("kill 1 --for soon", "not a number of seconds"),
                     ("noise 1", "noise takes I STD"), ("lie 1 0.1 --blocks x", "not a list of robot ids"),
                     ("drop 1", "takes 2 robot ids"), ("fly 1", "unknown command 'fly'"),
                     ("kill x", "are not robot ids"), ("", "empty command")]:
        with pytest.raises(ValueError, match=why):
            parse_command(bad)


@pytest.mark.timeout(180)
def test_the_live_panel_applies_keys_and_commands_and_shows_them(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    import asyncio

    proc, _, out = start_run(launch, tmp_path, duration=30.0, clock="real")
    shot = {}

    async def drive(client: PanelClient) -> None:
        app = PanelApp(client, refresh_s=0.2)
        async with app.run_test(size=(130, 36)) as pilot:
            async def until(condition, what: str, timeout: float = 20.0) -> None:
                deadline = asyncio.get_running_loop().time() + timeout
                while not condition():
                    if asyncio.get_running_loop().time() > deadline:
                        raise AssertionError(f"the panel never showed {what}")
                    await pilot.pause(0.1)

            await until(lambda: app.doc is not None, "a status")
            await pilot.press("colon", *"drop 1 2", "enter")
            await until(lambda: any(link["state"] == "dropped" for link in (app.doc or {}).get("links", [])),
                        "link 1-2 dropped")
            app.query_one("#robots").focus()
            await pilot.press("down", "down", "k")  # robot 3, kill
            await until(lambda: app.doc["robots"]["3"]["down"], "robot 3 down")
            await pilot.press("colon", *"kill 9", "enter")
            log = app.query_one("#log")
            await until(lambda: any("robot 9 does not exist" in str(line) for line in log.lines), "the refusal")
            shot["svg"] = app.export_screenshot()
            app.query_one("#robots").focus()
            await pilot.press("r")  # restart robot 3 (the cursor is still on it)
            await until(lambda: not app.doc["robots"]["3"]["down"], "robot 3 back up")
            await pilot.press("h")  # heal: link 1-2 comes back
            await until(lambda: all(link["state"] != "dropped" for link in app.doc["links"]), "every link up")
            faults = str(app.query_one("#faults").render())
            await until(lambda: "in force" not in str(app.query_one("#faults").render()), "no fault in force")
            faults = str(app.query_one("#faults").render())
            assert faults.startswith("faults: 2 ended"), faults  # the drop and the crash, not listed
            # the run ends while the panel watches: the header says how, and nothing keeps asking
            proc.proc.send_signal(signal.SIGINT)
            await until(lambda: app.ended is not None and app.ended.gone, "the run's end", timeout=60.0)
            assert app.title.startswith("the run was interrupted at step "), app.title
            assert app.ended.reason == "interrupted"  # the orchestrator's stop said how
            assert app.sub_title == f"results written to {out}", app.sub_title
            lines = [line.text for line in log.lines]
            assert not any("no answer" in line for line in lines), "\n".join(lines)

    with connect(NetOptions(), out) as client:
        asyncio.run(drive(client))
    shown = html.unescape(shot["svg"]).replace("\xa0", " ")  # the SVG writes spaces as &#160;
    assert "drop 1 2" in shown and "refused: robot 9 does not exist" in shown and "down" in shown
    assert proc.wait(60) == 130
    recorded = [json.loads(line) for line in (out / "faults.jsonl").read_text().splitlines()]
    assert [(f["event"], f["kind"]) for f in recorded if f["source"] == "panel"][:3] == [
        ("apply", "drop"), ("apply", "crash"), ("end", "restart")]


def test_the_panel_without_a_run_fails_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "run.json").write_text(json.dumps({"state": "completed"}))
    with pytest.raises(PanelError, match="not running"):
        with connect(NetOptions(), tmp_path):
            pass


def test_a_network_fault_is_recorded_as_the_docker_backend_reads_it() -> None:
    """``--backend docker`` faults go on the record like the schedule's, with their targets and level."""
    from formation.faults.desk import Event

    entry = {"kind": "isolate", "targets": [3], "params": {"p": 0.2}, "level": "network"}
    line = Event(1000001, "apply", "panel", "network", entry, 200, 200 * 0.05).record(1.7e9)
    assert line == {"wall": 1.7e9, "t": 10.0, "step": 200, "event": "apply", "kind": "isolate", "targets": [3],
                    "params": {"p": 0.2}, "source": "panel", "id": 1000001, "table": "network", "level": "network"}

