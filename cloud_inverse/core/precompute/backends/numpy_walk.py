"""The multiple-scattering estimator (eqs. 6–8) and its NumPy implementation, ``random_walk``.

``kernels.cl`` implements the same estimator on OpenCL devices. Let u = ∫ρ dt be the
optical depth per unit σ along a segment. The order-k term of a path x_1..x_k (x_1 on
the view ray, x_{k+1} the sun) is

    f^(k) = E[ Π_{i=1..k} σ e^{-σ u_i} / pdf(u_i) · Π_{i<k} p(cos_i, g)/pdf(ω_i)
               · p(cos_sun,k, g) · e^{-σ D_sun(x_k)} ]

(σ e^{-σu} du is exactly the σρτ dt of eq. 7). ONE set of paths per pixel serves
every (g, σ) node, by one-sample multiple importance sampling over the WHOLE path:
each path picks a σ node m (uniform over the M nodes with σ > 0) and a g node j
(uniform over the G nodes) once (its component, ``components.component_bases``),
then samples all its distances u_i ~ Exp(σ_m) and all its directions from HG(g_j)
about the current direction. The path's density is the mixture over (m, j), which
factorises and is known in closed form:

    pdf_u = (1/M) Σ_m σ_m^k e^{-σ_m U},  U = Σ_i u_i;
    pdf_ω = (1/G) Σ_j Π_{i<k} p(cos_i, g_j),

so the weight for node σ_s is σ_s^k e^{-σ_s U}/pdf_u and for node g_n is
Π p(cos_i, g_n)/pdf_ω — both bounded by M and G respectively AT EVERY ORDER (a
per-vertex mixture, by contrast, has weights bounded by M^k, whose variance blows
up at the high orders a thick cloud needs). Per path and order the contribution is
outer(g-vector, σ-vector); per pixel f^(k) = mean over paths (``numpy_tally``), each
path weighted N/(C·n_c) (n_c of the ray's N paths share its component: every
component's mean counts 1/C whatever N mod C, ``components.path_strata``). The paths
of one component stratify their random numbers (a rank-1 lattice on a random shift per
ray and dimension, ``components.stratified_uniforms``; each path's numbers are still
independent uniforms, so this changes the noise, not the expectation). The first
vertex is forced onto the view segment (u_1 drawn from Exp(σ_m) truncated to the
segment's optical depth D_v, a factor 1/(1 − e^{−σ_m D_v}) in the mixture density), so
no path is wasted on thin pixels; later segments end the path when the sampled u
exceeds the optical depth left to the box edge.

Peaked phase functions (g ≳ 0.6) make the sun connection p(cos_sun, g) spiky: a walk
rarely turns towards the sun. So each order is sampled by up to three strategies:

* A (``_strategy_a``): the sun connection at the walk's own vertex x_k;
* B (``_strategy_b``, sun_mis ≥ 1): the last direction drawn from the path's HG lobe
  about the sun instead (one extra march per vertex, a dead-end branch);
* C (``_strategy_c``, sun_mis = 2): B's branch goes on for one more vertex with a
  second direction drawn about the sun, for order k+1 (x_{k-1} → y_1 → y_2 → sun).
  A peaked phase function seen against the sun needs one large turn early and small
  ones after it; A and B find such paths only by luck (heavy-tailed weights), C
  samples them directly.

All are combined by the balance heuristic, f/(p_A + p_B + p_C) with p_A = mean_j
Π_{i<k} p(cos_i, g_j), p_B the same prefix times p(cos_sun, g_j) and p_C =
prefix·p(ω_{k-2}·sun)·p(ω_{k-1}·sun) (``_mis_density``). Noise and cost of each level:
docs/design-notes.md. The same walks continue to k_max; orders above the held ones are
folded into the tail's albedo nodes (``numpy_tally.Tally``).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ...errors import Cancelled
from ...phase import INV_4PI, hg_phase, sample_hg_cos
from ..box import box_exit
from .components import (STREAM_A, STREAM_B, STREAM_C, component_bases, path_strata, strat_table,
                         stratified_uniforms)
from .numpy_march import PaddedGrid, march_depth, march_to_depth
from .numpy_tally import Tally
from .sun_lattice import SunLattice


def rotate_dirs(w: np.ndarray, cos_t: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit vectors at angle acos(cos_t) from unit vectors w (R, 3), azimuth phi."""
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    # orthonormal basis around w (Duff et al. 2017, branchless)
    sgn = np.where(w[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sgn + w[:, 2])
    b = w[:, 0] * w[:, 1] * a
    t1 = np.stack([1.0 + sgn * w[:, 0] ** 2 * a, sgn * b, -sgn * w[:, 0]], axis=1)
    t2 = np.stack([b, sgn + w[:, 1] ** 2 * a, -w[:, 1]], axis=1)
    cp, sp = np.cos(phi) * sin_t, np.sin(phi) * sin_t
    out = t1 * cp[:, None] + t2 * sp[:, None] + w * cos_t[:, None]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


@dataclass
class _Walk:
    """What every path of a call shares: the volume, the nodes and their mixture, the
    sun, the index↔world maps (A: index → world, Ainv: world → index), the steps (BU)
    and the random stream."""

    rho_g: PaddedGrid
    sun_l: SunLattice
    shape: tuple
    sigma: np.ndarray           # (S,) σ nodes
    g: np.ndarray               # (G,) g nodes
    sig_mix: np.ndarray         # (M,) the σ nodes > 0: the distance mixture
    log_sig: np.ndarray         # (S,) log σ (−inf at σ = 0)
    log_mix: np.ndarray         # (M,)
    log_hg_norm: np.ndarray     # (G,) log((1 − g²)/4π)
    sun_w: np.ndarray           # (3,) world unit vector towards the sun
    Ainv: np.ndarray            # (3, 3)
    h: float                    # step of the walk's segments
    hv: float                   # step of the first segment, on the view ray
    sun_mis: int
    rng: np.random.Generator
    cancel: object
    n_rays: int = 0             # rays of the chunk being walked (the random shifts per ray)
    strat: np.ndarray | None = None  # components.strat_table of the call

    @property
    def mis2(self) -> bool:     # strategy C too
        return int(self.sun_mis) >= 2

    def uniforms(self, p: "_Paths", k: int, stream: int, lane: int, sel=None) -> np.ndarray:
        """One lane of the stratified random numbers (``components.stratified_uniforms``)
        of dimension (order k, stream) for the paths p (sel: a subset of them, an index
        or mask): uniforms in (0, 1], a fresh random shift per ray of the chunk; without
        ``strat`` (stratify False) independent uniforms."""
        n = p.ray.size if sel is None else int(np.count_nonzero(sel) if np.asarray(sel).dtype == bool
                                                else np.size(sel))
        if self.strat is None:                  # not stratified: independent uniforms in (0, 1]
            return 1.0 - self.rng.random(n)
        shift = self.rng.integers(0, 1 << 32, size=self.n_rays, dtype=np.uint64)
        ray, cpos, j, extra = ((p.ray, p.cpos, p.j, p.extra) if sel is None
                               else (p.ray[sel], p.cpos[sel], p.j[sel], p.extra[sel]))
        tab = self.strat[k, stream, :, lane]
        return stratified_uniforms(shift[ray], cpos, j, int(tab[0]), np.where(extra, tab[2], tab[1]))

    def sun_depth(self, x: np.ndarray) -> np.ndarray:
        """D_sun (n,) float64 at index points x (n, 3)."""
        x = x.astype(np.float32)
        return self.sun_l.sample(x[:, 0], x[:, 1], x[:, 2], self.rho_g).astype(np.float64)

    def march(self, start, d_idx, u):
        """(end points of the segments that reach optical depth u inside the box, hit)."""
        th, hit = march_to_depth(self.rho_g, start, d_idx, box_exit(start, d_idx, self.shape), u, self.h,
                                 self.cancel)
        return start[hit] + th[hit, None] * d_idx[hit], hit


@dataclass
class _Paths:
    """The live paths of one chunk of rays, compacted as they end (``keep``)."""

    ray: np.ndarray             # (n,) local ray of each path, non-decreasing
    rate: np.ndarray            # (n,) σ_m of the path's component
    gs: np.ndarray              # (n,) g_j of the path's component
    w: np.ndarray               # (n, 3) walk direction (world unit)
    pos: np.ndarray             # (n, 3) current vertex (index space)
    U: np.ndarray               # (n,) Σ optical depth per unit σ
    log_vg: np.ndarray          # (n, G) log Π HG(cos_i, g_j), max-normalised
    log_vg_prev: np.ndarray     # (n, G) the same before the last direction
    w_prev: np.ndarray          # (n, 3) direction arriving at x_{k-1}
    cos_last: np.ndarray        # (n,) cos of the last sampled turn
    cos_last2: np.ndarray       # (n,) ... and of the one before
    d_idx: np.ndarray           # (n, 3) index-space image of w
    seg_end: np.ndarray         # (n,) BU to the end of the current segment
    Dv: np.ndarray              # (n,) optical depth of the view segment
    log_q: np.ndarray           # (n, M) log(1 − e^{−σ_m Dv}): the truncation of u_1
    cpos: np.ndarray            # (n,) uint32 place of the path's component (components.path_strata)
    j: np.ndarray               # (n,) uint32 its index among the paths of that component
    extra: np.ndarray           # (n,) bool: that component has ⌊N/C⌋ + 1 paths
    pw: np.ndarray              # (n,) its weight N/(C·n_c)

    def keep(self, mask) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name)[mask])


def _start_paths(W: _Walk, A, origins, dirs, t0, t1, base, N: int, C: int) -> _Paths:
    """N paths per ray (r rays: origins, dirs (r, 3), t0, t1 (r,)) at the box face,
    components (base + 0..N-1) mod C."""
    r, G = origins.shape[0], W.g.size
    ray = np.repeat(np.arange(r), N)                    # path → local ray (stays sorted)
    P = ray.size
    comp = (base[ray] + np.tile(np.arange(N), r)) % C
    cpos, jrep, extra, pw = (np.tile(a, r) for a in path_strata(N, C))
    comp_g, comp_s = comp % G, comp // G
    w = dirs @ A.T
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w = w[ray]
    Dv_ray = march_depth(W.rho_g, origins + t0[:, None] * dirs, dirs, t1 - t0, W.hv, W.cancel)
    return _Paths(ray=ray, rate=W.sig_mix[comp_s], gs=W.g[comp_g], w=w,
                  pos=origins[ray] + t0[ray, None] * dirs[ray], U=np.zeros(P), log_vg=np.zeros((P, G)),
                  log_vg_prev=np.zeros((P, G)), w_prev=w.copy(), cos_last=np.ones(P), cos_last2=np.ones(P),
                  d_idx=dirs[ray], seg_end=(t1 - t0)[ray], Dv=Dv_ray[ray], log_q=np.zeros((P, W.sig_mix.size)),
                  cpos=cpos, j=jrep, extra=extra, pw=pw)


def _mis_density(W: _Walk, k: int, vprev, hg_turn, hg_sun, cos_last2, w_prev) -> np.ndarray:
    """Balance-heuristic denominator (n, 1) of an order-k sample whose last direction
    turned by hg_turn (n, G) and meets the sun at hg_sun (n, G): the mean over the g
    nodes of the densities of A, and of B and C where sun_mis has them. vprev (n, G):
    Π p(cos_i, g_j) before the last turn; cos_last2, w_prev: the turn before it and the
    direction arriving at x_{k-1}."""
    den = (vprev * hg_turn).mean(axis=1, keepdims=True)
    if W.sun_mis:
        den = den + (vprev * hg_sun).mean(axis=1, keepdims=True)
    if W.mis2 and k >= 3:
        vpp = vprev / hg_phase(cos_last2[:, None], W.g[None])
        den = den + (vpp * hg_phase((w_prev @ W.sun_w)[:, None], W.g[None]) * hg_sun).mean(axis=1, keepdims=True)
    return den


def _sun_lobe_segment(W: _Walk, start, gs, rate, p: _Paths, k: int, stream: int, sel=None):
    """A direction drawn from HG(gs) about the sun and a distance u ~ Exp(rate), marched
    from start (n, 3), with the random numbers of (order k, stream) of the paths p[sel]:
    (direction (n, 3) world, u (n,), end points, hit (n,) bool)."""
    n = start.shape[0]
    v = rotate_dirs(np.broadcast_to(W.sun_w, (n, 3)), sample_hg_cos(gs, W.uniforms(p, k, stream, 0, sel)),
                    W.uniforms(p, k, stream, 1, sel) * (2.0 * np.pi))
    u = -np.log(W.uniforms(p, k, stream, 2, sel)) / rate
    end, hit = W.march(start, v @ W.Ainv.T, u)
    return v, u, end, hit


@dataclass
class _Branch:
    """B's dead-end branch from x_{k-1}: what strategy C continues from."""

    hit: np.ndarray             # (n,) bool: the paths whose branch stayed in the box
    y1: np.ndarray              # (h, 3) its vertex (index space)
    v1: np.ndarray              # (h, 3) its direction (world)
    u1: np.ndarray              # (n,) its optical depth
    vprev: np.ndarray           # (h, G) Π p(cos_i, g_j) before the turn at x_{k-1}
    hg_turn: np.ndarray         # (h, G) p(w_prev·v1, g_j)
    hg_sun: np.ndarray          # (h, G) p(v1·sun, g_j)


def _strategy_b(W: _Walk, p: _Paths, k: int, tally: Tally | None) -> _Branch | None:
    """Strategy B: the direction leaving x_{k-1} drawn from the path's HG lobe about the
    sun; adds its order-k sample to tally (None: only the branch, for C). None when no
    branch stays in the box."""
    wb, ub, xb, hb = _sun_lobe_segment(W, p.pos, p.gs, p.rate, p, k, STREAM_B)
    if not hb.any():
        return None
    g = W.g[None]
    vprev = np.exp(p.log_vg_prev[hb])
    hg_turn = hg_phase(np.einsum("ij,ij->i", p.w_prev[hb], wb[hb])[:, None], g)
    hg_sun = hg_phase((wb[hb] @ W.sun_w)[:, None], g)
    if tally is not None:
        den = _mis_density(W, k, vprev, hg_turn, hg_sun, p.cos_last2[hb], p.w_prev[hb])
        tally.add(k, p.ray[hb], vprev * hg_turn * hg_sun * (p.pw[hb] / den[:, 0])[:, None], p.U[hb] + ub[hb],
                  W.sun_depth(xb), p.log_q[hb])
    return _Branch(hit=hb, y1=xb, v1=wb[hb], u1=ub, vprev=vprev, hg_turn=hg_turn, hg_sun=hg_sun)


def _strategy_c(W: _Walk, p: _Paths, k: int, tally: Tally, b: _Branch) -> None:
    """Strategy C for order k+1: B's branch continues from y1 with a second direction
    about the sun (x_{k-1} → y1 → y2 → sun), under the three strategies' balance heuristic."""
    hb = b.hit
    v2, u2, y2, h2 = _sun_lobe_segment(W, b.y1, p.gs[hb], p.rate[hb], p, k, STREAM_C, hb)
    if not h2.any():
        return
    g = W.g[None]
    vp = b.vprev[h2]
    h1 = b.hg_turn[h2]                                   # turn at x_{k-1}
    h12 = hg_phase(np.einsum("ij,ij->i", b.v1[h2], v2[h2])[:, None], g)
    hs2 = hg_phase((v2[h2] @ W.sun_w)[:, None], g)
    hs1 = b.hg_sun[h2]                                   # v1 about the sun
    den2 = ((vp * h1 * h12).mean(axis=1, keepdims=True)
            + (vp * h1 * hs2).mean(axis=1, keepdims=True)
            + (vp * hs1 * hs2).mean(axis=1, keepdims=True))
    tally.add(k + 1, p.ray[hb][h2], vp * h1 * h12 * hs2 * (p.pw[hb][h2] / den2[:, 0])[:, None],
              p.U[hb][h2] + b.u1[hb][h2] + u2[h2], W.sun_depth(y2), p.log_q[hb][h2])


def _advance(W: _Walk, p: _Paths, k: int) -> bool:
    """Move every path to its vertex x_k: u_1 on the view segment (Exp(σ_m) truncated to
    Dv; paths of rays with Dv = 0 end), later u ~ Exp(σ_m) along the walk direction;
    paths that leave the box end. False when none is left."""
    if k == 1:
        rate_, Dv_ = p.rate, p.Dv
        q = -np.expm1(-rate_ * Dv_)
        u = -np.log1p(-(1.0 - W.uniforms(p, 1, STREAM_A, 0)) * q) / np.where(rate_ > 0, rate_, 1.0)
        u = np.minimum(u, Dv_ * (1 - 1e-6))
        ok = Dv_ > 0
        if not ok.all():
            p.keep(ok)
            u = u[ok]
        p.log_q = np.log(-np.expm1(-W.sig_mix[None] * p.Dv[:, None]))       # (n, M)
    else:
        u = -np.log(W.uniforms(p, k, STREAM_A, 0)) / p.rate
        p.d_idx = p.w @ W.Ainv.T
        p.seg_end = box_exit(p.pos, p.d_idx, W.shape)
    th, hit = march_to_depth(W.rho_g, p.pos, p.d_idx, p.seg_end, u, W.hv if k == 1 else W.h, W.cancel)
    if not hit.all():                                   # escaped paths leave for good
        p.keep(hit)
        th, u = th[hit], u[hit]
    if p.ray.size == 0:
        return False
    p.pos = p.pos + th[:, None] * p.d_idx
    p.U = p.U + u
    return True


def _strategy_a(W: _Walk, p: _Paths, k: int, tally: Tally) -> None:
    """Strategy A: the sun connection at the walk's own vertex x_k."""
    g = W.g[None]
    vprev = np.exp(p.log_vg_prev)
    hg_turn = hg_phase(p.cos_last[:, None], g)
    hg_sun = hg_phase((p.w @ W.sun_w)[:, None], g)       # dot(sun dir, -w_in)
    den = _mis_density(W, k, vprev, hg_turn, hg_sun, p.cos_last2, p.w_prev)
    tally.add(k, p.ray, vprev * hg_turn * hg_sun * (p.pw / den[:, 0])[:, None], p.U, W.sun_depth(p.pos), p.log_q)


def _scatter(W: _Walk, p: _Paths, k: int) -> None:
    """The next direction (leaving x_k) from the path's own HG lobe about the walk direction."""
    cos_t = sample_hg_cos(p.gs, W.uniforms(p, k, STREAM_A, 1))
    p.w_prev = p.w
    p.w = rotate_dirs(p.w, cos_t, W.uniforms(p, k, STREAM_A, 2) * (2.0 * np.pi))
    p.cos_last2 = p.cos_last
    p.cos_last = cos_t
    p.log_vg_prev = p.log_vg
    denom = 1.0 + W.g * W.g - 2.0 * W.g * cos_t[:, None]
    lv = p.log_vg + (W.log_hg_norm - 1.5 * np.log(denom))
    p.log_vg = lv - lv.max(axis=1, keepdims=True)       # ratios only: keep in range


def _walk_chunk(W: _Walk, p: _Paths, tally: Tally, k_top: int, want) -> None:
    """Orders 1..k_top of one chunk's paths; want(k): whether order k is tallied."""
    for k in range(1, k_top + 1):
        if W.cancel is not None and W.cancel():
            raise Cancelled("precompute cancelled")
        if p.ray.size == 0:
            break
        wanted = want(k)
        # strategy C of order k+1 continues B's branch of order k: march it
        # whenever either needs it
        c_next = W.mis2 and k >= 2 and k < k_top and want(k + 1)
        if (wanted or c_next) and W.sun_mis:
            branch = _strategy_b(W, p, k, tally if wanted else None)
            if c_next and branch is not None:
                _strategy_c(W, p, k, tally, branch)
        if not _advance(W, p, k):
            break
        if wanted:
            _strategy_a(W, p, k, tally)
        if k == k_top:
            break
        _scatter(W, p, k)


def random_walk(rho_g: PaddedGrid, sun_l: SunLattice, shape, origins, dirs, t0, t1, to_sun, sigma, g,
                orders, n_paths, seed, cancel=None, progress=None, *, k_max=None, tail_beta=None,
                step=None, linear=None, strata=None, sun_mis=False, windows=None, view_step=None,
                stratify=False,
                chunk_paths: int = 1 << 17):
    """``backends/__init__.py``'s random_walk (arguments and keywords as there) on the
    density sampler rho_g of a grid of ``shape`` and its sun lattice sun_l, in chunks of
    about chunk_paths paths. Returns multiple (K, G, S, R) float32, or (multiple, tail
    (B, G, S, R)) when tail_beta is given."""
    orders = [int(k) for k in np.atleast_1d(orders)]
    n_m = max(orders) if orders else 1
    k_top = int(k_max) if k_max is not None else n_m
    k_top = max(k_top, n_m)
    sigma = np.asarray(sigma, np.float64)
    g = np.asarray(g, np.float64)
    S, G, K = sigma.size, g.size, len(orders)
    tb = None if tail_beta is None else np.asarray(tail_beta, np.float64)
    R = origins.shape[0]
    N = int(n_paths)
    multiple = np.zeros((K, G, S, R), np.float32)
    tail = None if tb is None else np.zeros((tb.size, G, S, R), np.float32)
    if R == 0 or N == 0 or K + (0 if tb is None else 1) == 0:
        return multiple if tb is None else (multiple, tail)
    if linear is None:
        # angles are preserved: world directions = normalised index directions
        A = np.eye(3)
        iscale = float(np.mean(np.linalg.norm(dirs, axis=1)))
        Ainv = np.eye(3) * iscale
    else:
        A = np.asarray(linear, np.float64)        # index → world
        Ainv = np.linalg.inv(A)                   # world → index
    rng = np.random.default_rng(seed)
    # sampling mixture: σ nodes > 0, every g node
    sig_mix = sigma[sigma > 0]
    M = sig_mix.size
    if M == 0:
        return multiple if tb is None else (multiple, tail)
    log_sig = np.full(S, -np.inf)
    log_sig[sigma > 0] = np.log(sigma[sigma > 0])
    h = float(step) if step is not None else 1.0 / float(np.mean(np.linalg.norm(dirs, axis=1)))
    sun_w = np.asarray(to_sun, np.float64)
    W = _Walk(rho_g=rho_g, sun_l=sun_l, shape=shape, sigma=sigma, g=g, sig_mix=sig_mix, log_sig=log_sig,
              log_mix=np.log(sig_mix), log_hg_norm=np.log((1.0 - g * g) * INV_4PI),
              sun_w=sun_w / np.linalg.norm(sun_w), Ainv=Ainv, h=h,
              hv=float(view_step) if view_step is not None else h, sun_mis=sun_mis, rng=rng, cancel=cancel)
    order_slot = {k: j for j, k in enumerate(orders)}
    rays_per = max(1, int(chunk_paths) // N)
    C = G * M                                      # joint (g, σ) sampling components
    # first component of each ray's paths: stratified within a ray and across the
    # rays of one filter window (strata), with an independent random offset per
    # window, so component errors neither correlate across the image nor depend
    # on the chunking; uniform marginal, so the mixture weights stay exact
    bases = component_bases(R, N, C, seed, strata, windows)
    W.strat = strat_table(k_top, N, C) if stratify else None

    def want(k):
        return k >= 2 and (k in order_slot or (tb is not None and k > n_m))

    for c0 in range(0, R, rays_per):
        c1 = min(R, c0 + rays_per)
        W.n_rays = c1 - c0
        p = _start_paths(W, A, origins[c0:c1], dirs[c0:c1], t0[c0:c1], t1[c0:c1], bases[c0:c1], N, C)
        tally = Tally(W, multiple, c0, c1, order_slot, N, tb)
        _walk_chunk(W, p, tally, k_top, want)
        if tb is not None:
            tail[:, :, :, c0:c1] = tally.tail()
        if progress is not None:
            progress(c1 / R)
    return multiple if tb is None else (multiple, tail)
