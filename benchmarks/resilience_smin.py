"""s_min derived: the smallest lie the accusation detector attributes within 5 s, from its thresholds, the noise and
the observer's linear response to a lie; printed beside what ``benchmarks/resilience_eval.py`` measured.

A script that prints a Markdown table, not a test::

    python -m benchmarks.resilience_smin            # the three teams, liars as resilience_eval's (about a minute)

The derivation (``docs/resilience.md``, "s_min"). Until someone is blocklisted the observers, the lie and the
detector's filter are linear in the lie's size s (the published offset enters the neighbours' sums; the filter of
:class:`agents.accuse.Accuser` is a first-order one), so every robot i's filtered disagreement with every sender j
is, by superposition,

    vbar_ij(t; s) = s * D_ij(t) + vbar0_ij(t),

D the response to a lie of 1 m (a noise-free run with a small lie, less the noise-free run without it, over the
lie's size) and vbar0 the fault-free disagreement of the scenario's noise and the estimates' lag (a run without a
lie). The scores z_ij = max_b |vbar_ij,b| / theta_b and the three tests of :mod:`agents.accuse` (z > 1; z at least
rho times i's other senders' largest; at least rho times the largest score j reports for a sender other than i,
which is its own row's) are then evaluated for every s without another run, with persistence (10 steps) and
arming as the detector has them; s_min is the smallest s for which F + 1 honest robots accuse the liar early
enough that the quorum's effect step (the second accusation plus ``horizon``) comes within 5 s of the lie's start.
No run of this script accuses anyone (persistence is set out of reach): the accusations are predicted.

The table's columns: G = max_b |D_ij,b| / theta_b at the liar's neighbour i and the step where it peaks (the
liar's score per metre of lie: it stands out once s G > 1, so s_min >= 1/G), H the largest of i's other senders'
at that step and E their fault-free score then. Dominance (s G >= rho (s H + E), roughly) is what lifts s_min above
1/G: by the most where the fault-free disagreement E is large (the dense team's estimates still converge at 21 s).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from agents import accuse
from agents.accuse import Accuser
from benchmarks._common import machine_header
from benchmarks.resilience_eval import LIE_FROM_S, lie_entry, team_doc
from experiment import scenario as scenario_mod
from experiment.scenario import Scenario
from formation.sim.simulator import simulate_resilience

DURATION_S = 30.0
PROBE_M = 0.01  # the lie of the noise-free response run [m] (small: the loop stays near its linear regime)
#: s_min measured by ``python -m benchmarks.resilience_eval`` (docs/resilience.md, "Measured": the smallest size
#: of its grid 0.01, 0.03, 0.1, 0.3, 1 m blocklisted by every honest robot within 5 s, both liars, both seeds)
MEASURED = {("ring5", "own"): 0.03, ("ring5", "neighbour"): 0.03, ("ring5", "far"): 0.03, ("ring5", "all"): 0.03,
            ("ring5", "drift"): 0.1, ("ring7", "own"): 0.1, ("ring7", "neighbour"): 0.1, ("ring7", "far"): 0.1,
            ("ring7", "all"): 0.1, ("ring7", "drift"): 0.1, ("dense", "own"): 0.3, ("dense", "neighbour"): 0.3,
            ("dense", "far"): 0.3, ("dense", "all"): 0.3, ("dense", "drift"): 0.3}
LIARS = {"ring5": (1, 3), "ring7": (1, 4), "dense": (1, 4)}
KINDS = ("own", "neighbour", "far", "all", "drift")


def scenario(team: str, lie: dict | None, noise: bool, seed: int = 1) -> Scenario:
    doc = team_doc(team)
    doc.update(seed=seed, duration=DURATION_S, resilience={"mode": "blocklist", "persistence_s": 1e4})
    if not noise:
        doc.setdefault("noise", {})["position_std"] = 0.0
    if lie is not None:
        doc["robot_faults"] = [lie]
    return scenario_mod.parse(doc, f"<{team}>", "point")


def record(sc: Scenario) -> tuple[np.ndarray, np.ndarray, Accuser]:
    """Every step's filtered disagreements (K, N, N, N, n) and crossings (K, N, N) of every robot's detector."""
    vbars: list[np.ndarray] = []
    cross: list[np.ndarray] = []
    orig = Accuser.observe

    def observe(self: Accuser, k: int, published, estimates, measured, crossing, excuses, judging, faulty=None):  # type: ignore[no-untyped-def]
        out = orig(self, k, published, estimates, measured, crossing, excuses, judging, faulty)
        vbars.append(self.vbar.copy())
        c = crossing & ~self.blocked
        c[self.rows, self.obs] = False
        cross.append(c)
        return out

    Accuser.observe = observe  # type: ignore[method-assign]
    try:
        _, blk = simulate_resilience(sc)
    finally:
        Accuser.observe = orig  # type: ignore[method-assign]
    assert blk is not None and not blk.events  # out of reach: nobody accuses
    return np.asarray(vbars), np.asarray(cross), blk.acc


def predicted_accusations(s: float, resp: np.ndarray, base: np.ndarray, cross: np.ndarray, acc: Accuser,
                          p: accuse.AccuseParams) -> dict[int, int]:
    """(robot, sender) -> the first step the robot would accuse the sender at, for a lie of size s
    (superposition), with the detector's settings ``p`` (the defaults: the runs' persistence is out of reach)."""
    n = acc.n
    vbar = s * resp + base  # (K, N, N, N, n)
    norms = np.linalg.norm(vbar, axis=-1) / acc.theta[None, :, None, :]
    z = np.where(cross, norms.max(axis=3), 0.0)  # (K, R, N)
    out: dict[tuple[int, int], int] = {}
    streak = np.zeros((n, n), dtype=np.int64)
    arm = int(round(p.arm_after / acc.dt))
    for t in range(z.shape[0]):
        zt = z[t]
        order = np.argsort(-zt, axis=1, kind="stable")
        top1, top2 = zt[np.arange(n), order[:, 0]], zt[np.arange(n), order[:, 1]]
        other = np.where(np.arange(n)[None, :] == order[:, :1], top2[:, None], top1[:, None])
        # what each sender j reports: its own row's two largest (the liar's honest observer's too)
        exr = np.zeros((n, n))
        for j in range(n):
            a1, a2 = int(order[j, 0]), int(order[j, 1])
            for r in range(n):
                exr[r, j] = zt[j, a2] if a1 == r else zt[j, a1]
        stands = cross[t] & (cross[t].sum(axis=1) >= 2)[:, None] & (zt > 1.0) & (zt >= p.dominance * other)
        stands &= zt >= p.dominance * exr
        streak = np.where(stands, streak + 1, 0)
        if t >= arm:
            for r, j in zip(*np.nonzero(streak >= p.persistence), strict=True):
                out.setdefault((int(r), int(j)), t)
    return out


def s_min(team: str, kind: str, liar: int) -> tuple[float | None, float, float, float]:
    """The predicted s_min [m] (None: above 3 m), and G, H, E at the liar's first neighbour (closed form)."""
    probe = lie_entry(kind, PROBE_M, liar, scenario(team, None, False).n_agents, LIE_FROM_S)
    lied, _, acc = record(scenario(team, probe, noise=False))
    sc = scenario(team, None, noise=True)
    p = accuse.default_params(sc.schedule, sc.dt, sc.position_std)
    clean, _, _ = record(scenario(team, None, noise=False))
    base, cross, _ = record(sc)
    resp = (lied - clean) / PROBE_M
    dt, n, j = acc.dt, acc.n, liar - 1
    k0 = int(round(LIE_FROM_S / dt))
    horizon = p.horizon
    honest = [r for r in range(n) if r != j]
    # the closed form at the liar's neighbours: G (the liar's unit response), H (the others'), E (their floor)
    nbrs = [i for i in honest if cross[k0:, i, j].any()]
    window = slice(k0, k0 + int(round(5.0 / dt)))
    th = acc.theta[:, None, :]
    unit = np.linalg.norm(resp, axis=-1) / th[None]  # (K, R, N, N)
    floor = np.linalg.norm(base, axis=-1) / th[None]
    # at the neighbour and the step where the liar's unit response peaks: H and E of i's other senders then
    r, t = max(((r, int(np.argmax(unit[window, r, j].max(axis=-1)))) for r in nbrs),
               key=lambda rt: float(unit[window, rt[0], j][rt[1]].max()))
    others = [m for m in range(n) if m not in (j, r) and cross[k0 + t, r, m]]
    g = float(unit[window, r, j][t].max())
    h = max((float(unit[window, r, m][t].max()) for m in others), default=0.0)
    e = max((float(floor[window, r, m][t].max()) for m in others), default=0.0)

    def ok(s: float) -> bool:
        got = predicted_accusations(s, resp, base, cross, acc, p)
        steps = sorted(got[(r, j)] for r in honest if (r, j) in got)
        return len(steps) > p.f and steps[p.f] + horizon - k0 <= round(5.0 / dt)

    grid = np.geomspace(0.005, 3.0, 56)
    found = next((float(s) for s in grid if ok(float(s))), None)
    return found, g, h, e


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teams", default="ring5,ring7,dense")
    ap.add_argument("--kinds", default=",".join(KINDS))
    args = ap.parse_args(argv)
    accuse.GRACE_S = None  # the excuse trusted (no [fdi] here): the detector of resilience_eval's sweep
    lines = ["# s_min derived against s_min measured", "", *machine_header(), "",
             f"Lie from t = {LIE_FROM_S:g} s, point robots, the scenario's noise (seed 1); superposition of the "
             f"response to a {PROBE_M:g} m lie (noise-free) on the fault-free run. G, H, E at the liar's "
             "neighbours over the 5 s after the lie's start (per metre of lie, per threshold; E fault-free). "
             "Measured: resilience_eval's grid (0.01, 0.03, 0.1, 0.3, 1 m).", "",
             "| team | lie | liar | G [1/m] | H [1/m] | E | 1/G [m] | s_min derived [m] | s_min measured [m] |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for team in [t for t in args.teams.split(",") if t]:
        for kind in [k for k in args.kinds.split(",") if k]:
            for liar in LIARS[team]:
                found, g, h, e = s_min(team, kind, liar)
                lines.append(f"| {team} | {kind} | {liar} | {g:.1f} | {h:.1f} | {e:.2f} | {1 / g:.3f} | "
                             f"{'> 3' if found is None else f'{found:.3f}'} | "
                             f"{MEASURED.get((team, kind), float('nan')):g} |")
                print(lines[-1], file=sys.stderr, flush=True)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
