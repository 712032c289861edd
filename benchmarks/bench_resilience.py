"""What the trimmed (W-MSR) observer costs, and what it does against a lie: a script that prints Markdown tables.

    python -m benchmarks.bench_resilience            # about a minute
    python -m benchmarks.bench_resilience --quick    # fewer repeats

1. One robot's step as a robot process runs it: :func:`agents.observer.trimmed_agent_step` against the plain
   :func:`agents.observer.agent_step`, on circulant graphs of degree 2 (a ring) and 6 (the dense scenario's),
   N = 8 .. 200, n = 2: best of 7 repeats of 1,000 steps, and the ratio.
2. The same with the blocklist (``[resilience] mode = "blocklist"``): a robot process's step
   (``agents.node.Agent._advance_blocklist``: its accusation detector's row, then the plain step) against the
   plain step, after arming, no accusation carried.
3. ``formation sim`` of the built-in ``dense`` scenario (3-robust) with a lie of robot 3 from 30 s (0.1 m in
   x and y), per lie kind, ``--resilience off``, ``trimmed`` (no anchor) and ``trimmed`` with ``anchor``:
   the honest robots' largest estimation error (every block, the liar's included) at 29 s, its largest after
   30 s and at the end.
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from agents.controller import Gains
from agents.observer import agent_step, trimmed_agent_step
from benchmarks._common import machine_header
from experiment.scenario import dumps, load, loads
from formation.sim.simulator import simulate

LIES = {"none": None, "another's block (1)": [1], "robot 5's block": [5], "its own block": [3],
        "every block": list(range(1, 9))}


def _step_table(sizes: tuple[int, ...], number: int) -> None:
    print("| N | degree | plain step [us] | trimmed step [us] | ratio |")
    print("|---|---|---|---|---|")
    gains = Gains(0.6, 0.5, 0.5)
    sc = load("dense")
    rng = np.random.default_rng(0)
    for n in sizes:
        for half in (1, 3):
            des = sc.desired(sc.times()).at(5)
            des = type(des)(des.sigma1, des.sigma1_dot, rng.normal(size=(n - 1, 2)), np.zeros((n - 1, 2)))
            x = rng.normal(size=(n, 2))
            nbs = [rng.normal(size=(n, 2)) for _ in range(2 * half)]
            senders = list(range(1, 2 * half + 1))
            y = rng.normal(size=2)
            plain = min(timeit.repeat(lambda: agent_step(x, nbs, 0, y, des, gains, 0.05), number=number,  # noqa: B023
                                      repeat=7)) / number * 1e6
            trim = min(timeit.repeat(lambda: trimmed_agent_step(x, nbs, senders, 0, y, des, gains, 0.05, 1),  # noqa: B023
                                     number=number, repeat=7)) / number * 1e6
            print(f"| {n} | {2 * half} | {plain:.1f} | {trim:.1f} | {trim / plain:.1f}x |")


def _circulant(n: int, half: int) -> dict:
    """A circulant graph of n robots, each linked to the ``half`` next ones on either side, on the paper's path."""
    doc = {k: v for k, v in load("paper").raw.items() if k not in ("fdi", "resilience")}
    edges = sorted({tuple(sorted((i, (i - 1 + s) % n + 1))) for i in range(1, n + 1) for s in range(1, half + 1)})
    doc.update(n_agents=n, topology={"directed": False, "edges": [list(e) for e in edges]},
               formation={"kind": "circle", "radius": 0.7}, resilience={"mode": "blocklist"},
               initial={"positions": [[0.1 * i, 0.1 * (i % 2)] for i in range(n)], "estimates": "zero"})
    return doc


def _blocklist_table(sizes: tuple[int, ...], number: int) -> None:
    import warnings

    from agents.accuse import Accuser, hops, params_for
    from agents.fdi import ArmClock
    from agents.node import Agent
    from bus import wire

    print("| N | degree | plain step [us] | with the blocklist [us] | ratio |")
    print("|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for n in sizes:
        for half in (1, 3):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sc = loads(dumps(_circulant(n, half)), "circulant")
            agent = Agent.__new__(Agent)  # the step's state only: no session
            res = sc.resilience
            assert res is not None
            agent.sc, agent.i, agent.idx, agent.trim, agent.anchor, agent._start_step = sc, 1, 0, None, False, 0
            agent.acc = Accuser(params_for(sc.schedule, sc.dt, sc.position_std, res.f), n, 2, [0], sc.dt,
                                hops(sc.schedule))
            agent.acc_arm = ArmClock(sc.schedule, sc.dt)
            agent._desired, agent._desired_team = sc.desired(sc.times()), {}
            senders = sorted(sc.schedule.initial.neighbours(1))
            k = int(round(30.0 / sc.dt))
            got = {j: rng.normal(size=(n, 2)) for j in senders}
            agent._res_in = {j: {k: wire.EstimateRes((), ((0, 0.0), (0, 0.0)))} for j in senders}
            x, y = rng.normal(size=(n, 2)), rng.normal(size=2)
            sources = dict.fromkeys(senders, k)
            nbs = [got[j] for j in senders]
            des = agent.desired(k)
            plain = min(timeit.repeat(lambda: agent_step(x, nbs, 0, y, des, sc.gains, 0.05),  # noqa: B023
                                      number=number, repeat=7)) / number * 1e6
            blk = min(timeit.repeat(lambda: agent._advance_blocklist(k, x, got, sources, y, 0.05),  # noqa: B023
                                    number=number, repeat=7)) / number * 1e6
            print(f"| {n} | {2 * half} | {plain:.1f} | {blk:.1f} | {blk / plain:.1f}x |")


def _lie_table() -> None:
    base = load("dense")
    print("| lie of robot 3 (0.1 m, 0.1 m from 30 s) | observer | at 29 s [m] | max after 30 s [m] | at 60 s [m] |")
    print("|---|---|---|---|---|")
    for name, blocks in LIES.items():
        doc = dict(base.raw)
        if blocks is not None:
            doc["robot_faults"] = [{"agent": 3, "kind": "lie", "start": 30.0, "offset": [0.1, 0.1], "blocks": blocks}]
        for label, table in (("plain (off)", None), ("trimmed", {"mode": "trimmed", "f": 1}),
                             ("trimmed, anchor", {"mode": "trimmed", "f": 1, "anchor": True})):
            d = {k: v for k, v in doc.items() if k != "resilience"}
            if table is not None:
                d["resilience"] = table
            sc = loads(dumps(d), "dense")
            tr = simulate(sc)
            honest = [i for i in range(sc.n_agents) if blocks is None or i != 2]
            diff = tr.xhat[:, honest] - tr.x[tr.xhat_step][:, None]
            err = np.sqrt((diff ** 2).sum(axis=(2, 3))).max(axis=1)
            t = tr.t[tr.xhat_step]
            print(f"| {name} | {label} | {err[t <= 29.0 + 1e-9][-1]:.4f} | {err[t >= 30.0 - 1e-9].max():.4f} | "
                  f"{err[-1]:.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps per repeat")
    args = parser.parse_args()
    print("\n".join(machine_header()))
    print()
    _step_table((8, 50, 200), 200 if args.quick else 1000)
    print()
    _blocklist_table((8, 50, 200), 200 if args.quick else 1000)
    print()
    _lie_table()


if __name__ == "__main__":
    main()
