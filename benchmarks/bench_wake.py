"""What one robot step costs after the thread slept: the machine property under the real-time CPU figures.

A robot process at 20 Hz sleeps ~50 ms, wakes, and does one step's Python work:
decode its pose and two neighbours' estimates, run the observer-controller,
encode its command and its next estimate (the codec and maths of
``agents.node``, without Zenoh). This script times exactly that work in CPU
time of the thread (``time.thread_time_ns``), three ways:

* ``warm``: back to back, no sleep (what a micro-benchmark sees);
* ``after 50 ms sleep, idle machine``: what a real-time robot sees on a
  machine that is otherwise mostly idle (N = 5 at 20 Hz keeps it ~12 % busy);
* ``after 50 ms sleep, cores kept busy``: the same with one busy-looping
  process per core (``os.cpu_count()``) beside it.

On a virtual machine whose idle vCPUs are halted, the second can cost ~10 x
the first: the CPU time is charged to the woken thread, so it appears in every
process's CPU per second. A bare-Zenoh robot (``benchmarks/bare.py``) pays the
same per wake-up for far less work. Prints a Markdown table::

    python -m benchmarks.bench_wake            # about 30 s
    python -m benchmarks.bench_wake --quick    # a few seconds
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import time
from collections.abc import Callable

from benchmarks._common import RobotStepWork
from bus import wire
from experiment.scenario import load

SLEEP_S = 0.05  # one period at 20 Hz


def robot_step() -> Callable[[], None]:
    """One step of robot 1 of the paper's scenario (point robots), on messages encoded once."""
    sc = load("paper", robot="point")
    work = RobotStepWork(sc, 1)
    xhat = sc.initial_estimate_array()[0]
    desired = work.desired(5)
    estimates = [(j, wire.encode_estimate(j, 5, sc.time(5), 0, xhat)) for j in (2, 5)]
    pose = wire.encode_pose(1, 5, sc.time(5), [1.0, 2.0], 0.3)

    def step() -> None:
        nbrs = [work.decode_estimate(j, p, last_step=4).array for j, p in estimates]
        _, pos = work.decode_pose(pose)
        nxt, u = work.step(xhat, nbrs, pos, desired)
        work.encode_cmd(5, u)
        work.encode_estimate(6, nxt)

    return step


def _spin(stop: mp.synchronize.Event) -> None:  # type: ignore[name-defined]
    while not stop.is_set():
        for _ in range(10000):
            pass


def measure(step: Callable[[], None], count: int, sleep_s: float) -> list[float]:
    """CPU microseconds of the thread for each of ``count`` calls, each after ``sleep_s`` of sleep."""
    for _ in range(20):
        step()
    out = []
    for _ in range(count):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.thread_time_ns()
        step()
        out.append((time.thread_time_ns() - t0) / 1e3)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer samples (a few seconds)")
    args = p.parse_args()
    slept = 40 if args.quick else 200
    step = robot_step()
    rows = [("warm (back to back)", measure(step, 2000, 0.0))]
    rows.append((f"after {SLEEP_S * 1e3:.0f} ms sleep, idle machine", measure(step, slept, SLEEP_S)))
    stop = mp.get_context("spawn").Event()
    spinners = [mp.get_context("spawn").Process(target=_spin, args=(stop,), daemon=True)
                for _ in range(os.cpu_count() or 1)]
    for s in spinners:
        s.start()
    try:
        time.sleep(0.5)
        rows.append((f"after {SLEEP_S * 1e3:.0f} ms sleep, {len(spinners)} cores kept busy",
                     measure(step, slept, SLEEP_S)))
    finally:
        stop.set()
        for s in spinners:
            s.join(5)
    print(f"### One robot step's CPU time (paper scenario: decode pose + 2 estimates, agent_step, "
          f"encode command + estimate)\n\nMachine: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, load average "
          f"{' / '.join(f'{v:.2f}' for v in os.getloadavg())} at the end.\n")
    print("| when | samples | median us | p90 us | x warm |")
    print("|---|---:|---:|---:|---:|")
    warm = statistics.median(rows[0][1])
    for name, values in rows:
        values = sorted(values)
        med = statistics.median(values)
        print(f"| {name} | {len(values)} | {med:.1f} | {values[int(0.9 * (len(values) - 1))]:.1f} | "
              f"{med / warm:.1f} |")


if __name__ == "__main__":
    main()
