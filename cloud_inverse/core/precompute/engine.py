"""Precompute engine: the per-pixel terms of eqs. 5–9 (paper §4.3) → ``terms.Precomputed``.

Geometry (here): camera rays are mapped to the volume's INDEX space as o + t·d with d
the index-space image of a world unit vector, so t is in BU; rays are clipped to the
box [-1, n] (trilinear with zeros outside reaches one voxel past the last centre);
the density grid is first cropped to its non-zero bounding box (identical field,
less empty space to march). The sun optical depth D_sun(x) = ∫ρ ds towards the sun
is computed ONCE by a plane sweep along the index axis most aligned with the sun, on
a lattice of sun rays 2× finer than the voxels laterally (``sun_depth_lattice``), and
kept on that lattice: every shadow ray later is one bilinear look-up on the next
sweep plane towards the sun plus a 3-point Simpson piece to it
(``backends/sun_lattice.py``).

Kernels (``backends``): ``march_primary`` gives t_c, depth, and the two integrals of
eq. 5 for every σ node (density constant within a step, integrated exactly);
``random_walk`` gives the multiple-scattering terms.

Multiple-scattering estimator (eqs. 6–8). Let u = ∫ρ dt be the optical depth per
unit σ along a segment. The order-k term of a path x_1..x_k (x_1 on the view ray,
x_{k+1} the sun) is

    f^(k) = E[ Π_{i=1..k} σ e^{-σ u_i} / pdf(u_i) · Π_{i<k} p(cos_i, g)/pdf(ω_i)
               · p(cos_sun,k, g) · e^{-σ D_sun(x_k)} ]

(σ e^{-σu} du is exactly the σρτ dt of eq. 7). ONE set of paths per pixel serves
every (g, σ) node, by one-sample multiple importance sampling over the WHOLE path:
each path picks a σ node m (uniform over the M nodes with σ > 0) and a g node j
(uniform over the G nodes) once, then samples all its distances u_i ~ Exp(σ_m) and
all its directions from HG(g_j) about the current direction. The path's density is
the mixture over (m, j), which factorises and is known in closed form:

    pdf_u = (1/M) Σ_m σ_m^k e^{-σ_m U},  U = Σ_i u_i;
    pdf_ω = (1/G) Σ_j Π_{i<k} p(cos_i, g_j),

so the weight for node σ_s is σ_s^k e^{-σ_s U}/pdf_u and for node g_n is
Π p(cos_i, g_n)/pdf_ω — both bounded by M and G respectively AT EVERY ORDER (a
per-vertex mixture, by contrast, has weights bounded by M^k, whose variance blows
up at the high orders a thick cloud needs). Per path and order the contribution is
outer(g-vector, σ-vector); per pixel f^(k) = mean over paths (one small matmul).
The first vertex is forced onto the view segment (u_1 drawn from Exp(σ_m)
truncated to the segment's optical depth D_v, a factor 1/(1 − e^{−σ_m D_v}) in the
mixture density), so no path is wasted on thin pixels; later segments end the path
when the sampled u exceeds the optical depth left to the box edge. The first segment
is marched with the primary step (0.5 voxel), the others with ms_step (1 voxel): the
view segment's step lattice starts at the box face for every path of a ray, so its
midpoint-rule error does not average out (1 voxel there: interior MS ~0.5 % lower,
CI cloud against Cycles), while later segments start at random points.

Peaked phase functions (g ≳ 0.6) make the sun connection p(cos_sun, g) spiky: a
walk rarely turns towards the sun. With ``sun_mis`` the last direction of every
order is ALSO drawn from the path's HG lobe about the sun direction (one extra
march per vertex, a dead-end branch) and both strategies are combined by the
balance heuristic, f/(p_A + p_B) with p_A = mean_j Π_{i<k} p(cos_i, g_j) and p_B the
same prefix times p(cos_sun, g_j): per-pixel noise drops 1.5× (g = 0) to 4× (g = 0.9)
for 1.8× the walk time. With ``sun_mis = 2`` (the default) B's branch goes on for
one more vertex with a second direction drawn about the sun, strategy C for order
k+1 (x_{k-1} → y_1 → y_2 → sun), and all three strategies share the balance
heuristic (p_C = prefix·p(ω_{k-2}·sun)·p(ω_{k-1}·sun)). A peaked phase function
seen against the sun needs one large turn early and small ones after it; A and B
find such paths only by luck (heavy-tailed weights: their noise at g = 0.9, orders
3–4, fell only 1.8× for 16× the paths), C samples them directly: 3–5× less noise
at g = 0.9, orders 3–4, for ~1.35× the walk time of B alone.

Higher orders: the same walks continue to k_max; orders above n_m are summed per
albedo node, tail[b] = Σ_{n_m<k≤k_max} tail_beta[b]^k f^(k) (meta["k_max"]; Apply
writes Cycles volume bounces = k_max − 1). Paper mode (``PrecomputeConfig.paper()``)
stops at n_m with no tail.

Multiple scattering is smooth across the image: with a filter window of w > 1 pixels
(``ms_scale`` rounded up to odd, so the filter is centred) each cloud pixel gets
spp/w² paths and the MS arrays are filtered over w×w cloud pixels (normalised over
the cloud mask) — the cost of a 1/w-resolution pass, the noise of spp paths, and no
holes at the silhouette. ``ms_filter='ratio'`` (default) filters MS relative to the
ambient term ∫ρτ (``_filter_ms``): a plain box filter ('box') blurs the cloud's
structure into MS and so into the histogram (CI cloud at 96×72, 8192 spp, filtered
against unfiltered: O 0.17 / 0.29 at w = 3 / 5; ratio 0.08 / 0.15). Any filter still
moves light from the thick interior to the thin parts, by an amount set by the
window's size RELATIVE TO THE CLOUD, so ``ms_scale`` None (default) picks the window
from the cloud's pixel count: MS_WINDOW_REF pixels for a cloud of MS_REF_PIXELS
pixels (the bench case), scaled with the cloud's linear size (``auto_ms_scale``):
the bias and the cost (P·spp/w² paths) then stay about the same at any resolution.
Measured against Cycles (2×1024 spp, bench cloud at 160×120, 3460 pixels, Cycles
against itself O 0.057): windows 5/7/9 px for orders 2/3/4 and 11 for the tail
(the old default) O 0.217; 3/5/5/5 0.096; 3 everywhere 0.069; none (1500 spp) 0.068.
On the bench case itself (320×240, 13,797 pixels, Cycles against itself O 0.022):
old windows O 0.125, 5 px everywhere 0.088, 3 px everywhere 0.052 (3000 spp), hence
MS_WINDOW_REF = 3 — 2.8× the paths of a 5 px window for the same spp.
So every order and the tail share one window (``ms_window_growth`` 0, ``tail_window``
None); both stay settable. The paths of the w×w pixels of any window take distinct
(g, σ) sampling components (stratified by pixel position modulo w).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from . import backends
from ..errors import Cancelled, CloudInverseError
from ..params import Ranges, default_ranges
from ..scene import Scene
from .backends.sun_lattice import SunLattice
from ..terms import Precomputed

#: bump when the algorithm or its defaults change meaning (invalidates caches)
CODE_VERSION = 10

#: effective multiple-scattering paths per pixel when ``spp`` is None ('auto'), by
#: backend: what keeps the paper-sized case (194×122×194 procedural cloud, 320×240,
#: 16×11 (σ, g) nodes, k_max 32, sun_mis 2, the 3 px MS window) within 60 s on a 2-core
#: machine (numpy single-threaded); the GPU count is a guess scaled from the CPU
#: one, not measured here.
AUTO_SPP = {"numpy": 500, "opencl": 3000, "opencl-gpu": 12000}

#: 'box': mean of MS over the window; 'ratio': the window's MS/guide ratio times the
#: pixel's own guide (see ``_filter_ms``)
MS_FILTERS = ("box", "ratio")

#: the automatic MS filter window: MS_WINDOW_REF pixels for a cloud of MS_REF_PIXELS
#: cloud pixels (the bench case, 194×122×194 at 320×240), scaled with sqrt(pixels)
MS_WINDOW_REF = 3
MS_REF_PIXELS = 13_800

DEFAULT_TAIL_BETA = (0.0, 0.3, 0.45, 0.55, 0.65, 0.73, 0.8, 0.86, 0.91, 0.95, 0.98, 1.0)


@dataclass
class PrecomputeConfig:
    """What to precompute. Width/height come from the Camera.

    sigma_max None → params.default_ranges(volume).sigma_t[1]; sigma_spacing: the
    σ nodes' power law (``sigma_grid``; 1 = uniform); g_range None →
    params.Ranges().g. step / ms_step in BU (None → 0.5 / 1 voxel): the primary
    march's and the walk's (whose first segment, on the view ray, takes ``step``). spp is the
    effective number of multiple-scattering paths per pixel in the order-2 filter
    window (ms_scale; None: ``auto_ms_scale`` of the cloud's pixel count); higher
    orders and the tail may average wider windows (ms_window_growth, tail_window;
    None = the same window); spp None = 'auto', the backend's
    count (``AUTO_SPP``: more paths where the walk is faster), recorded in
    meta["spp"]. sun_mis: 0 plain walk, 1 sun-lobe MIS at the last vertex, 2 at
    the last two (module docstring). k_max None or == n_m → paper mode (no tail).
    """

    n_sigma: int = 16
    sigma_max: float | None = None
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
        return d

    def validate(self) -> None:
        if self.n_sigma < 1 or self.n_g < 1:
            raise CloudInverseError("precompute needs at least one sigma_t and one g node")
        if self.ms_filter not in MS_FILTERS:
            raise CloudInverseError(f"ms_filter must be one of {', '.join(MS_FILTERS)}, got '{self.ms_filter}'")
        if int(self.sun_mis) not in (0, 1, 2):
            raise CloudInverseError(f"sun_mis must be 0, 1 or 2, got {self.sun_mis}")
        if self.n_m < 1:
            raise CloudInverseError(f"n_m must be ≥ 1, got {self.n_m}")
        if self.k_max is not None and self.k_max < self.n_m:
            raise CloudInverseError(f"k_max ({self.k_max}) must be ≥ n_m ({self.n_m})")
        if (self.spp is not None and self.spp < 1) or (self.ms_scale is not None and self.ms_scale < 1) \
                or self.ms_window_growth < 0:
            raise CloudInverseError("spp and ms_scale must be ≥ 1, ms_window_growth ≥ 0")
        if not (self.sigma_spacing >= 1.0):
            raise CloudInverseError(f"sigma_spacing must be ≥ 1 (1 = uniform), got {self.sigma_spacing}")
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
        from dataclasses import replace
        be = backends.get(backend) if isinstance(backend, str) else backend
        return replace(self, spp=auto_spp(be))


def auto_spp(backend) -> int:
    """``AUTO_SPP`` entry of a backend instance (unknown backends: the NumPy count)."""
    name = getattr(backend, "name", "numpy")
    if name == "opencl" and getattr(backend, "is_gpu", False):
        name = "opencl-gpu"
    return int(AUTO_SPP.get(name, AUTO_SPP["numpy"]))


def sigma_grid(config: PrecomputeConfig, volume) -> np.ndarray:
    """σ_t nodes on [0, sigma_max]: σ_i = sigma_max·(i/(n−1))^sigma_spacing.

    The terms bend most at low σ (ambient ∫ρτ is convex in σ, single scattering
    concave), so a uniform grid is far off there (11 nodes on [0, 5], CI cloud: image
    mean up to 18 % off between nodes interpolated linearly, 12.7 % cubically); the
    quadratic spacing keeps it ≤ 3.3 % linearly, ≤ 1.35 % with the model's cubic
    look-up (model.sigma_stencil) for the same 11 nodes. The composed image with
    multiple scattering, against 41 / 46 nodes from the same paths: 11 nodes cubic
    −0.9 % worst mean, 1.5 % rms; 16 nodes (the default) −0.16 %, 0.3 % rms, which
    is below what the histogram resolves (a 0.25 % brightness offset alone is O ≈ 0.02
    at 160×120). Cost of 16 over 11: +45 % memory, +6 % precompute time (bench case).
    The walks' (g, σ) mixture is uniform over the nodes, so fewer paths are drawn
    near the top of the range: MS noise at σ = sigma_max rises ~1.25× against a
    uniform grid (CI cloud, 256 spp: order 2 9.4 → 11.6 % per pixel, tail 17 → 22 %).
    """
    hi = config.sigma_max if config.sigma_max is not None else default_ranges(volume).sigma_t[1]
    if config.n_sigma == 1:
        return np.array([float(hi)])
    return float(hi) * np.linspace(0.0, 1.0, config.n_sigma) ** float(config.sigma_spacing)


def g_grid(config: PrecomputeConfig) -> np.ndarray:
    lo, hi = config.g_range if config.g_range is not None else Ranges().g
    return np.linspace(float(lo), float(hi), config.n_g) if config.n_g > 1 else np.array([float(lo)])


# --------------------------------------------------------------------------- geometry
def crop_to_density(volume):
    """(density cropped to its non-zero bounding box, index→world of the crop).

    Trilinear with zeros outside gives the same field, so nothing changes but the
    empty space the rays have to cross. Raises when the grid holds no density."""
    rho = volume.density
    if not np.all(np.isfinite(rho)) or (rho < 0).any():
        raise CloudInverseError(f"volume '{volume.name}' has negative or non-finite density")
    nz = np.nonzero(rho > 0)
    if nz[0].size == 0:
        raise CloudInverseError(f"volume '{volume.name}' holds no density (all voxels are zero)")
    lo = np.array([a.min() for a in nz])
    hi = np.array([a.max() for a in nz]) + 1
    crop = np.ascontiguousarray(rho[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    T = np.eye(4)
    T[:3, 3] = lo
    return crop, volume.index_to_world @ T


def clip_to_box(o: np.ndarray, d: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Ray segment (t0, t1) inside the index box [-1, n]^3, t ≥ 0; t1 ≤ t0 = miss."""
    lo = -1.0
    hi = np.asarray(shape, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (lo - o) * inv
        tb = (hi - o) * inv
    tmin = np.where(np.isfinite(ta), np.minimum(ta, tb), -np.inf)
    tmax = np.where(np.isfinite(ta), np.maximum(ta, tb), np.inf)
    # parallel to a slab: inside it or missing it entirely
    par = d == 0
    inside = (o >= lo) & (o <= hi)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
    t0 = np.maximum(tmin.max(axis=1), 0.0)
    t1 = tmax.min(axis=1)
    return t0, t1


def _sample_lattice(a: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Bilinear values of plane a (ny, nz), zero outside (beyond one cell past the
    edge, as trilinear-with-zeros), on the separable lattice y[:, None] × z[None, :]
    (any spacing). Returns (y.size, z.size) float32."""
    ny, nz = a.shape
    ap = np.zeros((ny + 3, nz + 3), np.float32)
    ap[1:ny + 1, 1:nz + 1] = a
    # padded index y + 1 in [0, ny + 1]: rows 0 and ny + 1 (and ny + 2) are zero
    yy = np.clip(np.asarray(y, np.float64) + 1.0, 0.0, ny + 1.0)
    zz = np.clip(np.asarray(z, np.float64) + 1.0, 0.0, nz + 1.0)
    fy, fz = np.floor(yy).astype(np.intp), np.floor(zz).astype(np.intp)
    wy, wz = (yy - fy).astype(np.float32)[:, None], (zz - fz).astype(np.float32)[None, :]
    r0, r1 = ap[fy], ap[fy + 1]
    return ((1 - wy) * ((1 - wz) * r0[:, fz] + wz * r0[:, fz + 1])
            + wy * ((1 - wz) * r1[:, fz] + wz * r1[:, fz + 1]))


#: lateral steps per voxel of the sun lattice (``sun_depth_lattice``)
SUN_SUPERSAMPLE = 2


def sun_depth_lattice(density: np.ndarray, to_sun_idx: np.ndarray, cancel=None,
                      supersample: int = SUN_SUPERSAMPLE) -> SunLattice:
    """D_sun = ∫ρ ds (BU) towards the sun, on the sun's own lattice (``backends.sun_lattice``).

    to_sun_idx: index-space image of the world unit vector towards the sun (so one
    unit of the ray parameter is one BU). Sweep along the index axis a most aligned
    with the sun, on a lattice SHEARED along the sun direction: lattice column
    (y', z') is the sun ray through (i, y' + i·dy, z' + i·dz) for every plane i, so
    D accumulates exactly along each ray (Simpson over each plane step of 1/|d_a|
    BU, trilinear density); ``supersample``× finer than the voxels laterally (exact,
    sup = 1, for an axis-aligned sun). Every plane i = −1 … n_a keeps the window of
    columns that a point of the box within one plane of it can need; the kernels
    interpolate D linearly along the sun ray between two planes and bilinearly across
    the lattice, so D is interpolated across sun rays once, at 1/sup voxel. (The
    former voxel-centred volume interpolated twice, at 1 voxel then again at 1/2:
    D too high under the lit surface, where it rises sharply — interior single
    scattering 1-3 % low.)
    Memory ≈ sup² × the crop (plus the shear's skew): 4× at sup = 2.
    """
    d = np.asarray(to_sun_idx, np.float64)
    a = int(np.argmax(np.abs(d)))
    others = [i for i in range(3) if i != a]
    rho = np.moveaxis(density.astype(np.float32), a, 0)
    flip = bool(d[a] < 0)
    if flip:
        rho = rho[::-1]
    na, ny, nz = rho.shape
    s = 1.0 / abs(d[a])                          # BU per plane step
    dy, dz = d[others[0]] * s, d[others[1]] * s  # in-plane shift per plane (voxels)
    sup = 1 if (abs(dy) < 1e-12 and abs(dz) < 1e-12) else max(1, int(supersample))
    planes = np.arange(-1, na + 1, dtype=np.float64)          # sweep planes i = −1 … n_a

    def windows(n, shift):
        # plane i serves points with c in [i − 1, i + 1] and lateral index in [−1, n]:
        # columns y' = y − c·shift in [−1 − i·shift − |shift|, n − i·shift + |shift|]
        lo = -1.0 - planes * shift - abs(shift)
        hi = n - planes * shift + abs(shift)
        base = np.floor(lo.min()) - 1.0
        off = np.floor((lo - base) * sup).astype(np.int64)
        w = int((np.ceil((hi - base) * sup).astype(np.int64) - off).max()) + 2
        lat = base + np.arange(int(off.max()) + w + 1, dtype=np.float64) / sup
        return base, off, w, lat

    ylo, offy, wy, ly = windows(ny, dy)
    zlo, offz, wz, lz = windows(nz, dz)
    table = np.zeros((planes.size, wy, wz), np.float32)   # plane n_a (last): D = 0
    D = np.zeros((ly.size, lz.size), np.float32)          # at plane i+1
    r_next = np.zeros_like(D)                             # density at plane i+1 on the lattice
    zero_plane = np.zeros((ny, nz), np.float32)
    for i in range(na - 1, -2, -1):
        if cancel is not None and i % 16 == 0 and cancel():
            raise Cancelled("precompute cancelled")
        cur = rho[i] if i >= 0 else zero_plane
        nxt = rho[i + 1] if i + 1 < na else zero_plane
        r_i = _sample_lattice(cur, ly + i * dy, lz + i * dz)
        hy, hz = ly + (i + 0.5) * dy, lz + (i + 0.5) * dz
        mid = 0.5 * (_sample_lattice(cur, hy, hz) + _sample_lattice(nxt, hy, hz))
        D = D + (s / 6.0) * (r_i + 4.0 * mid + r_next)
        r_next = r_i
        q = i + 1
        table[q] = D[offy[q]:offy[q] + wy, offz[q]:offz[q] + wz]
    # crop index p → (c, u, v): c the sweep-plane coordinate, (u, v) the lattice column
    row_c = np.zeros(3)
    row_c[a] = -1.0 if flip else 1.0
    b_c = float(na - 1) if flip else 0.0
    A = np.zeros((3, 3))
    b = np.zeros(3)
    A[0], b[0] = row_c, b_c
    for r, (ax, sh, lo) in enumerate(((others[0], dy, ylo), (others[1], dz, zlo)), start=1):
        e = np.zeros(3)
        e[ax] = 1.0
        A[r] = sup * (e - sh * row_c)
        b[r] = sup * (-sh * b_c - lo)
    return SunLattice(table=table, A=A, b=b, off=np.stack([offy, offz], 1).astype(np.int32),
                      to_sun=d.copy(), step_bu=float(s), shape=tuple(int(n) for n in density.shape), sup=sup)


def sun_depth_volume(density: np.ndarray, to_sun_idx: np.ndarray, cancel=None,
                     supersample: int = SUN_SUPERSAMPLE) -> np.ndarray:
    """D_sun (nx, ny, nz) float32 at the voxel centres (``sun_depth_lattice`` read back;
    the backends also accept such a volume, interpolated trilinearly — less exact)."""
    return sun_depth_lattice(density, to_sun_idx, cancel, supersample).at_voxels()


def order_windows(cfg: PrecomputeConfig, orders) -> list[int]:
    """Filter window per stored order: ms_scale for order 2, growing by
    ms_window_growth pixels per order (higher orders are spatially smoother and
    noisier), never above the tail's window."""
    base = ms_window(cfg.ms_scale)
    if base == 1:                                   # ms_scale = 1: no filtering at all
        return [1 for _ in orders]
    top = ms_window(cfg.tail_window) if cfg.tail_window is not None else base
    return [min(max(base, ms_window(base + cfg.ms_window_growth * (int(k) - 2))), max(top, base))
            for k in orders]


def tail_window(cfg: PrecomputeConfig) -> int:
    base = ms_window(cfg.ms_scale)
    if base == 1 or cfg.tail_window is None:
        return base
    return max(base, ms_window(cfg.tail_window))


def auto_ms_scale(n_pixels: int) -> int:
    """MS filter window (pixels, odd) for a cloud of ``n_pixels`` cloud pixels:
    MS_WINDOW_REF at MS_REF_PIXELS, proportional to the cloud's linear size."""
    return ms_window(max(1, int(round(MS_WINDOW_REF * np.sqrt(max(int(n_pixels), 0) / MS_REF_PIXELS)))))


def ms_window(ms_scale: int) -> int:
    """Width (pixels) of the centred MS filter window: ms_scale rounded up to odd."""
    return int(ms_scale) | 1


def _box_filter_masked(vals: np.ndarray, pixels: np.ndarray, H: int, W: int, s: int) -> np.ndarray:
    """Mean of vals (X, P) over the s×s window of cloud pixels around each pixel."""
    if s <= 1:
        return vals
    if s % 2 == 0:
        raise ValueError("the MS filter window must be odd (centred)")
    r0 = r1 = s // 2                            # window [-r, r]: no half-pixel shift

    try:
        import cv2
    except ImportError:                         # the NumPy path below is the fallback
        cv2 = None

    def box(img):                               # (..., H, W) window sums, zero outside
        if cv2 is not None:
            flat = img.reshape(-1, *img.shape[-2:]).astype(np.float32, copy=False)
            out = np.empty_like(flat)
            for i in range(flat.shape[0]):
                out[i] = cv2.boxFilter(flat[i], -1, (s, s), normalize=False,
                                       borderType=cv2.BORDER_CONSTANT)
            return out.reshape(img.shape)
        c = np.cumsum(np.pad(img, [(0, 0)] * (img.ndim - 2) + [(r0 + 1, r1), (r0 + 1, r1)]),
                      axis=-2, dtype=np.float64)
        c = c[..., s:, :] - c[..., :-s, :]
        c = np.cumsum(c, axis=-1)
        return c[..., :, s:] - c[..., :, :-s]

    # work on the bounding box of the cloud pixels only
    rows, cols = pixels // W, pixels % W
    y0, x0 = int(rows.min()), int(cols.min())
    h, w = int(rows.max()) - y0 + 1, int(cols.max()) - x0 + 1
    local = (rows - y0) * w + (cols - x0)
    m = np.zeros(h * w, np.float32)
    m[local] = 1.0
    cnt = box(m.reshape(h, w)).reshape(-1)[local]
    out = np.empty_like(vals)
    step = max(1, int(1e7 // (h * w)))          # bound the temporary images
    for a in range(0, vals.shape[0], step):
        b = min(vals.shape[0], a + step)
        img = np.zeros((b - a, h * w), np.float32)
        img[:, local] = vals[a:b]
        out[a:b] = box(img.reshape(b - a, h, w)).reshape(b - a, -1)[:, local] / cnt
    return out


def _filter_ms(ms: np.ndarray, guide: np.ndarray | None, pixels, H: int, W: int, s: int) -> np.ndarray:
    """Filter one (G, S, P) multiple-scattering table over s×s cloud pixels.

    guide None: the window mean (a plain box filter: it blurs the cloud's structure
    into the MS image, and since MS is a large share of a thick cloud's light that
    shows in the histogram). guide (S, P), the ambient term ∫ρτ dt at each σ node:
    ratio filter MS_f = guide · box(MS) / box(guide), i.e. the window's ratio of MS
    to the visible density times the pixel's own — MS/guide is far smoother than MS
    (MS follows how much cloud the pixel sees), so the filter averages noise without
    moving the silhouette's and the thin parts' light onto their neighbours; each
    (g, σ) image is then rescaled to its unfiltered total (no light created or lost).
    """
    G, S, P = ms.shape
    box = _box_filter_masked(ms.reshape(-1, P), pixels, H, W, s).reshape(G, S, P)
    if guide is None:
        return box
    gb = _box_filter_masked(guide.astype(np.float32), pixels, H, W, s)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(gb > 0, guide / np.where(gb > 0, gb, 1.0), 1.0)
    out = box * f[None]
    # the ratio moves light between pixels but must not create any: keep each (g, σ)
    # image's total over the cloud (the unfiltered sum is an unbiased estimate of it)
    tot, tot_f = ms.sum(-1, dtype=np.float64), out.sum(-1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out *= np.where(tot_f > 0, tot / np.where(tot_f > 0, tot_f, 1.0), 1.0)[..., None]
    return out.astype(ms.dtype)


@dataclass
class Geometry:
    """Index-space set-up shared by the kernels (see module docstring)."""

    density: np.ndarray        # (nx, ny, nz) float32, cropped to the non-zero box
    index_to_world: np.ndarray  # (4, 4) of the crop
    origins: np.ndarray        # (H·W, 3) index space
    dirs: np.ndarray           # (H·W, 3) index-space images of world unit vectors
    dirs_world: np.ndarray     # (H·W, 3) world unit vectors
    t0: np.ndarray             # (H·W,) BU, segment inside the box [-1, n]
    t1: np.ndarray
    sun_depth: SunLattice      # D_sun (BU) on the sun's lattice (backends/sun_lattice.py)
    voxel_bu: float


def prepare_geometry(scene: Scene, cancel=None) -> Geometry:
    """Camera rays in index space, clipped to the box, and the sun-depth volume."""
    rho, i2w = crop_to_density(scene.volume)
    w2i = np.linalg.inv(i2w)
    L = w2i[:3, :3]
    o_w, d_w = scene.camera.rays()
    o_w, d_w = o_w.reshape(-1, 3), d_w.reshape(-1, 3)
    o_i = o_w @ L.T + w2i[:3, 3]
    d_i = d_w @ L.T
    t0, t1 = clip_to_box(o_i, d_i, rho.shape)
    D_sun = sun_depth_lattice(rho, L @ scene.sun.to_sun, cancel)
    return Geometry(rho, i2w, o_i, d_i, d_w, t0, t1, D_sun,
                    float(np.min(np.linalg.norm(i2w[:3, :3], axis=0))))


# --------------------------------------------------------------------------- driver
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
    n_paths = max(1, int(round(spp / win ** 2)))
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
        extra = {k: v for k, v in (("strata", strata[a:b]), ("sun_mis", cfg.sun_mis), ("view_step", step))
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
        if wins[j] > 1:
            multiple[j] = _filter_ms(multiple[j], guide, pixels, H, W, wins[j])
    tail_win = tail_window(cfg)
    if tail is not None and tail_win > 1:
        tail = np.stack([_filter_ms(t, guide, pixels, H, W, tail_win) for t in tail])
    timings["filter_s"] = time.perf_counter() - t
    ms_dtype = np.float16 if cfg.store_float16 else np.float32
    timings["total_s"] = time.perf_counter() - t_start

    peak_bytes = _peak_bytes(rho, cfg, S, G, K, tail_beta, P, n_paths) + D_sun.nbytes
    pre = Precomputed(
        height=H, width=W, pixels=pixels,
        t_c=prim["t_c"][cloud], cos_theta=(d_w[rays] @ (-sun.direction)).astype(np.float32),
        depth=prim["depth"][cloud], sigma=sigma, g=g,
        single=np.ascontiguousarray(prim["single"][:, cloud]),
        ambient=np.ascontiguousarray(prim["ambient"][:, cloud]),
        multiple=multiple.astype(ms_dtype), orders=orders,
        tail=None if tail is None else tail.astype(ms_dtype),
        tail_beta=tail_beta,
        meta={"backend": getattr(be, "name", str(be)), "k_max": k_max, "code_version": CODE_VERSION,
              "config": cfg.to_dict(), "spp": spp, "spp_auto": cfg.spp is None,
              "ms_scale_auto": config_ms_auto,
              "paths_per_pixel": n_paths, "effective_spp": n_paths * win ** 2,
              "ms_window": win, "order_windows": order_windows(cfg, orders),
              "tail_window": tail_window(cfg),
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
    import inspect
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
