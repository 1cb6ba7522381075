"""NumPy backend: the reference implementation of the two precompute kernels.

Always available. All rays (or paths) of a chunk advance in lock step; arrays are
compacted as rays finish so work is proportional to the steps actually taken.
Semantics are documented in ``backends/__init__.py`` and the estimator in
``precompute.py``; this module only implements them.
"""
from __future__ import annotations

import numpy as np

from ...errors import Cancelled
from .sun_lattice import SunLattice

INV_4PI = 1.0 / (4.0 * np.pi)


class PaddedGrid:
    """Trilinear sampler of voxel-centred values, zero outside the grid.

    The array is padded with one zero layer below and two above each axis so that
    clamped coordinates never read past the end; sampling at index coordinate x
    (voxel i at x = i) is exact trilinear interpolation with zeros outside.
    """

    def __init__(self, a: np.ndarray):
        a = np.asarray(a, dtype=np.float32)
        n = np.array(a.shape)
        p = np.zeros(tuple(n + 3), np.float32)
        p[1:-2, 1:-2, 1:-2] = a
        self.flat = p.ravel()
        self.sx = np.int64(p.shape[1] * p.shape[2])
        self.sy = np.int64(p.shape[2])
        # highest padded coordinate that is clamped to: cell (n+1) has zeros on both corners
        self.hi = (n + 1).astype(np.float32)
        self.shape = tuple(int(s) for s in a.shape)

    def sample(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Values at index coordinates (float32 arrays of equal shape) → float32."""
        x = np.clip(x + np.float32(1.0), 0.0, self.hi[0], dtype=np.float32)
        y = np.clip(y + np.float32(1.0), 0.0, self.hi[1], dtype=np.float32)
        z = np.clip(z + np.float32(1.0), 0.0, self.hi[2], dtype=np.float32)
        i = x.astype(np.int64)
        j = y.astype(np.int64)
        k = z.astype(np.int64)
        fx = x - i
        fy = y - j
        fz = z - k
        b = i * self.sx + j * self.sy + k
        f = self.flat
        sx, sy = self.sx, self.sy
        c00 = f[b] + fz * (f[b + 1] - f[b])
        b1 = b + sy
        c01 = f[b1] + fz * (f[b1 + 1] - f[b1])
        b2 = b + sx
        c10 = f[b2] + fz * (f[b2 + 1] - f[b2])
        b3 = b2 + sy
        c11 = f[b3] + fz * (f[b3 + 1] - f[b3])
        c0 = c00 + fy * (c01 - c00)
        c1 = c10 + fy * (c11 - c10)
        return c0 + fx * (c1 - c0)


def box_exit(o: np.ndarray, d: np.ndarray, shape) -> np.ndarray:
    """Distance (BU) along o + t·d (index space) to the exit of the box [-1, n]^3,
    from a point inside it. o, d (R, 3) → (R,) float64, ≥ 0."""
    lo = -1.0
    hi = np.asarray(shape, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (lo - o) * inv
        tb = (hi - o) * inv
    tmax = np.where(d > 0, tb, np.where(d < 0, ta, np.inf))
    return np.maximum(np.min(tmax, axis=1), 0.0)


def hg_phase(cos_theta, g):
    """Henyey–Greenstein (1/sr), normalised over the sphere; cos = 1 forward."""
    denom = np.maximum(1.0 + g * g - 2.0 * g * cos_theta, 1e-12)
    return (1.0 - g * g) * INV_4PI / (denom * np.sqrt(denom))


def sample_hg_cos(g: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """cosθ distributed as HG(·, g) (cos = 1 forward), by inversion."""
    g = np.asarray(g, np.float64)
    small = np.abs(g) < 1e-4
    gs = np.where(small, 1.0, g)
    s = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * xi)
    c = (1.0 + gs * gs - s * s) / (2.0 * gs)
    return np.clip(np.where(small, 1.0 - 2.0 * xi, c), -1.0, 1.0)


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


def march_to_depth(grid: PaddedGrid, o, d, t_end, u, step, cancel=None):
    """Invert optical depth → distance along rays o + t·d (index space, t in BU).

    Marches each ray with steps of ``step`` BU from t = 0 (density constant within a
    step, at the step's midpoint: the same rule as march_primary) until ∫ρ dt
    reaches u or t reaches t_end. Returns (t_hit (R,) float64, hit (R,) bool).
    """
    R = o.shape[0]
    t_hit = np.zeros(R, np.float64)
    hit = np.zeros(R, bool)
    idx = np.arange(R)
    of = o.astype(np.float32)
    df = d.astype(np.float32)
    te = t_end.astype(np.float32)
    rem = u.astype(np.float32)               # optical depth still to travel
    t = np.zeros(R, np.float32)
    h = np.float32(step)
    it = 0
    while idx.size:
        it += 1
        if cancel is not None and it % 64 == 0 and cancel():
            raise Cancelled("precompute cancelled")
        hs = np.minimum(h, te - t)            # last step may be partial
        tm = t + np.float32(0.5) * hs
        rho = grid.sample(of[:, 0] + tm * df[:, 0], of[:, 1] + tm * df[:, 1],
                          of[:, 2] + tm * df[:, 2])
        du = rho * hs
        done = du >= rem
        if done.any():
            # hit inside this step: density is constant here, so t is linear in u
            th = t[done] + rem[done] / np.maximum(rho[done], 1e-30)
            t_hit[idx[done]] = th
            hit[idx[done]] = True
        rem = rem - du
        t = t + hs
        keep = ~done & (t < te)
        if not keep.all():
            idx, of, df, te, rem, t = idx[keep], of[keep], df[keep], te[keep], rem[keep], t[keep]
    return t_hit, hit


def march_depth(grid: PaddedGrid, o, d, t_end, step, cancel=None) -> np.ndarray:
    """∫ρ dt (BU) along o + t·d for t in [0, t_end], with march_to_depth's rule."""
    R = o.shape[0]
    out = np.zeros(R, np.float64)
    idx = np.arange(R)
    of, df = o.astype(np.float32), d.astype(np.float32)
    te = t_end.astype(np.float32)
    t = np.zeros(R, np.float32)
    acc = np.zeros(R, np.float32)
    h = np.float32(step)
    it = 0
    while idx.size:
        it += 1
        if cancel is not None and it % 64 == 0 and cancel():
            raise Cancelled("precompute cancelled")
        hs = np.minimum(h, te - t)
        tm = t + np.float32(0.5) * hs
        acc += grid.sample(of[:, 0] + tm * df[:, 0], of[:, 1] + tm * df[:, 1], of[:, 2] + tm * df[:, 2]) * hs
        t = t + hs
        keep = t < te
        if not keep.all():
            out[idx[~keep]] = acc[~keep]
            idx, of, df, te, t, acc = idx[keep], of[keep], df[keep], te[keep], t[keep], acc[keep]
    return out


_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser (uint64 → well-mixed uint64), elementwise, wrapping."""
    with np.errstate(over="ignore"):
        x = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
        x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
        x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
    return x ^ (x >> np.uint64(31))


def component_bases(R: int, n_paths: int, C: int, seed, strata=None, windows=None) -> np.ndarray:
    """First joint (g, σ) sampling component (R,) int64 in [0, C) of each ray's paths.

    Ray r's paths take components (base[r] + 0..n_paths-1) mod C, with
    base[r] = strata[r]·n_paths + offset(windows[r]) (strata None: 0). The offset
    is uniform on [0, C), drawn from (seed, window id) by a counter-based hash, so
    rays of one window share it (a window whose pixels hold strata 0..w²-1 covers
    the components evenly) while different windows get independent offsets: the
    component errors do not correlate across the image, and a ray's base does not
    depend on which other rays are in the call. windows None: every ray is its own
    window (independent per pixel; strata then only shift a uniform start). Measured
    at ms_scale 5 (issue 4): per-tile windows gave no lower filtered per-pixel noise
    than one window per ray, so precompute passes none. Shared by both backends so
    that they sample the same estimator. Marginally each path's component is
    uniform: the mixture weights stay exact.
    """
    if C <= 0 or R == 0:
        return np.zeros(R, np.int64)
    ent = (None if seed is None else np.atleast_1d(np.asarray(seed, dtype=np.int64)).tolist()
           if np.ndim(seed) else int(seed))
    k0, k1 = np.random.SeedSequence(ent, spawn_key=(0x5742,)).generate_state(2, np.uint64)
    wid = (np.arange(R, dtype=np.int64) if windows is None
           else np.asarray(windows, np.int64).reshape(R))
    h = _splitmix64(_splitmix64(wid.astype(np.uint64) ^ k0) ^ k1)
    # top 53 bits → uniform in [0, 1) → offset in [0, C) (bias ~ C·2^-53)
    off = np.minimum(((h >> np.uint64(11)).astype(np.float64) * 2.0 ** -53 * C).astype(np.int64), C - 1)
    base = off if strata is None else np.asarray(strata, np.int64).reshape(R) * int(n_paths) + off
    return base % C


class NumpyBackend:
    name = "numpy"

    def __init__(self, chunk_paths: int = 1 << 17, **_):
        self.chunk_paths = int(chunk_paths)
        self._grids: dict = {}

    def _cached(self, a: np.ndarray, make):
        """make(a), cached per array OBJECT: the cache holds the array itself, so its id
        cannot be reused by another array while cached. (Keying by id and data
        address alone, as before, returned a stale grid when a freed array's id and
        buffer were reused by a new one of the same shape — e.g. the next call's density
        landing where the last call's sun-depth volume was: the intermittent
        NumPy/OpenCL mismatch of tests/test_opencl_backend.py.) Arrays are not
        expected to change in place between calls."""
        key = (id(a), make)
        hit = self._grids.get(key)
        if hit is not None and hit[0] is a:
            return hit[1]
        if len(self._grids) > 4:
            self._grids.clear()
        out = make(a)
        self._grids[key] = (a, out)
        return out

    def _grid(self, a: np.ndarray) -> PaddedGrid:
        return self._cached(a, PaddedGrid)

    def _sun(self, sun_depth) -> SunLattice:
        """The sun depth as a SunLattice (a voxel-centred volume converted once)."""
        if isinstance(sun_depth, SunLattice):
            return sun_depth
        return self._cached(sun_depth, SunLattice.from_voxels)

    # ------------------------------------------------------------------ kernel 1
    def march_primary(self, density, sun_depth, origins, dirs, t0, t1, step, sigma, cancel=None):
        rho_g = self._grid(density)
        sun_l = self._sun(sun_depth)
        R = origins.shape[0]
        sig = np.asarray(sigma, np.float32)[:, None]          # (S, 1)
        S = sig.shape[0]
        single = np.zeros((S, R), np.float32)
        ambient = np.zeros((S, R), np.float32)
        depth = np.zeros(R, np.float32)
        t_c = np.asarray(t1, np.float32).copy()
        seen = np.zeros(R, bool)
        idx = np.arange(R)
        o = origins.astype(np.float32)
        d = dirs.astype(np.float32)
        t = np.asarray(t0, np.float32).copy()
        te = np.asarray(t1, np.float32).copy()
        Dv = np.zeros(R, np.float32)
        h = np.float32(step)
        zero_sig = sig[:, 0] == 0
        it = 0
        while idx.size:
            it += 1
            if cancel is not None and it % 32 == 0 and cancel():
                raise Cancelled("precompute cancelled")
            hs = np.minimum(h, te - t)
            tm = t + np.float32(0.5) * hs
            x, y, z = o[:, 0] + tm * d[:, 0], o[:, 1] + tm * d[:, 1], o[:, 2] + tm * d[:, 2]
            rho = rho_g.sample(x, y, z)
            pos = rho > 0
            if pos.any():
                first = pos & ~seen[idx]
                if first.any():
                    t_c[idx[first]] = t[first]
                    seen[idx[first]] = True
                # exact integral over the step with ρ constant: for each σ
                #   ∫ σρ e^{-σ(Dv+ρs)} ds = e^{-σDv} (1 - e^{-σρh})
                sel = np.nonzero(pos)[0]
                r = rho[sel]
                rh = r * hs[sel]
                Ds = sun_l.sample(x[sel], y[sel], z[sel], rho_g, r)
                ev = np.exp(-sig * Dv[sel])                      # (S, n)
                absorb = -np.expm1(-sig * rh)                    # 1 - e^{-σρh}
                ii = idx[sel]
                single[:, ii] += ev * np.exp(-sig * Ds) * absorb
                with np.errstate(divide="ignore", invalid="ignore"):
                    amb = np.where(zero_sig[:, None], rh, ev * absorb / sig)
                ambient[:, ii] += amb
                Dv[sel] += rh
            t = t + hs
            keep = t < te
            if not keep.all():
                gone = ~keep
                depth[idx[gone]] = Dv[gone]
                idx, o, d, t, te, Dv = idx[keep], o[keep], d[keep], t[keep], te[keep], Dv[keep]
        return {"t_c": t_c, "depth": depth, "single": single, "ambient": ambient}

    # ------------------------------------------------------------------ kernel 2
    def random_walk(self, density, sun_depth, origins, dirs, t0, t1, to_sun, sigma, g, orders,
                    n_paths, seed, cancel=None, progress=None, *, k_max=None, tail_beta=None,
                    step=None, linear=None, strata=None, sun_mis=False, windows=None, view_step=None):
        """See backends/__init__.py; estimator in precompute.py.

        Extra keywords: k_max (highest order walked, default max(orders)); tail_beta
        (B,) albedo nodes for the tail (orders max(orders)+1..k_max); step (BU) of
        the distance inversion (default 1 voxel); linear (3, 3) index→world linear
        map (None: index space is world up to a uniform scale, angles preserved);
        strata (R,) int: ray r's paths take the joint (g, σ) components
        strata[r]·N + 0..N-1 (mod G·M, plus a random offset per window), so rays
        averaged together later cover the components evenly (None: a random start
        per ray); windows (R,) int: the MS filter window (tile) of each ray: rays of
        one window share the offset, different windows draw independent ones
        (None: one window per ray; ``component_bases``);
        view_step (BU): step of the first segment, on the view ray (and of its optical
        depth Dv; default: step): its step lattice starts at the box face for every path
        of a ray, so a coarse step biases x_1 systematically (later segments start at
        random points); the precompute passes its primary step;
        sun_mis: 1/True also samples the last direction of every order from an HG
        lobe about the sun and combines both strategies by the balance heuristic
        (cuts the variance of peaked phase functions, g ≳ 0.6, at the cost of one
        more march); 2 continues that branch with a second sun-lobe direction,
        strategy C of the next order, three strategies under the balance heuristic
        (precompute.py; one more march per vertex).
        Returns multiple (K, G, S, R) float32, or (multiple, tail (B, G, S, R)) when
        tail_beta is given.
        """
        rho_g = self._grid(density)
        sun_l = self._sun(sun_depth)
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
        mis2 = int(sun_mis) >= 2                       # also strategy C (two sun-lobe directions)
        # sampling mixture: σ nodes > 0, every g node
        sig_mix = sigma[sigma > 0]
        M = sig_mix.size
        if M == 0:
            return multiple if tb is None else (multiple, tail)
        log_sig = np.full(S, -np.inf)
        log_sig[sigma > 0] = np.log(sigma[sigma > 0])
        log_mix = np.log(sig_mix)
        h = float(step) if step is not None else 1.0 / float(np.mean(np.linalg.norm(dirs, axis=1)))
        hv = float(view_step) if view_step is not None else h
        sun_w = np.asarray(to_sun, np.float64)
        sun_w = sun_w / np.linalg.norm(sun_w)
        sun_travel = -sun_w                            # light travels along this
        shape = density.shape
        order_slot = {k: j for j, k in enumerate(orders)}
        rays_per = max(1, self.chunk_paths // N)
        C = G * M                                      # joint (g, σ) sampling components
        log_hg_norm = np.log((1.0 - g * g) * INV_4PI)  # (G,)
        # first component of each ray's paths: stratified within a ray and across the
        # rays of one filter window (strata), with an independent random offset per
        # window, so component errors neither correlate across the image nor depend
        # on the chunking; uniform marginal, so the mixture weights below stay exact
        bases = component_bases(R, N, C, seed, strata, windows)
        for c0 in range(0, R, rays_per):
            c1 = min(R, c0 + rays_per)
            r = c1 - c0
            ray = np.repeat(np.arange(r), N)           # path → local ray (stays sorted)
            P = ray.size
            comp = (bases[c0:c1][ray] + np.tile(np.arange(N), r)) % C
            comp_g, comp_s = comp % G, comp // G
            rate = sig_mix[comp_s]
            gs = g[comp_g]
            w = dirs[c0:c1] @ A.T
            w /= np.linalg.norm(w, axis=1, keepdims=True)
            w = w[ray]                                 # walk direction (world unit)
            pos = origins[c0:c1][ray] + t0[c0:c1][ray, None] * dirs[c0:c1][ray]
            seg_end = (t1[c0:c1] - t0[c0:c1])[ray]
            d_idx = dirs[c0:c1][ray]
            # x_1 is forced onto the view segment: u_1 ~ Exp(σ_m) truncated to the
            # segment's optical depth Dv, so the path pdf gains 1/(1 - e^{-σ_m Dv})
            Dv_ray = march_depth(rho_g, origins[c0:c1] + t0[c0:c1, None] * dirs[c0:c1], dirs[c0:c1],
                                 t1[c0:c1] - t0[c0:c1], hv, cancel)
            Dv = Dv_ray[ray]
            U = np.zeros(P)                            # Σ optical depth per unit σ
            log_vg = np.zeros((P, G))                  # log Π HG(cos_i, g_j), max-normalised
            log_vg_prev = log_vg.copy()                # before the last direction
            w_prev = w.copy()                          # direction arriving at x_{k-1}
            cos_last = np.ones(P)                      # cos of the last sampled turn
            cos_last2 = np.ones(P)                     # ... and of the one before
            log_q = np.zeros((P, M))
            names = ("ray", "rate", "gs", "w", "pos", "U", "log_vg", "log_vg_prev", "w_prev",
                     "cos_last", "cos_last2", "d_idx", "seg_end", "Dv", "log_q")
            st = dict(ray=ray, rate=rate, gs=gs, w=w, pos=pos, U=U, log_vg=log_vg,
                      log_vg_prev=log_vg_prev, w_prev=w_prev, cos_last=cos_last, cos_last2=cos_last2, d_idx=d_idx,
                      seg_end=seg_end, Dv=Dv, log_q=log_q)

            def keep(mask):
                for nm in names:
                    st[nm] = st[nm][mask]

            def add(k, ray_, gw, U_, Ds, log_q_):
                Ua = U_[:, None]
                lm = k * log_mix[None] - sig_mix[None] * Ua - log_q_              # (n, M)
                lmm = lm.max(axis=1, keepdims=True)
                log_mean = lmm + np.log(np.exp(lm - lmm).mean(axis=1, keepdims=True))
                sw = np.exp(k * log_sig[None] - sigma[None] * (Ua + Ds[:, None]) - log_mean)
                contrib = _per_ray(ray_, gw, sw, r)                               # (r, G, S)
                if k in order_slot:
                    multiple[order_slot[k], :, :, c0:c1] += np.moveaxis(contrib / N, 0, -1)
                elif tb is not None:
                    # tail orders go through a small ring, folded into the albedo
                    # nodes by one matrix product per RING orders (one pass, not B)
                    ring[ring_k.__len__()] = contrib.reshape(r, -1)
                    ring_k.append(k)
                    if len(ring_k) == RING:
                        flush()

            RING = 8
            if tb is not None:
                ring = np.empty((RING, r, G * S), np.float32)
                ring_k = []
                tail_acc = np.zeros((tb.size, r * G * S), np.float32)

                def flush():
                    if ring_k:
                        coef = (tb[:, None] ** np.array(ring_k)[None, :] / N).astype(np.float32)
                        tail_acc[:] += coef @ ring[:len(ring_k)].reshape(len(ring_k), -1)
                        ring_k.clear()

            def sun_ds(x):
                x = x.astype(np.float32)
                return sun_l.sample(x[:, 0], x[:, 1], x[:, 2], rho_g).astype(np.float64)

            def want(k):
                return k >= 2 and (k in order_slot or (tb is not None and k > n_m))

            for k in range(1, k_top + 1):
                if cancel is not None and cancel():
                    raise Cancelled("precompute cancelled")
                if st["ray"].size == 0:
                    break
                wanted = want(k)
                # strategy C of order k+1 continues B's branch of order k: march it
                # whenever either needs it
                c_next = mis2 and k >= 2 and k < k_top and want(k + 1)
                if (wanted or c_next) and sun_mis:
                    # strategy B for the last direction: a lobe about the sun direction
                    n = st["ray"].size
                    wb = rotate_dirs(np.broadcast_to(sun_w, (n, 3)), sample_hg_cos(st["gs"], rng.random(n)),
                                     rng.random(n) * (2.0 * np.pi))
                    ub = rng.exponential(1.0, n) / st["rate"]
                    db = wb @ Ainv.T
                    thb, hb = march_to_depth(rho_g, st["pos"], db, box_exit(st["pos"], db, shape), ub, h, cancel)
                    if hb.any():
                        xb = st["pos"][hb] + thb[hb, None] * db[hb]
                        vprev = np.exp(st["log_vg_prev"][hb])
                        hg_turn = hg_phase(np.einsum("ij,ij->i", st["w_prev"][hb], wb[hb])[:, None], g[None])
                        hg_sun = hg_phase((wb[hb] @ sun_w)[:, None], g[None])
                        pa = (vprev * hg_turn).mean(axis=1, keepdims=True)
                        pb = (vprev * hg_sun).mean(axis=1, keepdims=True)
                        den = pa + pb
                        if mis2 and k >= 3:      # strategy C's density of this path
                            vpp = vprev / hg_phase(st["cos_last2"][hb][:, None], g[None])
                            den = den + (vpp * hg_phase((st["w_prev"][hb] @ sun_w)[:, None], g[None])
                                         * hg_sun).mean(axis=1, keepdims=True)
                        if wanted:
                            add(k, st["ray"][hb], vprev * hg_turn * hg_sun / den,
                                st["U"][hb] + ub[hb], sun_ds(xb), st["log_q"][hb])
                        if c_next:
                            # strategy C for order k+1: B's branch continues with a
                            # second direction about the sun (x_{k-1} → y1 → y2 → sun)
                            m_ = hb.sum()
                            v1 = wb[hb]
                            v2 = rotate_dirs(np.broadcast_to(sun_w, (m_, 3)),
                                             sample_hg_cos(st["gs"][hb], rng.random(m_)),
                                             rng.random(m_) * (2.0 * np.pi))
                            u2 = rng.exponential(1.0, m_) / st["rate"][hb]
                            d2 = v2 @ Ainv.T
                            th2, h2 = march_to_depth(rho_g, xb, d2, box_exit(xb, d2, shape), u2, h, cancel)
                            if h2.any():
                                y2 = xb[h2] + th2[h2, None] * d2[h2]
                                vp = vprev[h2]
                                h1 = hg_turn[h2]                                   # turn at x_{k-1}
                                h12 = hg_phase(np.einsum("ij,ij->i", v1[h2], v2[h2])[:, None], g[None])
                                hs2 = hg_phase((v2[h2] @ sun_w)[:, None], g[None])
                                hs1 = hg_sun[h2]                                   # v1 about the sun
                                den2 = ((vp * h1 * h12).mean(axis=1, keepdims=True)
                                        + (vp * h1 * hs2).mean(axis=1, keepdims=True)
                                        + (vp * hs1 * hs2).mean(axis=1, keepdims=True))
                                add(k + 1, st["ray"][hb][h2], vp * h1 * h12 * hs2 / den2,
                                    st["U"][hb][h2] + ub[hb][h2] + u2[h2], sun_ds(y2), st["log_q"][hb][h2])
                if k == 1:
                    rate_, Dv_ = st["rate"], st["Dv"]
                    q = -np.expm1(-rate_ * Dv_)
                    u = -np.log1p(-rng.random(rate_.size) * q) / np.where(rate_ > 0, rate_, 1.0)
                    u = np.minimum(u, Dv_ * (1 - 1e-6))
                    ok = Dv_ > 0
                    if not ok.all():
                        keep(ok)
                        u = u[ok]
                    st["log_q"] = np.log(-np.expm1(-sig_mix[None] * st["Dv"][:, None]))   # (n, M)
                else:
                    u = rng.exponential(1.0, st["ray"].size) / st["rate"]
                    st["d_idx"] = st["w"] @ Ainv.T
                    st["seg_end"] = box_exit(st["pos"], st["d_idx"], shape)
                th, hit = march_to_depth(rho_g, st["pos"], st["d_idx"], st["seg_end"], u, hv if k == 1 else h, cancel)
                if not hit.all():                      # escaped paths leave for good
                    keep(hit)
                    th, u = th[hit], u[hit]
                if st["ray"].size == 0:
                    break
                st["pos"] = st["pos"] + th[:, None] * st["d_idx"]
                st["U"] = st["U"] + u
                if wanted:
                    # strategy A: sun connection at the walk's own vertex x_k
                    vprev = np.exp(st["log_vg_prev"])
                    hg_turn = hg_phase(st["cos_last"][:, None], g[None])
                    hg_sun = hg_phase((st["w"] @ sun_w)[:, None], g[None])   # dot(sun dir, -w_in)
                    den = (vprev * hg_turn).mean(axis=1, keepdims=True)
                    if sun_mis:
                        den = den + (vprev * hg_sun).mean(axis=1, keepdims=True)
                    if mis2 and k >= 3:
                        vpp = vprev / hg_phase(st["cos_last2"][:, None], g[None])
                        den = den + (vpp * hg_phase((st["w_prev"] @ sun_w)[:, None], g[None])
                                     * hg_sun).mean(axis=1, keepdims=True)
                    add(k, st["ray"], vprev * hg_turn * hg_sun / den, st["U"], sun_ds(st["pos"]), st["log_q"])
                if k == k_top:
                    break
                # scatter: the path's own HG lobe about the walk direction
                n = st["ray"].size
                cos_t = sample_hg_cos(st["gs"], rng.random(n))
                st["w_prev"] = st["w"]
                st["w"] = rotate_dirs(st["w"], cos_t, rng.random(n) * (2.0 * np.pi))
                st["cos_last2"] = st["cos_last"]
                st["cos_last"] = cos_t
                st["log_vg_prev"] = st["log_vg"]
                denom = 1.0 + g * g - 2.0 * g * cos_t[:, None]
                lv = st["log_vg"] + (log_hg_norm - 1.5 * np.log(denom))
                st["log_vg"] = lv - lv.max(axis=1, keepdims=True)   # ratios only: keep in range
            if tb is not None:
                flush()
                tail[:, :, :, c0:c1] = tail_acc.reshape(tb.size, r, G, S).transpose(0, 2, 3, 1)
            if progress is not None:
                progress(c1 / R)
        return multiple if tb is None else (multiple, tail)


def _per_ray(ray: np.ndarray, gw: np.ndarray, sw: np.ndarray, r: int) -> np.ndarray:
    """Σ over paths of the same ray of outer(gw, sw): (r, G, S) float64.

    ray (n,) is non-decreasing (paths stay sorted by ray when compacted)."""
    G, S = gw.shape[1], sw.shape[1]
    out = np.zeros((r, G, S))
    if ray.size == 0:
        return out
    # one segmented matmul: paths of a ray are contiguous
    starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
    ends = np.r_[starts[1:], ray.size]
    counts = ends - starts
    cmax = int(counts.max())
    # pad into (rays_present, cmax, ·) so one batched matmul does the sums
    pos_in = np.arange(ray.size) - np.repeat(starts, counts)
    rows = np.repeat(np.arange(starts.size), counts)
    A = np.zeros((starts.size, cmax, G))
    B = np.zeros((starts.size, cmax, S))
    A[rows, pos_in] = gw
    B[rows, pos_in] = sw
    out[ray[starts]] = np.matmul(A.transpose(0, 2, 1), B)
    return out
