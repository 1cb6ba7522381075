"""The multiple-scattering filter: MS averaged over a w×w window of cloud pixels.

Multiple scattering is smooth across the image, so the precompute walks spp/w² paths
per cloud pixel and filters the MS tables over w×w cloud pixels, normalised over the
cloud mask, so there are no holes at the silhouette (window sizes:
``config.order_windows``, ``config.tail_window``). ``ms_filter='ratio'`` (the default)
filters MS relative to the ambient term ∫ρτ (``filter_ms``): a plain box filter
('box') blurs the cloud's structure into MS and so into the histogram, which the
ratio filter does not (docs/design-notes.md). The tail may instead be filtered relative
to the filtered order 2 of the same (g, σ) node (``config.tail_guide='order2'``; the
default is ∫ρτ): ∫ρτ falls off more slowly than multiple scattering towards the
silhouette, so a wide window averaged relative to it moves light onto the edge, while
order 2 falls off nearly as the tail does (docs/design-notes.md §6.6).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

#: threads that filter a stack's tables (the tail's albedo nodes) at once; each table's
#: result does not depend on it
STACK_THREADS = 4
#: channels ((g, σ) nodes) of a table filtered together (the results do not depend on it)
RATIO_BLOCK = 16

#: channels of one cv2.boxFilter call: OpenCV 5 takes at most 128 (4.x 512)
CV_CHANNELS = 128

#: MS of a pixel above this multiple of its window's mean (relative to ∫ρτ) is a firefly,
#: capped there before the window mean (0: no cap); the total is kept by the rescale
FIREFLY_CAP = 3.0


def _box_sum(img: np.ndarray, s: int) -> np.ndarray:
    """(h, w, X) float32 → the s×s window sums of each channel, zero outside."""
    try:
        import cv2
    except ImportError:                         # the NumPy path below is the fallback
        cv2 = None
    if cv2 is not None:                         # one call per ≤ CV_CHANNELS channels
        out = np.empty_like(img)
        for c in range(0, img.shape[2], CV_CHANNELS):
            part = np.ascontiguousarray(img[:, :, c:c + CV_CHANNELS])
            res = cv2.boxFilter(part, -1, (s, s), normalize=False, borderType=cv2.BORDER_CONSTANT)
            out[:, :, c:c + CV_CHANNELS] = res.reshape(part.shape)
        return out
    r = s // 2
    c = np.cumsum(np.pad(img, [(r + 1, r), (r + 1, r), (0, 0)]), axis=0, dtype=np.float64)
    c = c[s:] - c[:-s]
    c = np.cumsum(c, axis=1)
    return (c[:, s:] - c[:, :-s]).astype(np.float32)


def to_dtype(a: np.ndarray, dtype) -> np.ndarray:
    """a.astype(dtype, copy=False), the same bits. float32 → float16 goes through cv2
    when it is there (the hardware conversion, round to nearest even as NumPy's:
    NumPy's is a scalar loop, ~20 ns an element for the half-subnormal values that
    make up about half the tail: 0.6 s of the bench case's precompute, cv2 ~0.01 s)."""
    dtype = np.dtype(dtype)
    if dtype != np.float16 or a.dtype != np.float32 or a.size == 0:
        return a.astype(dtype, copy=False)
    try:
        import cv2
    except ImportError:
        return a.astype(dtype)
    src = np.ascontiguousarray(a).reshape(-1, a.shape[-1] if a.ndim else 1)
    out = cv2.multiply(src, 1.0, dtype=cv2.CV_16F)      # x·1 is exact: only the conversion rounds
    if out is None or out.dtype != np.float16 or out.shape != src.shape:
        return a.astype(dtype)
    return out.reshape(a.shape)


class _Layout:
    """The cloud pixels' bounding box, pixel-major (h·w, X): scatter into it and
    gather out of it move whole rows of channels; inv_cnt (P,): 1 / the number of
    cloud pixels in each cloud pixel's s×s window."""

    def __init__(self, pixels: np.ndarray, H: int, W: int, s: int):
        rows, cols = pixels // W, pixels % W
        y0, x0 = int(rows.min()), int(cols.min())
        self.h, self.w, self.s = int(rows.max()) - y0 + 1, int(cols.max()) - x0 + 1, int(s)
        self.local = (rows - y0) * self.w + (cols - x0)
        m = np.zeros((self.h * self.w, 1), np.float32)
        m[self.local] = 1.0
        self.inv_cnt = (1.0 / self.box(m)[self.local, 0]).astype(np.float32)

    def scatter(self, vals: np.ndarray) -> np.ndarray:
        """(X, P) → (h·w, X) float32, zero off the cloud."""
        img = np.zeros((self.h * self.w, vals.shape[0]), np.float32)
        img[self.local] = vals.T
        return img

    def box(self, img: np.ndarray) -> np.ndarray:
        """(h·w, X) → its s×s window sums, the same layout."""
        return _box_sum(img.reshape(self.h, self.w, -1), self.s).reshape(img.shape)

    def mean(self, img: np.ndarray) -> np.ndarray:
        """(h·w, X) → (X, P): the window mean over cloud pixels at each cloud pixel."""
        return (self.box(img)[self.local] * self.inv_cnt[:, None]).T


def box_filter_masked(vals: np.ndarray, pixels: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """Mean of vals (X, P) over the s×s window of cloud pixels around each pixel.

    pixels (P,): flat indices (row·W + column) of the cloud pixels in the H×W image;
    only cloud pixels count (the mean is normalised by their number in the window).
    s: odd window width in pixels (≤ 1: vals unchanged). Returns (X, P), vals' dtype."""
    if s <= 1:
        return vals
    if s % 2 == 0:
        raise ValueError("the MS filter window must be odd (centred)")
    lay = _Layout(pixels, H, W, s)
    out = np.empty_like(vals)
    step = max(1, int(1e7 // (lay.h * lay.w)))  # bound the temporary images
    for a in range(0, vals.shape[0], step):
        b = min(vals.shape[0], a + step)
        out[a:b] = lay.mean(lay.scatter(vals[a:b]))
    return out


def filter_ms(ms: np.ndarray, guide: np.ndarray | None, pixels, H: int, W: int, s: int, dtype=None) -> np.ndarray:
    """Filter one (G, S, P) multiple-scattering table over s×s cloud pixels (or a stack
    of them, (..., G, S, P): the tail's albedo nodes share one guide's filtering).

    guide None: the window mean (a plain box filter: it blurs the cloud's structure
    into the MS image, and since MS is a large share of a thick cloud's light that
    shows in the histogram). guide (S, P), the ambient term ∫ρτ dt at each σ node, or
    (G, S, P), one guide per (g, σ) node (the tail's: the filtered order 2):
    ratio filter MS_f = guide · box(MS) / box(guide), i.e. the window's ratio of MS
    to the visible density times the pixel's own — MS/guide is far smoother than MS
    (MS follows how much cloud the pixel sees), so the filter averages noise without
    moving the silhouette's and the thin parts' light onto their neighbours; each
    (g, σ) image is then rescaled to its unfiltered total (no light created or lost).
    dtype: of the result (None: ms's), e.g. the float16 the precompute stores.
    """
    dtype = ms.dtype if dtype is None else np.dtype(dtype)
    shape = ms.shape
    P = shape[-1]
    if guide is None:
        return to_dtype(box_filter_masked(ms.reshape(-1, P), pixels, H, W, s).reshape(shape), dtype)
    guide = np.asarray(guide, np.float32)
    gb = box_filter_masked(guide.reshape(-1, P), pixels, H, W, s).reshape(guide.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(gb > 0, guide / np.where(gb > 0, gb, 1.0), 1.0)   # broadcasts over G
    if s <= 1:
        return to_dtype(ms, dtype)
    if s % 2 == 0:
        raise ValueError("the MS filter window must be odd (centred)")
    lay = _Layout(pixels, H, W, s)
    fx = np.ascontiguousarray(np.broadcast_to(f, shape[-3:]), np.float32).reshape(-1, P)   # (G·S, P)
    f_img = [lay.scatter(fx[a:a + RATIO_BLOCK]) if FIREFLY_CAP > 0 else None
             for a in range(0, fx.shape[0], RATIO_BLOCK)]
    if ms.ndim > 3:                             # a stack: one table at a time per thread (cache, memory)
        out = np.empty(shape, dtype)
        idx = list(np.ndindex(*shape[:-3]))

        def one(i):
            out[i] = _ratio(ms[i], fx, f_img, lay, dtype)

        workers = min(len(idx), STACK_THREADS, os.cpu_count() or 1)
        if workers > 1:                         # NumPy and cv2 release the GIL: the tables in parallel
            with ThreadPoolExecutor(workers) as ex:
                list(ex.map(one, idx))
        else:
            for i in idx:
                one(i)
        return out
    return _ratio(ms, fx, f_img, lay, dtype)


def _ratio(ms: np.ndarray, fx: np.ndarray, f_imgs, lay: _Layout, dtype) -> np.ndarray:
    """filter_ms of one (G, S, P) table given the guide's pixel/window ratio fx (G·S, P),
    scattered by blocks of RATIO_BLOCK channels (f_imgs) for the firefly cap. Every step
    is per channel, so the table goes by blocks of channels (the images stay in cache)."""
    shape = ms.shape
    P = shape[-1]
    flat = ms.reshape(-1, P)
    out = np.empty(flat.shape, np.float32)
    for j, a in enumerate(range(0, flat.shape[0], RATIO_BLOCK)):
        b = min(flat.shape[0], a + RATIO_BLOCK)
        m_img = lay.scatter(flat[a:b])
        if FIREFLY_CAP > 0:
            # a rare long path (a firefly) would spread into an s×s square of brighter MS:
            # cap each pixel at FIREFLY_CAP × its window's ratio mean, then filter again
            # (off the cloud m_img is 0, and so is the capped value)
            b_img = lay.box(m_img)
            b_img[lay.local] *= lay.inv_cnt[:, None]
            m_img = np.minimum(m_img, FIREFLY_CAP * b_img * f_imgs[j])
        out[a:b] = lay.mean(m_img) * fx[a:b]
    out = out.reshape(shape)
    # the ratio moves light between pixels but must not create any: keep each (g, σ)
    # image's total over the cloud (the unfiltered sum is an unbiased estimate of it)
    tot, tot_f = ms.sum(-1, dtype=np.float64), out.sum(-1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out *= np.where(tot_f > 0, tot / np.where(tot_f > 0, tot_f, 1.0), 1.0)[..., None]
    return to_dtype(out, dtype)


def filter_ms_g(ms: np.ndarray, guide: np.ndarray | None, pixels, H: int, W: int, windows,
                dtype=None, wide_guide: str = "ambient") -> np.ndarray:
    """:func:`filter_ms` of a (..., G, S, P) table with its own window per g node
    (``windows``, G odd widths; ≤ 1 leaves that g node unfiltered); guide (S, P) or
    (G, S, P) as there; dtype: of the result (None: ms's).

    wide_guide (with a guide; ``config.WIDE_GUIDES``): what a g node of a
    wider window than the narrowest is filtered relative to. 'ambient': ``guide``, as the
    narrow ones. Multiple scattering falls off towards the silhouette faster than ∫ρτ,
    so a wide window averaged relative to it moves light onto the edge (a dense cloud at
    g 0.85, a 7 px window: the 3–6 px band 2–5 % too bright against converged Cycles).
    'low_g': the table's highest g node at the narrowest window (the reference) filtered
    over the same wide window relative to ``guide``: its light falls off as the wide
    node's does, so the ratio the window averages is flatter, and it is as quiet as the
    wide window's mean. 'low_g_narrow': the reference filtered over the narrowest window
    (the fall-off kept better, with the narrow window's noise). Each stack entry follows
    its own reference (docs/design-notes.md, "The wide windows' guide")."""
    out = np.empty(ms.shape, ms.dtype if dtype is None else dtype)
    per_g = guide is not None and np.ndim(guide) == 3
    sizes = sorted(set(int(w) for w in windows))
    base = sizes[0] if sizes else 1
    ref = max((i for i, w in enumerate(windows) if int(w) == base), default=None)
    follow = wide_guide != "ambient" and guide is not None and base > 1
    for s in sizes:
        idx = [i for i, w in enumerate(windows) if int(w) == s]
        part = ms[..., idx, :, :]
        if s <= 1:
            out[..., idx, :, :] = to_dtype(part, out.dtype)
        elif follow and s > base:
            for i in np.ndindex(*ms.shape[:-3]):
                if wide_guide == "low_g_narrow":
                    rg = np.asarray(out[i][ref], np.float32)       # filtered above, at the base window
                else:
                    rg = filter_ms(ms[i][ref:ref + 1], guide[ref] if per_g else guide, pixels, H, W, s,
                                   np.float32)[0]
                out[i][idx] = filter_ms(ms[i][idx], rg, pixels, H, W, s, out.dtype)
        else:
            gd = guide[idx] if per_g else guide
            out[..., idx, :, :] = filter_ms(part, gd, pixels, H, W, s, out.dtype)
    return out
