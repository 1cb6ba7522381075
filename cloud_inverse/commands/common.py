"""What the commands share: their input checks and logging, the scene and its
precompute, the bench case's known parameters and the source made from them, the
model's image against a Cycles render, and what they write (the output folder,
PNGs, contact sheets, JSON).

Everything heavy (OpenCV, bpy, the precompute) is imported inside the functions,
so importing this module costs nothing and ``--help`` stays instant.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import limits
from ..core.errors import CloudInverseError
from ..core.params import Params

#: histogram levels n_L of every comparison the commands report
N_LEVELS = 64
#: Cycles' pixel filter width (px) for renders scored against the model: the model
#: samples each pixel at its centre, and Cycles' 1.5 px default would blur the render
CYCLES_FILTER_PX = 0.01
#: the bench case's known parameters (a bright, fairly thick cumulus); σ_t, κ_a and
#: c_in are set by :func:`true_params`
TRUE_PARAMS = dict(L_in=4.0, g=0.6, beta=0.95, L_amb=0.05)


# -- options several commands take ----------------------------------------------
def int_in(limits_: tuple, what: str = "the value"):
    """argparse ``type``: a whole number within core.limits' ``limits_``."""
    return limits.arg_type(limits_, what, int)


def float_in(limits_: tuple, what: str = "the value"):
    """argparse ``type``: a finite number within core.limits' ``limits_``."""
    return limits.arg_type(limits_, what, float)


#: the image side option's argparse type (core.limits.IMAGE_SIDE)
IMAGE_SIDE = int_in(limits.IMAGE_SIDE, "the image side (px)")


def require_frame(width: int, height: int, what: str = "the image") -> tuple[int, int]:
    """(width, height) when each side and their product lie within core.limits
    (IMAGE_SIDE, IMAGE_PIXELS); else CloudInverseError saying which bound and why."""
    lo, hi = limits.IMAGE_SIDE
    if min(width, height) < lo:
        raise CloudInverseError(f"{what} would be {width}×{height} px; each side must be at least {lo} px "
                                "(raise the resolution or --width)")
    if max(width, height) > hi or width * height > limits.IMAGE_PIXELS[1]:
        raise CloudInverseError(f"{what} would be {width}×{height} px; at most {hi} px a side and "
                                f"{limits.IMAGE_PIXELS[1]} px in all, as the precompute's memory grows with "
                                "the pixel count (lower the resolution or --width)")
    return width, height

OPTIONS = {
    "json": dict(action="store_true", help="print one JSON object on the last line of stdout"),
    "photo": dict(default=None, help="a photograph to match instead of the synthetic source"),
    "volume": dict(default=None, help="a .vdb density volume instead of the procedural cloud"),
    "width": dict(type=IMAGE_SIDE, default=320, help="image width in pixels (default {default})"),
    "height": dict(type=IMAGE_SIDE, default=240, help="image height in pixels (default {default})"),
    "spp": dict(type=int_in(limits.SPP, "the path count"), default=None,
                help="multiple-scattering paths per pixel in the precompute (default: the backend's automatic count)"),
    "path_factor": dict(type=int_in(limits.PATH_FACTOR, "the path factor"), default=1,
                        help="walk this many times the precompute's paths (default {default}): less Monte "
                             "Carlo noise in the model, at that many times the precompute's time"),
    "backend": dict(default="auto", help="precompute backend: auto, numpy or opencl (default auto)"),
    "cache": dict(default=None, help="precompute cache folder (default: the user cache)"),
    "generations": dict(type=int_in(limits.GENERATIONS, "the generation count"), default=100,
                        help="GA generations at most (default {default})"),
    "seed": dict(type=int_in(limits.SEED, "the seed"), default=0, help="random seed (default {default})"),
    "top_k": dict(type=int_in(limits.TOP_K, "the candidate count"), default=5,
                  help="candidates kept, distinct (default {default})"),
    "eps": dict(type=float_in(limits.EPS, "the stop threshold"), default=None, help="stop threshold ε_O"),
    "n_suc": dict(type=int_in(limits.N_SUC, "the count"), default=20,
                  help="GA stop after the best is unchanged this long (default {default})"),
    "levels": dict(type=int_in(limits.LEVELS, "the level count"), default=64,
                   help="histogram levels n_L (default {default})"),
    "samples": dict(type=int_in(limits.SAMPLES, "the sample count"), default=128,
                    help="Cycles samples per pixel (default {default})"),
    "k_max": dict(type=int_in(limits.K_MAX, "the order"), default=16,
                  help="highest scattering order (Cycles bounces = k_max - 1; default {default})"),
    # the choices are core.photo.analysis.MASK_METHODS (not imported here: no OpenCV at parse time)
    "method": dict(choices=("sky_model", "chroma"), default="sky_model",
                   help="cloud mask: sky_model (deviation from a smooth clear-sky model) or chroma (the paper's "
                        "chroma classifier, the baseline); default {default}"),
    "no_plausible": dict(action="store_true",
                         help="match the histogram alone: no preference for cloud-like albedo and anisotropy "
                              "between near-ties, the sun's colour not kept to R >= G >= B, top-k not spread over "
                              "distinct looks (core/search/plausible.py, core/model/light_colour.py)"),
    "no_refine": dict(action="store_true",
                      help="skip Refine Best: the quiet precompute on the best candidate's own σ_t and g nodes and "
                           "the polish on it (about one more precompute's time on a cache miss; core/refine.py)"),
    "structure": dict(type=float_in((0.0, 100.0), "the structure weight"), default=0.0, metavar="WEIGHT",
                      help="score O + WEIGHT × the structure distance (local contrast, edge profile, lit/shadow "
                           "spread against the photo's; core/model/structure.py); 0 = the histogram alone "
                           "(default {default}). Every candidate reports its structure distance either way"),
    "structure_search": dict(choices=("both", "band", "rank"), default="both",
                             help="with --structure and Plausible Clouds, which of the two searches (the whole box, "
                                  "the plausible band) score the structure term: both, band, or rank (neither: it "
                                  "only ranks their merged candidates); default {default} (core/search/plausible.py)"),
    "light": dict(choices=("sky_corrected", "mean", "histogram", "both", "best", "photo"), default="best",
                  help="the light's colour c_in: each candidate's own, the photo's cloud colour less the sky the "
                       "candidate shows through, from the brightest cloud pixels (sky_corrected) or from all of them "
                       "(mean); the colour whose display means are the photo histogram's (histogram); each candidate "
                       "keeps the better of sky_corrected and mean (both) or of sky_corrected and histogram (best; "
                       "core/model/light_colour.py); or photo (the photo's c_in for all); default {default}"),
    "starts": dict(type=int_in(limits.STARTS, "the number of starts"), default=2,
                   help="independent starts of the memetic search, each on the whole budget, into one candidate "
                        "list (default {default}; 1 = half the search time, a wrong basin now and then)"),
}


def add_option(p, name: str, **kw) -> None:
    """Add the shared option ``--name`` (OPTIONS) to parser ``p``; ``kw`` overrides its
    keywords (default, help, required, …)."""
    spec = {**OPTIONS[name], **kw}
    if "help" in spec and "default" in spec:
        spec["help"] = spec["help"].replace("{default}", str(spec["default"]))
    p.add_argument(f"--{name.replace('_', '-')}", **spec)


# -- input checks and logging -----------------------------------------------------
def require_file(path, what: str) -> Path:
    """``path`` as a Path; CloudInverseError "<what> not found: <path>" unless it is a file."""
    p = Path(path)
    if not p.is_file():
        raise CloudInverseError(f"{what} not found: {p}")
    return p


def require_at_least(args, **least: int) -> None:
    """CloudInverseError "--name must be at least N, got V" for the first option of
    ``args`` below its bound (an option left None is not checked)."""
    for name, n in least.items():
        v = getattr(args, name)
        if v is not None and v < n:
            raise CloudInverseError(f"--{name.replace('_', '-')} must be at least {n}, got {v}")


@contextlib.contextmanager
def quiet_compiler():
    """Hide pyopencl's CompilerWarning (the OpenCL compiler printed something) for the
    block: nothing a user can act on."""
    import warnings
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Non-empty compiler output")
        yield


@contextlib.contextmanager
def quiet_stdout():
    """Send what C code prints on file descriptor 1 (Blender's "Read blend: …") to
    /dev/null for the block; Python's own prints are flushed first and go on after."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real descriptor (captured): nothing to hide
        yield
        return
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def require_bpy(what: str):
    """The bpy module; CloudInverseError "<what> needs Blender's Python module (bpy)" without it."""
    try:
        import bpy
    except ImportError as e:
        raise CloudInverseError(f"{what} needs Blender's Python module (bpy), as in .venv: {e}") from None
    return bpy


def logger(to_stderr: bool, prefix: str = ""):
    """A print for progress lines: on stderr when stdout carries the JSON result."""
    stream = sys.stderr if to_stderr else sys.stdout

    def log(msg: str) -> None:
        print(f"{prefix}{msg}", file=stream, flush=True)
    return log


# -- the scene and its precompute -------------------------------------------------
def command_scene(volume: str | None = None, shape=None, width: int = 320, height: int = 240, seed: int = 0):
    """The core Scene a command works on: the .vdb ``volume`` or the procedural cumulus
    of ``shape`` voxels (default procedural.DEFAULT_SHAPE, seeded), framed by
    procedural.scene_for_volume at width × height."""
    from ..core.io import procedural
    if volume:
        from ..core.io import vdb
        vol = vdb.read_vdb(require_file(volume, ".vdb file"))
        return procedural.scene_for_volume(vol, width, height)
    shape = procedural.DEFAULT_SHAPE if shape is None else tuple(int(s) for s in shape)
    return procedural.default_scene(shape, width=width, height=height, seed=seed)


def precompute_cached(scene, cfg, *, folder=None, backend="auto", use_cache: bool = True,
                      progress=None, log=None):
    """cache.cached_precompute with its wall time → (Precomputed, {"precompute_s",
    "precompute_cached"}); ``log`` gets one line (cloud pixels, seconds, cache hit)."""
    from ..core.precompute import cache
    t = time.perf_counter()
    with quiet_compiler():
        pre = cache.cached_precompute(scene, cfg, backend=backend, folder=folder, progress=progress,
                                      use_cache=use_cache)
    timings = {"precompute_s": time.perf_counter() - t, "precompute_cached": bool(pre.meta.get("cache_hit"))}
    if log is not None:
        log(f"precompute: {pre.n_pixels} cloud pixels, {timings['precompute_s']:.1f} s"
            f"{' (cached)' if timings['precompute_cached'] else ''}")
    return pre, timings


# -- the known parameters and the search target made from them ---------------------
def true_params(ranges) -> Params:
    """The bench case's known parameters: TRUE_PARAMS, σ_t at 0.35 of the volume's
    range (params.default_ranges), no haze, a warm sun colour."""
    return Params(sigma_t=0.35 * ranges.sigma_t[1], kappa_a=(0.0, 0.0, 0.0), c_in=(1.0, 0.95, 0.85),
                  **TRUE_PARAMS)


@dataclass
class Target:
    """What a search matches: hist (3, n_L) display histograms of the cloud pixels,
    c_in (3,), sky (H, W, 3) linear at the model's frame; for a synthetic source also
    truth (its Params), image (H, W, 3) linear and pixels (P, 3), the image's cloud
    pixels in pre.pixels order."""
    hist: np.ndarray
    c_in: np.ndarray
    sky: np.ndarray
    truth: Params | None = None
    image: np.ndarray | None = None
    pixels: np.ndarray | None = None


def synthetic_target(pre, params: Params, n_levels: int = N_LEVELS) -> Target:
    """The model's own image of ``params`` over procedural.synthetic_sky (paper
    Fig. 5(a)): a noise-free source whose answer is known."""
    from ..core.io.procedural import synthetic_sky
    from ..core.model import compose as model
    from ..core.model.objective import rgb_histograms
    from ..core.model.visible import visible_pixels
    sky = synthetic_sky(pre.height, pre.width)
    img = model.compose_image(pre, params, sky)
    px = img.reshape(-1, 3)[pre.pixels]
    # the histogram over the pixels a cloud mask would see (as the search counts them)
    hist = rgb_histograms(px[visible_pixels(pre, params.sigma_t)], n_levels)
    return Target(hist, np.asarray(params.c_in), sky, params, img, px)


def photo_target(path, pre, n_levels: int = N_LEVELS) -> Target:
    """A photograph's analysis as a search target, its sky resized to the model's frame."""
    from ..core.photo import analyze_photo
    a = analyze_photo(str(require_file(path, "photo")), n_levels=n_levels)
    return Target(a.histogram, np.asarray(a.c_in), a.sky_for_frame(pre.height, pre.width))


# -- the model's image against a render ----------------------------------------------
def compare_images(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray,
                   n_levels: int = N_LEVELS) -> tuple[float, float]:
    """(O, relative RMSE) of a render against the model over the cloud pixels.

    pred, ref: (H, W, 3) linear; mask (H, W) bool. O is eq. 2 on display histograms;
    RMSE is over linear RGB, relative to the RMS of ``ref``.
    """
    from ..core.model import objective
    a, b = pred[mask], ref[mask]
    O = float(objective.objective(objective.rgb_histograms(a, n_levels), objective.rgb_histograms(b, n_levels)))
    rmse = float(np.sqrt(np.mean((a - b) ** 2)) / max(np.sqrt(np.mean(b ** 2)), 1e-12))
    return O, rmse


def blur3(img: np.ndarray) -> np.ndarray:
    """A 3×3 box filter: on both images before comparing, it takes out most of
    Cycles' Monte Carlo grain and leaves the model's error."""
    import cv2
    return cv2.blur(img, (3, 3))


def model_vs_render(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray, n_levels: int = N_LEVELS) -> dict:
    """The model's image ``pred`` against a render ``ref`` over the cloud ``mask``:
    {"O", "rmse"} (compare_images), {"O_blur", "rmse_blur"} after blur3 on both, and
    "mean_ratio", the render's mean brightness over the model's."""
    O, rmse = compare_images(pred, ref, mask, n_levels)
    O_b, rmse_b = compare_images(blur3(pred), blur3(ref), mask, n_levels)
    return {"O": O, "O_blur": O_b, "rmse": rmse, "rmse_blur": rmse_b,
            "mean_ratio": float(ref[mask].mean() / max(pred[mask].mean(), 1e-12))}


def applied_blender_scene(core_scene, params: Params, k_max: int, sky, folder, haze=None):
    """A fresh empty Blender file holding ``core_scene`` (its VDB written to ``folder``)
    with ``params`` applied as Apply does (``haze``: Apply's, κ_a's effect on the model
    image) → (bpy scene, {'volume', 'camera', 'sun'} objects, Apply's warnings). An
    empty file: the startup cube and light would render."""
    import bpy
    from ..blender import apply, scene_io
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    obs = scene_io.build_scene(core_scene, folder, scene=scene, density=1.0)
    warns = apply.apply_candidate(scene, obs["volume"], obs["sun"], params, k_max=k_max, sky_image=sky, haze=haze)
    return scene, obs, warns


def cycles_renders(core_scene, params: Params, k_max: int, sky, samples: int, seeds,
                   resolution: tuple[int, int], denoise: bool = False,
                   filter_size: float | None = CYCLES_FILTER_PX, log=None):
    """Render ``params`` applied to ``core_scene`` in Cycles once per seed.

    sky: (H, W, 3) linear or None; resolution (width, height) px; filter_size: Cycles'
    pixel filter width in px (None: the scene's, 1.5). Returns a list of
    (image (H, W, 3) linear, seconds), one per seed."""
    from ..blender import render
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        scene, _, _ = applied_blender_scene(core_scene, params, k_max, sky, tmp)
        for seed in seeds:
            img, secs = render.render(scene, samples=samples, seed=seed, resolution=resolution,
                                      denoise=denoise, filter_size=filter_size)
            out.append((img[..., :3], secs))
            if log is not None:
                log(f"Cycles seed {seed}: {secs:.1f} s")
    return out


# -- what the commands write -----------------------------------------------------------
def check_out_dir(out: Path, what: str = "output folder") -> None:
    """CloudInverseError when ``out`` cannot become the ``what`` (a folder this
    command writes into); creates nothing."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise CloudInverseError(f"{what} {out} is a file, not a folder: remove it or choose another path")
        base = out
    else:
        base = next((p for p in out.absolute().parents if p.exists()), None)
        if base is None or not base.is_dir():
            raise CloudInverseError(f"cannot create {what} {out}: {base} is not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise CloudInverseError(f"cannot write into {base} (for {what} {out}): permission denied")


def check_outputs_writable(paths, inputs=()) -> None:
    """CloudInverseError when one of ``paths`` (the files a command writes into its
    --out) is a folder or one of the ``inputs``; creates nothing."""
    ins = {Path(p).resolve() for p in inputs}
    for p in paths:
        if p.is_dir():
            raise CloudInverseError(f"{p} is a folder; estimate writes a file of that name there: "
                                    "move it or choose another --out")
        if p.resolve() in ins:
            raise CloudInverseError(f"{p} is an input, and estimate writes its own {p.name} there: "
                                    "choose another --out")


def precompute_config(args):
    """The precompute's configuration of ``estimate`` (``args.spp``, ``args.path_factor``)."""
    from ..core.precompute import PrecomputeConfig
    return PrecomputeConfig(spp=args.spp, path_factor=args.path_factor)


def refine_chosen(args, scene, cfg, pre, est, settings, analysis, index: int = 0, budget=None):
    """``core.refine.refine_best`` with the command's cache (``args.cache``,
    ``args.no_cache``) → (est, its report with ``seconds``)."""
    from ..core import refine
    t = time.perf_counter()
    kw = {} if budget is None else {"budget": budget}
    with quiet_compiler():
        est, _, info = refine.refine_best(scene, cfg, pre, est, settings, analysis, folder=args.cache,
                                          use_cache=not args.no_cache, index=index, **kw)
    info["seconds"] = time.perf_counter() - t
    return est, info


def precompute_and_search(args, core_scene, analysis, size, warn_prefix: str = "", refine: bool = True):
    """``estimate``'s core for one scene and photo (the single-photo command and each key
    of a keyed sequence): the precompute (cached, ``args.spp`` / ``args.cache`` /
    ``args.no_cache``), the few-cloud-pixels warning (printed, led by ``warn_prefix``),
    the search with the command's settings (optimizer, GA stops, objective, seed, top-k,
    Plausible Clouds, the structure weight ``args.structure`` where the command has it),
    then Refine Best when ``refine`` and not ``args.no_refine`` (est.refine: its report;
    commands without the option skip it).
    size (W, H) of the model's image. Returns (pre, settings, sky (H, W, 3) linear, est,
    timings {precompute…, estimate_s})."""
    from ..core import limits
    from ..core.params import default_ranges
    from ..core.pipeline import EstimateSettings, estimate, structure_target_of
    from ..core.search.ga import GASettings
    cfg = precompute_config(args)
    pre, timings = precompute_cached(core_scene, cfg, folder=args.cache, use_cache=not args.no_cache)
    try:
        few = limits.cloud_pixel_notes(pre.n_pixels, args.levels)
    except ValueError as e:
        raise CloudInverseError(str(e)) from None
    if few:
        print(f"warning: {warn_prefix}{few}", file=sys.stderr)
    eps = args.eps if args.eps is not None else (0.5 if args.optimizer == "ga" else 0.0)
    settings = EstimateSettings(ranges=default_ranges(core_scene.volume, core_scene.camera),
                                optimizer=args.optimizer,
                                ga=GASettings(n_max=args.generations, eps_O=eps, n_suc=args.n_suc),
                                objective=args.objective, seed=args.seed, top_k=args.top_k,
                                plausible=not args.no_plausible, structure=getattr(args, "structure", 0.0) or 0.0,
                                structure_search=getattr(args, "structure_search", "both"),
                                light=getattr(args, "light", "best"), starts=getattr(args, "starts", 2))
    W, H = size
    sky = analysis.sky_for_frame(H, W)
    t = time.perf_counter()
    est = estimate(pre, settings, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky,
                   structure_target=structure_target_of(analysis), light_stats=analysis.light_stats())
    timings["estimate_s"] = time.perf_counter() - t
    if refine and not getattr(args, "no_refine", True):
        est, est.refine = refine_chosen(args, core_scene, cfg, pre, est, settings, analysis)
        timings["refine_s"] = est.refine["seconds"]
    return pre, settings, sky, est, timings


def write_candidates(out: Path, candidates, folder: str = "") -> list[dict]:
    """Each candidate's model image as ``out/folder/candidate_NN.png`` → its result.json
    entry (rank, O, prior, structure (the structure distance; None without the photo's
    descriptors), image path relative to ``out``, refined (O and image from Refine
    Best's quiet terms: the first candidate's O may then be above the next one's,
    which keep the full terms'), the parameters)."""
    rows = []
    for c in candidates:
        name = f"{folder}/candidate_{c.rank:02d}.png" if folder else f"candidate_{c.rank:02d}.png"
        write_png(out / name, c.image)
        p = c.params.to_dict()
        rows.append({"rank": c.rank, "O": c.O, "prior": c.prior, "structure": getattr(c, "structure", None),
                     "image": name, "refined": bool(getattr(c, "refined", False)),
                     "params": {k: p[k] for k in ("L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a", "c_in")}})
    return rows


def open_scene_for_estimate(bpy, blend: Path, out: Path, own_outputs, inputs, cache):
    """Before anything is made: ``out`` usable and ``own_outputs(out)`` (the files the
    command writes there) replaceable and none of ``inputs``; the cache folder usable;
    then ``blend`` opened. Returns bpy.context.scene; CloudInverseError otherwise."""
    check_out_dir(out)
    if out.is_dir():
        check_outputs_writable(own_outputs(out), inputs)
    from ..core.precompute.cache import default_dir
    check_out_dir(Path(cache) if cache else default_dir(), "cache folder")
    try:
        with quiet_stdout():
            bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
    except RuntimeError as e:
        raise CloudInverseError(f"cannot open {blend}: {str(e).splitlines()[0]}") from None
    return bpy.context.scene


def remove_previous_outputs(paths) -> None:
    """Remove the files of ``paths`` an earlier run wrote (a reused --out), nothing else."""
    for p in paths:
        try:
            if p.is_file() or p.is_symlink():
                p.unlink()
        except OSError as e:
            raise CloudInverseError(f"cannot replace {p} from an earlier run: {e.strerror or e}") from None


def make_out_dir(out) -> list[Path]:
    """mkdir -p ``out`` (CloudInverseError when it cannot be made); returns the folders
    it created, deepest first (for :func:`remove_empty`)."""
    out = Path(out)
    check_out_dir(out)
    missing = [p for p in [out.absolute(), *out.absolute().parents] if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CloudInverseError(f"cannot create output folder {out}: {e.strerror or e}") from None
    return missing


def remove_empty(folders: list[Path]) -> None:
    """rmdir each folder (deepest first) while it is empty: a failed run that wrote
    nothing leaves no folder behind, and one that wrote something keeps it."""
    for d in folders:
        try:
            d.rmdir()
        except OSError:
            return


def srgb8(linear: np.ndarray) -> np.ndarray:
    """(..., ≥3) linear → (..., 3) 8-bit display values (sRGB of the clipped values)."""
    from ..core.colour import linear_to_srgb
    return np.round(linear_to_srgb(np.asarray(linear)[..., :3]) * 255.0).astype(np.uint8)


def write_png(path, image: np.ndarray, params=()) -> None:
    """Write an RGB image: uint8 display values as they are, floats as linear (srgb8);
    a 2-D array as grey. CloudInverseError when OpenCV cannot write it."""
    import cv2
    img = image if image.dtype == np.uint8 else srgb8(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img, list(params)):
        raise CloudInverseError(f"cannot write {path}")


def contact_sheet(tiles, height: int | None = None, gap: int = 4, strip: int = 34) -> np.ndarray:
    """[(RGB uint8 image, caption, sub-caption or None)] → one row of tiles, each scaled
    to ``height`` (default the tallest's) with its captions on a white strip under it
    (RGB uint8)."""
    import cv2
    h = int(height or max(t[0].shape[0] for t in tiles))
    row = []
    for img, text, sub in tiles:
        if img.shape[0] != h:
            img = cv2.resize(img, (int(round(img.shape[1] * h / img.shape[0])), h), interpolation=cv2.INTER_AREA)
        cap = np.full((strip, img.shape[1], 3), 255, np.uint8)
        cv2.putText(cap, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        if sub:
            cv2.putText(cap, sub, (4, 29), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (60, 60, 60), 1, cv2.LINE_AA)
        row += [np.concatenate([img, cap], axis=0), np.full((h + strip, gap, 3), 255, np.uint8)]
    return np.concatenate(row[:-1], axis=1)


def jsonable(o):
    """json.dump's ``default`` for NumPy values (anything else as its str)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def print_json(obj) -> None:
    """The command's result: one JSON object on the last line of stdout."""
    print(json.dumps(obj, default=jsonable), flush=True)


def write_json(path, obj) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, default=jsonable)
        f.write("\n")
