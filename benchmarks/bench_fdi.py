"""What fault detection costs: one robot's step, the simulator, lockstep runs and real-time robot CPU, FDI off vs on.

A script that prints Markdown tables, not a test::

    python -m benchmarks.bench_fdi               # 3 pairs of runs per case (about 6 minutes)
    python -m benchmarks.bench_fdi --repeats 1   # one pair

1. One robot's step in a process (``agents.node.Agent.advance`` without its
   Zenoh: :func:`agents.fdi.agent_fdi_step` after ``Detector.enter``) against
   the plain step (``agents.observer.agent_step``), N = 5 .. 1000 robots on a
   ring, n = 2: best of 7 repeats of 2,000 steps.
2. The reference simulator on the paper's scenario, ``[fdi]`` off, ``report``
   and ``exclude`` (a robot stuck at 18 s).
3. ``formation run --clock sim`` (lockstep) and ``--clock real`` (20 Hz) of
   the paper's scenario with point robots, ``--fdi off`` and ``--fdi report``
   alternating (off, on, off, on, ...) so that a drift of the shared machine
   hits both alike: steps/s, and each robot's CPU per second of run.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import shutil
import statistics
import sys
import tempfile
import timeit
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from agents.controller import Desired, Gains
from agents.fdi import ArmClock, Detector, agent_fdi_step, all_up
from agents.observer import agent_step, sum_neighbours
from benchmarks._common import machine_header, ring_edges
from benchmarks.bench_runtime import RunResult, run_once, run_timeout
from experiment import scenario as scenario_mod
from experiment.scenario import Scenario, dumps, parse
from formation.sim import simulator as sim

SIZES = (5, 20, 100, 1000)


def _best_us(fn: object, number: int = 2000, repeat: int = 7) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6  # type: ignore[arg-type]


def _fdi_step(x: np.ndarray, nb: list[np.ndarray], y: np.ndarray, des: Desired, gains: Gains, sc: Scenario,
              det: Detector, arm: ArmClock, up: np.ndarray) -> Callable[[], object]:
    """What ``Agent.advance`` computes at a step with FDI on (no exclusions, nothing carried), as a callable."""
    k = [0]

    def step() -> None:
        k[0] += 1
        det.enter(k[0])
        agent_fdi_step(det, k[0], x, sum_neighbours(x, nb), len(nb), 0, y, des, lambda _ex, _k: des, gains, sc.dt,
                       up, arm.judging(k[0], sc.fdi.arm_after))

    return step


def step_table() -> list[str]:
    """One robot's step with and without the detector (module docstring, 1)."""
    lines = ["### One robot's step in a process (n = 2, ring: 2 neighbours; best of 7 x 2,000 steps)", "",
             "| N | plain step us | with FDI us | FDI adds us | ratio |", "|---:|---:|---:|---:|---:|"]
    rng = np.random.default_rng(0)
    for n in SIZES:
        doc = copy.deepcopy(scenario_mod.load("paper").raw)
        doc.update(n_agents=n, topology={"edges": ring_edges(n)},
                   initial={"random_box": [[0.0, 0.0], [3.0, 3.0]]})
        doc["fdi"].pop("horizon")  # the default follows the ring's diameter
        sc = parse(doc, f"ring {n}")
        des = sc.desired(sc.times())
        gains: Gains = sc.gains
        x = rng.normal(size=(n, 2))
        nb = [rng.normal(size=(n, 2)), rng.normal(size=(n, 2))]
        y = rng.normal(size=2)
        det = Detector(sc.fdi, n, 2, [0], sc.dt)
        arm = ArmClock(sc.schedule, sc.dt)
        up = all_up(n)
        a = _best_us(lambda: agent_step(x, nb, 0, y, des.at(500), gains, sc.dt))  # noqa: B023 - called here
        b = _best_us(_fdi_step(x, nb, y, des.at(500), gains, sc, det, arm, up))
        lines.append(f"| {n} | {a:.1f} | {b:.1f} | {b - a:.1f} | {b / a:.2f}x |")
    return lines


def sim_table() -> list[str]:
    """The reference simulator, paper scenario (module docstring, 2)."""
    paper = scenario_mod.load("paper")
    cases = [("off", paper.with_fdi("off")), ("report", paper)]
    doc = copy.deepcopy(paper.raw)
    doc["actuator_faults"] = [{"agent": 3, "start": 18.0, "kind": "stuck"}]
    doc["fdi"]["action"] = "exclude"
    cases.append(("exclude, robot 3 stuck at 18 s", parse(doc, "paper + stuck")))
    lines = ["### The reference simulator (paper, 1200 steps; best of 5)", "",
             "| fault detection | wall s | steps/s |", "|---|---:|---:|"]
    for label, sc in cases:
        best = min(timeit.repeat(lambda sc=sc: sim.run_fdi(sc), number=1, repeat=5))
        lines.append(f"| {label} | {best:.3f} | {sc.n_steps / best:,.0f} |")
    return lines


def _robot_cpu_ms_per_s(r: RunResult) -> float:
    """The median robot's CPU per second of run [ms/s] (its exit line's CPU over the run's span)."""
    span = r.run_s
    cpu = [p.cpu_s for p in r.robots]
    return statistics.median(cpu) / span * 1e3 if cpu and span and not math.isnan(span) else math.nan


def _spread(values: list[float], fmt: str) -> str:
    vals = [v for v in values if not math.isnan(v)]
    if not vals:
        return "-"
    return f"{statistics.median(vals):{fmt}} ({min(vals):{fmt}}-{max(vals):{fmt}})"


def runtime_tables(repeats: int) -> tuple[list[str], list[str]]:
    """Lockstep and real-time runs, FDI off and on, alternating (module docstring, 3)."""
    paper = scenario_mod.load("paper")
    tmp = Path(tempfile.mkdtemp(prefix="bench_fdi_"))
    rows: dict[tuple[str, str], list[RunResult]] = {}
    failures: list[str] = []
    try:
        for clock in ("sim", "real"):
            for k in range(repeats):
                for fdi in ("off", "report"):
                    sc = paper.with_fdi(fdi)
                    sc = replace(sc, world=replace(sc.world, robot="point"))
                    spec = tmp / f"paper_{fdi}.toml"
                    spec.write_text(dumps(sc.raw) if fdi == "off" else sc.text)
                    out = tmp / f"{clock}_{k}_{fdi}"
                    print(f"<!-- paper, {clock} clock, fdi {fdi}, repeat {k + 1}, load {os.getloadavg()[0]:.2f} -->",
                          file=sys.stderr, flush=True)
                    r = run_once("paper", str(spec), sc, clock, out, run_timeout(sc, clock),
                                 f"bench-fdi-{os.getpid()}/{clock}{k}{fdi}")
                    if not r.ok:
                        failures.append(f"{clock} repeat {k + 1}, fdi {fdi}: {r.brief}")
                    rows.setdefault((clock, fdi), []).append(r)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lines = ["### Lockstep (`formation run --clock sim`, paper, point robots, 1200 steps)", "",
             "| fault detection | runs | steps/s, median (range) | robot CPU ms per step (median robot) |",
             "|---|---|---|---|"]
    for fdi in ("off", "report"):
        rs = rows.get(("sim", fdi), [])
        per_step = [_robot_cpu_ms_per_s(r) / r.steps_per_s for r in rs]
        lines.append(f"| {fdi} | {len(rs)} | {_spread([r.steps_per_s for r in rs], '.0f')} | "
                     f"{_spread(per_step, '.3f')} |")
    off, on = (statistics.median([r.steps_per_s for r in rows.get(("sim", v), [])] or [math.nan])
               for v in ("off", "report"))
    lines += ["", f"Ratio on / off of the median steps/s: {on / off:.3f}." if off and not math.isnan(on) else ""]
    rt = ["### Real time at 20 Hz (`formation run --clock real`, paper, point robots, 60 s)", "",
          "| fault detection | runs | robot CPU ms/s (median robot), median (range) | missed deadlines |",
          "|---|---|---|---|"]
    for fdi in ("off", "report"):
        rs = rows.get(("real", fdi), [])
        missed = [sum(v.get("counters", {}).get("deadline_missed", 0) for v in r.status.values()) for r in rs]
        rt.append(f"| {fdi} | {len(rs)} | {_spread([_robot_cpu_ms_per_s(r) for r in rs], '.1f')} | "
                  f"{', '.join(map(str, missed))} |")
    off, on = (statistics.median([_robot_cpu_ms_per_s(r) for r in rows.get(("real", v), [])] or [math.nan])
               for v in ("off", "report"))
    rt += ["", f"Ratio on / off of the median robot CPU: {on / off:.3f}." if off and not math.isnan(on) else ""]
    if failures:
        rt += ["", "Failures:", *(f"- {f}" for f in failures)]
    return lines, rt


def main(repeats: int, skip_runs: bool = False) -> int:
    print("\n".join(["# What fault detection costs", "", *machine_header()]), flush=True)
    print("\n".join(["", *step_table()]), flush=True)
    print("\n".join(["", *sim_table()]), flush=True)
    if not skip_runs:
        lock, real = runtime_tables(repeats)
        print("\n".join(["", *lock, "", *real, ""]), flush=True)
        return 1 if any(line.startswith("Failures") for line in real) else 0
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each case with and without FDI")
    parser.add_argument("--no-runs", action="store_true", help="only the step and simulator tables")
    args = parser.parse_args()
    sys.exit(main(args.repeats, args.no_runs))
