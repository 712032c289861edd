"""Core benchmarks: one robot's observer-controller step, and the reference simulator.

A script that prints Markdown tables, not a test::

    python -m benchmarks.bench_core            # full run (about a minute)
    python -m benchmarks.bench_core --quick    # smoke run (a few seconds)
    python -m benchmarks.bench_core --profile  # also cProfile the N = 100 simulation

See ``benchmarks/README.md`` for what each column means.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import math
import pstats
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from agents.controller import Desired
from agents.observer import agent_step
from agents.references import CirclePath, OffsetFormation, circle_offsets, desired
from agents.tasks import FloatArray
from benchmarks._common import DIM, DT_S, GAINS, machine_header, ring_scenario_text
from benchmarks._dense import DenseAgentStep
from experiment import scenario as scenario_mod
from formation.sim.simulator import simulate

AGREEMENT_TOL = 1e-9  # max |fast - dense| allowed before timing

FULL_SIZES = (5, 10, 20, 50, 100, 200, 500, 1000)
QUICK_SIZES = (5, 100, 500)

TARGET_STEP_N = 1000
TARGET_STEP_US = 100.0
TARGET_SPEEDUP = 100.0
TARGET_SIM_N = 100
TARGET_SIM_STEPS = 6000
TARGET_SIM_S = 3.0


class BenchmarkError(RuntimeError):
    """The fast and dense implementations disagree: the timings would be meaningless."""


# ----------------------------------------------------------------------------- timing
@dataclass(frozen=True)
class Timing:
    """Per-call times over ``reps`` repetitions of ``number`` calls each [us]."""

    median_us: float
    p90_us: float
    reps: int
    number: int


def time_pair(fast: Callable[[], object], slow: Callable[[], object], budget_s: float,
              min_batch_s: float = 0.02, min_reps: int = 15, max_reps: int = 2000) -> tuple[Timing, Timing]:
    """timeit-style per-call times [us] of two functions, their batches alternating.

    Each function is warmed up and given a batch size (enough calls for
    ``min_batch_s``); then every repetition times one batch of each and records
    the mean call time of the batch. Medians and 90th percentiles are over
    repetitions. Alternating puts both medians in the same stretch of time: a
    slow phase of this shared VM (Python-bound code sometimes runs ~2x slower
    for seconds) hits both sides of the speed-up instead of one.
    """
    numbers, singles = [], []
    for fn in (fast, slow):
        for _ in range(3):  # warm-up: caches, lazy imports, allocator
            fn()
        start = time.perf_counter_ns()
        fn()
        single_ns = max(time.perf_counter_ns() - start, 1)
        numbers.append(max(1, math.ceil(min_batch_s * 1e9 / single_ns)))
        singles.append(single_ns)
    per_rep_ns = sum(n * t for n, t in zip(numbers, singles, strict=True))
    reps = int(min(max_reps, max(min_reps, budget_s * 1e9 / per_rep_ns)))
    per_call = np.empty((2, reps))
    for r in range(reps):
        for side, (fn, number) in enumerate(zip((fast, slow), numbers, strict=True)):
            start = time.perf_counter_ns()
            for _ in range(number):
                fn()
            per_call[side, r] = (time.perf_counter_ns() - start) / number
    a, b = (Timing(float(np.median(row)) / 1e3, float(np.percentile(row, 90)) / 1e3, reps, number)
            for row, number in zip(per_call, numbers, strict=True))
    return a, b


# ----------------------------------------------------------------------------- agent step
@dataclass(frozen=True)
class StepRow:
    n_agents: int
    fast: Timing
    dense: Timing
    max_diff: float

    @property
    def speedup(self) -> float:
        return self.dense.median_us / self.fast.median_us


def step_inputs(n_agents: int, seed: int = 0) -> tuple[FloatArray, list[FloatArray], int, FloatArray, Desired]:
    """One robot's inputs in a ring: its estimate, its two neighbours' estimates, its index, its position.

    The centroid moves on a circle and the formation rotates, so every desired
    term and derivative is non-zero and the agreement check covers all of them.
    """
    rng = np.random.default_rng(seed)
    estimate = rng.uniform(-2.0, 2.0, (n_agents, DIM))
    neighbours = [estimate + rng.normal(0.0, 0.1, estimate.shape) for _ in range(2)]
    index = n_agents // 2
    measured = estimate[index] + rng.normal(0.0, 0.1, DIM)
    des = desired(CirclePath((1.0, 1.0), 1.0, 60.0),
                  OffsetFormation(circle_offsets(n_agents, 1.0, DIM), 0.1, 0.0), 3.0)
    return estimate, neighbours, index, measured, des


def bench_one_size(n_agents: int, budget_s: float) -> StepRow:
    """Check that fast and dense agree at ``n_agents``, then time both."""
    estimate, neighbours, index, measured, des = step_inputs(n_agents)
    dense = DenseAgentStep(n_agents, DIM, index)  # J1, J2, pinv(J2), Pi_i: not timed

    fast_next, fast_cmd = agent_step(estimate, neighbours, index, measured, des, GAINS, DT_S)
    dense_next, dense_cmd = dense.step(estimate, neighbours, measured, des, GAINS, DT_S)
    diff = max(float(np.abs(fast_next - dense_next).max()), float(np.abs(fast_cmd - dense_cmd).max()))
    if not diff <= AGREEMENT_TOL:
        raise BenchmarkError(f"N={n_agents}: fast and dense steps differ by {diff:.3g} > {AGREEMENT_TOL:g}")

    fast, slow = time_pair(lambda: agent_step(estimate, neighbours, index, measured, des, GAINS, DT_S),
                           lambda: dense.step(estimate, neighbours, measured, des, GAINS, DT_S), 2 * budget_s)
    return StepRow(n_agents, fast, slow, diff)


def bench_agent_step(sizes: Sequence[int], budget_s: float) -> list[StepRow]:
    return [bench_one_size(n, budget_s) for n in sizes]


def step_table(rows: Sequence[StepRow]) -> list[str]:
    out = [
        f"## One robot's observer+controller step (n = {DIM}, ring: 2 neighbours)",
        "",
        "| N | fast median us | fast p90 us | dense median us | speed-up |",
        "|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        out.append(f"| {r.n_agents} | {r.fast.median_us:.1f} | {r.fast.p90_us:.1f} | "
                   f"{r.dense.median_us:.1f} | {r.speedup:.1f}x |")
    worst = max(r.max_diff for r in rows)
    out += ["", f"Dense and fast agree before timing: max |difference| of next estimate and command "
                f"= {worst:.1e} (tolerance {AGREEMENT_TOL:g}).", ""]
    at = next((r for r in rows if r.n_agents == TARGET_STEP_N), None)
    if at is None:
        out.append(f"- Targets at N = {TARGET_STEP_N}: not measured in this run.")
    else:
        out.append(f"- Target: one robot's step at N = {TARGET_STEP_N} in <= {TARGET_STEP_US:g} us: "
                   f"{_verdict(at.fast.median_us <= TARGET_STEP_US)} (median {at.fast.median_us:.1f} us, "
                   f"p90 {at.fast.p90_us:.1f} us)")
        out.append(f"- Target: >= {TARGET_SPEEDUP:g}x faster than dense at N = {TARGET_STEP_N}: "
                   f"{_verdict(at.speedup >= TARGET_SPEEDUP)} ({at.speedup:.1f}x)")
    out.append("")
    return out


# ----------------------------------------------------------------------------- simulator
def ring_scenario(n_agents: int, duration_s: float = 300.0) -> scenario_mod.Scenario:
    """Ring 1-2-...-N-1, static centroid, circle formation, robots in a random box."""
    radius_m = max(0.3, 0.05 * n_agents)  # keep neighbours ~0.3 m apart
    text = ring_scenario_text(n_agents, duration_s, radius_m, 2 * radius_m, f"bench-ring-{n_agents}")
    return scenario_mod.loads(text, f"<bench ring N={n_agents}>")


@dataclass(frozen=True)
class SimRow:
    label: str
    n_agents: int
    steps: int
    times_s: tuple[float, ...]

    @property
    def min_s(self) -> float:
        return min(self.times_s)

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s)


def bench_simulator(cases: Sequence[tuple[str, scenario_mod.Scenario]], reps: int) -> list[SimRow]:
    rows = []
    for label, sc in cases:
        times = []
        for _ in range(reps):
            start = time.perf_counter()
            simulate(sc)
            times.append(time.perf_counter() - start)
        rows.append(SimRow(label, sc.n_agents, sc.n_steps, tuple(times)))
    return rows


def sim_table(rows: Sequence[SimRow], reps: int) -> list[str]:
    out = [
        f"## Reference simulator wall time (formation.sim.simulator.simulate, dt = {DT_S} s, {reps} repetitions)",
        "",
        "| scenario | N | steps | min s | median s | steps/s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        out.append(f"| {r.label} | {r.n_agents} | {r.steps} | {r.min_s:.3f} | {r.median_s:.3f} | "
                   f"{r.steps / r.min_s:,.0f} |")
    out.append("")
    at = next((r for r in rows if r.n_agents == TARGET_SIM_N and r.steps == TARGET_SIM_STEPS), None)
    if at is None:
        out.append(f"- Target N = {TARGET_SIM_N}, {TARGET_SIM_STEPS} steps in <= {TARGET_SIM_S:g} s: "
                   "not measured in this run.")
    else:
        out.append(f"- Target: N = {TARGET_SIM_N}, {TARGET_SIM_STEPS} steps in <= {TARGET_SIM_S:g} s: "
                   f"{_verdict(at.min_s <= TARGET_SIM_S)} (min {at.min_s:.2f} s, median {at.median_s:.2f} s)")
    out.append("")
    return out


def profile_simulator(sc: scenario_mod.Scenario, top: int = 12) -> list[str]:
    """cProfile one simulation, the functions with the most own time first."""
    prof = cProfile.Profile()
    prof.enable()
    simulate(sc)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return [f"## cProfile: {sc.name}, {sc.n_steps} steps (sorted by own time)", "", "```",
            *[line for line in buf.getvalue().splitlines() if line.strip()], "```", ""]


# ----------------------------------------------------------------------------- main
def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**MISSED**"


def main(quick: bool = False, profile: bool = False) -> int:
    """Run every benchmark and print the Markdown report; returns the exit code."""
    lines = ["# zenoh-formation core benchmarks" + (" (--quick)" if quick else ""), "", *machine_header()]
    print("\n".join(lines), flush=True)

    sizes = QUICK_SIZES if quick else FULL_SIZES
    print("\n".join(step_table(bench_agent_step(sizes, budget_s=0.05 if quick else 0.6))), flush=True)

    reps = 1 if quick else 3
    if quick:
        cases = [("paper", scenario_mod.load("paper")), ("ring", ring_scenario(TARGET_SIM_N, 30.0))]
    else:
        cases = [("paper", scenario_mod.load("paper"))]
        cases += [("ring", ring_scenario(n)) for n in (20, 50, TARGET_SIM_N)]
    print("\n".join(sim_table(bench_simulator(cases, reps), reps)), flush=True)

    if profile:
        print("\n".join(profile_simulator(ring_scenario(TARGET_SIM_N, 30.0 if quick else 300.0))))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few sizes, few repetitions: a smoke run")
    parser.add_argument("--profile", action="store_true",
                        help="also cProfile the N = 100 ring simulation and print the top functions")
    args = parser.parse_args()
    sys.exit(main(quick=args.quick, profile=args.profile))
