"""The reference simulator: the whole closed loop of N robots, every observer included.

Floor 5 (the application). No Zenoh, no processes: the same maths as the robots.

Vectorized over robots: one ``(N, N, n)`` estimate array and no Python loop over
robots or neighbours in a step. Forward Euler with the scenario's ``dt``; at each
:math:`t_k = k\\,dt`:

1. every robot i computes its input estimates (20) from its own estimate;
2. the applied input :math:`u_k` is each robot's own component (17), then
   actuator faults act on the applied input only;
3. every estimate steps (11) with the neighbours' estimates of step k and the
   robot's measured position of step k; the neighbours of step k are those of
   the graph in force at :math:`t_k` minus the links dropped or lost at step k;
4. positions step :math:`x_{k+1} = x_k + dt\\,u_k`.

The robot processes of ``formation run`` call the very same functions
(:func:`agents.observer.agent_step` is :func:`agents.observer.team_step` for one row).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.controller import centralized_input
from agents.observer import neighbour_sum_graph, observer_controller_step, team_step
from agents.tasks import FloatArray
from experiment.scenario import Scenario
from formation import metrics
from topology.graph import ko_bound
from topology.schedule import Schedule

# Estimates kept in the trace at most (floats): beyond this xhat is decimated in time.
XHAT_BUDGET_FLOATS = 20_000_000


@dataclass
class Trace:
    """A run, as written to ``trace.npz``.

    ``xhat`` holds every ``xhat_stride``-th step (``xhat_step`` lists which), so a
    very large run stays within :data:`XHAT_BUDGET_FLOATS` floats; every other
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

    @property
    def errors(self) -> dict[str, FloatArray]:
        return {
            "estimation_error": self.estimation_error,
            "centroid_error": self.centroid_error,
            "formation_error": self.formation_error,
        }

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, **self.__dict__)

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__})


def xhat_stride(scenario: Scenario) -> int:
    per_step = scenario.n_agents**2 * scenario.dim
    return max(1, int(np.ceil((scenario.n_steps + 1) * per_step / XHAT_BUDGET_FLOATS)))


def simulate(
    scenario: Scenario,
    centralized: bool = False,
    progress: Callable[[int], None] | None = None,
) -> Trace:
    """Run the reference simulator over t_0 .. t_K.

    Parameters
    ----------
    scenario : Scenario
    centralized : bool
        Run the centralized baseline (7)-(8) on the measured state instead; the
        "estimate" of every robot is then the measured state itself.
    progress : callable, optional
        Called with the number of steps done since the last call.

    Notes
    -----
    Faults follow :mod:`topology.schedule`: a delayed link carries the
    sender's estimate of ``k - m``; a crashed robot sends and receives nothing,
    its applied input is 0, its estimate is frozen (NaN in the trace) and left
    out of the estimation error; at its restart step, before anything else of
    that step, its estimate becomes the warm source's estimate of that step
    (:meth:`topology.schedule.Schedule.warm_source`) or, cold or without a
    source, the scenario's initial rule.
    """
    n, d, K, dt = scenario.n_agents, scenario.dim, scenario.n_steps, scenario.dt
    t = scenario.times()
    des = scenario.desired(t)
    gains = scenario.gains
    stride = xhat_stride(scenario)
    xhat_step = np.arange(0, K + 1, stride)

    x = np.empty((K + 1, n, d))
    xhat_keep = np.empty((xhat_step.size, n, n, d))
    est_err = np.empty(K + 1)
    x[0] = scenario.initial_positions
    xhat = scenario.initial_estimate_array()
    sched, seed = scenario.schedule, scenario.seed
    crashes, max_delay = bool(sched.crashes), sched.max_delay
    history: dict[int, FloatArray] = {}  # step -> estimates of that step, for delayed links
    rows = np.arange(n)
    report_every = max(1, K // 100)

    for k in range(K + 1):
        y = scenario.measured(x[k], k)
        state = sched.state_at(t[k])
        down = sorted(i - 1 for i in state.down) if crashes else []
        if crashes and k > 0:
            _restart(scenario, xhat, y, k)
        if centralized:
            xhat = np.broadcast_to(y, (n, n, d))
        diff = xhat - x[k]
        per_robot = np.einsum("ijk,ijk->i", diff, diff)
        if down:
            per_robot[down] = -np.inf  # left out of the error while down
        worst = per_robot.max()
        est_err[k] = np.sqrt(worst) if worst >= 0 else np.nan
        if k % stride == 0:
            xhat_keep[k // stride] = xhat
            if down:
                xhat_keep[k // stride, down] = np.nan
        if k == K:
            break
        dk = des.at(k)
        if centralized:
            u = centralized_input(y, dk, gains)
        else:
            adjacency = state.adjacency(k, seed)
            if max_delay:
                history[k] = xhat.copy()
                history.pop(k - max_delay - 1, None)
            if state.delays:
                sums, deg = _delayed_sums(sched, xhat, adjacency, history, k, dt, seed)
                nxt, u = observer_controller_step(xhat, sums, deg, rows, y, dk, gains, dt)
            else:
                nxt, u = team_step(xhat, adjacency, y, dk, gains, dt)
            if down:
                nxt[down] = xhat[down]  # a crashed robot's estimate does not move
            xhat = nxt
        x[k + 1] = x[k] + dt * scenario.applied_inputs(u, t[k])
        if progress is not None and (k + 1) % report_every == 0:
            progress(report_every)

    if progress is not None:
        progress(K - (K // report_every) * report_every)
    return Trace(
        t=t, x=x, xhat=xhat_keep, xhat_step=xhat_step,
        estimation_error=est_err,
        centroid_error=metrics.centroid_error(x, des),
        formation_error=metrics.formation_error(x, des),
        sigma1_d=des.sigma1, sigma2_d=des.sigma2,
    )


def restart_estimate(scenario: Scenario, agent: int, warm: bool, step: int, estimates: FloatArray,
                     measured: FloatArray) -> FloatArray:
    """Robot ``agent``'s estimate at its restart ``step`` (1-based id), shape (N, n).

    Warm: a copy of the warm source's estimate of that step (``estimates[j - 1]``);
    cold, or warm with no source: the scenario's initial rule, with the robot's
    own block its measured position ``measured[agent - 1]`` under ``"own"``.
    """
    source = scenario.schedule.warm_source(agent, step, scenario.dt) if warm else None
    if source is not None:
        return estimates[source - 1].copy()
    fresh = np.zeros((scenario.n_agents, scenario.dim))
    if scenario.initial_estimates == "own":
        fresh[agent - 1] = measured[agent - 1]
    return fresh


def _restart(scenario: Scenario, xhat: FloatArray, y: FloatArray, k: int) -> None:
    """Every restart of step k, in place; all read the estimates as they were (sources never restart)."""
    restarting = scenario.schedule.restarts(k, scenario.dt)
    fresh = {i: restart_estimate(scenario, i, warm, k, xhat, y) for i, warm in restarting.items()}
    for i, estimate in fresh.items():
        xhat[i - 1] = estimate


def _delayed_sums(sched: Schedule, xhat: FloatArray, adjacency: FloatArray, history: dict[int, FloatArray],
                  k: int, dt: float, seed: int) -> tuple[FloatArray, np.ndarray]:
    """Neighbour sums of step k when some links carry older estimates (the delayed links are few)."""
    now = adjacency.copy()
    late: list[tuple[int, int, int]] = []
    for (sender, receiver), _m in sched.state_at(k * dt).delays:
        if now[receiver - 1, sender - 1]:
            now[receiver - 1, sender - 1] = 0.0
            source = sched.crossing(sender, receiver, k, dt, seed)
            if source is not None:
                late.append((receiver - 1, sender - 1, source))
    sums, deg = neighbour_sum_graph(xhat, now)
    deg = deg.copy()
    for receiver, sender, source in late:
        sums[receiver] += history[source][sender]
        deg[receiver] += 1
    return sums, deg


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


def run(scenario: Scenario, centralized: bool = False,
        progress: Callable[[int], None] | None = None) -> tuple[Trace, dict[str, Any]]:
    """Simulate and summarize; the summary's ``wall_time`` is the simulation's [s]."""
    start = time.perf_counter()
    trace = simulate(scenario, centralized, progress)
    return trace, scenario_summary(scenario, trace, time.perf_counter() - start)
