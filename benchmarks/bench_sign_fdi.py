"""What signed FDI announcements cost (``--secure``, ``[fdi]`` beside the blocklist's quorum): Markdown tables.

    python -m benchmarks.bench_sign_fdi --before DIR      # DIR: a checkout without signed announcements
    python -m benchmarks.bench_sign_fdi --repeats 1       # the sizes and this checkout only

1. What an estimate of the paper's team (N = 5, n = 2) weighs with K announcements of A announcers, unsigned and
   signed (64 bytes a signature, one certificate of about 0.5 kB per announcer), in bytes.
2. The paper in lockstep under ``--secure`` (point robots, ``--fdi exclude``, ``[resilience]`` blocklist with
   ``authenticated = true``, robot 1 stuck from 20.5 s: every robot isolates it and its 5 announcements are
   signed, carried and checked to the end): the CPU of the whole ``formation run`` tree per step, median of
   ``--repeats`` runs each of this checkout and of ``--before`` (alternating, so a drift of the shared machine
   hits both alike).
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import machine_header, median
from bus import wire
from bus.security import AccusationSigner, TlsIdentity
from experiment.scenario import dumps, load, parse
from formation.deploy.certs import mint

REPO = Path(__file__).resolve().parent.parent
DURATION_S = 30.0


def sizes(d: Path) -> None:
    signers = {i: AccusationSigner(TlsIdentity(d, f"agent-{i}"), "bench") for i in range(1, 6)}
    print("\n## Estimate size (N = 5, n = 2, the fdi field's exq)\n")
    print("| announcements K | announcers A | unsigned [B] | signed [B] | added [B] |")
    print("|---:|---:|---:|---:|---:|")
    x = np.zeros((5, 2))
    for claims in ([], [(2, 1, 509)], [(2, 1, 509), (5, 1, 509)], [(a, 1, 493 + a) for a in range(1, 6)],
                   [(a, v, 400) for a in range(1, 6) for v in range(1, 6) if a != v]):
        fdi = wire.EstimateFdi(np.zeros(5), (), None, tuple(claims))
        plain = len(wire.encode_estimate(3, 500, 25.0, 0, x, fdi))
        announcers = sorted({a for a, _, _ in claims})
        signed = fdi._replace(sig=tuple(signers[a].sign(a, v, e, what="announcement") for a, v, e in claims),
                              certs=tuple((a, signers[a].certificate) for a in announcers))
        size = len(wire.encode_estimate(3, 500, 25.0, 0, x, signed))
        print(f"| {len(claims)} | {len(announcers)} | {plain} | {size} | {size - plain} |")


def run_cpu(repo: Path, spec: Path, certs: Path, out: Path) -> float:
    """CPU [s] of one ``formation run`` tree (the run and every process it spawned)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", f"bsf{os.getpid()}{time.time_ns()}",
           "--secure", str(certs)]
    proc = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))
    if proc.returncode != 0:
        raise SystemExit(f"{repo}: formation run failed: {proc.stderr[-500:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, default=None, help="a checkout without signed announcements")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print("\n".join(machine_header()))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        mint(d / "certs", 5)
        sizes(d / "certs")
        doc = copy.deepcopy(load("paper").raw)
        doc["duration"] = DURATION_S
        doc["fdi"]["action"] = "exclude"
        doc["actuator_faults"] = [{"agent": 1, "start": 20.5, "kind": "stuck"}]
        doc["resilience"] = {"mode": "blocklist", "authenticated": True}
        sc = parse(doc, "<bench>")
        spec = d / "paper-stuck.toml"
        spec.write_text(dumps(sc.raw))
        repos = [("after (this checkout)", REPO)] + ([("before", args.before)] if args.before else [])
        cpu: dict[str, list[float]] = {label: [] for label, _ in repos}
        for r in range(args.repeats):
            for label, repo in repos:
                cpu[label].append(run_cpu(repo, spec, d / "certs", d / f"run-{r}-{len(cpu[label])}-{label[:5]}"))
        steps = sc.n_steps + 1
        print(f"\n## The paper in lockstep, --secure, robot 1 stuck ({steps} steps, median of {args.repeats})\n")
        print("| code | tree CPU [s] | per step [ms] | runs [s] |")
        print("|---|---:|---:|---|")
        for label, _ in repos:
            m = median(cpu[label])
            print(f"| {label} | {m:.2f} | {m / steps * 1e3:.2f} | {', '.join(f'{v:.2f}' for v in cpu[label])} |")


if __name__ == "__main__":
    main()
