"""What secure mode costs: ``formation run`` over TLS with access control against plain TCP, in one invocation.

A script that prints Markdown tables, not a test::

    python -m benchmarks.bench_security                # N = 5 and 20, 2 pairs each (about 5 minutes)
    python -m benchmarks.bench_security --repeats 1 --sizes 5

Every case runs the ring scenario of ``bench_runtime`` (point robots, dt =
0.05 s) once with ``--secure DIR`` (mutual TLS, every process its own
access-control list) and once without, alternating (tcp, tls, tcp, tls, ...)
so a drift of the shared machine hits both alike: lockstep for 1000 steps
(steps/s) and real time at 20 Hz for 20 s (estimate latency p50/p99 over
every robot, missed deadlines, the tree's CPU per second of run).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

from benchmarks._common import machine_header, median, runtime_ring_text, spread
from benchmarks.bench_runtime import (
    DT_S,
    RunResult,
    latencies_ms,
    missed_pct,
    run_once,
    run_timeout,
)
from experiment import scenario as scenario_mod
from formation.deploy.certs import mint

LOCKSTEP_STEPS = 1000
REALTIME_S = 20.0


def main(sizes: list[int], repeats: int) -> int:
    print("\n".join(["# Secure mode (mutual TLS + access control) against plain TCP", "", *machine_header()]),
          flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_security_"))
    rows: dict[tuple[str, int, bool], list[RunResult]] = {}
    failures: list[str] = []
    for clock, seconds in (("sim", LOCKSTEP_STEPS * DT_S), ("real", REALTIME_S)):
        for n in sizes:
            path = tmp / f"ring{n}_{clock}.toml"
            path.write_text(runtime_ring_text(n, seconds))
            sc = scenario_mod.load(path)
            certs = tmp / f"certs{n}"
            if not certs.exists():
                mint(certs, n)
            for k in range(repeats):
                for tls in (False, True):
                    label = f"ring {n} {clock} {'tls' if tls else 'tcp'} #{k + 1}"
                    print(f"<!-- {label}, load {os.getloadavg()[0]:.2f} -->", file=sys.stderr, flush=True)
                    r = run_once(label, str(path), sc, clock, tmp / label.replace(" ", "_").replace("#", ""),
                                 run_timeout(sc, clock), f"bench-sec-{os.getpid()}/{clock}{n}{k}{int(tls)}",
                                 extra=["--secure", str(certs)] if tls else [])
                    if not r.ok:
                        failures.append(f"{label}: {r.brief}")
                    rows.setdefault((clock, n, tls), []).append(r)

    lines = ["", f"### Lockstep (`formation run --clock sim`, ring, point robots, {LOCKSTEP_STEPS} steps)", "",
             "| N | links | runs | steps/s, median (range) | tls / tcp |", "|---|---|---|---|---|"]
    for n in sizes:
        med = {}
        for tls in (False, True):
            rs = rows.get(("sim", n, tls), [])
            med[tls] = median([r.steps_per_s for r in rs])
            ratio = f"{med[True] / med[False]:.3f}" if tls and med[False] and not math.isnan(med[True]) else ""
            lines.append(f"| {n} | {'TLS + ACL' if tls else 'TCP'} | {len(rs)} | "
                         f"{spread([r.steps_per_s for r in rs], '.0f')} | {ratio} |")
    lines += ["", f"### Real time at 20 Hz (`formation run --clock real`, ring, point robots, {REALTIME_S:g} s)", "",
              "| N | links | runs | estimate latency p50 [ms] | p99 [ms] | missed deadlines [%] | "
              "CPU of the tree [% of a core] |", "|---|---|---|---|---|---|---|"]
    for n in sizes:
        for tls in (False, True):
            rs = rows.get(("real", n, tls), [])
            p50 = [median(latencies_ms(r)[0]) for r in rs]
            p99 = [max(latencies_ms(r)[1], default=math.nan) for r in rs]
            cpu = [100.0 * r.tree_cpu_s / r.wall_s for r in rs]
            lines.append(f"| {n} | {'TLS + ACL' if tls else 'TCP'} | {len(rs)} | {spread(p50, '.2f')} | "
                         f"{spread(p99, '.2f')} | {spread([missed_pct(r) for r in rs], '.2f')} | "
                         f"{spread(cpu, '.0f')} |")
    lines += ["", "p50 is the median over robots of each robot's p50; p99 the worst robot's p99; the tree's CPU "
              "is the orchestrator's and every child's, over the wall time from launch to exit.", ""]
    if failures:
        lines += ["Failures:", *(f"- {f}" for f in failures), ""]
    print("\n".join(lines), flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if failures else 0


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers like 5,20") from None
    if not sizes or min(sizes) < 3:
        raise argparse.ArgumentTypeError("sizes must be integers >= 3 (a ring)")
    return sizes


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=_sizes, default=[5, 20], help="team sizes (default 5,20)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each case over TLS and over TCP")
    args = parser.parse_args()
    sys.exit(main(args.sizes, args.repeats))
