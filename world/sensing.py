"""What the robots' localization reports: the true position plus seeded Gaussian noise.

Floor 1 (pure): numpy in, numpy out. The noise of robot i at step k is a pure
function of (seed, i, k) (:func:`topology.crng.position_noise`), so the world
process and the reference simulator draw exactly the same numbers whatever
order they draw them in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from topology.crng import position_noise

__all__ = ["measured_positions"]


def measured_positions(x: NDArray[np.float64], step: int, *, seed: int, std: float) -> NDArray[np.float64]:
    """Measured positions of every robot at ``step``: ``x + noise``, shape (N, n) [m].

    Parameters
    ----------
    x : ndarray, shape (N, n)
        True positions [m].
    step : int
        The step k the measurement belongs to.
    seed : int
        The scenario's seed.
    std : float
        Standard deviation of each coordinate's noise [m]; 0 returns ``x`` itself.
    """
    if std == 0.0:
        return x
    robots = np.arange(1, x.shape[0] + 1)
    return x + position_noise(seed, robots, step, x.shape[1], std)
