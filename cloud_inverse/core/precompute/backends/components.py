"""The joint (g, σ) sampling component of each path, shared by both backends.

Every multiple-scattering path picks one (g node, σ node) pair, its sampling
component, once (estimator: ``numpy_walk``). ``component_bases`` gives each ray the
first component of its paths; both backends use it, so they sample the same
estimator from the same components.
"""
from __future__ import annotations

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
