"""What the benchmark scripts share: the machine header, ring scenarios, table cells and one robot's step work.

Not a script. Every benchmark runs as a module from the repository root
(``python -m benchmarks.bench_core``), so these are plain imports; a script
imports what another needs from here (or a public name of
``benchmarks.bench_runtime``, the runner of ``formation run``), never a
private one.
"""

from __future__ import annotations

import ctypes
import math
import os
import platform
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agents.controller import Desired, Gains
from agents.fdi import FdiEvent
from agents.observer import agent_step
from agents.tasks import FloatArray
from bus import wire
from experiment import scenario as scenario_mod
from topology.generators import ring

REPO = Path(__file__).resolve().parent.parent
DIM = 2
DT_S = 0.05
GAINS = Gains(ko=0.6, k1c=0.5, k2c=0.5)  # the paper's experiment
NEIGHBOUR_GAP_M = 0.6  # chord between ring neighbours on the formation circle (> 0.5 m)


# ----------------------------------------------------------------------------- machine
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _openblas_runtime() -> dict[str, str]:
    """Core type and thread count reported by the OpenBLAS that numpy has loaded, if any."""
    path = None
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            for line in f:
                if "openblas" in line.lower() and ".so" in line:
                    path = line.split()[-1]
                    break
    except OSError:
        return {}
    if path is None:
        return {}
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return {}
    out: dict[str, str] = {}
    for prefix, suffix in (("scipy_openblas", "64_"), ("openblas", "")):
        try:
            core = getattr(lib, f"{prefix}_get_corename{suffix}")
            threads = getattr(lib, f"{prefix}_get_num_threads{suffix}")
        except AttributeError:
            continue
        core.restype = ctypes.c_char_p
        threads.restype = ctypes.c_int
        out["core"] = core().decode()
        out["threads"] = str(threads())
        break
    return out


def _blas() -> str:
    try:
        config = np.show_config(mode="dicts")
        blas = config["Build Dependencies"]["blas"]
        text = f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
    except (TypeError, KeyError, AttributeError):
        text = "unknown (numpy.show_config gave no dict)"
    runtime = _openblas_runtime()
    if runtime:
        text += f" (runtime core {runtime['core']}, {runtime['threads']} threads)"
    return text


def machine_header() -> list[str]:
    """Markdown lines describing the machine the numbers come from."""
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    env = {k: os.environ.get(k, "(unset)") for k in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS",
                                                       "OMP_NUM_THREADS")}
    return [
        "## Machine",
        "",
        f"- CPU: {_cpu_model()}",
        f"- cores (os.cpu_count()): {os.cpu_count()}",
        f"- load average (1/5/15 min) at start: {load}",
        f"- Python {platform.python_version()} ({platform.python_implementation()}), numpy {np.__version__}",
        f"- BLAS: {_blas()}",
        "- " + ", ".join(f"{k}={v}" for k, v in env.items()),
        "",
    ]


# ----------------------------------------------------------------------------- rings
def ring_edges(n_agents: int) -> list[list[int]]:
    """The links of the ring 1-2-...-N-1 (:func:`topology.generators.ring`), as a scenario's ``edges``."""
    return [list(e) for e in ring(n_agents).edges]


def ring_neighbours(n_agents: int) -> dict[int, list[int]]:
    """Each robot's neighbours on the ring 1-2-...-N-1."""
    g = ring(n_agents)
    return {i: sorted(g.neighbours(i)) for i in range(1, n_agents + 1)}


# ----------------------------------------------------------------------------- scenarios
def ring_scenario_text(n_agents: int, duration_s: float, radius_m: float, box_half_m: float,
                       name: str) -> str:
    """TOML of a ring 1-2-...-N-1 of point robots: static centroid at 0, circle formation of
    ``radius_m``, starts drawn in the box [-box_half_m, box_half_m]^2, the paper's gains."""
    edges = ring_edges(n_agents)
    return f"""
name = "{name}"
n_agents = {n_agents}
dim = {DIM}
duration = {duration_s}
dt = {DT_S}
seed = 1

[gains]
ko = {GAINS.ko}
k1c = {GAINS.k1c}
k2c = {GAINS.k2c}

[topology]
directed = false
edges = {edges}

[centroid]
kind = "static"
point = [0.0, 0.0]

[formation]
kind = "circle"
radius = {radius_m:.6f}

[initial]
random_box = [[{-box_half_m:.6f}, {-box_half_m:.6f}], [{box_half_m:.6f}, {box_half_m:.6f}]]

[world]
robot = "point"
"""


def runtime_ring_text(n_agents: int, duration_s: float) -> str:
    """Ring 1-2-...-N-1, point robots, static centroid, circle with neighbours NEIGHBOUR_GAP_M apart."""
    radius = NEIGHBOUR_GAP_M / (2.0 * math.sin(math.pi / n_agents))
    return ring_scenario_text(n_agents, duration_s, radius, radius, f"bench-rt-ring-{n_agents}")


# ----------------------------------------------------------------------------- table cells
def fmt(v: float | None, spec: str = ".2f", none: str = "-") -> str:
    """``v`` formatted, or ``none`` for a missing or NaN value."""
    return none if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def median(values: Sequence[float | None]) -> float:
    """The median of the values present (NaN if none)."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return statistics.median(vals) if vals else math.nan


def spread(values: Sequence[float | None], spec: str) -> str:
    """``median (min-max)`` of the values present, the median alone for one, ``-`` for none."""
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "-"
    med = format(statistics.median(vals), spec)
    return med if len(vals) == 1 else f"{med} ({format(min(vals), spec)}-{format(max(vals), spec)})"


# ----------------------------------------------------------------------------- one robot's step work
class RobotStepWork:
    """The work of one robot's step and nothing of the runtime around it: decode its neighbours' estimates and
    its pose (``bus.wire``), step :func:`agents.observer.agent_step`, encode its command and next estimate.

    What ``bare.py --work core`` does live, ``bench_phases.py`` times phase by
    phase and ``bench_wake.py`` times after a sleep.
    """

    def __init__(self, sc: scenario_mod.Scenario, robot: int) -> None:
        self.sc, self.robot, self.idx = sc, robot, robot - 1
        self.n, self.dim = sc.n_agents, sc.dim
        self._desired = sc.desired(sc.times())

    def desired(self, k: int) -> Desired:
        return self._desired.at(k)

    def decode_estimate(self, sender: int, payload: bytes, last_step: int | None = None) -> wire.Estimate:
        return wire.decode_estimate(payload, sender=sender, n_agents=self.n, dim=self.dim, last_step=last_step)

    def decode_pose(self, payload: bytes) -> tuple[int, FloatArray]:
        """The step and the measured position of the robot's pose message."""
        msg = wire.decode_pose(payload, sender=self.robot, n_agents=self.n, dim=self.dim)
        return int(msg["step"]), np.asarray(msg["pos"], dtype=np.float64)

    def step(self, xhat: FloatArray, got: Sequence[FloatArray], pos: FloatArray,
             desired: Desired) -> tuple[FloatArray, FloatArray]:
        """The observer-controller step with the neighbour estimates ``got``: the next estimate and the command."""
        return agent_step(xhat, got, self.idx, pos, desired, self.sc.gains, self.sc.dt)

    def encode_cmd(self, k: int, u: FloatArray) -> bytes:
        return wire.encode_cmd(self.robot, k, self.sc.time(k), u)

    def encode_estimate(self, k: int, xhat: FloatArray) -> bytes:
        return wire.encode_estimate(self.robot, k, self.sc.time(k), 0, xhat)


class RobotFdiStepWork(RobotStepWork):
    """:class:`RobotStepWork` with the robot's fault detection, as a robot of the runtime runs it (``bare.py --work
    core-fdi``): its one-row :class:`agents.fdi.Detector`, the exclusions its neighbours' estimates carry merged
    before the step, :func:`agents.fdi.agent_fdi_step`, and its own estimate encoded with the ``fdi`` field (the
    detector's z of the step before, the exclusions it knows, its compensation). The order of
    ``agents.node.Agent.advance`` and ``publish_estimate`` on a schedule where every robot is up all along.
    The scenario must have an ``[fdi]`` table.
    """

    def __init__(self, sc: scenario_mod.Scenario, robot: int) -> None:
        from agents.fdi import ArmClock, Detector

        if sc.fdi is None:
            raise ValueError("RobotFdiStepWork: the scenario has no [fdi] table")
        super().__init__(sc, robot)
        self.fdi = sc.fdi
        self.det = Detector(sc.fdi, self.n, self.dim, [self.idx], sc.dt)
        self.arm = ArmClock(sc.schedule, sc.dt)
        self.z_prev: FloatArray = np.zeros(self.n)  # the z of the step before the estimate being published
        self.events: list[FdiEvent] = []  # every detector event, in order (the runtime publishes and logs each)
        self._team: dict[frozenset[int], Desired] = {}

    def desired_team(self, excluded: frozenset[int], k: int) -> Desired:
        got = self._team.get(excluded)
        if got is None:
            got = self._team[excluded] = self.sc.desired_team(self.sc.times(), excluded)
        return got.at(k)

    @staticmethod
    def carried(est: wire.Estimate) -> tuple[tuple[int, int], ...]:
        """The exclusions an estimate carries, 0-based (as ``agents.node`` keeps them)."""
        return () if est.fdi is None or not est.fdi.excl else tuple((t - 1, e) for t, e in est.fdi.excl)

    def fdi_step(self, k: int, xhat: FloatArray, got: Sequence[FloatArray],
                 carried: Sequence[tuple[tuple[int, int], ...]], pos: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Step k with the neighbour estimates ``got`` (by sender id) and what each carried: the next estimate and
        the command."""
        from agents.fdi import agent_fdi_step, all_up
        from agents.observer import sum_neighbours

        det = self.det
        for c in carried:
            if c:
                det.merge(0, c)
        events = det.enter(k)
        judging = self.arm.judging(k, self.fdi.arm_after, 0)
        nxt, u, judged = agent_fdi_step(det, k, xhat, sum_neighbours(xhat, got), len(got), self.idx, pos,
                                        self.desired(k), self.desired_team, self.sc.gains, self.sc.dt,
                                        all_up(self.n), judging)
        self.events += events + judged
        self.z_prev = det.z[0]
        return nxt, u

    def encode_estimate(self, k: int, xhat: FloatArray) -> bytes:
        fdi = wire.EstimateFdi(self.z_prev, tuple((t + 1, e) for t, e in self.det.carried(0)),
                               self.det.command_offset(0))
        return wire.encode_estimate(self.robot, k, self.sc.time(k), 0, xhat, fdi)
