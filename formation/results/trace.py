"""A run's trace (``trace.npz``) and its ``summary.json``, the same for ``formation sim`` and ``formation run``.

Floor 5 (the application): numpy on a trace, no simulator. The reference
simulator (:mod:`formation.sim.simulator`) fills a :class:`Trace` step by step;
a run's recording is read into one (:mod:`formation.results.replay`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.tasks import FloatArray
from experiment.scenario import Scenario
from formation.results import metrics
from topology.graph import ko_bound


@dataclass
class Trace:
    """A run, as written to ``trace.npz``.

    ``xhat`` holds every ``xhat_stride``-th step (``xhat_step`` lists which), so a
    very large run stays within :data:`formation.sim.simulator.XHAT_BUDGET_FLOATS` floats; every other
    array holds all of t_0 .. t_K.
    """

    t: FloatArray
    x: FloatArray
    xhat: FloatArray
    xhat_step: np.ndarray
    estimation_error: FloatArray
    centroid_error: FloatArray
    formation_error: FloatArray
    sigma1_d: FloatArray
    sigma2_d: FloatArray
    #: (K+1, N) bool: who is in the team at each step (None: everyone, always). With robots excluded
    #: (fault accommodation) ``sigma2_d`` is the team's formation, NaN-padded (``metrics.team_sigma2``).
    team: np.ndarray | None = None
    #: (M, N, N): ``[m, i, j]`` robot i's z of robot j at step ``xhat_step[m]`` (fault detection on; else None);
    #: NaN where no record holds it, around a crash (:func:`z_unrecorded`).
    fdi_z: FloatArray | None = None

    @property
    def errors(self) -> dict[str, FloatArray]:
        return {
            "estimation_error": self.estimation_error,
            "centroid_error": self.centroid_error,
            "formation_error": self.formation_error,
        }

    def desired_positions(self) -> FloatArray:
        """(K+1, N, n): every robot's desired place, sigma1_d plus the mean-free offsets of sigma2_d (NaN for a
        robot excluded from the team): what the figures and Foxglove draw."""
        return metrics.desired_positions(self.sigma1_d, self.sigma2_d, self.team)

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, **{k: v for k, v in self.__dict__.items() if v is not None})

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


def z_unrecorded(scenario: Scenario, steps: np.ndarray) -> np.ndarray:
    """(len(steps), N) bool: where robot i's z of a step is in no record, NaN in ``fdi_z`` (the simulator's trace
    as a recording's). The robot was down at that step (its detector did not run: no z, as its estimate is NaN
    then), or down at the next one: the z of step k travels in the estimate of step k + 1 (docs/protocol.md,
    "Fault detection"), which a robot that parks at k + 1 never sends. So a crash at step c with a restart at r
    leaves z out at steps c - 1 .. r - 1; the restart step's z is the fresh detector's."""
    steps = np.asarray(steps, dtype=np.int64)
    out = np.zeros((steps.size, scenario.n_agents), dtype=bool)
    now, nxt = steps * scenario.dt, (steps + 1) * scenario.dt  # t_k as Scenario.time computes it
    before_end = steps < scenario.n_steps
    for c in scenario.schedule.crashes:  # Crash.down, over every step at once
        out[:, c.agent - 1] |= ((c.at <= now) & (now < c.restart)) | (before_end & (c.at <= nxt) & (nxt < c.restart))
    return out


def scenario_summary(scenario: Scenario, trace: Trace, wall_time: float,
                     **extra: Any) -> dict[str, Any]:
    """``summary.json`` for a trace of ``scenario``."""
    g = scenario.schedule.initial
    lam = g.lambda_m()
    return metrics.summary(
        scenario.name, scenario.n_agents, scenario.dim, scenario.duration, scenario.dt,
        scenario.tolerance, lam,
        ko_bound(lam, scenario.n_agents, scenario.gains.k1c, scenario.gains.k2c),
        trace.t, trace.errors, wall_time, **extra,
    )


#: The events of the blocklist (``agents.accuse.EVENTS``), as ``resilience.jsonl`` and a run's ``fdi`` messages
#: name them.
RESILIENCE_EVENTS = ("accused", "blocklisted")


def resilience_entry(scenario: Scenario, events: list[Any]) -> dict[str, Any]:
    """``summary.json``'s ``resilience`` (``[resilience]`` blocklist): from every robot's events (``step``,
    ``observer``, ``event``, ``target``; 1-based robots, as :class:`agents.accuse.AccuseEvent`).

    ``accusations``: ``[accuser, accused, step]`` in step order, the detectors' and the lies' false ones
    (announced at their first step in force); ``blocklisted``: ``{"<id>": the first step any honest robot
    blocklisted it}`` (in lockstep every honest robot's, the same step; what a liar's own view blocklists is not
    the team's: a forging liar takes its own forgery); ``false_blocklisted``: those that no lie of the
    scenario makes a liar; ``detection_delay_s``: per lie (in the order of ``[[robot_faults]]``), from its start
    to the step from which every robot but the liars has blocklisted it (None: not every one did).
    """
    res = scenario.resilience
    assert res is not None  # asked for with the table
    liars = sorted({f.agent for f in scenario.robot_faults if f.kind == "lie"})
    acc = {(e.observer, e.target, e.step) for e in events if e.event == "accused"}
    for f in scenario.robot_faults:  # a lie's false accusations, at its first step in force
        if f.kind == "lie" and f.accuse:
            first = next((k for k in range(scenario.n_steps + 1) if f.active(scenario.time(k))), None)
            if first is not None:
                acc |= {(f.agent, a, first) for a in f.accuse}
    first_by: dict[int, int] = {}
    per_robot: dict[int, dict[int, int]] = {}  # target -> observer -> step
    for e in events:
        if e.event == "blocklisted" and e.observer not in liars:
            first_by[e.target] = min(first_by.get(e.target, e.step), e.step)
            per_robot.setdefault(e.target, {}).setdefault(e.observer, e.step)
    honest = [i for i in range(1, scenario.n_agents + 1) if i not in liars]
    delays = []
    for f in scenario.robot_faults:
        if f.kind != "lie":
            continue
        start = next((k for k in range(scenario.n_steps + 1) if scenario.time(k) >= f.start), scenario.n_steps)
        by = per_robot.get(f.agent, {})
        delay = (round((max(by[i] for i in honest) - start) * scenario.dt, 6)
                 if honest and all(i in by for i in honest) else None)
        delays.append({"agent": f.agent, "start": f.start, "delay_s": delay})
    return {"mode": res.mode, "f": res.f,
            "accusations": [[a, v, s] for a, v, s in sorted(acc, key=lambda t: (t[2], t[0], t[1]))],
            "blocklisted": {str(v): s for v, s in sorted(first_by.items())},
            "false_blocklisted": sorted(v for v in first_by if v not in liars),
            "detection_delay_s": delays}


def write_resilience_jsonl(path: Path, scenario: Scenario, events: list[Any]) -> None:
    """``DIR/resilience.jsonl``: one line per accusation or blocklisting ``{t, step, robot, event, target, z}``
    (``robot`` the one that accused or blocklisted), in step order."""
    import json

    order = sorted(events, key=lambda e: (e.step, e.observer, e.target, e.event))
    with open(path, "w") as f:
        for e in order:
            f.write(json.dumps({"t": scenario.time(e.step), "step": e.step, "robot": e.observer, "event": e.event,
                                "target": e.target, "z": e.z}) + "\n")
