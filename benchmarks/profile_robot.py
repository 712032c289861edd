"""Where a runtime robot's period goes, and what it costs against another checkout and the work pattern: tables.

A script that prints Markdown, not a test::

    python -m benchmarks.profile_robot --profile --n 20          # cProfile robot 1's loop, lockstep and 20 Hz
    python -m benchmarks.profile_robot --ab /work/main --tries 3 # robot CPU a step: this, the other, bare + work
    python -m benchmarks.profile_robot --where 60,90 --tries 3 --other /work/main  # where a 20 Hz ring's time goes

Both modes run ``formation run --robot point --links neighbours`` on the ring of
``bench_runtime.py`` with a ``sitecustomize`` module put first on
``PYTHONPATH`` (written to a scratch directory, so no code of the runtime
changes): when a robot process imports ``agents.node`` (the world:
``world.node``) it wraps its step loop (``run_lockstep`` and ``run_realtime``)
and, when the loop ends, writes one JSON line with the CPU the loop took (the
whole process, Zenoh's threads included, from ``getrusage``; the loop's own
thread, from :func:`time.thread_time`) and the steps it ran. Start-up, the
handshake, the heap's freeze before the loop and the linger are left out, on
every checkout alike (the two loops are the same entry points in each).

``--profile``: robot ``--robot`` (default 1) also runs its loop under
:mod:`cProfile`; the table groups the functions' own time into the parts of a
period (wake, mail, decode, step, encode, put, record, ...), per period, and
lists the functions with the most own time (the thread's CPU time, not the wall:
a wait costs its system calls only). cProfile adds a fixed cost to every
Python call, so read the shares, and the unprofiled CPU a period beside
them. ``--robot world`` profiles the world instead.

``--ab OTHER``: each try runs, in a rotated order, this checkout, ``OTHER``
and ``bare.py --work core`` (ring inboxes) on the same case (lockstep ring 5
and ring 20, 20 Hz ring 5 and ring 20); robot CPU a step is the loop's CPU
over its steps (the runtimes) or the process's CPU between the first and the
last tick over the steps (bare), the median over the robots. Every try is
printed, then the medians.

``--where SIZES``: 20 Hz rings of these sizes, ``--links neighbours``, this
checkout's runtime, ``--other``'s and ``bare.py --work core`` (ring inboxes),
interleaved and rotated every try. Every thread of every process of a run is
sampled from ``/proc/<pid>/task/*`` (CPU, the scheduler's run and run-queue
wait time from ``schedstat``, voluntary and involuntary switches) and printed
per period (robots: the mean robot), from 2 s after the first tick to the last;
for a runtime, every command's put (its record time) against its robot's slot,
and the steps no command was put for, by tenth of the run (``docs/performance.md``,
issue 30 §2).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pstats
import shutil
import statistics
import sys
import tempfile
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks import bench_runtime as br
from benchmarks._common import fmt, machine_header, runtime_ring_text
from benchmarks.bare import run_bare
from bus import keys
from experiment import scenario as scenario_mod

ENV_DIR = "PROFILE_ROBOT_DIR"  # where each robot writes robot-<id>.json (and, profiled, robot-<id>.prof)
ENV_PROFILE = "PROFILE_ROBOT_ID"  # the robot whose loop runs under cProfile ("" none)

SITECUSTOMIZE = textwrap.dedent('''
    """benchmarks/profile_robot.py's hook: a robot's (or the world's) step loop, timed (and one process's profiled)."""
    import importlib.abc
    import importlib.util
    import os
    import sys

    def _argv():
        try:
            with open("/proc/self/cmdline", "rb") as fh:
                return fh.read().decode(errors="replace").split("\\0")
        except OSError:
            return list(sys.argv)

    _A = _argv()
    _DIR = os.environ.get("{env_dir}")
    _WORLD = "world" in _A[1:3]  # python -m world
    _ID = ("world" if _WORLD else
           _A[_A.index("--id") + 1] if "--id" in _A and _A.index("--id") + 1 < len(_A) else None)
    _MODULE, _CLASS = ("world.node", "WorldNode") if _WORLD else ("agents.node", "Agent")

    def _patch(module):
        agent = getattr(module, _CLASS)
        for name in ("run_lockstep", "run_realtime"):
            setattr(agent, name, _timed(getattr(agent, name)))

    def _threads():
        """thread id -> (name, utime + stime [clock ticks]) of every thread of this process."""
        out = {{}}
        base = "/proc/self/task"
        for tid in os.listdir(base):
            try:
                with open(os.path.join(base, tid, "stat")) as fh:
                    text = fh.read()
            except OSError:
                continue
            name = text[text.index("(") + 1:text.rindex(")")]
            fields = text[text.rindex(")") + 2:].split()
            out[tid] = (name, int(fields[11]) + int(fields[12]))
        return out

    def _timed(orig):
        import json
        import resource
        import time

        def loop(self, *args):
            prof = None
            if os.environ.get("{env_profile}") == _ID:
                import cProfile
                prof = cProfile.Profile(time.thread_time)  # the thread's CPU, not the wall: a wait costs nothing
            k0 = self.step
            t0 = _threads()
            ru0 = resource.getrusage(resource.RUSAGE_SELF)
            th0, w0 = time.thread_time(), time.perf_counter()
            if prof is not None:
                prof.enable()
            try:
                orig(self, *args)
            finally:
                if prof is not None:
                    prof.disable()
                th1, w1 = time.thread_time(), time.perf_counter()
                ru1 = resource.getrusage(resource.RUSAGE_SELF)
                t1, hz, main = _threads(), os.sysconf("SC_CLK_TCK"), str(os.getpid())
                by_name = {{}}
                for tid, (name, ticks) in t1.items():
                    label = "main" if tid == main else name
                    by_name[label] = by_name.get(label, 0.0) + (ticks - t0.get(tid, (name, 0))[1]) / hz
                doc = {{"id": _ID, "threads_s": by_name, "steps": self.step - k0, "clock": self.options.clock,
                        "cpu_s": (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime),
                        "thread_s": th1 - th0, "wall_s": w1 - w0, "profiled": prof is not None}}
                with open(os.path.join(_DIR, "robot-%s.json" % _ID), "w") as fh:
                    json.dump(doc, fh)
                if prof is not None:
                    prof.dump_stats(os.path.join(_DIR, "robot-%s.prof" % _ID))

        return loop

    class _Hook(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name != _MODULE:
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)
            if spec is None or spec.loader is None:
                return spec
            run = spec.loader.exec_module

            def exec_module(module):
                run(module)
                _patch(module)

            spec.loader.exec_module = exec_module
            return spec

    if _DIR and _ID is not None and (_WORLD or any(a in ("agents", "agent") for a in _A[1:3])):
        sys.meta_path.insert(0, _Hook())
''')

#: A function's part of a period, by its file and name (the first rule that matches wins).
PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("wake (sleep, event wait)", ("time.sleep", "method 'wait' of '_thread", "threading.py:wait",
                                  "sleep_until")),
    ("step (11) and (17)", ("agents/observer.py", "agents/controller.py", "agents/tasks.py", "numpy",
                            "method 'dot'", "matmul", "built-in method numpy")),
    ("decode and check", ("bus/wire", "msgpack", "unpackb")),
    ("encode", ("packb", "encode_")),
    ("record write", ("bus/recording.py", "bus/records.py", "method 'write'", "method 'flush'")),
    ("put (Zenoh)", ("method 'put'",)),
    ("mail (rings, mailbox, process_mail)", ("bus/mailbox.py", "try_recv", "to_bytes", "process_mail",
                                             "_take_polled", "wait_mail", "bus/lockstep.py")),
    ("schedule, inputs (state, senders, expected)", ("topology/", "_state", "_senders", "_expected",
                                                    "_enter_step", "_down", "set_subscriptions", "_have")),
    ("liveliness, parent, presence", ("bus/liveliness.py", "check_parent", "report_presence", "robot_alive",
                                      "getppid", "bus/process.py")),
    ("overload, phases", ("bus/overload.py", "bus/phases.py", "note_periods", "procstat")),
    ("the loop itself (agents/node.py)", ("agents/node.py",)),
)


def part_of(func: tuple[str, int, str]) -> str:
    file, line, name = func
    text = f"{file}:{line}({name})" if file != "~" else name
    for part, needles in PARTS:
        if any(n in text for n in needles):
            return part
    return "other"


def _env(scratch: Path, out: Path, profile: str | None) -> dict[str, str]:
    hook = scratch / "hook"
    hook.mkdir(parents=True, exist_ok=True)
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE.format(env_dir=ENV_DIR, env_profile=ENV_PROFILE))
    out.mkdir(parents=True, exist_ok=True)
    env = {ENV_DIR: str(out), ENV_PROFILE: "" if profile is None else profile,
           "PYTHONPATH": os.pathsep.join([str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return env


def _ring(scratch: Path, n: int, duration_s: float) -> tuple[str, scenario_mod.Scenario]:
    path = scratch / f"ring{n}-{duration_s:g}.toml"
    path.write_text(runtime_ring_text(n, duration_s))
    return str(path), scenario_mod.load(path)


def runtime_try(repo: Path, scratch: Path, n: int, clock: str, duration_s: float, tag: str,
                profile: str | None = None) -> tuple[br.RunResult, list[dict[str, Any]], Path]:
    """One ``formation run`` of ``repo`` with the hook; the run, each robot's loop doc, the docs' directory."""
    spec, sc = _ring(scratch, n, duration_s)
    docs = scratch / f"docs-{tag}"
    saved = dict(os.environ)
    os.environ.update(_env(scratch, docs, profile))
    try:
        res = br.run_once(f"ring {n}", spec, sc, clock, scratch / f"run-{tag}", br.run_timeout(sc, clock) + 2.0 * n,
                          f"profile-robot-{os.getpid()}/{tag}", watch=False, repo=repo)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    shutil.rmtree(scratch / f"run-{tag}", ignore_errors=True)
    got = [json.loads(p.read_text()) for p in sorted(docs.glob("robot-*.json"))]
    return res, [d for d in got if d["id"] != "world"], docs


def _per_step_ms(docs: Sequence[dict[str, Any]], key: str) -> float | None:
    vals = [1e3 * d[key] / d["steps"] for d in docs if d.get("steps") and not d.get("profiled")]
    return statistics.median(vals) if vals else None


def thread_table(docs: Sequence[dict[str, Any]]) -> list[str]:
    """The unprofiled processes' CPU a step per thread name (``/proc/self/task``, clock ticks: coarse), median."""
    docs = [d for d in docs if d.get("steps") and not d.get("profiled") and d.get("threads_s")]
    names = sorted({name for d in docs for name in d["threads_s"]}, key=lambda n: (n != "main", n))
    out = ["| thread (by name; main: the loop's) | us a step, median over the processes |", "|---|---:|"]
    total = 0.0
    for name in names:
        v = statistics.median(1e6 * d["threads_s"].get(name, 0.0) / d["steps"] for d in docs)
        total += v
        if v > 0:
            out.append(f"| {name} | {v:.0f} |")
    out.append(f"| **sum of the medians** | **{total:.0f}** |")
    return out


# ----------------------------------------------------------------------------- --profile
def profile_main(repo: Path, n: int, robot: str, lockstep_s: float, realtime_s: float, top: int,
                 only: str | None = None, keep: Path | None = None) -> int:
    print("\n".join(["# zenoh-formation: one runtime robot's period, profiled", "", *machine_header()]), flush=True)
    scratch = Path(tempfile.mkdtemp(prefix="profile_robot_"))
    br.LINKS = "neighbours"
    try:
        for clock, duration in (("sim", lockstep_s), ("real", realtime_s)):
            if only is not None and clock != only:
                continue
            res, docs, where = runtime_try(repo, scratch, n, clock, duration, f"{clock}", profile=robot)
            mine = next((d for d in docs if d["id"] == robot), None)
            prof = where / f"robot-{robot}.prof"
            name = "lockstep" if clock == "sim" else "20 Hz"
            if robot == "world":
                world = where / "robot-world.json"
                mine = json.loads(world.read_text()) if world.is_file() else None
            if not res.ok or mine is None or not prof.is_file():
                print(f"\n{name}: the run failed ({res.brief or 'no profile'})", flush=True)
                continue
            steps = max(mine["steps"], 1)
            if keep is not None:
                keep.mkdir(parents=True, exist_ok=True)
                shutil.copy(prof, keep / f"{clock}-{robot}.prof")
            st = pstats.Stats(str(prof))
            raw: dict[Any, Any] = st.stats  # type: ignore[attr-defined]  # func -> (cc, nc, tt, ct, callers)
            parts: dict[str, float] = {}
            calls: dict[str, int] = {}
            for func, (_cc, nc, tt, _ct, _callers) in raw.items():
                part = part_of(func)
                parts[part] = parts.get(part, 0.0) + tt
                calls[part] = calls.get(part, 0) + nc
            total = sum(parts.values())
            others = [d for d in docs if d["id"] != robot]
            who = "the world" if robot == "world" else f"robot {robot}"
            print(f"\n## {name}, ring of {n}, {who} ({repo}): {steps} steps\n\nUnprofiled robots' loop CPU a step "
                  f"(median): process {fmt(_per_step_ms(others, 'cpu_s'), '.3f')} ms, loop thread "
                  f"{fmt(_per_step_ms(others, 'thread_s'), '.3f')} ms; the profiled process's loop thread "
                  f"{1e3 * mine['thread_s'] / steps:.3f} ms (cProfile's own cost included).\n")
            print("\n".join([*thread_table(others), ""]))
            print("| part of a period | us a period (profiled) | share | calls a period (Python and C functions) |\n"
                  "|---|---:|---:|---:|")
            for part, tt in sorted(parts.items(), key=lambda kv: -kv[1]):
                print(f"| {part} | {1e6 * tt / steps:.1f} | {100 * tt / total:.0f} % | {calls[part] / steps:.1f} |")
            print(f"| **all** | **{1e6 * total / steps:.1f}** | | **{sum(calls.values()) / steps:.1f}** |\n")
            print("| function (own time) | calls a period | us a period | part |\n|---|---:|---:|---|")
            for func, (_cc, nc, tt, _ct, _callers) in sorted(raw.items(), key=lambda kv: -kv[1][2])[:top]:
                file, line, fn = func
                label = fn if file == "~" else f"{Path(file).parent.name}/{Path(file).name}:{line} {fn}"
                print(f"| `{label.replace('|', '/')}` | {nc / steps:.2f} | {1e6 * tt / steps:.1f} | {part_of(func)} |")
            print("", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return 0


# ----------------------------------------------------------------------------- --ab
CASES = (("sim", 5), ("sim", 20), ("real", 5), ("real", 20))


def _bare_try(n: int, clock: str, sc: scenario_mod.Scenario, tag: str) -> tuple[float | None, float | None, bool]:
    """``bare.py --work core`` (ring inboxes) of the case: robot CPU ms a step (median), steps/s, ok."""
    state = sc.schedule.state_at(0.0)
    neighbours = {i: sorted(state.senders(i)) for i in range(1, n + 1)}
    procs = br.ProcCpu(tag)
    with procs:
        bare = run_bare(n, sc.n_steps, clock, neighbours, dt=sc.dt, links="neighbours", ns=tag,
                        timeout_s=br.run_timeout(sc, clock), dim=sc.dim, inbox="ring", work="core")
    if len(bare.ticks) < 2:
        return None, None, bare.ok
    cpu = procs.per_second(bare.ticks[0], bare.ticks[-1])
    robots = [v for k, v in cpu.items() if k.startswith("robot")]
    per_s = bare.steps_per_s
    return (1e3 * statistics.median(robots) / per_s if robots and per_s > 0 else None), per_s, bare.ok


def ab_main(other: Path, tries: int, lockstep_steps: dict[int, int], realtime_s: float, bare: bool) -> int:
    print("\n".join(["# zenoh-formation: robot CPU a step, this checkout against another and bare + the work", "",
                     *machine_header()]), flush=True)
    print(f"this: {br.REPO}; other: {other}; {tries} tries; lockstep steps {lockstep_steps}; 20 Hz for "
          f"{realtime_s:g} s; ring, links neighbours, point robots\n", flush=True)
    scratch = Path(tempfile.mkdtemp(prefix="profile_robot_ab_"))
    br.LINKS = "neighbours"
    sides = ["this", "other", *(["bare+work"] if bare else [])]
    rows: list[dict[str, Any]] = []
    print("| case | side | try | load (1 min) | ok | steps/s | robot CPU ms a step: process | loop thread |\n"
          "|---|---|---:|---:|---|---:|---:|---:|", flush=True)
    try:
        for t in range(tries):
            for clock, n in CASES:
                duration = lockstep_steps[n] * br.DT_S if clock == "sim" else realtime_s
                spec, sc = _ring(scratch, n, duration)
                order = sides[t % len(sides):] + sides[:t % len(sides)]
                for side in order:
                    load = os.getloadavg()[0]
                    tag = f"{side.replace('+', '')}-{clock}{n}-{t}"
                    if side == "bare+work":
                        cpu, per_s, ok = _bare_try(n, clock, sc, f"profile-robot-{os.getpid()}/{tag}")
                        thread = None
                    else:
                        res, docs, _ = runtime_try(br.REPO if side == "this" else other, scratch, n, clock,
                                                   duration, tag)
                        ok, per_s = res.ok, res.steps_per_s
                        cpu, thread = _per_step_ms(docs, "cpu_s"), _per_step_ms(docs, "thread_s")
                    case = f"{'lockstep' if clock == 'sim' else '20 Hz'} ring {n}"
                    rows.append({"case": case, "side": side, "cpu": cpu, "thread": thread, "per_s": per_s, "ok": ok})
                    print(f"| {case} | {side} | {t + 1} | {load:.2f} | {'yes' if ok else 'NO'} | {fmt(per_s, '.0f')} "
                          f"| {fmt(cpu, '.3f')} | {fmt(thread, '.3f')} |", flush=True)
                    time.sleep(1.0)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    def med(case: str, side: str, key: str) -> float | None:
        vals = [r[key] for r in rows if r["case"] == case and r["side"] == side and r[key] is not None]
        return statistics.median(vals) if vals else None

    print("\n| case, median of the tries | robot CPU ms a step: this | other | bare + work | this / other | "
          "this / (bare + work) | other / (bare + work) | steps/s: this / other / bare + work |\n"
          "|---|---:|---:|---:|---:|---:|---:|---|")
    for clock, n in CASES:
        case = f"{'lockstep' if clock == 'sim' else '20 Hz'} ring {n}"
        a, b, w = med(case, "this", "cpu"), med(case, "other", "cpu"), med(case, "bare+work", "cpu")
        print(f"| {case} | {fmt(a, '.3f')} | {fmt(b, '.3f')} | {fmt(w, '.3f')} | {fmt(br._ratio(a, b))} "
              f"| {fmt(br._ratio(a, w))} | {fmt(br._ratio(b, w))} | "
              + " / ".join(fmt(med(case, s, 'per_s'), '.0f') for s in ("this", "other", "bare+work")) + " |")
    print(f"\nLoad average (1/5/15 min) at the end: {' / '.join(f'{v:.2f}' for v in os.getloadavg())}.", flush=True)
    return 0


# ----------------------------------------------------------------------------- --where
class TaskSampler(br._Sampler):
    """Every thread of every process of one run (``bench_runtime.ProcCpu``'s roles), sampled: CPU (utime +
    stime, clock ticks), the scheduler's run and run-queue wait time (``/proc/<pid>/task/<tid>/schedstat``, ns)
    and context switches (voluntary + involuntary, ``.../status``), by (role, thread); and each role's nice."""

    def __init__(self, ns: str, interval_s: float = 2.0) -> None:
        super().__init__(interval_s, "task-sampler")
        self.roles = br.ProcCpu(ns)
        self.nice: dict[str, int] = {}

    @staticmethod
    def _task(pid: int, tid: str) -> tuple[str, list[int]] | None:
        base = f"/proc/{pid}/task/{tid}"
        try:
            with open(f"{base}/stat") as fh:
                text = fh.read()
            with open(f"{base}/schedstat") as fh:
                run_ns, wait_ns, _slices = (int(v) for v in fh.read().split())
            vol = inv = 0
            with open(f"{base}/status") as fh:
                for line in fh:
                    if line.startswith("voluntary_ctxt_switches"):
                        vol = int(line.split()[1])
                    elif line.startswith("nonvoluntary_ctxt_switches"):
                        inv = int(line.split()[1])
        except (OSError, ValueError):
            return None
        name = text[text.index("(") + 1:text.rindex(")")]
        f = text[text.rindex(")") + 2:].split()
        return name, [int(f[11]) + int(f[12]), run_ns, wait_ns, vol, inv, int(f[16])]

    def _read(self) -> dict[tuple[str, str], list[int]]:
        out: dict[tuple[str, str], list[int]] = {}
        for pid in br.pids():
            role = self.roles._role(pid)
            if role is None:
                continue
            try:
                tids = os.listdir(f"/proc/{pid}/task")
            except OSError:
                continue
            for tid in tids:
                got = self._task(pid, tid)
                if got is None:
                    continue
                name, vals = got
                label = "main" if tid == str(pid) else name.rstrip("0123456789-")  # rx-0, rx-1: one label
                self.nice[role] = vals[5]
                acc = out.setdefault((role, label), [0, 0, 0, 0, 0, 0])
                for k in range(5):
                    acc[k] += vals[k]
        return out

    def per_period(self, start_ns: int, end_ns: int, dt: float) -> dict[tuple[str, str], list[float]]:
        """(role kind, thread) -> [CPU ms, run ms, run-queue wait ms, voluntary, involuntary switches] a period,
        per process of the kind (robots: the mean robot), between the samples nearest inside the span."""
        got = self.between(start_ns, end_ns)
        if got is None:
            return {}
        a, b, span = got
        periods, hz = span / dt, os.sysconf("SC_CLK_TCK")
        out: dict[tuple[str, str], list[float]] = {}
        count: dict[str, set[str]] = {}
        for (role, label), vb in b.items():
            va = a.get((role, label))
            if va is None:
                continue
            kind = "robot" if role.startswith("robot") else role
            count.setdefault(kind, set()).add(role)
            d = [1e3 * (vb[0] - va[0]) / hz, (vb[1] - va[1]) / 1e6, (vb[2] - va[2]) / 1e6, vb[3] - va[3],
                 vb[4] - va[4]]
            acc = out.setdefault((kind, label), [0.0] * 5)
            for k in range(5):
                acc[k] += d[k] / periods
        for (kind, _label), acc in out.items():
            for k in range(5):
                acc[k] /= len(count[kind])
        return out


def _put_lateness(recording: Path, ns: str, sc: scenario_mod.Scenario, t0: float,
                  steps: set[tuple[int, int]]) -> list[float]:
    """The runtime: each command's put (its record time) after its robot's slot, in periods; ``steps`` gets the
    (robot, step) of each command."""
    from agents.node import default_phase
    from bus import wire
    from bus.recording import read_recording

    robot_of = {keys.cmd_key(ns, i): i for i in range(1, sc.n_agents + 1)}
    out = []
    for m in read_recording(recording):
        i = robot_of.get(m.key)
        if i is None:
            continue
        try:
            k = wire.decode_cmd(m.payload, sender=i, n_agents=sc.n_agents, dim=sc.dim)["step"]
        except wire.MessageError:
            continue
        slot = t0 + (k + default_phase(i, sc.n_agents)) * sc.dt
        out.append((m.log_time_ns / 1e9 - slot) / sc.dt)
        steps.add((i, k))
    return out


def _quantiles(vals: Sequence[float]) -> str:
    if not vals:
        return "-"
    s = sorted(vals)
    q = [s[min(len(s) - 1, int(p * len(s)))] for p in (0.5, 0.9, 0.99, 0.999)]
    return " / ".join(f"{v:.3f}" for v in q) + f" (max {s[-1]:.2f})"


def where_try(pattern: str, n: int, seconds: float, scratch: Path, tag: str, repo: Path) -> dict[str, Any]:
    """One 20 Hz ring of n, --links neighbours: ``runtime`` or ``other`` (``formation run`` of ``repo``) or ``work``
    (``bare.py --work core``, ring inboxes); its missed share, ticks, and the task sampler's table."""
    ns = f"where-{os.getpid()}/{tag}"
    sampler = TaskSampler(ns)
    load = os.getloadavg()[0]
    doc: dict[str, Any] = {"pattern": pattern, "n": n, "load": load}
    if pattern == "work":
        steps = int(round(seconds / br.DT_S))
        with sampler:
            b = run_bare(n, steps, "real", br.ring_neighbours(n), dt=br.DT_S, links="neighbours", ns=ns,
                         timeout_s=br.realtime_timeout(n, seconds), inbox="ring", work="core")
        ticks, ok, missed = b.ticks, b.ok, br._bare_missed_pct(b)
        doc["late"] = []
    else:
        spec, sc = _ring(scratch, n, seconds)
        out = scratch / f"run-{tag}"
        with sampler:
            r = br.run_once(f"ring {n}", spec, sc, "real", out, br.realtime_timeout(n, seconds), ns, watch=False,
                            extra=["--no-export"], repo=repo, links="neighbours", reference=False)
        ticks, ok, missed = r.ticks, r.ok, br.missed_pct(r)
        doc["why"] = r.brief
        try:
            t0 = float(json.loads((out / "run.json").read_text())["t0"])
            ran: set[tuple[int, int]] = set()
            doc["late"] = _put_lateness(out / "recording.mcap", ns, sc, t0, ran)
            # the steps no command was put for (skipped slots), by tenth of the run
            tenth = max(sc.n_steps // 10, 1)
            doc["skipped"] = [sum((i, k) not in ran for i in range(1, n + 1) for k in range(b * tenth, (b + 1) * tenth))
                              for b in range(10)]
        except (OSError, ValueError, KeyError, TypeError):
            doc["late"] = []
        doc["world_overload"] = ((r.status or {}).get("world") or {}) if isinstance(r.status, dict) else {}
        shutil.rmtree(out, ignore_errors=True)
    gaps = [b - a for a, b in zip(ticks, ticks[1:], strict=False)]
    doc.update(ok=ok, missed=missed, ticks=len(ticks), gap=br._max_gap_ms(ticks), nice=dict(sampler.nice),
               gap_at=gaps.index(max(gaps)) + 1 if gaps else None,
               gaps_over=sum(g > 2e9 * br.DT_S for g in gaps))
    # leave the first 2 s (start-up's tail) out
    doc["table"] = sampler.per_period(ticks[0] + int(2e9), ticks[-1], br.DT_S) if len(ticks) > 2 else {}
    return doc


def where_main(sizes: Sequence[int], tries: int, seconds: float, repo: Path, other: Path | None = None,
               work: bool = True) -> int:
    """Runtime against bare + the work at 20 Hz: missed share, CPU and wake-ups by process and thread, lateness.
    ``other``: a second checkout's runtime too (pattern ``other``); every try rotates the patterns' order."""
    print("\n".join(["# zenoh-formation: where a 20 Hz ring's time goes, runtime against bare + the work", "",
                     *machine_header()]), flush=True)
    scratch = Path(tempfile.mkdtemp(prefix="profile_where_"))
    docs: list[dict[str, Any]] = []
    sides = {"runtime": repo, **({"other": other} if other is not None else {}), **({"work": repo} if work else {})}
    names = list(sides)
    print(f"runtime: {repo}" + (f"; other: {other}" if other is not None else "") + f"; {tries} tries of "
          f"{seconds:g} s a size and pattern\n", flush=True)
    try:
        for t in range(tries):
            for n in sizes:
                for pattern in names[t % len(names):] + names[:t % len(names)]:
                    d = where_try(pattern, n, seconds, scratch, f"{pattern}{n}-{t}", sides[pattern])
                    docs.append(d)
                    nice = sorted({v for k, v in d["nice"].items() if k.startswith("robot")})
                    print(f"\n### {pattern}, ring {n}, try {t + 1}: load {d['load']:.1f}, ok {d['ok']}, missed "
                          f"{fmt(d['missed'])} %, ticks {d['ticks']}, longest tick gap {fmt(d['gap'], '.0f')} ms "
                          f"(before tick {d['gap_at']}; {d['gaps_over']} gaps over 2 dt), "
                          + (f"failed: {d.get('why')}; " if not d["ok"] and d.get("why") else "")
                          + f"robots' nice {nice}, others' "
                          f"{ {k: v for k, v in d['nice'].items() if not k.startswith('robot')} }", flush=True)
                    if d["late"]:
                        print(f"\ncommand put after its slot, periods: p50 / p90 / p99 / p99.9 "
                              f"{_quantiles(d['late'])}; past 0.5: {sum(v > 0.5 for v in d['late'])} of "
                              f"{len(d['late'])}; steps without a command, by tenth of the run: "
                              f"{d.get('skipped')}", flush=True)
                    print("\n| process | thread | CPU ms a period | run ms | run-queue wait ms | voluntary switches | "
                          "involuntary |\n|---|---|---:|---:|---:|---:|---:|")
                    for (kind, label), v in sorted(d["table"].items()):
                        if v[0] or v[1] > 0.01 or v[3] + v[4] > 0.05:
                            print(f"| {kind} | {label} | {v[0]:.3f} | {v[1]:.3f} | {v[2]:.3f} | {v[3]:.2f} | "
                                  f"{v[4]:.2f} |")
                    sys.stdout.flush()
                    time.sleep(2.0)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print("\n## Medians\n\n| N | pattern | missed % per try (load) | median missed % | robot run ms a period | "
          "robot wait ms a period | robot switches a period | world run ms | orchestrator/recorder run ms |\n"
          "|---|---|---|---:|---:|---:|---:|---:|---:|")
    for n in sizes:
        for pattern in names:
            mine = [d for d in docs if d["n"] == n and d["pattern"] == pattern]

            def tot(d: dict[str, Any], kind: str, col: int) -> float:
                return sum(v[col] for (k, _l), v in d["table"].items() if k == kind)

            def med(vals: list[float]) -> str:
                return fmt(statistics.median(vals), ".3f") if vals else "-"

            boss = "recorder" if pattern == "work" else "orchestrator"
            per_try = ", ".join(f"{fmt(d['missed'])} ({d['load']:.1f})" for d in mine)
            print(f"| {n} | {pattern} | {per_try} | "
                  f"{fmt(statistics.median([d['missed'] for d in mine if d['missed'] is not None] or [math.nan]))} | "
                  f"{med([tot(d, 'robot', 1) for d in mine])} | {med([tot(d, 'robot', 2) for d in mine])} | "
                  f"{med([tot(d, 'robot', 3) + tot(d, 'robot', 4) for d in mine])} | "
                  f"{med([tot(d, 'world', 1) for d in mine])} | {med([tot(d, boss, 1) for d in mine])} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", action="store_true", help="cProfile one robot's loop (lockstep, then 20 Hz)")
    ap.add_argument("--ab", type=Path, default=None, metavar="CHECKOUT", help="robot CPU a step against CHECKOUT")
    ap.add_argument("--repo", type=Path, default=br.REPO, help="--profile: the checkout to run (default this one)")
    ap.add_argument("--n", type=int, default=20, help="--profile: robots in the ring")
    ap.add_argument("--robot", default="1", help="--profile: the robot profiled (an id, or world)")
    ap.add_argument("--lockstep-s", type=float, default=20.0, help="--profile: simulated seconds in lockstep")
    ap.add_argument("--realtime-s", type=float, default=15.0, help="20 Hz runs' duration [s]")
    ap.add_argument("--top", type=int, default=30, help="--profile: functions listed")
    ap.add_argument("--only", choices=("sim", "real"), default=None, help="--profile: one clock only")
    ap.add_argument("--keep", type=Path, default=None, help="--profile: copy the cProfile files into this directory")
    ap.add_argument("--tries", type=int, default=3, help="--ab: tries of each side and case")
    ap.add_argument("--no-bare", action="store_true", help="--ab: without bare.py --work core")
    ap.add_argument("--other", type=Path, default=None, help="--where: another checkout's runtime too")
    ap.add_argument("--where", default=None, metavar="SIZES", help="rings of these sizes at 20 Hz (e.g. 60,90): "
                    "the runtime against bare + the work, CPU, run-queue wait and switches by process and thread")
    args = ap.parse_args(argv)
    if args.where is not None:
        return where_main([int(v) for v in args.where.split(",")], args.tries, args.realtime_s, args.repo.resolve(),
                          args.other.resolve() if args.other is not None else None, not args.no_bare)
    if args.ab is not None:
        if not (args.ab / "formation" / "__main__.py").is_file():
            ap.error(f"--ab {args.ab}: not a zenoh-formation checkout")
        return ab_main(args.ab.resolve(), args.tries, {5: 1000, 20: 300}, args.realtime_s, not args.no_bare)
    if args.robot != "world" and not (args.robot.isdigit() and 1 <= int(args.robot) <= args.n):
        ap.error(f"--robot {args.robot}: the ring has robots 1..{args.n} (or: world)")
    return profile_main(args.repo.resolve(), args.n, args.robot, args.lockstep_s, args.realtime_s, args.top,
                        args.only, args.keep)


if __name__ == "__main__":
    sys.exit(main())
