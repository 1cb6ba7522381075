"""``experiment cycles [--params JSON] [--model-seeds K] [--json]``: the model against
converged Cycles renders of the same parameters after Apply.

Cycles renders the parameters written by Apply into an empty file (pixel filter
common.CYCLES_FILTER_PX), once per seed 1..N at --samples spp; their mean is the
reference. The model composes the same parameters from one precompute per seed
1..M, and each is scored against the reference (O at 64 levels, relative RMSE, both
raw and after a 3×3 box on both images, and the brightness ratio Cycles / model
overall and per band of distance to the silhouette). The floor is Cycles seed 1
against seed 2, each noisier than the reference they make together.

Default case: the bench's (194×122×194 procedural cloud at 320×240, the known
parameters common.true_params, procedural.synthetic_sky), 2 × 1024 spp, 3 model
seeds: about 20 min on 2 cores.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np

from ...core.errors import CloudInverseError
from ...core.params import Params, Ranges
from .. import common
from . import case

#: bands of distance to the silhouette (px, cv2.distanceTransform of the cloud mask)
#: for the ratio Cycles / model: the edge is where the pixel footprint and the MS
#: filter window act, the interior where multiple scattering carries the light
BANDS = ((0.0, 1.5), (1.5, 3.0), (3.0, 6.0), (6.0, np.inf))


def add_arguments(p) -> None:
    common.add_option(p, "json")
    case.add_scene_arguments(p, "multiple-scattering paths per pixel in the precompute "
                                "(default: the backend's automatic count)")
    p.add_argument("--samples", type=int, default=1024, help="Cycles samples per pixel per seed (default 1024)")
    p.add_argument("--cycles-seeds", type=int, default=2,
                   help="Cycles renders, seeds 1..N; their mean is the reference (default 2)")
    p.add_argument("--model-seeds", type=int, default=3,
                   help="precomputes, seeds 1..M, each scored against the reference (default 3)")
    p.add_argument("--params", default=None,
                   help="JSON object (or a .json file) of Params fields over the bench's known "
                        "parameters, e.g. '{\"g\": 0.4, \"sigma_t\": 1.5}'")
    p.add_argument("--sun", default=None, metavar="AZ,EL",
                   help="the sun's azimuth and elevation in degrees (azimuth clockwise from +Y towards +X, "
                        "as a key's @AZ,EL; default: the bench scene's sun)")
    p.add_argument("--refine", action="store_true",
                   help="the model from Refine Best's quiet precompute (the parameters' own σ_t and g nodes, "
                        "core/refine.py) instead of the full one")
    p.add_argument("--out", default=None, help="save the images here (.npy linear, .png display) and result.json")


def sun_angles(text: str | None) -> tuple[float, float] | None:
    """--sun 'AZ,EL' → (azimuth, elevation) degrees, checked (None: None)."""
    if text is None:
        return None
    try:
        az, el = (float(v) for v in text.split(","))
    except ValueError:
        raise CloudInverseError(f"--sun wants AZIMUTH,ELEVATION in degrees, got '{text}'") from None
    if not (np.isfinite(az) and np.isfinite(el) and 0.0 < el <= 90.0):
        raise CloudInverseError(f"--sun wants a finite azimuth and an elevation in (0, 90] degrees, got '{text}'")
    return az, el


def with_sun(scene, angles):
    """``scene`` with its sun's light coming from ``angles`` (azimuth, elevation) degrees,
    as a sequence key's @AZ,EL (blender/sun.py direction_from_angles; needs bpy); None:
    the scene as it is."""
    if angles is None:
        return scene
    from ...blender.sun import direction_from_angles
    to_sun = np.array(direction_from_angles(*angles), np.float64)
    # a Sun's direction is the one its light travels
    return dataclasses.replace(scene, sun=dataclasses.replace(scene.sun, direction=-to_sun))


def param_overrides(text: str | None) -> dict:
    """The Params fields given by ``--params``: a JSON object, or the path of a .json file
    holding one; checked for names and types ({} for None)."""
    if text is None:
        return {}
    raw = open(text, encoding="utf-8").read() if os.path.isfile(text) else text
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as e:
        raise CloudInverseError(f"--params is neither JSON nor a file: {e.msg} at character {e.pos}") from None
    if not isinstance(d, dict):
        raise CloudInverseError("--params must be a JSON object of Params fields")
    fields = list(Params.__dataclass_fields__)
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise CloudInverseError(f"--params: unknown field(s) {unknown} (Params has {', '.join(fields)})")

    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    for k, v in d.items():
        ok = (isinstance(v, list) and len(v) == 3 and all(num(x) and x >= 0 for x in v)) \
            if k in ("kappa_a", "c_in") else num(v)
        if not ok:
            raise CloudInverseError(f"--params: bad value for {k}: {v!r}")
    return d


def cycles_params(overrides: dict, ranges: Ranges) -> Params:
    """common.true_params (σ_t from ``ranges``) with ``overrides`` over them; range-checked."""
    d = common.true_params(ranges).to_dict()
    d.update(overrides)
    p = Params.from_dict(d)
    if not (p.L_in >= 0 and -1 < p.g < 1 and p.sigma_t > 0 and 0 <= p.beta <= 1 and p.L_amb >= 0):
        raise CloudInverseError(f"--params out of range (L_in ≥ 0, −1 < g < 1, σ_t > 0, 0 ≤ β ≤ 1, "
                                f"L_amb ≥ 0): {p.to_dict()}")
    return p


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}+" if not np.isfinite(hi) else f"{lo:g}-{hi:g}"


def model_vs_reference(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray, dist: np.ndarray) -> dict:
    """common.model_vs_render of a model image against the Cycles reference, with
    "band_ratios": the mean ratio Cycles / model per band of ``dist`` (px to the
    silhouette; luminance = channel mean; None for an empty band)."""
    out = common.model_vs_render(pred, ref, mask)
    lp, lr = pred.mean(-1), ref.mean(-1)
    out["band_ratios"] = {}
    for lo, hi in BANDS:
        sel = mask & (dist > lo) & (dist <= hi)
        out["band_ratios"][_band_name(lo, hi)] = float(lr[sel].mean() / max(lp[sel].mean(), 1e-12)) if sel.any() else None
    return out


def _mean_std(rows: list[dict]) -> dict:
    """{metric: {mean, std}} over the per-seed rows (std over seeds, ddof 0); band ratios
    per band (None where a band is empty)."""
    out = {}
    for k in ("O", "O_blur", "rmse", "rmse_blur", "mean_ratio"):
        v = np.array([r[k] for r in rows])
        out[k] = {"mean": float(v.mean()), "std": float(v.std())}
    out["band_ratios"] = {}
    for b in rows[0]["band_ratios"]:
        v = [r["band_ratios"][b] for r in rows]
        out["band_ratios"][b] = None if None in v else {"mean": float(np.mean(v)), "std": float(np.std(v))}
    return out


def run(args) -> int:
    common.require_at_least(args, samples=1, cycles_seeds=1, model_seeds=1)
    case.check_scene_arguments(args)
    sun_angles(args.sun)                                       # bad --sun: an error before any work
    overrides = param_overrides(args.params)
    log = common.logger(args.json)
    out = cycles_experiment(args, overrides, log)
    if args.json:
        common.print_json(out)
    return 0


def cycles_experiment(args, overrides: dict, log) -> dict:
    """Model (one precompute per seed 1..M) against Cycles (the mean of seeds 1..N) →
    the JSON object (per seed, summary, floor, config, timings)."""
    import cv2
    from ...core.io.procedural import synthetic_sky
    from ...core.model import compose as model
    from ...core import precompute as pc
    t_all = time.perf_counter()
    scene = case.scene(args)
    params = cycles_params(overrides, case.ranges_for(scene))
    common.require_bpy("the cycles experiment")  # Cycles renders the reference: checked before the precomputes
    scene = with_sun(scene, sun_angles(args.sun))
    W, H = int(scene.camera.width), int(scene.camera.height)
    sky = synthetic_sky(H, W)
    log(f"cycles experiment: volume {list(scene.volume.shape)}, {W}×{H}, params {params.to_dict()}")
    model_seeds = list(range(1, args.model_seeds + 1))
    cycles_seeds = list(range(1, args.cycles_seeds + 1))
    preds, pre_s, meta, mask, k_max, cfg = [], [], None, None, None, None
    for s in model_seeds:
        cfg = pc.PrecomputeConfig(seed=s, **({} if args.spp is None else {"spp": args.spp}))
        if getattr(args, "refine", False):
            from ...core import refine
            cfg = refine.refine_config(cfg, pc.sigma_grid(cfg, scene.volume), pc.g_grid(cfg), params)
        t = time.perf_counter()
        pre = pc.precompute(scene, cfg, backend="auto")
        pre_s.append(time.perf_counter() - t)
        if pre.n_pixels == 0:
            raise CloudInverseError("the cloud covers no pixel of the frame")
        preds.append(model.compose_image(pre, params, sky))
        if meta is None:
            meta, mask, k_max = pre.meta, pre.mask(), pre.k_max
        log(f"precompute seed {s}: {pre_s[-1]:.1f} s, {pre.n_pixels} cloud pixels, {pre.meta.get('backend')}")
        del pre
    log(f"Cycles: {len(cycles_seeds)} × {args.samples} spp, k_max {k_max} …")
    renders = common.cycles_renders(scene, params, k_max, sky, args.samples, cycles_seeds, (W, H), log=log)
    cyc = [img for img, _ in renders]
    ref = np.mean(cyc, axis=0)
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    rows = []
    for s, pred, secs in zip(model_seeds, preds, pre_s):
        r = {"seed": s, **model_vs_reference(pred, ref, mask, dist), "precompute_s": secs}
        rows.append(r)
        log(f"model seed {s}: O {r['O']:.4f} (3×3 blur {r['O_blur']:.4f}), RMSE {100 * r['rmse']:.2f} % "
            f"({100 * r['rmse_blur']:.2f} %), mean ratio Cycles/model {r['mean_ratio']:.4f}, bands "
            + ", ".join(f"{b}: {'-' if v is None else f'{v:.4f}'}" for b, v in r["band_ratios"].items()))
    summary = _mean_std(rows)
    out = {"experiment": "cycles", "volume": list(scene.volume.shape), "image": [W, H],
           "cloud_pixels": int(mask.sum()), "params": params.to_dict(),
           "per_seed": rows, "summary": summary,
           "band_pixels": {_band_name(lo, hi): int((mask & (dist > lo) & (dist <= hi)).sum()) for lo, hi in BANDS},
           "floor_O": None, "floor_O_blur": None, "floor_rmse": None}
    if len(cyc) >= 2:
        # Cycles seed 1 against seed 2: the noise of ONE reference render
        out["floor_O"], out["floor_rmse"] = common.compare_images(cyc[0], cyc[1], mask)
        out["floor_O_blur"] = common.compare_images(common.blur3(cyc[0]), common.blur3(cyc[1]), mask)[0]
    out["config"] = {"cycles_samples": args.samples, "cycles_seeds": cycles_seeds,
                     "cycles_filter_px": common.CYCLES_FILTER_PX, "model_seeds": model_seeds,
                     "n_levels": common.N_LEVELS, "k_max": k_max, "backend": meta.get("backend"),
                     "spp": meta.get("spp"), "effective_spp": meta.get("effective_spp"),
                     "paths_per_pixel": meta.get("paths_per_pixel"), "ms_window": meta.get("ms_window"),
                     "order_windows": meta.get("order_windows"), "tail_window": meta.get("tail_window"),
                     "code_version": meta.get("code_version"), "precompute": cfg.to_dict(),
                     "sun_direction": [float(x) for x in scene.sun.direction], "sun": args.sun,
                     "refine": bool(getattr(args, "refine", False))}
    out["timings"] = {"precompute_s": pre_s, "cycles_render_s": [s for _, s in renders],
                      "total_s": time.perf_counter() - t_all}
    sm = summary
    log(f"over {len(rows)} model seeds: O {sm['O']['mean']:.4f} ± {sm['O']['std']:.4f}, blurred "
        f"{sm['O_blur']['mean']:.4f} ± {sm['O_blur']['std']:.4f}, RMSE {100 * sm['rmse']['mean']:.2f} %, "
        f"mean ratio {sm['mean_ratio']['mean']:.4f}; Cycles floor O "
        f"{'-' if out['floor_O'] is None else format(out['floor_O'], '.4f')} "
        f"(seed 1 vs 2 at {args.samples} spp); {out['cloud_pixels']} cloud pixels, "
        f"{out['timings']['total_s']:.0f} s in all")
    if args.out:
        save_images(args.out, cyc, cycles_seeds, ref, preds, model_seeds, mask, sky, out)
        log(f"images and result.json in {args.out}")
    return out


def save_images(folder, cyc, cycles_seeds, ref, preds, model_seeds, mask, sky, result) -> None:
    """Write the experiment's images: linear .npy (H, W, 3) float32 and display .png for
    each Cycles seed, the reference and each model seed; ratio_model<s>.png maps
    Cycles / model luminance after a 3×3 box on both over the cloud (white 1, red → 1.1
    Cycles brighter, blue → 0.9; black off the cloud); mask.npy, sky.npy, result.json."""
    from pathlib import Path
    folder = Path(folder)
    common.make_out_dir(folder)

    def save(name, img):
        np.save(folder / f"{name}.npy", np.asarray(img, np.float32))
        common.write_png(folder / f"{name}.png", np.asarray(img, np.float32))

    for s, img in zip(cycles_seeds, cyc):
        save(f"cycles_seed{s}", img)
    save("cycles_reference", ref)
    rb = common.blur3(ref).mean(-1)
    for s, img in zip(model_seeds, preds):
        save(f"model_seed{s}", img)
        ratio = rb / np.maximum(common.blur3(img).mean(-1), 1e-12)
        t = np.clip(np.abs(ratio - 1.0) / 0.1, 0.0, 1.0)
        rgb = np.ones(ratio.shape + (3,), np.float32)
        hi = ratio > 1.0
        rgb[..., 1] -= t
        rgb[..., 2] -= np.where(hi, t, 0.0)
        rgb[..., 0] -= np.where(hi, 0.0, t)
        rgb[~mask] = 0.0
        common.write_png(folder / f"ratio_model{s}.png", (255 * rgb + 0.5).astype(np.uint8))
    np.save(folder / "mask.npy", mask)
    np.save(folder / "sky.npy", sky)
    common.write_json(folder / "result.json", result)
