"""How fast ``formation sweep`` runs cases: a local process pool of 1 and 2 and a Dask LocalCluster of 2 workers.

A script that prints a Markdown table, not a test::

    python -m benchmarks.bench_sweep            # 8 cases of the paper's experiment per engine
    python -m benchmarks.bench_sweep --cases 4

The cases are the paper's scenario (reference simulator, its [fdi] reporting,
a link drop and robot 3 stuck, so the twin and the fault windows are computed
too) over seeds; each engine sweeps the same grid into its own directory.
Cases per second is cases / wall time of the whole sweep, start-up of the
pool or cluster included (the LocalCluster's own start is shown apart).
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import machine_header
from experiment.scenario import dumps, load
from formation.studies import sweep as sw


def main(cases: int) -> int:
    print("\n".join(["# formation sweep: cases per second", "", *machine_header(), ""]), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    doc = copy.deepcopy(load("paper").raw)
    doc["faults"] = [{"link": [1, 2], "start": 10.0, "end": 15.0, "kind": "drop"}]
    doc["actuator_faults"] = [{"agent": 3, "start": 18.0, "kind": "stuck"}]
    spec = tmp / "paper_faults.toml"
    spec.write_text(dumps(doc))
    seeds = list(range(1, cases + 1))
    lines = [f"{cases} cases: the paper's experiment (1200 steps, a link drop, robot 3 stuck at 18 s, FDI reporting) "
             "over seeds, each case with its fault-free twin.", "",
             "| engine | wall s | cases/s | start-up s |", "|---|---:|---:|---:|"]
    for jobs in (1, 2):
        t0 = time.perf_counter()
        r = sw.sweep(str(spec), tmp / f"pool{jobs}", [], seeds, jobs=jobs, figures=False)
        wall = time.perf_counter() - t0
        lines.append(f"| process pool, --jobs {jobs} | {wall:.1f} | {len(r.rows) / wall:.2f} | - |")
    try:
        import distributed
    except ImportError:
        lines.append("| Dask LocalCluster | - | - | - (dask not installed: pip install -e '.[sweep]') |")
    else:
        t0 = time.perf_counter()
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=None, silence_logs=40) as cluster:
            up = time.perf_counter() - t0
            t1 = time.perf_counter()
            r = sw.sweep(str(spec), tmp / "dask", [], seeds, scheduler=cluster.scheduler_address, figures=False)
            wall = time.perf_counter() - t1
        lines.append(f"| Dask LocalCluster, 2 workers | {wall:.1f} | {len(r.rows) / wall:.2f} | {up:.1f} |")
    print("\n".join(lines), flush=True)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=8, help="cases per engine")
    sys.exit(main(parser.parse_args().cases))
