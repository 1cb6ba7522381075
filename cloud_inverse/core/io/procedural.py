"""Seeded procedural cumulus clouds and the default demo scene (no bpy).

The cloud is a few overlapping ellipsoids (one large central tower, smaller puffs
around it) whose union is eroded by fBm value noise, with a flat base, as cumulus
clouds have.  Everything is defined in WORLD units with a seeded lattice, so the
same seed gives the same cloud at any resolution (a 64³ test grid is a coarse copy
of the 256³ one).

World size (the choice, once): the cloud box is ``CLOUD_WIDTH_BU`` = 20 Blender
units along index x; voxels are cubes of 20 / nx BU, so the box is 20 × 20·ny/nx ×
20·nz/nx BU.  Index axis 1 (j) is UP, as in the paper's 194×122×194 volume (wide ×
tall × deep); ``index_to_world`` rotates it onto Blender's +Z, and the box sits with
its base at z = 0, centred on the world origin in x and y.  Density is in [0, 1]
(about 1 in the core, falling to 0 at the edges).
"""
from __future__ import annotations

import numpy as np

from ..scene import Camera, Scene, Sun, Volume

CLOUD_WIDTH_BU = 20.0
DEFAULT_SHAPE = (194, 122, 194)

# Index (i, j, k) → world (x, y, z) = (i, -k, j): a +90° rotation about x, so j (up in
# the grid) becomes world +Z and the matrix stays a proper rotation (det = +1).
_INDEX_TO_WORLD_ROT = np.array([[1.0, 0.0, 0.0],
                                [0.0, 0.0, -1.0],
                                [0.0, 1.0, 0.0]])


def _interp_matrix(coords: np.ndarray, spacing: float, n_lattice: int) -> np.ndarray:
    """(len(coords), n_lattice) float32 weights interpolating lattice values (spacing
    BU apart, node 0 at coordinate 0) at coords, with smoothstep-faded linear weights."""
    t = coords / spacing
    i0 = np.clip(np.floor(t).astype(np.int64), 0, n_lattice - 2)
    f = np.clip(t - i0, 0.0, 1.0)
    f = f * f * (3.0 - 2.0 * f)  # C1 fade: no visible lattice creases
    w = np.zeros((coords.size, n_lattice), dtype=np.float32)
    rows = np.arange(coords.size)
    w[rows, i0] = 1.0 - f
    w[rows, i0 + 1] += f
    return w


def _value_noise(axes: list[np.ndarray], spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Value noise in [0, 1] on the grid axes (3 coordinate vectors, BU, ≥ 0):
    a random lattice interpolated separably (three small matrix products)."""
    n = [int(np.ceil(a.max() / spacing)) + 2 for a in axes]
    lat = rng.random(n, dtype=np.float32)
    wx, wy, wz = (_interp_matrix(a, spacing, m) for a, m in zip(axes, n))
    out = np.tensordot(wx, lat, axes=(1, 0))                    # (nx, ly, lz)
    out = np.tensordot(out, wy, axes=(1, 1))                    # (nx, lz, ny)
    out = np.tensordot(out, wz, axes=(1, 1))                    # (nx, ny, nz)
    return out


def fbm(axes: list[np.ndarray], base_spacing: float, octaves: int, rng: np.random.Generator,
        gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value-noise octaves (spacing halves each octave), normalised to [0, 1]."""
    total = np.zeros(tuple(a.size for a in axes), dtype=np.float32)
    amp, norm, spacing = 1.0, 0.0, base_spacing
    for _ in range(octaves):
        total += np.float32(amp) * _value_noise(axes, spacing, rng)
        norm += amp
        amp *= gain
        spacing *= 0.5
    return total / np.float32(norm)


def cumulus(shape: tuple[int, int, int] = DEFAULT_SHAPE, seed: int = 0,
            width_bu: float = CLOUD_WIDTH_BU, octaves: int = 5, name: str | None = None) -> Volume:
    """A cumulus-like density volume.

    shape: (nx, ny, nz) voxels; ny is the vertical axis (see module doc).
    width_bu: world width of the box along index x (BU); voxels are cubes.
    Returns a Volume, density float32 in [0, 1], base at world z = 0.
    Cost: a few seconds at 256³ (separable noise, vectorised).
    """
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 4:
        raise ValueError(f"procedural cloud needs at least 4 voxels per axis, got {shape}")
    rng = np.random.default_rng(seed)
    vs = width_bu / nx
    ext = np.array([nx, ny, nz]) * vs                        # box size along (i, j, k), BU
    axes = [((np.arange(n) + 0.5) * vs).astype(np.float32) for n in (nx, ny, nz)]
    X, Y, Z = axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :]

    # Blobs: a central tower plus puffs around it, all resting near the base.
    base = 0.12 * ext[1]
    half_w = 0.5 * min(ext[0], ext[2])
    blobs = [(0.5 * ext[0], 0.5 * ext[2], 0.42 * half_w, 0.55 * (ext[1] - base))]
    for _ in range(int(rng.integers(4, 7))):
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(0.25, 0.5) * half_w
        r = rng.uniform(0.22, 0.34) * half_w
        h = rng.uniform(0.3, 0.6) * (ext[1] - base)
        blobs.append((0.5 * ext[0] + dist * np.cos(ang), 0.5 * ext[2] + dist * np.sin(ang), r, h))
    shape_field = np.full((nx, ny, nz), -1.0, dtype=np.float32)  # far from every blob: empty
    for cx, cz, r, h in blobs:
        # Ellipsoid centred at the base: radius r across, semi-axis h up; value 1 at the
        # centre line, 0 on the surface (a smooth union through the maximum).
        q = ((X - cx) / r) ** 2 + ((Y - base) / h) ** 2 + ((Z - cz) / r) ** 2
        np.maximum(shape_field, 1.0 - q, out=shape_field)

    noise = fbm(axes, base_spacing=0.12 * width_bu, octaves=octaves, rng=rng, gain=0.6)
    # Erode the blob union by the noise: billows at the edges, a denser, uneven core.
    d = shape_field - 0.9 * (1.0 - noise) + 0.3
    d = np.clip(d * 2.5, 0.0, 1.0) * (0.6 + 0.4 * noise)
    # Flat base: a sharp fade in the first ~4% of the height above the base level.
    rise = np.clip((Y - base) / (0.04 * ext[1]), 0.0, 1.0)
    d *= rise * rise * (3.0 - 2.0 * rise)
    # Keep one empty voxel at every face so the VDB's active box lies inside.
    d[[0, -1], :, :] = 0.0
    d[:, [0, -1], :] = 0.0
    d[:, :, [0, -1]] = 0.0

    m = np.eye(4)
    m[:3, :3] = _INDEX_TO_WORLD_ROT * vs
    # Voxel centres at (i+0.5)·vs from the box corner; box centred in x/y, base at z=0.
    corner_world = np.array([-0.5 * ext[0], 0.5 * ext[2], 0.0])
    m[:3, 3] = corner_world + _INDEX_TO_WORLD_ROT @ np.full(3, 0.5 * vs)
    return Volume(density=d.astype(np.float32), index_to_world=m,
                  name=name or f"cumulus_s{seed}", grid_name="density")


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4×4 camera→world matrix of a Blender camera at eye looking at target
    (camera looks down its -Z, +Y is up in the image)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    upv = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, upv, back, eye
    return m


def scene_for_volume(volume: Volume, width: int = 320, height: int = 240, name: str = "Sun") -> Scene:
    """A camera and sun for any volume, framed as in :func:`default_scene`.

    The camera (35 mm lens, 36 mm sensor) looks along +Y at the volume's world box
    from slightly below its middle, at 1.1 × the box's largest horizontal size
    (enlarged when the box is tall for the frame); the sun is high behind the
    camera's left shoulder so the visible side is lit.
    """
    lo, hi = volume.world_bounds()
    size = hi - lo
    centre = 0.5 * (lo + hi)
    dist = 1.1 * max(size[0], size[1], size[2] * width / max(height, 1))
    eye = np.array([centre[0], centre[1] - dist, lo[2] + 0.25 * size[2]])
    target = np.array([centre[0], centre[1], lo[2] + 0.45 * size[2]])
    cam = Camera(camera_to_world=look_at(eye, target), width=int(width), height=int(height),
                 lens_mm=35.0, sensor_width_mm=36.0, sensor_height_mm=24.0, sensor_fit="AUTO",
                 clip_start=min(0.1, 0.01 * dist), clip_end=max(1000.0, 10.0 * dist))
    to_sun = np.array([-0.45, -0.55, 0.70])
    sun = Sun(direction=-to_sun / np.linalg.norm(to_sun), name=name)
    return Scene(volume=volume, camera=cam, sun=sun, meta={"source": volume.name})


def default_scene(shape: tuple[int, int, int] = DEFAULT_SHAPE, width: int = 320, height: int = 240,
                  seed: int = 0) -> Scene:
    """The demo / bench / test scene: a procedural cumulus (:func:`cumulus`) framed by
    :func:`scene_for_volume`: the camera stands 22 BU in front of the 20-BU cloud,
    seen from slightly below, the sun high behind the camera's left shoulder.
    Any grid resolution gives the same framing.
    """
    sc = scene_for_volume(cumulus(shape, seed=seed), width, height)
    sc.meta = {"source": "procedural", "seed": int(seed), "shape": tuple(int(v) for v in shape)}
    return sc


def synthetic_sky(height: int, width: int, clouds: bool = False, ground: bool = False,
                  seed: int = 0) -> np.ndarray:
    """The project's stand-in sky: (height, width, 3) float32 linear Rec.709.

    A clear daylight gradient, deep blue at the top row and paler towards the horizon
    at the bottom row (blend (row centre / height)^1.5 from (0.05, 0.13, 0.45) to
    (0.30, 0.42, 0.70)): the sky behind the synthetic sources of demo, bench and the
    experiments and behind the optimiser tests' stand-in cloud.
    clouds: three soft-edged white cumulus ellipses, darker towards their base, laid
    over the sky (a "photograph" for the photo-analysis tests).
    ground: a brown band over the bottom quarter with seeded grey grain (``seed``).
    """
    from ..colour import srgb_to_linear
    h, w = int(height), int(width)
    v = ((np.arange(h, dtype=np.float32) + 0.5) / h)[:, None, None]
    top, horizon = np.array([0.05, 0.13, 0.45], np.float32), np.array([0.30, 0.42, 0.70], np.float32)
    img = np.broadcast_to(top + (horizon - top) * v ** 1.5, (h, w, 3)).astype(np.float32)
    if clouds:
        yy, xx = np.mgrid[0:h, 0:w]
        for cx, cy, rx, ry in ((0.3, 0.3, 0.15, 0.08), (0.7, 0.45, 0.2, 0.1), (0.5, 0.15, 0.1, 0.05)):
            d = ((xx / w - cx) / rx) ** 2 + ((yy / h - cy) / ry) ** 2
            a = np.clip(2.5 * (1.2 - d), 0.0, 1.0)[..., None]          # an edge a few pixels wide
            shade = srgb_to_linear((235.0 - 50.0 * np.clip((yy / h - cy) / ry, 0.0, 1.0)) / 255.0)[..., None]
            img = img * (1.0 - a) + a * shade
    if ground:
        g0 = int(h * 0.75)
        grain = np.random.default_rng(seed).normal(0.0, 25.0, (h - g0, w, 1))
        img[g0:] = srgb_to_linear(np.clip(np.array([110.0, 85.0, 55.0]) + grain, 0.0, 255.0) / 255.0)
    return np.ascontiguousarray(img, dtype=np.float32)
