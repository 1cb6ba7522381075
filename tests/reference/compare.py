"""Per-order images from a Precomputed, and the statistics used to compare them
with a Monte Carlo reference.

The model side uses core/model.py's own interpolation (the product's code path),
so a (g, σ) off the grid nodes also tests the look-up.
"""
from __future__ import annotations

import numpy as np

from cloud_inverse.core.model import compose as model


def _to_image(pre, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
    img = np.full(pre.height * pre.width, fill, dtype=np.float64)
    img[pre.pixels] = values
    return img.reshape(pre.height, pre.width)


def model_order_images(pre, sigma_t: float, g: float, beta: float, L_in: float = 1.0) -> dict:
    """{'tau': τ to the background (1 off the cloud), 1: single scattering,
    k: order k for k in pre.orders, 'tail': orders n_max+1..k_max (when held),
    'sun': everything lit by the sun (= the sum)}, each (H, W) float64, radiance
    for a grey sun of irradiance L_in and albedo beta."""
    si, sw = model.sigma_stencil(pre.sigma, np.array([sigma_t]))
    gi, gw = model.cubic_stencil(pre.g, np.array([g]))
    single = model.stencil_rows(pre.single, si, sw)[0]
    phase = model.hg_phase(pre.cos_theta.astype(np.float64), g)
    out = {"tau": _to_image(pre, np.exp(-sigma_t * pre.depth.astype(np.float64)), 1.0),
           1: _to_image(pre, L_in * beta * phase * single)}
    for j, k in enumerate(pre.orders):
        f = model.gs_lookup(pre.multiple[j], gi, gw, si, sw)[0]
        out[int(k)] = _to_image(pre, L_in * beta ** int(k) * f)
    if pre.tail is not None:
        b0, wb = model.tail_weights(pre, np.array([g]), np.array([sigma_t]), np.array([beta]))
        b1 = min(int(b0[0]) + 1, pre.tail_beta.size - 1)
        t = ((1 - wb[0]) * model.gs_lookup(pre.tail[b0[0]], gi, gw, si, sw)[0]
             + wb[0] * model.gs_lookup(pre.tail[b1], gi, gw, si, sw)[0])
        out["tail"] = _to_image(pre, L_in * t)
    # the product's own composition of everything the sun lights, for the total
    sun, _, _ = model.cloud_terms(pre, np.array([[L_in, g, sigma_t, beta, 0.0]]))
    out["sun"] = _to_image(pre, sun[0])
    return out


def term_stats(ref: np.ndarray, ref_err: np.ndarray, runs: list, mask: np.ndarray) -> dict:
    """Compare a reference image (with per-pixel standard error, pixels independent)
    with the mean of N ≥ 2 independent runs of ours (different seeds), over mask.

    rel_mean: mean(ours)/mean(ref) - 1; rel_mean_noise: its 1-σ noise, both sides
    (ours from the spread of the runs' means, which keeps the precompute's
    pixel-to-pixel correlation — its MS arrays are box-filtered — in the figure);
    rel_rmse: RMS(ours - ref)/mean(ref); rel_noise_ref / rel_noise_ours: RMS of each
    side's per-pixel standard error / mean(ref) (ours: sample variance over runs / N);
    z_rms: RMS(ours - ref) over the combined per-pixel noise (≈ 1 when the
    difference is all noise, > 1 with a bias).
    """
    runs = np.stack([r[mask] for r in runs])
    N = runs.shape[0]
    ours = runs.mean(axis=0)
    r = ref[mask]
    m = r.mean()
    d = ours - r
    var_ours = runs.var(axis=0, ddof=1) / N
    var_ref = ref_err[mask] ** 2
    n = int(mask.sum())
    mean_noise_ours = runs.mean(axis=1).std(ddof=1) / np.sqrt(N)
    mean_noise_ref = np.sqrt(var_ref.sum()) / n
    return {
        "pixels": n,
        "mean_ref": float(m),
        "mean_ours": float(ours.mean()),
        "rel_mean": float(ours.mean() / m - 1.0),
        "rel_mean_noise": float(np.hypot(mean_noise_ours, mean_noise_ref) / m),
        "rel_rmse": float(np.sqrt((d ** 2).mean()) / m),
        "rel_noise_ref": float(np.sqrt(var_ref.mean()) / m),
        "rel_noise_ours": float(np.sqrt(var_ours.mean()) / m),
        "rel_noise_one_run": float(np.sqrt(var_ours.mean() * N) / m),
        "z_rms": float(np.sqrt((d ** 2).mean() / max(var_ref.mean() + var_ours.mean(), 1e-300))),
    }


def format_stats(name: str, s: dict) -> str:
    return (f"{name:>8}: mean ref {s['mean_ref']:.4g} ours {s['mean_ours']:.4g} "
            f"({s['rel_mean']:+.2%} ± {s['rel_mean_noise']:.2%}); rel RMSE {s['rel_rmse']:.2%} "
            f"vs noise ref {s['rel_noise_ref']:.2%} ours {s['rel_noise_ours']:.2%} "
            f"(one run {s['rel_noise_one_run']:.2%}) "
            f"(z_rms {s['z_rms']:.2f}, {s['pixels']} px)")


_REF_CACHE: dict = {}


def run_comparison(scene, sigma_t: float, g: float, albedo: float, *, spp: int, n_runs: int = 2,
                   k_max: int = 32, backend: str = "numpy", seed: int = 1000, config: dict | None = None,
                   log=print) -> dict:
    """Render Mitsuba's per-order reference live and precompute n_runs times, then
    compare every term. Returns {term: term_stats dict} and logs one line per term
    with the wall times. config: extra PrecomputeConfig fields (choose sigma_max and
    g_range so that sigma_t and g sit on grid nodes)."""
    import time
    from cloud_inverse.core.precompute import PrecomputeConfig, precompute
    from . import mitsuba_ref as mr
    t = time.perf_counter()
    runs = [precompute(scene, PrecomputeConfig(seed=s, k_max=k_max, **(config or {})), backend=backend)
            for s in range(n_runs)]
    t_pre = (time.perf_counter() - t) / n_runs
    ours = [model_order_images(p, sigma_t, g, albedo) for p in runs]
    t = time.perf_counter()
    key = (scene.volume.content_hash(), scene.camera.camera_to_world.tobytes(), scene.camera.view_plane(),
           scene.camera.width, scene.camera.height, scene.sun.direction.tobytes(),
           sigma_t, g, albedo, spp, k_max, seed)
    import hashlib
    import os
    disk = os.environ.get("CLOUD_INVERSE_REF_CACHE")  # optional folder: keep live references
    fname = None
    if disk:
        h = hashlib.sha256(repr(key).encode()).hexdigest()[:16]
        fname = os.path.join(disk, f"mitsuba_ref_{h}.npz")
        if key not in _REF_CACHE and os.path.exists(fname):
            with np.load(fname, allow_pickle=False) as z:
                _REF_CACHE[key] = {k: (z[f"{i}_m"], z[f"{i}_e"]) for i, k in
                                   enumerate(["tau", 1, 2, 3, 4, (5, k_max), (1, k_max)])}
    if key not in _REF_CACHE:  # one reference serves several backends in a session
        tau = mr.transmittance(scene, sigma_t, spp=4 * spp, seed=seed + 7919)
        ref = {"tau": (tau, np.sqrt(np.maximum(tau * (1 - tau), 0.0) / (4 * spp)))}
        ref.update(mr.order_images(scene, sigma_t, albedo, g,
                                   orders=[1, 2, 3, 4, (5, k_max), (1, k_max)], spp=spp, seed=seed))
        _REF_CACHE[key] = ref
        if fname:
            os.makedirs(disk, exist_ok=True)
            np.savez_compressed(fname, **{f"{i}_{c}": ref[k][j] for i, k in enumerate(ref)
                                          for j, c in ((0, "m"), (1, "e"))})
    ref = _REF_CACHE[key]
    t_mi = time.perf_counter() - t
    mask = runs[0].mask()
    log(f"scene {scene.volume.name} {scene.volume.shape} at {scene.camera.width}×{scene.camera.height}, "
        f"σ_t={sigma_t} g={g} β={albedo}; Mitsuba {spp} spp in {t_mi:.0f} s; precompute "
        f"({backend}, {runs[0].meta['effective_spp']} spp, ms_scale {runs[0].meta['config']['ms_scale']}) "
        f"{t_pre:.1f} s per run × {n_runs}; {int(mask.sum())} cloud px")
    out = {}
    for rk, ok in [("tau", "tau"), (1, 1), (2, 2), (3, 3), (4, 4), ((5, k_max), "tail"), ((1, k_max), "sun")]:
        out[ok] = term_stats(ref[rk][0], ref[rk][1], [o[ok] for o in ours], mask)
        log(format_stats(str(ok), out[ok]))
    return out


def _box_exit(o, d, lo, hi):
    """(t0, t1) of rays o + t d (N, 3) inside the world AABB [lo, hi], t ≥ 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    t0 = np.nanmax(np.minimum(ta, tb), axis=-1).clip(0)
    t1 = np.nanmin(np.maximum(ta, tb), axis=-1)
    return t0, np.maximum(t1, t0)


def brute_force_single(scene, pixels, sigma_t: float, g: float, albedo: float,
                       n_view: int = 600, n_sun: int = 400) -> np.ndarray:
    """Single scattering at pixel centres with EXACT shadow rays: midpoint marching
    of the view ray's segment in the density's box (n_view steps) and, from every
    view sample, of its shadow ray to the box edge (n_sun steps), density trilinear
    with zero outside. Slow (tens of pixels) but free of any precomputed sun-depth
    volume; needs an axis-aligned volume.
    pixels: flat indices; returns (len(pixels),) radiance for a sun of irradiance 1.
    (Checked against Mitsuba on the thick blob: +0.1% ± 0.8% over 300 pixels.)"""
    from cloud_inverse.core.model.compose import hg_phase
    vol = scene.volume
    w2i = vol.world_to_index

    def dens(pw):
        return trilinear_zero_outside(vol.density, pw @ w2i[:3, :3].T + w2i[:3, 3])

    i2w = vol.index_to_world
    n = np.array(vol.shape, float)
    corners = np.array([[x, y, z] for x in (-1, n[0]) for y in (-1, n[1]) for z in (-1, n[2])])
    cw = corners @ i2w[:3, :3].T + i2w[:3, 3]
    lo, hi = cw.min(axis=0), cw.max(axis=0)  # the field's support (zero beyond)
    o, d = scene.camera.rays()
    o, d = o.reshape(-1, 3)[pixels], d.reshape(-1, 3)[pixels]
    t0, t1 = _box_exit(o, d, lo, hi)
    to_sun = scene.sun.to_sun
    frac_v = (np.arange(n_view) + 0.5) / n_view
    frac_s = (np.arange(n_sun) + 0.5) / n_sun
    out = np.zeros(len(pixels))
    for i in range(len(pixels)):
        dt = (t1[i] - t0[i]) / n_view
        P = o[i] + (t0[i] + frac_v * (t1[i] - t0[i]))[:, None] * d[i]
        r = dens(P)
        sel = r > 0
        if not sel.any():
            continue
        Dv = np.cumsum(r) * dt - 0.5 * r * dt
        _, L = _box_exit(P[sel], np.broadcast_to(to_sun, P[sel].shape), lo, hi)
        Q = P[sel][:, None, :] + (L[:, None] * frac_s[None, :])[..., None] * to_sun
        Ds = dens(Q.reshape(-1, 3)).reshape(sel.sum(), -1).sum(1) * (L / n_sun)
        out[i] = (sigma_t * r[sel] * np.exp(-sigma_t * (Dv[sel] + Ds))).sum() * dt
    return albedo * hg_phase(-(d @ scene.sun.direction), g) * out


def trilinear_zero_outside(density: np.ndarray, p_index: np.ndarray) -> np.ndarray:
    """Our Volume convention: trilinear of voxel-centred values, zero outside.
    density (nx, ny, nz); p_index (N, 3) index coordinates → (N,)."""
    pad = np.pad(density.astype(np.float64), 1)
    q = p_index + 1.0
    i0 = np.floor(q).astype(int)
    f = q - i0
    out = np.zeros(len(q))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = i0 + (dx, dy, dz)
                ok = np.all((idx >= 0) & (idx < pad.shape), axis=1)
                w = (np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1])
                     * np.where(dz, f[:, 2], 1 - f[:, 2]))
                v = np.zeros(len(q))
                v[ok] = pad[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
                out += w * v
    return out
