"""Cycles renders of cloud layers for the labelled mask benchmark.

Each layer is one cloud volume (a shared VDB, or a procedural cumulus of some grid
size) rendered alone with ``film_transparent`` against a black camera-ray World, so:

- rgb   (H, W, 3) float32, linear Rec.709, PREMULTIPLIED: the cloud's own radiance
        (sun light scattered by the cloud, plus its ambient emission);
- alpha (H, W)   float32, 1 − transmittance through the cloud: the exact truth of
        how much of the background the cloud hides (ENVIRONMENT.md: checked to ~0.02).

The scene is written with the project's own code (``scene_io.add_*`` for volume,
camera and sun, ``apply_candidate`` for the Principled Volume / sun / World wiring,
``render.render`` for Cycles), so a layer is what Apply would make of the same
parameters: c_in is the sun's colour (and the ambient emission's), L_amb the ambient.

Renders are cached on disk, keyed by the case definition (``LayerCase.key``), under
``default_cache_dir()`` (``$CLOUD_INVERSE_MASK_BENCH`` or
``~/.cache/cloud_inverse/mask_bench``) or the folder passed; never in the repository.

Render the default set headless (2 shared cores: ~50–90 s a layer at 320×240, 32–64 spp)::

    .venv/bin/python -m cloud_inverse.blender.cloud_layers [--cache DIR] [--only NAME ...]
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: bump when the way a case becomes a render changes (invalidates the cache)
CODE_VERSION = 2

DAY_SUN = (1.0, 0.97, 0.92)        # linear RGB, max 1: midday sun, slightly warm
SUNSET_SUN = (1.0, 0.55, 0.28)     # linear RGB, max 1: low sun
SKY_AMBIENT = (0.45, 0.65, 1.0)    # linear RGB, max 1: skylight on a shadowed side (clear blue sky, B/R ≈ 2)


@dataclass(frozen=True)
class LayerCase:
    """One cloud layer render.

    volume        "vdb:<path relative to the shared data folder>" or
                  "procedural:<nx>x<ny>x<nz>:<seed>" (core.io.procedural.cumulus)
    light         'front' (sun behind the camera), 'side' (sun ~90° to the right of the
                  view), 'back' (sun behind the cloud: dark body, silver-lined edges)
    sun_colour    linear RGB, max channel 1 (= c_in; also the ambient's colour unless
                  ambient_colour is given)
    ambient       ambient radiance of an optically thick cloud as a fraction of
                  L_in/π (a white diffuse surface facing the sun); 0 = none
    optical_depth extinction along the cloud's smallest box side at mean density:
                  ~3 thin, ~40 dense
    g, beta       Henyey–Greenstein asymmetry, single-scattering albedo
    sun_elevation degrees above the horizon; view_elevation: camera looks up by this
    width, height, samples, bounces (Cycles volume bounces), denoise (OpenImageDenoise)
    ambient_colour linear RGB of the ambient emission, or None (the sun's colour, as
                  Apply makes it). A real cloud's shadowed side is lit by the blue sky:
                  a bluish ambient under a white sun is what photographs show.
    """
    name: str
    volume: str
    light: str = "front"
    sun_colour: tuple = DAY_SUN
    ambient: float = 0.0
    optical_depth: float = 40.0
    g: float = 0.6
    beta: float = 0.99
    sun_elevation: float = 35.0
    view_elevation: float = 8.0
    width: int = 320
    height: int = 240
    samples: int = 32
    bounces: int = 8
    denoise: bool = True
    seed: int = 1
    ambient_colour: tuple | None = None

    def key(self) -> str:
        d = asdict(self)
        if d["ambient_colour"] is None:      # cases from before the field keep their cache key
            del d["ambient_colour"]
        d["_code"] = CODE_VERSION
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


WDAS = "vdb:volumes/wdas_cloud_sixteenth.vdb"

#: the default set: the shared Disney cloud and procedural cumuli of three grid sizes,
#: front / side / back light, with and without ambient, thin and dense, day and sunset
DEFAULT_CASES: tuple[LayerCase, ...] = (
    LayerCase("wdas_side_day", WDAS, light="side", sun_colour=(1.0, 1.0, 1.0), sun_elevation=15.0,
              samples=64, denoise=False),                                     # the side-lit case, noisy
    LayerCase("wdas_side_day_dn", WDAS, light="side", sun_colour=(1.0, 1.0, 1.0), sun_elevation=15.0,
              samples=64, denoise=True),                                      # … and denoised
    LayerCase("wdas_front_day_amb", WDAS, light="front", ambient=0.3, samples=48, denoise=False),  # noisy too
    LayerCase("wdas_back_day", WDAS, light="back", ambient=0.15),
    LayerCase("wdas_side_sunset_amb", WDAS, light="side", sun_colour=SUNSET_SUN, ambient=0.25,
              sun_elevation=8.0),
    LayerCase("wdas_front_thin", WDAS, light="front", optical_depth=3.0, ambient=0.2),
    LayerCase("cu48_front_thin", "procedural:48x30x48:3", light="front", optical_depth=4.0, ambient=0.2),
    LayerCase("cu96_side_dense", "procedural:96x61x96:1", light="side", optical_depth=50.0),
    LayerCase("cu96_back_sunset", "procedural:96x61x96:2", light="back", sun_colour=SUNSET_SUN,
              ambient=0.2, sun_elevation=10.0),
    LayerCase("cu128_front_day", "procedural:128x80x128:4", light="front", optical_depth=30.0, ambient=0.1),
    LayerCase("cu64_side_amb", "procedural:64x40x64:5", light="side", optical_depth=20.0, ambient=0.35),
    LayerCase("cu64_front_sunset", "procedural:64x40x64:6", light="front", sun_colour=SUNSET_SUN,
              optical_depth=15.0, ambient=0.15, sun_elevation=12.0),
    # the shadowed side lit by the blue sky (bluish ambient, white sun): small and few
    LayerCase("wdas_side_skyamb", WDAS, light="side", ambient=0.35, ambient_colour=SKY_AMBIENT,
              sun_elevation=20.0, width=256, height=192),
    LayerCase("cu64_back_skyamb", "procedural:64x40x64:8", light="back", optical_depth=30.0, ambient=0.3,
              ambient_colour=SKY_AMBIENT, width=256, height=192),
    # a cumulus bank's lobes: skylit shadows darker than a pale sky (a bank of these fills its rows)
    LayerCase("cu96_side_skyamb", "procedural:96x61x96:9", light="side", optical_depth=40.0, ambient=0.2,
              ambient_colour=SKY_AMBIENT, sun_elevation=25.0),
)


def default_cache_dir() -> Path:
    env = os.environ.get("CLOUD_INVERSE_MASK_BENCH")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cloud_inverse" / "mask_bench"


def default_data_dir() -> Path:
    """../shared/data beside the checkout, or $CLOUD_INVERSE_DATA (as tests/conftest.py)."""
    env = os.environ.get("CLOUD_INVERSE_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def cache_path(case: LayerCase, cache: str | os.PathLike | None = None) -> Path:
    return Path(cache or default_cache_dir()) / f"{case.name}-{case.key()}.npz"


def load_cached(case: LayerCase, cache=None) -> dict | None:
    """The cached layer {'rgb', 'alpha', 'meta'} or None (missing or unreadable)."""
    p = cache_path(case, cache)
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("key") != case.key():
                return None
            return {"rgb": z["rgb"].astype(np.float32), "alpha": z["alpha"].astype(np.float32), "meta": meta}
    except (OSError, ValueError, KeyError):
        return None


# -- scene building ------------------------------------------------------------------

def core_volume(spec: str, name: str, data_dir: Path):
    """A volume spec ("vdb:<path under the shared data folder>" or
    "procedural:<nx>x<ny>x<nz>:<seed>") → (core Volume, matrix_world for a VDB or None,
    vdb path or None)."""
    kind, _, rest = spec.partition(":")
    if kind == "vdb":
        from ..core.io import vdb
        path = Path(data_dir) / rest
        if not path.is_file():
            from ..core.errors import CloudInverseError
            raise CloudInverseError(f"'{name}': shared volume not found: {path}")
        # VDB clouds are Y-up: +90° about X puts their up on Blender's +Z
        rot = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)
        vol = vdb.read_vdb(path, object_matrix=rot)
        return vol, rot, path
    if kind == "procedural":
        from ..core.io.procedural import cumulus
        shape_s, _, seed_s = rest.partition(":")
        shape = tuple(int(v) for v in shape_s.split("x"))
        return cumulus(shape, seed=int(seed_s or 0), name=name), None, None
    raise ValueError(f"unknown volume spec '{spec}'")


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


#: the sun's azimuth relative to the view for the named lights (degrees from the camera side)
LIGHT_AZIMUTH = {"front": 20.0, "side": 90.0, "back": 165.0}


def frame_case(case: LayerCase, volume):
    """Camera and sun (core types) for a case: :func:`frame_volume` with the light's
    azimuth (LIGHT_AZIMUTH)."""
    return frame_volume(volume, case.width, case.height, case.view_elevation,
                        LIGHT_AZIMUTH[case.light], case.sun_elevation)


def frame_volume(volume, width: int, height: int, view_elevation: float, sun_azimuth: float,
                 sun_elevation: float):
    """Camera and sun (core types) for a volume: the camera looks up by
    ``view_elevation`` degrees at the volume's bounding sphere, moved in until the
    projected box spans ~90 % of the frame; the sun stands ``sun_azimuth`` degrees from
    the camera side (0 behind the camera, 90 to the right, 180 behind the cloud) and
    ``sun_elevation`` degrees above the horizon. → (Camera, Sun, info dict)."""
    from ..core.io.procedural import look_at
    from ..core.scene import Camera, Sun
    lo, hi = volume.world_bounds()
    c = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo))
    lens, sensor = 35.0, 36.0
    half_v = np.arctan(0.5 * sensor * height / width / lens)
    dist = 0.95 * r / np.sin(half_v)
    e = np.radians(view_elevation)
    to_cam = _unit([0.0, -np.cos(e), -np.sin(e)])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def camera(d):
        return Camera(camera_to_world=look_at(c + d * to_cam, c), width=width, height=height,
                      lens_mm=lens, sensor_width_mm=sensor, sensor_height_mm=24.0, sensor_fit="AUTO",
                      clip_start=0.01 * d, clip_end=d + 4 * r)
    # move in until the projected box spans ~90 % of the frame (the sphere leaves it small)
    for _ in range(3):
        px = camera(dist).project(corners)
        span = max(np.ptp(px[:, 0]) / width, np.ptp(px[:, 1]) / height)
        dist = max(1.3 * r, dist * span / 0.9)
    cam = camera(dist)
    a, el = np.radians(sun_azimuth), np.radians(sun_elevation)
    horiz = _unit([to_cam[0], to_cam[1], 0.0])                  # from the cloud toward the camera
    right = np.cross(horiz, [0.0, 0.0, 1.0])
    to_sun = _unit(np.cos(el) * (np.cos(a) * horiz + np.sin(a) * right) + np.sin(el) * np.array([0, 0, 1.0]))
    return cam, Sun(direction=-to_sun), {"distance": dist, "radius": r, "to_sun": to_sun.tolist()}


def params_for(case: LayerCase, volume, L_in: float = 4.0):
    """Params for a case: σ_t from the optical depth over the box's smallest side at the
    mean non-zero density; L_amb so a thick cloud's ambient radiance ≈ ambient·L_in/π."""
    from ..core.params import Params
    lo, hi = volume.world_bounds()
    d = volume.density
    mean = float(d[d > 0].mean()) if (d > 0).any() else 1.0
    sigma_t = case.optical_depth / (mean * float(np.min(hi - lo)))
    L_amb = case.ambient * L_in * sigma_t / np.pi
    return Params(L_in=L_in, g=case.g, sigma_t=sigma_t, beta=case.beta, L_amb=L_amb,
                  kappa_a=(0.0, 0.0, 0.0), c_in=tuple(float(v) for v in case.sun_colour))


def _set_ambient_colour(volume_obj, colour) -> None:
    """Unhook the Emission Color from the sun (Apply drives it by the sun's Color) and
    set it to ``colour``: the ambient then has its own colour (skylight)."""
    from . import material, sun
    mat = material.volume_material(volume_obj)
    nt = mat.node_tree
    sock = sun.emission_colour_socket(nt)
    path = sock.path_from_id("default_value")
    ad = nt.animation_data
    if ad is not None:
        for fc in [fc for fc in ad.drivers if fc.data_path == path]:
            ad.drivers.remove(fc)
    sock.default_value = (float(colour[0]), float(colour[1]), float(colour[2]), 1.0)


def render_layer(case: LayerCase, data_dir: str | os.PathLike | None = None, threads: int | None = 2) -> dict:
    """Render one case in a fresh empty Blender scene → {'rgb', 'alpha', 'meta'}."""
    import bpy
    from . import render, scene_io
    from .apply import apply_candidate
    data_dir = Path(data_dir or default_data_dir())
    vol, matrix, path = core_volume(case.volume, case.name, data_dir)
    cam, sun, frame_info = frame_case(case, vol)
    params = params_for(case, vol)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    with tempfile.TemporaryDirectory(prefix="ci_layer_") as tmp:
        if path is not None:
            ob_v = scene_io.add_volume_from_file(path, scene, name=case.name, matrix_world=matrix)
        else:
            ob_v = scene_io.add_volume_object(vol, tmp, scene, name=case.name)
        scene_io.add_camera(cam, scene)
        ob_s = scene_io.add_sun(sun, scene)
        bpy.context.view_layer.update()
        apply_candidate(scene, ob_v, ob_s, params, k_max=case.bounces + 1, sky_image=None)
        if case.ambient_colour is not None:
            _set_ambient_colour(ob_v, case.ambient_colour)
        img, wall = render.render(scene, samples=case.samples, seed=case.seed, threads=threads,
                                  resolution=(case.width, case.height), volume_bounces=case.bounces,
                                  film_transparent=True, volume_biased=True, denoise=case.denoise)
    alpha = np.clip(img[..., 3], 0.0, 1.0).astype(np.float32)
    rgb = np.maximum(img[..., :3], 0.0).astype(np.float32)
    meta = {"case": asdict(case), "key": case.key(), "params": params.to_dict(), "render_s": round(wall, 2),
            "light_colour": list(case.sun_colour), "frame": frame_info,
            "blender": ".".join(str(v) for v in bpy.app.version)}
    return {"rgb": rgb, "alpha": alpha, "meta": meta}


def get_layer(case: LayerCase, cache=None, data_dir=None, render_missing: bool = True, log=None) -> dict:
    """The layer from the cache, rendered (and cached) when missing and ``render_missing``.
    Raises CloudInverseError when missing and it cannot be rendered."""
    got = load_cached(case, cache)
    if got is not None:
        return got
    from ..core.errors import CloudInverseError
    if not render_missing:
        raise CloudInverseError(f"cloud layer '{case.name}' is not rendered yet (cache {cache_path(case, cache)}); "
                                "render it with: python -m cloud_inverse.blender.cloud_layers")
    try:
        import bpy  # noqa: F401
    except ImportError:
        raise CloudInverseError(f"cloud layer '{case.name}' is not in the cache and rendering it needs bpy "
                                "(Blender as a Python module)") from None
    if log:
        log(f"rendering cloud layer {case.name} ({case.width}×{case.height}, {case.samples} spp) …")
    out = render_layer(case, data_dir)
    p = cache_path(case, cache)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, rgb=out["rgb"].astype(np.float16), alpha=out["alpha"].astype(np.float16),
                        meta=json.dumps(out["meta"]))
    os.replace(tmp, p)
    if log:
        log(f"  {out['meta']['render_s']:.1f} s → {p}")
    # what the cache gives back (float16 round trip), so a first run equals later ones
    return load_cached(case, cache) or out


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(description="render (and cache) the mask benchmark's cloud layers")
    ap.add_argument("--cache", default=None, help=f"cache folder (default {default_cache_dir()})")
    ap.add_argument("--data", default=None, help="shared data folder (default ../shared/data)")
    ap.add_argument("--only", nargs="*", default=None, help="case names (default: all)")
    ap.add_argument("--list", action="store_true")
    a = ap.parse_args(argv)
    cases = [c for c in DEFAULT_CASES if not a.only or c.name in a.only]
    if a.list:
        for c in cases:
            print(c.name, c.key(), "cached" if load_cached(c, a.cache) is not None else "missing")
        return 0
    t0 = time.perf_counter()
    for c in cases:
        get_layer(c, a.cache, a.data, log=lambda s: print(s, flush=True))
    print(f"{len(cases)} layers in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
