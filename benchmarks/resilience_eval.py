"""Accusations and the blocklist against lying robots: who is blocklisted, how fast, and the errors after.

A script that prints Markdown tables, not a test::

    python -m benchmarks.resilience_eval            # the sweep (a few minutes on 2 cores)
    python -m benchmarks.resilience_eval --quick    # one seed, fewer sizes

Every case is ``formation sim`` of its scenario with ``[resilience] mode =
"blocklist"`` (:class:`formation.sim.simulator.SimBlocklist`, point robots, the
scenario's noise): the liars apply their lies (the ``[[robot_faults]] kind =
"lie"`` of each case) and announce their false accusations; every robot runs
:class:`agents.accuse.Accuser` (its own row) and leaves the robots it has
blocklisted out of its observer sum and out of its team (the formation
re-planned as ``[fdi] action = "exclude"`` does).

Three teams: the paper's (a ring of 5), a ring of 7 with chords of two (4
neighbours each) and the built-in ``dense`` (8 robots, 6 neighbours each). Per case: whether an honest robot was ever
blocklisted (target: never), the liar's blocklisting delay per honest robot
after the lie's start (target: within 5 s above s_min, ``docs/resilience.md``),
and the honest team's final errors against the re-planned formation.
"""

from __future__ import annotations

import argparse
import copy
import sys
from dataclasses import dataclass, field

import numpy as np

from agents.accuse import AccuseEvent, Accuser, default_params
from agents.references import team_desired_sigma2
from benchmarks._common import machine_header
from experiment import scenario as scenario_mod
from experiment.scenario import Scenario
from formation.results import metrics
from formation.sim.simulator import simulate_resilience

LIE_FROM_S = 21.0  # the team still moves along its path (it ends near 24 s): a frozen estimate lies
DURATION_S = 60.0
EXCUSE = 10.0  # the score a liar lying about its own scores claims (``excuse``): far above any honest one


def dense_doc() -> dict:
    """A ring of 7 with chords of two (4 neighbours each) on the paper's path and gains."""
    doc = copy.deepcopy(scenario_mod.load("paper").raw)
    n = 7
    edges = [[i, i % n + 1] for i in range(1, n + 1)] + [[i, (i + 1) % n + 1] for i in range(1, n + 1)]
    doc.update(name="ring7_chords", n_agents=n)
    doc["topology"] = {"directed": False, "edges": edges}
    doc["formation"] = {"kind": "circle", "radius": 0.7}
    doc["initial"] = {"positions": [[0.4 + 0.4 * i, 0.9 if i % 2 == 0 else 0.7] for i in range(n)],
                      "estimates": "zero"}
    doc.pop("fdi", None)
    return doc


#: ``--fdi ACTION``: every team gets the paper's ``[fdi]`` table with that action (None: no fault detection).
FDI_ACTION: str | None = None


def team_doc(team: str) -> dict:
    """``ring5``: the paper's team; ``ring7``: :func:`dense_doc`; ``dense``: the built-in ``dense`` scenario
    (8 robots, 3-robust), its trimmed observer left out (the case sets ``[resilience]``). With
    :data:`FDI_ACTION`, the paper's ``[fdi]`` table with that action."""
    if team in ("ring5", "dense"):
        doc = copy.deepcopy(scenario_mod.load("paper" if team == "ring5" else "dense").raw)
        doc.pop("fdi", None)
        doc.pop("resilience", None)
    else:
        doc = dense_doc()
    if FDI_ACTION is not None:
        doc["fdi"] = {**copy.deepcopy(scenario_mod.load("paper").raw["fdi"]), "action": FDI_ACTION}
    return doc


@dataclass
class CaseResult:
    team: str
    kind: str
    size: float
    liar: int
    seed: int
    honest_blocklisted: list[int]  # honest robots blocklisted by anyone
    delays: dict[int, float | None]  # honest robot (1-based) -> liar's blocklisting delay after the lie's start [s]
    accusations_before_lie: int  # accusations made after arming and before the lie starts
    est_err: float
    form_err: float
    events: list[AccuseEvent] = field(default_factory=list)


def lie_entry(kind: str, size: float, liar: int, n: int, start: float, dim: int = 2) -> dict:
    """The ``[[robot_faults]]`` entry of a lie kind of ``size`` [m] (a rate: [m/s] over 5 s; a noise: its std)."""
    e: dict = {"agent": liar, "start": start, "kind": "lie"}
    far = (liar - 1 + n // 2) % n + 1  # the robot opposite on the ring
    vec = [size] + [0.0] * (dim - 1)
    if kind == "own":
        e["offset"] = vec
    elif kind == "neighbour":
        e.update(offset=vec, blocks=[liar % n + 1])
    elif kind == "far":
        e.update(offset=vec, blocks=[far])
    elif kind == "all":
        e.update(offset=vec, blocks="all")
    elif kind == "frozen":
        e.update(mode="frozen", blocks="all")
    elif kind == "drift":
        e.update(mode="drift", rate=[size / 5.0] + [0.0] * (dim - 1))
    elif kind == "noise":
        e.update(mode="noise", std=size)
    elif kind == "accuse":  # a liar that only accuses its two neighbours
        e.update(mode="accuse", accuse=[(liar - 2) % n + 1, liar % n + 1])
    elif kind == "own+accuse":  # lies on its own block and accuses the relays
        e.update(offset=vec, accuse=[(liar - 2) % n + 1, liar % n + 1])
    elif kind == "on-off":  # its own block for 2 s, then truthful
        e.update(offset=vec, end=start + 2.0)
    elif kind == "own+excuse":  # lies on its own block and about its own scores (claims 10 for two others)
        e.update(offset=vec, excuse=EXCUSE)
    elif kind == "all+excuse":
        e.update(offset=vec, blocks="all", excuse=EXCUSE)
    else:
        raise ValueError(f"unknown lie kind {kind!r}")
    return e


#: The ``stuck`` case: no liar; robot ``liar`` (honest) has its actuators stuck from this time [s].
STUCK_FROM_S = 20.5


def build(team: str, lies: list[dict], seed: int, duration: float = DURATION_S,
          resilience: dict | None = None, stuck: int | None = None) -> Scenario:
    """The case's scenario: the team, its lies, ``[resilience]`` (mode blocklist unless given), and the robot
    ``stuck`` (an honest one) with its actuators stuck from :data:`STUCK_FROM_S`."""
    doc = team_doc(team)
    doc.update(seed=seed, duration=duration, resilience=resilience or {"mode": "blocklist"})
    if lies:
        doc["robot_faults"] = lies
    if stuck is not None:
        doc["actuator_faults"] = [{"agent": stuck, "start": STUCK_FROM_S, "kind": "stuck"}]
    return scenario_mod.parse(doc, f"<{team}>", "point")


def run_case(sc: Scenario) -> tuple[list[AccuseEvent], np.ndarray, np.ndarray, Accuser]:
    """The closed loop with every robot accusing and blocklisting: ``formation sim`` of the case
    (:class:`formation.sim.simulator.SimBlocklist`); (events, final positions, final published estimates, state)."""
    trace, blk = simulate_resilience(sc)
    assert blk is not None  # build() asks for the blocklist
    return blk.events, trace.x[-1], trace.xhat[-1], blk.acc


def final_errors(sc: Scenario, x: np.ndarray, xhat: np.ndarray, out: set[int]) -> tuple[float, float]:
    """Estimation and formation errors at the end over the robots not in ``out`` (1-based), against the
    formation re-planned without them."""
    n = sc.n_agents
    team = np.ones((1, n), dtype=bool)
    team[0, [i - 1 for i in out]] = False
    tk = sc.times()[-1:]
    d = sc.desired_team(tk, frozenset(i - 1 for i in out))
    s2 = team_desired_sigma2(sc.desired_team, tk, team, sc.dim)
    errs = metrics.team_errors(x[None], xhat[None], d.sigma1, s2, None if team.all() else team)
    return float(errs["estimation_error"][0]), float(errs["formation_error"][0])


def evaluate(team: str, kind: str, size: float, liar: int, seed: int) -> CaseResult:
    base = build(team, [], seed)
    lies = [] if kind in ("none", "stuck") else [lie_entry(kind, size, liar, base.n_agents, LIE_FROM_S)]
    sc = build(team, lies, seed, stuck=liar if kind == "stuck" else None)
    events, x, xhat, acc = run_case(sc)
    liars = {liar} if lies else set()
    dt = sc.dt
    p = default_params(sc.schedule, dt, sc.position_std)
    honest = [i for i in range(1, sc.n_agents + 1) if i not in liars]
    bl = [e for e in events if e.event == "blocklisted"]
    wrongly = sorted({e.target for e in bl if e.target not in liars})
    lie_step = int(round(LIE_FROM_S / dt))
    delays: dict[int, float | None] = {}
    for i in honest:
        got = [e.step for e in bl if e.observer == i and e.target in liars]
        delays[i] = (min(got) - lie_step) * dt if got else None
    before = sum(1 for e in events if e.event == "accused" and e.step * dt >= p.arm_after and e.step < lie_step)
    # the honest team: without the liars every honest robot blocklisted (else the whole team, as it still is)
    out = {j for j in liars if all(acc.blocked[i - 1, j - 1] for i in honest)}
    est, form = final_errors(sc, x, xhat, out)
    return CaseResult(team, kind, size, liar, seed, wrongly, delays, before, est, form, events)


#: ``stuck``: no lie; the robot of the "liar" column is honest, its actuators stuck (it must not be blocklisted).
KINDS = ("own", "neighbour", "far", "all", "frozen", "drift", "noise", "accuse", "own+accuse", "on-off", "stuck")
#: Run only when asked (``--kinds``): a liar that also lies about its own scores, the relay test's input.
EXTRA_KINDS = ("own+excuse", "all+excuse")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, sizes 0.03, 0.1, 0.3")
    ap.add_argument("--teams", default="ring5,ring7,dense",
                    help="comma-separated: ring5 (the paper's), ring7 (chords of two), dense (the built-in)")
    ap.add_argument("--kinds", default=",".join(KINDS),
                    help=f"comma-separated lie kinds (default: {', '.join(KINDS)}; also {', '.join(EXTRA_KINDS)})")
    ap.add_argument("--grace", type=float, default=None, metavar="S",
                    help="an excuse (test 3) holds S seconds unless another robot backs it, with or without [fdi] "
                         "(agents.accuse.GRACE_S, GRACE_FDI_S; default: for ever without [fdi], 2 s with it)")
    ap.add_argument("--fdi", choices=("report", "exclude"), default=None,
                    help="every team with the paper's [fdi] table and this action (default: no fault detection)")
    args = ap.parse_args(argv)
    global FDI_ACTION
    FDI_ACTION = args.fdi
    if args.grace is not None:
        if not args.grace >= 0:
            ap.error(f"--grace: must be a number of seconds >= 0; got {args.grace}")
        import agents.accuse

        agents.accuse.GRACE_S = agents.accuse.GRACE_FDI_S = args.grace  # default_params gives every robot
    kinds = [k for k in args.kinds.split(",") if k]
    unknown = [k for k in kinds if k not in KINDS + EXTRA_KINDS]
    if unknown:
        ap.error(f"--kinds: unknown lie kind {unknown[0]!r} ({', '.join(KINDS + EXTRA_KINDS)})")
    teams = [t for t in args.teams.split(",") if t]
    bad = [t for t in teams if t not in ("ring5", "ring7", "dense")]
    if bad:
        ap.error(f"--teams: unknown team {bad[0]!r} (ring5, ring7, dense)")
    sizes = (0.03, 0.1, 0.3) if args.quick else (0.01, 0.03, 0.1, 0.3, 1.0)
    seeds = (1,) if args.quick else (1, 2)
    liars = {"ring5": (3,) if args.quick else (1, 3), "ring7": (4,) if args.quick else (1, 4),
             "dense": (4,) if args.quick else (1, 4)}
    lines = ["# Accusations and the blocklist against a liar", "", *machine_header(), "",
             f"Lie from t = {LIE_FROM_S:g} s of {DURATION_S:g} s; point robots, 1 cm noise; defaults of "
             f"`agents.accuse.default_params`{'' if args.grace is None else f', grace {args.grace:g} s'}"
             f"{'' if args.fdi is None else f', the paper [fdi] table (action {args.fdi})'}. "
             f"`stuck`: no liar, the robot of the liar column honest with stuck actuators from {STUCK_FROM_S:g} s. "
             "Delay: the liar's blocklisting after the lie's start, per honest "
             "robot (min / max over them; `-`: not blocklisted by all). Errors: final, over the honest robots, "
             "against the re-planned formation.", "",
             "| team | lie | size [m] | liar | seeds | honest blocklisted | liar blocklisted by all (cases) | "
             "delay [s] min / max | est. error [m] max | form. error [m] max |",
             "|---|---|---:|---:|---:|---|---:|---|---:|---:|"]
    false_any = 0
    for team in teams:
        r0 = [evaluate(team, "none", 0.0, 1, s) for s in seeds]
        pre = sum(r.accusations_before_lie for r in r0) + sum(
            1 for r in r0 for e in r.events if e.event == "accused" and e.step * 0.05 >= 20.0)
        lines.append(f"| {team} | none | - | - | {len(seeds)} | "
                     f"{sorted({i for r in r0 for i in r.honest_blocklisted}) or 'none'} | - | "
                     f"accusations after arming: {pre} | {max(r.est_err for r in r0):.4f} | "
                     f"{max(r.form_err for r in r0):.4f} |")
        for kind in kinds:
            for size in (sizes if kind not in ("frozen", "accuse", "stuck") else (0.0,)):
                for liar in liars[team]:
                    rs = [evaluate(team, kind, size, liar, s) for s in seeds]
                    wrong = sorted({i for r in rs for i in r.honest_blocklisted})
                    false_any += bool(wrong)
                    full = [r for r in rs if all(v is not None for v in r.delays.values())]
                    ds = [v for r in full for v in r.delays.values() if v is not None]
                    delay = f"{min(ds):.2f} / {max(ds):.2f}" if ds else "-"
                    lines.append(f"| {team} | {kind} | {size:g} | {liar} | {len(rs)} | {wrong or 'none'} | "
                                 f"{'-' if kind == 'stuck' else f'{len(full)}/{len(rs)}'} | {delay} | "
                                 f"{max(r.est_err for r in rs):.4f} | "
                                 f"{max(r.form_err for r in rs):.4f} |")
                    print(lines[-1], file=sys.stderr, flush=True)
    lines += ["", f"Cases with an honest robot blocklisted: {false_any}."]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
