"""Closed-form reference: a homogeneous voxel box lit by a sun along an index axis.

A grid of ones, trilinear with zero outside (our Volume convention), is the
separable field ρ = f(u) f(v) f(w) in index coordinates with the trapezoid
f(u) = clip(min(u + 1, n - u), 0, 1). With the sun travelling along -w (world -z
for an axis-aligned grid), the optical depth from any point to the sun is
f(u) f(v) F(w), F(w) = ∫_w^∞ f, known exactly. Along the view ray only a 1-D
integral of an exact integrand remains (midpoint rule on a fine grid), so
transmittance and single scattering are exact to ~1e-5, independently of Mitsuba
and of the precompute.
"""
from __future__ import annotations

import numpy as np

INV_4PI = 1.0 / (4.0 * np.pi)


def box_volume(n: int, size: float, center=(0.0, 0.0, 0.0)):
    """Volume of n³ ones whose voxels span a cube of edge ``size`` BU (centres
    from -size/2 + h/2 to size/2 - h/2), axis-aligned."""
    from cloud_inverse.core.scene import Volume
    h = size / n
    m = np.diag([h, h, h, 1.0])
    m[:3, 3] = np.asarray(center, float) - 0.5 * size + 0.5 * h
    return Volume(np.ones((n, n, n), np.float32), m, name="box")


def _trap(u, n):
    return np.clip(np.minimum(u + 1.0, n - u), 0.0, 1.0)


def _upper_integral(w, n):
    """F(w) = ∫_w^∞ f(w') dw' (index units) for the trapezoid f."""
    w = np.asarray(w, dtype=np.float64)
    total = float(n)  # area of the trapezoid: (n + 1) + (n - 1) halves = n
    below = np.where(w <= -1, 0.0,
            np.where(w <= 0, 0.5 * (w + 1) ** 2,
            np.where(w <= n - 1, 0.5 + w,
            np.where(w <= n, total - 0.5 * (n - w) ** 2, total))))
    return total - below


def hg(cos_theta, g):
    return (1 - g * g) * INV_4PI / (1 + g * g - 2 * g * cos_theta) ** 1.5


def box_terms(volume, sun, origins, dirs, sigma_t: float, g: float, n_steps: int = 2000):
    """Exact τ to the background and single-scattering integral for rays.

    volume: from box_volume (ones, axis-aligned, cubic voxels of edge h);
    sun.direction must be (0, 0, -1); origins/dirs (R, 3) world, dirs unit.
    Returns (tau (R,), ss (R,)) with ss = p(θ, g) ∫ σ ρ τ_sun τ_view dt, the
    single-scattered radiance for a sun of irradiance 1 and albedo 1.
    """
    if not np.allclose(sun.direction, (0, 0, -1)):
        raise ValueError("box_terms needs the sun travelling along -z")
    n = volume.shape[0]
    w2i = volume.world_to_index
    h = float(volume.voxel_size()[0])
    o = origins @ w2i[:3, :3].T + w2i[:3, 3]
    d = dirs @ w2i[:3, :3].T  # index units per BU
    lo, hi = -1.0, float(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (lo - o) * inv
        tb = (hi - o) * inv
    t0 = np.nanmax(np.minimum(ta, tb), axis=1).clip(0)
    t1 = np.nanmin(np.maximum(ta, tb), axis=1)
    t1 = np.maximum(t1, t0)
    cos_t = -(dirs @ np.asarray(sun.direction))  # dot(sun.direction, -d)
    tau = np.empty(len(o))
    ss = np.empty(len(o))
    frac = (np.arange(n_steps) + 0.5) / n_steps
    for a in range(0, len(o), 256):
        b = slice(a, a + 256)
        dt = (t1[b] - t0[b]) / n_steps
        t = t0[b, None] + frac[None] * (t1[b] - t0[b])[:, None]
        p = o[b, None, :] + t[..., None] * d[b, None, :]
        fu, fv = _trap(p[..., 0], n), _trap(p[..., 1], n)
        rho = fu * fv * _trap(p[..., 2], n)
        # view optical depth at each midpoint: cumulative sum minus half the own step
        dv = (np.cumsum(rho, axis=1) - 0.5 * rho) * dt[:, None]
        ds = fu * fv * _upper_integral(p[..., 2], n) * h  # BU
        tau[b] = np.exp(-sigma_t * rho.sum(axis=1) * dt)
        ss[b] = (sigma_t * rho * np.exp(-sigma_t * (dv + ds))).sum(axis=1) * dt
    return tau, ss * hg(cos_t, g)


def camera_box_terms(scene, sigma_t: float, g: float, supersample: int = 3, n_steps: int = 1000):
    """(tau (H, W), ss (H, W)) averaged over each pixel's area on a supersample²
    sub-grid (Mitsuba's box filter averages over the pixel; our rays are centres)."""
    import dataclasses
    cam = scene.camera
    s = int(supersample)
    fine = dataclasses.replace(cam, width=cam.width * s, height=cam.height * s)
    o, d = fine.rays()
    tau, ss = box_terms(scene.volume, scene.sun, o.reshape(-1, 3), d.reshape(-1, 3),
                        sigma_t, g, n_steps)
    shape = (cam.height, s, cam.width, s)
    return tau.reshape(shape).mean(axis=(1, 3)), ss.reshape(shape).mean(axis=(1, 3))
