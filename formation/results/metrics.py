"""Error series, settling times and ``summary.json``, shared by ``formation sim`` and ``formation run``.

Floor 5 (the application): pure numpy on traces.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.controller import Desired
from agents.references import team_segments, team_sigma2
from agents.tasks import FloatArray, positions_of_tasks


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


def team_from_exclusions(n_steps: int, n_agents: int, excluded: dict[int, int]) -> np.ndarray | None:
    """(K+1, N) bool: who is in the team at each step, from ``{robot (1-based): step its exclusion took
    effect}``; None when nobody was excluded (everyone, always)."""
    if not excluded:
        return None
    team = np.ones((n_steps + 1, n_agents), dtype=bool)
    for robot, step in excluded.items():
        team[max(step, 0):, robot - 1] = False
    return team


def desired_positions(sigma1_d: FloatArray, sigma2_d: FloatArray, team: np.ndarray | None = None) -> FloatArray:
    """(T, N, n): every robot's desired place, sigma1_d plus the mean-free offsets of sigma2_d; with a team
    (``sigma2_d`` then the team's, :func:`team_sigma2`), the team's places and NaN for the robots out of it."""
    if team is None:
        return positions_of_tasks(sigma1_d, sigma2_d)
    out = np.full(sigma2_d.shape[:1] + (sigma2_d.shape[1] + 1, sigma2_d.shape[2]), np.nan)
    for a, b, members in team_segments(team, sigma2_d.shape[0]):
        if members is None:
            out[a:b] = positions_of_tasks(sigma1_d[a:b], sigma2_d[a:b])
        elif members.any():
            m = int(members.sum())
            out[a:b, members] = positions_of_tasks(sigma1_d[a:b], sigma2_d[a:b, : m - 1])
    return out


def task_deviations(x: FloatArray, sigma1_d: FloatArray, sigma2_d: FloatArray,
                    team: np.ndarray | None = None) -> tuple[FloatArray, FloatArray]:
    r"""The task errors :math:`\tilde\sigma_1` (T, n) and :math:`\tilde\sigma_2` (T, N-1, n) on true
    positions, over the team (``team``; :math:`\tilde\sigma_2` NaN-padded when robots are out of it)."""
    s1 = np.empty_like(sigma1_d)
    s2 = np.empty_like(sigma2_d)
    for a, b, members in team_segments(team, x.shape[0]):
        if members is not None and not members.any():
            s1[a:b] = s2[a:b] = np.nan
            continue
        xt = x[a:b] if members is None else x[a:b][:, members]
        s1[a:b] = sigma1_d[a:b] - xt.mean(axis=1)
        s2[a:b] = sigma2_d[a:b] - team_sigma2(x[a:b], members)
    return s1, s2


def team_errors(x: FloatArray, xhat: FloatArray, sigma1_d: FloatArray, sigma2_d: FloatArray,
                team: np.ndarray | None) -> dict[str, FloatArray]:
    """The three error series over the team: the robots not excluded at each step.

    With nobody excluded, :func:`estimation_error`, :func:`centroid_error` and
    :func:`formation_error` exactly. With exclusions, the estimation error is
    the worst team robot's estimate of the team's robots, the centroid the
    team's mean, the formation the team's consecutive differences against
    ``sigma2_d`` (already the team's, NaN-padded: :func:`team_sigma2`).
    """
    steps = x.shape[0]
    est, cen, form = np.empty(steps), np.empty(steps), np.empty(steps)
    for a, b, members in team_segments(team, steps):
        if members is None:
            est[a:b] = estimation_error(x[a:b], xhat[a:b])
            cen[a:b] = np.linalg.norm(sigma1_d[a:b] - x[a:b].mean(axis=1), axis=-1)
            form[a:b] = np.sqrt(((sigma2_d[a:b] - np.diff(x[a:b], axis=1)) ** 2).sum(axis=(1, 2)))
            continue
        if not members.any():
            est[a:b] = cen[a:b] = form[a:b] = np.nan
            continue
        xt = x[a:b][:, members]
        est[a:b] = estimation_error(xt, xhat[a:b][:, members][:, :, members])
        cen[a:b] = np.linalg.norm(sigma1_d[a:b] - xt.mean(axis=1), axis=-1)
        m = int(members.sum())
        dev = sigma2_d[a:b, : m - 1] - np.diff(xt, axis=1)
        form[a:b] = np.sqrt((dev**2).sum(axis=(1, 2)))
    return {"estimation_error": est, "centroid_error": cen, "formation_error": form}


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
