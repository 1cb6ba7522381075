"""What the precompute computes: ``PrecomputeConfig``, its node grids and filter windows.

The terms are tabulated on a (g, σ_t) grid: ``sigma_grid`` (σ_t nodes on [0, sigma_max],
a power law) and ``g_grid`` (uniform on the g range). Multiple scattering is held per
order 2..n_m and, above n_m up to k_max, summed per albedo node into the tail
(``PrecomputeConfig.tail_beta``); ``PrecomputeConfig.paper()`` stops at n_m with no tail.

Multiple scattering is smooth across the image, so it is estimated with spp/w² paths
per cloud pixel and filtered over a w×w window of cloud pixels (``ms_filter``): the
cost of a 1/w-resolution pass with the noise of spp paths. Any filter moves light from
the thick interior to the thin parts by an amount set by the window's size RELATIVE TO
THE CLOUD, so by default (``ms_scale`` None) the window follows the cloud's pixel count
(``auto_ms_scale``): MS_WINDOW_REF pixels for a cloud of MS_REF_PIXELS pixels, scaled
with the cloud's linear size, so the bias and the cost (P·spp/w² paths) stay about the
same at any resolution. Every order and the tail share that window by default
(``ms_window_growth`` 0, ``tail_window`` None); both stay settable, and so does what
the tail's ratio filter follows (``tail_guide``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from . import backends
from ..errors import CloudInverseError
from ..limits import PATH_FACTOR
from ..params import Ranges, default_ranges

#: bump when the algorithm or its defaults change meaning (invalidates caches)
CODE_VERSION = 15

#: effective multiple-scattering paths per pixel when ``spp`` is None ('auto'), by
#: backend: what keeps the paper-sized case (194×122×194 procedural cloud, 320×240,
#: 16×11 (σ, g) nodes, k_max 32, sun_mis 2, the 3 px MS window) within 60 s on a 2-core
#: machine (numpy single-threaded); the GPU count is a guess scaled from the CPU
#: one, not measured here. The paths per pixel, spp/w², are best at least 2·G·M, twice
#: the joint (g, σ) components (11·15 = 165 here; 3000/9 = 333 ≈ 2·165): a ray's paths
#: take consecutive components, each component's paths are weighted so that it counts
#: 1/(G·M) whatever N mod G·M, and with ``stratify`` the paths of one component
#: stratify their random numbers (``backends/components.py``), which needs two of them:
#: at 300 paths (30 components with one path) the bench's image noise rises more than
#: 1/√N (0.0245 against 0.0226 at 333), and below G·M a pixel misses whole σ nodes.
AUTO_SPP = {"numpy": 500, "opencl": 3000, "opencl-gpu": 12000}

#: with the automatic count, a cloud of fewer pixels than the reference (MS_REF_PIXELS)
#: walks more paths per pixel, up to the reference cloud's total (``paths_per_pixel``),
#: at most this many times the count: its histogram holds fewer pixels, and the model's
#: Monte Carlo noise is a large part of what its candidates differ from Cycles by (design
#: notes, "The model's own noise, and a small cloud's paths")
MAX_PATH_BOOST = 4

#: 'box': mean of MS over the window; 'ratio': the window's MS/guide ratio times the
#: pixel's own guide (``ms_filter.filter_ms``)
MS_FILTERS = ("box", "ratio")

#: the automatic MS filter window: MS_WINDOW_REF pixels for a cloud of MS_REF_PIXELS
#: cloud pixels (the bench case, 194×122×194 at 320×240), scaled with sqrt(pixels).
#: 3 px: the smallest window that filters at all; against Cycles a 3 px window beat
#: 5 px at 2.8× the paths per pixel for the same spp (docs/design-notes.md)
MS_WINDOW_REF = 3
MS_REF_PIXELS = 13_800

#: what the tail's ratio filter follows (``ms_filter.filter_ms``): 'ambient' ∫ρτ, as the
#: held orders (the default); 'order2' the filtered order 2 at the same (g, σ) node
#: (multiple scattering itself, whose fall-off at the silhouette is closer to the
#: tail's: less light moved onto the edge by a wide tail window, a little more noise)
TAIL_GUIDES = ("ambient", "order2")

#: what the g nodes of a wider window than the narrowest (``g_windows``) are filtered
#: relative to (``ms_filter.filter_ms_g``): 'ambient' (the default) ∫ρτ, as the narrow
#: windows; 'low_g' the same table's highest g node at the narrowest window filtered over
#: the wide window, 'low_g_narrow' over the narrowest one. The low-g node falls off at the
#: silhouette as multiple scattering does, where ∫ρτ does not (the wide window moves light
#: onto a dense cloud's edge band), but brings its own noise, which on the render-back's
#: clouds costs more than the bias it removes (docs/design-notes.md, "The wide windows' guide")
WIDE_GUIDES = ("ambient", "low_g", "low_g_narrow")

#: the tail's albedo nodes β_b (increasing, in [0, 1])
DEFAULT_TAIL_BETA = (0.0, 0.3, 0.45, 0.55, 0.65, 0.73, 0.8, 0.86, 0.91, 0.95, 0.98, 1.0)


@dataclass
class PrecomputeConfig:
    """What to precompute. Width/height come from the Camera.

    sigma_max None → params.default_ranges(volume).sigma_t[1]; sigma_spacing: the
    σ nodes' power law (``sigma_grid``; 1 = uniform); sigma_nodes / g_nodes: explicit
    increasing nodes instead of the grids (core.refine: a candidate's own stencil; the
    g windows then widen as on g_range); g_range None →
    params.Ranges().g. step / ms_step in BU (None → 0.5 / 1 voxel): the primary
    march's and the walk's (whose first segment, on the view ray, takes ``step``). spp is the
    effective number of multiple-scattering paths per pixel in the order-2 filter
    window (ms_scale; None: ``auto_ms_scale`` of the cloud's pixel count); higher
    orders and the tail may average wider windows (ms_window_growth, tail_window;
    None = the same window), and strongly forward-scattering g nodes wider still
    (high_g_growth: ``g_windows``), filtered relative to ``wide_guide`` (WIDE_GUIDES);
    the tail is filtered relative to ``tail_guide``
    (TAIL_GUIDES; without order 2 held: ambient); spp None = 'auto', the backend's
    count (``AUTO_SPP``: more paths where the walk is faster), recorded in
    meta["spp"]; with it (``resolved`` sets small_cloud_paths) a small cloud walks more
    paths per pixel (``paths_per_pixel``). path_factor: the paths per pixel that rule gives
    (or an explicit spp's), multiplied by this: a quieter model at path_factor× the walk's
    time (render-back case02 at 4: the truth's model image O 0.063 → 0.033 against its
    photograph), which the search does not always turn into a better candidate
    (docs/design-notes.md, "How many paths the render-back needs"). sun_mis: 0 plain
    walk, 1 sun-lobe MIS at the last vertex, 2 at the last two (``backends/numpy_walk.py``).
    stratify: the paths of one (g, σ) component stratify their random numbers
    (``backends/components.py``; unbiased: bench case image noise 0.0226 against 0.0243, RMSE against Cycles 3.37 %
    against 3.50 %, but O_blur 0.048 ± 0.007 over 9 model seeds against 0.044 ± 0.006
    (3 seeds: 0.054 against 0.042), so off by default). k_max None or == n_m → paper
    mode (no tail).
    """

    n_sigma: int = 16
    sigma_max: float | None = None
    sigma_nodes: tuple | None = None
    g_nodes: tuple | None = None
    sigma_spacing: float = 2.0
    n_g: int = 11
    g_range: tuple | None = None
    n_m: int = 4
    k_max: int | None = 32
    tail_beta: tuple = DEFAULT_TAIL_BETA
    spp: int | None = None
    ms_scale: int | None = None
    ms_filter: str = "ratio"
    sun_mis: int = 2
    ms_window_growth: int = 0
    tail_window: int | None = None
    tail_guide: str = "ambient"
    wide_guide: str = "ambient"
    stratify: bool = False
    small_cloud_paths: bool = False
    path_factor: int = 1
    high_g_growth: int = 4
    step: float | None = None
    ms_step: float | None = None
    seed: int = 0
    store_float16: bool = True
    chunk_rays: int = 8192
    chunk_paths: int = 1 << 17

    @classmethod
    def paper(cls, **kw) -> "PrecomputeConfig":
        """The paper's setting: orders 2..4 only, no tail, a regular σ grid of 11 nodes."""
        kw.setdefault("k_max", None)
        kw.setdefault("n_sigma", 11)
        kw.setdefault("sigma_spacing", 1.0)
        return cls(**kw)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["tail_beta"] = [float(b) for b in self.tail_beta]
        d["g_range"] = None if self.g_range is None else [float(x) for x in self.g_range]
        # the cache key they had before the fields existed
        if self.path_factor == 1:
            del d["path_factor"]
        if self.wide_guide == "ambient":
            del d["wide_guide"]
        for k in ("sigma_nodes", "g_nodes"):
            if d[k] is None:
                del d[k]
            else:
                d[k] = [float(x) for x in d[k]]
        return d

    def validate(self) -> None:
        if self.n_sigma < 1 or self.n_g < 1:
            raise CloudInverseError("precompute needs at least one sigma_t and one g node")
        if self.ms_filter not in MS_FILTERS:
            raise CloudInverseError(f"ms_filter must be one of {', '.join(MS_FILTERS)}, got '{self.ms_filter}'")
        if self.tail_guide not in TAIL_GUIDES:
            raise CloudInverseError(f"tail_guide must be one of {', '.join(TAIL_GUIDES)}, got '{self.tail_guide}'")
        if self.wide_guide not in WIDE_GUIDES:
            raise CloudInverseError(f"wide_guide must be one of {', '.join(WIDE_GUIDES)}, got '{self.wide_guide}'")
        if int(self.sun_mis) not in (0, 1, 2):
            raise CloudInverseError(f"sun_mis must be 0, 1 or 2, got {self.sun_mis}")
        if self.n_m < 1:
            raise CloudInverseError(f"n_m must be ≥ 1, got {self.n_m}")
        if self.k_max is not None and self.k_max < self.n_m:
            raise CloudInverseError(f"k_max ({self.k_max}) must be ≥ n_m ({self.n_m})")
        if (self.spp is not None and self.spp < 1) or (self.ms_scale is not None and self.ms_scale < 1) \
                or self.ms_window_growth < 0:
            raise CloudInverseError("spp and ms_scale must be ≥ 1, ms_window_growth ≥ 0")
        f = self.path_factor
        if f != int(f) or not PATH_FACTOR[0] <= f <= PATH_FACTOR[1]:
            raise CloudInverseError(f"path_factor must be a whole number from {PATH_FACTOR[0]} to {PATH_FACTOR[1]}, "
                                    f"got {self.path_factor}")
        if not (self.sigma_spacing >= 1.0):
            raise CloudInverseError(f"sigma_spacing must be ≥ 1 (1 = uniform), got {self.sigma_spacing}")
        for name, lo, hi in (("sigma_nodes", 0.0, np.inf), ("g_nodes", -1.0, 1.0)):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, np.float64)
                if a.ndim != 1 or a.size < 1 or np.any(np.diff(a) <= 0) or a[0] < lo or a[-1] >= hi:
                    raise CloudInverseError(f"{name} must be increasing, in [{lo:g}, {hi:g}), got {list(v)}")
        if self.sigma_max is not None and not (self.sigma_max > 0):
            raise CloudInverseError(f"sigma_max must be > 0, got {self.sigma_max}")
        for name in ("step", "ms_step"):
            v = getattr(self, name)
            if v is not None and not (v > 0):
                raise CloudInverseError(f"{name} must be > 0, got {v}")

    @property
    def has_tail(self) -> bool:
        return self.k_max is not None and self.k_max > self.n_m

    def resolved(self, backend) -> "PrecomputeConfig":
        """A copy with spp fixed to ``backend``'s automatic count when it is None
        (backend: a name or an instance), e.g. to key a cache by the real count."""
        if self.spp is not None:
            return self
        be = backends.get(backend) if isinstance(backend, str) else backend
        return replace(self, spp=auto_spp(be), small_cloud_paths=True)


def paths_per_pixel(spp: int, window: int, n_pixels: int, small_cloud_paths: bool) -> int:
    """MS walks per cloud pixel: spp over the window's w² pixels; with small_cloud_paths,
    raised so that the cloud's P pixels walk as many paths as the reference cloud
    (MS_REF_PIXELS at the window MS_WINDOW_REF), by MAX_PATH_BOOST× at most. A cloud too
    small to filter (a 1 px window) walks spp paths a pixel, already more than that from
    about 1,500 pixels on, and a cloud larger than the reference walks more too: the
    rule only ever adds paths, and the MS walk then costs at most what the reference
    cloud's does."""
    n = max(1, int(round(spp / window ** 2)))
    if not small_cloud_paths:
        return n
    reference = MS_REF_PIXELS * max(1, int(round(spp / ms_window(MS_WINDOW_REF) ** 2)))
    boost = min(float(MAX_PATH_BOOST), reference / max(n * int(n_pixels), 1))
    return max(n, int(round(n * boost)))


def auto_spp(backend) -> int:
    """``AUTO_SPP`` entry of a backend instance (unknown backends: the NumPy count)."""
    name = getattr(backend, "name", "numpy")
    if name == "opencl" and getattr(backend, "is_gpu", False):
        name = "opencl-gpu"
    return int(AUTO_SPP.get(name, AUTO_SPP["numpy"]))


def sigma_grid(config: PrecomputeConfig, volume) -> np.ndarray:
    """σ_t nodes (S,) on [0, sigma_max] (1/BU per unit density):
    σ_i = sigma_max·(i/(n−1))^sigma_spacing.

    The terms bend most at low σ (ambient ∫ρτ is convex in σ, single scattering
    concave), so a uniform grid is far off between its low nodes; the quadratic
    spacing (the default) packs nodes there. The walks' (g, σ) mixture is uniform
    over the nodes, so fewer paths are drawn near the top of the range: MS noise at
    σ = sigma_max is ~1.25× that of a uniform grid. Figures and the 16-node default:
    docs/design-notes.md.
    """
    if config.sigma_nodes is not None:
        return np.asarray(config.sigma_nodes, np.float64)
    hi = config.sigma_max if config.sigma_max is not None else default_ranges(volume).sigma_t[1]
    if config.n_sigma == 1:
        return np.array([float(hi)])
    return float(hi) * np.linspace(0.0, 1.0, config.n_sigma) ** float(config.sigma_spacing)


def g_grid(config: PrecomputeConfig) -> np.ndarray:
    """g nodes (G,): n_g uniform on g_range (default params.Ranges().g), or g_nodes."""
    if config.g_nodes is not None:
        return np.asarray(config.g_nodes, np.float64)
    lo, hi = config.g_range if config.g_range is not None else Ranges().g
    return np.linspace(float(lo), float(hi), config.n_g) if config.n_g > 1 else np.array([float(lo)])


def ms_window(ms_scale: int) -> int:
    """Width (pixels) of the centred MS filter window: ms_scale rounded up to odd."""
    return int(ms_scale) | 1


def order_windows(cfg: PrecomputeConfig, orders) -> list[int]:
    """Filter window (pixels) per stored order: ms_scale for order 2, growing by
    ms_window_growth pixels per order (higher orders are spatially smoother and
    noisier), never above the tail's window."""
    base = ms_window(cfg.ms_scale)
    if base == 1:                                   # ms_scale = 1: no filtering at all
        return [1 for _ in orders]
    top = ms_window(cfg.tail_window) if cfg.tail_window is not None else base
    return [min(max(base, ms_window(base + cfg.ms_window_growth * (int(k) - 2))), max(top, base))
            for k in orders]


#: g from which the MS windows widen (high_g_growth pixels more at the top of the g range)
HIGH_G_FROM = 0.6


def g_windows(cfg: PrecomputeConfig, window: int, g_nodes) -> list[int]:
    """The filter window (pixels, odd) of each g node for a term filtered over
    ``window`` px: wider by high_g_growth × (g − HIGH_G_FROM)/(g_top − HIGH_G_FROM),
    rounded to an even number, above HIGH_G_FROM. The paths are drawn once for all g
    nodes, and a strongly forward phase function weights few of them heavily: at
    g = 0.87 the test cloud's high orders are ~3× noisier per pixel than at 0.6, while
    their light varies no faster across the image (docs/design-notes.md)."""
    g = np.asarray(g_nodes, np.float64)
    # explicit nodes (a part of the range: core.refine) widen as they would on the whole range
    top = max(float(cfg.g_range[1]), g.max()) if cfg.g_nodes is not None and cfg.g_range is not None \
        else (g.max() if g.size else 0.0)
    if window <= 1 or cfg.high_g_growth <= 0 or g.size == 0 or top <= HIGH_G_FROM:
        return [int(window)] * int(g.size)
    f = np.clip((g - HIGH_G_FROM) / (top - HIGH_G_FROM), 0.0, 1.0)
    return [int(window) + 2 * int(round(cfg.high_g_growth * x / 2.0)) for x in f]


def tail_window(cfg: PrecomputeConfig) -> int:
    """Filter window (pixels) of the tail: tail_window (odd, at least ms_scale's), else ms_scale's."""
    base = ms_window(cfg.ms_scale)
    if base == 1 or cfg.tail_window is None:
        return base
    return max(base, ms_window(cfg.tail_window))


def auto_ms_scale(n_pixels: int) -> int:
    """MS filter window (pixels, odd) for a cloud of ``n_pixels`` cloud pixels:
    MS_WINDOW_REF at MS_REF_PIXELS, proportional to the cloud's linear size."""
    return ms_window(max(1, int(round(MS_WINDOW_REF * np.sqrt(max(int(n_pixels), 0) / MS_REF_PIXELS)))))
