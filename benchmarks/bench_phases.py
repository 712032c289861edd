"""Where a real-time robot's period goes: the CPU of its loop's thread per phase, in a run and hot: a table.

A script that prints Markdown, not a test::

    python -m benchmarks.bench_phases                 # a ring of 20 at 20 Hz for 30 s
    python -m benchmarks.bench_phases --n 50 --duration 20

One ``formation run --clock real --robot point --links neighbours`` of the ring
of ``bench_runtime.py`` with ``FORMATION_PHASES=1`` (:mod:`bus.phases`): every
robot's last log line carries the CPU time (:func:`time.thread_time`: user +
system of the loop's own thread, Zenoh's threads not counted) of each phase of
its periods; the table gives the median over the robots, and their range.
Beside it, **hot**: the same work on this process's thread, back to back
(the decoding and checking of the period's messages, the step, the encoding
of the command and the estimate), which is what the code costs when nothing
else ran in between: the ratio of the two says how much of a period is the
code and how much is waking cold on a machine shared by N + 2 processes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agents.node import REALTIME_PHASES
from benchmarks import bench_runtime as br
from benchmarks._common import RobotStepWork, fmt, machine_header, ring_neighbours, runtime_ring_text
from bus import phases, wire
from experiment import scenario as scenario_mod


def hot_us(fn: Callable[[], object], batch: int = 500, repeats: int = 5) -> float:
    """The best of ``repeats`` batches of ``batch`` back-to-back calls, per call [us] (thread CPU)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.thread_time()
        for _ in range(batch):
            fn()
        best = min(best, (time.thread_time() - start) / batch)
    return 1e6 * best


def hot_phases(sc: scenario_mod.Scenario, robot: int = 1) -> dict[str, float]:
    """What robot ``robot``'s period does, hot: decode its two neighbours' estimates and its pose ("mail"),
    the step, and the encoding of its command and estimate (the puts and the record writes left out)."""
    n, dim, idx = sc.n_agents, sc.dim, robot - 1
    work = RobotStepWork(sc, robot)
    rng = np.random.default_rng(0)
    xhat = rng.random((n, dim))
    est = {j: wire.encode_estimate(j, 10, 0.5, 0, rng.random((n, dim)), None) for j in ring_neighbours(n)[robot]}
    pose = wire.encode_poses(10, 0.5, rng.random((n, dim)), np.zeros(n))[idx]
    desired = work.desired(10)
    got = [work.decode_estimate(j, payload).array for j, payload in est.items()]
    _, measured = work.decode_pose(pose)

    def mail() -> None:
        for j, payload in est.items():
            work.decode_estimate(j, payload, last_step=9)
        work.decode_pose(pose)

    _, u = work.step(xhat, got, measured, desired)
    return {"mail": hot_us(mail),
            "step": hot_us(lambda: work.step(xhat, got, measured, desired)),
            "cmd": hot_us(lambda: work.encode_cmd(10, u)),
            "estimate": hot_us(lambda: work.encode_estimate(11, xhat))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="robots in the ring")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of the run")
    args = ap.parse_args(argv)
    if args.n < 3 or args.duration <= 0:
        ap.error("--n must be >= 3 and --duration > 0")
    print("\n".join(["# zenoh-formation: a real-time robot's period, phase by phase", "", *machine_header()]),
          flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_phases_"))
    path = tmp / f"ring{args.n}.toml"
    path.write_text(runtime_ring_text(args.n, args.duration))
    sc = scenario_mod.load(path)
    os.environ[phases.ENV] = "1"  # the run's children inherit it
    r = br.run_once(f"ring {args.n}", str(path), sc, "real", tmp / "run", br.realtime_timeout(args.n),
                    f"phases/{uuid.uuid4().hex[:8]}", watch=False, extra=["--links", "neighbours", "--no-export"])
    per_robot: list[dict[str, float]] = []
    for log in sorted((tmp / "run" / "logs").glob("agent_*.log")):
        for line in reversed(log.read_text().splitlines()):
            got = phases.parse_line(line)
            if got is not None:
                per_robot.append(got)
                break
    if not per_robot:
        print(f"\nno robot logged its phases ({r.brief or r.error[:200]}); the run is in {tmp / 'run'}")
        return 1
    hot = hot_phases(sc)
    missed = br.missed_pct(r)
    print(f"\nRing of {args.n} at {1 / br.DT_S:g} Hz for {args.duration:g} s, point robots, links `neighbours`: "
          f"{len(per_robot)} robots, {statistics.median(p['periods'] for p in per_robot):.0f} periods each "
          f"(median), {fmt(missed)} % of the periods missed.\n")
    print("| phase | in the run, us a period (median of the robots) | range | hot, us | run / hot |")
    print("|---|---:|---:|---:|---:|")
    hot_of = {"wake+mail": hot["mail"], "step": hot["step"], "cmd": hot["cmd"], "estimate": hot["estimate"]}
    for name in (*REALTIME_PHASES, "all"):
        values = [p[name] for p in per_robot if name in p]
        if not values:
            continue
        med = statistics.median(values)
        h = hot_of.get(name) if name != "all" else sum(hot.values())
        ratio = f"{med / h:.1f}" if h else "-"
        print(f"| {name} | {med:.1f} | {min(values):.1f}-{max(values):.1f} | "
              f"{'-' if h is None else f'{h:.1f}'} | {ratio} |")
    print("\nHot leaves out the sleep's system call, draining the rings, the puts and the record writes "
          "(they need Zenoh and a file), so the ratios of `wake+mail`, `cmd` and `estimate` overstate the "
          "cold factor; `step` has no such part.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
