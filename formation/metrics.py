"""Error series, settling times and ``summary.json``, shared by ``formation sim`` and ``formation run``.

Floor 5 (the application): pure numpy on traces.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.controller import Desired
from agents.tasks import FloatArray


def estimation_error(x: FloatArray, xhat: FloatArray) -> FloatArray:
    r"""``max_i ||ix^ - x||`` in :math:`\mathbb{R}^{Nn}`; x (T, N, n), xhat (T, N, N, n) -> (T,).

    A robot whose estimate is NaN at a step (it was down) is left out of that
    step's maximum; a step with every robot down is NaN.
    """
    diff = xhat - x[:, None, :, :]
    per_robot = np.sqrt((diff**2).sum(axis=(2, 3)))
    worst = np.where(np.isnan(per_robot), -np.inf, per_robot).max(axis=1)
    return np.where(worst >= 0, worst, np.nan)


def centroid_error(x: FloatArray, des: Desired) -> FloatArray:
    r""":math:`\|\sigma_{1,d} - \sigma_1(x)\|` with the true positions, (T,)."""
    return np.linalg.norm(des.sigma1 - x.mean(axis=1), axis=-1)


def formation_error(x: FloatArray, des: Desired) -> FloatArray:
    r""":math:`\|\sigma_{2,d} - \sigma_2(x)\|` in :math:`\mathbb{R}^{(N-1)n}`, (T,)."""
    return np.sqrt(((des.sigma2 - np.diff(x, axis=1)) ** 2).sum(axis=(1, 2)))


def settling_time(t: FloatArray, err: FloatArray, tolerance: float) -> float | None:
    """The smallest t_k after which ``err`` stays below ``tolerance`` to the end.

    0.0 if it always was, None if it ends above (or is not finite at the end).
    """
    above = ~(err < tolerance)
    if above[-1]:
        return None
    if not above.any():
        return 0.0
    last = int(np.nonzero(above)[0][-1])
    return float(t[last + 1])


def on_grid(t: float | None, dt: float) -> float | None:
    """A time t_k = k dt as the shortest float that prints as k dt (32.55, not 32.550000000000004)."""
    if t is None:
        return None
    return float(f"{round(t / dt) * dt:.12g}")


def summary(
    scenario_name: str,
    n_agents: int,
    dim: int,
    duration: float,
    dt: float,
    tolerance: float,
    lambda_m: float,
    ko_bound: float,
    t: FloatArray,
    errors: dict[str, FloatArray],
    wall_time: float,
    **extra: Any,
) -> dict[str, Any]:
    """The exact ``summary.json`` document (README: "Outputs"); ``extra`` keys are appended."""
    def final(name: str) -> float | None:
        value = float(errors[name][-1])
        return value if np.isfinite(value) else None

    doc: dict[str, Any] = {
        "scenario": scenario_name,
        "n_agents": n_agents,
        "dim": dim,
        "duration": duration,
        "dt": dt,
        "tolerance": tolerance,
        "lambda_m": lambda_m,
        "ko_bound": ko_bound,
        "final": {
            "estimation_error": final("estimation_error"),
            "centroid_error": final("centroid_error"),
            "formation_error": final("formation_error"),
        },
        "settling_time": {
            "estimation": on_grid(settling_time(t, errors["estimation_error"], tolerance), dt),
            "centroid": on_grid(settling_time(t, errors["centroid_error"], tolerance), dt),
            "formation": on_grid(settling_time(t, errors["formation_error"], tolerance), dt),
        },
        "wall_time": round(wall_time, 3),
    }
    doc.update(extra)
    return doc
