"""Counter-based random numbers, one independent stream family per run.

Why counter-based: the world is stepped for R runs at once, and a batch must give, bit for bit,
the trajectories of R single-run worlds with the same seeds. A stateful generator per run would
need a Python loop over runs every step (too slow at R = 2000) or chunked pre-draws whose memory
grows with R. Instead every number is a pure function of

    (run seed, episode, stream, step, item index)

hashed with the SplitMix64 finaliser (Steele, Lea, Flood 2014). Run r's numbers never depend on
R, on the other runs, or on how many numbers were drawn before, so batching, chunking, drawing
only for a subset (RWP arrivals) and re-running are all exactly reproducible.

Construction: key_r = mix(seed_r ^ K0); salt = mix(episode, stream, step) in Python integers;
value(i) = mix((key_r ^ salt) + (i + 1) * GOLDEN). For a fixed (key, salt) this is exactly the
SplitMix64 output sequence, whose statistical quality is well established (it passes BigCrush).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
_C1 = 0xBF58476D1CE4E5B9
_C2 = 0x94D049BB133111EB
_K0 = 0x5DEECE66D2545F49

_U32 = 1.0 / 4294967296.0
_U53 = 1.0 / 9007199254740992.0


def mix_int(x: int) -> int:
    """SplitMix64 finaliser on a Python int (for salts: no numpy overflow semantics)."""
    x &= MASK64
    x = ((x ^ (x >> 30)) * _C1) & MASK64
    x = ((x ^ (x >> 27)) * _C2) & MASK64
    return x ^ (x >> 31)


_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_UC1, _UC2, _UGOLDEN = np.uint64(_C1), np.uint64(_C2), np.uint64(GOLDEN)


def mix_array(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser in place on a uint64 array (wrapping multiply)."""
    tmp = np.empty_like(x)
    np.right_shift(x, _S30, tmp)
    np.bitwise_xor(x, tmp, x)
    np.multiply(x, _UC1, x)
    np.right_shift(x, _S27, tmp)
    np.bitwise_xor(x, tmp, x)
    np.multiply(x, _UC2, x)
    np.right_shift(x, _S31, tmp)
    np.bitwise_xor(x, tmp, x)
    return x


_SALT_BASE: dict[tuple[int, int], int] = {}


def _salt_base(episode: int, stream: int) -> int:
    """mix(mix(episode + C) ^ stream), memoised (a pure function of its arguments)."""
    b = _SALT_BASE.get((episode, stream))
    if b is None:
        if len(_SALT_BASE) > 4096:
            _SALT_BASE.clear()
        b = _SALT_BASE[(episode, stream)] = mix_int(mix_int(episode + 0x1234567) ^ stream)
    return b


def salt(episode: int, stream: int, step: int) -> int:
    """One 64-bit value naming a (episode, stream, step) draw."""
    return mix_int(_salt_base(episode, stream) ^ (step & MASK64))


class RunRNG:
    """Random numbers for R runs; run r depends only on seeds[r]."""

    def __init__(self, seeds: Sequence[int]):
        keys = [mix_int((int(s) & MASK64) ^ _K0) for s in seeds]
        self.keys = np.array(keys, dtype=np.uint64)
        self._key_ints = keys
        self._ctr_cache: dict[int, np.ndarray] = {}

    @property
    def R(self) -> int:
        return len(self.keys)

    def _ctr(self, n: int) -> np.ndarray:
        ctr = self._ctr_cache.get(n)
        if ctr is None:
            idx = np.arange(1, n + 1, dtype=np.uint64)
            ctr = idx * _UGOLDEN
            self._ctr_cache[n] = ctr
        return ctr

    def bits(self, episode: int, stream: int, step: int, n: int) -> np.ndarray:
        """(R, n) uint64: item i of run r."""
        s = salt(episode, stream, step)
        if len(self._key_ints) == 1:  # one run: the key is a scalar
            x = self._ctr(n) + np.uint64(self._key_ints[0] ^ s)
            return mix_array(x[None, :])
        base = np.bitwise_xor(self.keys, np.uint64(s))
        x = np.add(base[:, None], self._ctr(n)[None, :])
        return mix_array(x)

    def bits_steps(self, episode: int, stream: int, step0: int, steps: int, n: int) -> np.ndarray:
        """(R, steps, n) uint64: bits(episode, stream, step0 + s, n) for s < steps, in one go
        (the same values: each is a pure function of its own coordinates)."""
        b = np.uint64(_salt_base(episode, stream))
        # salt(episode, stream, step) for each step, with mix_array (the same function)
        steps_u = np.arange(step0, step0 + steps, dtype=np.int64).astype(np.uint64)
        salts = mix_array(np.bitwise_xor(steps_u, b))
        base = np.bitwise_xor(self.keys[:, None], salts[None, :])
        x = np.add(base[:, :, None], self._ctr(n)[None, None, :])
        return mix_array(x)

    def bits_at(
        self, episode: int, stream: int, step: int, runs: np.ndarray, items: np.ndarray
    ) -> np.ndarray:
        """The same values as bits(...)[runs, items], computed only for those pairs."""
        s = np.uint64(salt(episode, stream, step))
        base = np.bitwise_xor(self.keys[runs], s)
        ctr = (items.astype(np.uint64) + np.uint64(1)) * np.uint64(GOLDEN)
        return mix_array(base + ctr)

    def uniform(self, episode: int, stream: int, step: int, n: int) -> np.ndarray:
        """(R, n) float64 in (0, 1), 53-bit resolution."""
        return to_uniform53(self.bits(episode, stream, step, n))

    def uniform_pair(
        self, episode: int, stream: int, step: int, n: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Two (R, n) float64 arrays in (0, 1) with 32-bit resolution from one hash each:
        half the hashing cost where 2^-32 resolution is ample (mobility)."""
        return to_uniform_pair(self.bits(episode, stream, step, n))


def to_uniform53(x: np.ndarray) -> np.ndarray:
    return ((x >> np.uint64(11)).astype(np.float64) + 0.5) * _U53


def to_uniform_pair(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hi = ((x >> np.uint64(32)).astype(np.float64) + 0.5) * _U32
    lo = ((x & np.uint64(0xFFFFFFFF)).astype(np.float64) + 0.5) * _U32
    return hi, lo


def box_muller(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two independent standard normals from two uniforms in (0, 1)."""
    r = np.sqrt(-2.0 * np.log(u1))
    t = (2.0 * np.pi) * u2
    return r * np.cos(t), r * np.sin(t)
