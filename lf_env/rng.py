"""Counter-based random numbers, so that a world's noise does not depend on its batch.

A draw is a pure hash (SplitMix64's finaliser) of (the world's 64-bit key, step counter,
stream id, element index): world b of a batch sees exactly what a lone world with the same
key sees.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "STREAM_BROADCAST",
    "STREAM_DROPOUT",
    "STREAM_IMU_DRIFT",
    "STREAM_NAN",
    "STREAM_INIT",
    "STREAM_MISCLASS",
    "STREAM_SENSOR",
    "STREAM_SENSOR_INIT",
    "episode_key",
    "normal",
    "seed_key",
    "uniform",
]

#: Stream ids of the world's draws; each use has its own, so the uses stay independent.
STREAM_INIT = 0  # initial relative states and the episode's speed jitter
STREAM_SENSOR_INIT = 1  # stationary initial states of the sensor-noise processes
STREAM_SENSOR = 2  # sensor-noise innovations, one draw per frame
STREAM_MISCLASS = 3  # bearing-bin slips of the surrogate classifier
STREAM_DROPOUT = 4  # detection-dropout faults (lf_env.config.FaultConfig)
STREAM_BROADCAST = 5  # broadcast-loss faults
STREAM_IMU_DRIFT = 6  # the sign of each follower's IMU drift, per episode
STREAM_NAN = 7  # NaN-measurement faults

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_STREAM = np.uint64(0xD1B54A32D192ED03)
_COUNTER = np.uint64(0x8CB92BA72F3D8DD7)
_ELEMENT = np.uint64(0xE7037ED1A0B428DB)
_MASK64 = (1 << 64) - 1


_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def _mix(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = z + _GOLDEN
        if not isinstance(z, np.ndarray) or z.ndim == 0:
            z = (z ^ (z >> _S30)) * _MIX1
            z = (z ^ (z >> _S27)) * _MIX2
            return z ^ (z >> _S31)
        # The same arithmetic in place on the fresh array (no temporaries per operation).
        t = z >> _S30
        z ^= t
        z *= _MIX1
        np.right_shift(z, _S27, out=t)
        z ^= t
        z *= _MIX2
        np.right_shift(z, _S31, out=t)
        z ^= t
        return z


def seed_key(seed: int | np.ndarray) -> np.ndarray:
    """64-bit world keys from non-negative integer seeds (an array of any shape, or one int).

    A seed below 2**64 is mixed as the 64-bit word it is. A larger one (a Python int:
    Gymnasium accepts every non-negative int) is first hashed to one 64-bit word with
    :class:`numpy.random.SeedSequence`, which reads all of its bits; two seeds then share a
    key only if their words collide (probability 2**-64 for a pair).
    """
    if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 1 << 64:
        seed = np.random.SeedSequence(seed).generate_state(1, np.uint64)[0]
    seed = np.asarray(seed)
    if seed.dtype.kind not in "iu" or np.any(seed < 0):
        raise ValueError(f"seeds must be non-negative integers, got {seed!r}")
    return _mix(_mix(seed.astype(np.uint64) & np.uint64(_MASK64)))


def episode_key(world_key: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """Key of one episode of a world (episode counts resets since the last seeding)."""
    with np.errstate(over="ignore"):
        return _mix(world_key ^ (np.asarray(episode, dtype=np.uint64) * _COUNTER))


def _bits(key: np.ndarray, counter: np.ndarray, stream: int, size: int) -> np.ndarray:
    """``[B, size]`` uint64 hashes for keys ``[B]`` at counters ``[B]``."""
    with np.errstate(over="ignore"):
        base = _mix(key ^ (np.uint64(stream + 1) * _STREAM))
        base = _mix(base + np.asarray(counter, dtype=np.uint64) * _COUNTER)
        elements = np.arange(1, size + 1, dtype=np.uint64) * _ELEMENT
        return _mix(base[:, None] + elements[None, :])


def uniform(key: np.ndarray, counter: np.ndarray, stream: int, size: int) -> np.ndarray:
    """Uniform draws in (0, 1).

    Args:
        key: ``[B]`` uint64 episode keys.
        counter: ``[B]`` step counters (or a scalar).
        stream: Small integer naming what the draw is for (keeps uses independent).
        size: Draws per world.

    Returns:
        ``[B, size]`` float64 in the open interval (0, 1).
    """
    counter = np.broadcast_to(np.asarray(counter, dtype=np.uint64), key.shape)
    bits = _bits(key, counter, stream, size)
    np.right_shift(bits, np.uint64(11), out=bits)
    out = bits.astype(np.float64)
    out += 0.5
    out *= 1.0 / 9007199254740992.0
    return out


def normal(key: np.ndarray, counter: np.ndarray, stream: int, size: int) -> np.ndarray:
    """Standard normal draws ``[B, size]`` (Box-Muller, both outputs of each pair used)."""
    pairs = (size + 1) // 2
    u = uniform(key, counter, stream, 2 * pairs)
    radius = np.log(u[:, :pairs])
    radius *= -2.0
    np.sqrt(radius, out=radius)
    angle = u[:, pairs:] * (2.0 * np.pi)
    out = np.empty((u.shape[0], 2 * pairs))
    np.multiply(radius, np.cos(angle), out=out[:, :pairs])
    np.sin(angle, out=angle)
    np.multiply(radius, angle, out=out[:, pairs:])
    return out if size == 2 * pairs else out[:, :size]
