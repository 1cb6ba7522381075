"""Mitsuba 3 (variant ``scalar_rgb``) as an independent reference for the precompute.

Builds a Mitsuba scene from our core types and renders per-scattering-order images.

Conventions checked (tests/test_vs_mitsuba.py::test_harness_* prove them):

* Grid: Mitsuba's ``gridvolume`` takes a numpy array indexed ``[z, y, x, channel]``,
  maps it to the unit cube with values at CELL CENTRES ((i + 0.5) / n) and CLAMPS
  to the border value outside the centres' hull (measured: a ramp 0, 1, 2, 3 reads
  0 at u = 0.1 and 3 at u = 0.9). Our field is trilinear of voxel-centred values
  with ZERO outside, i.e. it ramps to 0 one voxel beyond the last centre. So we pad
  one zero voxel on every side and map the unit cube onto index coordinates
  [-1.5, n + 0.5]: inside, Mitsuba's cell-centred trilinear equals ours exactly, and
  the clamped border is the zero pad.
* Camera: Mitsuba's perspective camera looks along +z with +x to the LEFT of the
  image and +y up; Blender's looks along -z with +x right, +y up. So
  to_world = camera_to_world · diag(-1, 1, -1, 1). fov is the full horizontal
  angle of the (unshifted) view plane; Blender's shift becomes
  ``principal_point_offset_x/y`` in units of the film width/height (x positive =
  right, y positive = down in Mitsuba, up in Blender). Pixel aspect must be 1.
  Mitsuba averages each pixel over its area (box filter) where our rays go through
  pixel centres: the same to second order in the image's smoothness.
* Sun: Mitsuba's ``directional`` emitter takes the direction light travels and an
  irradiance (W/m²), exactly our Sun.direction and L_in·c_in.
* Depth: ``volpath``'s max_depth counts path vertices including the sensor ray's
  end: max_depth = 1 shows only emitters seen directly (the sky through the cloud,
  τ·L_env), max_depth = k + 1 adds scattering orders up to k. Null-BSDF crossings
  of the medium's bounding cube do not count.
"""
from __future__ import annotations

import numpy as np

_MI = None


def mitsuba():
    """Import Mitsuba with the scalar_rgb variant (needs no system library)."""
    global _MI
    if _MI is None:
        import mitsuba as mi
        mi.set_variant("scalar_rgb")
        _MI = mi
    return _MI


def _transform(m: np.ndarray):
    mi = mitsuba()
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def grid_to_world(volume) -> np.ndarray:
    """(4, 4) transform from Mitsuba's unit cube to world for the zero-padded grid.

    The padded grid has n + 2 cells per axis; cell c's centre (c + 0.5)/(n + 2) of the
    unit cube must land on our index c - 1, so unit u ↦ index (n + 2)·u - 1.5.
    """
    n = np.array(volume.shape, dtype=np.float64)
    unit_to_index = np.diag([*(n + 2.0), 1.0])
    unit_to_index[:3, 3] = -1.5
    return volume.index_to_world @ unit_to_index


def medium_dict(volume, sigma_t: float, albedo: float, g: float) -> dict:
    """Heterogeneous medium with extinction sigma_t·ρ (per BU), albedo β, HG phase g."""
    mi = mitsuba()
    rho = np.pad(np.asarray(volume.density, dtype=np.float32), 1)
    data = np.ascontiguousarray(rho.transpose(2, 1, 0)[..., None])  # [z, y, x, 1]
    return {
        "type": "heterogeneous",
        "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(data),
                    "filter_type": "trilinear", "to_world": _transform(grid_to_world(volume))},
        "scale": float(sigma_t),
        "albedo": float(albedo),
        "phase": {"type": "hg", "g": float(g)},
    }


def bounding_cube_dict(volume, medium: dict) -> dict:
    """Null-BSDF cube (Mitsuba's cube spans [-1, 1]³) around the padded grid holding the medium."""
    cube_to_unit = np.diag([0.5, 0.5, 0.5, 1.0])
    cube_to_unit[:3, 3] = 0.5
    return {"type": "cube", "to_world": _transform(grid_to_world(volume) @ cube_to_unit),
            "bsdf": {"type": "null"}, "interior": medium}


def sensor_dict(camera, spp: int, seed: int = 0) -> dict:
    """Perspective sensor whose pixel-centre rays are our Camera.rays()."""
    if abs(camera.pixel_aspect_x - camera.pixel_aspect_y) > 1e-9:
        raise ValueError("the Mitsuba reference supports square pixels only")
    xmin, xmax, ymin, ymax = camera.view_plane()
    half_w = 0.5 * (xmax - xmin)
    fov = 2.0 * np.degrees(np.arctan(half_w))
    off_x = 0.5 * (xmax + xmin) / (xmax - xmin)    # + = right, in film widths
    off_y = -0.5 * (ymax + ymin) / (ymax - ymin)   # Mitsuba: + = down, in film heights
    to_world = camera.camera_to_world @ np.diag([-1.0, 1.0, -1.0, 1.0])
    return {
        "type": "perspective", "fov": float(fov), "fov_axis": "x",
        "principal_point_offset_x": float(off_x), "principal_point_offset_y": float(off_y),
        "near_clip": float(camera.clip_start), "far_clip": float(camera.clip_end),
        "to_world": _transform(to_world),
        "film": {"type": "hdrfilm", "width": int(camera.width), "height": int(camera.height),
                 "rfilter": {"type": "box"}, "pixel_format": "rgb",
                 "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }


def scene_dict(scene, sigma_t: float, albedo: float, g: float, *, max_depth: int, spp: int,
               seed: int = 0, sun_irradiance=None, env_radiance=None) -> dict:
    """Mitsuba scene dict for our Scene.

    sun_irradiance: None (no sun) or RGB (3,) = L_in·c_in; env_radiance: None (black
    background) or RGB (3,) constant environment (it lights the cloud too, so use it
    with max_depth = 1 only, for the sky seen through the cloud).
    """
    d = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": 100000},
        "sensor": sensor_dict(scene.camera, spp, seed),
        "cloud": bounding_cube_dict(scene.volume, medium_dict(scene.volume, sigma_t, albedo, g)),
    }
    if sun_irradiance is not None:
        d["sun"] = {"type": "directional",
                    "direction": [float(x) for x in scene.sun.direction],
                    "irradiance": {"type": "rgb", "value": [float(x) for x in np.broadcast_to(sun_irradiance, 3)]}}
    if env_radiance is not None:
        d["env"] = {"type": "constant",
                    "radiance": {"type": "rgb", "value": [float(x) for x in np.broadcast_to(env_radiance, 3)]}}
    return d


def render(scene, sigma_t: float, albedo: float, g: float, *, max_depth: int, spp: int,
           seed: int = 0, sun_irradiance=None, env_radiance=None) -> np.ndarray:
    """One Mitsuba render: (H, W, 3) float64 linear radiance, row 0 at the top."""
    mi = mitsuba()
    sc = mi.load_dict(scene_dict(scene, sigma_t, albedo, g, max_depth=max_depth, spp=spp,
                                 seed=seed, sun_irradiance=sun_irradiance,
                                 env_radiance=env_radiance))
    img = np.array(mi.render(sc, spp=int(spp), seed=int(seed)), dtype=np.float64)
    return img[..., :3]


def transmittance(scene, sigma_t: float, *, spp: int, seed: int = 0) -> np.ndarray:
    """τ to the background per pixel, (H, W): the sky of radiance 1 seen through the
    cloud (max_depth 1; delta tracking, so each sample is 0 or 1)."""
    return render(scene, sigma_t, 1.0, 0.0, max_depth=1, spp=spp, seed=seed,
                  env_radiance=1.0).mean(axis=-1)


def order_images(scene, sigma_t: float, albedo: float, g: float, *, orders, spp: int,
                 seed: int = 0, L_in: float = 1.0) -> dict:
    """Radiance of the sun's light scattered exactly k times, for k in ``orders``,
    and of groups of orders, with its Monte Carlo standard error.

    orders: ints ≥ 1, or (lo, hi) tuples for the sum of orders lo..hi.
    Returns {order or (lo, hi): (mean (H, W), stderr (H, W))} float64, for a grey sun
    of irradiance L_in (radiance in the same units, row 0 at the top).

    Each term is render(max_depth = hi + 1) − render(max_depth = lo) on the SAME
    paths: Mitsuba's independent sampler draws a pixel's samples from one
    sequential stream, so only spp = 1 renders replay identically across depths
    (measured: with spp = 64 the difference of depths 3 and 2 went negative, with
    spp = 1 per seed it stays ≥ -1e-7). So we render spp times at spp = 1 with
    seeds seed..seed+spp-1, difference per seed, and take the mean and the
    standard error over seeds. Lower orders then add no noise to a higher one.
    """
    mi = mitsuba()
    keys = []
    for o in orders:
        lo, hi = (int(o), int(o)) if np.isscalar(o) else (int(o[0]), int(o[1]))
        if lo < 1 or hi < lo:
            raise ValueError(f"bad order {o!r}")
        keys.append((o, lo, hi))
    depths = sorted({d for _, lo, hi in keys for d in (lo, hi + 1) if d > 1})
    scenes = {d: mi.load_dict(scene_dict(scene, sigma_t, albedo, g, max_depth=d, spp=1,
                                         seed=seed, sun_irradiance=L_in))
              for d in depths}
    H, W = scene.camera.height, scene.camera.width
    acc = {o: np.zeros((H, W)) for o, _, _ in keys}
    acc2 = {o: np.zeros((H, W)) for o, _, _ in keys}
    for s in range(int(spp)):
        img = {d: np.array(mi.render(sc, spp=1, seed=int(seed) + s), dtype=np.float64)[..., :3].mean(-1)
               for d, sc in scenes.items()}
        img[1] = 0.0  # max_depth 1: the sun is never seen directly
        for o, lo, hi in keys:
            x = img[hi + 1] - img[lo]
            acc[o] += x
            acc2[o] += x * x
    out = {}
    for o, _, _ in keys:
        m = acc[o] / spp
        var = np.maximum(acc2[o] / spp - m * m, 0.0) / max(spp - 1, 1)
        out[o] = (m, np.sqrt(var))
    return out
