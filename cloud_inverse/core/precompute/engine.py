"""The precompute driver: the per-pixel terms of eqs. 5–9 (paper §4.3) → ``terms.Precomputed``.

``precompute`` runs the stages in order, reporting progress and honouring cancel:

1. geometry (``geometry.prepare_geometry``): camera rays in the cropped volume's index
   space, clipped to its box, and the sun optical depth on the sun's lattice;
2. primary rays (the backend's ``march_primary``): t_c, depth and the two integrals of
   eq. 5 at every σ node, for the rays that meet the box; pixels with depth > 0 are
   the cloud pixels;
3. multiple scattering (the backend's ``random_walk``; estimator:
   ``backends/numpy_walk.py``): orders 2..n_m per (g, σ) node and, to k_max, the tail
   tail[b] = Σ_{n_m<k≤k_max} tail_beta[b]^k f^(k) (meta["k_max"]; Apply writes Cycles
   volume bounces = k_max − 1). Each cloud pixel gets spp/w² paths for the w×w
   filter window (``config``); the paths of the w² pixels of a window take distinct
   (g, σ) sampling components (stratified by pixel position modulo w). The first
   segment, on the view ray, is marched with the primary step (0.5 voxel), the others
   with ms_step (1 voxel): the view segment's step lattice starts at the box face for
   every path of a ray, so its midpoint-rule error does not average out, while later
   segments start at random points;
4. the MS filter (``ms_filter.filter_ms``) per order (relative to ∫ρτ) and for the
   tail (``config.tail_window``; relative to ∫ρτ by default, or to the filtered order 2:
   ``config.tail_guide``), wider at high g (``config.g_windows``).

The step sizes, the windows, the path counts and the timings are recorded in meta.
"""
from __future__ import annotations

import inspect
import time
from dataclasses import replace

import numpy as np

from . import backends
from ..errors import Cancelled, CloudInverseError
from ..scene import Scene
from ..terms import Precomputed
from .config import (CODE_VERSION, PrecomputeConfig, auto_ms_scale, auto_spp, g_grid, g_windows, ms_window,
                     order_windows, paths_per_pixel, sigma_grid, tail_window)
from .geometry import prepare_geometry
from .ms_filter import filter_ms_g, to_dtype


def precompute(scene: Scene, config: PrecomputeConfig | None = None, backend="auto",
               progress=None, cancel=None) -> Precomputed:
    """Fill ``terms.Precomputed`` for the scene.

    backend: 'auto' | 'numpy' | 'opencl' or a backend instance. progress(fraction,
    stage) is called often; cancel() → True raises errors.Cancelled promptly.
    """
    cfg = config or PrecomputeConfig()
    cfg.validate()
    t_start = time.perf_counter()
    timings = {}
    be = backends.get(backend) if isinstance(backend, str) else backend
    if hasattr(be, "chunk_paths"):
        be.chunk_paths = cfg.chunk_paths

    def report(f, stage):
        if progress is not None:
            progress(float(min(max(f, 0.0), 1.0)), stage)

    def check():
        if cancel is not None and cancel():
            raise Cancelled("precompute cancelled")

    cam, vol, sun = scene.camera, scene.volume, scene.sun
    H, W = int(cam.height), int(cam.width)
    if H < 1 or W < 1:
        raise CloudInverseError(f"camera resolution {W}×{H} is empty")
    sigma = sigma_grid(cfg, vol)
    g = g_grid(cfg)
    orders = np.arange(2, cfg.n_m + 1, dtype=np.int64)
    k_max = int(cfg.k_max) if cfg.has_tail else int(cfg.n_m)
    tail_beta = np.asarray(cfg.tail_beta, np.float64) if cfg.has_tail else None
    if tail_beta is not None and (tail_beta.size < 1 or np.any(np.diff(tail_beta) <= 0)):
        raise CloudInverseError("tail_beta must be increasing")

    report(0.0, "geometry")
    t = time.perf_counter()
    geo = prepare_geometry(scene, cancel)
    rho, i2w, D_sun = geo.density, geo.index_to_world, geo.sun_depth
    o_i, d_i, d_w, t0, t1 = geo.origins, geo.dirs, geo.dirs_world, geo.t0, geo.t1
    step = cfg.step if cfg.step is not None else 0.5 * geo.voxel_bu
    ms_step = cfg.ms_step if cfg.ms_step is not None else 1.0 * geo.voxel_bu
    hit = np.flatnonzero(t1 > t0)
    timings["geometry_s"] = time.perf_counter() - t
    report(0.05, "sun depth")
    check()

    # ---- primary rays: t_c, depth, eq. 5 integrals, for rays that meet the box
    t = time.perf_counter()
    S = sigma.size
    prim = {"t_c": np.zeros(hit.size, np.float32), "depth": np.zeros(hit.size, np.float32),
            "single": np.zeros((S, hit.size), np.float32), "ambient": np.zeros((S, hit.size), np.float32)}
    for a in range(0, hit.size, cfg.chunk_rays):
        check()
        b = min(hit.size, a + cfg.chunk_rays)
        r = hit[a:b]
        out = be.march_primary(rho, D_sun, o_i[r], d_i[r], t0[r], t1[r], step, sigma, cancel)
        for k in prim:
            prim[k][..., a:b] = out[k]
        report(0.05 + 0.15 * b / max(hit.size, 1), "single scattering")
    timings["primary_s"] = time.perf_counter() - t
    cloud = prim["depth"] > 0
    rays = hit[cloud]
    P = rays.size
    if P == 0:
        raise CloudInverseError("no camera ray meets the cloud: check the camera framing and the volume")

    # ---- multiple scattering
    t = time.perf_counter()
    K, G = orders.size, g.size
    config_ms_auto = cfg.ms_scale is None
    if config_ms_auto:                          # the window follows the cloud's size
        cfg = replace(cfg, ms_scale=auto_ms_scale(P))
    win = ms_window(cfg.ms_scale)
    spp = int(cfg.spp) if cfg.spp is not None else auto_spp(be)
    n_paths = paths_per_pixel(spp, win, P, cfg.small_cloud_paths or cfg.spp is None) * int(cfg.path_factor)
    multiple = np.zeros((K, G, S, P), np.float32)
    tail = np.zeros((tail_beta.size, G, S, P), np.float32) if tail_beta is not None else None
    ms_chunk = max(1, cfg.chunk_paths // n_paths)
    accepts = _keywords(be.random_walk)
    # position of each pixel in the ms_scale × ms_scale tiling: every filter window
    # then holds each stratum once, so its paths cover the (g, σ) components evenly
    strata = ((rays // W) % win) * win + (rays % W) % win
    for a in range(0, P, ms_chunk):
        check()
        b = min(P, a + ms_chunk)
        r = rays[a:b]
        # optional refinements, passed to backends that implement them
        extra = {k: v for k, v in (("strata", strata[a:b]), ("sun_mis", cfg.sun_mis), ("view_step", step),
                                    ("stratify", cfg.stratify))
                 if k in accepts}

        def sub(f, a=a, b=b):
            report(0.2 + 0.75 * (a + f * (b - a)) / P, "multiple scattering")

        res = be.random_walk(rho, D_sun, o_i[r], d_i[r], t0[r], t1[r], sun.to_sun, sigma, g,
                             orders, n_paths, [cfg.seed, a], cancel, sub,
                             k_max=k_max, tail_beta=tail_beta, step=ms_step, linear=i2w[:3, :3],
                             **extra)
        if tail_beta is not None:
            multiple[..., a:b], tail[..., a:b] = res
        else:
            multiple[..., a:b] = res
        report(0.2 + 0.75 * b / P, "multiple scattering")
    timings["multiple_s"] = time.perf_counter() - t
    check()
    t = time.perf_counter()
    pixels = rays.astype(np.int32)
    wins = order_windows(cfg, orders)
    guide = prim["ambient"][:, cloud] if cfg.ms_filter == "ratio" else None
    for j in range(K):
        tj = time.perf_counter()
        if wins[j] > 1:
            multiple[j] = filter_ms_g(multiple[j], guide, pixels, H, W, g_windows(cfg, wins[j], g),
                                      wide_guide=cfg.wide_guide)
        timings[f"filter_order_{int(orders[j])}_s"] = time.perf_counter() - tj
    tail_win = tail_window(cfg)
    # what the tail's ratio filter follows (None: a box filter); order 2 only where it is held
    tail_guide = (None if guide is None else
                  "order2" if cfg.tail_guide == "order2" and K > 0 and int(orders[0]) == 2 else "ambient")
    ms_dtype = np.float16 if cfg.store_float16 else np.float32
    tj = time.perf_counter()
    if tail is not None and tail_win > 1:
        tw = g_windows(cfg, tail_win, g)
        tguide = multiple[0] if tail_guide == "order2" else guide   # order 2 filtered above: (G, S, P)
        # every albedo node at once, in the stored type
        tail = filter_ms_g(tail, tguide, pixels, H, W, tw, ms_dtype, wide_guide=cfg.wide_guide)
    timings["filter_tail_s"] = time.perf_counter() - tj
    timings["filter_s"] = time.perf_counter() - t
    t = time.perf_counter()
    multiple, tail = to_dtype(multiple, ms_dtype), None if tail is None else to_dtype(tail, ms_dtype)
    timings["store_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start

    peak_bytes = _peak_bytes(rho, cfg, S, G, K, tail_beta, P, n_paths) + D_sun.nbytes
    pre = Precomputed(
        height=H, width=W, pixels=pixels,
        t_c=prim["t_c"][cloud], cos_theta=(d_w[rays] @ (-sun.direction)).astype(np.float32),
        depth=prim["depth"][cloud], sigma=sigma, g=g,
        single=np.ascontiguousarray(prim["single"][:, cloud]),
        ambient=np.ascontiguousarray(prim["ambient"][:, cloud]),
        multiple=multiple, orders=orders, tail=tail,
        tail_beta=tail_beta,
        meta={"backend": getattr(be, "name", str(be)), "k_max": k_max, "code_version": CODE_VERSION,
              "config": cfg.to_dict(), "spp": spp, "spp_auto": cfg.spp is None,
              "ms_scale_auto": config_ms_auto,
              "paths_per_pixel": n_paths, "effective_spp": n_paths * win ** 2,
              "path_factor": int(cfg.path_factor),
              "ms_window": win, "order_windows": order_windows(cfg, orders),
              "tail_window": tail_window(cfg),
              "tail_g_windows": g_windows(cfg, tail_window(cfg), g),
              "tail_guide": tail_guide, "wide_guide": cfg.wide_guide,
              "step_bu": step, "ms_step_bu": ms_step, "view_step_bu": step, "volume_shape": list(vol.shape),
              "cropped_shape": list(rho.shape), "timings": timings,
              "peak_memory_mb_estimate": peak_bytes / 2 ** 20,
              "sun_lattice_mb": D_sun.nbytes / 2 ** 20, "sun_lattice_shape": list(D_sun.table.shape),
              "estimator": "path-level one-sample MIS over (g, sigma) nodes"
                           + {0: "", 1: ", sun-lobe MIS at the last vertex"}.get(
                               int(cfg.sun_mis), ", sun-lobe MIS at the last two vertices")})
    pre.meta["precomputed_mb"] = pre.nbytes() / 2 ** 20
    report(1.0, "done")
    return pre


def _keywords(fn) -> set:
    """Names of fn's parameters (empty when it has no signature)."""
    try:
        return set(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return set()


def _peak_bytes(rho, cfg, S, G, K, tail_beta, P, n_paths) -> int:
    """Rough upper bound of the working memory (bytes), for meta."""
    vox = int(np.prod(np.array(rho.shape) + 3)) * 4              # padded density (+ the sun lattice)
    B = 0 if tail_beta is None else tail_beta.size
    out = (K + B) * G * S * P * 4 * 2                             # float32 results + filter copy
    paths = cfg.chunk_paths * (3 * 8 * 4 + G * 8 * 3 + S * 8 * 4)  # walk state and temporaries
    prim = cfg.chunk_rays * S * 4 * 8
    return vox + out + paths + prim
