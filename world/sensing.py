"""What the robots' localization reports: the true position plus seeded Gaussian noise.

Floor 1 (pure): numpy in, numpy out. The noise of robot i at step k is a pure
function of (seed, i, k) (:func:`topology.crng.position_noise`), so the world
process and the reference simulator draw exactly the same numbers whatever
order they draw them in.

The noise is drawn a block of :data:`NOISE_BLOCK_STEPS` steps at a time and
kept (a memo of a pure function: the same numbers, element for element, as
one step's draw; the world and the simulator both read the block). Drawing one
step alone cost the world about a quarter of its time per lockstep step, almost
all of it numpy's per-call overhead on a handful of numbers.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from topology.crng import position_noise

#: Steps of noise drawn in one call (and kept, read-only; 64 x N x n floats).
NOISE_BLOCK_STEPS = 64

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
    block = _noise_block(int(seed), x.shape[0], x.shape[1], float(std), step // NOISE_BLOCK_STEPS)
    noisy: NDArray[np.float64] = x + block[step % NOISE_BLOCK_STEPS]
    return noisy


@functools.lru_cache(maxsize=2)
def _noise_block(seed: int, n_agents: int, dim: int, std: float, block: int) -> NDArray[np.float64]:
    """Noise of steps ``block * B .. block * B + B - 1`` (B = NOISE_BLOCK_STEPS), shape (B, N, n), read-only."""
    steps = np.arange(block * NOISE_BLOCK_STEPS, (block + 1) * NOISE_BLOCK_STEPS)[:, None, None]
    robots = np.arange(1, n_agents + 1)
    out = position_noise(seed, robots[None, :], steps, dim, std)  # type: ignore[arg-type]
    out.flags.writeable = False
    return out
