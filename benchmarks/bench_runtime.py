"""Runtime benchmarks: ``formation run`` end to end, one OS process and Zenoh peer per robot.

A script that prints Markdown tables, not a test::

    python -m benchmarks.bench_runtime                 # full run (several minutes)
    python -m benchmarks.bench_runtime --quick         # smoke run: N = 5 only (+ paper), short (< 30 s)
    python -m benchmarks.bench_runtime --sizes 5,20    # other sizes (lockstep and real time)
    python -m benchmarks.bench_runtime --targets       # issue 30's targets in one invocation (<= 40 min)
    python -m benchmarks.bench_runtime --targets --quick   # its smoke (< 3 min)
    python -m benchmarks.bench_runtime --startup       # launch to all alive / ready, N = 5, 20, 50, 100, default flags

Every configuration runs ``formation run`` once as a child process, on a
generated ring scenario (point robots, static centroid, circle formation,
``random_box`` initial positions, dt = 0.05 s). The numbers come from what a
run leaves behind: the recording's tick log times, ``status.json``,
``summary.json`` and the CPU / peak-RSS line each child prints at exit
(``DIR/logs/*.log``). A watcher session (in this process) listens on its own
loopback port; the children are told to ``--connect`` to it as well, so it
sees their alive / ready liveliness tokens the moment they are declared.

See ``benchmarks/README.md`` for what each column means.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from benchmarks._common import DT_S, REPO, cell, fmt, machine_header, ring_neighbours, runtime_ring_text, spread
from benchmarks.bare import INBOXES, BareResult, run_bare
from bus import keys, security
from bus.net import NetOptions, free_tcp_port, local_endpoint, open_session
from bus.procstat import cmdline, machine_jiffies, machine_steal, pids, proc_stat, steal_share
from bus.recording import read_recording
from experiment import scenario as scenario_mod
from formation.sim.simulator import run as sim_run

FULL_LOCKSTEP_SIZES = (5, 20, 50, 100)
FULL_REALTIME_SIZES = (5, 20, 50, 100)
LOCKSTEP_STEPS = 1000  # 50 s of simulated time at dt = 0.05
LOCKSTEP_STEPS_LARGE = 300  # N > 20: fewer steps, the same per-step figures
REALTIME_S = 20.0
QUICK_LOCKSTEP_STEPS = 200
QUICK_REALTIME_S = 4.0

TARGET_PAPER_STEPS_PER_S = 400.0
TARGET_RT_N = 50
TARGET_RT_MISSED_PCT = 1.0
TARGET_RT_P99_MS = 5.0
TARGET_RSS_MB = 60.0  # megabytes (1e6 bytes); logs print MiB
# Against the bare-Zenoh bound, measured in the same invocation (benchmarks/bare.py).
TARGET_BOUND_LOCKSTEP = 0.8  # the paper scenario's steps/s over the bare pattern's
TARGET_BOUND_ROBOT_CPU = 1.3  # a robot process's CPU per second over a bare robot's, at 20 Hz
TARGET_BOUND_N = 100
TARGET_BOUND_P99 = 1.5  # at N = TARGET_BOUND_N: the median robot's p99 over the bare pattern's

STOP_GRACE_S = 15.0
ERROR_TAIL_LINES = 15

_CPU_RE = re.compile(r"cpu user ([\d.]+) s, sys ([\d.]+) s \(main thread ([\d.]+) s\), max rss ([\d.]+) MiB")


# ----------------------------------------------------------------------------- machine load
class _Sampler:
    """A daemon thread that appends ``(time.time_ns(), self._read())`` every ``interval_s``; ``with`` runs it."""

    def __init__(self, interval_s: float, name: str) -> None:
        self.interval_s = interval_s
        self.samples: list[tuple[int, Any]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def _read(self) -> Any:
        """One sample, or None to skip this one."""
        raise NotImplementedError

    def _loop(self) -> None:
        while True:
            got = self._read()
            if got is not None:
                self.samples.append((time.time_ns(), got))
            if self._stop.wait(self.interval_s):
                return

    def __enter__(self) -> Any:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def between(self, start_ns: int, end_ns: int) -> tuple[Any, Any, float] | None:
        """The first and the last sample inside ``[start_ns, end_ns]`` and the seconds between them."""
        inside = [s for s in self.samples if start_ns <= s[0] <= end_ns]
        if len(inside) < 2:
            return None
        (t0, a), (t1, b) = inside[0], inside[-1]
        return a, b, (t1 - t0) / 1e9


class CpuSampler(_Sampler):
    """Samples the machine-wide CPU counters of ``/proc/stat`` (every process, not only ours)."""

    def __init__(self, interval_s: float = 0.25) -> None:
        super().__init__(interval_s, "cpu-sampler")  # samples: (busy jiffies, total jiffies)

    def _read(self) -> tuple[int, int] | None:
        return machine_jiffies()

    def busy_pct(self, start_ns: int, end_ns: int) -> float | None:
        """Busy share of all cores between the samples nearest ``start_ns`` and ``end_ns`` [%]."""
        got = self.between(start_ns, end_ns)
        if got is None or got[1][1] == got[0][1]:
            return None
        (busy0, total0), (busy1, total1), _ = got
        return 100.0 * (busy1 - busy0) / (total1 - total0)


class ProcCpu(_Sampler):
    """CPU of each process of one run, from ``/proc/<pid>/stat``, sampled; the same for a run and its bare twin.

    A process belongs to the run when its command line holds ``--namespace NS``
    or ``--ns NS`` (the bare pattern). :meth:`per_second` gives each one's CPU
    seconds per wall second between two instants (the first and the last
    tick), so start-up and the writing of results are left out on both sides.
    """

    def __init__(self, ns: str, interval_s: float = 0.2) -> None:
        super().__init__(interval_s, "proc-cpu")  # samples: role -> utime + stime ticks
        self.ns = ns
        self._roles: dict[int, str | None] = {}
        self._hz = os.sysconf("SC_CLK_TCK")

    def _role(self, pid: int) -> str | None:
        if pid in self._roles:
            return self._roles[pid]
        argv = cmdline(pid)
        role = None
        if any(a in ("--namespace", "--ns") and b == self.ns for a, b in zip(argv, argv[1:], strict=False)):
            ident = argv[argv.index("--id") + 1] if "--id" in argv else None
            if "--child" in argv:  # the bare pattern: bare.py --child ROLE ...
                kind = argv[argv.index("--child") + 1]
            else:
                kind = next((a for a in ("agent", "agents", "world", "run") if a in argv), "?")  # -m agents, -m world
            role = {"agent": f"robot {ident}", "agents": f"robot {ident}", "robot": f"robot {ident}",
                    "run": "orchestrator"}.get(kind, kind)
            self._roles[pid] = role
        # not one of ours (yet): not cached, a process read between its fork and its exec still shows its
        # parent's command line
        return role

    def _read(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for pid in pids():
            role = self._role(pid)
            if role is None:
                continue
            st = proc_stat(pid)
            if st is not None:
                out[role] = out.get(role, 0) + st.utime + st.stime
        return out

    def per_second(self, start_ns: int, end_ns: int) -> dict[str, float]:
        """Role -> CPU seconds per second between the samples nearest inside ``[start_ns, end_ns]``."""
        got = self.between(start_ns, end_ns)
        if got is None:
            return {}
        a, b, span = got
        return {role: (b[role] - a.get(role, 0)) / self._hz / span for role in b if role in a}


# ----------------------------------------------------------------------------- watcher
class TokenClock:
    """A Zenoh session that notes when each alive / ready token of a namespace first appears."""

    def __init__(self, ns: str, secure: str | None = None, sc: scenario_mod.Scenario | None = None) -> None:
        """``secure``: a secure run's certificates; the watcher then joins it as its observer."""
        self.ns = ns
        self.endpoint = local_endpoint(free_tcp_port(), "tls" if secure else "tcp")
        self.first_ns: dict[str, int] = {}
        self._lock = threading.Lock()
        net = NetOptions(namespace=ns, listen=(self.endpoint,), secure=secure)
        access = None
        if secure is not None and sc is not None:
            access = security.acl(security.OBSERVER, ns, security.receivers(sc))
        self._session = open_session(net, identity=security.OBSERVER, access=access)
        live = self._session.liveliness()
        self._subs = [live.declare_subscriber(keys.token_pattern(ns, kind), self._on, history=True)
                      for kind in ("alive", "ready")]

    def _on(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.time_ns()
        key = str(sample.key_expr)
        with self._lock:
            self.first_ns.setdefault(key, now)

    def times(self, kind: str, n_agents: int) -> list[int] | None:
        """First-seen times of the world's and every robot's ``kind`` token; None if one never came."""
        want = [keys.token_key(self.ns, kind, keys.WORLD_ROLE)] + [
            keys.token_key(self.ns, kind, keys.agent_role(i)) for i in range(1, n_agents + 1)]
        with self._lock:
            got = [self.first_ns.get(k) for k in want]
        return None if any(t is None for t in got) else sorted(t for t in got if t is not None)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._session.close()


# ----------------------------------------------------------------------------- one run
@dataclass
class ProcStats:
    name: str
    user_s: float
    sys_s: float
    main_s: float
    rss_mib: float

    @property
    def cpu_s(self) -> float:
        return self.user_s + self.sys_s


@dataclass
class RunResult:
    label: str
    n_agents: int
    clock: str
    steps: int  # K: the run publishes ticks 0..K
    ok: bool = False
    error: str = ""  # full text for the Failures section
    brief: str = ""  # one line for the table cell
    wall_s: float = math.nan  # launch to exit of `formation run`
    ticks: list[int] = field(default_factory=list)  # log_time_ns of each distinct tick
    first_alive_s: float | None = None  # all from the launch
    all_alive_s: float | None = None
    all_ready_s: float | None = None
    first_tick_s: float | None = None
    status: dict[str, Any] = field(default_factory=dict)
    procs: list[ProcStats] = field(default_factory=list)
    tree_cpu_s: float = math.nan  # orchestrator + every child (RUSAGE_CHILDREN delta)
    busy_pct: float | None = None  # machine-wide CPU busy between the first and the last tick
    final: dict[str, float] | None = None
    ref_final: dict[str, float] | None = None
    cpu_per_s: dict[str, float] = field(default_factory=dict)  # role -> CPU s per s, first to last tick
    bare: BareResult | None = None  # the bare-Zenoh pattern of the same case, run just before: the best inbox
    bare_cpu_per_s: dict[str, float] = field(default_factory=dict)
    bare_by_inbox: dict[str, tuple[BareResult, dict[str, float]]] = field(default_factory=dict)
    bare_work: tuple[BareResult, dict[str, float]] | None = None  # the better inbox again, with --work core

    @property
    def run_s(self) -> float:
        return (self.ticks[-1] - self.ticks[0]) / 1e9 if len(self.ticks) > 1 else math.nan

    @property
    def steps_per_s(self) -> float:
        return (len(self.ticks) - 1) / self.run_s if len(self.ticks) > 1 else math.nan

    @property
    def robots(self) -> list[ProcStats]:
        return [p for p in self.procs if p.name != "world"]

    @property
    def world(self) -> ProcStats | None:
        return next((p for p in self.procs if p.name == "world"), None)


def _tail(path: Path, lines: int) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no output)"
    return "\n".join(text[-lines:]) if text else "(no output)"


def _proc_stats(logs: Path) -> list[ProcStats]:
    out = []
    for log in sorted(logs.glob("*.log")):
        found = _CPU_RE.findall(log.read_text(errors="replace"))
        if found:
            out.append(ProcStats(log.stem.replace("agent_", "robot "), *(float(g) for g in found[-1])))
    return out


def _tick_times(recording: Path, ns: str) -> list[int]:
    """log_time_ns of the first copy of each tick, in step order."""
    tick = keys.tick_key(ns)
    times = []
    try:
        for m in read_recording(recording):
            if m.key == tick:
                times.append(m.log_time_ns)
    except (OSError, ValueError):
        pass
    return sorted(times)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM the orchestrator we started (it stops its children), then SIGKILL it."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        proc.kill()  # its children watch its pid and leave on their own
        proc.wait()


def run_once(label: str, scenario: str, sc: scenario_mod.Scenario, clock: str, out: Path, timeout_s: float,
             ns: str, watch: bool = True, extra: Sequence[str] = (), repo: Path = REPO, *, links: str | None = None,
             defaults: bool = False, reference: bool = True) -> RunResult:
    """``formation run SCENARIO --clock CLOCK --robot point --no-figures --links LINKS [EXTRA...]`` with a timeout;
    collect what it left. ``repo``: the checkout to run (its working directory: ``python -m`` takes its packages
    from there). ``links``: ``--links`` (default: the module's LINKS). ``defaults``: ``formation run SCENARIO --out
    DIR --namespace NS [EXTRA...]`` and nothing else (real time, the scenario's robot, figures: what a user's
    first run does). ``reference``: also run the reference simulator for the errors column."""
    res = RunResult(label, sc.n_agents, clock, sc.n_steps)
    out.parent.mkdir(parents=True, exist_ok=True)
    secure = extra[list(extra).index("--secure") + 1] if "--secure" in extra else None
    watcher = TokenClock(ns, secure, sc) if watch else None
    sampler = CpuSampler()
    procs = ProcCpu(ns)
    if defaults:
        if clock != "real":
            raise ValueError("run_once(defaults=True) runs formation run's default clock, real")
        args = [sys.executable, "-m", "formation", "run", scenario, "--out", str(out), "--namespace", ns, *extra]
    else:
        args = [sys.executable, "-m", "formation", "run", scenario, "--clock", clock, "--robot", "point",
                "--no-figures", "--out", str(out), "--namespace", ns, "--links", links or LINKS, *extra]
    if watcher is not None:
        args += ["--connect", watcher.endpoint]
    # beside the run directory: formation run refuses a directory holding files it did not write
    stdout, stderr = out.with_name(out.name + ".stdout"), out.with_name(out.name + ".stderr")
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        with open(stdout, "wb") as fo, open(stderr, "wb") as fe, sampler, procs:
            launch_ns = time.time_ns()
            start = time.perf_counter()
            proc = subprocess.Popen(args, cwd=repo, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
            try:
                rc = proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                rc = None
                _stop(proc)
            except BaseException:
                _stop(proc)
                raise
            res.wall_s = time.perf_counter() - start
    finally:
        if watcher is not None:
            watcher.close()
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    res.tree_cpu_s = (cpu_after.ru_utime + cpu_after.ru_stime) - (cpu_before.ru_utime + cpu_before.ru_stime)

    if rc is None or rc != 0:
        what = f"timed out after {timeout_s:g} s" if rc is None else f"exit code {rc}"
        err_tail = _tail(stderr, ERROR_TAIL_LINES)
        res.error = f"{what}; stderr tail:\n{err_tail}\nworld log tail:\n{_tail(out / 'logs' / 'world.log', 3)}"
        last = [ln for ln in err_tail.splitlines() if ln.strip()]
        res.brief = f"{what}: {last[-1][:160]}" if last else what
    else:
        res.ok = True

    res.ticks = _tick_times(out / "recording.mcap", ns)
    if res.ticks:
        res.first_tick_s = (res.ticks[0] - launch_ns) / 1e9
        res.busy_pct = sampler.busy_pct(res.ticks[0], res.ticks[-1])
        res.cpu_per_s = procs.per_second(res.ticks[0], res.ticks[-1])
    if watcher is not None:
        alive = watcher.times("alive", sc.n_agents)
        ready = watcher.times("ready", sc.n_agents)
        with watcher._lock:
            firsts = [t for k, t in watcher.first_ns.items() if "/alive/" in k and "orchestrator" not in k]
        res.first_alive_s = (min(firsts) - launch_ns) / 1e9 if firsts else None
        res.all_alive_s = (alive[-1] - launch_ns) / 1e9 if alive else None
        res.all_ready_s = (ready[-1] - launch_ns) / 1e9 if ready else None
    for name, attr in (("status.json", "status"), ("summary.json", "final")):
        try:
            doc = json.loads((out / name).read_text())
        except (OSError, ValueError):
            continue
        setattr(res, attr, doc if attr == "status" else doc.get("final"))
    res.procs = _proc_stats(out / "logs")
    if not reference:
        return res
    try:
        res.ref_final = sim_run(sc)[1]["final"]
    except Exception as exc:  # noqa: BLE001 - a sanity column must not stop the benchmark
        res.ref_final = None
        print(f"<!-- reference simulation of {label} failed: {exc} -->", file=sys.stderr)
    return res


# ----------------------------------------------------------------------------- formatting
def _errors(final: dict[str, float] | None) -> str:
    if not final:
        return "-"
    vals = [final.get(k) for k in ("estimation_error", "centroid_error", "formation_error")]
    return " / ".join("n/a" if v is None else f"{v:.1e}" for v in vals)


def _state(r: RunResult) -> str:
    if r.ok:
        return "ok"
    return cell(f"**FAILED** ({r.brief or 'see Failures'})")


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**MISSED**"


def _counter_sum(r: RunResult, name: str) -> int:
    return sum(int(s.get("counters", {}).get(name, 0)) for s in r.status.values())


def latencies_ms(r: RunResult) -> tuple[list[float], list[float]]:
    p50 = [s["latency_us"]["p50"] / 1e3 for s in r.status.values() if s.get("latency_us")]
    p99 = [s["latency_us"]["p99"] / 1e3 for s in r.status.values() if s.get("latency_us")]
    return p50, p99


def missed_pct(r: RunResult) -> float | None:
    if not r.status:
        return None
    return 100.0 * _counter_sum(r, "deadline_missed") / (r.n_agents * r.steps)


def _mib_to_mb(v: float) -> float:
    return v * 1024 * 1024 / 1e6


def lockstep_table(rows: Sequence[RunResult]) -> list[str]:
    out = [
        f"## Lockstep throughput (`formation run --clock sim`, point robots, dt = {DT_S} s)",
        "",
        "| scenario | N | steps | ticks recorded | launch-to-exit s | first-to-last tick s | steps/s | "
        "x real time | machine CPU busy % | missing | final errors est / centroid / formation (run) | "
        "same, simulator | result |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---|",
    ]
    for r in rows:
        sps = r.steps_per_s
        out.append(f"| {r.label} | {r.n_agents} | {r.steps} | {len(r.ticks)} | {fmt(r.wall_s, '.1f')} | "
                   f"{fmt(r.run_s, '.2f')} | {fmt(sps, ',.0f')} | {fmt(sps * DT_S, '.1f')}x | "
                   f"{fmt(r.busy_pct, '.0f')} | {_counter_sum(r, 'missing') if r.status else '-'} | "
                   f"{_errors(r.final)} | {_errors(r.ref_final)} | {_state(r)} |")
    out.append("")
    paper = next((r for r in rows if r.label == "paper"), None)
    if paper is None:
        out.append(f"- Target: paper scenario >= {TARGET_PAPER_STEPS_PER_S:g} steps/s: not measured in this run.")
    else:
        sps = paper.steps_per_s
        ok = paper.ok and not math.isnan(sps) and sps >= TARGET_PAPER_STEPS_PER_S
        out.append(f"- Target: paper scenario (`--robot point`) >= {TARGET_PAPER_STEPS_PER_S:g} steps/s "
                   f"(20x real time): {_verdict(ok)} ({fmt(sps, ',.0f')} steps/s)")
    out.append("")
    return out


def _periods_ms(ticks: Sequence[int]) -> list[float]:
    """The periods between consecutive recorded ticks [ms]; none for fewer than three ticks."""
    return [(b - a) / 1e6 for a, b in zip(ticks, ticks[1:], strict=False)] if len(ticks) > 2 else []


def realtime_table(rows: Sequence[RunResult]) -> list[str]:
    out = [
        f"## Real time at {1 / DT_S:g} Hz (`formation run --clock real`, point robots)",
        "",
        "| N | steps | ticks recorded | deadline missed | estimate latency p50 ms (median robot) | "
        "p99 ms (median robot) | p99 ms (worst robot) | stale | missing | lost | tick period p50 / max ms | "
        "machine CPU busy % | final errors est / centroid / formation (run) | same, simulator | result |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|---|---|",
    ]
    for r in rows:
        p50, p99 = latencies_ms(r)
        missed = missed_pct(r)
        missed_txt = "-" if missed is None else f"{_counter_sum(r, 'deadline_missed')} ({missed:.2f} %)"
        periods = _periods_ms(r.ticks)
        period = f"{statistics.median(periods):.1f} / {max(periods):.1f}" if periods else "-"
        have = bool(r.status)
        out.append(
            f"| {r.n_agents} | {r.steps} | {len(r.ticks)} | {missed_txt} | "
            f"{fmt(statistics.median(p50) if p50 else None)} | {fmt(statistics.median(p99) if p99 else None)} | "
            f"{fmt(max(p99) if p99 else None)} | {_counter_sum(r, 'stale') if have else '-'} | "
            f"{_counter_sum(r, 'missing') if have else '-'} | {_counter_sum(r, 'lost') if have else '-'} | "
            f"{period} | {fmt(r.busy_pct, '.0f')} | {_errors(r.final)} | {_errors(r.ref_final)} | {_state(r)} |")
    out.append("")
    at = next((r for r in rows if r.n_agents == TARGET_RT_N), None)
    if at is None:
        out.append(f"- Targets at N = {TARGET_RT_N}: not measured in this run.")
    else:
        missed = missed_pct(at)
        _, p99 = latencies_ms(at)
        worst = max(p99) if p99 else None
        med = statistics.median(p99) if p99 else None
        out.append(f"- Target: N = {TARGET_RT_N} at {1 / DT_S:g} Hz with < {TARGET_RT_MISSED_PCT:g} % missed "
                   f"deadlines: {_verdict(at.ok and missed is not None and missed < TARGET_RT_MISSED_PCT)} "
                   f"({fmt(missed)} %)")
        out.append(f"- Target: p99 estimate latency < {TARGET_RT_P99_MS:g} ms at N = {TARGET_RT_N}: "
                   f"worst robot {_verdict(worst is not None and worst < TARGET_RT_P99_MS)} ({fmt(worst)} ms); "
                   f"median robot {_verdict(med is not None and med < TARGET_RT_P99_MS)} ({fmt(med)} ms)")
    out.append("")
    return out


def resource_table(rows: Sequence[RunResult]) -> list[str]:
    out = [
        "## Processes: peak RSS and CPU (from each child's exit line in `DIR/logs/*.log`)",
        "",
        "| run | N | robot RSS MiB median / max | world RSS MiB | robot CPU s median / max (main thread median) | "
        "world CPU s | orchestrator CPU s | all CPU s / launch-to-exit s |",
        "|---|---:|---|---:|---|---:|---:|---:|",
    ]
    worst_mib = None
    for r in rows:
        robots, world = r.robots, r.world
        if robots:
            rss = [p.rss_mib for p in robots]
            cpu = [p.cpu_s for p in robots]
            rss_txt = f"{statistics.median(rss):.1f} / {max(rss):.1f}"
            cpu_txt = (f"{statistics.median(cpu):.2f} / {max(cpu):.2f} "
                       f"({statistics.median(p.main_s for p in robots):.2f})")
            worst_mib = max(rss) if worst_mib is None else max(worst_mib, max(rss))
        else:
            rss_txt = cpu_txt = "-"
        children_cpu = sum(p.cpu_s for p in r.procs)
        orch = r.tree_cpu_s - children_cpu if r.procs and len(r.procs) == r.n_agents + 1 else math.nan
        world_rss = fmt(world.rss_mib if world else None, ".1f")
        world_cpu = fmt(world.cpu_s if world else None)
        out.append(f"| {r.label} ({r.clock}) | {r.n_agents} | {rss_txt} | {world_rss} | {cpu_txt} | "
                   f"{world_cpu} | {fmt(orch)} | {fmt(r.tree_cpu_s, '.1f')} / {fmt(r.wall_s, '.1f')} = "
                   f"{fmt(r.tree_cpu_s / r.wall_s, '.2f')} cores |")
    out.append("")
    if worst_mib is None:
        out.append(f"- Target: robot process peak RSS <= {TARGET_RSS_MB:g} MB: not measured.")
    else:
        mb = _mib_to_mb(worst_mib)
        out.append(f"- Target: robot process peak RSS <= {TARGET_RSS_MB:g} MB "
                   f"({TARGET_RSS_MB * 1e6 / 2**20:.1f} MiB), judged on the largest over all runs: "
                   f"{_verdict(mb <= TARGET_RSS_MB)} ({worst_mib:.1f} MiB = {mb:.1f} MB)")
    out.append("")
    return out


def startup_table(rows: Sequence[RunResult], child_start: tuple[float, float] | None) -> list[str]:
    out = [
        "## Start-up (seconds from launching `formation run`)",
        "",
        "| run | N | clock | first robot/world alive | all alive | all ready | first tick | ready to first tick |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        gap = (r.first_tick_s - r.all_ready_s) if r.first_tick_s is not None and r.all_ready_s is not None else None
        out.append(f"| {r.label} | {r.n_agents} | {r.clock} | {fmt(r.first_alive_s)} | {fmt(r.all_alive_s)} | "
                   f"{fmt(r.all_ready_s)} | {fmt(r.first_tick_s)} | {fmt(gap)} |")
    out.append("")
    out.append("- Real-time runs start 0.5 s after the start command by design (`t0 = now + 0.5`).")
    if child_start is not None:
        out.append("- One child's interpreter + imports alone (`python -m agents --help`, as `run` spawns a robot, "
                   f"best of 3): "
                   f"{child_start[0]:.2f} s wall, {child_start[1]:.2f} s CPU; N + 1 of them on "
                   f"{os.cpu_count()} cores need at least (N + 1) x {child_start[1]:.2f} / {os.cpu_count()} s.")
    out.append("")
    return out


def _bare_better(a: tuple[BareResult, dict[str, float]], b: tuple[BareResult, dict[str, float]], clock: str) -> bool:
    """Whether bare run ``a`` is a better bound than ``b``: it worked and, in lockstep, ran more steps/s; in real
    time, missed fewer periods (to 0.1 %), then spent less robot CPU per second."""
    (ra, ca), (rb, cb) = a, b
    if ra.ok != rb.ok:
        return ra.ok
    if clock == "sim":
        return ra.steps_per_s > rb.steps_per_s
    ma, mb = _bare_missed_pct(ra) or 0.0, _bare_missed_pct(rb) or 0.0
    if abs(ma - mb) >= 0.1:
        return ma < mb
    return (_robot_cpu_ms(ca) or math.inf) < (_robot_cpu_ms(cb) or math.inf)


def run_bare_case(res: RunResult, sc: scenario_mod.Scenario, clock: str, ns: str, timeout_s: float) -> None:
    """The bare pattern of ``res``'s case (same N, steps, clock, graph, links), run just before it with each
    inbox (``bare.py --inbox``); the better of the two is the bound, both are kept."""
    state = sc.schedule.state_at(0.0)
    neighbours = {i: sorted(state.senders(i)) for i in range(1, sc.n_agents + 1)}

    def measured(inbox: str, work: str, tag: str) -> tuple[BareResult, dict[str, float]]:
        return bare_measured(sc.n_agents, sc.n_steps, clock, neighbours, f"{ns}/{tag}", timeout_s, inbox=inbox,
                             work=work, dt=sc.dt, dim=sc.dim)

    best: tuple[BareResult, dict[str, float]] | None = None
    best_inbox = INBOXES[0]
    for inbox in INBOXES:
        got = res.bare_by_inbox[inbox] = measured(inbox, "none", inbox)
        if best is None or _bare_better(got, best, clock):
            best, best_inbox = got, inbox
    assert best is not None
    res.bare, res.bare_cpu_per_s = best
    res.bare_work = measured(best_inbox, "core", f"{best_inbox}-work")


def bare_measured(n: int, steps: int, clock: str, neighbours: dict[int, list[int]], ns: str, timeout_s: float, *,
                  inbox: str = "ring", work: str = "none", dt: float = DT_S, dim: int = 2,
                  links: str | None = None) -> tuple[BareResult, dict[str, float]]:
    """One bare run (``bare.py``) and its processes' CPU per second between its first and last tick (``/proc``,
    the same way as a runtime run's)."""
    procs = ProcCpu(ns)
    with procs:
        bare = run_bare(n, steps, clock, neighbours, dt=dt, links=links or LINKS, ns=ns, timeout_s=timeout_s,
                        dim=dim, inbox=inbox, work=work)
    return bare, procs.per_second(bare.ticks[0], bare.ticks[-1]) if len(bare.ticks) > 1 else {}


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or math.isnan(a) or math.isnan(b) or b == 0:
        return None
    return a / b


def _robot_cpu_ms(cpu: dict[str, float]) -> float | None:
    vals = [v for k, v in cpu.items() if k.startswith("robot")]
    return 1e3 * statistics.median(vals) if vals else None


def _all_cpu_ms_per_step(cpu: dict[str, float], steps_per_s: float) -> float | None:
    return 1e3 * sum(cpu.values()) / steps_per_s if cpu and steps_per_s > 0 else None


def _bare_latency_ms(b: BareResult) -> tuple[float | None, float | None]:
    lat = [r["latency_us"] for r in b.robots() if r.get("latency_us")]
    if not lat:
        return None, None
    return statistics.median(v["p50"] for v in lat) / 1e3, statistics.median(v["p99"] for v in lat) / 1e3


def _bare_missed_pct(b: BareResult) -> float | None:
    robots = b.robots()
    return 100.0 * sum(r["deadline_missed"] for r in robots) / (b.n_agents * b.steps) if robots else None


def _max_gap_ms(ticks: Sequence[int]) -> float | None:
    periods = _periods_ms(ticks)
    return max(periods) if periods else None


def bound_tables(lockstep: Sequence[RunResult], realtime: Sequence[RunResult]) -> list[str]:
    """The runtime beside the bare-Zenoh pattern of the same case, and their ratios (issue targets)."""
    out = [f"## Against the bare-Zenoh bound (`benchmarks/bare.py`, the same message pattern, links "
           f"`{LINKS}`, run just before each case)", "",
           "Lockstep, point robots:", "",
           "| case | N | steps | bare steps/s: callback / ring inbox | runtime steps/s | ratio to the better | "
           "bare + the work steps/s | runtime / (bare + the work) | "
           "CPU ms per step, all processes: bare | bare + the work | runtime | bare result |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in lockstep:
        b = r.bare
        if b is None:
            continue
        each = " / ".join(fmt(r.bare_by_inbox[i][0].steps_per_s, ',.0f') if i in r.bare_by_inbox else "-"
                          for i in INBOXES)
        w, wcpu = r.bare_work if r.bare_work is not None else (None, {})
        w_sps = w.steps_per_s if w is not None and w.ok else None
        out.append(f"| {r.label} | {r.n_agents} | {r.steps} | {each} | "
                   f"{fmt(r.steps_per_s, ',.0f')} | {fmt(_ratio(r.steps_per_s, b.steps_per_s))} | "
                   f"{fmt(w_sps, ',.0f')} | {fmt(_ratio(r.steps_per_s, w_sps))} | "
                   f"{fmt(_all_cpu_ms_per_step(r.bare_cpu_per_s, b.steps_per_s))} | "
                   f"{fmt(_all_cpu_ms_per_step(wcpu, w_sps) if w_sps else None)} | "
                   f"{fmt(_all_cpu_ms_per_step(r.cpu_per_s, r.steps_per_s))} | "
                   f"{'ok' if b.ok else cell('FAILED: ' + b.error)} |")
    out += ["", "\"Bare + the work\" is `bare.py --work core` with the better inbox: the same pattern decoding, "
            "stepping, encoding and recording what a step needs, without the runtime around it (the paper case's "
            "runtime also runs its fault detection, which that pattern does not).", ""]
    paper = next((r for r in lockstep if r.label == "paper" and r.bare is not None), None)
    if paper is not None:
        ratio = _ratio(paper.steps_per_s, paper.bare.steps_per_s)
        out.append(f"- Target: paper scenario >= {TARGET_BOUND_LOCKSTEP:g} x the bound: "
                   f"{_verdict(ratio is not None and ratio >= TARGET_BOUND_LOCKSTEP)} ({fmt(ratio)} x)")
        out.append("")
    out += [f"Real time at {1 / DT_S:g} Hz, point robots (CPU per second between the first and the last tick, "
            "from `/proc`; latency and misses as `status.json` counts them):", "",
            "The bare columns are its better inbox (fewer missed periods, then less robot CPU): "
            + ", ".join(f"N = {r.n_agents}: {next((i for i, v in r.bare_by_inbox.items() if v[0] is r.bare), '-')}"
                        for r in realtime if r.bare is not None) + ".", "",
            "| N | robot CPU ms/s (median): bare | bare + the work | runtime | ratio | runtime / (bare + the work) | "
            "world ms/s: bare / bare + the work / runtime | "
            "recorder / orchestrator ms/s | latency p50 ms: bare / runtime | p99 ms (median robot): bare | "
            "runtime | ratio | missed %: bare / runtime | longest tick gap ms: bare / runtime |",
            "|---:|---:|---:|---:|---:|---:|---|---|---|---:|---:|---:|---|---|"]
    for r in realtime:
        b = r.bare
        if b is None:
            continue
        bc, rc = _robot_cpu_ms(r.bare_cpu_per_s), _robot_cpu_ms(r.cpu_per_s)
        bp50, bp99 = _bare_latency_ms(b)
        p50, p99 = latencies_ms(r)
        rp50 = statistics.median(p50) if p50 else None
        rp99 = statistics.median(p99) if p99 else None
        wcpu = r.bare_work[1] if r.bare_work is not None and r.bare_work[0].ok else {}
        wc = _robot_cpu_ms(wcpu)
        world = f"{fmt(1e3 * r.bare_cpu_per_s.get('world', math.nan), '.1f')} / " \
                f"{fmt(1e3 * wcpu.get('world', math.nan), '.1f')} / " \
                f"{fmt(1e3 * r.cpu_per_s.get('world', math.nan), '.1f')}"
        rec = f"{fmt(1e3 * r.bare_cpu_per_s.get('recorder', math.nan), '.1f')} / " \
              f"{fmt(1e3 * r.cpu_per_s.get('orchestrator', math.nan), '.1f')}"
        out.append(f"| {r.n_agents} | {fmt(bc, '.1f')} | {fmt(wc, '.1f')} | {fmt(rc, '.1f')} | {fmt(_ratio(rc, bc))} | "
                   f"{fmt(_ratio(rc, wc))} | {world} | {rec} | "
                   f"{fmt(bp50)} / {fmt(rp50)} | {fmt(bp99)} | {fmt(rp99)} | {fmt(_ratio(rp99, bp99))} | "
                   f"{fmt(_bare_missed_pct(b))} / {fmt(missed_pct(r))} | "
                   f"{fmt(_max_gap_ms(b.ticks), '.0f')} / {fmt(_max_gap_ms(r.ticks), '.0f')} |")
    out.append("")
    for r in [*lockstep, *realtime]:
        if r.bare is not None and not r.bare.ok:
            out.append(f"- The bare pattern of {r.label} ({r.clock}) failed: {cell(r.bare.error)}")
    for r in realtime:
        if r.bare is None:
            continue
        ratio = _ratio(_robot_cpu_ms(r.cpu_per_s), _robot_cpu_ms(r.bare_cpu_per_s))
        missed = missed_pct(r)
        if missed is not None and missed >= 1.0 and ratio is not None and ratio <= TARGET_BOUND_ROBOT_CPU:
            # Robots that skip periods do less work per second: a low ratio then says nothing.
            out.append(f"- Target: N = {r.n_agents}, robot CPU <= {TARGET_BOUND_ROBOT_CPU:g} x bare: **not judged** "
                       f"({fmt(ratio)} x, but the robots skipped {fmt(missed)} % of their periods)")
            continue
        out.append(f"- Target: N = {r.n_agents}, robot CPU <= {TARGET_BOUND_ROBOT_CPU:g} x bare: "
                   f"{_verdict(ratio is not None and ratio <= TARGET_BOUND_ROBOT_CPU)} ({fmt(ratio)} x)")
    at = next((r for r in realtime if r.n_agents == TARGET_BOUND_N and r.bare is not None), None)
    if at is not None:
        missed, gap = missed_pct(at), _max_gap_ms(at.ticks)
        _, p99 = latencies_ms(at)
        ratio = _ratio(statistics.median(p99) if p99 else None, _bare_latency_ms(at.bare)[1])
        out.append(f"- Target: N = {TARGET_BOUND_N}: < 1 % missed deadlines "
                   f"{_verdict(missed is not None and missed < 1.0)} ({fmt(missed)} %); no tick gap over 2 dt "
                   f"{_verdict(gap is not None and gap <= 2e3 * DT_S)} ({fmt(gap, '.0f')} ms); p99 <= "
                   f"{TARGET_BOUND_P99:g} x bare {_verdict(ratio is not None and ratio <= TARGET_BOUND_P99)} "
                   f"({fmt(ratio)} x)")
        if len(at.ticks) < at.steps + 1:  # the tick gap is then over the ticks the recording holds
            out.append(f"- At N = {TARGET_BOUND_N} the recording holds {len(at.ticks)} of the {at.steps + 1} ticks "
                       "(the world fell behind, or the recorder's channel dropped the oldest)")
    out.append("")
    return out


def failures(rows: Sequence[RunResult]) -> list[str]:
    bad = [r for r in rows if not r.ok]
    if not bad:
        return []
    out = ["## Failures", ""]
    for r in bad:
        out += [f"### {r.label} ({r.clock}, N = {r.n_agents})", "", "```", *r.error.splitlines(), "```", ""]
    return out


def child_start_cost() -> tuple[float, float] | None:
    """Wall and CPU seconds of one child interpreter that only imports the robot's modules."""
    best: tuple[float, float] | None = None
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "agents", "--help"], cwd=REPO,  # as `run` spawns a robot
                              env=dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1")),
                              capture_output=True, timeout=60, check=False)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if done.returncode != 0:
            return None
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        if best is None or wall < best[0]:
            best = (wall, cpu)
    return best


# ----------------------------------------------------------------------------- scale
SCALE_S = 20.0  # each try: a ring at 20 Hz for this long
SCALE_START = 10
SCALE_CAP = 400
SCALE_RESOLUTION = 0.05  # the bisection stops when the bracket is narrower than this share of its low end
TARGET_SCALE_RATIO = 0.8


@dataclass
class ScaleTry:
    who: str  # "bare (ring inbox)", "runtime"
    n_agents: int
    holds: bool
    missed_pct: float | None
    max_gap_ms: float | None
    ticks: int
    steps: int
    note: str = ""


def _holds(ok: bool, missed: float | None, gap: float | None, ticks: int, steps: int) -> bool:
    """The scale criterion: it ran, < 1 % of the robots' periods missed, every tick recorded, no gap > 2 dt."""
    return (ok and missed is not None and missed < TARGET_RT_MISSED_PCT and ticks == steps + 1
            and gap is not None and gap <= 2e3 * DT_S)


def bare_scale_try(n: int, tag: str, work: str = "none", seconds: float = SCALE_S,
                   inboxes: Sequence[str] = ("ring", "callback")) -> ScaleTry:
    """The bare pattern of a ring of n at 20 Hz, neighbour links: with the ring inbox, then (if that one does not
    hold) with the callback inbox. It holds if either does (the bound is the best bare pattern). ``work``:
    ``bare.py --work`` (``"core"``: the pattern doing a step's work, without the runtime); ``seconds``: the
    try's length; ``inboxes``: the inboxes to try, in order."""
    steps = int(round(seconds / DT_S))
    last: ScaleTry | None = None
    before = ""
    for inbox in inboxes:
        b = run_bare(n, steps, "real", ring_neighbours(n), dt=DT_S, links="neighbours", ns=f"{tag}/{n}/{inbox}",
                     timeout_s=realtime_timeout(n, seconds), inbox=inbox, work=work)
        missed, gap = _bare_missed_pct(b), _max_gap_ms(b.ticks)
        note = "; ".join(x for x in (before, "" if b.ok else b.error[:80]) if x)
        who = f"bare{'' if work == 'none' else ' + the work' if work == 'core' else f' --work {work}'} ({inbox} inbox)"
        last = ScaleTry(who, n, _holds(b.ok, missed, gap, len(b.ticks), steps), missed, gap,
                        len(b.ticks), steps, note)
        if last.holds:
            break
        before = f"ring inbox: missed {fmt(missed)} %, longest gap {fmt(gap, '.0f')} ms, {len(b.ticks)} ticks"
    assert last is not None
    return last


def runtime_scale_try(n: int, tmp: Path, tag: str, seconds: float = SCALE_S) -> ScaleTry:
    """``formation run --clock real --robot point --links neighbours`` on a ring of n at 20 Hz."""
    path = tmp / f"scale_ring{n}.toml"
    path.write_text(runtime_ring_text(n, seconds))
    sc = scenario_mod.load(path)
    r = run_once(f"ring {n}", str(path), sc, "real", tmp / f"scale_run_{n}", realtime_timeout(n, seconds),
                 f"{tag}/{n}", watch=False, extra=["--no-export"], links="neighbours", reference=False)
    shutil.rmtree(tmp / f"scale_run_{n}", ignore_errors=True)
    missed, gap = missed_pct(r), _max_gap_ms(r.ticks)
    return ScaleTry("runtime", n, _holds(r.ok, missed, gap, len(r.ticks), r.steps), missed, gap, len(r.ticks),
                    r.steps, r.brief[:80])


def realtime_timeout(n: int, seconds: float = SCALE_S) -> float:
    return 120.0 + 1.0 * n + 1.5 * seconds  # start-up (~0.5 s of CPU a child on 2 cores) + the run


class Bisection:
    """The search of :func:`bisect_nmax` one try at a time, so that several patterns' searches can interleave:
    :meth:`next_n` is the next size to try (None once done), :meth:`record` its outcome. Doubling from ``start``
    (at most ``cap``), then bisecting until the bracket is at most ``resolution`` of its low end (and 1)."""

    def __init__(self, start: int = SCALE_START, cap: int = SCALE_CAP, resolution: float = SCALE_RESOLUTION) -> None:
        self.start, self.cap, self.resolution = start, cap, resolution
        self.lo: int | None = None  # the largest size that held
        self.hi: int | None = None  # the smallest size that did not
        self.started = False
        self.done = False
        self.stopped = ""  # why it stopped before its resolution (the budget), if it did

    def next_n(self) -> int | None:
        if self.done:
            return None
        if not self.started:
            return self.start
        assert self.lo is not None  # a failed start is done
        if self.hi is None:
            nxt = min(self.cap, 2 * self.lo)
            if nxt != self.lo:
                return nxt
        elif self.hi - self.lo > max(1, int(self.lo * self.resolution)):
            return (self.lo + self.hi) // 2
        self.done = True
        return None

    def record(self, n: int, holds: bool) -> None:
        if not self.started:
            self.started = True
            if not holds:
                self.hi, self.done = n, True
                return
        if holds:
            self.lo = n
        else:
            self.hi = n

    def stop(self, why: str) -> None:
        self.done, self.stopped = True, why

    @property
    def n_max(self) -> int | None:
        return self.lo

    def precision(self) -> str:
        """What the result says: the bracket it ended with."""
        if not self.started:
            return "not measured" + (f" ({self.stopped})" if self.stopped else "")
        early = f"; stopped early: {self.stopped}" if self.stopped else ""
        if self.lo is None:
            return f"< {self.start} (the first size, {self.start}, did not hold)"
        if self.hi is None:
            return f">= {self.lo} (held at every size tried, up to {self.lo}){early}"
        return f"{self.lo} <= N_max < {self.hi} (to {100.0 * (self.hi - self.lo) / self.lo:.0f} %){early}"


def bisect_nmax(trial: Callable[[int], ScaleTry], start: int = SCALE_START,
                cap: int = SCALE_CAP) -> tuple[int | None, list[ScaleTry]]:
    """The largest N that holds, by doubling from ``start`` and bisecting to ``SCALE_RESOLUTION``; every try.
    None when ``start`` itself does not hold. Assumes that holding is monotone in N."""
    tried: list[ScaleTry] = []
    search = Bisection(start, cap, SCALE_RESOLUTION)
    while (n := search.next_n()) is not None:
        got = trial(n)
        tried.append(got)
        print(f"<!-- scale: {got.who} N = {n}: {'holds' if got.holds else 'does not hold'} (missed "
              f"{fmt(got.missed_pct)} %, longest tick gap {fmt(got.max_gap_ms, '.0f')} ms) -->", file=sys.stderr,
              flush=True)
        search.record(n, got.holds)
    return search.n_max, tried


def scale_tables(bare: tuple[int | None, list[ScaleTry]], runtime: tuple[int | None, list[ScaleTry]],
                 work: tuple[int | None, list[ScaleTry]] = (None, [])) -> list[str]:
    out = [f"## Scale: the largest ring that holds {1 / DT_S:g} Hz for {SCALE_S:g} s (point robots, links "
           "`neighbours`)", "",
           f"Holds: < {TARGET_RT_MISSED_PCT:g} % of the robots' periods missed, every tick recorded and no tick gap "
           f"over 2 dt. The bare pattern holds if either inbox does (ring tried first).", "",
           "| pattern | N | missed % | longest tick gap ms | ticks recorded | holds |",
           "|---|---:|---:|---:|---:|---|"]
    for t in [*bare[1], *work[1], *runtime[1]]:
        note = f" ({cell(t.note)})" if t.note else ""
        out.append(f"| {t.who} | {t.n_agents} | {fmt(t.missed_pct)} | {fmt(t.max_gap_ms, '.0f')} | "
                   f"{t.ticks} of {t.steps + 1} | {'yes' if t.holds else 'no'}{note} |")
    nb, nr = bare[0], runtime[0]
    ratio = _ratio(float(nr) if nr is not None else None, float(nb) if nb is not None else None)

    def said(side: tuple[int | None, list[ScaleTry]]) -> str:
        if not side[1]:
            return "not measured"
        return str(side[0]) if side[0] is not None else f"< {SCALE_START}"

    out += ["", f"- N_max: bare {said(bare)}, bare + the work {said(work)}, runtime {said(runtime)} (each to within "
            f"{100 * SCALE_RESOLUTION:g} %)",
            f"- Target: runtime N_max >= {TARGET_SCALE_RATIO:g} x bare N_max: "
            f"{_verdict(ratio is not None and ratio >= TARGET_SCALE_RATIO)} ({fmt(ratio)} x)"]
    nw = work[0]
    if work[1]:
        to_work = _ratio(float(nr) if nr is not None else None, float(nw) if nw is not None else None)
        of_bare = _ratio(float(nw) if nw is not None else None, float(nb) if nb is not None else None)
        out.append(f"- Bare + the work (`bare.py --work core`) against bare: {fmt(of_bare)} x; the runtime against "
                   f"bare + the work: {fmt(to_work)} x")
    out.append("")
    return out


def scale_main(sides: Sequence[str] = ("bare", "bare-work", "runtime")) -> int:
    lines = ["# zenoh-formation runtime benchmarks: scale", "", *machine_header()]
    print("\n".join(lines), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    tag = f"bench-scale-{os.getpid()}"
    none: tuple[int | None, list[ScaleTry]] = (None, [])
    try:
        bare = bisect_nmax(lambda n: bare_scale_try(n, f"{tag}/bare")) if "bare" in sides else none
        work = (bisect_nmax(lambda n: bare_scale_try(n, f"{tag}/work", work="core")) if "bare-work" in sides
                else none)
        runtime = bisect_nmax(lambda n: runtime_scale_try(n, tmp, f"{tag}/rt")) if "runtime" in sides else none
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg())
    print("\n".join([*scale_tables(bare, runtime, work), f"Load average (1/5/15 min) at the end: {load}.", ""]),
          flush=True)
    return 0


# ----------------------------------------------------------------------------- main
# ----------------------------------------------------------------------------- A/B: periods and start-up
AB_S = 10.0  # each real-time try of the A/B: a ring at 20 Hz for this long (start-up is timed on the same run)


@dataclass
class AbTry:
    side: str  # "this" or "other"
    n_agents: int
    load: float  # the 1-min load average when the try started
    ok: bool
    all_ready_s: float | None
    first_alive_s: float | None
    missed_pct: float | None
    max_gap_ms: float | None
    flagged: bool | None  # summary.json's overloaded entry is set
    brief: str = ""


def ab_try(side: str, repo: Path, spec: str, sc: scenario_mod.Scenario, out: Path, tag: str,
           paper: bool = False) -> AbTry:
    load = os.getloadavg()[0]
    label = "paper" if paper else f"ring {sc.n_agents}"
    extra = () if paper else ("--links", "neighbours")
    res = run_once(label, spec, sc, "real", out, run_timeout(sc, "real") + 2.0 * sc.n_agents, tag, extra=extra,
                   repo=repo)
    try:
        flagged: bool | None = json.loads((out / "summary.json").read_text()).get("overloaded") is not None
    except (OSError, ValueError):
        flagged = None
    shutil.rmtree(out, ignore_errors=True)
    return AbTry(side, sc.n_agents, load, res.ok, res.all_ready_s, res.first_alive_s, missed_pct(res),
                 _max_gap_ms(res.ticks), flagged, res.brief)


def ab_main(other: Path, sizes: Sequence[int], tries: int, duration_s: float, paper: bool) -> int:
    """This checkout against ``other`` (e.g. a worktree of main), real time: each N (and the paper scenario with
    ``paper``) ``tries`` times per side, the sides interleaved and their order swapped every round; every try
    is printed with the load average it started at, then the medians."""
    print("\n".join(["# zenoh-formation runtime A/B (real time)", "", *machine_header()]), flush=True)
    print(f"this: {REPO}; other: {other}; {tries} tries per side and case, {duration_s:g} s rings at 20 Hz, "
          "links neighbours; the paper scenario with its own links", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ab_rt_"))
    cases: list[tuple[str, str, scenario_mod.Scenario, bool]] = []
    for n in sizes:
        path = tmp / f"ring{n}.toml"
        path.write_text(runtime_ring_text(n, duration_s))
        cases.append((f"ring {n}", str(path), scenario_mod.load(path), False))
    if paper:
        cases.append(("paper", "paper", scenario_mod.load("paper"), True))
    rows: list[AbTry] = []
    header = ("| case | side | try | load (1 min) | all ready s | first alive s | missed % | longest tick gap ms "
              "| flagged | note |")
    print(header + "\n|---|---|---:|---:|---:|---:|---:|---:|---|---|", flush=True)
    for label, spec, sc, is_paper in cases:
        for t in range(tries):
            order = [("this", REPO), ("other", other)]
            for side, repo in order if t % 2 == 0 else order[::-1]:
                r = ab_try(side, repo, spec, sc, tmp / f"{label.replace(' ', '')}_{side}_{t}",
                           f"bench-ab-{os.getpid()}/{len(rows)}", paper=is_paper)
                rows.append(r)
                print(f"| {label} | {side} | {t + 1} | {r.load:.2f} | {fmt(r.all_ready_s)} | {fmt(r.first_alive_s)} "
                      f"| {fmt(r.missed_pct)} | {fmt(r.max_gap_ms, '.0f')} | "
                      f"{'-' if r.flagged is None else 'yes' if r.flagged else 'no'} | {cell(r.brief[:80])} |",
                      flush=True)
    print("\n| case | side | runs ok | all ready s, median (min-max) | missed %, median (min-max) | flagged | "
          "load averages |\n|---|---|---:|---|---|---:|---|")
    for label, _spec, sc, is_paper in cases:
        for side in ("this", "other"):
            mine = [r for r in rows if r.side == side and r.n_agents == sc.n_agents
                    and (label == "paper") == is_paper]
            print(f"| {label} | {side} | {sum(r.ok for r in mine)} of {len(mine)} | "
                  f"{spread([r.all_ready_s for r in mine], '.2f')} | {spread([r.missed_pct for r in mine], '.2f')} | "
                  f"{sum(bool(r.flagged) for r in mine)} of {len(mine)} | "
                  f"{', '.join(f'{r.load:.1f}' for r in mine)} |")
    print(f"\nLoad average (1/5/15 min) at the end: {' / '.join(f'{v:.2f}' for v in os.getloadavg())}.", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


STARTUP_SIZES = (5, 20, 50, 100)
STARTUP_S = 2.0  # each start-up try runs a real-time ring this long once it started


def startup_main(sizes: Sequence[int], tries: int, links: str) -> int:
    """Start-up with ``formation run --links LINKS`` (``auto``: the default flags), real time: rings of each size
    ``tries`` times, the sizes interleaved round by round; every try printed (the links it took from
    ``run.json``, launch to the first process, to every one alive, to every one ready), then the medians."""
    print("\n".join(["# zenoh-formation start-up (real time)", "", *machine_header()]), flush=True)
    print(f"formation run --links {links}, rings of {STARTUP_S:g} s at 20 Hz, point robots; {tries} tries a size, "
          "the sizes interleaved; seconds from launching `formation run`", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_startup_"))
    specs = {}
    for n in sizes:
        path = tmp / f"ring{n}.toml"
        path.write_text(runtime_ring_text(n, STARTUP_S))
        specs[n] = (str(path), scenario_mod.load(path))
    rows: list[tuple[int, str, float, RunResult]] = []
    print("\n| N | try | links | load (1 min) | started | first alive | all alive | all ready | note |\n"
          "|---:|---:|---|---:|---|---:|---:|---:|---|", flush=True)
    for t in range(tries):
        for n in sizes:
            spec, sc = specs[n]
            out = tmp / f"ring{n}_{t}"
            load = os.getloadavg()[0]
            r = run_once(f"ring {n}", spec, sc, "real", out, realtime_timeout(n, STARTUP_S),
                         f"bench-startup-{os.getpid()}/{n}/{t}", extra=["--no-export"], links=links, reference=False)
            try:
                took = str(json.loads((out / "run.json").read_text()).get("links", "?"))
            except (OSError, ValueError):
                took = "?"
            rows.append((n, took, load, r))
            print(f"| {n} | {t + 1} | {took} | {load:.1f} | {'yes' if r.ok else 'no'} | {fmt(r.first_alive_s)} | "
                  f"{fmt(r.all_alive_s)} | {fmt(r.all_ready_s)} | {cell(r.brief[:160])} |", flush=True)
            shutil.rmtree(out, ignore_errors=True)
    print("\n| N | links | started | launch to all alive s, median (min-max) | launch to all ready s | "
          "first alive s | load averages |\n|---:|---|---|---|---|---|---|")
    for n in sizes:
        mine = [(took, load, r) for m, took, load, r in rows if m == n]
        ok = [r for _, _, r in mine if r.ok]
        print(f"| {n} | {', '.join(sorted({took for took, _, _ in mine}))} | {len(ok)} of {len(mine)} | "
              f"{spread([r.all_alive_s for r in ok], '.2f')} | {spread([r.all_ready_s for r in ok], '.2f')} | "
              f"{spread([r.first_alive_s for r in ok], '.2f')} | {', '.join(f'{load:.1f}' for _, load, _ in mine)} |")
    print(f"\nLoad average (1/5/15 min) at the end: {' / '.join(f'{v:.2f}' for v in os.getloadavg())}.", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


def run_timeout(sc: scenario_mod.Scenario, clock: str) -> float:
    # lockstep: start-up + K steps at no less than 10 steps/s; real time: start-up + duration
    return 120.0 + (sc.n_steps / 10.0 if clock == "sim" else sc.duration * 1.5)


# `formation run --links`: "mesh" (gossip, every pair linked) or "neighbours".
LINKS = "mesh"


def main(quick: bool = False, sizes: Sequence[int] | None = None, keep: bool = False,
         only: str | None = None, bound: bool = True) -> int:
    lockstep_sizes = tuple(sizes) if sizes else ((5,) if quick else FULL_LOCKSTEP_SIZES)
    realtime_sizes = tuple(sizes) if sizes else ((5,) if quick else FULL_REALTIME_SIZES)
    steps = QUICK_LOCKSTEP_STEPS if quick else LOCKSTEP_STEPS
    rt_s = QUICK_REALTIME_S if quick else REALTIME_S

    lines = ["# zenoh-formation runtime benchmarks" + (" (--quick)" if quick else ""), "", *machine_header()]
    print("\n".join(lines), flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="bench_runtime_"))
    tag = f"bench-rt-{os.getpid()}"
    lockstep: list[RunResult] = []
    realtime: list[RunResult] = []
    cases: list[tuple[str, str, str, float]] = []  # label, clock, scenario spec, timeout
    specs: dict[str, scenario_mod.Scenario] = {}
    if only == "real":
        lockstep_sizes = ()
    if only == "sim":
        realtime_sizes = ()
    for n in lockstep_sizes:
        path = tmp / f"ring{n}_sim.toml"
        path.write_text(runtime_ring_text(n, (steps if quick or n <= 20 else LOCKSTEP_STEPS_LARGE) * DT_S))
        specs[str(path)] = scenario_mod.load(path)
        cases.append((f"ring {n}", "sim", str(path), run_timeout(specs[str(path)], "sim")))
    # The paper scenario (N = 5, 1200 steps) carries the lockstep target: run in every mode.
    if only != "real":
        paper = scenario_mod.load("paper")
        specs["paper"] = replace(paper, world=replace(paper.world, robot="point"))
        cases.append(("paper", "sim", "paper", run_timeout(specs["paper"], "sim")))
    for n in realtime_sizes:
        path = tmp / f"ring{n}_real.toml"
        path.write_text(runtime_ring_text(n, rt_s))
        specs[str(path)] = scenario_mod.load(path)
        cases.append((f"ring {n}", "real", str(path), run_timeout(specs[str(path)], "real")))

    for k, (label, clock, spec, timeout) in enumerate(cases):
        sc = specs[spec]
        print(f"<!-- {label}, {clock} clock, N = {sc.n_agents}, {sc.n_steps} steps, "
              f"load {os.getloadavg()[0]:.2f} -->", file=sys.stderr, flush=True)
        holder = RunResult(label, sc.n_agents, clock, sc.n_steps)
        if bound:
            run_bare_case(holder, sc, clock, f"{tag}/{k}/bare", timeout)
        res = run_once(label, spec, sc, clock, tmp / f"run{k}_{clock}_{sc.n_agents}", timeout, f"{tag}/{k}")
        res.bare, res.bare_cpu_per_s, res.bare_by_inbox = holder.bare, holder.bare_cpu_per_s, holder.bare_by_inbox
        res.bare_work = holder.bare_work
        (lockstep if clock == "sim" else realtime).append(res)

    child = child_start_cost()
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg())
    out = [*(bound_tables(lockstep, realtime) if bound else []),
           *lockstep_table(lockstep), *realtime_table(realtime), *resource_table(lockstep + realtime),
           *startup_table(lockstep + realtime, child), *failures(lockstep + realtime),
           f"Load average (1/5/15 min) at the end: {load}.", ""]
    print("\n".join(out), flush=True)
    if keep:
        print(f"Run directories kept in {tmp}", flush=True)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


# ----------------------------------------------------------------------------- --targets: issue 30 in one invocation
# Pure part first (the table and the verdicts: tests/test_bench_targets.py), then the driver.
LOAD_QUIET_PER_CORE = 2.5  # a run counts for target 1 when its 1-min load average stayed below this x the cores
TARGET_PAPER_MISSED_PCT = 0.1
TARGET_RING10_MISSED_PCT = 0.5
TARGET_RUNTIME_OF_WORK = 0.8  # lockstep and N_max: the runtime >= this x bare + the work
TARGET_WORK_OF_BARE = 0.8  # lockstep and N_max: bare + the work >= this x bare
TARGET_CPU_RATIO = 1.2  # robot CPU a period at 20 Hz: runtime <= this x bare + the work, the work <= this x bare
TARGET_STARTUP_N = 100


@dataclass
class Target:
    """One row of the targets table: a figure (the median of its tries) against a bound.

    ``kind``: ``"ratio"``, the figure over another pattern's (``against``, also a median) must be ``op`` ``limit``;
    ``"abs"``, the figure itself must be ``op`` ``limit``; ``"info"``, no bound (printed, never judged).
    """

    section: str
    name: str
    unit: str
    values: list[float]  # the tries' figures
    kind: str = "abs"
    op: str = "<"
    limit: float = math.nan
    against: list[float] = field(default_factory=list)
    against_name: str = ""
    note: str = ""

    @property
    def measured(self) -> float | None:
        vals = [v for v in self.values if v is not None and not math.isnan(v)]
        return statistics.median(vals) if vals else None

    @property
    def reference(self) -> float | None:
        vals = [v for v in self.against if v is not None and not math.isnan(v)]
        return statistics.median(vals) if vals else None

    @property
    def ratio(self) -> float | None:
        return _ratio(self.measured, self.reference) if self.kind == "ratio" else None

    def met(self) -> bool | None:
        """Whether the bound holds; None when it cannot be judged (not measured, or no bound)."""
        if self.kind == "info":
            return None
        got = self.ratio if self.kind == "ratio" else self.measured
        if self.kind == "ratio" and self.measured is not None and self.reference == 0:
            got = 1.0 if self.measured == 0 else math.inf  # 0 / 0: as good as the reference
        if got is None:
            return None
        return {"<": got < self.limit, "<=": got <= self.limit, ">=": got >= self.limit, ">": got > self.limit,
                "==": got == self.limit}[self.op]

    def bound_text(self) -> str:
        if self.kind == "info":
            return "-"
        if self.kind == "abs":
            return f"{self.op} {self.limit:g} {self.unit}".strip()
        ref = self.reference
        at = f" = {fmt(self.limit * ref, '.3g')} {self.unit}".rstrip() if ref is not None else ""
        return f"{self.op} {self.limit:g} x {self.against_name} ({fmt(ref, '.3g')}){at}"


def targets_table(rows: Sequence[Target]) -> list[str]:
    """The Markdown table: target | measured (median of tries) | bound | ratio | met?"""
    out = ["| § | target | measured (median of tries) | tries | bound | ratio | met? |",
           "|---|---|---:|---:|---|---:|---|"]
    for t in rows:
        met = t.met()
        verdict = "-" if met is None and t.kind == "info" else "not measured" if met is None else _verdict(met)
        n = len([v for v in t.values if v is not None and not math.isnan(v)])
        note = f" ({cell(t.note)})" if t.note else ""
        out.append(f"| {t.section} | {cell(t.name)}{note} | {fmt(t.measured, '.3g')} {t.unit} | {n} | "
                   f"{cell(t.bound_text())} | {fmt(t.ratio)} | {verdict} |")
    return out


def quiet_runs(loads: Sequence[float | None], cores: int) -> list[bool]:
    """Which runs count for target 1: their highest 1-min load average during the run below 2.5 x the cores."""
    return [v is not None and v < LOAD_QUIET_PER_CORE * cores for v in loads]


def counted_missed(missed: Sequence[float | None], flagged: Sequence[bool | None],
                   loads: Sequence[float | None], cores: int) -> tuple[list[float], int, int]:
    """The missed shares of the runs that count, how many of those were flagged, and how many count."""
    quiet = quiet_runs(loads, cores)
    kept = [m for m, q in zip(missed, quiet, strict=True) if q and m is not None]
    flags = sum(bool(f) for f, q, m in zip(flagged, quiet, missed, strict=True) if q and m is not None)
    return kept, flags, len(kept)


def half_of(n: int | None, low: int = 3) -> int | None:
    return None if n is None else max(low, n // 2)


# ----------------------------------------------------------------------------- --targets: the plan and its budget
@dataclass
class TargetPlan:
    """What ``--targets`` measures; :func:`target_plan` gives the full and the ``--quick`` ones."""

    tries: int = 3
    paper_runs: int = 10
    paper_s: float | None = None  # None: the built-in paper scenario as it is (60 s); else a copy this long
    ring10_s: float = 20.0
    lockstep: tuple[tuple[int, int], ...] = ((5, 1000), (20, 300))  # (N, steps)
    paper_lockstep_s: float | None = None  # None: the built-in paper scenario (1200 steps)
    cpu_s: float = 10.0
    cpu_sizes: tuple[int, ...] = (5, 20)  # and the runtime's N_max / 2
    scale_s: float = 10.0
    scale_start: int = 20
    scale_cap: int = 160
    scale_resolution: float = 0.125
    past_factor: float = 1.5
    startup_sizes: tuple[int, ...] = (100, 50, 20, 5)
    startup_s: float = 2.0
    fast: bool = True  # bare.py --work fast beside bare + the work (the prototype's layout)
    scale_fast: bool = False  # and its N_max search (off: some 3 minutes the budget gives to the rounds instead)


def target_plan(quick: bool, tries: int, paper_runs: int) -> TargetPlan:
    if not quick:
        return TargetPlan(tries=tries, paper_runs=paper_runs)
    return TargetPlan(tries=1, paper_runs=1, paper_s=4.0, ring10_s=3.0, lockstep=((5, 100),), paper_lockstep_s=5.0,
                      cpu_s=3.0, cpu_sizes=(), scale_s=3.0, scale_start=4, scale_cap=4, scale_resolution=1.0,
                      startup_sizes=(6,), startup_s=1.0)


class Budget:
    """The invocation's wall-time budget: estimates a try's time a priori, corrects the estimate by what the
    tries of the same kind took (measured / estimated, the median), and says what would overrun."""

    def __init__(self, minutes: float) -> None:
        self.start = time.monotonic()
        self.total_s = 60.0 * minutes
        self.factor: dict[str, list[float]] = {}
        self.dropped: list[str] = []
        self.notes: list[str] = []  # what the plan left out for another reason than the budget

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def left(self, share: float = 1.0) -> float:
        """Seconds left until ``share`` of the budget has passed."""
        return share * self.total_s - self.elapsed()

    @staticmethod
    def prior(kind: str, n: int, length: float) -> float:
        """A priori seconds of one try (2-core VM): start-up grows with N; ``length`` is seconds (real time) or
        steps (lockstep)."""
        if kind == "paper":
            return 5.0 + length + 5.0  # start-up, the run, figures, export and the merge of the records
        if kind == "runtime-real":
            return 4.0 + 0.22 * n + length + 3.0
        if kind == "runtime-sim":
            return 4.0 + 0.22 * n + length / (2000.0 / n) + 3.0
        if kind == "bare-real":
            return 1.5 + 0.18 * n + length + 1.0
        return 1.5 + 0.18 * n + length / (5000.0 / n) + 1.0  # bare-sim

    def estimate(self, kind: str, n: int, length: float) -> float:
        got = self.factor.get(kind)
        return self.prior(kind, n, length) * (statistics.median(got) if got else 1.0)

    def note(self, kind: str, n: int, length: float, took_s: float) -> None:
        self.factor.setdefault(kind, []).append(took_s / self.prior(kind, n, length))

    def drop(self, what: str) -> None:
        self.dropped.append(what)
        print(f"<!-- budget: dropped {what} ({self.elapsed() / 60:.1f} of {self.total_s / 60:.0f} min gone) -->",
              flush=True)


class LoadSampler(_Sampler):
    """The machine's 1-min load average and CPU steal counters (``/proc/stat``), every second."""

    def __init__(self, interval_s: float = 1.0) -> None:
        super().__init__(interval_s, "load-sampler")

    def _read(self) -> tuple[float, tuple[int, int] | None]:
        return os.getloadavg()[0], machine_steal()

    def summary(self) -> tuple[float | None, float | None]:
        """The highest 1-min load average seen, and the steal share over the whole sampling [%]."""
        if not self.samples:
            return None, None
        load = max(s[1][0] for s in self.samples)
        share = steal_share(self.samples[0][1][1], self.samples[-1][1][1])
        return load, None if share is None else 100.0 * share


@dataclass
class TargetTry:
    """One try of ``--targets``, as printed when it finishes."""

    part: str  # "paper", "ring10", "scale", "lockstep", "cpu", "past", "startup"
    case: str
    pattern: str  # "bare", "bare + work", "bare + work + fdi", "fast", "runtime"
    n: int
    round: int
    ok: bool
    wall_s: float
    load_start: float
    load_max: float | None
    steal_pct: float | None
    steps_s: float | None = None
    missed_pct: float | None = None
    max_gap_ms: float | None = None
    robot_ms: float | None = None  # robot CPU a period at 20 Hz (mean over the robots), or a step in lockstep
    flagged: bool | None = None
    all_ready_s: float | None = None
    first_alive_s: float | None = None
    holds: bool | None = None
    note: str = ""


TRY_HEADER = ("| # | part | case | pattern | N | round | ok | steps/s | missed % | longest tick gap ms | "
              "robot CPU ms a period | flagged | all ready s | load 1 min: start / max | steal % | wall s | note |")


def try_line(k: int, t: TargetTry) -> str:
    flag = "-" if t.flagged is None else "yes" if t.flagged else "no"
    holds = "" if t.holds is None else (" holds" if t.holds else " does not hold")
    return (f"| {k} | {t.part} | {t.case} | {t.pattern} | {t.n} | {t.round} | {'ok' if t.ok else 'FAILED'}{holds} | "
            f"{fmt(t.steps_s, ',.0f')} | {fmt(t.missed_pct)} | {fmt(t.max_gap_ms, '.0f')} | {fmt(t.robot_ms, '.3f')} | "
            f"{flag} | {fmt(t.all_ready_s)} | {t.load_start:.2f} / {fmt(t.load_max)} | {fmt(t.steal_pct, '.1f')} | "
            f"{t.wall_s:.0f} | {cell(t.note[:100])} |")


def _mean_robot_ms(cpu: dict[str, float], per_s: float) -> float | None:
    """A robot's CPU per period (per step) [ms], the mean over the robots (``/proc`` counts 10 ms ticks: over a
    short run one robot's figure moves in coarse steps, the mean less)."""
    vals = [v for k, v in cpu.items() if k.startswith("robot")]
    return 1e3 * statistics.fmean(vals) / per_s if vals and per_s > 0 else None


def _paper_text(duration_s: float) -> str:
    """The built-in paper scenario, ``duration_s`` long (``--quick``)."""
    text = (REPO / "experiment" / "scenarios" / "paper.toml").read_text()
    if "duration = 60.0\n" not in text:
        raise RuntimeError("experiment/scenarios/paper.toml no longer says `duration = 60.0`: update _paper_text")
    return text.replace("duration = 60.0\n", f"duration = {duration_s}\n")


class TargetRunner:
    """Runs the tries of ``--targets``, prints each as it finishes, keeps them."""

    def __init__(self, plan: TargetPlan, budget: Budget, tmp: Path) -> None:
        self.plan, self.budget, self.tmp = plan, budget, tmp
        self.tries: list[TargetTry] = []
        self.tag = f"bench-targets-{os.getpid()}"
        self._specs: dict[tuple[int, float], tuple[str, scenario_mod.Scenario]] = {}

    def ring(self, n: int, seconds: float) -> tuple[str, scenario_mod.Scenario]:
        key = (n, seconds)
        if key not in self._specs:
            path = self.tmp / f"ring{n}_{seconds:g}s.toml"
            path.write_text(runtime_ring_text(n, seconds))
            self._specs[key] = (str(path), scenario_mod.load(path))
        return self._specs[key]

    def paper(self, seconds: float | None, point: bool) -> tuple[str, scenario_mod.Scenario]:
        if seconds is None:
            spec = "paper"
        else:
            path = self.tmp / f"paper_{seconds:g}s.toml"
            path.write_text(_paper_text(seconds))
            spec = str(path)
        sc = scenario_mod.load(spec)
        return spec, replace(sc, world=replace(sc.world, robot="point")) if point else sc

    def _go(self, t_kind: str, n: int, length: float, fn: Callable[[], TargetTry],
            who: tuple[str, str, str, int]) -> TargetTry:
        """Run one try (``who``: its part, case, pattern and round, for a try that raised), time it, print it."""
        load0 = os.getloadavg()[0]
        start = time.monotonic()
        with LoadSampler() as ls:
            try:
                got = fn()
            except Exception as exc:  # noqa: BLE001 - one broken try must not lose the invocation's table
                part, case, pattern, rnd = who
                got = TargetTry(part, case, pattern, n, rnd, False, 0.0, 0.0, None, None,
                                note=f"{type(exc).__name__}: {exc}")
        got.wall_s = time.monotonic() - start
        got.load_start = load0
        got.load_max, got.steal_pct = ls.summary()
        self.budget.note(t_kind, n, length, got.wall_s)
        self.tries.append(got)
        print(try_line(len(self.tries), got), flush=True)
        return got

    # -- the runtime
    def runtime_real(self, part: str, case: str, n: int, seconds: float, rnd: int, *, watch: bool = False,
                     default_links: bool = False) -> TargetTry:
        spec, sc = self.ring(n, seconds)
        k = len(self.tries)
        out = self.tmp / f"t{k}"

        def go() -> TargetTry:
            r = run_once(case, spec, sc, "real", out, realtime_timeout(n, seconds), f"{self.tag}/{k}", watch=watch,
                         extra=["--no-export"], links="auto" if default_links else "neighbours", reference=False)
            flagged = _flagged(out, r)
            shutil.rmtree(out, ignore_errors=True)
            return TargetTry(part, case, "runtime", n, rnd, r.ok, 0.0, 0.0, None, None,
                             missed_pct=missed_pct(r), max_gap_ms=_max_gap_ms(r.ticks),
                             robot_ms=_mean_robot_ms(r.cpu_per_s, 1.0 / DT_S), flagged=flagged,
                             all_ready_s=r.all_ready_s, first_alive_s=r.first_alive_s, note=r.brief,
                             holds=_holds(r.ok, missed_pct(r), _max_gap_ms(r.ticks), len(r.ticks), r.steps))
        return self._go("runtime-real", n, seconds, go, (part, case, "runtime", rnd))

    def paper_default(self, rnd: int) -> TargetTry:
        spec, sc = self.paper(self.plan.paper_s, point=False)
        k = len(self.tries)
        out = self.tmp / f"t{k}"

        def go() -> TargetTry:
            r = run_once("paper", spec, sc, "real", out, run_timeout(sc, "real") + 60.0, f"{self.tag}/{k}",
                         watch=False, defaults=True, reference=False)
            flagged, why = _overload(out, r)
            shutil.rmtree(out, ignore_errors=True)
            return TargetTry("paper", "formation run (defaults)", "runtime", sc.n_agents, rnd, r.ok, 0.0, 0.0, None,
                             None, missed_pct=missed_pct(r), max_gap_ms=_max_gap_ms(r.ticks), flagged=flagged,
                             robot_ms=_mean_robot_ms(r.cpu_per_s, 1.0 / DT_S), note=r.brief or why)
        return self._go("paper", sc.n_agents, sc.duration, go, ("paper", "formation run (defaults)", "runtime", rnd))

    def runtime_sim(self, case: str, spec: str, sc: scenario_mod.Scenario, rnd: int) -> TargetTry:
        k = len(self.tries)
        out = self.tmp / f"t{k}"

        def go() -> TargetTry:
            r = run_once(case, spec, sc, "sim", out, run_timeout(sc, "sim"), f"{self.tag}/{k}", watch=False,
                         extra=["--no-export"], links="neighbours", reference=False)
            shutil.rmtree(out, ignore_errors=True)
            sps = r.steps_per_s if r.ok else None
            return TargetTry("lockstep", case, "runtime", sc.n_agents, rnd, r.ok, 0.0, 0.0, None, None,
                             steps_s=sps, robot_ms=_mean_robot_ms(r.cpu_per_s, sps) if sps else None, note=r.brief)
        return self._go("runtime-sim", sc.n_agents, sc.n_steps, go, ("lockstep", case, "runtime", rnd))

    # -- the bare patterns
    def bare(self, part: str, case: str, n: int, clock: str, length: float, work: str, rnd: int) -> TargetTry:
        """``length``: seconds (real time) or steps (lockstep)."""
        steps = int(round(length / DT_S)) if clock == "real" else int(length)
        k = len(self.tries)
        label = {"none": "bare", "core": "bare + work", "core-fdi": "bare + work + fdi", "fast": "fast"}[work]

        def go() -> TargetTry:
            b, cpu = bare_measured(n, steps, clock, ring_neighbours(n), f"{self.tag}/{k}",
                                   realtime_timeout(n, length if clock == "real" else steps * DT_S),
                                   inbox="ring", work=work, links="neighbours")
            per_s = 1.0 / DT_S if clock == "real" else b.steps_per_s
            missed, gap = _bare_missed_pct(b), _max_gap_ms(b.ticks)
            return TargetTry(part, case, label, n, rnd, b.ok, 0.0, 0.0, None, None,
                             steps_s=b.steps_per_s if b.ok and clock == "sim" else None,
                             missed_pct=missed if clock == "real" else None,
                             max_gap_ms=gap if clock == "real" else None,
                             robot_ms=_mean_robot_ms(cpu, per_s) if b.ok else None, note=b.error,
                             holds=_holds(b.ok, missed, gap, len(b.ticks), steps) if clock == "real" else None)
        return self._go(f"bare-{clock}", n, length, go, (part, case, label, rnd))


def _flagged(out: Path, r: RunResult) -> bool | None:
    """Whether the run's summary says the machine did not keep up (``overloaded`` with a worst process)."""
    return _overload(out, r)[0]


def _overload(out: Path, r: RunResult) -> tuple[bool | None, str]:
    """:func:`_flagged`, and a few words on the flag: its worst process and that one's missed share."""
    try:
        over = json.loads((out / "summary.json").read_text()).get("overloaded")
    except (OSError, ValueError):
        return (None if not r.ok else False), ""
    if over is None or over.get("worst") is None:
        return False, ""
    worst = over["worst"]
    return True, (f"overloaded: worst {worst.get('process')} ({100 * worst.get('missed_share', 0.0):.2f} % missed, "
                  f"{100 * worst.get('window_share', 0.0):.0f} % in its worst window)")


SCALE_SIDES = (("bare", "none"), ("bare + work", "core"), ("runtime", "runtime"), ("fast", "fast"))


def targets_main(plan: TargetPlan, budget_min: float) -> int:
    budget = Budget(budget_min)
    cores = os.cpu_count() or 1
    print("\n".join([f"# zenoh-formation: issue 30's targets in one invocation (budget {budget_min:g} min)", "",
                     *machine_header()]), flush=True)
    print(f"Plan: {plan.paper_runs} default paper runs and {plan.tries} rings of 10 ({plan.ring10_s:g} s) first; then "
          f"N_max at 20 Hz ({plan.scale_s:g} s tries, doubling from {plan.scale_start} to at most {plan.scale_cap}, "
          f"bisected to {100 * plan.scale_resolution:g} %), the patterns interleaved; then {plan.tries} rounds of "
          "lockstep, 20 Hz robot CPU, past N_max and start-up, the patterns' order swapped every round. Bare patterns "
          "use the ring inbox; every pattern links `neighbours` except the default runs (paper, start-up).\n",
          flush=True)
    print(TRY_HEADER + "\n|" + "---|" * TRY_HEADER.count(" | ") + "---|", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_targets_"))
    run = TargetRunner(plan, budget, tmp)
    sides = [s for s in SCALE_SIDES if (plan.fast and plan.scale_fast) or s[1] != "fast"]
    searches = {name: Bisection(plan.scale_start, plan.scale_cap, plan.scale_resolution) for name, _ in sides}
    try:
        _targets_periods(run, plan, budget)
        _targets_scale(run, plan, budget, searches)
        _targets_rounds(run, plan, budget, searches)
    except KeyboardInterrupt:
        print("<!-- interrupted: the tables below hold the tries so far -->", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = target_rows(run.tries, searches, plan, cores)
    out = ["", *medians_table(run.tries), *scale_summary(searches), "## Targets (issue 30)", "",
           *targets_table(rows), "",
           f"- Medians of the tries; a ratio is of the two patterns' medians (tries interleaved). Paper runs count "
           f"for target 1 when their 1-min load average stayed below {LOAD_QUIET_PER_CORE:g} x {cores} cores.",
           f"- Dropped for the budget: {'; '.join(budget.dropped) if budget.dropped else 'nothing'}.",
           *(f"- {note}." for note in budget.notes),
           "- The budget's estimates, what the tries took over the a-priori figure (median): " + (", ".join(
               f"{kind} {statistics.median(v):.2f} x ({len(v)})" for kind, v in sorted(budget.factor.items()))
               or "none") + ".",
           f"- Wall time: {budget.elapsed() / 60:.1f} min of {budget_min:g}. Load average (1/5/15 min) at the end: "
           f"{' / '.join(f'{v:.2f}' for v in os.getloadavg())}.", ""]
    print("\n".join(out), flush=True)
    return 0


def _targets_periods(run: TargetRunner, plan: TargetPlan, budget: Budget) -> None:
    """Target 1 first, while nothing of this invocation has loaded the machine yet: the default paper runs and
    the rings of 10, interleaved (a ring after every third paper run)."""
    share = 0.45  # of the whole budget, at most (at least 3 paper runs when there are that many)
    rings = 0
    for k in range(plan.paper_runs):
        est = budget.estimate("paper", 5, plan.paper_s or 60.0)
        if k >= min(3, plan.paper_runs) and budget.left(share) < est:
            budget.drop(f"paper runs {k + 1}-{plan.paper_runs} (each about {est:.0f} s)")
            break
        run.paper_default(k + 1)
        if (k % 3 == 2 or k == plan.paper_runs - 1) and rings < plan.tries:
            rings += 1
            run.runtime_real("ring10", "ring 10, 20 Hz", 10, plan.ring10_s, rings)
    while rings < plan.tries:
        rings += 1
        run.runtime_real("ring10", "ring 10, 20 Hz", 10, plan.ring10_s, rings)


def _targets_scale(run: TargetRunner, plan: TargetPlan, budget: Budget, searches: dict[str, Bisection]) -> None:
    """N_max at 20 Hz of every pattern (``searches``: name -> its search, in :data:`SCALE_SIDES`), the searches
    interleaved (one size of each in turn, the order swapped every turn), until 62 % of the budget is gone
    (fast's search, when it is on, stops first, at 50 %)."""
    sides = [s for s in SCALE_SIDES if s[0] in searches]
    turn = 0
    while any(not s.done for s in searches.values()):
        order = sides if turn % 2 == 0 else sides[::-1]
        turn += 1
        for name, work in order:
            search = searches[name]
            n = search.next_n()
            if n is None:
                continue
            kind = "runtime-real" if work == "runtime" else "bare-real"
            est = budget.estimate(kind, n, plan.scale_s)
            if budget.left(0.50 if work == "fast" else 0.62) < est:
                search.stop(f"the budget, before N = {n} (about {est:.0f} s)")
                budget.drop(f"N_max search of {name} from N = {n} on")
                continue
            if work == "runtime":
                got = run.runtime_real("scale", f"ring {n}, 20 Hz", n, plan.scale_s, turn)
            else:
                got = run.bare("scale", f"ring {n}, 20 Hz", n, "real", plan.scale_s, work, turn)
            search.record(n, bool(got.holds))


@dataclass
class Item:
    """One try of a round: its kind for the budget (:meth:`Budget.prior`), N, length, pattern and the call."""

    kind: str
    n: int
    length: float
    pattern: str
    call: Callable[[int], TargetTry]


def _targets_rounds(run: TargetRunner, plan: TargetPlan, budget: Budget, searches: dict[str, Bisection]) -> None:
    """Targets 2-4, ``plan.tries`` rounds; in each, every case with its patterns in an order swapped every round.
    Before each round the cases that would overrun the budget are dropped from the lowest priority up."""
    n_max = searches.get("runtime", Bisection()).n_max
    cpu_sizes = list(plan.cpu_sizes)
    half = half_of(n_max)
    near = next((n for n in cpu_sizes if half is not None and abs(half - n) <= 0.2 * n), None)
    if half is not None and near is None:
        cpu_sizes.append(half)
    elif half is not None:  # the same load as a size measured anyway: its tries stand for it
        budget.notes.append(f"robot CPU at N_max / 2 = {half} not measured: within 20 % of N = {near}, which "
                            "stands for it")
        print(f"<!-- {budget.notes[-1]} -->", flush=True)
    past = int(round(plan.past_factor * n_max)) if n_max else None
    patterns = ["none", "core", *(["fast"] if plan.fast else []), "runtime"]
    paper_spec, paper_sc = run.paper(plan.paper_lockstep_s, point=True)
    # (priority, label, items): the higher the priority number, the sooner dropped
    cases: list[tuple[int, str, list[Item]]] = []

    def lockstep_ring(n: int, steps: int) -> list[Item]:
        spec, sc = run.ring(n, steps * DT_S)
        out: list[Item] = []
        for w in patterns:
            if w == "runtime":
                out.append(Item("runtime-sim", n, sc.n_steps, w,
                                lambda r, spec=spec, sc=sc, n=n: run.runtime_sim(f"ring {n}", spec, sc, r)))
            else:
                out.append(Item("bare-sim", n, sc.n_steps, w, lambda r, n=n, w=w, k=sc.n_steps:
                                run.bare("lockstep", f"ring {n}", n, "sim", k, w, r)))
        return out

    def cpu(n: int, who: Sequence[str], part: str) -> list[Item]:
        out: list[Item] = []
        for w in who:
            if w == "runtime":
                out.append(Item("runtime-real", n, plan.cpu_s, w, lambda r, n=n: run.runtime_real(
                    part, f"ring {n}, 20 Hz", n, plan.cpu_s, r)))
            else:
                out.append(Item("bare-real", n, plan.cpu_s, w, lambda r, n=n, w=w: run.bare(
                    part, f"ring {n}, 20 Hz", n, "real", plan.cpu_s, w, r)))
        return out

    for prio, (n, steps) in enumerate(plan.lockstep):
        cases.append((10 + prio, f"lockstep ring {n}", lockstep_ring(n, steps)))
    k_paper = paper_sc.n_steps
    cases.append((12, "lockstep paper with FDI", [
        Item("bare-sim", 5, k_paper, "none",
             lambda r: run.bare("lockstep", "paper + fdi", 5, "sim", k_paper, "none", r)),
        Item("bare-sim", 5, k_paper, "core-fdi",
             lambda r: run.bare("lockstep", "paper + fdi", 5, "sim", k_paper, "core-fdi", r)),
        Item("runtime-sim", 5, k_paper, "runtime", lambda r: run.runtime_sim("paper + fdi", paper_spec, paper_sc, r))]))
    for prio, n in enumerate(cpu_sizes):
        cases.append((20 + prio, f"20 Hz robot CPU, N = {n}", cpu(n, patterns, "cpu")))
    if past:
        cases.append((30, f"past N_max, N = {past}", cpu(past, ["core", "runtime"], "past")))
    for prio, n in enumerate(plan.startup_sizes):
        spec_n = n

        def startup(r: int, n: int = spec_n) -> TargetTry:
            return run.runtime_real("startup", f"start-up, N = {n}", n, plan.startup_s, r, watch=True,
                                    default_links=True)
        cases.append((40 + prio, f"start-up N = {n}", [Item("runtime-real", n, plan.startup_s, "runtime", startup)]))

    def cost(items: Sequence[Item]) -> float:
        return sum(budget.estimate(i.kind, i.n, i.length) for i in items)

    for rnd in range(1, plan.tries + 1):
        todo = sorted(cases, key=lambda c: c[0])
        left = budget.left()
        if sum(cost(c[2]) for c in todo) > left and any(i.pattern == "fast" for c in todo for i in c[2]):
            # the prototype's tries go first
            fast = sum(cost([i for i in c[2] if i.pattern == "fast"]) for c in todo)
            todo = [(p, label, [i for i in items if i.pattern != "fast"]) for p, label, items in todo]
            budget.drop(f"round {rnd}: the fast pattern's tries (about {fast:.0f} s)")
        while todo and sum(cost(c[2]) for c in todo) > left:
            _, label, items = todo.pop()  # the lowest priority
            budget.drop(f"round {rnd}: {label} (about {cost(items):.0f} s)")
        for _, label, items in todo:
            for item in items if rnd % 2 == 1 else items[::-1]:
                if budget.left() < budget.estimate(item.kind, item.n, item.length):
                    budget.drop(f"round {rnd}: the {item.pattern} try of {label}")
                    continue
                item.call(rnd)


def _tries(tries: Sequence[TargetTry], part: str, pattern: str, case: str | None = None,
           n: int | None = None) -> list[TargetTry]:
    return [t for t in tries if t.part == part and t.pattern == pattern and (case is None or t.case == case)
            and (n is None or t.n == n)]


def _vals(tries: Sequence[TargetTry], attr: str) -> list[float]:
    return [v for t in tries if (v := getattr(t, attr)) is not None and not math.isnan(v)]


def target_rows(tries: Sequence[TargetTry], searches: dict[str, Bisection], plan: TargetPlan,
                cores: int) -> list[Target]:
    """The targets of issue 30 from the tries (pure: tests/test_bench_targets.py)."""
    rows: list[Target] = []
    paper = _tries(tries, "paper", "runtime")
    loads = [t.load_max for t in paper]
    kept, flags, counted = counted_missed([t.missed_pct for t in paper], [t.flagged for t in paper], loads, cores)
    note = f"{counted} of {len(paper)} runs counted (load below {LOAD_QUIET_PER_CORE:g} x {cores} cores)"
    rows.append(Target("1", "paper run (`formation run`, defaults): missed periods", "%", kept, "abs", "<",
                       TARGET_PAPER_MISSED_PCT, note=note + (f", worst {max(kept):.2f} %" if kept else "")))
    rows.append(Target("1", "paper run: runs flagged overloaded, of those counted", "runs",
                       [float(flags)] if counted else [], "abs", "==", 0.0,
                       note=f"{flags} of {counted}; all runs: {sum(bool(t.flagged) for t in paper)} of {len(paper)}"))
    rows.append(Target("1", "ring of 10 at 20 Hz: missed periods", "%",
                       _vals(_tries(tries, "ring10", "runtime"), "missed_pct"), "abs", "<", TARGET_RING10_MISSED_PCT))

    def lock(case: str, pattern: str) -> list[float]:
        return _vals(_tries(tries, "lockstep", pattern, case), "steps_s")

    work_of = {"paper + fdi": "bare + work + fdi"}
    cases = [*(f"ring {n}" for n, _ in plan.lockstep), "paper + fdi"]
    for case in cases:
        work = work_of.get(case, "bare + work")
        rows.append(Target("2", f"lockstep {case}: runtime steps/s", "steps/s", lock(case, "runtime"), "ratio", ">=",
                           TARGET_RUNTIME_OF_WORK, lock(case, work), work))
    n_max = {name: s.n_max for name, s in searches.items()}

    def nm(name: str) -> list[float]:
        v = n_max.get(name)
        return [float(v)] if v is not None else []

    rows.append(Target("2", "N_max at 20 Hz: runtime", "robots", nm("runtime"), "ratio", ">=", TARGET_RUNTIME_OF_WORK,
                       nm("bare + work"), "bare + work", note=searches["runtime"].precision() if "runtime" in searches
                       else "not measured"))
    cpu_ns = sorted({t.n for t in tries if t.part == "cpu"})
    for n in cpu_ns:
        rows.append(Target("2", f"robot CPU a period at 20 Hz, N = {n}: runtime", "ms",
                           _vals(_tries(tries, "cpu", "runtime", n=n), "robot_ms"), "ratio", "<=", TARGET_CPU_RATIO,
                           _vals(_tries(tries, "cpu", "bare + work", n=n), "robot_ms"), "bare + work"))
    for n in sorted({t.n for t in tries if t.part == "past"}):
        rows.append(Target("2", f"past N_max (N = {n}): runtime's missed share", "%",
                           _vals(_tries(tries, "past", "runtime", n=n), "missed_pct"), "ratio", "<=", 1.0,
                           _vals(_tries(tries, "past", "bare + work", n=n), "missed_pct"), "bare + work",
                           note="0 % against 0 % counts as met"))
    for who in ("bare + work", "fast"):
        if who == "fast" and not any(t.pattern == "fast" for t in tries):
            continue
        for case in cases[:-1]:
            rows.append(Target("3", f"lockstep {case}: {who} steps/s", "steps/s", lock(case, who), "ratio", ">=",
                               TARGET_WORK_OF_BARE, lock(case, "bare"), "bare"))
        if who in searches or who == "bare + work":
            rows.append(Target("3", f"N_max at 20 Hz: {who}", "robots", nm(who), "ratio", ">=", TARGET_WORK_OF_BARE,
                               nm("bare"), "bare", note=searches[who].precision() if who in searches else ""))
        for n in cpu_ns:
            rows.append(Target("3", f"robot CPU a period at 20 Hz, N = {n}: {who}", "ms",
                               _vals(_tries(tries, "cpu", who, n=n), "robot_ms"), "ratio", "<=", TARGET_CPU_RATIO,
                               _vals(_tries(tries, "cpu", "bare", n=n), "robot_ms"), "bare"))
    for n in sorted({t.n for t in tries if t.part == "startup"}, reverse=True):
        got = _tries(tries, "startup", "runtime", n=n)
        started = sum(t.ok and t.all_ready_s is not None for t in got)
        rows.append(Target("4", f"start-up to all ready, N = {n} (default flags)", "s", _vals(got, "all_ready_s"),
                           "info", note=f"started {started} of {len(got)}"))
        if n == TARGET_STARTUP_N:
            rows.append(Target("4", f"N = {n}: runs that started, of the tries", "runs", [float(started)] if got
                               else [], "abs", "==", float(len(got)), note="every try must start"))
    return rows


def medians_table(tries: Sequence[TargetTry]) -> list[str]:
    """Per case and pattern: the median (min-max) of its tries' figures."""
    out = ["## Medians of the tries", "",
           "| part | case | pattern | tries ok | steps/s | missed % | robot CPU ms a period | all ready s | "
           "load 1 min max |", "|---|---|---|---:|---|---|---|---|---|"]
    keys_: list[tuple[str, str, str]] = list(dict.fromkeys((t.part, t.case, t.pattern) for t in tries
                                                           if t.part != "scale"))
    for part, case, pattern in keys_:
        got = _tries(tries, part, pattern, case)
        out.append(f"| {part} | {case} | {pattern} | {sum(t.ok for t in got)} of {len(got)} | "
                   f"{spread(_vals(got, 'steps_s'), ',.0f')} | {spread(_vals(got, 'missed_pct'), '.2f')} | "
                   f"{spread(_vals(got, 'robot_ms'), '.3f')} | {spread(_vals(got, 'all_ready_s'), '.2f')} | "
                   f"{spread(_vals(got, 'load_max'), '.1f')} |")
    out.append("")
    return out


def scale_summary(searches: dict[str, Bisection]) -> list[str]:
    if not searches:
        return []
    out = ["## N_max at 20 Hz (one try per size: < 1 % missed, every tick, no tick gap over 2 dt)", "",
           "| pattern | N_max | what the search says |", "|---|---:|---|"]
    for name, s in searches.items():
        out.append(f"| {name} | {fmt(float(s.n_max) if s.n_max is not None else None, '.0f')} | "
                   f"{cell(s.precision())} |")
    out.append("")
    return out


def _sizes(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers like 5,20,50") from None
    if not out or any(n < 3 for n in out):
        raise argparse.ArgumentTypeError("sizes must be integers >= 3 (a ring)")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 5 only, short runs: a smoke run (< 30 s)")
    parser.add_argument("--sizes", type=_sizes, default=None,
                        help="robot counts for both the lockstep and the real-time runs, e.g. 5,20,50")
    parser.add_argument("--keep", action="store_true", help="keep the run directories (printed at the end)")
    parser.add_argument("--links", choices=("auto", "mesh", "neighbours"), default=None,
                        help="formation run --links: gossip full mesh, neighbour links only, or auto (mesh up to "
                             "bus.net.MESH_MAX_ROBOTS robots); default mesh, with --startup auto (the default flags)")
    parser.add_argument("--startup", action="store_true",
                        help="only start-up: launch to all alive and all ready, with --sizes (default 5,20,50,100) "
                             "and --tries, the default flags unless --links")
    parser.add_argument("--only", choices=("sim", "real"), default=None, help="only the lockstep or real-time runs")
    parser.add_argument("--no-bound", action="store_true",
                        help="skip the bare-Zenoh pattern that runs before each case (benchmarks/bare.py)")
    parser.add_argument("--scale", action="store_true",
                        help="only the scale target: bisect the largest ring that holds 20 Hz, bare and runtime "
                             "(long: about 20 tries of 20 s and more)")
    parser.add_argument("--scale-side", choices=("bare", "bare-work", "runtime"), default=None,
                        help="with --scale: bisect only this side (e.g. the runtime of another checkout)")
    parser.add_argument("--ab", type=Path, default=None, metavar="CHECKOUT",
                        help="real time, this checkout against CHECKOUT (e.g. a worktree of main), interleaved: "
                             "start-up to all ready, missed periods and the overload flag of each try")
    parser.add_argument("--tries", type=int, default=3, help="with --ab or --targets: tries per side and case")
    parser.add_argument("--duration", type=float, default=AB_S, help="with --ab: each ring's duration [s]")
    parser.add_argument("--paper", action="store_true", help="with --ab: the paper scenario too (60 s a try)")
    parser.add_argument("--targets", action="store_true",
                        help="issue 30's targets in one invocation: the default paper run, rings, lockstep, N_max, "
                             "robot CPU, past N_max and start-up, bare / bare + the work / runtime interleaved, a "
                             "table of target, measured, bound, ratio, met (benchmarks/README.md)")
    parser.add_argument("--paper-runs", type=int, default=10, help="with --targets: default paper runs (target 1)")
    parser.add_argument("--budget-min", type=float, default=40.0,
                        help="with --targets: the wall-time budget; what would overrun is dropped and said [min]")
    args = parser.parse_args()
    if args.targets:
        if args.tries < 1 or args.paper_runs < 1 or args.budget_min <= 0:
            parser.error("--tries and --paper-runs must be >= 1 and --budget-min > 0")
        budget_min = min(args.budget_min, 2.8) if args.quick else args.budget_min
        sys.exit(targets_main(target_plan(args.quick, args.tries, args.paper_runs), budget_min))
    if args.ab is not None:
        sys.exit(ab_main(args.ab.resolve(), args.sizes or [10], args.tries, args.duration, args.paper))
    if args.startup:
        if args.tries < 1:
            parser.error("--tries must be >= 1")
        sys.exit(startup_main(args.sizes or STARTUP_SIZES, args.tries, args.links or "auto"))
    if args.scale:
        sys.exit(scale_main((args.scale_side,) if args.scale_side else ("bare", "bare-work", "runtime")))
    LINKS = args.links or "mesh"
    sys.exit(main(quick=args.quick, sizes=args.sizes, keep=args.keep, only=args.only, bound=not args.no_bound))
