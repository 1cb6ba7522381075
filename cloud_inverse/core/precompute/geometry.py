"""Index-space geometry of the precompute: the density crop, camera rays, the sun depth.

Camera rays are mapped to the volume's INDEX space as o + t·d with d the index-space
image of a world unit vector, so t is in BU; rays are clipped to the box [-1, n]
(``box.clip_to_box``: trilinear with zeros outside reaches one voxel past the last
centre); the density grid is first cropped to its non-zero bounding box
(``crop_to_density``: identical field, less empty space to march).

The sun optical depth D_sun(x) = ∫ρ ds towards the sun is computed ONCE by a plane
sweep along the index axis most aligned with the sun, on a lattice of sun rays 2×
finer than the voxels laterally (``sun_depth_lattice``), and kept on that lattice:
every shadow ray later is one bilinear look-up on the next sweep plane towards the
sun plus a 3-point Simpson piece to it (``backends/sun_lattice.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import Cancelled, CloudInverseError
from ..scene import Scene
from .backends.sun_lattice import SunLattice
from .box import clip_to_box

__all__ = ["crop_to_density", "clip_to_box", "SUN_SUPERSAMPLE", "sun_depth_lattice", "sun_depth_volume",
           "Geometry", "prepare_geometry"]


def crop_to_density(volume):
    """(density cropped to its non-zero bounding box, index→world of the crop).

    Trilinear with zeros outside gives the same field, so nothing changes but the
    empty space the rays have to cross. Raises when the grid holds no density."""
    rho = volume.density
    if not np.all(np.isfinite(rho)) or (rho < 0).any():
        raise CloudInverseError(f"volume '{volume.name}' has negative or non-finite density")
    nz = np.nonzero(rho > 0)
    if nz[0].size == 0:
        raise CloudInverseError(f"volume '{volume.name}' holds no density (all voxels are zero)")
    lo = np.array([a.min() for a in nz])
    hi = np.array([a.max() for a in nz]) + 1
    crop = np.ascontiguousarray(rho[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    T = np.eye(4)
    T[:3, 3] = lo
    return crop, volume.index_to_world @ T


def _sample_lattice(a: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Bilinear values of plane a (ny, nz), zero outside (beyond one cell past the
    edge, as trilinear-with-zeros), on the separable lattice y[:, None] × z[None, :]
    (any spacing). Returns (y.size, z.size) float32."""
    ny, nz = a.shape
    ap = np.zeros((ny + 3, nz + 3), np.float32)
    ap[1:ny + 1, 1:nz + 1] = a
    # padded index y + 1 in [0, ny + 1]: rows 0 and ny + 1 (and ny + 2) are zero
    yy = np.clip(np.asarray(y, np.float64) + 1.0, 0.0, ny + 1.0)
    zz = np.clip(np.asarray(z, np.float64) + 1.0, 0.0, nz + 1.0)
    fy, fz = np.floor(yy).astype(np.intp), np.floor(zz).astype(np.intp)
    wy, wz = (yy - fy).astype(np.float32)[:, None], (zz - fz).astype(np.float32)[None, :]
    r0, r1 = ap[fy], ap[fy + 1]
    return ((1 - wy) * ((1 - wz) * r0[:, fz] + wz * r0[:, fz + 1])
            + wy * ((1 - wz) * r1[:, fz] + wz * r1[:, fz + 1]))


#: lateral steps per voxel of the sun lattice (``sun_depth_lattice``)
SUN_SUPERSAMPLE = 2


def sun_depth_lattice(density: np.ndarray, to_sun_idx: np.ndarray, cancel=None,
                      supersample: int = SUN_SUPERSAMPLE) -> SunLattice:
    """D_sun = ∫ρ ds (BU) towards the sun, on the sun's own lattice (``backends.sun_lattice``).

    to_sun_idx: index-space image of the world unit vector towards the sun (so one
    unit of the ray parameter is one BU). Sweep along the index axis a most aligned
    with the sun, on a lattice SHEARED along the sun direction: lattice column
    (y', z') is the sun ray through (i, y' + i·dy, z' + i·dz) for every plane i, so
    D accumulates exactly along each ray (Simpson over each plane step of 1/|d_a|
    BU, trilinear density); ``supersample``× finer than the voxels laterally (exact,
    sup = 1, for an axis-aligned sun). Every plane i = −1 … n_a keeps the window of
    columns that a point of the box within one plane of it can need; the kernels
    interpolate D linearly along the sun ray between two planes and bilinearly across
    the lattice, so D is interpolated across sun rays once, at 1/sup voxel (D rises
    sharply under the lit surface, where a second interpolation would overestimate it).
    Memory ≈ sup² × the crop (plus the shear's skew): 4× at sup = 2.
    """
    d = np.asarray(to_sun_idx, np.float64)
    a = int(np.argmax(np.abs(d)))
    others = [i for i in range(3) if i != a]
    rho = np.moveaxis(density.astype(np.float32), a, 0)
    flip = bool(d[a] < 0)
    if flip:
        rho = rho[::-1]
    na, ny, nz = rho.shape
    s = 1.0 / abs(d[a])                          # BU per plane step
    dy, dz = d[others[0]] * s, d[others[1]] * s  # in-plane shift per plane (voxels)
    sup = 1 if (abs(dy) < 1e-12 and abs(dz) < 1e-12) else max(1, int(supersample))
    planes = np.arange(-1, na + 1, dtype=np.float64)          # sweep planes i = −1 … n_a

    def windows(n, shift):
        # plane i serves points with c in [i − 1, i + 1] and lateral index in [−1, n]:
        # columns y' = y − c·shift in [−1 − i·shift − |shift|, n − i·shift + |shift|]
        lo = -1.0 - planes * shift - abs(shift)
        hi = n - planes * shift + abs(shift)
        base = np.floor(lo.min()) - 1.0
        off = np.floor((lo - base) * sup).astype(np.int64)
        w = int((np.ceil((hi - base) * sup).astype(np.int64) - off).max()) + 2
        lat = base + np.arange(int(off.max()) + w + 1, dtype=np.float64) / sup
        return base, off, w, lat

    ylo, offy, wy, ly = windows(ny, dy)
    zlo, offz, wz, lz = windows(nz, dz)
    table = np.zeros((planes.size, wy, wz), np.float32)   # plane n_a (last): D = 0
    D = np.zeros((ly.size, lz.size), np.float32)          # at plane i+1
    r_next = np.zeros_like(D)                             # density at plane i+1 on the lattice
    zero_plane = np.zeros((ny, nz), np.float32)
    for i in range(na - 1, -2, -1):
        if cancel is not None and i % 16 == 0 and cancel():
            raise Cancelled("precompute cancelled")
        cur = rho[i] if i >= 0 else zero_plane
        nxt = rho[i + 1] if i + 1 < na else zero_plane
        r_i = _sample_lattice(cur, ly + i * dy, lz + i * dz)
        hy, hz = ly + (i + 0.5) * dy, lz + (i + 0.5) * dz
        mid = 0.5 * (_sample_lattice(cur, hy, hz) + _sample_lattice(nxt, hy, hz))
        D = D + (s / 6.0) * (r_i + 4.0 * mid + r_next)
        r_next = r_i
        q = i + 1
        table[q] = D[offy[q]:offy[q] + wy, offz[q]:offz[q] + wz]
    # crop index p → (c, u, v): c the sweep-plane coordinate, (u, v) the lattice column
    row_c = np.zeros(3)
    row_c[a] = -1.0 if flip else 1.0
    b_c = float(na - 1) if flip else 0.0
    A = np.zeros((3, 3))
    b = np.zeros(3)
    A[0], b[0] = row_c, b_c
    for r, (ax, sh, lo) in enumerate(((others[0], dy, ylo), (others[1], dz, zlo)), start=1):
        e = np.zeros(3)
        e[ax] = 1.0
        A[r] = sup * (e - sh * row_c)
        b[r] = sup * (-sh * b_c - lo)
    return SunLattice(table=table, A=A, b=b, off=np.stack([offy, offz], 1).astype(np.int32),
                      to_sun=d.copy(), step_bu=float(s), shape=tuple(int(n) for n in density.shape), sup=sup)


def sun_depth_volume(density: np.ndarray, to_sun_idx: np.ndarray, cancel=None,
                     supersample: int = SUN_SUPERSAMPLE) -> np.ndarray:
    """D_sun (nx, ny, nz) float32 at the voxel centres (``sun_depth_lattice`` read back;
    the backends also accept such a volume, interpolated trilinearly — less exact)."""
    return sun_depth_lattice(density, to_sun_idx, cancel, supersample).at_voxels()


@dataclass
class Geometry:
    """Index-space set-up shared by the kernels (module docstring), for H·W camera rays."""

    density: np.ndarray        # (nx, ny, nz) float32, cropped to the non-zero box
    index_to_world: np.ndarray  # (4, 4) of the crop
    origins: np.ndarray        # (H·W, 3) index space
    dirs: np.ndarray           # (H·W, 3) index-space images of world unit vectors
    dirs_world: np.ndarray     # (H·W, 3) world unit vectors
    t0: np.ndarray             # (H·W,) BU, segment inside the box [-1, n]
    t1: np.ndarray
    sun_depth: SunLattice      # D_sun (BU) on the sun's lattice (backends/sun_lattice.py)
    voxel_bu: float


def prepare_geometry(scene: Scene, cancel=None) -> Geometry:
    """Camera rays in index space, clipped to the box, and the sun depth on its lattice.
    cancel() → True raises errors.Cancelled during the sweep."""
    rho, i2w = crop_to_density(scene.volume)
    w2i = np.linalg.inv(i2w)
    L = w2i[:3, :3]
    o_w, d_w = scene.camera.rays()
    o_w, d_w = o_w.reshape(-1, 3), d_w.reshape(-1, 3)
    o_i = o_w @ L.T + w2i[:3, 3]
    d_i = d_w @ L.T
    t0, t1 = clip_to_box(o_i, d_i, rho.shape)
    D_sun = sun_depth_lattice(rho, L @ scene.sun.to_sun, cancel)
    return Geometry(rho, i2w, o_i, d_i, d_w, t0, t1, D_sun,
                    float(np.min(np.linalg.norm(i2w[:3, :3], axis=0))))
