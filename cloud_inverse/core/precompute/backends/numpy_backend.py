"""NumPy backend: the reference implementation of the two precompute kernels.

Always available. All rays (or paths) of a chunk advance in lock step; arrays are
compacted as rays finish so work is proportional to the steps actually taken.
Semantics are documented in ``backends/__init__.py``; the marches are in
``numpy_march.py``, the multiple-scattering walk and its estimator in ``numpy_walk.py``.
"""
from __future__ import annotations

import numpy as np

from ...errors import Cancelled
from . import numpy_walk
from .numpy_march import PaddedGrid
from .sun_lattice import SunLattice


class NumpyBackend:
    name = "numpy"

    def __init__(self, chunk_paths: int = 1 << 17, **_):
        self.chunk_paths = int(chunk_paths)
        self._grids: dict = {}

    def _cached(self, a: np.ndarray, make):
        """make(a), cached per array OBJECT: the cache holds the array itself, so its id
        cannot be reused by another array while cached (a freed array's id and buffer
        can be reused by a new one of the same shape, so id and address alone are no
        key). Arrays are not expected to change in place between calls."""
        key = (id(a), make)
        hit = self._grids.get(key)
        if hit is not None and hit[0] is a:
            return hit[1]
        if len(self._grids) > 4:
            self._grids.clear()
        out = make(a)
        self._grids[key] = (a, out)
        return out

    def _grid(self, a: np.ndarray) -> PaddedGrid:
        return self._cached(a, PaddedGrid)

    def _sun(self, sun_depth) -> SunLattice:
        """The sun depth as a SunLattice (a voxel-centred volume converted once)."""
        if isinstance(sun_depth, SunLattice):
            return sun_depth
        return self._cached(sun_depth, SunLattice.from_voxels)

    # ------------------------------------------------------------------ kernel 1
    def march_primary(self, density, sun_depth, origins, dirs, t0, t1, step, sigma, cancel=None):
        rho_g = self._grid(density)
        sun_l = self._sun(sun_depth)
        R = origins.shape[0]
        sig = np.asarray(sigma, np.float32)[:, None]          # (S, 1)
        S = sig.shape[0]
        single = np.zeros((S, R), np.float32)
        ambient = np.zeros((S, R), np.float32)
        depth = np.zeros(R, np.float32)
        t_c = np.asarray(t1, np.float32).copy()
        seen = np.zeros(R, bool)
        idx = np.arange(R)
        o = origins.astype(np.float32)
        d = dirs.astype(np.float32)
        t = np.asarray(t0, np.float32).copy()
        te = np.asarray(t1, np.float32).copy()
        Dv = np.zeros(R, np.float32)
        h = np.float32(step)
        zero_sig = sig[:, 0] == 0
        it = 0
        while idx.size:
            it += 1
            if cancel is not None and it % 32 == 0 and cancel():
                raise Cancelled("precompute cancelled")
            hs = np.minimum(h, te - t)
            tm = t + np.float32(0.5) * hs
            x, y, z = o[:, 0] + tm * d[:, 0], o[:, 1] + tm * d[:, 1], o[:, 2] + tm * d[:, 2]
            rho = rho_g.sample(x, y, z)
            pos = rho > 0
            if pos.any():
                first = pos & ~seen[idx]
                if first.any():
                    t_c[idx[first]] = t[first]
                    seen[idx[first]] = True
                # exact integral over the step with ρ constant: for each σ
                #   ∫ σρ e^{-σ(Dv+ρs)} ds = e^{-σDv} (1 - e^{-σρh})
                sel = np.nonzero(pos)[0]
                r = rho[sel]
                rh = r * hs[sel]
                Ds = sun_l.sample(x[sel], y[sel], z[sel], rho_g, r)
                ev = np.exp(-sig * Dv[sel])                      # (S, n)
                absorb = -np.expm1(-sig * rh)                    # 1 - e^{-σρh}
                ii = idx[sel]
                single[:, ii] += ev * np.exp(-sig * Ds) * absorb
                with np.errstate(divide="ignore", invalid="ignore"):
                    amb = np.where(zero_sig[:, None], rh, ev * absorb / sig)
                ambient[:, ii] += amb
                Dv[sel] += rh
            t = t + hs
            keep = t < te
            if not keep.all():
                gone = ~keep
                depth[idx[gone]] = Dv[gone]
                idx, o, d, t, te, Dv = idx[keep], o[keep], d[keep], t[keep], te[keep], Dv[keep]
        return {"t_c": t_c, "depth": depth, "single": single, "ambient": ambient}

    # ------------------------------------------------------------------ kernel 2
    def random_walk(self, density, sun_depth, origins, dirs, t0, t1, to_sun, sigma, g, orders,
                    n_paths, seed, cancel=None, progress=None, *, k_max=None, tail_beta=None,
                    step=None, linear=None, strata=None, sun_mis=False, windows=None, view_step=None,
                    stratify=False):
        """backends/__init__.py's random_walk (all keywords); ``numpy_walk.random_walk``,
        in chunks of ``chunk_paths`` paths. Returns multiple (K, G, S, R) float32, or
        (multiple, tail (B, G, S, R)) when tail_beta is given."""
        return numpy_walk.random_walk(
            self._grid(density), self._sun(sun_depth), density.shape, origins, dirs, t0, t1, to_sun,
            sigma, g, orders, n_paths, seed, cancel, progress, k_max=k_max, tail_beta=tail_beta, step=step,
            linear=linear, strata=strata, sun_mis=sun_mis, windows=windows, view_step=view_step,
            stratify=stratify, chunk_paths=self.chunk_paths)
