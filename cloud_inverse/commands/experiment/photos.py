"""``experiment photos [--cases N] [--seed S] [--json] [--out DIR]``: render-back on
Cycles-rendered photographs with hidden parameters, through the user's whole path.

For each case (photo_cases.draw_case: a cloud, a view, a sun, hidden parameters in
Blender's units, a sky, sometimes haze and JPEG):

1. the neutral scene is saved (blender/render_back.py) and precomputed as ``estimate``
   will read it (so estimate finds it in the cache);
2. the photograph: the hidden parameters written in, Cycles with a transparent film
   (alpha = the truth of where the cloud is), the sky behind and the haze in front,
   8-bit sRGB, PNG or JPEG;
3. the user's path: ``estimate --blend neutral.blend --photo P --apply`` (photo analysis,
   search, Apply), then Cycles renders ``applied.blend`` as saved;
4. scores, all over the photograph's true cloud pixels (alpha ≥ 0.5), O at 64 levels of
   display values (both images 8-bit): the applied render against the photograph; the
   best candidate's model image (candidate_01.png) against the photograph, and against
   the applied render (what the panel shows against what Cycles gives, the photograph
   aside); the baselines: the neutral scene rendered as saved, and Reinhard colour
   transfer of it toward the photo's analysed cloud pixels; the floor: a second Cycles
   render of the hidden parameters (seed 2) against the photograph, O between two
   renders of one cloud; the same after a 3×3 box on both images; the mask's IoU; the
   parameter errors; the seconds of each stage.

The cases are seeded (--seed), so a figure can be reproduced; ``--out DIR`` keeps each
case's files (neutral.blend, photo, estimate's folder, renders, sheet.png) and
result.json. About 1–6 minutes a case on 2 cores at 320×240 (the photograph, the floor
and the applied render at 1024 spp: 20–140 s each; 10 min or more each on the Disney
cases with ambient emission, case05 and case17).
"""
from __future__ import annotations

import contextlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ...core.errors import CloudInverseError
from .. import common
from . import photo_cases

#: the issue's targets, reported beside the figures
TARGETS = {"applied_O_max": "<= 0.10", "applied_O_median": "<= 0.06", "model_minus_applied_max": "<= 0.03"}
TRUTH_ALPHA = 0.5
PHOTO_SAMPLES = 1024
NEUTRAL_SAMPLES = 64


def add_arguments(p) -> None:
    common.add_option(p, "json")
    p.add_argument("--cases", type=int, default=20, help="number of cases, case00.. (default 20)")
    p.add_argument("--only", nargs="*", default=None, metavar="CASE", help="only these cases (e.g. case03)")
    common.add_option(p, "seed", help="seed of the case draws and of the searches (default 0)")
    common.add_option(p, "width")
    common.add_option(p, "height")
    # a photograph has no Monte Carlo grain: at 64 spp the photo's own grain made the
    # floor 0.05-0.22 and widened the histogram the search fits (case00's applied O 0.38
    # at 64 spp, 0.12 at 1024, its parameters then within 7 %)
    p.add_argument("--samples", type=int, default=PHOTO_SAMPLES,
                   help=f"Cycles samples of the photograph, denoised (default {PHOTO_SAMPLES})")
    p.add_argument("--render-samples", type=int, default=PHOTO_SAMPLES,
                   help=f"Cycles samples of the applied render, denoised (default {PHOTO_SAMPLES}; the "
                        f"neutral baseline's at most {NEUTRAL_SAMPLES})")
    common.add_option(p, "method")
    p.add_argument("--estimate-args", default="",
                   help="extra options for estimate, one string: --estimate-args=\"--optimizer ga\"")
    common.add_option(p, "cache")
    p.add_argument("--data", default=None, help="shared data folder (default ../shared/data beside the checkout)")
    p.add_argument("--out", default=None, help="keep each case's files and result.json here")


def run(args) -> int:
    common.require_at_least(args, cases=1, width=16, height=16, samples=1, render_samples=1)
    common.require_bpy("the photos experiment")
    from ...blender.cloud_layers import default_data_dir
    data = Path(args.data) if args.data else default_data_dir()
    if not (data / "photos").is_dir():
        raise CloudInverseError(f"the photos experiment needs the shared data folder (skies, the Disney cloud): "
                                f"{data} has no photos/ (give --data or set CLOUD_INVERSE_DATA)")
    log = common.logger(args.json)
    cases = photo_cases.draw_cases(args.cases, args.seed or 0, args.width, args.height)
    if args.only:
        unknown = sorted(set(args.only) - {c.name for c in cases})
        if unknown:
            raise CloudInverseError(f"--only: no case {unknown} among case00..case{args.cases - 1:02d}")
        cases = [c for c in cases if c.name in args.only]
    with contextlib.ExitStack() as stack:
        if args.out:
            root = Path(args.out)
            common.make_out_dir(root)
        else:
            root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ci_photos_")))
        rows = []
        for c in cases:
            log(f"{c.name}: {c.volume}, sun az {c.sun_azimuth:.0f}° el {c.sun_elevation:.0f}°, sky {c.sky}"
                f"{', haze' if c.haze < 1 else ''}{f', JPEG {c.jpeg}' if c.jpeg else ''}")
            rows.append(run_case(c, root / c.name, data, args, log))
        out = {"experiment": "photos", "seed": args.seed or 0, "cases": rows, "summary": summarise(rows),
               "targets": TARGETS,
               "config": {"width": args.width, "height": args.height, "photo_samples": args.samples,
                          "render_samples": args.render_samples, "method": args.method,
                          "estimate_args": args.estimate_args, "truth_alpha": TRUTH_ALPHA,
                          "n_levels": common.N_LEVELS}}
        if args.out:
            common.write_json(root / "result.json", out)
    for line in table(rows):
        log(line)
    log(summary_line(out["summary"]))
    if args.json:
        common.print_json(out)
    return 0


def _as_8bit(linear: np.ndarray) -> np.ndarray:
    """What an 8-bit file of ``linear`` holds, back in linear (both sides of a score alike)."""
    from ...core.colour import srgb_to_linear
    return srgb_to_linear(common.srgb8(linear).astype(np.float32) / 255.0)


def _render_saved(path, samples: int, seed: int = 1, haze=None) -> tuple[np.ndarray, float]:
    """Cycles on a .blend as saved (its resolution, World, bounces), denoised.

    haze (pre, sky (H, W, 3) linear): a κ_a the file holds is taken out of Cycles and
    put back after, as eq. 3 with the precompute's t_c, exactly as the photograph's haze
    was made (so the photo and the applied render differ in the cloud alone; when this
    was written the haze's World Volume also made a render 20–100× slower); the haze
    box Apply writes is checked against eq. 3 by
    tests/blender/test_apply.py::test_cycles_renders_kappa_a."""
    import bpy
    from ...blender import render, world
    with common.quiet_stdout():
        bpy.ops.wm.open_mainfile(filepath=str(Path(path).resolve()))
    scene = bpy.context.scene
    kn = world.kappa_node(scene)
    kappa = np.zeros(3) if kn is None else np.array([kn.inputs[k].default_value for k in world.KAPPA_SOCKETS])
    if haze is not None and np.any(kappa > 0):
        world.write_atmosphere(scene, (0.0, 0.0, 0.0))
    img, wall = render.render(scene, samples=samples, seed=seed, denoise=True)
    img = np.maximum(img[..., :3], 0.0)
    if haze is not None and np.any(kappa > 0):
        from ...core.params import Params
        img = make_photograph(img, np.zeros(img.shape[:2], np.float32), haze[1], haze[0],
                              Params(kappa_a=tuple(kappa)), over=img)
    return img, wall


def _kept(path: Path, key: dict, make):
    """``make()`` → (array, seconds), kept in ``path`` (.npz) with ``key``: a rerun into
    the same --out reuses what the same case and settings gave (seconds 0)."""
    import json
    k = json.dumps(key, sort_keys=True)
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == k:
                    return tuple(z[f"a{i}"] for i in range(int(z["n"]))) + (0.0,)
                # say why a kept render is made again (a re-render can take many minutes)
                was = json.loads(str(z["key"]))
                diff = [f"{n}: {json.dumps(was.get(n))[:40]} → {json.dumps(v)[:40]}"
                        for n, v in key.items() if was.get(n) != v]
                print(f"note: {path} was made with other settings ({'; '.join(diff) or 'its key'}); "
                      "making it again", file=sys.stderr, flush=True)
        except (OSError, ValueError, KeyError):
            pass
    *arrays, secs = make()
    np.savez_compressed(path, key=k, n=len(arrays), **{f"a{i}": a for i, a in enumerate(arrays)})
    return (*arrays, secs)


def _photo_layer(folder: Path, case, args, seed: int, truth, k_max: int, make):
    """The photograph's Cycles layer of render seed ``seed`` (rgb, alpha, seconds), kept
    in the case folder (seed 1: the photograph; seed 2: the floor's second render),
    keyed by what the render depends on: the case, the hidden parameters as Apply writes
    them (``truth``, Params) and the volume bounces (``k_max``), not the precompute's
    CODE_VERSION (a change to the precompute re-rendered bit-identical photographs)."""
    name = "photo_layer.npz" if seed == 1 else f"photo_layer_seed{seed}.npz"
    return _kept(folder / name, {"case": case.to_dict(), "samples": args.samples, "seed": seed,
                                 "truth": truth.to_dict(), "k_max": int(k_max)}, make)


def make_photograph(rgb, alpha, sky, pre, params, over=None) -> np.ndarray:
    """The camera's image (H, W, 3) float32 linear: the cloud layer (premultiplied
    ``rgb``, ``alpha``) over ``sky``, seen through the haze κ_a (params) over the
    distance t_c to the cloud front (the precompute's, at its cloud pixels):
    L = (rgb + (1 − α)·sky)·a + (1 − a)·sky, a = e^{−κ_a t_c} (1 off the cloud).
    over: an image already over its sky (then L = over before the haze)."""
    L = rgb + (1.0 - alpha)[..., None] * sky if over is None else over
    kappa = np.asarray(params.kappa_a, np.float64)
    if np.any(kappa > 0):
        a = np.ones(L.shape, np.float64).reshape(-1, 3)
        a[pre.pixels] = np.exp(-pre.t_c.astype(np.float64)[:, None] * kappa[None, :])
        a = a.reshape(L.shape)
        L = L * a + (1.0 - a) * sky
    return L.astype(np.float32)


def run_case(case, folder: Path, data, args, log) -> dict:
    """One case through the user's path → its row (scores, errors, seconds, files)."""
    import cv2
    from ...blender import render_back, scene_io
    from ...core.baselines.colour_transfer import transfer
    from ...core.params import default_ranges
    from ...core.photo import analyze_photo
    from ...core.photo.benchmark.backgrounds import load_linear
    from ...core.photo.benchmark.metrics import iou
    from ...core.precompute import PrecomputeConfig
    secs: dict = {}
    t = time.perf_counter()
    with common.quiet_stdout():
        objs = render_back.build_neutral_scene(case, data, folder)
    core_scene = scene_io.read_scene(objs["scene"])            # as estimate reads neutral.blend
    pre, tp = common.precompute_cached(core_scene, PrecomputeConfig(), folder=args.cache)
    secs["precompute_s"] = tp["precompute_s"]
    ranges = default_ranges(core_scene.volume, core_scene.camera)
    truth_p = case.params(ranges.sigma_t[1], objs["frame"]["distance"])

    def layer(seed):
        return lambda: render_back.render_photo_layer(objs, truth_p, pre.k_max, args.samples, seed=seed)
    rgb, alpha, secs["photo_render_s"] = _photo_layer(folder, case, args, 1, truth_p, pre.k_max, layer(1))
    # the floor: the same hidden parameters rendered again with another seed, made into a
    # photograph alike (O between two Cycles renders of one cloud at these samples)
    rgb2, alpha2, secs["floor_render_s"] = _photo_layer(folder, case, args, 2, truth_p, pre.k_max, layer(2))
    sky = photo_cases.case_sky(case, data)
    photo_path = folder / ("photo.jpg" if case.jpeg else "photo.png")
    common.write_png(photo_path, make_photograph(rgb, alpha, sky, pre, truth_p),
                     [cv2.IMWRITE_JPEG_QUALITY, case.jpeg] if case.jpeg else [])
    photo = load_linear(photo_path)
    truth = alpha >= TRUTH_ALPHA
    secs["case_setup_s"] = (time.perf_counter() - t - secs["precompute_s"] - secs["photo_render_s"]
                            - secs["floor_render_s"])

    est_dir = folder / "estimate"
    argv = ["estimate", "--blend", str(objs["blend"]), "--photo", str(photo_path), "--out", str(est_dir),
            "--apply", "--seed", str(args.seed or 0), *args.estimate_args.split()]
    if args.method:
        argv += ["--method", args.method]
    if args.cache:
        argv += ["--cache", args.cache]
    from ...cli import main as cli_main
    t = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr if args.json else sys.stdout):
        rc = cli_main(argv)
    secs["estimate_s"] = time.perf_counter() - t
    row = {"case": case.to_dict(), "truth": truth_p.to_dict(), "cloud_pixels": int(truth.sum()),
           "model_pixels": int(pre.n_pixels), "files": str(folder)}
    if rc != 0:
        row.update(error=f"estimate exited {rc}", seconds=secs)
        log(f"  estimate failed (rc {rc})")
        return row
    import json
    result = json.loads((est_dir / "result.json").read_text())
    best = result["candidates"][0]
    analysis = analyze_photo(str(photo_path), method=args.method)
    applied_sky = analysis.sky_for_frame(pre.height, pre.width)        # the sky Apply put in the World
    applied, secs["applied_render_s"] = _kept(folder / "applied_render.npz", {"applied": best["params"],
                                              "samples": args.render_samples},
                                              lambda: _render_saved(est_dir / "applied.blend", args.render_samples,
                                                                    haze=(pre, applied_sky)))
    photo2 = _as_8bit(make_photograph(rgb2, alpha2, sky, pre, truth_p))
    # the neutral scene is a baseline far off (O ≈ 2, Reinhard ≈ 1): its grain does not matter
    ns = min(args.render_samples, NEUTRAL_SAMPLES)
    neutral, secs["neutral_render_s"] = _kept(folder / "neutral_render.npz", {"case": case.to_dict(), "samples": ns},
                                              lambda: _render_saved(objs["blend"], ns))
    model_img = load_linear(est_dir / best["image"])
    reinhard = transfer(neutral, pre.mask(), photo, analysis.mask)
    eight = {name: _as_8bit(img) for name, img in (("applied", applied), ("model", model_img),
                                                     ("neutral", neutral), ("reinhard", reinhard))}
    score = {name: common.compare_images(img, photo, truth)[0] for name, img in eight.items()}
    score["floor"] = common.compare_images(photo2, photo, truth)[0]
    # what the panel shows against what Cycles gives after Apply, photograph aside
    score["model_vs_cycles"] = common.compare_images(eight["model"], eight["applied"], truth)[0]
    # after a 3×3 box on both: most of the renders' own noise gone, what differs in the look stays
    score["applied_blur"] = common.compare_images(common.blur3(eight["applied"]), common.blur3(photo), truth)[0]
    score["floor_blur"] = common.compare_images(common.blur3(photo2), common.blur3(photo), truth)[0]
    score["search_O"] = best["O"]
    score["mask_iou"] = iou(analysis.mask, truth)
    for k in ("analyze_s", "precompute_cached", "estimate_s", "apply_s"):
        if k in result["timings"]:
            secs[f"estimate.{k}"] = result["timings"][k]
    row.update(O=score, estimate=best["params"], errors=param_errors(truth_p, best["params"]),
               c_in_photo=result["analysis"]["c_in"], seconds=secs)
    sheet = common.contact_sheet([
        (common.srgb8(photo), "photograph", f"{case.name} {case.sky}"),
        (_mask_legend(analysis.mask, truth), "mask", f"IoU {score['mask_iou']:.3f} (red: missed, blue: extra)"),
        (common.srgb8(model_img), "best candidate (model)", f"O {score['model']:.3f}"),
        (common.srgb8(applied), "Cycles after Apply", f"O {score['applied']:.3f}"),
        (common.srgb8(neutral), "neutral scene", f"O {score['neutral']:.3f}"),
        (common.srgb8(reinhard), "Reinhard of neutral", f"O {score['reinhard']:.3f}")])
    common.write_png(folder / "sheet.png", sheet)
    log(f"  applied O {score['applied']:.4f} (floor {score['floor']:.4f}; 3×3 {score['applied_blur']:.4f}, floor "
        f"{score['floor_blur']:.4f}), model O {score['model']:.4f} (search {best['O']:.4f}), neutral "
        f"{score['neutral']:.4f}, Reinhard {score['reinhard']:.4f}, mask IoU {score['mask_iou']:.3f}; "
        + ", ".join(f"{k} {v:.0f} s" for k, v in secs.items() if k.endswith("_s") and "." not in k))
    return row


def _mask_legend(mask: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: white where the mask and the truth agree on cloud, red where
    the mask missed true cloud, blue where it marked sky as cloud."""
    out = np.zeros(mask.shape + (3,), np.uint8)
    out[mask & truth] = 255
    out[truth & ~mask] = (220, 40, 40)
    out[mask & ~truth] = (60, 90, 230)
    return out


def param_errors(truth, est: dict) -> dict:
    """Errors of the estimate against the hidden parameters: L_in, σ_t and L_amb
    relative (L_amb absolute over L_in·σ_t/π when the truth has none: the ambient as a
    fraction of a lit thick cloud), β and g absolute, c_in its largest channel error,
    κ_a its mean over channels (per BU, absolute)."""
    t = truth.to_dict()
    scale_amb = t["L_in"] * t["sigma_t"] / np.pi
    return {"L_in": est["L_in"] / t["L_in"] - 1.0,
            "sigma_t": est["sigma_t"] / t["sigma_t"] - 1.0,
            "beta": est["beta"] - t["beta"],
            "g": est["g"] - t["g"],
            "ambient": (est["L_amb"] - t["L_amb"]) / max(scale_amb, 1e-12),
            "c_in": float(np.max(np.abs(np.subtract(est["c_in"], t["c_in"])))),
            "kappa_a": float(np.mean(np.subtract(est["kappa_a"], t["kappa_a"])))}


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if "O" in r]
    out = {"cases": len(rows), "failed": [r["case"]["name"] for r in rows if "O" not in r]}
    if not ok:
        return out
    O = {k: np.array([r["O"][k] for r in ok]) for k in ok[0]["O"]}
    for k, v in O.items():
        out[k] = {"median": float(np.median(v)), "mean": float(v.mean()), "max": float(v.max()),
                  "min": float(v.min())}
    out["applied_within_0.10"] = int((O["applied"] <= 0.10).sum())
    if "floor" in O:
        out["applied_minus_floor_median"] = float(np.median(O["applied"] - O["floor"]))
    out["model_minus_applied_max"] = float(np.max(np.abs(O["model"] - O["applied"])))
    out["errors_median_abs"] = {k: float(np.median([abs(r["errors"][k]) for r in ok])) for k in ok[0]["errors"]}
    secs = {}
    for r in ok:
        for k, v in r["seconds"].items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                secs.setdefault(k, []).append(v)
    out["seconds_median"] = {k: float(np.median(v)) for k, v in secs.items()}
    return out


def table(rows: list[dict]) -> list[str]:
    """The per-case table (Markdown) the README quotes."""
    lines = ["| case | cloud | sky | sun az/el | applied O | floor O | applied O 3×3 | floor 3×3 | model O | "
             "model vs Cycles | neutral O | Reinhard O | mask IoU | L_in err | σ_t err | g (true → est) | "
             "β (true → est) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r["case"]
        head = (f"| {c['name']} | {c['volume'].split('/')[-1].split(':')[0 if 'vdb' in c['volume'] else 1]} | "
                f"{c['sky']}{' haze' if c['haze'] < 1 else ''}{' jpeg' if c['jpeg'] else ''} | "
                f"{c['sun_azimuth']:.0f}°/{c['sun_elevation']:.0f}° |")
        if "O" not in r:
            lines.append(head + f" {r.get('error')} |" + " |" * 12)
            continue
        o, e, t, s = r["O"], r["errors"], r["truth"], r["estimate"]
        fl = " | ".join("-" if o.get(k) is None else f"{o[k]:.3f}" for k in ("floor", "applied_blur", "floor_blur"))
        mc = "-" if o.get("model_vs_cycles") is None else f"{o['model_vs_cycles']:.3f}"
        lines.append(head + f" {o['applied']:.3f} | {fl} | {o['model']:.3f} | {mc} | {o['neutral']:.3f} | "
                     f"{o['reinhard']:.3f} | "
                     f"{o['mask_iou']:.3f} | {100 * e['L_in']:+.0f} % | {100 * e['sigma_t']:+.0f} % | "
                     f"{t['g']:.2f} → {s['g']:.2f} | {t['beta']:.2f} → {s['beta']:.2f} |")
    return lines


def summary_line(s: dict) -> str:
    if "applied" not in s:
        return f"no case finished ({s['cases']} tried)"
    a, m = s["applied"], s["model"]
    fl = s.get("floor")
    return (f"{s['cases']} cases: applied-render O median {a['median']:.4f}, max {a['max']:.4f} "
            f"({s['applied_within_0.10']} within 0.10)"
            + (f", Cycles-vs-Cycles floor median {fl['median']:.4f}, after 3×3 applied {s['applied_blur']['median']:.4f} "
               f"floor {s['floor_blur']['median']:.4f}" if fl else "")
            + f"; model O median {m['median']:.4f}"
            + (f", model vs its Cycles render median {s['model_vs_cycles']['median']:.4f}" if "model_vs_cycles" in s
               else "")
            + "; |model − applied| max "
            f"{s['model_minus_applied_max']:.4f}; neutral median {s['neutral']['median']:.4f}, Reinhard median "
            f"{s['reinhard']['median']:.4f}; mask IoU median {s['mask_iou']['median']:.3f}"
            + (f"; failed: {s['failed']}" if s["failed"] else ""))
