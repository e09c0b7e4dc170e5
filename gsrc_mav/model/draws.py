"""Index-addressed random draws: every random number of the model is a pure function of its address.

A transmission's two draws -- the uniform that decides LoS (Eq. 2) and the Rayleigh power gain |beta|^2 (Eq. 1) --
are addressed by (stream, command index i, repetition index k, copy). ``stream`` is a 64-bit key, one per Monte
Carlo run (:func:`stream_key`), and ``copy`` counts earlier frames with the same command index (0 in the
simulator; a GCS may send several setpoints per TTI through the proxy). Because a draw depends on nothing but its
address, the event engine, the array engine and the socket proxy draw the same numbers for the same command and
repetition, whatever order they visit them in: a socket run has a simulator twin at any K_max and T_rep, and the
array engine is checked run by run against the event engine (docs/design.md §3).

The generator is counter-based, as Philox and Random123 are: a draw is a hash of its address, here splitmix64's
finaliser applied twice (Steele et al., OOPSLA 2014), which passes BigCrush on counters. It is written twice, for
Python ints (one draw at a time, exact 64-bit arithmetic by masking) and for numpy uint64 arrays (wrapping
arithmetic); both give the same bits, a test pins that.
"""

from __future__ import annotations

import numpy as np

MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_M1, _M2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
_TWO_M53 = 2.0 ** -53
# Address layout of the counter: which (1 bit) | copy (8 bits) | k (12 bits) | i (the rest, < 2^43).
_WHICH_LOS, _WHICH_FADE = 0, 1
K_LIMIT = 1 << 12
COPY_LIMIT = 1 << 8


def _mix(z: int) -> int:
    z = ((z ^ (z >> 30)) * _M1) & MASK64
    z = ((z ^ (z >> 27)) * _M2) & MASK64
    return z ^ (z >> 31)


def stream_key(seed: int, run: int = 0, vehicle: int = 0) -> int:
    """The 64-bit stream of Monte Carlo run ``run`` under master ``seed``: SeedSequence(seed, spawn_key=(run,));
    a fleet's vehicle v > 0 draws from spawn_key=(run, 0, v), so vehicle 0's draws are the single UAV's and no
    vehicle's meets the socket proxy's per-side streams, (0, 1 + side) and (0, 3 + side).

    ``gsrc-mav up --seed S`` is run 0 of ``gsrc-mav simulate --seed S``.
    """
    key = (run,) if vehicle == 0 else (run, 0, vehicle)
    return int(np.random.SeedSequence(seed, spawn_key=key).generate_state(1, np.uint64)[0])


def stream_keys(seed: int, runs: int, vehicle: int = 0) -> np.ndarray:
    """:func:`stream_key` of runs 0..runs-1 (of one vehicle), as uint64."""
    return np.array([stream_key(seed, r, vehicle) for r in range(runs)], dtype=np.uint64)


def _counter(i: int, k: int, copy: int, which: int) -> int:
    return (((i * K_LIMIT + k) * COPY_LIMIT + copy) << 1) | which


def _uniform_at(stream: int, counter: int) -> float:
    h = _mix((stream ^ _mix((counter + _GOLDEN) & MASK64)) & MASK64)
    return (h >> 11) * _TWO_M53


def uniform(stream: int, i: int, k: int, copy: int, which: int) -> float:
    """One uniform in [0, 1) at an address (Python ints)."""
    return _uniform_at(stream, _counter(i, k, copy, which))


def fading_from_uniform(u):
    """|beta|^2 ~ Exp(1) by inversion: -log(1 - u), u in [0, 1). numpy's log1p for scalars and arrays alike, so
    both engines round the same way."""
    return -np.log1p(-u)


class CommandDraws:
    """The draws of one command: repetition k's (u_LoS, |beta|^2)."""

    __slots__ = ("stream", "i", "copy")

    def __init__(self, stream: int, i: int, copy: int = 0):
        if not 0 <= copy < COPY_LIMIT:
            copy %= COPY_LIMIT        # a 257th copy of one index reuses draws; nothing of the model needs more
        self.stream, self.i, self.copy = stream, i, copy

    def repetition(self, k: int) -> tuple[float, float]:
        if not 1 <= k < K_LIMIT:
            raise ValueError(f"repetition index {k} outside 1..{K_LIMIT - 1}")
        # The two draws' counters differ in ``which`` alone, the lowest bit. numpy's log1p takes the Python float
        # into the same float64 loop as an np.float64 would go (same bits), without building the scalar first.
        counter = _counter(self.i, k, self.copy, _WHICH_LOS)
        u_los = _uniform_at(self.stream, counter)
        u_fade = _uniform_at(self.stream, counter | _WHICH_FADE)
        return u_los, float(fading_from_uniform(u_fade))


class StreamDraws:
    """All draws of one run (one stream key)."""

    __slots__ = ("stream",)

    def __init__(self, stream: int):
        self.stream = int(stream) & MASK64

    def command(self, i: int, copy: int = 0) -> CommandDraws:
        return CommandDraws(self.stream, i, copy)


class RngDraws:
    """Sequential draws from a ``numpy.random.Generator``, for sampling the channel at a point (``gsrc-mav
    channel``) and for tests that need many independent transmissions; not index-addressed."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def repetition(self, k: int) -> tuple[float, float]:
        return float(self.rng.random()), float(self.rng.standard_exponential())


def uniforms_array(streams: np.ndarray, i: np.ndarray, k: np.ndarray, copy: int, which: int) -> np.ndarray:
    """:func:`uniform` over broadcast arrays (streams uint64; i, k integer arrays)."""
    i = np.asarray(i, dtype=np.uint64)
    k = np.asarray(k, dtype=np.uint64)
    c = ((((i * np.uint64(K_LIMIT) + k) * np.uint64(COPY_LIMIT) + np.uint64(copy)) << np.uint64(1))
         | np.uint64(which))
    h = _mix_array(np.asarray(streams, dtype=np.uint64) ^ _mix_array(c + np.uint64(_GOLDEN)))
    return (h >> np.uint64(11)).astype(np.float64) * _TWO_M53


def _mix_array(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(_M1)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(_M2)
    return z ^ (z >> np.uint64(31))


def transmission_draws(streams: np.ndarray, n_tti: int, k_max: int) -> tuple[np.ndarray, np.ndarray]:
    """(u_LoS, |beta|^2) of every command i = 1..n_tti and repetition k = 1..k_max of every stream: two arrays of
    shape (len(streams), n_tti, k_max), element [r, i-1, k-1]."""
    s = np.asarray(streams, dtype=np.uint64)[:, None, None]
    i = np.arange(1, n_tti + 1, dtype=np.uint64)[None, :, None]
    k = np.arange(1, k_max + 1, dtype=np.uint64)[None, None, :]
    with np.errstate(over="ignore"):
        u_los = uniforms_array(s, i, k, 0, _WHICH_LOS)
        fade = fading_from_uniform(uniforms_array(s, i, k, 0, _WHICH_FADE))
    return u_los, fade


__all__ = ["CommandDraws", "StreamDraws", "RngDraws", "stream_key", "stream_keys", "uniform", "uniforms_array",
           "transmission_draws", "fading_from_uniform", "K_LIMIT", "COPY_LIMIT"]
