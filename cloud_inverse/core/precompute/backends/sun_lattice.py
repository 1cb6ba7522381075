"""The sun optical depth D_sun(x) = ∫ρ ds towards the sun, stored on the sun's own lattice.

``geometry.sun_depth_lattice`` sweeps D plane by plane along the index axis most
aligned with the sun, on a lattice of sun rays ``sup``× finer than the voxels laterally,
and keeps D on that lattice: D rises sharply under the lit surface, and every
interpolation across sun rays overestimates it there (single scattering then comes
out low), so a look-up interpolates across sun rays once, at 1/sup voxel. Accuracy
against exact shadow rays: docs/design-notes.md.

A look-up at p goes along the sun ray to the next sweep plane towards the sun,
c' = ⌈c⌉ (t = (c' − c)·step_bu BU away, at q = p + t·to_sun), takes D there from the
plane's lattice (bilinear across sun rays at 1/sup voxel: the only interpolation) and
adds the short piece by Simpson, t/6·(ρ(p) + 4ρ(p + t/2·to_sun) + ρ(q)), density
trilinear.

Layout. Sweep plane i (i = −1 … n_a, plane coordinate c = i) keeps the window of lattice
columns that a box point within one plane of it can need, (wy, wz) columns from the
integer lattice offset off[i + 1]; outside the windows the sun ray misses the density
(D = 0). For a point p (crop index space) the coordinates are affine, (c, u, v) = A·p + b:
c the plane coordinate, (u, v) the lattice column of the sun ray through p (the same
all along the ray). Both backends implement ``sample`` (kernels.cl: ``sun_depth_at``).

A voxel-centred volume (``from_voxels``, step_bu = 0) is the same structure with the
look-up linear between the two planes around c, i.e. plain trilinear interpolation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SunLattice:
    """D_sun on the sheared sun lattice (module docstring).

    table (n_planes, wy, wz) float32, BU: stored plane q is sweep plane i = q − 1.
    A (3, 3), b (3,): crop index p → (c, u, v). off (n_planes, 2) int32: window origin
    of each plane in lattice columns. to_sun (3,): index-space image of the world unit
    vector towards the sun; step_bu: BU along the sun ray per plane (0: no partial
    Simpson, linear between planes). shape: the crop's (nx, ny, nz); sup: lattice
    columns per voxel."""

    table: np.ndarray
    A: np.ndarray
    b: np.ndarray
    off: np.ndarray
    to_sun: np.ndarray
    step_bu: float
    shape: tuple
    sup: int
    _padded: tuple | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_voxels(cls, vol: np.ndarray) -> "SunLattice":
        """A voxel-centred D volume (nx, ny, nz) as a lattice: trilinear look-ups."""
        vol = np.asarray(vol, np.float32)
        nx, ny, nz = vol.shape
        table = np.zeros((nx + 2, ny, nz), np.float32)   # zero planes i = −1 and nx
        table[1:nx + 1] = vol
        return cls(table=table, A=np.eye(3), b=np.zeros(3), off=np.zeros((nx + 2, 2), np.int32),
                   to_sun=np.zeros(3), step_bu=0.0, shape=(nx, ny, nz), sup=1)

    @classmethod
    def of(cls, sun_depth) -> "SunLattice":
        """A SunLattice as it is, or a voxel-centred volume converted (``from_voxels``)."""
        return sun_depth if isinstance(sun_depth, cls) else cls.from_voxels(sun_depth)

    @property
    def nbytes(self) -> int:
        """Bytes held (the padded table once built, else the table)."""
        t = self._padded[0] if self._padded is not None else self.table
        return int(t.nbytes + self.off.nbytes)

    def coords(self, p: np.ndarray) -> np.ndarray:
        """(…, 3) crop index points → (…, 3) float64 (c, u, v)."""
        return np.asarray(p, np.float64) @ self.A.T + self.b

    def padded(self):
        """(table padded with one zero plane/column below and two above each axis, flat
        float32; window origin of each padded plane (nq + 3, 2) float32): the form both
        backends sample (clamped coordinates then only ever read zeros)."""
        if self._padded is None:
            nq, wy, wz = self.table.shape
            t = np.zeros((nq + 3, wy + 3, wz + 3), np.float32)
            t[1:nq + 1, 1:wy + 1, 1:wz + 1] = self.table
            off = np.zeros((nq + 3, 2), np.float32)
            off[1:nq + 1] = self.off
            off[0], off[nq + 1:] = self.off[0], self.off[-1]
            self._padded = (t.reshape(-1), off)
            self.table = t[1:nq + 1, 1:wy + 1, 1:wz + 1]      # a view: one copy in memory
        return self._padded

    def params(self) -> np.ndarray:
        """(16,) float32 for the OpenCL kernels: A row-major, b, to_sun, step_bu."""
        return np.concatenate([self.A.reshape(-1), self.b, self.to_sun, [self.step_bu]]).astype(np.float32)

    def sample(self, x, y, z, density=None, rho=None) -> np.ndarray:
        """D at crop index points (float arrays of equal shape) → float32.

        density: a sampler with ``sample(x, y, z)`` (numpy_march.PaddedGrid) for the
        piece to the next plane (needed unless step_bu = 0); rho: the density at the
        points when the caller has it already."""
        flat, off = self.padded()
        nq, wy, wz = self.table.shape
        A = self.A.astype(np.float32)
        b = self.b.astype(np.float32)
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        z = np.asarray(z, np.float32)
        c = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + b[0]
        u = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + (b[1] + np.float32(1.0))
        v = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + (b[2] + np.float32(1.0))
        sq, su = np.int64((wy + 3) * (wz + 3)), np.int64(wz + 3)
        hu, hv = np.float32(wy + 1), np.float32(wz + 1)

        def plane(qq):                 # bilinear in padded plane qq (int array)
            uu = np.clip(u - off[qq, 0], 0.0, hu)
            vv = np.clip(v - off[qq, 1], 0.0, hv)
            iu, iv = uu.astype(np.int64), vv.astype(np.int64)
            au, av = uu - iu, vv - iv
            i0 = qq * sq + iu * su + iv
            c0 = flat[i0] + av * (flat[i0 + 1] - flat[i0])
            i1 = i0 + su
            c1 = flat[i1] + av * (flat[i1 + 1] - flat[i1])
            return c0 + au * (c1 - c0)

        # sweep plane i sits at padded plane i + 2
        if self.step_bu == 0:
            cp = np.clip(c + np.float32(2.0), 0.0, np.float32(nq + 1))
            q = cp.astype(np.int64)
            f = cp - q
            p0 = plane(q)
            return p0 + f * (plane(q + 1) - p0)
        cq = np.ceil(c)
        q = np.clip(cq + np.float32(2.0), 0.0, np.float32(nq + 2)).astype(np.int64)
        D = plane(q)
        t = np.maximum(cq - c, np.float32(0.0)) * np.float32(self.step_bu)
        part = t > 0
        if part.any():
            if density is None:
                raise ValueError("SunLattice.sample needs the density sampler between planes")
            ts = self.to_sun.astype(np.float32)
            tp = t[part]
            px, py, pz = x[part], y[part], z[part]
            r0 = density.sample(px, py, pz) if rho is None else np.asarray(rho, np.float32)[part]
            h = np.float32(0.5) * tp
            rm = density.sample(px + h * ts[0], py + h * ts[1], pz + h * ts[2])
            r1 = density.sample(px + tp * ts[0], py + tp * ts[1], pz + tp * ts[2])
            D[part] += tp * np.float32(1.0 / 6.0) * (r0 + np.float32(4.0) * rm + r1)
        return D

    def at_voxels(self) -> np.ndarray:
        """D at every voxel centre of the crop, (nx, ny, nz) float32 (they lie on sweep
        planes, so no density is needed)."""
        nx, ny, nz = self.shape
        X, Y, Z = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
        return self.sample(X, Y, Z).astype(np.float32)
