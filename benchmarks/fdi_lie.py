"""What the fault-detection residuals see when a robot lies about its estimate (README, Limits).

A script that prints a Markdown table, not a test::

    python -m benchmarks.fdi_lie

A lying robot L publishes its estimate plus an offset on chosen blocks from
t = 18 s on, while its own observer keeps the truth it computes; nothing else
changes. This is not a fault the detector is built for (the scheme assumes
every robot reports its estimate honestly: an actuator fault is what it
isolates), so the table shows whom it names instead, and when. The loop is
the reference simulator's (``formation.sim.simulator.SimFdi``, the paper's scenario and
its ``[fdi]`` table, ``report``), with the neighbour sums taken over what the
robots publish.
"""

from __future__ import annotations

import sys

import numpy as np

from agents.observer import neighbour_sum_graph
from benchmarks._common import machine_header
from experiment import scenario as scenario_mod
from formation.sim.simulator import SimFdi

LIE_FROM_S = 18.0


def run(liar: int, blocks: list[int], offset: tuple[float, float]) -> tuple[list, float, float]:
    """The paper's scenario with robot ``liar`` publishing ``offset`` [m] more on ``blocks`` (1-based)."""
    sc = scenario_mod.load("paper")
    n, d, dt = sc.n_agents, sc.dim, sc.dt
    t = sc.times()
    des = sc.desired(t)
    fdi = SimFdi(sc)
    x = sc.initial_positions.copy()
    xhat = sc.initial_estimate_array()
    up = np.ones(n, dtype=bool)
    lie = np.zeros((n, d))
    lie[[b - 1 for b in blocks]] = offset
    worst = 0.0
    for k in range(sc.n_steps):
        y = sc.measured(x, k)
        adjacency = sc.schedule.state_at(t[k]).adjacency(k, sc.seed)
        fdi.begin(k, adjacency, [], up)
        published = xhat.copy()
        if t[k] >= LIE_FROM_S:
            published[liar - 1] += lie
        sums, deg = neighbour_sum_graph(published, adjacency)
        xhat, u = fdi.step(k, xhat, sums, deg, y, des.at(k), up)
        x = x + dt * sc.applied_inputs(u, t[k])
        if t[k + 1] >= LIE_FROM_S:
            worst = max(worst, float(np.linalg.norm(np.diff(x, axis=0) - des.sigma2[k + 1])))
    return fdi.events, worst, float(np.linalg.norm(np.diff(x, axis=0) - des.sigma2[-1]))


def main() -> int:
    cases = [
        (3, [3], (0.05, 0.0), "its own block"),
        (3, [1], (0.05, 0.0), "robot 1's block"),
        (3, [1, 2, 3, 4, 5], (0.05, 0.0), "every block (a shifted team)"),
        (3, [3], (0.2, 0.0), "its own block, 20 cm"),
    ]
    lines = ["# A lying robot: whom the residuals name", "", *machine_header(), "",
             f"Robot L publishes its estimate plus an offset from t = {LIE_FROM_S:g} s (paper, `[fdi]` report).", "",
             "| liar | offset on | offset [m] | isolations (observer -> target at t) | formation error [m]: "
             "largest after 18 s / final |", "|---:|---|---|---|---|"]
    for liar, blocks, offset, label in cases:
        events, worst, final = run(liar, blocks, offset)
        iso = [e for e in events if e.event == "isolated"]
        shown = ", ".join(f"{e.observer} -> {e.target} at {e.step * 0.05:.2f} s" for e in iso[:6]) or "none"
        if len(iso) > 6:
            shown += f", ... ({len(iso)} in all)"
        lines.append(f"| {liar} | {label} | {list(offset)} | {shown} | {worst:.3f} / {final:.3f} |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
