"""The volume's box in index space and the ray–box slab test.

Trilinear interpolation with zeros outside reaches one voxel past the last centre,
so the density's support is the index box [-1, n]^3 (n per axis). Rays are
o + t·d with o in index coordinates and d the index-space image of a world unit
vector, so t is in BU. ``clip_to_box`` clips camera rays to the box,
``box_exit`` gives the distance to its face from a point inside (the walk's segments);
both from one slab test.
"""
from __future__ import annotations

import numpy as np

#: lower face of the index box on every axis (the upper face is n)
BOX_LO = -1.0


def slab_distances(o: np.ndarray, d: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """(t_lo, t_hi), each (R, 3) float64: where o + t·d meets each axis's planes
    x = -1 and x = n (o, d (R, 3); ±inf or nan on an axis where d is 0)."""
    hi = np.asarray(shape, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        return (BOX_LO - o) * inv, (hi - o) * inv


def clip_to_box(o: np.ndarray, d: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Ray segment (t0, t1) (R,) float64, BU, inside the index box [-1, n]^3, t ≥ 0;
    t1 ≤ t0 = miss. o, d (R, 3)."""
    ta, tb = slab_distances(o, d, shape)
    tmin = np.where(np.isfinite(ta), np.minimum(ta, tb), -np.inf)
    tmax = np.where(np.isfinite(ta), np.maximum(ta, tb), np.inf)
    # parallel to a slab: inside it or missing it entirely
    par = d == 0
    inside = (o >= BOX_LO) & (o <= np.asarray(shape, np.float64))
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
    t0 = np.maximum(tmin.max(axis=1), 0.0)
    t1 = tmax.min(axis=1)
    return t0, t1


def box_exit(o: np.ndarray, d: np.ndarray, shape) -> np.ndarray:
    """Distance (BU) along o + t·d (index space) to the exit of the box [-1, n]^3,
    from a point inside it. o, d (R, 3) → (R,) float64, ≥ 0."""
    ta, tb = slab_distances(o, d, shape)
    tmax = np.where(d > 0, tb, np.where(d < 0, ta, np.inf))
    return np.maximum(np.min(tmax, axis=1), 0.0)
