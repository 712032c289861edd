"""What the orchestrator takes in while a run goes, and what merging the records costs: a table.

A script that prints Markdown, not a test::

    python -m benchmarks.bench_records                      # N = 5, 20, 50, 100, lockstep, then 20 Hz at N = 50
    python -m benchmarks.bench_records --sizes 5,20 --realtime none
    python -m benchmarks.bench_records --repo ../old-checkout  # the same figures of another checkout (before/after)

Each case is one ``formation run`` of the ring scenario of ``bench_runtime.py``
(point robots, ``--links neighbours``), started the same way
(:func:`benchmarks.bench_runtime.run_once`, with ``cwd`` the checkout measured,
so ``python -m formation`` runs that checkout's code). Columns:

* **bytes/s into the orchestrator**: the payload bytes per second of the keys
  the orchestrator subscribes to while the run goes, counted in the run's
  recording between its first and last tick. A checkout that records centrally
  (no ``DIR/records``) subscribes to ``<ns>/**``: every message; one with local
  records takes the ticks, the truth and FDI events (the estimates only while a
  Foxglove live view shows them; the panel's status rounds are not counted: a
  lockstep run without a panel has none).
* **orchestrator CPU ms/step** and **ms/s**: its CPU between the first and last
  tick (``/proc``), per step and per second.
* **steps/s**: lockstep speed (the ticks' rate).
* **merge s**: the time :func:`bus.records.merge_records` takes for the run's
  records, re-run here on the same files (what the orchestrator adds at the end).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import uuid
from pathlib import Path

from benchmarks import bench_runtime as br
from benchmarks._common import cell, fmt, machine_header, runtime_ring_text
from bus import keys
from bus.recording import read_recording
from bus.records import merge_records, record_files
from experiment import scenario as scenario_mod

SIZES = (5, 20, 50, 100)
LOCKSTEP_STEPS = 1000  # N <= 20 (a run of a few seconds: the CPU is sampled every 0.2 s)
LOCKSTEP_STEPS_LARGE = 300
REALTIME_N = 50
REALTIME_S = 20.0


def ingress(run_dir: Path, ns: str) -> tuple[float, str]:
    """Payload bytes per second into the orchestrator between the first and last tick, and which rule."""
    central = not (run_dir / "records").is_dir()
    thin = {keys.tick_key(ns), keys.truth_key(ns)}
    ticks: list[int] = []
    taken: list[tuple[int, int]] = []
    for m in read_recording(run_dir / "recording.mcap"):
        if m.key == keys.tick_key(ns):
            ticks.append(m.log_time_ns)
        if central or m.key in thin or m.key.endswith("/fdi"):
            taken.append((m.log_time_ns, len(m.payload)))
    if len(ticks) < 2:
        return math.nan, "central" if central else "thin"
    a, b = ticks[0], ticks[-1]
    return sum(n for t, n in taken if a <= t <= b) / ((b - a) / 1e9), "everything (central)" if central else \
        "ticks, truth, fdi (local records)"


def merge_time(run_dir: Path) -> float | None:
    sources = record_files(run_dir / "records")
    if not sources:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        merge_records(sources, Path(tmp) / "m.mcap")
        return time.perf_counter() - t


def case(n: int, clock: str, tmp: Path, label: str) -> list[str]:
    steps = LOCKSTEP_STEPS if n <= 20 else LOCKSTEP_STEPS_LARGE
    duration = (steps * br.DT_S) if clock == "sim" else REALTIME_S
    text = runtime_ring_text(n, duration)
    path = tmp / f"ring{n}-{clock}.toml"
    path.write_text(text)
    sc = scenario_mod.load(str(path))
    ns = f"bench{uuid.uuid4().hex[:8]}"
    out = tmp / f"run-{n}-{clock}"
    res = br.run_once(f"ring {n}", str(path), sc, clock, out, br.run_timeout(sc, clock), ns, watch=False)
    if not res.ok:
        return [f"| {label} | {n} | {clock} | failed: {cell(res.brief)} | | | | | |"]
    rate, rule = ingress(out, ns)
    orch = res.cpu_per_s.get("orchestrator", math.nan)
    sps = res.steps_per_s
    merge = merge_time(out)
    missed = br.missed_pct(res) if clock == "real" else None
    return [f"| {label} | {n} | {clock} | {rate / 1e3:.1f} | {rule} | {1e3 * orch / sps:.2f} | {1e3 * orch:.0f} | "
            f"{sps:.1f} | {fmt(missed)} | {fmt(merge, '.2f')} |"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="lockstep team sizes (comma separated)")
    ap.add_argument("--realtime", default=str(REALTIME_N),
                    help=f"the 20 Hz case's N, or 'none' (default {REALTIME_N})")
    ap.add_argument("--repo", type=Path, default=br.REPO, help="the checkout whose `formation run` is measured")
    ap.add_argument("--label", default=None, help="the first column (default: the checkout's directory name)")
    args = ap.parse_args()
    br.REPO = args.repo.resolve()
    br.LINKS = "neighbours"
    label = args.label or br.REPO.name
    print("\n".join(machine_header()))
    print()
    print("| checkout | N | clock | kB/s into the orchestrator | what it takes | orchestrator CPU ms/step | "
          "ms/s | steps/s | missed % | merge s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="bench-records-") as tmp:
        for n in [int(x) for x in args.sizes.split(",") if x]:
            print("\n".join(case(n, "sim", Path(tmp), label)), flush=True)
        if args.realtime != "none":
            print("\n".join(case(int(args.realtime), "real", Path(tmp), label)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
