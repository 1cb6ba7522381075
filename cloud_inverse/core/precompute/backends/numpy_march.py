"""The NumPy backend's ray marching: the trilinear density sampler and the optical-depth march.

All rays of a call advance in lock step; arrays are compacted as rays finish, so
the work is proportional to the steps actually taken. Coordinates are index space
and distances BU (``backends/__init__.py``).
"""
from __future__ import annotations

import numpy as np

from ...errors import Cancelled


class PaddedGrid:
    """Trilinear sampler of voxel-centred values, zero outside the grid.

    The array is padded with one zero layer below and two above each axis so that
    clamped coordinates never read past the end; sampling at index coordinate x
    (voxel i at x = i) is exact trilinear interpolation with zeros outside.
    """

    def __init__(self, a: np.ndarray):
        a = np.asarray(a, dtype=np.float32)
        n = np.array(a.shape)
        p = np.zeros(tuple(n + 3), np.float32)
        p[1:-2, 1:-2, 1:-2] = a
        self.flat = p.ravel()
        self.sx = np.int64(p.shape[1] * p.shape[2])
        self.sy = np.int64(p.shape[2])
        # highest padded coordinate that is clamped to: cell (n+1) has zeros on both corners
        self.hi = (n + 1).astype(np.float32)
        self.shape = tuple(int(s) for s in a.shape)

    def sample(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Values at index coordinates (float32 arrays of equal shape) → float32."""
        x = np.clip(x + np.float32(1.0), 0.0, self.hi[0], dtype=np.float32)
        y = np.clip(y + np.float32(1.0), 0.0, self.hi[1], dtype=np.float32)
        z = np.clip(z + np.float32(1.0), 0.0, self.hi[2], dtype=np.float32)
        i = x.astype(np.int64)
        j = y.astype(np.int64)
        k = z.astype(np.int64)
        fx = x - i
        fy = y - j
        fz = z - k
        b = i * self.sx + j * self.sy + k
        f = self.flat
        sx, sy = self.sx, self.sy
        c00 = f[b] + fz * (f[b + 1] - f[b])
        b1 = b + sy
        c01 = f[b1] + fz * (f[b1 + 1] - f[b1])
        b2 = b + sx
        c10 = f[b2] + fz * (f[b2 + 1] - f[b2])
        b3 = b2 + sy
        c11 = f[b3] + fz * (f[b3 + 1] - f[b3])
        c0 = c00 + fy * (c01 - c00)
        c1 = c10 + fy * (c11 - c10)
        return c0 + fx * (c1 - c0)


def _march(grid: PaddedGrid, o, d, t_end, step, cancel=None, u=None):
    """The one march both functions below use: steps of ``step`` BU along o + t·d from
    t = 0, the last one partial at t_end, density constant within a step (its value at
    the step's midpoint) — the same rule as march_primary.

    u None: returns ∫ρ dt over [0, t_end], (R,) float64. u (R,): stops each ray where
    ∫ρ dt reaches u (linear inside the step) and returns (t_hit (R,) float64, hit (R,)
    bool), hit False where t_end comes first.
    """
    R = o.shape[0]
    idx = np.arange(R)
    of, df = o.astype(np.float32), d.astype(np.float32)
    te = t_end.astype(np.float32)
    t = np.zeros(R, np.float32)
    h = np.float32(step)
    find = u is not None
    if find:
        t_hit = np.zeros(R, np.float64)
        hit = np.zeros(R, bool)
        acc = u.astype(np.float32)            # optical depth still to travel
    else:
        out = np.zeros(R, np.float64)
        acc = np.zeros(R, np.float32)         # optical depth travelled
    it = 0
    while idx.size:
        it += 1
        if cancel is not None and it % 64 == 0 and cancel():
            raise Cancelled("precompute cancelled")
        hs = np.minimum(h, te - t)            # last step may be partial
        tm = t + np.float32(0.5) * hs
        rho = grid.sample(of[:, 0] + tm * df[:, 0], of[:, 1] + tm * df[:, 1], of[:, 2] + tm * df[:, 2])
        du = rho * hs
        if find:
            done = du >= acc
            if done.any():
                # hit inside this step: density is constant here, so t is linear in u
                t_hit[idx[done]] = t[done] + acc[done] / np.maximum(rho[done], 1e-30)
                hit[idx[done]] = True
            acc = acc - du
            t = t + hs
            keep = ~done & (t < te)
        else:
            acc += du
            t = t + hs
            keep = t < te
            if not keep.all():
                out[idx[~keep]] = acc[~keep]
        if not keep.all():
            idx, of, df, te, t, acc = idx[keep], of[keep], df[keep], te[keep], t[keep], acc[keep]
    return (t_hit, hit) if find else out


def march_to_depth(grid: PaddedGrid, o, d, t_end, u, step, cancel=None):
    """Invert optical depth → distance along rays o + t·d (index space, t in BU):
    where ∫ρ dt from t = 0 reaches u (R,), marching to at most t_end (R,).
    Returns (t_hit (R,) float64, hit (R,) bool)."""
    return _march(grid, o, d, t_end, step, cancel, u=u)


def march_depth(grid: PaddedGrid, o, d, t_end, step, cancel=None) -> np.ndarray:
    """∫ρ dt (BU) along o + t·d for t in [0, t_end], with march_to_depth's rule: (R,) float64."""
    return _march(grid, o, d, t_end, step, cancel)
