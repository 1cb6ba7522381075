"""A small seeded procedural cloud and a camera/sun around it, for reference checks.

Kept local to the tests (independent of core/procedural.py) so the references
exercise the precompute on a volume nobody tuned it for: a sum of Gaussian puffs,
smooth everywhere (so pixel-area averaging in Mitsuba and pixel-centre rays in the
precompute agree to second order), zero well inside the grid border.
"""
from __future__ import annotations

import numpy as np


def blob_density(n: int = 48, seed: int = 0, n_puffs: int = 7) -> np.ndarray:
    """(n, n, n) float32 density, max 1, axis 0 = x; puffs stretched along x
    (a cumulus lying on its side), smooth falloff to 0 at 85% of the half-size."""
    rng = np.random.default_rng(seed)
    u = (np.arange(n) + 0.5) / n * 2.0 - 1.0  # voxel centres in [-1, 1]
    X, Y, Z = np.meshgrid(u, u, u, indexing="ij")
    rho = np.zeros((n, n, n))
    for _ in range(n_puffs):
        c = rng.uniform([-0.4, -0.25, -0.25], [0.4, 0.25, 0.25])
        r = rng.uniform(0.18, 0.32)
        rho += np.exp(-((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) / (2 * r * r))
    R = np.sqrt(X ** 2 + Y ** 2 + Z ** 2)
    rho *= np.clip((0.85 - R) / 0.25, 0.0, 1.0) ** 2   # smooth window, zero near the border
    return (rho / rho.max()).astype(np.float32)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Blender-style camera_to_world (camera looks along its -z, +y up)."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, u, -f, eye
    return m


def blob_scene(n: int = 48, width: int = 96, height: int = 72, seed: int = 0,
               size: float = 4.0, sun_direction=(-0.5, 0.3, -0.8)):
    """Scene: the blob spanning a cube of edge ``size`` BU centred at the origin,
    a 50 mm camera ~12 BU away, slightly below and to the side, and a sun from
    above-behind so the frame mixes side- and forward-scattering."""
    from cloud_inverse.core.scene import Camera, Scene, Sun, Volume
    h = size / n
    m = np.diag([h, h, h, 1.0])
    m[:3, 3] = -0.5 * size + 0.5 * h
    vol = Volume(blob_density(n, seed), m, name="blob")
    cam = Camera(look_at((3.0, -11.0, -1.5), (0.0, 0.0, 0.0)), width=width, height=height,
                 lens_mm=50.0)
    return Scene(vol, cam, Sun(np.asarray(sun_direction, float)))
