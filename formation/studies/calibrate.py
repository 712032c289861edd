"""Fault-free reference runs for fault detection: the residual floors behind ``formation check`` and
``formation calibrate``.

Floor 5 (the application). A false isolation can only come from what a
fault-free run does: noise, link faults, switches, delays and the observer's
own transient. These functions run the scenario with its actuator faults and
crashes removed and report the largest filtered residuals after arming, which
is how thresholds are set (:func:`suggest_table`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.fdi import FdiParams
from experiment.scenario import Scenario, dumps
from formation.results.recovery import scenario_without

if TYPE_CHECKING:
    from bus.options import Clock
    from formation.results.trace import Trace
    from formation.sim.simulator import SimFdi
    from world.physics import RobotModel

__all__ = ["Calibration", "FloorReport", "calibrate", "fault_free", "floors_from_z", "method", "reference_floors",
           "suggest_table", "table_text"]




def fault_free(scenario: Scenario, seed: int | None = None, action: str = "report") -> Scenario:
    """The scenario with its actuator faults, robot faults and crashes removed (link faults and switches kept),
    FDI on in ``action`` mode, and another ``seed`` if given: what a false alarm would have to come from."""
    fdi = {**(scenario.raw.get("fdi") or {}), "action": action}
    seeded = {} if seed is None else {"seed": seed}
    return scenario_without(scenario, ("actuator_faults", "robot_faults", "crashes"), fdi=fdi, **seeded)


def _params(scenario: Scenario) -> FdiParams:
    """The ``[fdi]`` table of a scenario to calibrate (one from :func:`fault_free` always has one)."""
    if scenario.fdi is None:
        raise ValueError(f"scenario {scenario.name!r} has no [fdi] table: nothing to calibrate")
    return scenario.fdi


def _reference_run(sc: Scenario) -> tuple[np.ndarray, np.ndarray, SimFdi]:
    """The reference simulator's run of a :func:`fault_free` scenario: z (M, N, N), their steps, the detectors."""
    from formation.sim.simulator import simulate_fdi

    trace, fdi = simulate_fdi(sc)
    # the simulator runs the detectors and keeps z whenever [fdi] is on, as fault_free makes it
    assert fdi is not None and trace.fdi_z is not None
    return trace.fdi_z, trace.xhat_step, fdi


@dataclass
class FloorReport:
    """The largest filtered residuals of fault-free runs after arming [m/s], and what they mean for ``[fdi]``."""

    params: FdiParams
    runs: int
    own_max: float  # a robot's own block
    other_max: float  # the other blocks
    z_max: float  # the largest z against the thresholds in force
    isolations: list[tuple[int, list[list[int]]]]  # (seed, isolations) of the runs that isolated someone

    @property
    def margin(self) -> float:
        """How far below 1 the largest z stayed (thresholds / floor); inf when no residual at all."""
        return math.inf if self.z_max <= 0 else 1.0 / self.z_max


def floors_from_z(z: np.ndarray, steps: np.ndarray, params: FdiParams, arm_step: int,
                  up: np.ndarray | None = None) -> tuple[float, float, float]:
    """Own-block and other-block maxima of the filtered residual and the largest z, from z (M, N, N) of
    the steps ``steps``, from ``arm_step`` on (``up``: (M, N) who ran, default everyone)."""
    keep = steps >= arm_step
    if not keep.any():
        return 0.0, 0.0, 0.0
    zk = z[keep]
    if up is not None:
        zk = np.where(up[keep][:, :, None], zk, 0.0)
    n = zk.shape[1]
    own = np.einsum("kii->ki", zk)
    others = zk.copy()
    others[:, np.arange(n), np.arange(n)] = 0.0
    own_max = float(own.max()) * params.threshold_own
    other_max = float(others.max()) * params.threshold_other
    return own_max, other_max, float(max(own.max(), others.max()))


def reference_floors(scenario: Scenario, seeds: Sequence[int]) -> FloorReport:
    """Fault-free reference simulations (:func:`fault_free`) over ``seeds``: the floors after arming."""
    own = other = zmax = 0.0
    bad = []
    params = None
    for seed in seeds:
        sc = fault_free(scenario, seed)
        params = _params(sc)
        z, steps, fdi = _reference_run(sc)
        arm = int(math.ceil(params.arm_after / sc.dt - 1e-9))
        o, x, zm = floors_from_z(z, steps, params, arm)
        own, other, zmax = max(own, o), max(other, x), max(zmax, zm)
        iso = [[e.observer, e.target, e.step] for e in fdi.events if e.event == "isolated"]
        if iso:
            bad.append((seed, iso))
    assert params is not None
    return FloorReport(params, len(seeds), own, other, zmax, bad)


@dataclass
class Calibration:
    """Fault-free runs of a scenario and the residual floors they showed, by arming time."""

    scenario: Scenario  # the fault-free scenario of the first run (its [fdi] as in force)
    how: str  # "reference simulator", "lockstep runs (unicycle robots)", ...
    runs: list[tuple[int, np.ndarray, np.ndarray, list[list[int]]]]  # (seed, z, steps, isolations)

    def floors(self, arm_after: float) -> tuple[float, float]:
        """The largest own-block and other-block filtered residual after ``arm_after`` over every run [m/s]."""
        p, dt = _params(self.scenario), self.scenario.dt
        arm = int(math.ceil(arm_after / dt - 1e-9))
        own = other = 0.0
        for _, z, steps, _ in self.runs:
            o, x, _ = floors_from_z(z, steps, p, arm)
            own, other = max(own, o), max(other, x)
        return own, other


def method(scenario: Scenario, *, clock: Clock = "sim", robot: RobotModel | None = None, runtime: bool = False) -> str:
    """What :func:`calibrate` runs, in words: the reference simulator, or lockstep or real-time runtime runs."""
    if clock == "sim" and not runtime:
        model = scenario.world.robot if robot is None else robot
        other = f"; --runtime runs the scenario's {model} robots" if model != "point" else ""
        return f"reference simulator (point robots: what a lockstep run of them gives{other})"
    return f"{'lockstep' if clock == 'sim' else 'real-time'} runs of the runtime ({robot or scenario.world.robot} " \
           "robots)"


def calibrate(scenario: Scenario, *, clock: Clock = "sim", robot: RobotModel | None = None, runs: int = 3,
              out: Any = None, progress: Any = None, runtime: bool = False) -> Calibration:
    """``runs`` fault-free runs of ``scenario`` (seeds ``seed``, ``seed + 1``, ...) with FDI reporting.

    ``clock`` "sim" is the reference simulator (point robots; a lockstep run
    of them equals it) unless ``runtime``: then the runtime in lockstep with
    the scenario's (or ``robot``'s) model; "real" runs the runtime in real time
    (``formation run``). Runtime runs go each in a directory under ``out``.
    """
    base = scenario.seed
    results = []
    how = method(scenario, clock=clock, robot=robot, runtime=runtime)
    if clock == "sim" and not runtime:
        if robot not in (None, "point"):
            raise ValueError(f"the reference simulator runs point robots, not {robot}: ask for the runtime")
        for k in range(runs):
            sc = fault_free(scenario, base + k)
            z, steps, fdi = _reference_run(sc)
            results.append((sc.seed, z, steps, _isolations(fdi.events)))
            if progress is not None:
                progress(k + 1, runs)
        return Calibration(fault_free(scenario, base), how, results)
    for k in range(runs):
        sc = fault_free(scenario, base + k)
        trace, events = _runtime_run(sc, clock, robot, out, k)
        if trace.fdi_z is None:
            raise ValueError(f"the fault-free run {k + 1} recorded no fault detection residuals")
        results.append((sc.seed, trace.fdi_z, trace.xhat_step, _isolations(events)))
        if progress is not None:
            progress(k + 1, runs)
    return Calibration(fault_free(scenario, base), how, results)


def _isolations(events: Sequence[Any]) -> list[list[int]]:
    return [[e.observer, e.target, e.step] for e in events if e.event == "isolated"]


def _runtime_run(sc: Scenario, clock: Clock, robot: RobotModel | None, out: Any, k: int) -> tuple[Trace, list[Any]]:
    """One fault-free ``formation run`` of ``sc`` (its file written beside the run's directory)."""
    import os
    from pathlib import Path

    from bus.net import NetOptions
    from formation.results.replay import trace_from_recording
    from formation.runtime.orchestrator import RunOptions, run

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    spec = root / f"fault-free-{k + 1}.toml"
    spec.write_text(sc.text)
    run_dir = root / f"run-{k + 1}"
    ns = f"calibrate{os.getpid()}x{k}"
    opts = RunOptions(clock=clock, robot=robot, figures=False)
    orch = run(str(spec), run_dir, opts, NetOptions(namespace=ns))
    trace, _, fdi = trace_from_recording(run_dir / "recording.mcap", orch.desk.scenario, ns)
    return trace, fdi.events if fdi is not None else []


def suggest_table(params: FdiParams, own_max: float, other_max: float, margin: float) -> dict[str, Any]:
    """An ``[fdi]`` table with thresholds ``margin`` times the floors seen (the rest as ``params``)."""
    table = {k: v for k, v in dataclasses.asdict(params).items()}
    table["threshold_own"] = float(f"{max(own_max * margin, 1e-6):.3g}")
    table["threshold_other"] = float(f"{max(other_max * margin, 1e-6):.3g}")
    return table


def table_text(table: dict[str, Any]) -> str:
    """``[fdi]`` and its keys as TOML."""
    return dumps({"fdi": table}).lstrip("\n")
