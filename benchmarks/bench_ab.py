"""The 20 Hz scale try of ``bench_runtime.py`` at one N, alternating between checkouts: a table.

A script that prints Markdown, not a test::

    python -m benchmarks.bench_ab --n 45 --rounds 3 --repo before=../old-checkout --repo after=.

One bisection of ``bench_runtime.py --scale`` tries each N once, and a 20 s
try on a shared 2-core machine is noisy (the same code held N = 40 and then
only 19 within an hour here). To tell whether a change moved the scale
figure, run the same N on each checkout in turn, the order reversed every
round (A B C, C B A, ...), so that a slow minute of the machine falls on
every side alike. Each try is :func:`benchmarks.bench_runtime.runtime_scale_try`
(``formation run --clock real --robot point --links neighbours`` on a ring of
N at 20 Hz for 20 s) with ``cwd`` the checkout, so ``python -m formation`` runs
that checkout's code. A try holds when < 1 % of the robots' periods are missed,
every tick is recorded and no tick gap exceeds 2 dt.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from benchmarks import bench_runtime as br
from benchmarks._common import fmt, machine_header


def _checkout(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"--repo {text!r}: expected LABEL=PATH")
    root = Path(path).resolve()
    if not (root / "formation" / "__main__.py").is_file():
        raise argparse.ArgumentTypeError(f"--repo {text!r}: {root} is not a zenoh-formation checkout")
    return label, root


def order(labels: list[str], round_: int) -> list[str]:
    """The checkouts of a round: as given in even rounds, reversed in odd ones."""
    return labels if round_ % 2 == 0 else labels[::-1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, required=True, help="robots in the ring")
    ap.add_argument("--rounds", type=int, default=3, help="tries of each checkout")
    ap.add_argument("--repo", type=_checkout, action="append", required=True, metavar="LABEL=PATH",
                    help="a checkout to measure (repeat; at least two)")
    args = ap.parse_args(argv)
    if args.n < 2 or args.rounds < 1:
        ap.error("--n must be >= 2 and --rounds >= 1")
    repos = dict(args.repo)
    if len(repos) < 2:
        ap.error("give at least two --repo LABEL=PATH (distinct labels)")
    print("\n".join(["# zenoh-formation: 20 Hz scale try, alternating checkouts", "", *machine_header()]),
          flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ab_"))
    tries: dict[str, list[br.ScaleTry]] = {label: [] for label in repos}
    try:
        for r in range(args.rounds):
            for label in order(list(repos), r):
                br.REPO = repos[label]
                got = br.runtime_scale_try(args.n, tmp, f"ab{r}{label}")
                tries[label].append(got)
                print(f"<!-- round {r + 1} {label}: {'holds' if got.holds else 'does not hold'} (missed "
                      f"{fmt(got.missed_pct)} %, longest tick gap {fmt(got.max_gap_ms, '.0f')} ms) -->",
                      file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nRing of {args.n} at {1 / br.DT_S:g} Hz for {br.SCALE_S:g} s, {args.rounds} rounds, order reversed "
          "every round.\n")
    print("| checkout | missed % per try | longest tick gap ms | holds |")
    print("|---|---|---|---:|")
    for label, got in tries.items():
        missed = ", ".join(fmt(t.missed_pct) for t in got)
        gaps = ", ".join(fmt(t.max_gap_ms, ".0f") for t in got)
        print(f"| {label} ({repos[label]}) | {missed} | {gaps} | {sum(t.holds for t in got)} of {len(got)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
