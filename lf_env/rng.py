"""Counter-based random numbers, so that a world's noise does not depend on its batch.

A draw is a pure hash (SplitMix64's finaliser) of (the world's 64-bit key, step counter,
stream id, element index): world b of a batch sees exactly what a lone world with the same
key sees.
"""

from __future__ import annotations

import math

import numpy as np

from lf_env.jit import jit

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
    "normal_row",
    "row_base",
    "seed_key",
    "uniform",
    "unit",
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


_S11, _S27, _S30, _S31 = np.uint64(11), np.uint64(27), np.uint64(30), np.uint64(31)


@jit
def mix(z: np.uint64) -> np.uint64:
    """SplitMix64's finaliser of one 64-bit word (wrapping arithmetic)."""
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@jit
def _mix_all(z: np.ndarray, out: np.ndarray) -> None:
    for i in range(z.shape[0]):
        out[i] = mix(z[i])


def _mix(z: np.ndarray) -> np.ndarray:
    """:func:`mix` of every word of a uint64 array of any shape."""
    z = np.asarray(z, dtype=np.uint64)
    out = np.empty(z.shape, dtype=np.uint64)
    _mix_all(np.ascontiguousarray(z).reshape(-1), out.reshape(-1))
    return out if out.ndim else out[()]


@jit
def row_base(key: np.uint64, counter: np.uint64, stream: int) -> np.uint64:
    """The hash of (key, stream, counter) that a row's element hashes start from (a
    building block of the kernels that draw: pass ``counter`` as a uint64)."""
    base = mix(key ^ (np.uint64(stream + 1) * _STREAM))
    return mix(base + counter * _COUNTER)


@jit
def unit(base: np.uint64, element: int) -> float:
    """The uniform in (0, 1) of element ``element`` (from 1) of a row (:func:`row_base`):
    the top 53 bits of its hash, centred in their interval (``unit(base, j + 1)`` is
    element j of :func:`uniform`'s row)."""
    bits = mix(base + np.uint64(element) * _ELEMENT) >> _S11
    return (float(bits) + 0.5) * (1.0 / 9007199254740992.0)


@jit
def normal_row(key: np.uint64, counter: np.uint64, stream: int, out: np.ndarray) -> None:
    """One row of :func:`normal` into ``out [2P]``: Box-Muller on uniforms 1..P (radius)
    and P+1..2P (angle), both outputs of each pair used."""
    pairs = out.shape[0] // 2
    base = row_base(key, counter, stream)
    for j in range(pairs):
        radius = math.sqrt(math.log(unit(base, j + 1)) * -2.0)
        angle = unit(base, pairs + j + 1) * (2.0 * np.pi)
        out[j] = radius * math.cos(angle)
        out[pairs + j] = radius * math.sin(angle)


@jit
def _uniform_rows(key, counter, stream, out) -> None:
    for r in range(out.shape[0]):
        base = row_base(key[r], counter[r], stream)
        for j in range(out.shape[1]):
            out[r, j] = unit(base, j + 1)


@jit
def _normal_rows(key, counter, stream, out) -> None:
    for r in range(out.shape[0]):
        normal_row(key[r], counter[r], stream, out[r])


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
    key, counter = _keys(key, counter)
    out = np.empty((key.shape[0], size))
    _uniform_rows(key, counter, stream, out)
    return out


def normal(key: np.ndarray, counter: np.ndarray, stream: int, size: int) -> np.ndarray:
    """Standard normal draws ``[B, size]`` (Box-Muller, both outputs of each pair used)."""
    key, counter = _keys(key, counter)
    out = np.empty((key.shape[0], 2 * ((size + 1) // 2)))
    _normal_rows(key, counter, stream, out)
    return out if size == out.shape[1] else out[:, :size]


def _keys(key: np.ndarray, counter: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keys ``[B]`` and counters broadcast to them, as contiguous uint64."""
    key = np.ascontiguousarray(key, dtype=np.uint64)
    counter = np.asarray(counter, dtype=np.uint64)
    if counter.shape != key.shape:
        counter = np.broadcast_to(counter, key.shape)
    return key, np.ascontiguousarray(counter)
