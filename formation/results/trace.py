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
    #: (M, N, N): ``[m, i, j]`` robot i's z of robot j at step ``xhat_step[m]`` (fault detection on; else None).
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
