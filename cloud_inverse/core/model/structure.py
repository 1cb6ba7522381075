"""Structure descriptors: what a histogram ignores about how a cloud looks (issue #17).

Eq. 2 compares colour histograms only, so a soft, hazy blob can match a photograph of a
crisp cumulus as well as a crisp cloud does. These descriptors look at where the pixels
are, computed the same way on the photograph's cloud pixels (its analysis mask) and on
the model's image (its visible pixels, model.visible):

  contrast  quantiles (CONTRAST_LEVELS) of the local contrast |v(p) − v(p+d)| / mean of
            the two (floored at CONTRAST_FLOOR), over pixel pairs d apart along x and y,
            both in the cloud: how crisp the cloud's inner detail is
  profile   mean brightness in bands of distance to the silhouette (PROFILE_EDGES, in
            units of the cloud's size s), ÷ the cloud's mean brightness: a crisp edge is
            flat, a soft fade rises from the edge inwards
  spread    (q90 − q10) / mean of the brightness: lit against shadowed parts

v is the display luma (Rec.709 weights on sRGB display values, the objective's space).
Size and resolution drop out: s is the mean distance of a cloud pixel to the silhouette
(px; a disc of radius R has s = R/3, and a field of small clouds the size of one of
them), the pair offset is d = max(1, round(STEP·s)) px and the profile's distances are
÷ s. Every descriptor is a ratio of brightnesses, so an overall gain drops out too.

Before the descriptors the brightness is smoothed over a box of SMOOTH·s (normalised over
the cloud's pixels, so the sky stays out): the model's images carry pixel-scale
Monte-Carlo grain from the precompute that photographs have not, and grain reads as local
contrast. The search's model side smooths its precomputed terms instead (the radiance is
linear in them: :func:`smoothed_terms`), once, when it is built.

The photograph's and a reported candidate's descriptors use (nearly) all their cloud
pixels (FULL_SAMPLES); the search's model side (:class:`ModelStructure`) a fixed sample
of the precompute's pixels, so a candidate costs one composed image at ~3·MAX_SAMPLES
pixels and one κ (the objective's costs P pixels × every κ of its linear search).
Figures and what was tried: docs/design-notes.md §7 and scripts/structure_check.py.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..colour import linear_to_srgb
from ..terms import Precomputed
from . import compose as model
from .objective import TermTable
from .visible import VISIBLE_DEPTH, visible

#: quantile levels of the local-contrast distribution
CONTRAST_LEVELS = np.linspace(0.1, 0.9, 9)
#: display brightness under which the contrast's denominator is held (dark pixels'
#: ratios would explode on noise)
CONTRAST_FLOOR = 0.05
#: pair offset as a share of the cloud's size s (px)
STEP = 0.25
#: band edges of the silhouette profile, in units of s (the last band is open)
PROFILE_EDGES = (0.0, 0.35, 0.75, 1.5, 3.0)
#: pixels sampled for one descriptor set of the search's model side (each with its x and
#: y neighbour); the photograph and a reported candidate use FULL_SAMPLES
MAX_SAMPLES = 512
#: pixels of the photograph's and a reported candidate's descriptors: (nearly) all of the
#: cloud's (sampling noise in D was 0.002–0.004 at 2048, as large as what the term moves)
FULL_SAMPLES = 1 << 18
#: half-width of the box that smooths the brightness before the descriptors, as a share of
#: the cloud's size s (px): the model's images carry pixel-scale Monte-Carlo grain from
#: the precompute that a photograph has not, and it raised the model's local contrast;
#: in units of s, the same smoothing at any resolution (0: none)
SMOOTH = 0.04
#: visibility nodes of the search's model side: σ values at these quantiles of the
#: σ at which each pixel turns visible (VISIBLE_DEPTH / depth), beside pre.sigma
VIS_NODES = np.linspace(0.0, 1.0, 33)
#: descriptor layout: (name, slice) into the (D,) vector
GROUPS = (("contrast", slice(0, CONTRAST_LEVELS.size)),
          ("profile", slice(CONTRAST_LEVELS.size, CONTRAST_LEVELS.size + len(PROFILE_EDGES))),
          ("spread", slice(CONTRAST_LEVELS.size + len(PROFILE_EDGES), CONTRAST_LEVELS.size + len(PROFILE_EDGES) + 1)))
N_DESC = GROUPS[-1][1].stop
#: Rec.709 luma weights, applied to display values
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def silhouette_distance(mask: np.ndarray) -> tuple[np.ndarray, float]:
    """mask (H, W) bool → (dist (H, W) float32: px from each cloud pixel to the nearest
    non-cloud pixel (0 outside; the frame's border counts as outside), s: its mean over
    the cloud (px), the cloud's size; 0 for an empty mask)."""
    import cv2
    m = np.pad(np.asarray(mask, np.uint8), 1)
    d = cv2.distanceTransform(m, cv2.DIST_L2, 5)[1:-1, 1:-1]
    inside = np.asarray(mask, bool)
    return d, float(d[inside].mean()) if inside.any() else 0.0


def step_px(s: float) -> int:
    """The contrast pairs' offset (px) for a cloud of size s (px)."""
    return max(1, int(round(STEP * s)))


def smooth_px(s: float) -> int:
    """Half-width (px) of the smoothing box for a cloud of size s (px); 0: none."""
    return max(0, int(round(SMOOTH * s)))


def smooth_in_mask(img: np.ndarray, mask: np.ndarray, k: int) -> np.ndarray:
    """img (H, W[, C]) averaged over the (2k+1)² box around each pixel, counting only the
    mask's pixels (a normalised box filter: the sky beside the silhouette stays out);
    unchanged for k = 0 and outside the mask."""
    if k <= 0:
        return img
    import cv2
    m = np.asarray(mask, np.float32)
    x = np.asarray(img, np.float32)
    mm = m if x.ndim == 2 else m[..., None]
    box = (2 * k + 1, 2 * k + 1)
    num = cv2.boxFilter(x * mm, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(m, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = den if x.ndim == 2 else den[..., None]
    return np.where(mm > 0, num / np.maximum(den, 1e-6), x).astype(np.float32)


@dataclasses.dataclass
class Samples:
    """A sample of a mask's cloud pixels: centre (M,), x and y neighbour (M,) flat pixel
    indices into the (H, W) frame (−1 where outside the frame or the mask), r (M,) the
    centre's silhouette distance ÷ s."""
    centre: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    r: np.ndarray


def sample(mask: np.ndarray, max_samples: int = MAX_SAMPLES, seed: int = 0, d: int | None = None,
           dist=None) -> Samples:
    """A seeded sample of about ``max_samples`` cloud pixels of mask (H, W) bool with their
    neighbours d px right and down (default d: step_px of the mask's size) and their
    normalised silhouette distance (from ``dist`` = silhouette_distance(mask) if given)."""
    mask = np.asarray(mask, bool)
    H, W = mask.shape
    dist, s = silhouette_distance(mask) if dist is None else dist
    d = step_px(s) if d is None else int(d)
    flat = np.flatnonzero(mask)
    y, x = np.divmod(flat, W)
    if flat.size > max_samples:
        # a regular lattice of pitch q at a seeded offset: a mean over a lattice of a smooth
        # picture varies far less from offset to offset than one over random pixels
        q = int(np.ceil(np.sqrt(flat.size / max(int(max_samples), 1))))
        oy, ox = np.random.default_rng(seed).integers(0, q, 2)
        keep = ((y - oy) % q == 0) & ((x - ox) % q == 0)
        flat, y, x = flat[keep], y[keep], x[keep]
    m = mask.ravel()

    def nb(yy, xx):
        ok = (yy < H) & (xx < W)
        i = np.where(ok, yy * W + xx, 0)
        return np.where(ok & m[i], i, -1)
    return Samples(flat, nb(y, x + d), nb(y + d, x), dist.ravel()[flat] / max(s, 1e-6))


def luma(display_rgb: np.ndarray) -> np.ndarray:
    """(..., 3) display values → (...) luma (float32)."""
    return np.asarray(display_rgb, np.float32) @ LUMA


def describe(v0, vx, vy, r, ok0, okx, oky) -> np.ndarray:
    """Descriptors of N images from their sampled brightness: v0, vx, vy (N, M) display luma
    at the centres and their x / y neighbours, r (N, M) or (M,) normalised silhouette
    distance, ok0 / okx / oky (N, M) bool: centre in the cloud, and pair in the cloud.
    Returns (N, N_DESC) float64; NaN where a group has no pixel (an empty band, no pair)."""
    v0, vx, vy = (np.asarray(a, np.float64) for a in (v0, vx, vy))
    N, M = v0.shape
    okx, oky = okx & ok0, oky & ok0
    out = np.full((N, N_DESC), np.nan)
    # local contrast over both pair directions, as sorted rows (invalid = +inf at the end)
    c = np.concatenate([np.abs(v0 - vx) / np.maximum(0.5 * (v0 + vx), CONTRAST_FLOOR),
                        np.abs(v0 - vy) / np.maximum(0.5 * (v0 + vy), CONTRAST_FLOOR)], 1)
    okc = np.concatenate([okx, oky], 1)
    out[:, GROUPS[0][1]] = _quantiles(np.where(okc, c, np.inf), okc.sum(1), CONTRAST_LEVELS)
    n0 = ok0.sum(1)
    mean = np.where(n0 > 0, np.where(ok0, v0, 0).sum(1) / np.maximum(n0, 1), np.nan)
    mean = np.maximum(mean, 1e-6)
    r = np.broadcast_to(r, v0.shape)
    edges = list(PROFILE_EDGES) + [np.inf]
    for b in range(len(PROFILE_EDGES)):
        inb = ok0 & (r >= edges[b]) & (r < edges[b + 1])
        nb = inb.sum(1)
        out[:, GROUPS[1][1].start + b] = np.where(
            nb > 0, np.where(inb, v0, 0).sum(1) / np.maximum(nb, 1) / mean, np.nan)
    q = _quantiles(np.where(ok0, v0, np.inf), n0, np.array([0.1, 0.9]))
    out[:, GROUPS[2][1].start] = (q[:, 1] - q[:, 0]) / mean
    return out


def _quantiles(x: np.ndarray, n: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Row quantiles (linear between order statistics, so they move smoothly with the
    image) of x (N, M) whose first n (N,) sorted values count (the rest +inf) → (N, L);
    NaN for a row with none."""
    xs = np.sort(x, 1)
    pos = levels[None, :] * np.maximum(n[:, None] - 1, 0)
    i = np.clip(np.floor(pos).astype(np.intp), 0, x.shape[1] - 1)
    j = np.clip(np.minimum(i + 1, n[:, None] - 1), 0, x.shape[1] - 1)
    f = pos - i
    lo, hi = np.take_along_axis(xs, i, 1), np.take_along_axis(xs, j, 1)
    with np.errstate(invalid="ignore"):             # rows with none: inf − inf, masked below
        q = lo + f * (np.where(np.isfinite(hi), hi, lo) - lo)
    return np.where(n[:, None] > 0, q, np.nan)


def image_descriptors(display_rgb: np.ndarray, mask: np.ndarray, max_samples: int = MAX_SAMPLES,
                      seed: int = 0) -> np.ndarray:
    """Descriptors (N_DESC,) of one image: display_rgb (H, W, 3) in [0, 1] (sRGB display
    values), mask (H, W) bool its cloud pixels. The photograph's and a candidate's full
    image go through this same function (after :func:`smoothed_display`)."""
    v = luma(display_rgb).ravel()
    smp = sample(mask, max_samples, seed)
    ok0 = np.ones((1, smp.centre.size), bool)
    return describe(v[smp.centre][None], v[np.maximum(smp.nx, 0)][None], v[np.maximum(smp.ny, 0)][None],
                    smp.r, ok0, (smp.nx >= 0)[None], (smp.ny >= 0)[None])[0]


def smoothed_display(linear: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """linear (H, W, 3) → display values (H, W, 3) after the grain smoothing
    (:func:`smooth_in_mask` over the mask at :func:`smooth_px` of its size), as the
    search's model side smooths its terms."""
    mask = np.asarray(mask, bool)
    _, s = silhouette_distance(mask)
    lin = smooth_in_mask(np.clip(np.asarray(linear, np.float32)[..., :3], 0.0, 1.0), mask, smooth_px(s))
    return linear_to_srgb(lin)


def photo_descriptors(linear: np.ndarray, mask: np.ndarray, max_samples: int = FULL_SAMPLES,
                      seed: int = 0) -> np.ndarray:
    """A photograph's descriptors (N_DESC,): linear (H, W, 3) its working-resolution linear
    RGB (PhotoAnalysis.photo.linear), mask (H, W) bool its cloud pixels (analysis.mask)."""
    return image_descriptors(smoothed_display(linear, mask), mask, max_samples, seed)


def distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Structure distance between descriptors a (..., N_DESC) and b (..., N_DESC): per
    group (contrast, profile, spread) the mean absolute difference over the entries both
    have, then the mean over the groups; 0 = alike. A group one side lacks counts 1."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    parts = []
    for _, sl in GROUPS:
        d = np.abs(a[..., sl] - b[..., sl])
        ok = np.isfinite(d)
        n = ok.sum(-1)
        parts.append(np.where(n > 0, np.where(ok, d, 0).sum(-1) / np.maximum(n, 1), 1.0))
    return np.mean(parts, axis=0)


def smoothed_terms(pre: Precomputed, cols: np.ndarray, k: int) -> Precomputed:
    """pre.at_pixels(cols) with its light terms (single, ambient, multiple, tail) averaged
    over the (2k+1)² box of cloud pixels around each: the cloud's radiance is linear in
    them, so a candidate composed from these is its image smoothed as
    :func:`smooth_in_mask` smooths the photograph (the geometry, depth, t_c and cos θ stay
    the pixel's own); pre.at_pixels(cols) itself for k = 0."""
    sub = pre.at_pixels(cols)
    if k <= 0:
        return sub
    H, W = pre.height, pre.width
    col = np.full(H * W, -1, np.intp)
    col[pre.pixels] = np.arange(pre.n_pixels)
    y, x = np.divmod(pre.pixels[cols].astype(np.intp), W)
    names = [n for n in ("single", "ambient", "multiple", "tail") if getattr(pre, n) is not None]
    flat = {n: getattr(pre, n).reshape(-1, pre.n_pixels) for n in names}
    own = np.asarray(cols, np.intp)
    acc = {n: flat[n][:, own].astype(np.float32) for n in names}
    count = np.ones(cols.size, np.float32)
    missing = np.zeros(cols.size, np.float32)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            if dy == 0 and dx == 0:
                continue
            yy, xx = y + dy, x + dx
            ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
            j = col[np.where(ok, yy * W + xx, 0)]
            ok &= j >= 0
            # a neighbour outside the cloud adds the pixel's own terms, taken off below
            j = np.where(ok, j, own)
            for n in names:
                acc[n] += flat[n][:, j]
            count += ok
            missing += ~ok
    for n in names:
        acc[n] -= flat[n][:, own].astype(np.float32) * missing
        acc[n] = (acc[n] / count).reshape(getattr(pre, n).shape[:-1] + (cols.size,))
    return dataclasses.replace(sub, **acc)


class ModelStructure:
    """The model side for the search: ``(p5 (N, 5), kappa (N, 3)) -> (N, N_DESC)``
    descriptors of N parameter sets' images (:meth:`describe`), or their distance (N,) to
    ``target`` (N_DESC,) when called.

    The candidate's visible pixels (model.visible) are its cloud; their silhouette
    distance is precomputed at visibility nodes (pre.sigma and the VIS_NODES quantiles of
    the σ at which the pixels turn visible, so that one node differs from the next by a
    few per cent of the pixels) and a candidate takes the node's at or below its σ_t.
    The pixel sample is fixed (a seeded lattice of about ``max_samples`` centres of the
    precompute's pixels with one pair offset per distinct step_px of the nodes), its
    terms smoothed as the photograph's brightness is (:func:`smoothed_terms`, the box of
    the cloud's size at the top node), so one candidate composes ~3·max_samples pixels
    at its own κ. sky_px (P, 3): L_sky at pre.pixels; c_in (3,), or with ``light``
    (p5 (N, 5) → (N, 3), model.light_colour) each set's own."""

    def __init__(self, pre: Precomputed, sky_px: np.ndarray, c_in, target=None,
                 max_samples: int = MAX_SAMPLES, seed: int = 0, light=None):
        self.pre, self.target = pre, None if target is None else np.asarray(target, np.float64)
        self.c_in = np.asarray(c_in, np.float64).reshape(3)
        self.light = light
        H, W = pre.height, pre.width
        col = np.full(H * W, -1, np.intp)          # frame pixel → index into pre.pixels
        col[pre.pixels] = np.arange(pre.n_pixels)
        geo = pre.mask()
        depth = pre.depth.astype(np.float32)
        top = float(np.max(pre.sigma))
        turn = VISIBLE_DEPTH / depth[depth > 0]
        turn = np.quantile(turn[turn <= top], VIS_NODES) if np.any(turn <= top) else np.zeros(0)
        self.sigma = np.unique(np.concatenate([np.asarray(pre.sigma, np.float64), turn]))
        self.dists, steps = [], []
        for s_node in self.sigma:
            vis = np.zeros(H * W, bool)
            vis[pre.pixels] = np.float32(s_node) * depth >= VISIBLE_DEPTH
            d, s = silhouette_distance(vis.reshape(H, W))
            self.dists.append((d.ravel(), s))
            steps.append(step_px(s) if s > 0 else 1)
        self.node_step = np.asarray(steps)
        self.smooth = smooth_px(max(s for _, s in self.dists))
        self.plans = {}
        no_dist = (np.zeros(geo.shape, np.float32), 1.0)     # r comes per node, below
        # the centres depend on the mask, max_samples and seed only: the same at every offset
        base = sample(geo, max_samples, seed, d=1, dist=no_dist).centre
        samples, wanted = {}, []
        for d in sorted(set(steps)):
            smp = sample(geo, max_samples, seed, d=d, dist=no_dist)
            samples[d] = smp
            wanted.append(np.concatenate([col[smp.centre], col[np.maximum(smp.nx, 0)], col[np.maximum(smp.ny, 0)]]))
        # every pixel any plan composes, smoothed once
        union = np.unique(np.concatenate(wanted))
        terms = smoothed_terms(pre, union, self.smooth)
        sky_all = np.asarray(sky_px, np.float32)
        for (d, smp), cols in zip(samples.items(), wanted):
            # compose each pixel once: centres and neighbours overlap
            cols, where = np.unique(cols, return_inverse=True)
            sub = terms.at_pixels(np.searchsorted(union, cols))
            self.plans[d] = (smp, TermTable(sub), sky_all[cols], where.reshape(3, -1))
        # per node: the centres' normalised distance (M,)
        self.node_r = np.stack([dd[base] / max(s, 1e-6) for dd, s in self.dists])

    def node(self, sigma_t: np.ndarray) -> np.ndarray:
        """(N,) index of the σ node at or below each σ_t."""
        return np.clip(np.searchsorted(self.sigma, np.asarray(sigma_t, np.float64), side="right") - 1,
                       0, self.sigma.size - 1)

    def describe(self, p5: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """(N, N_DESC) descriptors of parameter rows p5 (N, 5) at their kappa (N, 3)."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        kappa = np.atleast_2d(np.asarray(kappa, np.float64))
        N = p5.shape[0]
        out = np.full((N, N_DESC), np.nan)
        nodes = self.node(p5[:, 2])
        steps = self.node_step[nodes]
        cin = (np.broadcast_to(self.c_in, (N, 3)) if self.light is None else self.light(p5)).astype(np.float32)
        for d, (smp, terms, sky, where) in self.plans.items():
            sel = np.flatnonzero(steps == d)
            if not sel.size:
                continue
            # the objective's float32 term table (same answers as compose.cloud_radiance),
            # all sets in one gather (TermTable.radiance: ~half the time of the per-set
            # loop at these few thousand pixels)
            L_c = terms.radiance(p5[sel], cin[sel], sky)                  # (n, 3M, 3)
            L_cg = model.apply_atmosphere(L_c, terms.pre.t_c, kappa[sel], sky)
            v = luma(linear_to_srgb(np.clip(L_cg, 0.0, 1.0)))          # (n, P') at the distinct pixels
            vis = visible(p5[sel, 2], terms.depth)
            v0, vx, vy = (v[:, w] for w in where)
            ok0 = vis[:, where[0]]
            okx = vis[:, where[1]] & (smp.nx >= 0)[None]
            oky = vis[:, where[2]] & (smp.ny >= 0)[None]
            out[sel] = describe(v0, vx, vy, self.node_r[nodes[sel]], ok0, okx, oky)
        return out

    def __call__(self, p5: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        if self.target is None:
            raise ValueError("ModelStructure has no target descriptors to compare with")
        return distance(self.describe(p5, kappa), self.target[None])


def candidate_distance(pre: Precomputed, image: np.ndarray, sigma_t: float, target: np.ndarray,
                       max_samples: int = FULL_SAMPLES, seed: int = 0) -> float:
    """The structure distance of one candidate's full model image (H, W, 3) linear to
    ``target`` (N_DESC,): :func:`image_descriptors` over its visible pixels (what a
    cloud mask would see, as the photograph's mask does), on as many samples as the
    photograph's (all of them up to FULL_SAMPLES; the search's MAX_SAMPLES differ from it
    by a few 0.001)."""
    vis = np.zeros(pre.height * pre.width, bool)
    vis[pre.pixels] = np.float32(sigma_t) * pre.depth.astype(np.float32) >= VISIBLE_DEPTH
    vis = vis.reshape(pre.height, pre.width)
    if not vis.any():
        return 1.0
    desc = image_descriptors(smoothed_display(image, vis), vis, max_samples, seed)
    return float(distance(desc, target))
