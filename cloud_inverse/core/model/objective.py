"""The objective O of eq. 2 and the alternatives the paper tried (§3, §5.1).

Display space (colour.py): linear radiance → sRGB transfer (Blender "Standard" view
transform, exposure 0) → clamp to [0, 1] → level = floor(v·n_L). Histograms are
per channel over cloud pixels, normalised by the pixel count.

Histogram metrics, each a per-channel distance (0 = identical) averaged over R, G, B:
  l1             eq. 2: Σ_n |h_cg − h_usr|                         in [0, 2]
  correlation    1 − OpenCV HISTCMP_CORREL                          in [0, 2]
  chi2           OpenCV HISTCMP_CHISQR, Σ (h_cg − h_usr)² / h_cg     (h_cg the synthetic one)
  intersection   1 − OpenCV HISTCMP_INTERSECT (Σ min)               in [0, 1]
  bhattacharyya  OpenCV HISTCMP_BHATTACHARYYA                       in [0, 1]
  emd            1-D earth mover's distance in display units (cv2.EMD with L1 ground
                 distance ÷ n_L): Σ_n |CDF_cg − CDF_usr| / n_L       in [0, 1]
and the pixel metric for aligned (synthetic) sources:
  pixel          mean over cloud pixels of the squared display-value difference.

All of these separate by channel, so the κ_a search runs on R, G and B independently:
:class:`KappaObjective` evaluates N individuals × K κ values × 3 channels at once and
returns, per individual, the best κ for each channel and the resulting O.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext

import numpy as np

from . import compose as model
from ..colour import display_levels, histograms, linear_to_srgb, rgb_histograms  # noqa: F401 (the histograms of eq. 2, re-exported)
from ..errors import CloudInverseError
from ..terms import Precomputed
from .visible import VISIBLE_DEPTH, visible

METRICS = ("l1", "correlation", "chi2", "intersection", "bhattacharyya", "emd", "pixel")
HIST_METRICS = METRICS[:-1]

#: linear → level look-up resolution: exact except for values within 2^-16 of a
#: level boundary (an sRGB display difference below 2e-4)
LUT_BITS = 16


def display_lut() -> np.ndarray:
    """(2^LUT_BITS + 1,) float32: display value (sRGB in [0, 1]) of linear value
    i / 2^LUT_BITS (cell centre), the look-up behind level_lut without the quantising."""
    m = 1 << LUT_BITS
    return linear_to_srgb((np.arange(m + 1) + 0.5) / m).astype(np.float32)


def level_lut(n_levels: int) -> np.ndarray:
    """(2^LUT_BITS + 1,) intp: display level of linear value i / 2^LUT_BITS (cell centre)."""
    m = 1 << LUT_BITS
    x = (np.arange(m + 1, dtype=np.float64) + 0.5) / m
    return display_levels(np.minimum(x, 1.0), n_levels).astype(np.intp)


class StageClock:
    """Wall time per named stage, accumulated over calls (``bench --profile``):
    ``with clock("kernel"): …``; ``seconds`` {stage: s} and ``calls`` {stage: n}.
    ``stage(clock, name)`` is a no-op context when clock is None (the normal run)."""

    def __init__(self):
        self.seconds, self.calls = {}, {}

    @contextmanager
    def __call__(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t
            self.calls[name] = self.calls.get(name, 0) + 1


def stage(clock: StageClock | None, name: str):
    """clock(name), or a context that does nothing when clock is None."""
    return nullcontext() if clock is None else clock(name)


# -- per-channel distances between normalised histograms --------------------------
def hist_distance(h: np.ndarray, target: np.ndarray, metric: str = "l1") -> np.ndarray:
    """Distance per histogram row: h (..., n_L) against target broadcastable → (...)."""
    h = np.asarray(h, np.float64)
    t = np.broadcast_to(np.asarray(target, np.float64), h.shape)
    if metric == "l1":
        return np.abs(h - t).sum(-1)
    if metric == "correlation":
        hc = h - h.mean(-1, keepdims=True)
        tc = t - t.mean(-1, keepdims=True)
        den = np.sqrt((hc * hc).sum(-1) * (tc * tc).sum(-1))
        corr = np.where(den > 0, (hc * tc).sum(-1) / np.where(den > 0, den, 1), 1.0)
        return 1.0 - corr
    if metric == "chi2":
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(h > 0, (h - t) ** 2 / np.where(h > 0, h, 1), 0.0)
        return q.sum(-1)
    if metric == "intersection":
        return 1.0 - np.minimum(h, t).sum(-1)
    if metric == "bhattacharyya":
        n = h.shape[-1]
        norm = np.sqrt(h.mean(-1) * t.mean(-1)) * n
        bc = np.sqrt(h * t).sum(-1) / np.where(norm > 0, norm, 1)
        return np.sqrt(np.maximum(1.0 - bc, 0.0))
    if metric == "emd":
        return np.abs(np.cumsum(h - t, axis=-1)).sum(-1) / h.shape[-1]
    raise CloudInverseError(f"unknown histogram metric '{metric}' (choose from {', '.join(HIST_METRICS)})")


def objective(h_cg: np.ndarray, h_usr: np.ndarray, metric: str = "l1") -> float:
    """O for one image: (3, n_L) histograms → mean over channels of the distance."""
    return float(hist_distance(h_cg, h_usr, metric).mean())


def opencv_distance(h: np.ndarray, target: np.ndarray, metric: str) -> float:
    """The same per-channel distance through OpenCV (reference for the tests; 1-D, slow)."""
    import cv2
    a, b = np.asarray(h, np.float32).ravel(), np.asarray(target, np.float32).ravel()
    if metric == "emd":
        pos = np.arange(a.size, dtype=np.float32)[:, None]
        sa = np.hstack([a[:, None], pos]).astype(np.float32)
        sb = np.hstack([b[:, None], pos]).astype(np.float32)
        return float(cv2.EMD(sa, sb, cv2.DIST_L1)[0]) / a.size
    code = {"correlation": cv2.HISTCMP_CORREL, "chi2": cv2.HISTCMP_CHISQR,
            "intersection": cv2.HISTCMP_INTERSECT, "bhattacharyya": cv2.HISTCMP_BHATTACHARYYA,
            "l1": None}[metric]
    if code is None:
        return float(np.abs(a - b).sum())
    # OpenCV's CHISQR divides by its FIRST argument: pass the synthetic one first
    v = float(cv2.compareHist(a, b, code))
    return 1.0 - v if metric in ("correlation", "intersection") else v


# -- model.cloud_terms, restructured for the search's hot loop -------------------
class TermTable:
    """model.cloud_terms for N individuals, in float32, from one flat table.

    Every multiple-scattering order and tail node is a (g, σ) table of images; for
    one individual the model is a weighted sum of at most 16 corners × (K + 2) of
    them (cubic in g and in σ over 4 nodes each (model.cubic_stencil), β^k per order,
    two tail nodes weighted by model.tail_weights). Stacking them as rows of one (J, P) float32
    table (converted from float16 once) makes that 16(K + 2) row gathers with
    per-individual weights instead of per-order fancy indexing and float16
    conversions. Same answers as model.cloud_terms to float32 rounding (tested).
    """

    MEAN_PIXELS = 4096

    def __init__(self, pre: Precomputed):
        self.pre = pre
        K = pre.orders.size
        B = 0 if (pre.tail is None or K == 0) else pre.tail.shape[0]
        self.G, self.S, self.K, self.B = pre.g.size, pre.sigma.size, K, B
        parts = [pre.multiple.reshape(K * self.G * self.S, -1)] if K else []
        if B:
            parts.append(pre.tail.reshape(B * self.G * self.S, -1))
        self._parts = parts
        self.table = (np.concatenate([np.asarray(x, np.float32) for x in parts])
                      if parts else np.zeros((0, pre.n_pixels), np.float32))
        #: every part is float16, so ``table`` converts to float16 and back exactly
        #: (the OpenCL kernel then reads half the bytes: table_half_bits)
        self.half_exact = bool(parts) and all(x.dtype == np.float16 for x in parts)
        self.single = np.asarray(pre.single, np.float32)
        self.ambient = np.asarray(pre.ambient, np.float32)
        self.cos = pre.cos_theta.astype(np.float64)
        self._cos32 = pre.cos_theta.astype(np.float32)
        self.depth = pre.depth.astype(np.float32)
        self._row_mean = self.table.mean(1, dtype=np.float64) if self.table.size else np.zeros(0)
        self._amb_mean = self.ambient.mean(1, dtype=np.float64)
        # single_mean's pixel subsample: a fixed stride, at most MEAN_PIXELS pixels
        stride = -(-pre.n_pixels // self.MEAN_PIXELS)
        self._single_sub = np.ascontiguousarray(self.single[:, ::stride])
        self._cos_sub = np.ascontiguousarray(self.cos[::stride].astype(np.float32))

    def table_half_bits(self) -> np.ndarray:
        """(J, P) uint16: ``table`` as float16 bit patterns (only when ``half_exact``)."""
        if not self.half_exact:
            raise ValueError("the term table is not float16-exact")
        return np.concatenate(self._parts).view(np.uint16)

    def mean_terms(self, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel means of the two linear parts of the cloud's radiance: (A (N,), B (N,))
        such that mean_p(sun + amb) = L_in·A + L_amb·B (per unit c_in; L_in and L_amb of
        p5 are ignored). L_in·A and L_amb·B are what a histogram pins down hardest (the
        cloud's brightness), so the polish searches in them (search.memetic)."""
        p5 = np.array(np.atleast_2d(p5), np.float64)
        st = model.sigma_stencil(self.pre.sigma, p5[:, 2])     # shared by the three means
        return (p5[:, 3] * self.single_mean(p5, st) + self.multiple_mean(p5, st),
                self.ambient_mean(p5, st))

    def single_mean(self, p5: np.ndarray, stencil=None) -> np.ndarray:
        """(N,) pixel mean of single scattering per unit L_in·β: mean_p single·phase(g)
        (over every ⌈P / MEAN_PIXELS⌉-th pixel); stencil: model.sigma_stencil of p5's σ,
        when at hand."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        si, sw = stencil or model.sigma_stencil(self.pre.sigma, p5[:, 2])
        # this runs once per generation of the memetic search, next to the histogram
        # kernel, so it has to be cheap: a fixed pixel subsample (exact up to
        # MEAN_PIXELS pixels), hg_phase in float32 with d·√d for d^1.5
        phase = _hg32(p5[:, 1], self._cos_sub)
        a = np.einsum("nap,np->na", self._single_sub[si], phase, dtype=np.float64)
        return (sw * a).sum(1) / max(self._cos_sub.size, 1)

    def multiple_mean(self, p5: np.ndarray, stencil=None) -> np.ndarray:
        """(N,) pixel mean of the multiple orders and tail per unit L_in (β^k included)."""
        p5 = np.array(np.atleast_2d(p5), np.float64)
        if not self.K:
            return np.zeros(p5.shape[0])
        p5[:, 0] = 1.0
        c = self.coefficients(p5, stencil)
        return (c["wts"].astype(np.float64) * self._row_mean[c["rows"]]).sum(1)

    def ambient_mean(self, p5: np.ndarray, stencil=None) -> np.ndarray:
        """(N,) pixel mean of the ambient term per unit L_amb."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        si, sw = stencil or model.sigma_stencil(self.pre.sigma, p5[:, 2])
        return (sw * self._amb_mean[si]).sum(1)

    def coefficients(self, p5: np.ndarray, stencil=None) -> dict:
        """Per-individual look-up indices and weights (shared by NumPy and OpenCL paths):
        si, sw (N, 4) the σ stencil's rows and weights (model.sigma_stencil), rows
        (N, R) table rows and wts (N, R) their weights (L_in included), L_in·β, g, σ,
        L_amb (N,); stencil: model.sigma_stencil of p5's σ, when at hand."""
        pre = self.pre
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        L_in, g, sig, beta, L_amb = (p5[:, i] for i in range(5))
        si, sw = stencil or model.sigma_stencil(pre.sigma, sig)
        N = p5.shape[0]
        rows, wts = np.zeros((N, 0), np.intp), np.zeros((N, 0), np.float32)
        if self.K:
            # 16 corners, 4 g nodes × 4 σ nodes, corner c = 4·(g node) + σ node; slots:
            # the orders (β^k), then the two tail nodes around β; rows slot-major,
            # corners inside
            gi, gw = model.cubic_stencil(pre.g, g)
            cg = np.repeat(gi, 4, axis=1)                                                      # (N, 16)
            cs = np.tile(si, 4)
            cw = np.repeat(gw, 4, axis=1) * np.tile(sw, 4)
            slot = np.broadcast_to(np.arange(self.K), (N, self.K))
            coef = beta[:, None] ** pre.orders[None, :].astype(np.int64)
            if self.B:
                b0, wb = model.tail_weights(pre, g, sig, beta)
                slot = np.concatenate([slot, np.stack([self.K + b0, self.K + np.minimum(b0 + 1, self.B - 1)], 1)], 1)
                coef = np.concatenate([coef, np.stack([1 - wb, wb], 1)], 1)
            rows = ((slot[:, :, None] * self.G + cg[:, None, :]) * self.S + cs[:, None, :]).reshape(N, -1)
            wts = (L_in[:, None, None] * coef[:, :, None] * cw[:, None, :]).reshape(N, -1).astype(np.float32)
        return dict(si=si, sw=sw, rows=rows, wts=wts, Lb=L_in * beta, g=g, sig=sig, L_amb=L_amb)

    def lit_one(self, c: dict, i: int, out: np.ndarray | None = None,
                tmp: np.ndarray | None = None) -> np.ndarray:
        """(P,) float32 sun + amb per unit c_in of individual i of ``coefficients`` c, in
        the OpenCL kernel's order: Σ σ-weights·single · phase(g) · L_in·β + Σ σ-weights·
        ambient · L_amb, then + Σ_r wts·table[rows]. Row by row on table views (no (R, P)
        gather, no BLAS: its threads wake beside pocl's and the pool's); out, tmp: (P,)
        float32 work buffers."""
        P = self.cos.size
        lit = np.empty(P, np.float32) if out is None else out
        tmp = np.empty(P, np.float32) if tmp is None else tmp
        si, sw = c["si"][i], c["sw"][i].astype(np.float32)
        sg = np.multiply(self.single[si[0]], sw[0])
        am = np.multiply(self.ambient[si[0]], sw[0])
        for a in range(1, si.size):
            sg += np.multiply(self.single[si[a]], sw[a], out=tmp)
            am += np.multiply(self.ambient[si[a]], sw[a], out=tmp)
        # hg_phase in float32, as the kernel: (1 − g²)/4π / (d·√d), d = max(1 + g² − 2g cos θ, 1e-12)
        g = np.float32(c["g"][i])
        d = np.maximum(np.float32(1.0) + g * g - np.float32(2.0) * g * self._cos32, np.float32(1e-12))
        np.multiply(d, np.sqrt(d), out=tmp)
        np.divide((np.float32(1.0) - g * g) * np.float32(model.INV_4PI), tmp, out=tmp)
        np.multiply(sg, tmp, out=lit)
        lit *= np.float32(c["Lb"][i])
        lit += np.multiply(am, np.float32(c["L_amb"][i]), out=tmp)
        for r, w in zip(c["rows"][i], c["wts"][i]):
            lit += np.multiply(self.table[r], w, out=tmp)
        return lit

    def lit_batch(self, c: dict) -> np.ndarray:
        """(N, P) float32 sun + amb per unit c_in of every individual of ``coefficients``
        c at once (gathers of (N, R, P): for small P, the candidate looks of
        model.looks; the same values as lit_one to float32 rounding, not its order)."""
        sw = c["sw"].astype(np.float32)
        sg = np.einsum("na,nap->np", sw, self.single[c["si"]])
        am = np.einsum("na,nap->np", sw, self.ambient[c["si"]])
        phase = _hg32(c["g"], self._cos32)
        lit = sg * phase * c["Lb"].astype(np.float32)[:, None] + am * c["L_amb"].astype(np.float32)[:, None]
        if c["rows"].shape[1]:
            lit += np.einsum("nr,nrp->np", c["wts"], self.table[c["rows"]])
        return lit

    def transmittance(self, c: dict) -> np.ndarray:
        """(N, P) float32 τ_b = e^{−σ_t·depth} of the individuals of ``coefficients`` c."""
        return np.exp(-c["sig"][:, None].astype(np.float32) * self.depth[None, :])

    def radiance(self, p5: np.ndarray, c_in: np.ndarray, sky: np.ndarray) -> np.ndarray:
        """(N, P, 3) float32 L_c = c_in·(sun + amb) + τ_b·L_sky of parameter rows p5 (N, 5)
        (model.cloud_radiance in float32, all sets in one gather: lit_batch); c_in (3,)
        or (N, 3) (each row's own), sky (P, 3) float32."""
        c = self.coefficients(p5)
        c_in = np.asarray(c_in, np.float32).reshape(-1, 1, 3)
        return self.lit_batch(c)[..., None] * c_in + self.transmittance(c)[..., None] * sky

    def __call__(self, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p5 (N, 5) → (lit = sun + amb (N, P), trans (N, P)) float32."""
        c = self.coefficients(p5)
        N, P = c["sig"].size, self.cos.size
        lit, tmp = np.empty((N, P), np.float32), np.empty(P, np.float32)
        for i in range(N):
            self.lit_one(c, i, lit[i], tmp)
        return lit, self.transmittance(c)


def _hg32(g: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """Henyey–Greenstein phase (N, P) float32 of asymmetries g (N,) at cos θ (P,) float32,
    as the kernel computes it: (1 − g²)/4π / (d·√d), d = max(1 + g² − 2g cos θ, 1e-12)."""
    g = np.asarray(g).astype(np.float32)[:, None]
    d = np.maximum(np.float32(1.0) + g * g - np.float32(2.0) * g * cos[None, :], np.float32(1e-12))
    return (np.float32(1.0) - g * g) * np.float32(model.INV_4PI) / (d * np.sqrt(d))


def _normalised(h: np.ndarray) -> np.ndarray:
    """Counts (..., n_L) over the visible pixels → rows summing to 1. A candidate with no
    visible pixel (a cloud too thin to hide half the sky anywhere) gets all its mass at
    level 0, black: far from any cloud's histogram under every metric."""
    h = np.asarray(h, np.float64)
    n = h.sum(-1, keepdims=True)
    empty = n[..., 0] == 0
    if empty.any():
        h = h.copy()
        h[empty, 0], n[empty] = 1.0, 1.0
    return h / n


# -- the batched evaluator the optimisers call ----------------------------------
class KappaObjective:
    """O for N parameter sets with the κ_a linear search per channel (paper §4.2).

    pre: the precomputed terms; target: (3, n_L) normalised h_usr (histogram metrics)
    or (P, 3) linear target radiance at ``pre.pixels`` (metric 'pixel'); c_in (3,);
    sky: (P, 3) linear L_sky at the cloud pixels; kappas: (K,) κ values per BU tried
    for every channel (linear search); threads: numpy work is split over individuals;
    light: None (every individual lit by ``c_in``), a callable p5 (N, 5) → (N, 3), each
    individual's own c_in (model.light_colour.BrightPixelLight, CloudMeanLight), or one
    with several rules (light_colour.BestOfLights: ``options`` (N, R, 3)), where each
    individual is scored under every rule and keeps the best (told back by ``choose``).

    ``__call__(p5 (N, 5)) -> (O (N,), kappa (N, 3))`` and counts ``n_evals``.
    """

    def __init__(self, pre: Precomputed, target: np.ndarray, c_in, sky: np.ndarray,
                 kappas: np.ndarray, metric: str = "l1", n_levels: int | None = None,
                 threads: int = 2, backend: str = "auto", light=None):
        if metric not in METRICS:
            raise CloudInverseError(f"unknown objective '{metric}' (choose from {', '.join(METRICS)})")
        if pre.n_pixels == 0:
            raise CloudInverseError("the volume covers no pixel of the camera image: nothing to compare")
        self.pre, self.metric = pre, metric
        self.c_in = np.asarray(c_in, np.float32).reshape(3)
        self.light = light
        self.sky = np.ascontiguousarray(np.asarray(sky, np.float32).reshape(pre.n_pixels, 3).T)  # (3, P)
        self.kappas = np.atleast_1d(np.asarray(kappas, np.float64))
        target = np.asarray(target, np.float64)
        if metric == "pixel":
            if target.shape != (pre.n_pixels, 3):
                raise CloudInverseError(f"pixel objective needs a (P, 3) aligned target, got {target.shape}")
            self.target = linear_to_srgb(target).T.astype(np.float32)  # (3, P) display
            self.n_levels = n_levels or 256
        else:
            if target.ndim != 2 or target.shape[0] != 3:
                raise CloudInverseError(f"target histogram must be (3, n_L), got {target.shape}")
            self.target = target / np.maximum(target.sum(1, keepdims=True), 1e-300)
            self.n_levels = target.shape[1]
        # per-pixel atmospheric transmittance for every κ: constant over the search
        self.att = np.exp(-self.kappas[:, None] * pre.t_c.astype(np.float64)[None]).astype(np.float32)  # (K, P)
        self.lut = level_lut(self.n_levels)
        # the NumPy path's levels with each κ row's offset k·n_L added: one bincount per channel
        small = np.uint16 if self.kappas.size * self.n_levels <= 65535 else np.int64
        self._lut_small = self.lut.astype(small)
        self._lut_offs = (np.arange(self.kappas.size) * self.n_levels).astype(small)
        self.att_pk = np.ascontiguousarray(self.att.T)       # (P, K): one row per pixel
        self.disp_lut = display_lut() if metric == "pixel" else None
        self.terms = TermTable(pre)
        self.cl = None
        if backend not in ("auto", "numpy", "opencl"):
            raise CloudInverseError(f"unknown objective backend '{backend}' (auto, numpy, opencl)")
        if backend != "numpy" and metric != "pixel" and self.n_levels <= 65535:
            try:
                from .objective_cl import KappaHistCL
                self.cl = KappaHistCL(self.sky, self.att, self.lut, self.n_levels, terms=self.terms)
            except Exception as e:  # no pyopencl / no device: the NumPy path always works
                if backend == "opencl":
                    raise CloudInverseError(f"OpenCL objective unavailable: {e}") from e
        self.backend = "opencl" if self.cl is not None else "numpy"
        self.threads = max(1, int(threads))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self.n_evals = 0
        #: a StageClock to time the stages of each call (bench --profile), else None;
        #: PROFILE (class-wide) gives every new objective one
        self.clock = KappaObjective.PROFILE

    #: a StageClock that every KappaObjective made while it is set times itself into
    PROFILE: StageClock | None = None

    def mean_terms(self, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TermTable.mean_terms: pixel means of the sun-lit and ambient parts per unit
        L_in and L_amb, (N,) each; not an evaluation (no histogram, not counted)."""
        return self.terms.mean_terms(p5)

    def c_in_of(self, p5: np.ndarray) -> np.ndarray:
        """(N, 3) float32: the light's colour each parameter row p5 (N, 5) is lit by
        (``light``'s, or ``c_in`` for all)."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        if self.light is None:
            return np.broadcast_to(self.c_in, (p5.shape[0], 3))
        return np.asarray(self.light(p5), np.float32).reshape(p5.shape[0], 3)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def channel_scores(self, p5: np.ndarray, cin: np.ndarray | None = None) -> np.ndarray:
        """(N, K, 3) per-channel distance for every individual, κ value and channel;
        cin (N, 3): the colours they are lit by (default ``c_in_of``)."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        N = p5.shape[0]
        clock = self.clock
        if cin is None:
            with stage(clock, "light colour"):
                cin = self.c_in_of(p5)
        cin = np.ascontiguousarray(cin, np.float32)
        if self.cl is not None:
            self.cl.clock = clock
            if self.cl.fused:
                with stage(clock, "coefficients"):
                    co = self.terms.coefficients(p5)
                h = self.cl.counts_fused(co, cin)
            else:
                with stage(clock, "terms (host)"):
                    lit, trans = self.terms(p5)
                h = self.cl.counts(lit, trans, visible(p5[:, 2], self.terms.depth), cin)
            with stage(clock, "distances"):
                return hist_distance(_normalised(h), self.target[None, None], self.metric)
        with stage(clock, "numpy scores"):
            if self._pool is None or N < 2:
                return self._scores(p5, cin)
            parts = np.array_split(np.arange(N), self.threads)
            futs = [self._pool.submit(self._scores, p5[idx], cin[idx]) for idx in parts if idx.size]
            return np.concatenate([f.result() for f in futs], axis=0)

    def _scores(self, p5, cin):
        """(N, K, 3) channel scores on the CPU for rows p5 (N, 5) lit by cin (N, 3), one
        individual at a time: its arrays ((visible pixels, K) per channel) stay in cache,
        where (N, K, P) passes did not; no BLAS call (its threads would wake beside the
        pool's)."""
        c = self.terms.coefficients(p5)
        N, K, P = p5.shape[0], self.kappas.size, self.pre.n_pixels
        lit, tmp = np.empty(P, np.float32), np.empty(P, np.float32)
        if self.metric == "pixel":
            out = np.empty((N, K, 3))
            for i in range(N):
                out[i] = self._pixel_scores(self.terms.lit_one(c, i, lit, tmp), float(c["sig"][i]), cin[i])
            return out
        h = np.empty((N, K, 3, self.n_levels), np.int64)
        for i in range(N):
            h[i] = self._counts_one(self.terms.lit_one(c, i, lit, tmp), float(c["sig"][i]), cin[i])
        return hist_distance(_normalised(h), self.target[None, None], self.metric)

    def _display_index(self, d: np.ndarray, s: np.ndarray, att: np.ndarray) -> np.ndarray:
        """(n, K) int32 look-up index j = ⌊clamp(L_sky + (L_c − L_sky)·e^{−κ t_c}, 0, 1)·2^LUT_BITS⌋;
        d (n,) L_c − L_sky, s (n,) L_sky, att (n, K). The scale 2^LUT_BITS is a power of two,
        so applying it to d and s first (n values, not n·K) gives the same floats (values
        small enough to lose bits map to index 0 either way)."""
        m = np.float32(1 << LUT_BITS)
        buf = np.multiply((d * m)[:, None], att)
        buf += (s * m)[:, None]
        np.clip(buf, 0.0, m, out=buf)
        return buf.astype(np.int32)

    def _counts_one(self, lit: np.ndarray, sig: float, cin: np.ndarray) -> np.ndarray:
        """(K, 3, n_L) counts of one individual over its visible pixels: lit (P,) float32
        sun + amb, sig its σ_t, cin (3,) float32 its light's colour."""
        K, L = self.kappas.size, self.n_levels
        od = np.float32(sig) * self.terms.depth
        vis = np.flatnonzero(od >= VISIBLE_DEPTH)               # visible.visible, per individual
        trans = np.exp(-od[vis])
        lv, att = lit[vis], np.take(self.att_pk, vis, axis=0)  # (n,), (n, K)
        h = np.empty((K, 3, L), np.int64)
        for c in range(3):
            s = self.sky[c, vis]
            d = lv * cin[c] + (trans - 1.0) * s                # L_c − L_sky
            idx = np.take(self._lut_small, self._display_index(d, s, att))
            idx += self._lut_offs                              # (κ column k, level) → bin k·n_L + level
            h[:, c] = np.bincount(idx.ravel(), minlength=K * L).reshape(K, L)
        return h

    def _pixel_scores(self, lit: np.ndarray, sig: float, cin: np.ndarray) -> np.ndarray:
        """(K, 3) mean squared display difference over all cloud pixels (metric 'pixel')."""
        trans = np.exp(-np.float32(sig) * self.terms.depth)
        out = np.empty((self.kappas.size, 3))
        for c in range(3):
            s = self.sky[c]
            d = lit * cin[c] + (trans - 1.0) * s
            disp = np.take(self.disp_lut, self._display_index(d, s, self.att_pk))
            out[:, c] = ((disp - self.target[c][:, None]) ** 2).mean(0)
        return out

    def __call__(self, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        options = getattr(self.light, "options", None)
        if options is None:
            o, kappa = self._best_kappa(self.channel_scores(p5))
        else:
            # every individual under each light rule: R scorings of the same rows
            with stage(self.clock, "light colour"):
                opts = np.asarray(options(p5), np.float32)              # (N, R, 3)
            N, R = opts.shape[:2]
            o, kappa = self._best_kappa(self.channel_scores(np.repeat(p5, R, axis=0), opts.reshape(N * R, 3)))
            r = o.reshape(N, R).argmin(axis=1)
            self.light.choose(p5, r)
            pick = np.arange(N) * R + r
            o, kappa = o[pick], kappa[pick]
        self.n_evals += p5.shape[0]
        return o, kappa

    def _best_kappa(self, sc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(O (N,), κ_a (N, 3)) from channel scores (N, K, 3): the best κ per channel."""
        with stage(self.clock, "kappa selection"):
            best = sc.argmin(axis=1)                       # (N, 3) κ index per channel
            o = np.take_along_axis(sc, best[:, None, :], axis=1)[:, 0, :].mean(-1)
        return o, self.kappas[best]
