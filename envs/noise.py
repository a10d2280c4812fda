"""Explicit, replayable Gaussian noise for the physics kernels.

Each world of a :func:`swarm_rl.envs.physics.step` call gets one 64-bit key drawn from the
caller's ``numpy.random.Generator``; inside the numba kernel the key seeds a xoshiro256** stream
(via splitmix64) and Gaussians come from a 256-layer ziggurat (numpy's construction). Streams are
per world, so results do not depend on the thread count, and a key replays a step's noise exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["draw_keys", "seed_state", "next_u64", "next_double", "standard_normal", "normals"]


def draw_keys(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` independent 64-bit stream keys from ``rng`` (the only randomness a step consumes)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")
    return rng.integers(0, np.iinfo(np.uint64).max, size=n, dtype=np.uint64, endpoint=True)


def _ziggurat_tables(layers: int = 256, r: float = 3.6541528853610088, v: float = 4.92867323399e-3):
    """Marsaglia-Tsang ziggurat tables with 52-bit mantissas (the layout numpy uses)."""
    m1 = float(2**52)
    ki = np.zeros(layers, dtype=np.uint64)
    wi = np.zeros(layers)
    fi = np.zeros(layers)
    dn = tn = r
    q = v / math.exp(-0.5 * dn * dn)
    ki[0] = np.uint64((dn / q) * m1)
    ki[1] = 0
    wi[0] = q / m1
    wi[layers - 1] = dn / m1
    fi[0] = 1.0
    fi[layers - 1] = math.exp(-0.5 * dn * dn)
    for i in range(layers - 2, 0, -1):
        dn = math.sqrt(-2.0 * math.log(v / dn + math.exp(-0.5 * dn * dn)))
        ki[i + 1] = np.uint64((dn / tn) * m1)
        tn = dn
        fi[i] = math.exp(-0.5 * dn * dn)
        wi[i] = dn / m1
    return ki, wi, fi


_KI, _WI, _FI = _ziggurat_tables()
_ZIG_R = 3.6541528853610088
_ZIG_INV_R = 1.0 / _ZIG_R
_MASK52 = np.uint64(0x000FFFFFFFFFFFFF)


@njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@njit(cache=True)
def seed_state(key, state):
    """Fill the 4-word xoshiro256** ``state`` from a 64-bit ``key`` with splitmix64."""
    z = np.uint64(key)
    for i in range(4):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        t = z
        t = (t ^ (t >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        t = (t ^ (t >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        state[i] = t ^ (t >> np.uint64(31))


@njit(cache=True, inline="always")
def _xoshiro_step(s0, s1, s2, s3):
    """One xoshiro256** step on the state words: (output word, new s0, s1, s2, s3)."""
    result = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    return result, s0, s1, s2, _rotl(s3, 45)


@njit(cache=True, inline="always")
def next_u64(state):
    result, state[0], state[1], state[2], state[3] = _xoshiro_step(state[0], state[1], state[2],
                                                                    state[3])
    return result


@njit(cache=True, inline="always")
def next_double(state):
    """Uniform in [0, 1) with 53 random bits."""
    return float(next_u64(state) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, inline="always")
def _ziggurat_word(r):
    """Layer index, 52-bit magnitude and signed candidate draw of a first ziggurat word r."""
    idx = np.intp(r & np.uint64(0xFF))
    r = r >> np.uint64(8)
    rabs = (r >> np.uint64(1)) & _MASK52
    x = float(rabs) * _WI[idx]
    if r & np.uint64(1):
        x = -x
    return idx, rabs, x


@njit(cache=True)
def standard_normal(state):
    """One N(0, 1) draw (ziggurat; ~99% of draws take the one-word fast path)."""
    idx, rabs, x = _ziggurat_word(next_u64(state))
    if rabs < _KI[idx]:
        return x
    return _finish_normal(state, idx, rabs, x)


@njit(cache=True)
def normals(key, n):
    """``n`` draws of the stream ``key`` (for tests and for inspecting a step's noise)."""
    state = np.empty(4, dtype=np.uint64)
    seed_state(key, state)
    out = np.empty(n)
    for i in range(n):
        out[i] = standard_normal(state)
    return out


@njit(cache=True)
def fill_normals(state, out, count):
    """Write ``count`` N(0, 1) draws into ``out[:count]``: the same stream as ``count`` calls of
    :func:`standard_normal`, with the generator state held in registers on the fast path."""
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    for k in range(count):
        r, s0, s1, s2, s3 = _xoshiro_step(s0, s1, s2, s3)
        idx, rabs, x = _ziggurat_word(r)
        if rabs < _KI[idx]:
            out[k] = x
            continue
        # slow path (~1%): finish this draw exactly as standard_normal would
        state[0], state[1], state[2], state[3] = s0, s1, s2, s3
        out[k] = _finish_normal(state, idx, rabs, x)
        s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    state[0], state[1], state[2], state[3] = s0, s1, s2, s3


@njit(cache=True)
def _finish_normal(state, idx, rabs, x):
    """The rejection branch of the ziggurat for a first word that missed the fast path."""
    while True:
        if idx == 0:
            while True:
                xx = -_ZIG_INV_R * math.log1p(-next_double(state))
                yy = -math.log1p(-next_double(state))
                if yy + yy > xx * xx:
                    if (rabs >> np.uint64(8)) & np.uint64(1):
                        return -(_ZIG_R + xx)
                    return _ZIG_R + xx
        elif (_FI[idx - 1] - _FI[idx]) * next_double(state) + _FI[idx] < math.exp(-0.5 * x * x):
            return x
        # rejected: draw a fresh first word, as standard_normal does
        idx, rabs, x = _ziggurat_word(next_u64(state))
        if rabs < _KI[idx]:
            return x
