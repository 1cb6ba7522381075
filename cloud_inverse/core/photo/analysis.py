"""Photograph analysis (paper §4.1): the sky region → the cloud mask → the sky behind
the clouds (Laplace fill) → c_in and the cloud histogram h_usr, in ``analyze_photo``.

The cloud mask is made by one of ``MASK_METHODS``: "sky_model" (deviation from a smooth
clear-sky model, core/photo/sky_model.py) or "chroma" (the paper's chroma
classifier, core/photo/cloud_mask.py, the baseline); a painted cloud mask replaces both.

The analysis runs at the photo's working resolution (:mod:`.load`); ``PhotoAnalysis``
writes its mask and sky back at the photo's own size.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..colour import brightest, linear_to_srgb8, luminance, rgb_histograms
from ..errors import CloudInverseError
from .cloud_mask import classify
from .sky_model import classify_sky_model, refine_region
from .load import WORK_MAX_SIDE, Photo, load_photo, photo_from_array
from .poisson import laplace_fill
from .sky_region import RegionSpec, find_sky_region, mask_image

OVERCAST_SKY_FRACTION = 0.05   # below this share of clear sky in the region: overcast
# (the shared photographs: 1.8 % on the overcast one, 22–63 % on the cloudy ones)
MIN_CLOUD_SHARE = 0.002        # fewer cloud pixels than this share of the region (and < 4): clear sky
SMALL_SKY_SHARE = 0.05         # a sky region under this share of the photo: almost all ground (a warning)
CLIPPED = 0.999                # linear value treated as clipped (8-bit 255)
C_IN_SHARE = 0.03              # c_in: the brightest share of the cloud pixels (the sunlit tops) …
C_IN_MIN_PIXELS = 50           # … and at least this many pixels (or all of them)
C_IN_EDGE_PX = 2               # … away from the mask's border (px at the working resolution)
MASK_METHODS = ("sky_model", "chroma")   # the cloud mask's classifiers (the CLI's --method choices)
DEFAULT_MASK_METHOD = "sky_model"


@dataclass
class PhotoAnalysis:
    """Everything the estimator needs from a photograph, at the working resolution.

    mask        (H, W) bool   cloud pixels (True = cloud)
    sky_mask    (H, W) bool   clear-sky pixels
    anchor      (H, W) bool   the clear-sky pixels the Laplace fill keeps (sky_mask at full
                              sky chroma, less its edge band and small islands); sky_linear
                              is the photo there
    region      (H, W) bool   the sky region (cloud | sky_mask == region)
    sky_linear  (H, W, 3) float32  L_sky: the photo at clear-sky pixels, the harmonic fill
                              (∇²L = 0) behind clouds and outside the region
    c_in        (3,) float64  colour of the light incident on the clouds, linear, max = 1
    cloud_fraction  float     share of the photo's pixels marked cloud
    histogram   (3, n_levels) float64  h_usr over cloud pixels, display space, rows sum to 1
    n_levels    int
    overcast    bool          no clear sky found: grey c_in and a uniform sky fallback
    clear       bool          no cloud found (only with analyze_photo(allow_clear=True); else an error)
    photo       Photo         the decoded photograph (full-size display copy, working linear)
    region_info, classify_info, c_in_info, fill_info, warnings, timings: for the report
    """
    mask: np.ndarray
    sky_mask: np.ndarray
    anchor: np.ndarray
    region: np.ndarray
    sky_linear: np.ndarray
    c_in: np.ndarray
    cloud_fraction: float
    histogram: np.ndarray
    n_levels: int
    overcast: bool
    photo: Photo
    region_info: dict = field(default_factory=dict)
    classify_info: dict = field(default_factory=dict)
    c_in_info: dict = field(default_factory=dict)
    fill_info: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    clear: bool = False

    def sky_for_frame(self, height: int, width: int) -> np.ndarray:
        """L_sky(q) for a render frame (height, width, 3) float32, linear: the sky image
        stretched over the whole frame, as the Blender world shows it through Window
        texture coordinates (row 0 at the top)."""
        if height < 1 or width < 1:
            raise CloudInverseError(f"frame size must be positive, got {width}×{height}")
        h, w = self.sky_linear.shape[:2]
        interp = cv2.INTER_AREA if (height < h and width < w) else cv2.INTER_LINEAR
        return cv2.resize(self.sky_linear, (int(width), int(height)), interpolation=interp).astype(np.float32)

    def light_stats(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(M (3,), S̄ (3,), Ī (3,) or None) linear: the bright cloud pixels' mean colour
        (c_in before normalising), the sky fill's mean behind them and the mean over all
        the cloud pixels (None in an analysis made before it was measured), for
        model.light_colour; None when c_in was not measured (overcast, clear sky, a grey
        fallback)."""
        m, s = self.c_in_info.get("bright_mean_linear"), self.c_in_info.get("bright_sky_linear")
        if self.overcast or m is None or s is None:
            return None
        whole = self.c_in_info.get("cloud_mean_linear")
        return (np.asarray(m, np.float64), np.asarray(s, np.float64),
                None if whole is None else np.asarray(whole, np.float64))

    def mask_full(self) -> np.ndarray:
        """Cloud mask at the photo's own size (H0, W0) bool."""
        h0, w0 = self.photo.full_size
        if (h0, w0) == self.mask.shape:
            m = self.mask.copy()
        else:
            m = cv2.resize(self.mask.astype(np.uint8) * 255, (w0, h0), interpolation=cv2.INTER_LINEAR) > 127
        if self.photo.valid_full is not None:
            m &= self.photo.valid_full
        return m

    def sky_full_srgb8(self) -> np.ndarray:
        """The sky behind the clouds at the photo's own size (H0, W0, 3) uint8 sRGB: the
        photograph itself at the fill's anchor pixels (reliable clear sky), the upsampled
        fill everywhere else."""
        h0, w0 = self.photo.full_size
        # encode at working resolution, then upsample the 8-bit image: the fill is smooth,
        # and the sRGB curve on the full-size float image would cost more than the rest
        out = linear_to_srgb8(self.sky_linear)
        if (h0, w0) != out.shape[:2]:
            out = cv2.resize(out, (w0, h0), interpolation=cv2.INTER_LINEAR)
        if not self.overcast:
            sky = self.anchor.copy() if (h0, w0) == self.anchor.shape else cv2.resize(
                self.anchor.astype(np.uint8), (w0, h0), interpolation=cv2.INTER_NEAREST) > 0
            if self.photo.valid_full is not None:
                sky &= self.photo.valid_full
            np.copyto(out, self.photo.full_srgb, where=sky[..., None])
        return out

    def report(self) -> dict:
        """JSON-ready summary: what the ``analyze`` command writes as analysis.json."""
        info = self.photo.info
        return {
            "photo": {k: info.get(k) for k in ("path", "name", "format", "dtype", "channels", "colour_space",
                                               "width", "height", "work_width", "work_height", "has_alpha")},
            "c_in": [round(float(v), 6) for v in self.c_in],
            "cloud_fraction": round(float(self.cloud_fraction), 6),
            "cloud_fraction_of_region": round(float(self.mask.sum() / max(1, self.region.sum())), 6),
            "overcast": bool(self.overcast),
            "clear": bool(self.clear),
            "n_levels": int(self.n_levels),
            "sky_region": self.region_info,
            "classification": self.classify_info,
            "c_in_estimate": self.c_in_info,
            "sky_fill": self.fill_info,
            "warnings": list(self.warnings),
            "timings": {k: round(float(v), 4) for k, v in self.timings.items()},
        }


def _reliable_sky(sky: np.ndarray) -> np.ndarray:
    """The clear-sky pixels the Laplace fill is anchored to (H, W) bool: the (clear) sky less
    a 2-pixel band at its edge (mixed cloud/sky pixels there would pin the fill to cloud
    colours) and less islands smaller than 0.05 % of the frame (thin cloud that passed
    the chroma test). Falls back to the whole sky mask when nothing would remain."""
    er = cv2.erode(sky.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(er, connectivity=4)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= max(4, 0.0005 * sky.size)
    out = keep[lab]
    return out if out.any() else sky


def estimate_c_in(linear: np.ndarray, mask: np.ndarray, sky: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """c_in: the mean colour (linear RGB) of the brightest ``C_IN_SHARE`` of the cloud
    pixels (at least ``C_IN_MIN_PIXELS``), normalised so the largest channel is 1.
    With ``sky`` (H, W, 3) linear, the sky behind the clouds, info also holds its mean
    at those pixels ("bright_sky_linear"): what a translucent cloud's brightest pixels
    carry of the sky, which model.light_colour takes off per candidate; and always the
    mean over all the cloud pixels ("cloud_mean_linear"), the histogram's pixels, for
    model.light_colour's cloud-mean rule.

    The paper (§4.1) takes the brighter Otsu class; on the labelled benchmark (``experiment
    masks``) that class reaches into the shadowed and translucent parts, where the blue
    sky shows through or lights the cloud, and c_in came out up to 0.08 too blue on
    thin, back-lit and two-layer clouds. The brightest few per cent are the directly
    sunlit tops, whose colour is the light's. Brightness is the Rec.709 luminance;
    pixels with a clipped channel are left out when enough others remain, since
    clipping pulls the colour towards white. So are the ``C_IN_EDGE_PX`` border pixels
    of the mask (when enough remain): they mix cloud and sky, and at sunset the bright sky
    there is the brightest "cloud" (c_in 0.20 off on a render-back sunset, 0.003 without).
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        return np.ones(3), {"note": "no cloud pixel; grey used"}
    whole = np.asarray(linear, np.float32)[mask].mean(axis=0, dtype=np.float64)
    inner = _eroded(mask, C_IN_EDGE_PX)
    if inner.sum() >= C_IN_MIN_PIXELS:
        mask = inner
    px = np.asarray(linear, np.float32)[mask]
    behind = None if sky is None else np.asarray(sky, np.float32)[mask]
    clipped = (px >= CLIPPED).any(axis=1)
    keep = ~clipped if (~clipped).sum() >= C_IN_MIN_PIXELS else np.ones(len(px), bool)
    pool = px[keep]
    top = brightest(luminance(pool), C_IN_SHARE, C_IN_MIN_PIXELS)
    n = top.size
    mean = pool[top].mean(axis=0).astype(np.float64)
    if mean.max() <= 0:
        return np.ones(3), {"note": "black clouds; grey used"}
    info = {"rule": f"brightest {C_IN_SHARE:.0%} of the cloud pixels", "bright_pixels": int(n),
            "edge_px_excluded": C_IN_EDGE_PX if mask is inner else 0,
            "clipped_excluded": int(clipped.sum()) if not keep.all() else 0,
            "bright_mean_linear": [round(float(v), 6) for v in mean],
            "cloud_mean_linear": [round(float(v), 6) for v in whole]}
    if behind is not None:
        info["bright_sky_linear"] = [round(float(v), 6) for v in behind[keep][top].mean(axis=0)]
    return mean / mean.max(), info


def _eroded(mask: np.ndarray, r: int) -> np.ndarray:
    """(H, W) bool ``mask`` less its pixels within ``r`` px of the outside (a disc)."""
    if r <= 0:
        return mask
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(mask.astype(np.uint8), disc, borderValue=1).astype(bool)


def cloud_histogram(linear: np.ndarray, mask: np.ndarray, n_levels: int = 64) -> np.ndarray:
    """h_usr: per-channel histogram of the cloud pixels in display space, normalised.

    linear (H, W, 3) linear RGB; mask (H, W) bool cloud pixels; levels follow
    colour.display_levels (linear → sRGB, clamped, floor(v·n_L)), the same quantisation
    the synthetic side uses (colour.histograms). Returns (3, n_levels) float64, each row
    summing to 1 (zeros when there is no cloud pixel).
    """
    if n_levels < 2:
        raise CloudInverseError(f"n_levels must be at least 2, got {n_levels}")
    px = np.asarray(linear, dtype=np.float32)[np.asarray(mask, dtype=bool)]
    if px.shape[0] == 0:
        return np.zeros((3, n_levels), dtype=np.float64)
    return rgb_histograms(px, n_levels)


def _scalars(info: dict) -> dict:
    """The JSON-ready part of a classifier's info: no arrays (masks, soft map, sky model)."""
    out = {}
    for k, v in info.items():
        if isinstance(v, np.ndarray):
            continue
        if isinstance(v, dict):
            v = _scalars(v)
        elif isinstance(v, (np.floating, float)):
            v = round(float(v), 4)
        elif isinstance(v, np.integer):
            v = int(v)
        elif isinstance(v, np.bool_):
            v = bool(v)
        out[k] = v
    return out


def classify_region(lin: np.ndarray, region: np.ndarray, method: str, automatic: bool,
                    valid: np.ndarray | None = None):
    """The cloud mask of a sky region by ``method`` (MASK_METHODS), with the overcast rule.

    lin (H, W, 3) linear working image; region (H, W) bool the sky region; automatic:
    the region is the automatic one (no crop, horizon or region mask): only then does
    "sky_model" give it back the cut-off shadowed cloud sides (``refine_region``) and
    cloud bases (``grow_region``); valid (H, W) bool or None.
    Returns (cloud, sky, clear, region_used, overcast, info): cloud | sky == region_used
    (clear ⊆ sky the confident clear sky, the Laplace fill's anchor before erosion);
    info JSON-ready with "method", "source", "confidence" (sky_model: mean margin from
    the decision boundary, 0..1; chroma: None, the classifier has none).
    """
    if method == "chroma":
        cloud, sky, clear, cinfo = classify(lin, region)
        overcast = bool(sky.sum() < OVERCAST_SKY_FRACTION * region.sum())
        info = {"method": "chroma", "source": "chroma classifier (paper §4.1)", "confidence": None,
                "overcast": overcast, **cinfo}
        return cloud, sky, clear, region, overcast, info
    if method != "sky_model":
        raise CloudInverseError(f"unknown cloud mask method '{method}' (choose from {', '.join(MASK_METHODS)})")
    rinfo = None
    if automatic:
        region, rinfo = refine_region(lin, region)
        if valid is not None:
            region = region & valid
    cloud, sinfo = classify_sky_model(lin, region, grow_region=automatic)
    used = sinfo.get("region", region)
    if valid is not None:
        used = used & valid
        cloud = cloud & valid
    overcast = bool(sinfo.get("overcast"))
    clear = sinfo.get("clear_sky")
    clear = np.zeros_like(cloud) if clear is None else (clear & used & ~cloud)
    info = {"method": "sky_model", "source": "sky model (deviation from a smooth clear sky)",
            **_scalars(sinfo)}
    if rinfo is not None:
        info["region_refined"] = rinfo
    return cloud, used & ~cloud, clear, used, overcast, info


def analyze_photo(photo, region: RegionSpec | None = None, n_levels: int = 64,
                  cloud_mask: np.ndarray | None = None, max_side: int = WORK_MAX_SIDE,
                  fill_tol: float = 1e-3, fill_max_side: int = 512, method: str | None = None,
                  allow_clear: bool = False) -> PhotoAnalysis:
    """Photograph analysis (paper §4.1).

    photo       a path, a Photo, or an (H, W[, C]) array (see photo_from_array)
    region      RegionSpec: the user's crop / horizon / region mask; None = automatic
    n_levels    histogram levels n_L
    cloud_mask  a user-corrected cloud mask (any size; > half scale = cloud), e.g. the
                analysis' own mask.png after painting: replaces the classifier (the
                region still bounds where clear sky is looked for)
    method      the classifier (MASK_METHODS; None = DEFAULT_MASK_METHOD): "sky_model"
                or "chroma" (the paper's baseline); unused with cloud_mask
    fill_tol, fill_max_side  Laplace fill: relative residual, and the largest pyramid
                level solved (finer levels are upsampled; clear-sky pixels stay exact)
    allow_clear a photo without clouds gives an analysis with ``clear`` set (c_in grey,
                an empty or near-empty histogram) instead of the error (the benchmark)
    Raises CloudInverseError for unreadable input, an unknown method and (unless
    allow_clear) a photo without clouds.
    """
    method = DEFAULT_MASK_METHOD if method is None else method
    if method not in MASK_METHODS:
        raise CloudInverseError(f"unknown cloud mask method '{method}' (choose from {', '.join(MASK_METHODS)})")
    t0 = time.perf_counter()
    timings: dict = {}
    if isinstance(photo, Photo):
        ph = photo
    elif isinstance(photo, np.ndarray):
        ph = photo_from_array(photo, max_side=max_side)
    else:
        ph = load_photo(photo, max_side=max_side)
    timings["load_s"] = time.perf_counter() - t0
    lin = ph.linear
    h, w = lin.shape[:2]
    warnings: list[str] = []
    if min(ph.full_size) < 64:
        warnings.append(f"the photo is only {ph.full_size[1]}×{ph.full_size[0]} pixels: the histogram has few samples")

    t = time.perf_counter()
    spec = region or RegionSpec()
    sr = find_sky_region(lin, ph.full_size, spec, valid=ph.valid)
    timings["sky_region_s"] = time.perf_counter() - t
    if sr.info["fraction"] < SMALL_SKY_SHARE:
        warnings.append(f"the sky region is only {sr.info['fraction']:.1%} of the photo ({sr.info['source']}): "
                        "the photo is almost all ground, so the histogram has few cloud pixels; "
                        "check the horizon or the crop")

    t = time.perf_counter()
    if cloud_mask is not None:
        cloud = mask_image(cloud_mask, (h, w)) & ph.valid
        sky = sr.region & ~cloud
        clear = sky
        region_mask = sr.region | cloud
        overcast = False
        cls_info = {"method": "user", "source": "user cloud mask", "confidence": None}
    else:
        automatic = sr.info.get("source") == "automatic" and spec.crop is None
        cloud, sky, clear, region_mask, overcast, cls_info = classify_region(lin, sr.region, method, automatic,
                                                                             ph.valid)
    timings["classify_s"] = time.perf_counter() - t

    n_region = int(region_mask.sum())
    if overcast:
        cloud = region_mask.copy()
        sky = np.zeros_like(cloud)
        warnings.append(f"overcast: less than {OVERCAST_SKY_FRACTION:.0%} of the sky region is clear sky, so the "
                        "whole region is taken as cloud, c_in is grey (1, 1, 1) and the sky behind the clouds "
                        "is a uniform fallback (the median colour of the sky region)")
    n_cloud = int(cloud.sum())
    is_clear = (not overcast) and n_cloud < max(4, MIN_CLOUD_SHARE * n_region)
    if is_clear and not allow_clear:
        raise CloudInverseError(
            f"no clouds found in the photo's sky region ({n_cloud} cloud pixels of {n_region}): a clear sky "
            "cannot be analyzed; pick a photo with clouds, or paint a cloud mask")
    if is_clear:
        warnings.append(f"clear sky: no clouds found in the sky region ({n_cloud} cloud pixels of {n_region})")

    t = time.perf_counter()
    if overcast or not clear.any():
        if not overcast:
            warnings.append("no clear sky is left outside the cloud mask: the sky behind the clouds is a "
                            "uniform fallback (the median colour of the sky region)")
        anchor = np.zeros_like(sky)
        fallback = np.median(lin[region_mask], axis=0).astype(np.float32)
        sky_lin = np.broadcast_to(fallback, lin.shape).copy()
        fill_info = {"method": "uniform fallback (no clear sky)", "colour_linear": [round(float(v), 6) for v in fallback]}
    else:
        anchor = _reliable_sky(clear)
        sky_lin, finfo = laplace_fill(lin, ~anchor, tol=fill_tol, max_side=fill_max_side)
        fill_info = {"method": "Laplace fill, Jacobi-PCG coarse to fine", "boundary_pixels": int(anchor.sum()),
                     **finfo}
    timings["sky_fill_s"] = time.perf_counter() - t

    t = time.perf_counter()
    if overcast:
        c_in, c_info = np.ones(3), {"note": "overcast: grey by construction (paper §4.1)"}
    elif is_clear or n_cloud == 0:
        c_in, c_info = np.ones(3), {"note": "clear sky: no cloud to measure; grey"}
    else:
        c_in, c_info = estimate_c_in(lin, cloud, sky_lin)
    hist = cloud_histogram(lin, cloud, n_levels)
    timings["c_in_histogram_s"] = time.perf_counter() - t

    cloud_fraction = float(cloud.mean())
    if ph.info.get("transparent_fraction", 0.0) > 0:
        warnings.append(f"{ph.info['transparent_fraction']:.0%} of the photo is transparent and was ignored")
    nf = ph.info.get("non_finite")
    if nf:
        warnings.append(f"the photo has {nf['posinf']} +inf pixel(s), taken as its brightest value "
                        f"({nf['posinf_as']:.3g}), and {nf['no_value']} NaN / −inf pixel(s), left out")
    if not overcast and cloud_fraction > 0.95:
        warnings.append("almost the whole photo is marked cloud: check the mask")
    timings["total_s"] = time.perf_counter() - t0
    return PhotoAnalysis(mask=cloud, sky_mask=sky, anchor=anchor, region=region_mask, sky_linear=sky_lin.astype(np.float32),
                         c_in=np.asarray(c_in, np.float64), cloud_fraction=cloud_fraction, histogram=hist,
                         n_levels=int(n_levels), overcast=bool(overcast), photo=ph, region_info=sr.info,
                         classify_info=cls_info, c_in_info=c_info, fill_info=fill_info, warnings=warnings,
                         timings=timings, clear=bool(is_clear))
