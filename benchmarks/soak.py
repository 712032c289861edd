"""A long chaos soak, checked from its history afterwards (Jepsen's nemesis, for this runtime).

A script, not a fast test (``tests/test_soak.py`` runs its 3-minute version)::

    python -m benchmarks.soak                      # 30 minutes, the paper's team on a repeating path
    python -m benchmarks.soak --minutes 3          # what CI runs
    python -m benchmarks.soak --minutes 10 --team ring10 --seed 4 --out /tmp/soak

It writes a scenario of M minutes (``--team paper``: the paper's five robots,
ring, gains, start and noise, the centroid on a circle of 0.8 m, one lap a
minute, so a long run keeps moving; ``--team ring10``: a ring of 10 about a
static centroid), point robots (so its lockstep version can equal the
simulator bit for bit), and starts ``formation run`` on it in real time. Once
the run is up it plays a script of cold kills (``formation panel --script``:
chaos's kills restart warm), then ``formation panel chaos`` over every kind
(drops, loss, loss bursts, delays, jitter, partitions, warm kills, stuck and
biased actuators, sensor faults, a lying robot) until ``TAIL_S`` before the
end, and pauses robot processes itself (SIGSTOP, SIGCONT; each put on the
run's record with the panel's ``record`` request, as ``--backend docker``
records a container's pause). Every ``SAMPLE_S`` it samples each process of
the run's namespace (found by ``--namespace NS`` in its command line, as
``bench_runtime`` does): RSS, threads and open file descriptors from
``/proc``; and asks the orchestrator's status for each robot's missed
deadlines.

Afterwards it checks, from ``faults.jsonl``, the recording, ``run.json``,
``status.json`` and its samples:

- the run exited 0 and completed (no death, nothing degraded);
- every kill has its restart on the record, the robot published again after
  its restart step, and a new process of it was seen; every pause ended;
- no process's RSS grew more than 10 % from the sample at minute 1 (at a third
  of the run when M < 3) to the last sample before the run's end (a restarted
  process is judged on its own samples, from its own start plus the same
  warm-up), and no thread or descriptor count grew (the minimum over the last
  third of its judged samples above every sample up to the first third's end,
  by more than one connection, ``FD_SLACK``, for the descriptors);
- every record is complete: each robot has an estimate in ``recording.mcap``
  at every step it was up (the schedule of ``replay.toml`` says when it was
  down; a paused robot's steps are left out), but for the slots it skipped and
  counted as missed deadlines (real time on a loaded machine); every estimate
  in a process's own record is in the merged recording; the world's truth has
  every step;
- the exact replay that ``docs/faults.md`` promises: in real time
  ``replay.toml`` holds the schedule at the steps the faults took effect, and
  its lockstep run equals ``formation sim DIR/replay.toml``. Both are run, and
  their ``trace.npz`` (x and every estimate, every step) must be equal bit for
  bit and their final errors equal.

It prints one Markdown table (faults by kind, recoveries and their times,
RSS/threads/fds at start and end, messages recorded) and ends with
``lost: nothing`` (exit 0) or ``lost:`` and one line per loss (exit 1).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._common import REPO, machine_header, runtime_ring_text
from bus.net import NetOptions
from bus.procstat import cmdline, pids, proc_stat
from bus.recording import read_recording
from experiment.scenario import TopologyWarning, load
from formation.faults.log import read_faults_jsonl
from formation.panel.client import PanelClient, PanelError, connect
from formation.panel.commands import CHAOS_KINDS
from formation.results.replay import RunMessages
from formation.results.trace import Trace
from topology.schedule import first_step

FORMATION = [sys.executable, "-m", "formation"]
SAMPLE_S = 3.0  # between two samples of every process
STARTUP_S = 90.0  # longest wait for run.json and the first step
TAIL_S = 20.0  # calm at the end: chaos is over, the team recovers, the counts settle
LEAD_S = 10.0  # no cold kill or pause before this run time [s]
INTERVAL_S = 5.0  # chaos: one fault every interval, each lasting 70 % of it
COLD_DOWN_S = 4.0  # a cold kill's robot stays down this long
PAUSE_S = 2.0  # a pause (SIGSTOP) lasts this long: well inside Zenoh's 10 s lease
FAULTS_EVERY_S = 75.0  # one cold kill and one pause per this much run time (at least one of each)
RSS_GROWTH = 0.10
#: A process may end one connection (2 fds) above its earlier levels: a duplicate connection to a restarted peer
#: (seen in a 3-minute soak: robot 2 at 45 fds against 43 once robot 5 was back); a leak climbs past it.
FD_SLACK = 2
WARMUP_S = 60.0  # RSS, threads and fds are judged from this long after a process's start (M / 3 for M < 3)
REPLAY_TIMEOUT_S = 1800.0


# ----------------------------------------------------------------------------- the scenario
def paper_soak_text(duration_s: float) -> str:
    """The paper's team (its ring, gains, start, noise) with the centroid on a repeating circle, point robots."""
    return f"""
name = "soak-paper"
n_agents = 5
dim = 2
duration = {duration_s}
dt = 0.05
seed = 1
# the estimation error stays near sqrt(N n) x 1 cm of noise: recovery is judged against 10 cm
tolerance = 0.1

[gains]
ko = 0.6
k1c = 0.5
k2c = 0.5

[topology]
directed = false
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]

[centroid]
kind = "circle"
center = [1.7, 1.4]
radius = 0.8
period = 60.0

[formation]
kind = "circle"
radius = 0.5

[initial]
positions = [[0.6, 0.9], [1.0, 0.7], [1.4, 0.9], [1.8, 0.7], [2.2, 0.9]]
estimates = "zero"

[noise]
position_std = 0.01

[world]
robot = "point"
"""


def scenario_text(team: str, duration_s: float) -> str:
    if team == "paper":
        return paper_soak_text(duration_s)
    return runtime_ring_text(10, duration_s).replace('name = "bench-rt-ring-10"',
                                                     'name = "soak-ring10"\ntolerance = 0.1')


# ----------------------------------------------------------------------------- sampling
@dataclass
class Sample:
    wall: float
    rss_kib: int
    threads: int
    fds: int


@dataclass
class Life:
    """One process of the run, from its first sample to its last."""

    role: str
    pid: int
    samples: list[Sample] = field(default_factory=list)

    @property
    def start(self) -> float:
        return self.samples[0].wall


def _role(argv: list[str], ns: str) -> str | None:
    if not any(a == "--namespace" and b == ns for a, b in zip(argv, argv[1:], strict=False)):
        return None
    if "agents" in argv and "--id" in argv:
        return f"robot {argv[argv.index('--id') + 1]}"
    if "world" in argv:
        return "world"
    if "run" in argv:
        return "orchestrator"
    return None


def _proc_numbers(pid: int) -> tuple[int, int, int] | None:
    """(VmRSS [KiB], threads, open fds) of a process, or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    try:
        return int(fields["VmRSS"].split()[0]), int(fields["Threads"]), fds
    except (KeyError, ValueError, IndexError):
        return None  # a zombie has no VmRSS


class Watch:
    """A thread that samples every process of the namespace, and each robot's missed deadlines from the status."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self.lives: dict[tuple[int, int], Life] = {}  # (pid, starttime) -> its samples
        self.roles: dict[tuple[int, int], str | None] = {}
        self.client: PanelClient | None = None
        self.missed: dict[str, list[tuple[float, int, int]]] = defaultdict(list)  # robot -> (wall, missed, periods)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="soak-watch", daemon=True)

    def __enter__(self) -> Watch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def pid_of(self, role: str) -> int | None:
        """The newest live process of ``role``."""
        with self.lock:
            found = [life for life in self.lives.values() if life.role == role]
        for life in sorted(found, key=lambda life: life.start, reverse=True):
            st = proc_stat(life.pid)
            if st is not None and st.state not in "ZX":
                return life.pid
        return None

    def _loop(self) -> None:
        while True:
            self.sample()
            if self._stop.wait(SAMPLE_S):
                return

    def sample(self) -> None:
        now = time.time()
        for pid in pids():
            st = proc_stat(pid)
            if st is None:
                continue
            key = (pid, st.starttime)
            if key not in self.roles:
                role = _role(cmdline(pid), self.ns)
                if role is None and st.state != "Z":  # maybe between its fork and its exec: ask again next time
                    continue
                self.roles[key] = role
            role = self.roles[key]
            if role is None:
                continue
            got = _proc_numbers(pid)
            if got is None:
                continue
            with self.lock:
                self.lives.setdefault(key, Life(role, pid)).samples.append(Sample(now, *got))
        client = self.client
        if client is not None:
            try:
                doc = client.status(timeout=2.0)
            except (PanelError, KeyError, ValueError):
                return
            for rid, r in doc.get("robots", {}).items():
                c, o = r.get("counters") or {}, r.get("overload") or {}
                if not r.get("down") and "deadline_missed" in c:
                    self.missed[str(rid)].append((now, int(c["deadline_missed"]), int(o.get("periods", 0))))


def missed_total(series: list[tuple[float, int, int]]) -> int:
    """Missed deadlines over every life of a robot: a counter that goes down is a new life's."""
    total, prev_missed, prev_periods = 0, 0, -1
    for _, missed, periods in series:
        if missed < prev_missed or periods < prev_periods:
            total += prev_missed
        prev_missed, prev_periods = missed, periods
    return total + prev_missed


# ----------------------------------------------------------------------------- driving the run
@dataclass
class Soak:
    minutes: float
    team: str
    seed: int
    out: Path
    kinds: list[str]
    interval: float = INTERVAL_S
    ns: str = ""
    rc: int | None = None
    pauses: list[dict[str, Any]] = field(default_factory=list)  # robot, t0, t1, ok
    notes: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return round(self.minutes * 60.0, 6)

    @property
    def run_dir(self) -> Path:
        return self.out / "run"

    @property
    def warmup_s(self) -> float:
        return WARMUP_S if self.minutes >= 3 else self.duration_s / 3


def _panel(run_dir: Path, *args: object, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*FORMATION, "panel", "--run", str(run_dir), *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def _wait_endpoint(run_dir: Path, proc: subprocess.Popen[bytes], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"formation run exited ({proc.returncode}) before it was up")
        with contextlib.suppress(OSError, ValueError):
            if json.loads((run_dir / "run.json").read_text()).get("endpoint"):
                return
        time.sleep(0.2)
    raise RuntimeError(f"no endpoint in {run_dir / 'run.json'} after {timeout:g} s")


def cold_kill_script(soak: Soak, n_agents: int, dt: float, chaos_start: float, chaos_end: float) -> str:
    """TOML of the cold kills: one per ``FAULTS_EVERY_S`` of chaos, at seeded robots, each down ``COLD_DOWN_S``."""
    rng = random.Random(soak.seed * 7919 + 1)
    span = chaos_end - chaos_start - COLD_DOWN_S
    count = max(1, int(span // FAULTS_EVERY_S))
    lines = []
    for j in range(count):
        at = round(round((chaos_start + (j + 0.25) * span / count) / dt) * dt, 6)
        lines += ["[[crashes]]", f"agent = {rng.randint(1, n_agents)}", f"at = {at}",
                  f"restart = {round(at + COLD_DOWN_S, 6)}", "warm = false", ""]
    return "\n".join(lines)


def pause_times(soak: Soak, n_agents: int, chaos_start: float, chaos_end: float) -> list[tuple[float, int]]:
    """``(run time, robot)`` of each pause: one per ``FAULTS_EVERY_S``, between the cold kills."""
    rng = random.Random(soak.seed * 7919 + 2)
    span = chaos_end - chaos_start - PAUSE_S
    count = max(1, int(span // FAULTS_EVERY_S))
    return [(chaos_start + (j + 0.75) * span / count, rng.randint(1, n_agents)) for j in range(count)]


def play_pauses(soak: Soak, watch: Watch, client: PanelClient, t0: float, plan: list[tuple[float, int]],
                stop: threading.Event) -> None:
    """SIGSTOP robot i's process for ``PAUSE_S`` at each planned time; each start and end put on the record."""
    for t, robot in plan:
        if stop.wait(max(0.0, t0 + t - time.time())):
            return
        pid = watch.pid_of(f"robot {robot}")
        if pid is None:
            soak.notes.append(f"pause of robot {robot} at t = {t:.1f} s left out: no process of it up")
            continue
        entry: dict[str, Any] = {"robot": robot, "pid": pid, "t0": time.time() - t0}
        try:
            os.kill(pid, signal.SIGSTOP)
        except ProcessLookupError:
            continue
        with contextlib.suppress(PanelError):
            client.request("record", event="apply", kind="pause", targets=[robot], params={"seconds": PAUSE_S},
                           wall=time.time())
        stop.wait(PAUSE_S)
        try:
            os.kill(pid, signal.SIGCONT)
            entry["ok"] = True
        except ProcessLookupError:  # killed while paused (a chaos kill): its restart is a new process
            entry["ok"] = True
            entry["killed"] = True
        entry["t1"] = time.time() - t0
        with contextlib.suppress(PanelError):
            client.request("record", event="end", kind="pause", targets=[robot], params={}, wall=time.time())
        soak.pauses.append(entry)


def drive(soak: Soak, watch: Watch) -> None:
    """Start the run, the cold kills, chaos and the pauses; wait for the run's end."""
    run_dir, d = soak.run_dir, soak.duration_s
    scenario = soak.out / "soak.toml"
    scenario.write_text(scenario_text(soak.team, d))
    args = [*FORMATION, "run", str(scenario), "--clock", "real", "--no-figures", "--no-export",
            "--out", str(run_dir), "--namespace", soak.ns]
    with open(soak.out / "run.stdout", "wb") as fo, open(soak.out / "run.stderr", "wb") as fe:
        proc = subprocess.Popen(args, cwd=REPO, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
        stop = threading.Event()
        pauser: threading.Thread | None = None
        try:
            _wait_endpoint(run_dir, proc, STARTUP_S)
            with connect(NetOptions(), run_dir) as client:
                client.wait_step(1, STARTUP_S)
                doc = client.status()
                dt, n = float(doc["dt"]), len(doc["robots"])
                now = float(doc["t"])
                t0 = time.time() - now  # run.json gets its t0 later; this is within a status round of it
                chaos_start, chaos_end = max(now + 2.0, LEAD_S), d - TAIL_S
                if chaos_end - chaos_start < 2 * soak.interval:
                    raise RuntimeError(f"--minutes {soak.minutes:g} leaves no room for chaos")
                script = soak.out / "cold-kills.toml"
                script.write_text(cold_kill_script(soak, n, dt, chaos_start, chaos_end))
                for what, r in (("cold kills", _panel(run_dir, "--script", script)),
                                ("chaos", _panel(run_dir, "chaos", "--seed", soak.seed, "--interval", soak.interval,
                                                 "--kinds", ",".join(soak.kinds),
                                                 "--duration", round(chaos_end - now - 1.0, 3)))):
                    if r.returncode != 0:
                        raise RuntimeError(f"{what}: {(r.stderr or r.stdout).strip()}")
                    soak.notes.append(r.stdout.strip())
                watch.client = client
                pauser = threading.Thread(target=play_pauses, name="soak-pauses", daemon=True,
                                          args=(soak, watch, client, t0, pause_times(soak, n, chaos_start, chaos_end),
                                                stop))
                pauser.start()
                try:
                    soak.rc = proc.wait(d + 600.0)
                finally:
                    watch.client = None
                    stop.set()
                    pauser.join()
        except BaseException:
            stop.set()
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            raise


# ----------------------------------------------------------------------------- the checks
def _steps_by_robot(path: Path, n: int, dim: int, ns: str | None) -> tuple[dict[int, set[int]], Counter[str]]:
    steps: dict[int, set[int]] = defaultdict(set)
    counts: Counter[str] = Counter()
    for kind, i, msg in RunMessages(path, n, dim, ns, ("truth", "estimate")):
        if msg is None:
            counts[f"bad {kind}"] += 1
        elif kind == "truth":
            steps[0].add(int(msg["step"]))
        else:
            steps[i].add(int(msg.step))
    return steps, counts


def message_counts(path: Path) -> Counter[str]:
    counts: Counter[str] = Counter()
    for m in read_recording(path):
        parts = [part for part in m.key.split("/")[1:] if not part.isdigit()]  # agent/3/estimate -> estimate
        counts[parts[-1] if parts else m.key] += 1
    return counts


def _ranges(steps: list[int]) -> str:
    out: list[str] = []
    for k in steps:
        if out and out[-1].split("-")[-1] == str(k - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{k}"
        else:
            out.append(str(k))
    return ", ".join(out[:8]) + (f" (+{len(out) - 8} more)" if len(out) > 8 else "")


def check(soak: Soak, watch: Watch) -> dict[str, Any]:
    """Every check of the module's docstring; each loss goes to ``soak.lost``; what the table shows returned."""
    lost, run_dir = soak.lost, soak.run_dir
    if soak.rc != 0:
        tail = (soak.out / "run.stderr").read_text(errors="replace").strip().splitlines()[-3:]
        lost.append(f"run: formation run exited {soak.rc}: {' / '.join(tail)}")
    run_json = json.loads((run_dir / "run.json").read_text())
    if run_json.get("state") != "completed":
        lost.append(f"run: state {run_json.get('state')!r}, not completed")
    for name in ("deaths", "degraded", "records_missing"):
        if run_json.get(name):
            lost.append(f"run: run.json {name} = {run_json[name]}")
    sc = load(run_dir / "replay.toml")
    n, K, dt = sc.n_agents, sc.n_steps, sc.dt
    t0 = float(run_json["t0"])
    faults = read_faults_jsonl(run_dir / "faults.jsonl", sc)

    # faults by kind, and every kill's restart
    applied: Counter[str] = Counter()
    crashes: dict[tuple[str, int], dict[str, Any]] = {}
    restarts: dict[tuple[str, int], dict[str, Any]] = {}
    pause_records: Counter[str] = Counter()
    for _, rec, _ in faults:
        kind, table = rec.get("kind"), rec.get("table")
        if rec.get("event") == "apply":
            applied[f"{kind} (cold)" if kind == "crash" and rec.get("source") == "script" else str(kind)] += 1
        if table == "crashes":
            (crashes if rec["event"] == "apply" else restarts)[(rec["source"], rec["id"])] = rec
        if kind == "pause":
            pause_records[rec["event"]] += 1
    steps, bad = _steps_by_robot(run_dir / "recording.mcap", n, sc.dim, soak.ns)
    for bad_kind, count in bad.items():
        lost.append(f"recording: {count} invalid messages: {bad_kind}")
    recoveries: list[dict[str, Any]] = []
    for key, rec in sorted(crashes.items(), key=lambda kv: kv[1]["step"]):
        robot = rec["targets"][0]
        back = restarts.get(key)
        if back is None:
            lost.append(f"robot {robot}: killed at step {rec['step']} ({key[0]}), no restart on the record")
            continue
        first = min((k for k in steps[robot] if k >= back["step"]), default=None)
        lives = [life for life in watch.lives.values() if life.role == f"robot {robot}"
                 and life.start >= t0 + rec["t"] - SAMPLE_S]
        if first is None:
            lost.append(f"robot {robot}: restarted at step {back['step']} but published nothing after it")
        if not lives:
            lost.append(f"robot {robot}: restarted at step {back['step']} but no new process of it was sampled")
        recoveries.append({"what": f"kill {robot} ({'warm' if back['params'].get('warm') else 'cold'})",
                           "t": rec["t"], "down_s": back["t"] - rec["t"],
                           "back_s": None if first is None else (first - back["step"]) * dt,
                           "recovery_s": _recovery(run_dir, "crashes", robot, rec["t"])})
    if pause_records["apply"] != pause_records["end"]:
        lost.append(f"pauses: {pause_records['apply']} on the record, {pause_records['end']} ended")
    pause_windows: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for p in soak.pauses:
        robot = p["robot"]
        a, b = first_step(max(p["t0"] - 0.5, 0.0), dt), first_step(p["t1"] + 0.5, dt)
        pause_windows[robot].append((a, b))
        resumed = first_step(p["t1"], dt)
        first = min((k for k in steps[robot] if k >= resumed), default=None)
        if first is None and b < K:
            lost.append(f"robot {robot}: paused at t = {p['t0']:.1f} s, published nothing after")
        recoveries.append({"what": f"pause {robot}", "t": p["t0"], "down_s": p["t1"] - p["t0"],
                           "back_s": None if first is None else (first - resumed) * dt, "recovery_s": None})

    # every record complete
    down_at = [sc.schedule.state_at(sc.time(k)).down for k in range(K + 1)]
    skipped: dict[int, int] = {}
    status_doc = json.loads((run_dir / "status.json").read_text())
    for robot in range(1, n + 1):
        up_holes = [k for k in range(K + 1) if k not in steps[robot] and robot not in down_at[k]]
        paused = [k for k in up_holes if any(a <= k <= b for a, b in pause_windows[robot])]
        holes = [k for k in up_holes if k not in set(paused)]
        # the slots a robot skipped are counted as missed deadlines (its pauses' too); the status polls see every
        # life but for its last SAMPLE_S before a kill: a hole there is taken as skipped, not yet counted
        counted = max(missed_total(watch.missed.get(str(robot), [])),
                      int((status_doc.get(str(robot), {}).get("counters") or {}).get("deadline_missed", 0)))
        before_kill = {k for rec in crashes.values() if rec["targets"][0] == robot
                       for k in range(rec["step"] - int((SAMPLE_S + 1.0) / dt), rec["step"])}
        allowed = max(0, counted - len(paused)) + sum(1 for k in holes if k in before_kill)
        skipped[robot] = min(len(holes), allowed)
        if len(holes) > allowed:
            lost.append(f"robot {robot}: no estimate at {len(holes)} steps it was up ({_ranges(holes)}); "
                        f"it counted {counted} missed deadlines, {len(paused)} of them paused")
    truth_holes = [k for k in range(K + 1) if k not in steps[0]]
    if truth_holes:
        lost.append(f"world: no truth at {len(truth_holes)} steps ({_ranges(truth_holes)})")
    for record in sorted((run_dir / "records").glob("agent-*.mcap")):
        robot = int(record.stem.split("-")[1].split(".")[0])
        own, _ = _steps_by_robot(record, n, sc.dim, None)
        missing = sorted(own[robot] - steps[robot])
        if missing:
            lost.append(f"robot {robot}: {len(missing)} estimates of {record.name} not in recording.mcap "
                        f"({_ranges(missing)})")

    # resources
    resources = resource_rows(soak, watch, t0)
    for row in resources:
        if row["judged"] and row["rss_growth"] > RSS_GROWTH:
            lost.append(f"{row['role']} (pid {row['pid']}): RSS grew {100 * row['rss_growth']:.1f} % "
                        f"({row['rss0'] / 1024:.1f} -> {row['rss1'] / 1024:.1f} MiB)")
        for count_of in ("threads", "fds"):
            if row["judged"] and row[f"{count_of}_grew"]:
                lost.append(f"{row['role']} (pid {row['pid']}): {count_of} grew {row[count_of + '0']} -> "
                            f"{row[count_of + '1']} (and stayed up)")
    return {"applied": applied, "recoveries": recoveries, "resources": resources, "skipped": skipped,
            "messages": message_counts(run_dir / "recording.mcap"), "n_steps": K}


def _recovery(run_dir: Path, table: str, robot: int, start: float) -> float | None:
    with contextlib.suppress(OSError, ValueError):
        for w in json.loads((run_dir / "summary.json").read_text()).get("windows", []):
            if w["table"] == table and w["targets"] == [robot] and abs(w["start"] - start) < 1e-6:
                return w.get("recovery_s")
    return None


def resource_rows(soak: Soak, watch: Watch, t0: float) -> list[dict[str, Any]]:
    """Per process life: its samples at its own start + warm-up and at the end (the run's last step)."""
    end = t0 + soak.duration_s
    rows = []
    for life in sorted(watch.lives.values(), key=lambda life: (life.role, life.start)):
        inside = [s for s in life.samples if s.wall <= end]
        if not inside:
            continue
        start = max(life.start, t0) if life.role != "orchestrator" else t0
        judged = [s for s in inside if s.wall >= start + soak.warmup_s]
        row: dict[str, Any] = {"role": life.role, "pid": life.pid, "start": inside[0], "end": inside[-1],
                               "judged": len(judged) >= 3}
        base = judged[0] if judged else inside[0]
        last = judged[-1] if judged else inside[-1]
        row.update(rss0=base.rss_kib, rss1=last.rss_kib, rss_growth=last.rss_kib / base.rss_kib - 1.0,
                   threads0=base.threads, threads1=last.threads, fds0=base.fds, fds1=last.fds,
                   span_s=last.wall - base.wall)
        # a count grows when the last third of the judged samples stays above every sample before the end of
        # their first third, its warm-up's too: the connections a process holds step between a few levels as
        # neighbours are killed and come back (a world's fds went 39, 41, 37, 39 and ended at 41), a leak climbs
        third = len(judged) // 3
        head = [s for s in inside if third and s.wall <= judged[third - 1].wall]
        tail = judged[-third:] if third else []
        for count_of, slack in (("threads", 0), ("fds", FD_SLACK)):
            row[f"{count_of}_grew"] = len(judged) >= 6 and (min(getattr(s, count_of) for s in tail)
                                                            > max(getattr(s, count_of) for s in head) + slack)
        rows.append(row)
    return rows


def replay(soak: Soak) -> dict[str, Any]:
    """The lockstep version of the soak (``formation run DIR/replay.toml --clock sim``) against
    ``formation sim DIR/replay.toml``: equal bit for bit."""
    replay_toml = soak.run_dir / "replay.toml"
    lock_dir, sim_dir = soak.out / "lockstep", soak.out / "sim"
    t = time.perf_counter()
    r = subprocess.run([*FORMATION, "run", str(replay_toml), "--clock", "sim", "--no-figures", "--no-export",
                        "--out", str(lock_dir), "--namespace", soak.ns + "ls"], cwd=REPO, capture_output=True,
                       text=True, timeout=REPLAY_TIMEOUT_S, stdin=subprocess.DEVNULL)
    lock_s = time.perf_counter() - t
    if r.returncode != 0:
        soak.lost.append(f"replay: the lockstep run of replay.toml exited {r.returncode}: "
                         f"{(r.stderr.strip().splitlines() or ['(no output)'])[-1]}")
        return {"lockstep_s": lock_s}
    s = subprocess.run([*FORMATION, "sim", str(replay_toml), "--no-figures", "--out", str(sim_dir)], cwd=REPO,
                       capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S, stdin=subprocess.DEVNULL)
    if s.returncode != 0:
        soak.lost.append(f"replay: formation sim of replay.toml exited {s.returncode}: {s.stderr.strip()[-200:]}")
        return {"lockstep_s": lock_s}
    a, b = Trace.load(lock_dir / "trace.npz"), Trace.load(sim_dir / "trace.npz")
    out: dict[str, Any] = {"lockstep_s": lock_s, "steps": a.x.shape[0] - 1}
    for name in ("x", "xhat"):
        got, ref = getattr(a, name), getattr(b, name)
        if got.shape != ref.shape:
            soak.lost.append(f"replay: {name} of the lockstep run is {got.shape}, the simulator's {ref.shape}")
            continue
        diff = np.abs(got - ref)
        out[f"{name}_max_diff"] = float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0
        if not np.array_equal(got, ref, equal_nan=True):
            k = int(np.argwhere(~((got == ref) | (np.isnan(got) & np.isnan(ref))))[0][0])
            soak.lost.append(f"replay: {name} of the lockstep run differs from formation sim from step {k} "
                             f"(largest difference {out[f'{name}_max_diff']:.3g})")
    fa = json.loads((lock_dir / "summary.json").read_text())["final"]
    fb = json.loads((sim_dir / "summary.json").read_text())["final"]
    for key in ("estimation_error", "centroid_error", "formation_error"):
        if fa[key] != fb[key]:
            soak.lost.append(f"replay: final {key} {fa[key]!r} (lockstep) != {fb[key]!r} (formation sim)")
    out["final"] = fb
    return out


# ----------------------------------------------------------------------------- the table
def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def table(soak: Soak, got: dict[str, Any], rep: dict[str, Any]) -> list[str]:
    lines = [f"## Soak: {soak.team}, {soak.minutes:g} min real time, seed {soak.seed}, chaos every "
             f"{soak.interval:g} s ({', '.join(soak.kinds)}), cold kills and pauses every {FAULTS_EVERY_S:g} s", "",
             "| what | value |", "|---|---|"]
    applied = got["applied"]
    lines.append(f"| faults applied ({sum(applied.values())}) | "
                 + ", ".join(f"{k} {v}" for k, v in sorted(applied.items())) + " |")
    recs = got["recoveries"]
    for kind in ("kill", "pause"):
        mine = [r for r in recs if r["what"].startswith(kind)]
        if not mine:
            continue
        back = [r["back_s"] for r in mine if r["back_s"] is not None]
        rec = [r["recovery_s"] for r in mine if r["recovery_s"] is not None]
        lines.append(f"| {kind}s: came back | {len(back)} of {len(mine)}; first estimate after the restart "
                     f"{_fmt(min(back) if back else None, '.2f')}-{_fmt(max(back) if back else None, '.2f')} s |")
        if kind == "kill":
            lines.append(f"| kills: estimation error below {0.1:g} m again | {len(rec)} of {len(mine)}; "
                         f"{_fmt(min(rec) if rec else None, '.2f')}-{_fmt(max(rec) if rec else None, '.2f')} s "
                         "after the restart |")
    for row in got["resources"]:
        lines.append(f"| {row['role']} pid {row['pid']}: RSS MiB / threads / fds | "
                     f"{row['rss0'] / 1024:.1f} / {row['threads0']} / {row['fds0']} -> "
                     f"{row['rss1'] / 1024:.1f} / {row['threads1']} / {row['fds1']} over {row['span_s']:.0f} s "
                     f"({100 * row['rss_growth']:+.1f} % RSS{'' if row['judged'] else ', too short to judge'}) |")
    msgs = got["messages"]
    lines.append(f"| messages recorded ({sum(msgs.values())}) | "
                 + ", ".join(f"{k} {v}" for k, v in msgs.most_common()) + " |")
    skipped = {r: s for r, s in got["skipped"].items() if s}
    lines.append(f"| estimates missing, counted as missed deadlines | "
                 f"{', '.join(f'robot {r}: {s}' for r, s in skipped.items()) or 'none'} |")
    if "x_max_diff" in rep:
        lines.append(f"| replay: lockstep run of replay.toml vs formation sim | {rep['steps']} steps, "
                     f"largest difference x {rep['x_max_diff']:.3g}, xhat {rep['xhat_max_diff']:.3g} "
                     f"(lockstep {rep['lockstep_s']:.0f} s) |")
    return lines


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0, help="real-time length of the run (default 30)")
    p.add_argument("--team", choices=("paper", "ring10"), default="paper")
    p.add_argument("--seed", type=int, default=1, help="seed of chaos, the cold kills and the pauses")
    p.add_argument("--out", type=Path, default=None, help="a new or empty folder (default: a temporary one)")
    p.add_argument("--kinds", default=",".join(CHAOS_KINDS), help="chaos's kinds (default: all)")
    p.add_argument("--interval", type=float, default=INTERVAL_S, help="seconds between two chaos faults")
    p.add_argument("--recheck", type=Path, default=None, metavar="OUT",
                   help="check a finished soak's folder again (its soak.json and run), without running it")
    args = p.parse_args(argv)
    # chaos partitions the team: replay.toml's graph is disconnected then, which is the point here
    warnings.filterwarnings("ignore", category=TopologyWarning)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in CHAOS_KINDS]
    if bad or not kinds:
        p.error(f"--kinds: unknown kind(s) {bad}; choose among {', '.join(CHAOS_KINDS)}")
    if args.minutes <= 0:
        p.error("--minutes must be > 0")
    if args.recheck is not None:
        return recheck(args.recheck)
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="soak-"))
    if out.exists() and any(out.iterdir()):
        p.error(f"--out {out}: not empty")
    out.mkdir(parents=True, exist_ok=True)
    soak = Soak(args.minutes, args.team, args.seed, out.resolve(), kinds, args.interval,
                ns=f"soak{os.getpid()}x{int(time.time()) % 100000}")
    print("\n".join(machine_header()))
    print(f"soak: {soak.team}, {soak.minutes:g} min, seed {soak.seed}, in {soak.out}", flush=True)
    try:
        with Watch(soak.ns) as watch:
            drive(soak, watch)
    except (RuntimeError, PanelError, subprocess.TimeoutExpired) as exc:
        print(f"lost: the soak did not run to its end: {exc}")
        return 1
    save(soak, watch)
    return report(soak, watch)


def save(soak: Soak, watch: Watch) -> None:
    """``OUT/soak.json``: what the checks read besides the run's own files (``--recheck OUT`` reads it back)."""
    doc = {"minutes": soak.minutes, "team": soak.team, "seed": soak.seed, "kinds": soak.kinds,
           "interval": soak.interval, "ns": soak.ns, "rc": soak.rc, "pauses": soak.pauses, "notes": soak.notes,
           "missed": watch.missed,
           "lives": [{"role": life.role, "pid": life.pid,
                      "samples": [[x.wall, x.rss_kib, x.threads, x.fds] for x in life.samples]}
                     for life in watch.lives.values()]}
    (soak.out / "soak.json").write_text(json.dumps(doc))


def recheck(out: Path) -> int:
    """The checks, the replay and the table again, from a finished soak's folder."""
    doc = json.loads((out / "soak.json").read_text())
    soak = Soak(doc["minutes"], doc["team"], doc["seed"], out.resolve(), doc["kinds"], doc["interval"],
                ns=doc["ns"], rc=doc["rc"], pauses=doc["pauses"], notes=doc["notes"])
    watch = Watch(soak.ns)
    watch.missed.update({k: [tuple(v) for v in series] for k, series in doc["missed"].items()})
    for k, life in enumerate(doc["lives"]):
        watch.lives[(life["pid"], k)] = Life(life["role"], life["pid"], [Sample(*v) for v in life["samples"]])
    for name in ("lockstep", "sim"):
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(out / name)
    return report(soak, watch)


def report(soak: Soak, watch: Watch) -> int:
    """Check, replay, print the table and what was lost; the exit code."""
    got = check(soak, watch)
    rep = replay(soak)
    print("\n".join(table(soak, got, rep)))
    for note in soak.notes:
        print(f"note: {note}")
    if soak.lost:
        print("lost:")
        for line in soak.lost:
            print(f"- {line}")
        return 1
    print("lost: nothing")
    return 0


if __name__ == "__main__":
    sys.exit(main())
