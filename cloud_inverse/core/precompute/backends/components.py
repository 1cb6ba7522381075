"""The joint (g, σ) sampling component of each path and its random numbers, shared by
both backends.

Every multiple-scattering path picks one (g node, σ node) pair, its sampling
component, once (estimator: ``numpy_walk``). ``component_bases`` gives each ray the
first component of its paths; both backends use it, so they sample the same
estimator from the same components. ``path_strata`` gives each path its place among
the ray's paths of its component and its weight N/(C·n_c), so that any N ≥ C paths
per ray weight the components evenly (not only multiples of C), and ``strat_table``
the lattice that stratifies the random numbers of the paths that share a component
(``stratified_uniforms``; kernels.cl strat_rnd).
"""
from __future__ import annotations

import math

import numpy as np

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser (uint64 → well-mixed uint64), elementwise, wrapping."""
    with np.errstate(over="ignore"):
        x = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
        x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
        x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
    return x ^ (x >> np.uint64(31))


def component_bases(R: int, n_paths: int, C: int, seed, strata=None, windows=None) -> np.ndarray:
    """First joint (g, σ) sampling component (R,) int64 in [0, C) of each ray's paths.

    Ray r's paths take components (base[r] + 0..n_paths-1) mod C, with
    base[r] = strata[r]·n_paths + offset(windows[r]) (strata None: 0). The offset
    is uniform on [0, C), drawn from (seed, window id) by a counter-based hash, so
    rays of one window share it (a window whose pixels hold strata 0..w²-1 covers
    the components evenly) while different windows get independent offsets: the
    component errors do not correlate across the image, and a ray's base does not
    depend on which other rays are in the call. windows None: every ray is its own
    window (independent per pixel; strata then only shift a uniform start); the
    precompute passes none (per-window offsets gave no lower filtered noise). Marginally
    each path's component is uniform: the mixture weights stay exact.
    """
    if C <= 0 or R == 0:
        return np.zeros(R, np.int64)
    ent = (None if seed is None else np.atleast_1d(np.asarray(seed, dtype=np.int64)).tolist()
           if np.ndim(seed) else int(seed))
    k0, k1 = np.random.SeedSequence(ent, spawn_key=(0x5742,)).generate_state(2, np.uint64)
    wid = (np.arange(R, dtype=np.int64) if windows is None
           else np.asarray(windows, np.int64).reshape(R))
    h = _splitmix64(_splitmix64(wid.astype(np.uint64) ^ k0) ^ k1)
    # top 53 bits → uniform in [0, 1) → offset in [0, C) (bias ~ C·2^-53)
    off = np.minimum(((h >> np.uint64(11)).astype(np.float64) * 2.0 ** -53 * C).astype(np.int64), C - 1)
    base = off if strata is None else np.asarray(strata, np.int64).reshape(R) * int(n_paths) + off
    return base % C


# ---- stratified random numbers (kernels.cl random_walk) -------------------------------
# A ray's path p = j·C + c (c = p mod C its component's place, j < n_c, n_c = ⌊N/C⌋ +
# [c < N mod C] the paths sharing that component) takes, in every dimension of the walk
# (order k, stream, lane), the 32-bit number s + c·α + j·B (mod 2^32): s a random shift
# per ray and dimension, α an odd multiplier per dimension (a rank-1 lattice over the
# components; the first vertex's lanes take the R3 sequence's), B = ⌊(z mod n_c)·2^32/n_c⌋
# with z a prime per dimension (a rank-1 lattice over the n_c paths of a component: at
# n_c = 2 they lie 1/2 apart in every dimension). Each path's numbers stay independent
# uniforms (s is): the estimator's expectation is unchanged, its variance lower.

#: the streams of random numbers of a walk, in ``strat_table``'s order: the walk's own
#: (A: the distance, then the turn), strategy B's sun-lobe branch and its continuation C
#: (the direction, then the distance); the values are their Philox tags
STREAMS = (0xD1EC7, 0x5A11, 0xC2C2)
STREAM_A, STREAM_B, STREAM_C = 0, 1, 2

_R3 = (3518319155, 2882110340, 2360945575, 1933093013)
_PRIMES = (7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67,
           71, 73, 79, 83, 89, 97, 101, 103, 107, 109, 113, 127, 131, 137, 139, 149)
_M32 = np.uint64(0xFFFFFFFF)


def _mix32(x: int) -> int:
    """A 32-bit integer hash."""
    x &= 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x846CA68B) & 0xFFFFFFFF
    return x ^ (x >> 16)


def lattice_alpha(k: int, stream: int) -> tuple:
    """The four lanes' odd multipliers α of dimension (order k, stream index)."""
    if k == 1 and stream == STREAM_A:
        return _R3
    h = _mix32(((k * 0x9E3779B9) & 0xFFFFFFFF) ^ STREAMS[stream])
    return tuple(_mix32(h ^ c) | 1 for c in (0x68E31DA4, 0xB5297A4D, 0x1B56C4E9, 0x7F4A7C15))


def _step(alpha: int, nc: int) -> int:
    """B of a lane of multiplier alpha for a component of nc paths: ⌊(z mod nc)·2^32/nc⌋
    with z the first prime from _PRIMES[alpha >> 27] on that is coprime to nc (the nc
    paths then take nc distinct strata)."""
    if nc <= 1:
        return 0
    i = alpha >> 27
    z = next((p for p in _PRIMES[i:] + _PRIMES[:i] if math.gcd(p, nc) == 1), 1)
    return ((z % nc) << 32) // nc


def strat_table(k_max: int, n_paths: int, C: int) -> np.ndarray:
    """(k_max + 1, 3 streams, 3, 4 lanes) uint32: per order and stream, α, then B for a
    component of ⌊N/C⌋ paths and of ⌊N/C⌋ + 1 (row k = 0 unused)."""
    nq = int(n_paths) // max(int(C), 1)
    out = np.zeros((int(k_max) + 1, 3, 3, 4), np.uint32)
    for k in range(1, int(k_max) + 1):
        for st in range(3):
            a = lattice_alpha(k, st)
            out[k, st, 0] = a
            out[k, st, 1] = [_step(x, nq) for x in a]
            out[k, st, 2] = [_step(x, nq + 1) for x in a]
    return out


def path_strata(n_paths: int, C: int):
    """Per path of a ray (n_paths,): its component's place c and its index j among the
    paths of that component (uint32 each), whether that component has ⌊N/C⌋ + 1 paths
    (bool: ``strat_table``'s row), and the weight N/(C·n_c) that makes each component's
    mean count 1/C (1 where N < C: some components have no path, the random offsets
    average them)."""
    N, C = int(n_paths), max(int(C), 1)
    p = np.arange(N, dtype=np.int64)
    c, j = p % C, p // C
    extra = c < N % C
    nc = N // C + extra
    pw = N / (C * nc) if N >= C else np.ones(N)
    return c.astype(np.uint32), j.astype(np.uint32), extra, np.asarray(pw, np.float64)


def stratified_uniforms(shift: np.ndarray, cpos: np.ndarray, j: np.ndarray, alpha: int,
                        step: np.ndarray) -> np.ndarray:
    """Uniforms in (0, 1] (float64, kernels.cl u01) of one lane of multiplier alpha:
    shift (n,) the ray's random uint32; cpos, j (n,) the path's ``path_strata``; step
    (n,) its B (``strat_table``)."""
    x = (shift.astype(np.uint64) + cpos.astype(np.uint64) * np.uint64(alpha)
         + j.astype(np.uint64) * step.astype(np.uint64)) & _M32
    return ((x >> np.uint64(8)) + np.uint64(1)).astype(np.float64) * (1.0 / 16777216.0)
