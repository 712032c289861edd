"""Counter-based random numbers: a pure function of integer keys.

Floor 1 (pure): numpy in, numpy out.

A distributed run must reproduce exactly the losses and the measurement noise of
the reference simulator, whatever process draws them and in whatever order, so
each draw is a hash (splitmix64 finalizer) of ``(seed, stream, a, b, step)``
rather than the next value of a stateful generator. Vectorized over numpy arrays.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)

STREAM_LOSS = 1
STREAM_NOISE = 2
STREAM_BURST_STATE = 3  # the Gilbert-Elliott chain of a bursty link: its state transitions
STREAM_BURST_LOSS = 4  # ... and the loss drawn in its state
STREAM_SENSOR_NOISE = 5  # a noise burst on a robot's measured position
STREAM_JITTER = 6  # real time: a message's extra delay on a jittery link
STREAM_LIE_NOISE = 7  # a lie of mode "noise": what a liar adds to the blocks it publishes


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    z = z ^ (z >> np.uint64(30))
    z = z * _M1
    z = z ^ (z >> np.uint64(27))
    z = z * _M2
    return z ^ (z >> np.uint64(31))


def hash_keys(*keys: ArrayLike) -> NDArray[np.uint64]:
    """Hash integer keys (broadcast together) to uint64."""
    with np.errstate(over="ignore"):
        h: NDArray[np.uint64] | np.uint64 = np.uint64(0x2545F4914F6CDD1D)
        for k in keys:
            k64 = np.asarray(k, dtype=np.int64).astype(np.uint64)
            h = _mix(h ^ (k64 + _GOLD + (h << np.uint64(6)) + (h >> np.uint64(2))))
        return np.asarray(h, dtype=np.uint64)


def uniform(*keys: ArrayLike) -> NDArray[np.float64]:
    """Uniform in [0, 1) from integer keys, 53 bits."""
    return (hash_keys(*keys) >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)


def normal(*keys: ArrayLike) -> NDArray[np.float64]:
    """Standard normal from integer keys (Box-Muller on two derived uniforms)."""
    u1 = uniform(*keys, 1)
    u2 = uniform(*keys, 2)
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2 * np.pi * u2)


def message_lost(seed: int, sender: ArrayLike, receiver: ArrayLike, step: ArrayLike,
                 p: ArrayLike) -> NDArray[np.bool_]:
    """Bernoulli(p) loss of the message ``sender -> receiver`` (1-based ids) at ``step``."""
    return uniform(seed, STREAM_LOSS, sender, receiver, step) < np.asarray(p, dtype=np.float64)


def position_noise(seed: int, robot: ArrayLike, step: int, dim: int, std: float) -> NDArray[np.float64]:
    """Gaussian measurement noise of robot(s) ``robot`` (1-based) at ``step``, shape (..., dim) [m]."""
    r = np.asarray(robot)[..., None]
    return std * normal(seed, STREAM_NOISE, r, step, np.arange(dim))
