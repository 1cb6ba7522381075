"""Multiple-scattering estimator: an independent analog walk in the analytic sphere,
reweighting unbiasedness (mixture over nodes vs a plain walk at exactly that node),
the tail being the β-weighted sum of the same orders, symmetry, and HG sampling."""
import numpy as np
import pytest

from cloud_inverse.core.phase import hg_phase, sample_hg_cos
from cloud_inverse.core.precompute.backends.numpy_backend import NumpyBackend
from cloud_inverse.core.precompute import PrecomputeConfig, precompute, prepare_geometry

from helpers_volumes import analog_sphere_walk, sphere_scene

SIGMA = np.linspace(0.0, 2.0, 5)
G = np.linspace(0.0, 0.9, 4)
ORDERS = [2, 3, 4]


@pytest.fixture(scope="module")
def sphere():
    sc = sphere_scene(width=12, height=12)
    return sc, prepare_geometry(sc)


def _walk(sc, geo, pix, sigma, g, n, seeds, **kw):
    kw.setdefault("sun_mis", 2)
    be = NumpyBackend()
    runs = [be.random_walk(geo.density, geo.sun_depth, geo.origins[pix], geo.dirs[pix], geo.t0[pix],
                           geo.t1[pix], sc.sun.to_sun, sigma, g, ORDERS, n, s,
                           linear=geo.index_to_world[:3, :3], **kw) for s in seeds]
    return np.stack(runs)                               # (seeds, K, G, S, R)


PIX = [5 * 12 + 5, 4 * 12 + 6, 2 * 12 + 6]


@pytest.mark.parametrize("gi,si,mis", [(1, 2, 2), (3, 3, 2), (3, 3, 1), (0, 1, 0)])
def test_orders_match_independent_analog_walk(sphere, gi, si, mis):
    sc, geo = sphere
    ours = _walk(sc, geo, PIX, SIGMA, G, 3000, seeds=range(4), sun_mis=mis)[:, :, gi, si, :].mean(axis=-1)  # (seeds, K)
    for j, k in enumerate(ORDERS):
        refs = [analog_sphere_walk(sc, p, SIGMA[si], G[gi], ORDERS, 12000, seed=10 + i)[k] for i, p in enumerate(PIX)]
        ref = np.mean([r[0] for r in refs])
        se_ref = np.sqrt(np.sum([r[1] ** 2 for r in refs])) / len(PIX)
        se_ours = ours[:, j].std(ddof=1) / 2.0
        assert abs(ours[:, j].mean() - ref) < 4.0 * np.hypot(se_ref, se_ours) + 0.005 * ref, (k, ours[:, j], ref)


def test_reweighted_mixture_matches_plain_walk_at_node(sphere):
    sc, geo = sphere
    gi, si = 2, 3
    mix = _walk(sc, geo, PIX, SIGMA, G, 3000, seeds=range(4))[:, :, gi, si].mean(axis=-1)
    plain = _walk(sc, geo, PIX, SIGMA[si:si + 1], G[gi:gi + 1], 1500, seeds=range(100, 104))[:, :, 0, 0].mean(axis=-1)
    se = np.hypot(mix.std(axis=0, ddof=1), plain.std(axis=0, ddof=1)) / 2.0
    assert np.all(np.abs(mix.mean(0) - plain.mean(0)) < 4.0 * se + 1e-3 * plain.mean(0)), (mix, plain)
    # per-path weights are bounded (by M·G): the mixture's spread is not wild
    assert np.all(mix.std(axis=0) < 0.25 * mix.mean(axis=0))


def test_tail_is_beta_weighted_sum_of_the_same_walks(sphere):
    sc, geo = sphere
    be = NumpyBackend()
    args = (geo.density, geo.sun_depth, geo.origins[PIX], geo.dirs[PIX], geo.t0[PIX], geo.t1[PIX],
            sc.sun.to_sun, SIGMA, G)
    beta = np.array([0.0, 0.5, 0.9, 1.0])
    per = be.random_walk(*args, list(range(2, 9)), 500, 7, linear=geo.index_to_world[:3, :3])
    m, tail = be.random_walk(*args, ORDERS, 500, 7, k_max=8, tail_beta=beta, linear=geo.index_to_world[:3, :3])
    np.testing.assert_allclose(m, per[:3], rtol=1e-5, atol=1e-9)
    want = np.einsum("bk,kgsr->bgsr", beta[:, None] ** np.arange(5, 9)[None], per[3:])
    np.testing.assert_allclose(tail, want, rtol=1e-4, atol=1e-8)
    assert np.all(per >= 0) and np.all(per[:, :, 0] == 0)      # σ = 0: no scattering


def test_symmetric_scene_gives_symmetric_multiple_scattering():
    # sun straight behind the camera, centred sphere: the image is mirror-symmetric
    sc = sphere_scene(width=16, height=16, sun_dir=(0.0, 0.0, -1.0))
    pre = precompute(sc, PrecomputeConfig.paper(sigma_max=2.0, n_sigma=3, n_g=1, spp=256, ms_scale=1, seed=3),
                     backend="numpy")
    img = np.zeros((pre.multiple.shape[0], 2, 256))
    img[..., pre.pixels] = pre.multiple[:, 0, 1:].astype(float)      # g = 0, σ = 1, 2
    img = img.reshape(-1, 16, 16)
    left, right = img[:, :, :8].sum(axis=(1, 2)), img[:, :, 8:].sum(axis=(1, 2))
    top, bottom = img[:, :8].sum(axis=(1, 2)), img[:, 8:].sum(axis=(1, 2))
    np.testing.assert_allclose(left, right, rtol=0.04)
    np.testing.assert_allclose(top, bottom, rtol=0.04)
    # orders fall off monotonically in this thin-ish sphere at σ = 1
    assert img[0].sum() > img[2].sum() > img[4].sum() > 0


@pytest.mark.parametrize("g", [0.0, 0.3, 0.85, -0.5])
def test_hg_sampling_matches_the_phase_function(g):
    rng = np.random.default_rng(0)
    c = sample_hg_cos(np.full(200000, g), rng.random(200000))
    assert abs(c.mean() - g) < 0.005                                 # <cos θ> = g, 1 = forward
    hist, edges = np.histogram(c, bins=20, range=(-1, 1), density=True)
    mid = 0.5 * (edges[1:] + edges[:-1])
    if g < 0.8:
        np.testing.assert_allclose(hist, 2 * np.pi * hg_phase(mid, g), rtol=0.06)


def test_energy_furnace_all_orders_average_over_sun_directions():
    """Energy: with albedo 1, lighting averaged over every sun direction is a
    uniform environment of radiance E/4π, and a non-absorbing medium in it looks
    exactly like it: τ_b/4π + <Σ_k L_k>_sun = 1/4π, so single + all orders averaged
    over the sphere of sun directions must equal (1 − e^{−σ·depth})/4π."""
    from cloud_inverse.core.scene import Sun
    sigma, g = np.array([0.0, 0.6, 1.2]), np.array([0.0, 0.5])
    n_dir = 32
    i = np.arange(n_dir) + 0.5
    z = 1 - 2 * i / n_dir
    phi = np.pi * (1 + 5 ** 0.5) * i
    suns = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    be = NumpyBackend()
    pix = [40, 42, 22]                                   # centre, right of it, above it
    acc = 0.0
    for j, l in enumerate(suns):
        sc = sphere_scene(n=32, radius=1.2, width=9, height=9, lens_mm=900.0)
        sc.sun = Sun(-l)
        geo = prepare_geometry(sc)
        a = (geo.density, geo.sun_depth, geo.origins[pix], geo.dirs[pix], geo.t0[pix], geo.t1[pix])
        prim = be.march_primary(*a, 0.05, sigma)
        m, tail = be.random_walk(*a, sc.sun.to_sun, sigma, g, ORDERS, 300, j, k_max=16, tail_beta=[1.0],
                                 linear=geo.index_to_world[:3, :3], sun_mis=True)
        cos = geo.dirs_world[pix] @ -sc.sun.direction
        single = hg_phase(cos[None, :], g[:, None])[:, None, :] * prim["single"][None]
        acc = acc + single + m.sum(axis=0) + tail[0]
    want = (1 - np.exp(-sigma[:, None] * prim["depth"][None])) / (4 * np.pi)
    np.testing.assert_allclose((acc / n_dir)[:, 1:], np.broadcast_to(want[1:], (2, 2, 3)), rtol=0.03)


def test_auto_sample_count_follows_the_backend():
    """spp=None ('auto') takes the backend's count (more paths where the walk is
    faster), records it in meta, and resolved() gives it to a cache key."""
    from cloud_inverse.core.precompute import backends
    from cloud_inverse.core.precompute import AUTO_SPP, auto_spp
    from cloud_inverse.core.precompute.config import paths_per_pixel
    sc = sphere_scene(width=6, height=6)
    cfg = PrecomputeConfig(sigma_max=2.0, n_sigma=2, n_g=2, n_m=2, k_max=3, tail_beta=(0.5, 1.0), seed=1)
    assert cfg.spp is None and cfg.to_dict()["spp"] is None
    for name in backends.available():
        be = backends.get(name)
        pre = precompute(sc, cfg, backend=be)
        want = AUTO_SPP["opencl-gpu" if getattr(be, "is_gpu", False) else name]
        assert auto_spp(be) == want and pre.meta["spp"] == want and pre.meta["spp_auto"]
        # a small cloud walks the reference cloud's paths (config.paths_per_pixel)
        assert pre.meta["paths_per_pixel"] == paths_per_pixel(want, pre.meta["ms_window"], pre.n_pixels, True)
        assert pre.meta["paths_per_pixel"] > round(want / pre.meta["ms_window"] ** 2)
        assert cfg.resolved(be).spp == want and cfg.resolved(be).to_dict() != cfg.to_dict()
        assert np.all(np.isfinite(pre.multiple.astype(float))) and pre.multiple.max() > 0
    assert AUTO_SPP["opencl"] > AUTO_SPP["numpy"]
    fixed = PrecomputeConfig(spp=64)
    assert fixed.resolved("numpy") is fixed


def test_auto_ms_window_follows_the_cloud_size():
    """ms_scale None: the MS filter window scales with the cloud's linear size in
    pixels (its bias is set by the window relative to the cloud), odd, MS_WINDOW_REF
    at the bench case's pixel count; and precompute records the window it used."""
    from cloud_inverse.core.precompute import MS_REF_PIXELS, MS_WINDOW_REF, auto_ms_scale
    assert auto_ms_scale(MS_REF_PIXELS) == MS_WINDOW_REF
    ws = [auto_ms_scale(n) for n in (0, 50, 1380, 3460, MS_REF_PIXELS, 4 * MS_REF_PIXELS)]
    assert all(w % 2 == 1 for w in ws) and ws == sorted(ws) and ws[0] == 1 and ws[-1] > MS_WINDOW_REF
    sc = sphere_scene(width=6, height=6)
    pre = precompute(sc, PrecomputeConfig(sigma_max=2.0, n_sigma=2, n_g=2, n_m=2, k_max=None, spp=9, seed=1))
    assert pre.meta["ms_scale_auto"] and pre.meta["ms_window"] == auto_ms_scale(pre.n_pixels) == 1
    assert pre.meta["config"]["ms_scale"] == 1 and pre.meta["order_windows"] == [1]


# ---- sampling components: stratified per window, independent across windows ----------
def test_component_bases_stratify_windows_and_decorrelate_them():
    from cloud_inverse.core.precompute.backends.components import component_bases
    win, N, C = 2, 4, 16                              # a 2×2 window's 4 rays × 4 paths = C
    H = W = 20
    pix = np.arange(H * W)
    strata = ((pix // W) % win) * win + (pix % W) % win
    windows = (pix // W // win) * (W // win) + (pix % W) // win
    base = component_bases(pix.size, N, C, [3, 0], strata, windows)
    comps = (base[:, None] + np.arange(N)) % C        # (R, N)
    for w in np.unique(windows):                      # every window covers each component once
        assert np.array_equal(np.sort(comps[windows == w].ravel()), np.arange(C))
    # offsets (component of stratum 0) are independent across windows: all values appear
    off = base[strata == 0]
    counts = np.bincount(off, minlength=C)
    assert counts.min() > 0 and counts.max() < 0.3 * off.size, counts
    # a ray's base depends on (seed, window, stratum) only, not on the other rays of the call
    sub = slice(37, 123)
    np.testing.assert_array_equal(component_bases(86, N, C, [3, 0], strata[sub], windows[sub]), base[sub])
    assert not np.array_equal(component_bases(pix.size, N, C, [4, 0], strata, windows), base)
    # no windows: one window per ray, so the strata alone no longer tie rays together
    solo = component_bases(pix.size, N, C, 3, np.zeros_like(pix))
    assert np.unique(solo).size == C


def test_path_strata_weight_every_component_evenly():
    """Any N ≥ C paths per ray: the weights N/(C·n_c) give each component the same total
    weight N/C, and the weights average 1 (the plain mean when C divides N)."""
    from cloud_inverse.core.precompute.backends.components import path_strata
    for N, C in ((333, 165), (200, 165), (330, 165), (64, 9), (7, 7)):
        c, j, extra, pw = path_strata(N, C)
        tot = np.bincount(c, weights=pw, minlength=C)
        np.testing.assert_allclose(tot, N / C)
        assert np.isclose(pw.mean(), 1.0)
        nc = np.bincount(c, minlength=C)
        assert np.array_equal(nc[c], N // C + extra) and np.array_equal(j, np.arange(N) // C)
        if N % C == 0:
            np.testing.assert_allclose(pw, 1.0)
    c, j, extra, pw = path_strata(100, 165)            # N < C: unweighted (the offsets average)
    np.testing.assert_allclose(pw, 1.0)


def test_stratified_uniforms_are_uniform_and_spread_a_components_paths():
    """Each path's numbers are uniform over rays (the random shift), the two paths of a
    component lie 1/2 apart in every dimension, and n_c paths form a lattice of n_c
    distinct strata."""
    from cloud_inverse.core.precompute.backends.components import (path_strata, strat_table,
                                                                   stratified_uniforms)
    rng = np.random.default_rng(0)
    R, C = 4000, 165
    for N in (333, 330, 1000, 7 * 165):
        c, j, extra, _ = path_strata(N, C)
        tab = strat_table(6, N, C)
        for k, st, lane in ((1, 0, 0), (1, 0, 2), (4, 1, 1), (6, 2, 2)):
            shift = rng.integers(0, 1 << 32, size=R, dtype=np.uint64)
            a, steps = int(tab[k, st, 0, lane]), np.where(extra, tab[k, st, 2, lane], tab[k, st, 1, lane])
            u = stratified_uniforms(np.repeat(shift, N), np.tile(c, R), np.tile(j, R), a,
                                    np.tile(steps, R)).reshape(R, N)
            assert u.min() > 0 and u.max() <= 1
            # every path: uniform over the rays (deciles within 5 sigma of R/10)
            for p in (0, 1, N - 1):
                counts = np.bincount(np.minimum((u[:, p] * 10).astype(int), 9), minlength=10)
                assert np.all(np.abs(counts - R / 10) < 5 * np.sqrt(R / 10)), (N, k, p, counts)
            # the paths of one component: n_c distinct strata of 1/n_c
            for comp in (0, C - 1):
                cols = np.flatnonzero(c == comp)
                frac = np.sort((u[:, cols] - u[:, cols[:1]]) % 1.0, axis=1)
                want = np.arange(cols.size) / cols.size
                np.testing.assert_allclose(frac, np.broadcast_to(want, frac.shape), atol=1e-6)


def _image_mean_noise(backend, sc, geo, n_seeds, **kw):
    """(relative std over seeds of the image mean, the same expected if the pixels
    were independent: sqrt(Σ_p var_p)/P), pooled over g and σ > 0, per order."""
    pix = np.flatnonzero(geo.t1 > geo.t0)
    a = (geo.density, geo.sun_depth, geo.origins[pix], geo.dirs[pix], geo.t0[pix], geo.t1[pix],
         sc.sun.to_sun, SIGMA, G, [2, 3])
    x = np.stack([backend.random_walk(*a, 6, [s, 0], linear=geo.index_to_world[:3, :3], **kw)
                  for s in range(n_seeds)])[:, :, :, 1:].astype(np.float64).mean((2, 3))   # (seeds, K, P)
    keep = x.mean((0, 1)) > 0                          # pixels the walk reaches
    x = x[..., keep]
    img = x.mean(-1)                                   # (seeds, K)
    expect = np.sqrt(x.var(0, ddof=1).sum(-1)) / x.shape[-1]
    return img.std(0, ddof=1) / img.mean(0), expect / img.mean(0), x.shape[-1]


def test_image_mean_noise_is_that_of_independent_pixels():
    """ms_scale = 1 (every pixel stratum 0, 6 paths < 16 components): the run-to-run
    noise of the image mean must be the per-pixel noise / sqrt(P), not the noise of
    one shared choice of components. Sharing one offset across the image (windows = 0
    everywhere) must fail the same test, so the test has the power to see the defect."""
    sc = sphere_scene(width=20, height=20)
    geo = prepare_geometry(sc)
    be = NumpyBackend()
    n = int((geo.t1 > geo.t0).sum())
    rel, expect, P = _image_mean_noise(be, sc, geo, 10, strata=np.zeros(n, int), sun_mis=2)
    assert P > 200
    # 10 seeds: the std ratio of independent pixels is < 1.7 with p ≈ 0.998
    assert np.all(rel < 1.7 * expect), (rel, expect)
    shared, expect_s, _ = _image_mean_noise(be, sc, geo, 10, strata=np.zeros(n, int),
                                            windows=np.zeros(n, int), sun_mis=2)
    assert np.all(shared > 3.0 * expect_s), (shared, expect_s)      # measured ≈ 9×


def test_a_firefly_does_not_become_a_square():
    """One pixel with 50× the MS of a uniform cloud: capped at FIREFLY_CAP × its window's
    mean before the window mean, so its 7×7 square is 10 % brighter than the rest, not
    twice as bright, and the image's total is kept (the capped light spread over it)."""
    from cloud_inverse.core.precompute import ms_filter
    H = W = 21
    pixels = np.arange(H * W)
    ms = np.ones((1, 1, H * W), np.float32)
    ms[0, 0, 10 * W + 10] = 50.0
    guide = np.ones((1, H * W), np.float32)
    out = ms_filter.filter_ms(ms, guide, pixels, H, W, 7)[0, 0].reshape(H, W)
    assert np.isclose(out.sum(), ms.sum(), rtol=1e-5)
    square = out[7:14, 7:14]
    assert square.max() / np.median(out) < 1.15, square.max() / np.median(out)
    monkey = ms_filter.FIREFLY_CAP
    try:
        ms_filter.FIREFLY_CAP = 0.0
        plain = ms_filter.filter_ms(ms, guide, pixels, H, W, 7)[0, 0].reshape(H, W)
    finally:
        ms_filter.FIREFLY_CAP = monkey
    assert plain[7:14, 7:14].max() / np.median(plain) > 1.9


def test_tail_window_and_guide():
    """The tail's window: the orders' unless tail_window (odd, never below the orders');
    its ratio filter follows ∫ρτ by default, or the filtered order 2 of the same (g, σ)
    node (tail_guide='order2'): the held orders unchanged, each (g, σ) image's total kept."""
    from cloud_inverse.core.precompute import tail_window
    from cloud_inverse.core.errors import CloudInverseError
    assert tail_window(PrecomputeConfig(ms_scale=3)) == 3
    assert tail_window(PrecomputeConfig(ms_scale=1, tail_window=5)) == 1
    assert tail_window(PrecomputeConfig(ms_scale=3, tail_window=5)) == 5
    assert tail_window(PrecomputeConfig(ms_scale=5, tail_window=3)) == 5
    assert PrecomputeConfig().tail_guide == "ambient"
    with pytest.raises(CloudInverseError):
        PrecomputeConfig(tail_guide="sky").validate()
    sc = sphere_scene(width=12, height=12)
    base = dict(sigma_max=2.0, n_sigma=3, n_g=2, n_m=2, k_max=4, tail_beta=(0.5, 1.0), spp=36, ms_scale=3,
                seed=2, store_float16=False)
    new = precompute(sc, PrecomputeConfig(tail_guide="order2", tail_window=5, **base))
    old = precompute(sc, PrecomputeConfig(**base))
    assert new.meta["tail_window"] == 5 and new.meta["tail_guide"] == "order2"
    assert old.meta["tail_window"] == 3 and old.meta["tail_guide"] == "ambient"
    np.testing.assert_array_equal(new.multiple, old.multiple)       # the held orders unchanged
    np.testing.assert_allclose(new.tail.sum(-1), old.tail.sum(-1), rtol=1e-4, atol=1e-9)
    assert not np.allclose(new.tail, old.tail)


def test_filter_takes_a_guide_per_g_node():
    """ms_filter.filter_ms: a (G, S, P) guide that repeats one (S, P) guide filters as it;
    a per-g guide filters each g node relative to its own guide."""
    from cloud_inverse.core.precompute import ms_filter
    rng = np.random.default_rng(4)
    H, W, G_, S_ = 9, 11, 3, 2
    pixels = np.flatnonzero(rng.random(H * W) < 0.8)
    P = pixels.size
    ms = rng.random((G_, S_, P)).astype(np.float32)
    guide = (0.5 + rng.random((S_, P))).astype(np.float32)
    one = ms_filter.filter_ms(ms, guide, pixels, H, W, 3)
    rep = ms_filter.filter_ms(ms, np.broadcast_to(guide, (G_, S_, P)).copy(), pixels, H, W, 3)
    np.testing.assert_allclose(rep, one, rtol=1e-6)
    per_g = (0.5 + rng.random((G_, S_, P))).astype(np.float32)
    out = ms_filter.filter_ms_g(ms, per_g, pixels, H, W, [3, 5, 3])
    for j, w in enumerate([3, 5, 3]):
        np.testing.assert_allclose(out[j], ms_filter.filter_ms(ms[j:j + 1], per_g[j], pixels, H, W, w)[0], rtol=1e-6)


def test_filter_of_a_stack_is_the_filter_of_each_table():
    """filter_ms_g of (B, G, S, P) (the tail's albedo nodes at once) equals it per table."""
    from cloud_inverse.core.precompute import ms_filter
    rng = np.random.default_rng(5)
    H, W = 8, 10
    pixels = np.flatnonzero(rng.random(H * W) < 0.85)
    P = pixels.size
    ms = rng.random((4, 3, 2, P)).astype(np.float32)
    ms[1, 2, 1, 3] = 40.0                               # a firefly: the cap acts too
    for guide in ((0.5 + rng.random((2, P))).astype(np.float32), (0.5 + rng.random((3, 2, P))).astype(np.float32)):
        out = ms_filter.filter_ms_g(ms, guide, pixels, H, W, [3, 5, 3])
        for b in range(4):
            np.testing.assert_array_equal(out[b], ms_filter.filter_ms_g(ms[b], guide, pixels, H, W, [3, 5, 3]))


def test_box_filter_of_many_channels_is_that_of_each_channel():
    """More channels than one cv2 call takes (ms_filter='box' filters all G·S at once):
    each channel as if filtered alone, bit for bit."""
    from cloud_inverse.core.precompute.ms_filter import CV_CHANNELS, box_filter_masked
    rng = np.random.default_rng(5)
    H, W = 30, 40
    pixels = np.flatnonzero(rng.random((H, W)) < 0.7)
    vals = rng.random((2 * CV_CHANNELS + 7, pixels.size)).astype(np.float32)
    out = box_filter_masked(vals, pixels, H, W, 3)
    for c in (0, CV_CHANNELS - 1, CV_CHANNELS, 2 * CV_CHANNELS + 6):
        assert np.array_equal(out[c], box_filter_masked(vals[c:c + 1], pixels, H, W, 3)[0])


def test_to_dtype_is_astype_bit_for_bit():
    """ms_filter.to_dtype (cv2's float16 conversion where cv2 is there) gives NumPy's bits:
    half subnormals, ties to even, overflow, inf, NaN and signed zeros included."""
    from cloud_inverse.core.precompute import ms_filter
    rng = np.random.default_rng(3)
    edge = np.array([0.0, -0.0, 2.0 ** -24, 2.0 ** -25, 3 * 2.0 ** -26, 2.0 ** -14, 65504.0, 65520.0, 1e6,
                     -1e6, np.inf, -np.inf, np.nan, 1.0 + 2.0 ** -11, 1.0 + 3 * 2.0 ** -11], np.float32)
    a = np.concatenate([edge, (rng.standard_normal(5000) * 1e-5).astype(np.float32),
                        (rng.standard_normal(5000) * 1e3).astype(np.float32), rng.gamma(0.3, 1e-3, 5000).astype(np.float32)])
    for x in (a, a.reshape(3, -1)[:, 1:], a[:15008].reshape(4, 2, -1)):
        with np.errstate(over="ignore"):
            want = x.astype(np.float16)
        got = ms_filter.to_dtype(x, np.float16)
        assert got.shape == want.shape and got.dtype == np.float16
        np.testing.assert_array_equal(got.view(np.uint16), want.view(np.uint16))
    assert ms_filter.to_dtype(a, np.float32) is a


def test_filter_blocks_and_threads_do_not_change_the_result(monkeypatch):
    """The ratio filter's channel blocks and the stack's threads leave every bit alone."""
    from cloud_inverse.core.precompute import ms_filter
    rng = np.random.default_rng(6)
    H, W = 9, 11
    pixels = np.flatnonzero(rng.random(H * W) < 0.8)
    P = pixels.size
    ms = rng.gamma(0.5, 1e-3, (3, 4, 5, P)).astype(np.float32)
    ms[2, 1, 3, 4] = 2.0                                # a firefly
    guide = (0.5 + rng.random((5, P))).astype(np.float32)
    monkeypatch.setattr(ms_filter, "RATIO_BLOCK", 10 ** 6)
    monkeypatch.setattr(ms_filter, "STACK_THREADS", 1)
    want = ms_filter.filter_ms_g(ms, guide, pixels, H, W, [3, 3, 5, 3], np.float16)
    for block, threads in ((3, 1), (7, 4), (1, 2)):
        monkeypatch.setattr(ms_filter, "RATIO_BLOCK", block)
        monkeypatch.setattr(ms_filter, "STACK_THREADS", threads)
        got = ms_filter.filter_ms_g(ms, guide, pixels, H, W, [3, 3, 5, 3], np.float16)
        np.testing.assert_array_equal(got.view(np.uint16), want.view(np.uint16))


def test_a_small_cloud_walks_the_reference_clouds_paths_with_the_automatic_count():
    from cloud_inverse.core.precompute import MS_REF_PIXELS, PrecomputeConfig
    from cloud_inverse.core.precompute.config import MAX_PATH_BOOST, paths_per_pixel
    base = round(3000 / 9)
    assert paths_per_pixel(3000, 3, MS_REF_PIXELS, True) == base          # the reference itself
    half = paths_per_pixel(3000, 3, MS_REF_PIXELS // 2, True)
    assert abs(half * (MS_REF_PIXELS // 2) - base * MS_REF_PIXELS) <= MS_REF_PIXELS // 2   # the same walks
    assert paths_per_pixel(3000, 3, 100, True) == MAX_PATH_BOOST * base   # capped
    assert paths_per_pixel(3000, 1, 2000, True) == 3000                   # unfiltered: already more
    assert paths_per_pixel(3000, 5, 10 * MS_REF_PIXELS, True) == 120      # larger: never fewer
    assert paths_per_pixel(3000, 3, 100, False) == base                   # an explicit count is kept
    # the automatic count turns it on; an explicit one does not
    assert PrecomputeConfig().resolved("numpy").small_cloud_paths
    assert not PrecomputeConfig(spp=64).resolved("numpy").small_cloud_paths


def test_an_automatic_count_on_a_small_cloud_walks_more_paths_per_pixel():
    from cloud_inverse.core.io import procedural
    sc = procedural.default_scene(shape=(24, 16, 24), width=48, height=36)
    cfg = dict(n_sigma=2, n_g=2, n_m=2, k_max=3, tail_beta=(0.5, 1.0), ms_scale=3)
    auto = precompute(sc, PrecomputeConfig(**cfg), backend="numpy")
    fixed = precompute(sc, PrecomputeConfig(spp=500, **cfg), backend="numpy")
    assert fixed.meta["paths_per_pixel"] == round(500 / 9)
    assert auto.meta["paths_per_pixel"] == 4 * fixed.meta["paths_per_pixel"], auto.meta


def test_the_path_factor_multiplies_the_walks_and_keeps_the_default_cache_key():
    """path_factor F walks F× the paths per pixel the count rules give (an explicit spp's
    too), and says so in meta; at 1 the config's dict, hence its cache key, is what it was
    before the field existed; anything but a whole number from 1 to 64 is refused."""
    from cloud_inverse.core.errors import CloudInverseError
    sc = sphere_scene(width=6, height=6)
    kw = dict(sigma_max=2.0, n_sigma=2, n_g=2, n_m=2, k_max=3, tail_beta=(0.5, 1.0), seed=1, spp=36, ms_scale=1)
    one = precompute(sc, PrecomputeConfig(**kw), backend="numpy")
    four = precompute(sc, PrecomputeConfig(path_factor=4, **kw), backend="numpy")
    assert (one.meta["paths_per_pixel"], four.meta["paths_per_pixel"]) == (36, 144)
    assert (one.meta["path_factor"], four.meta["path_factor"]) == (1, 4)
    # more paths, the same estimate: the sun-lit MS agrees within its noise
    assert abs(four.multiple.astype(float).sum() / one.multiple.astype(float).sum() - 1) < 0.1
    assert "path_factor" not in PrecomputeConfig().to_dict()
    assert PrecomputeConfig(path_factor=4).to_dict()["path_factor"] == 4
    for bad in (0, 65, 1.5):
        with pytest.raises(CloudInverseError, match="path_factor"):
            PrecomputeConfig(path_factor=bad).validate()



def test_the_tail_between_albedo_nodes_matches_an_exact_node():
    """A dense sphere's tail walked at the default albedo nodes and at three more (0.6,
    0.93, 0.975): read from the default nodes alone (model.tail_weights), the summed
    tail at those albedos is the one walked there to 0.4 % above β 0.9 and 1.5 % at 0.6
    (measured ≤ 0.28 % and 1.1 %), where the chord between the nodes is too bright by
    at least 3× as much (measured 0.3–4.6 % and 10–16 %)."""
    import dataclasses
    from cloud_inverse.core.model import compose as model
    from cloud_inverse.core.precompute.config import DEFAULT_TAIL_BETA
    held = (0.6, 0.93, 0.975)
    nodes = tuple(sorted(DEFAULT_TAIL_BETA + held))
    sc = sphere_scene(width=12, height=12)
    pre = precompute(sc, PrecomputeConfig(sigma_max=4.0, n_sigma=3, n_g=2, spp=64, ms_scale=1, seed=4,
                                          tail_beta=nodes, store_float16=False), backend="numpy")
    keep = [i for i, b in enumerate(nodes) if b not in held]
    part = dataclasses.replace(pre, tail=pre.tail[keep], tail_beta=pre.tail_beta[keep])
    for beta in held:
        j = nodes.index(beta)
        for gi in range(pre.g.size):
            for si in range(1, pre.sigma.size):
                want = pre.tail[j, gi, si].sum(dtype=np.float64)
                b0, w = model.tail_weights(part, part.g[[gi]], part.sigma[[si]], np.array([beta]))
                t0, t1 = (part.tail[b, gi, si].sum(dtype=np.float64) for b in (b0[0], b0[0] + 1))
                got = (1 - w[0]) * t0 + w[0] * t1
                wl = (beta - part.tail_beta[b0[0]]) / (part.tail_beta[b0[0] + 1] - part.tail_beta[b0[0]])
                chord = (1 - wl) * t0 + wl * t1
                assert abs(got / want - 1) < (0.004 if beta > 0.9 else 0.015), (beta, gi, si, got / want)
                assert chord / want - 1 > 3 * abs(got / want - 1), (beta, gi, si, chord / want, got / want)



def _slab_disc(H=61, radius=25.0):
    """A disc of cloud pixels in an H×H image over a flat slab (∫ρτ 1 everywhere) →
    (pixels (P,), px to the silhouette (P,), ∫ρτ (1, P))."""
    yy, xx = np.mgrid[:H, :H]
    r = np.hypot(yy - H // 2, xx - H // 2)
    pixels = np.flatnonzero(r < radius)
    return pixels, (radius - r).ravel()[pixels], np.ones((1, pixels.size), np.float32)


def test_wide_windows_follow_the_low_g_light_at_the_silhouette():
    """filter_ms_g's wide_guide: where multiple scattering falls off towards the
    silhouette faster than ∫ρτ (its ratio to ∫ρτ 0.4 at the edge, 1 inside; every g
    node alike), a 7 px window relative to ∫ρτ ('ambient') moves light onto the edge; relative
    to the low-g node's light over the same window ('low_g') the error is smaller, and
    smaller still with that node over the narrow window ('low_g_narrow'). Nodes at the
    narrowest window are filtered as before, each (g, σ) image's total is kept, and each
    stack entry (the tail's albedo nodes) follows its own reference."""
    from cloud_inverse.core.precompute import ms_filter
    H = 61
    pixels, d, _ = _slab_disc(H)
    ambient = (1 - np.exp(-(d + 0.5) / 2.0)).astype(np.float32)[None]      # thinner at the edge
    shape = ambient[0] * (1 - 0.6 * np.exp(-d / 4.0))
    ms = np.stack([c * shape for c in (1.0, 2.0, 3.0)]).astype(np.float32)[:, None, :]   # (G 3, S 1, P)
    windows = [3, 3, 7]
    out = {k: ms_filter.filter_ms_g(ms, ambient, pixels, H, H, windows, wide_guide=k)
           for k in ("ambient", "low_g", "low_g_narrow")}
    err = {}
    for k, o in out.items():
        np.testing.assert_array_equal(o[:2], out["ambient"][:2])
        np.testing.assert_allclose(o.sum(-1), ms.sum(-1), rtol=1e-5)
        err[k] = float(np.mean(np.abs(o[2, 0] / ms[2, 0] - 1)))
    # mean |error| over the cloud: 5.2 %, 3.1 %, 1.2 % when written
    assert err["low_g_narrow"] < 0.35 * err["ambient"] and err["low_g"] < 0.7 * err["ambient"], err
    stack = np.stack([ms, 0.5 * ms])
    for k in ("low_g", "low_g_narrow"):
        st = ms_filter.filter_ms_g(stack, ambient, pixels, H, H, windows, wide_guide=k)
        np.testing.assert_allclose(st[1], 0.5 * st[0], rtol=1e-5)


def test_the_low_g_guide_brings_the_wide_windows_noise_not_the_narrow_ones():
    """Flat MS with independent per-pixel noise at every g node: relative to the low-g node
    filtered over the wide window ('low_g') the wide node's noise stays near the ∫ρτ
    guide's (the reference is as quiet as the node's own window mean), while the
    narrow-window reference ('low_g_narrow') passes on its 3 px noise (std 0.036 / 0.040 /
    0.091 when written)."""
    from cloud_inverse.core.precompute import ms_filter
    H = 61
    pixels, d, ambient = _slab_disc(H)
    rng = np.random.default_rng(11)
    ms = (1 + 0.3 * rng.standard_normal((3, 1, pixels.size))).astype(np.float32)
    inner = d > 8
    noise = {k: float(np.std(ms_filter.filter_ms_g(ms, ambient, pixels, H, H, [3, 3, 7], wide_guide=k)[2, 0, inner]))
             for k in ("ambient", "low_g", "low_g_narrow")}
    assert noise["low_g"] < 1.6 * noise["ambient"] and noise["low_g_narrow"] > 2.0 * noise["ambient"], noise


def test_the_wide_windows_guide_is_a_setting_that_keeps_the_default_cache_key():
    """wide_guide: 'ambient' by default, whose config dict (hence cache key) is what it was
    before the field existed; 'low_g' and 'low_g_narrow' filter the wider nodes otherwise
    and are in the key; anything else is refused. A precompute says which it used."""
    from cloud_inverse.core.errors import CloudInverseError
    assert PrecomputeConfig().wide_guide == "ambient" and "wide_guide" not in PrecomputeConfig().to_dict()
    assert PrecomputeConfig(wide_guide="low_g").to_dict()["wide_guide"] == "low_g"
    with pytest.raises(CloudInverseError, match="wide_guide"):
        PrecomputeConfig(wide_guide="sky").validate()
    sc = sphere_scene(width=12, height=12)
    base = dict(sigma_max=2.0, n_sigma=3, n_g=6, n_m=2, k_max=4, tail_beta=(0.5, 1.0), spp=36, ms_scale=3, seed=2,
                store_float16=False)
    pre = {k: precompute(sc, PrecomputeConfig(wide_guide=k, **base)) for k in ("ambient", "low_g", "low_g_narrow")}
    assert [p.meta["wide_guide"] for p in pre.values()] == ["ambient", "low_g", "low_g_narrow"]
    wide = [i for i, w in enumerate(pre["ambient"].meta["tail_g_windows"]) if w > 3]
    assert wide, pre["ambient"].meta["tail_g_windows"]
    narrow = [i for i in range(6) if i not in wide]
    for k in ("low_g", "low_g_narrow"):
        np.testing.assert_array_equal(pre[k].multiple[:, narrow], pre["ambient"].multiple[:, narrow])
        assert not np.allclose(pre[k].multiple[:, wide], pre["ambient"].multiple[:, wide])
