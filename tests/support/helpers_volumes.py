"""Small analytic volumes and cameras for the precompute tests, with closed-form
references (the precompute's trilinear field of the same grid, integrated along
each ray with the exact optical depths)."""
from __future__ import annotations

import numpy as np

from cloud_inverse.core.scene import Camera, Scene, Sun, Volume


def look_down_z(eye, lens_mm=200.0, width=16, height=16) -> Camera:
    """Camera at eye looking along world -Z (image up = +Y)."""
    m = np.eye(4)
    m[:3, 3] = eye
    return Camera(camera_to_world=m, width=width, height=height, lens_mm=lens_mm,
                  sensor_width_mm=36.0, sensor_height_mm=36.0, sensor_fit="HORIZONTAL")


def slab_scene(n=(64, 64, 12), voxel=0.1, rho=1.0, sun_dir=(0.3, -0.2, -0.93), width=12, height=12):
    """Homogeneous slab filling the grid; camera high above its centre looking down."""
    dens = np.full(n, rho, np.float32)
    i2w = np.diag([voxel, voxel, voxel, 1.0])
    i2w[:3, 3] = -0.5 * voxel * (np.array(n) - 1)     # grid centred on the origin
    vol = Volume(dens, i2w, name="slab")
    cam = look_down_z((0.0, 0.0, 60.0), lens_mm=400.0, width=width, height=height)
    return Scene(vol, cam, Sun(np.array(sun_dir, float)))


def slab_profile(n_z, voxel, rho):
    """z (world, along the slab normal) → density of the trilinear field and its
    column ∫ρ dz from z to the top. Returns (rho_z(z), column_above(z)), vectorised."""
    z_lo = -0.5 * voxel * (n_z - 1) - voxel              # index -1
    z0 = z_lo + voxel                                   # index 0
    z1 = z0 + voxel * (n_z - 1)                        # index n-1
    z_hi = z1 + voxel                                   # index n

    def rho_z(z):
        z = np.asarray(z, float)
        r = np.where(z < z0, (z - z_lo) / voxel, np.where(z > z1, (z_hi - z) / voxel, 1.0))
        return rho * np.clip(r, 0.0, 1.0) * ((z > z_lo) & (z < z_hi))

    def above(z):
        z = np.clip(np.asarray(z, float), z_lo, z_hi)
        top = np.where(z > z1, 0.5 * (z_hi - z) ** 2 / voxel, 0.5 * voxel)
        mid = np.where(z > z1, 0.0, z1 - np.maximum(z, z0))
        low = np.where(z < z0, 0.5 * voxel - 0.5 * (z - z_lo) ** 2 / voxel, 0.0)
        return rho * (top + mid + low)

    return rho_z, above, (z_lo, z_hi)


def slab_reference(scene: Scene, sigma: np.ndarray, n_q=20000):
    """Exact depth, single and ambient per pixel (P = all pixels, rays hit the top face).

    Returns depth (P,), single (S, P), ambient (S, P) for a sun of any elevation above
    the slab; assumes rays and sun paths leave through the top/bottom faces only."""
    vol, cam, sun = scene.volume, scene.camera, scene.sun
    n_z = vol.shape[2]
    voxel = float(vol.voxel_size()[2])
    rho = float(vol.density.max())
    rho_z, above, (z_lo, z_hi) = slab_profile(n_z, voxel, rho)
    o, d = cam.rays()
    d = d.reshape(-1, 3)
    cz = abs(d[:, 2])                     # rays go down: dz/dt = -cz
    ls = sun.to_sun[2]                    # to-sun z component > 0
    z = np.linspace(z_hi, z_lo, n_q + 1)
    zm = 0.5 * (z[1:] + z[:-1])
    dz = (z_hi - z_lo) / n_q
    col = above(zm)                       # ∫ρ dz above each point
    r = rho_z(zm)
    depth = above(z_lo) / cz
    S = sigma.size
    single = np.zeros((S, d.shape[0]))
    ambient = np.zeros((S, d.shape[0]))
    for p in range(d.shape[0]):
        Dv = col / cz[p]
        Ds = col / ls
        dt = dz / cz[p]
        for s, sg in enumerate(sigma):
            single[s, p] = np.sum(sg * r * np.exp(-sg * (Dv + Ds))) * dt
            ambient[s, p] = np.sum(r * np.exp(-sg * Dv)) * dt
    return depth, single, ambient


def sphere_profile(radius, voxel, rho=1.0, edge=3.0):
    """Radial density of the anti-aliased sphere: rho on r ≤ R − v/2, falling linearly
    to 0 at R + e/2 (e = edge voxels), so the grid's trilinear field is smooth."""
    def f(r):
        return rho * np.clip((radius - np.asarray(r, float)) / (edge * voxel) + 0.5, 0.0, 1.0)
    return f


def sphere_scene(n=64, radius=2.8, voxel=0.1, rho=1.0, sun_dir=(0.4, 0.3, -0.866), width=24,
                 height=24, lens_mm=450.0):
    """Homogeneous sphere of radius R (BU) at the origin with a one-voxel soft edge."""
    c = 0.5 * (n - 1)
    i = (np.arange(n) - c) * voxel
    r = np.sqrt(i[:, None, None] ** 2 + i[None, :, None] ** 2 + i[None, None, :] ** 2)
    dens = sphere_profile(radius, voxel, rho)(r).astype(np.float32)
    i2w = np.diag([voxel, voxel, voxel, 1.0])
    i2w[:3, 3] = -c * voxel
    vol = Volume(dens, i2w, name="sphere")
    cam = look_down_z((0.0, 0.0, 80.0), lens_mm=lens_mm, width=width, height=height)
    scene = Scene(vol, cam, Sun(np.array(sun_dir, float)))
    scene.meta.update(radius=radius, voxel=voxel, rho=rho)
    return scene


def sphere_reference(scene: Scene, sigma: np.ndarray, n_q=1000, n_sun=200, pixels=None):
    """Depth (P,) and single (S, P) of the radial profile, by quadrature along each
    ray and each sun path (no grid involved); NaN where the ray misses."""
    R, v, rho = scene.meta["radius"], scene.meta["voxel"], scene.meta["rho"]
    f = sphere_profile(R, v, rho)
    Rout = R + 1.5 * v
    o, d = scene.camera.rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    l = scene.sun.to_sun
    P = d.shape[0]
    depth = np.full(P, np.nan)
    single = np.full((sigma.size, P), np.nan)
    for p in (range(P) if pixels is None else pixels):
        b = o[p] @ d[p]
        disc = b * b - (o[p] @ o[p] - Rout * Rout)
        if disc <= 0:
            continue
        ta, tb = -b - np.sqrt(disc), -b + np.sqrt(disc)
        dt = (tb - ta) / n_q
        t = ta + (np.arange(n_q) + 0.5) * dt
        x = o[p] + t[:, None] * d[p]
        r = f(np.linalg.norm(x, axis=1))
        Dv = np.cumsum(r) * dt - 0.5 * r * dt
        depth[p] = r.sum() * dt
        xl = x @ l
        s_out = -xl + np.sqrt(np.maximum(xl * xl - np.einsum("ij,ij->i", x, x) + Rout * Rout, 0.0))
        ds = s_out / n_sun
        ss = (np.arange(n_sun) + 0.5)[None, :] * ds[:, None]
        xs = x[:, None, :] + ss[..., None] * l
        Ds = f(np.linalg.norm(xs, axis=2)).sum(axis=1) * ds
        for s, sg in enumerate(sigma):
            single[s, p] = np.sum(sg * r * np.exp(-sg * (Dv + Ds))) * dt
    return depth, single


def analog_sphere_walk(scene: Scene, pixel: int, sigma: float, g: float, orders, n_paths: int,
                       seed: int = 0, n_sun: int = 48):
    """Independent reference for f^(k): an analog random walk in the ANALYTIC soft
    sphere profile (delta tracking, HG sampling by inversion, sun transmittance by
    quadrature), no grid, no reweighting. Returns {k: (mean, standard error)}."""
    R, v, rho = scene.meta["radius"], scene.meta["voxel"], scene.meta["rho"]
    f = sphere_profile(R, v, rho)
    Rout = R + 1.5 * v
    rng = np.random.default_rng(seed)
    o, d = scene.camera.rays()
    o, d = o.reshape(-1, 3)[pixel], d.reshape(-1, 3)[pixel]
    b = o @ d
    ta = -b - np.sqrt(b * b - (o @ o - Rout * Rout))
    x = np.tile(o + ta * d, (n_paths, 1))
    w = np.tile(d, (n_paths, 1))
    l = scene.sun.to_sun
    alive = np.ones(n_paths, bool)
    acc = {k: np.zeros(n_paths) for k in orders}
    maj = sigma * rho

    def hg(c):
        return (1 - g * g) / (4 * np.pi) / (1 + g * g - 2 * g * c) ** 1.5

    for k in range(1, max(orders) + 1):
        # delta tracking to the next real collision, or out of the sphere
        todo = alive.copy()
        while todo.any():
            i = np.flatnonzero(todo)
            x[i] += (rng.exponential(1.0, i.size) / maj)[:, None] * w[i]
            out = np.einsum("ij,ij->i", x[i], x[i]) > Rout * Rout
            alive[i[out]] = False
            todo[i[out]] = False
            j = i[~out]
            real = rng.random(j.size) < f(np.linalg.norm(x[j], axis=1)) / rho
            todo[j[real]] = False
        i = np.flatnonzero(alive)
        if k in acc and i.size:
            xl = x[i] @ l
            s_out = -xl + np.sqrt(np.maximum(xl * xl - np.einsum("ij,ij->i", x[i], x[i]) + Rout ** 2, 0))
            ss = (np.arange(n_sun) + 0.5)[None] / n_sun * s_out[:, None]
            Ds = f(np.linalg.norm(x[i][:, None] + ss[..., None] * l, axis=2)).sum(1) * s_out / n_sun
            acc[k][i] = hg(w[i] @ l) * np.exp(-sigma * Ds)
        # scatter
        xi = rng.random(i.size)
        if abs(g) < 1e-4:
            c = 1 - 2 * xi
        else:
            c = (1 + g * g - ((1 - g * g) / (1 - g + 2 * g * xi)) ** 2) / (2 * g)
        phi = 2 * np.pi * rng.random(i.size)
        wi = w[i]
        a = np.where(np.abs(wi[:, 0]) < 0.9, 0, 1)
        ref = np.eye(3)[a]
        t1 = np.cross(wi, ref)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(wi, t1)
        st = np.sqrt(np.maximum(0, 1 - c * c))
        w[i] = wi * c[:, None] + t1 * (st * np.cos(phi))[:, None] + t2 * (st * np.sin(phi))[:, None]
    return {k: (acc[k].mean(), acc[k].std() / np.sqrt(n_paths)) for k in orders}
