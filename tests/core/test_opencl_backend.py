"""OpenCL backend: same answers as the NumPy reference backend, reproducible, cancellable.

Skips (with the reason) where no OpenCL device exists; the no-OpenCL failure path is
tested everywhere by hiding the devices.
"""
from __future__ import annotations

import numpy as np
import pytest

from cloud_inverse.core.precompute.backends import opencl_backend as ob
from cloud_inverse.core.errors import Cancelled, CloudInverseError

HAVE_CL = bool(ob.devices())
needs_cl = pytest.mark.skipif(not HAVE_CL, reason="no OpenCL device here (pyopencl/pocl missing or no platform)")


@pytest.fixture(scope="module")
def be():
    return ob.OpenCLBackend()


@pytest.fixture(scope="module")
def nb():
    from cloud_inverse.core.precompute.backends.numpy_backend import NumpyBackend
    return NumpyBackend()


def _blob(n=16, to_sun=(0.3, 0.2, 0.93)):
    """Smooth sphere of density ≤ 1 in an n³ grid, with its sun optical depth (on the
    sun lattice). The rays of _rays look along +z: the default sun is behind the cloud."""
    from cloud_inverse.core.precompute import sun_depth_lattice
    x = np.arange(n) - (n - 1) / 2
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    rho = np.clip(1 - np.sqrt(X ** 2 + Y ** 2 + Z ** 2) / (0.45 * n), 0, None).astype(np.float32)
    to_sun = np.array(to_sun, np.float64)
    to_sun /= np.linalg.norm(to_sun)
    return rho, sun_depth_lattice(rho, to_sun), to_sun


def _rays(n, m=6, seed=0):
    rng = np.random.default_rng(seed)
    c = (n - 1) / 2
    o = np.zeros((m, 3))
    o[:, 0] = c + rng.uniform(-0.25, 0.25, m) * n
    o[:, 1] = c + rng.uniform(-0.25, 0.25, m) * n
    o[:, 2] = -10.0
    d = np.tile([0.0, 0.0, 1.0], (m, 1)) + rng.normal(0, 0.05, (m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    from cloud_inverse.core.precompute import clip_to_box
    t0, t1 = clip_to_box(o, d, (n, n, n))
    return o, d, t0, t1


# --------------------------------------------------------------------- devices
def test_no_opencl_fails_with_a_clear_message(monkeypatch):
    monkeypatch.setattr(ob, "_platform_devices", lambda: [])
    assert ob.devices() == []
    with pytest.raises(CloudInverseError, match="OpenCL backend unavailable"):
        ob.OpenCLBackend()


@needs_cl
def test_device_choice_by_index_and_name():
    labels = ob.devices()
    assert all(isinstance(s, str) and s for s in labels)
    assert ob.OpenCLBackend(device=0).device_label == labels[0]
    assert ob.OpenCLBackend(device=labels[-1][:6]).device_label.startswith(labels[-1][:6])
    with pytest.raises(CloudInverseError, match="out of range"):
        ob.OpenCLBackend(device=len(labels))
    with pytest.raises(CloudInverseError, match="no OpenCL device matches"):
        ob.OpenCLBackend(device="no-such-device-xyz")


# --------------------------------------------------------------------- primary rays
@needs_cl
def test_march_primary_homogeneous_box_closed_form(be):
    """Box of constant density: depth ρL, ambient (1-e^{-σρL})/σ, single with a
    constant sun depth D_s: e^{-σ D_s}(1-e^{-σρL}) (exact for piecewise-constant steps)."""
    n, rho0, Ds = 32, 0.5, 2.0
    dens = np.zeros((n, n, n), np.float32)
    dens[4:28, 4:28, 4:28] = rho0
    sd = np.full_like(dens, Ds)
    R = 5
    o = np.zeros((R, 3))
    o[:, 0], o[:, 1], o[:, 2] = np.linspace(8, 20, R), 16.0, -5.0
    d = np.tile([0.0, 0.0, 1.0], (R, 1))
    sig = np.linspace(0, 1, 11)
    out = be.march_primary(dens, sd, o, d, np.full(R, 4.0), np.full(R, 38.0), 0.5, sig)
    D = rho0 * 24.0   # trilinear ramps are symmetric: ∫ρ = ρ0 × 24 voxels
    np.testing.assert_allclose(out["depth"], D, rtol=1e-5)
    amb = np.where(sig > 0, -np.expm1(-sig * D) / np.where(sig > 0, sig, 1), D)
    np.testing.assert_allclose(out["ambient"], np.repeat(amb[:, None], R, 1), rtol=2e-4)
    single = np.exp(-sig * Ds) * -np.expm1(-sig * D)
    np.testing.assert_allclose(out["single"], np.repeat(single[:, None], R, 1), rtol=2e-4, atol=1e-7)
    np.testing.assert_allclose(out["t_c"], 8.0)   # first step with ρ > 0 starts at z = 3


@needs_cl
@pytest.mark.parametrize("irregular,voxels", [(False, False), (True, False), (False, True)])
def test_march_primary_matches_numpy(be, nb, irregular, voxels):
    rho, sd, _ = _blob(20)
    if voxels:  # a voxel-centred sun depth volume (trilinear look-ups) is accepted too
        sd = sd.at_voxels()
    o, d, t0, t1 = _rays(20, 40)
    sig = np.linspace(0, 4, 9)
    if irregular:  # the kernel has a fast path for regular σ grids: check both
        sig = sig ** 1.5 / 4 ** 0.5
    a = nb.march_primary(rho, sd, o, d, t0, t1, 0.3, sig)
    b = be.march_primary(rho, sd, o, d, t0, t1, 0.3, sig)
    for k in ("t_c", "depth", "single", "ambient"):
        np.testing.assert_allclose(b[k], a[k], rtol=2e-4, atol=2e-6, err_msg=k)
    assert (a["depth"] > 0).sum() > 20


# --------------------------------------------------------------------- random walk
WALK = dict(sigma=np.array([0.0, 0.5, 1.0, 2.0]), g=np.array([0.0, 0.4, 0.8]), orders=[2, 3])
WALK_KW = dict(k_max=6, tail_beta=[0.5, 0.9], step=0.5, linear=np.eye(3), view_step=0.25)


def _walk_batches(backend, n_batches, n_paths, rho, sd, to_sun, o, d, t0, t1, strata=None,
                  sun_mis=False, windows=None, stratify=False):
    """(n_batches, K+B, G, S, R): independent runs (different seeds)."""
    out = []
    for s in range(n_batches):
        m, t = backend.random_walk(rho, sd, o, d, t0, t1, to_sun, WALK["sigma"], WALK["g"],
                                   WALK["orders"], n_paths, 1000 + s, strata=strata,
                                   sun_mis=sun_mis, windows=windows, stratify=stratify, **WALK_KW)
        out.append(np.concatenate([m, t]))
    return np.array(out, np.float64)


@needs_cl
@pytest.mark.xfail(__import__("sys").version_info < (3, 12), strict=False,
                   reason="intermittent NumPy/OpenCL mismatch (worst z 27-50) seen twice, only in the "
                          "Python 3.11 (bpy 4.2) venv of a fresh CI clone and never in isolated reruns. "
                          "Likely cause found and fixed 2026-12-15: NumpyBackend cached its padded grids "
                          "by (id, data address) without holding the array, so a new array reusing a "
                          "freed one's id and buffer got the stale grid (shown in a loop: 4 of 400); "
                          "not reproduced in this test, so kept non-strict until a fresh-clone 3.11 "
                          "run passes")
@pytest.mark.parametrize("stratified,sun_mis", [(False, 0), (True, 0), (True, 1), (True, 2),
                                                ("windows", 2)])
def test_random_walk_matches_numpy_within_noise(be, nb, stratified, sun_mis):
    rho, sd, to_sun = _blob(16)
    o, d, t0, t1 = _rays(16, 4, seed=3)
    strata = np.arange(4) if stratified else None   # as precompute's ms_scale tiling
    windows = None
    if stratified == "windows":                     # two 1×2 windows, one offset each
        strata, windows = np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1])
    a = _walk_batches(nb, 8, 500, rho, sd, to_sun, o, d, t0, t1, strata, sun_mis, windows).mean(-1)
    b = _walk_batches(be, 8, 500, rho, sd, to_sun, o, d, t0, t1, strata, sun_mis, windows).mean(-1)
    assert np.all(a[:, :, :, 0] == 0) and np.all(b[:, :, :, 0] == 0)   # σ = 0: no scattering
    ma, mb = a.mean(0)[..., 1:], b.mean(0)[..., 1:]
    se = np.sqrt(a.var(0, ddof=1) / 8 + b.var(0, ddof=1) / 8)[..., 1:]
    z = (mb - ma) / np.maximum(se, 1e-12)
    assert np.all(ma > 0)
    assert np.abs(z).max() < 5.0, f"worst z {np.abs(z).max():.1f}"
    # and in aggregate (every order and node pooled) within 5 %
    assert abs(mb.sum() / ma.sum() - 1) < 0.05


@needs_cl
def test_stratified_random_numbers_same_expectation(be, nb):
    """stratify: both backends agree within noise with the plain walk's mean (500 paths
    over 9 components is not a multiple: the per-component weights too)."""
    rho, sd, to_sun = _blob(16)
    o, d, t0, t1 = _rays(16, 4, seed=3)
    n = 12
    plain = _walk_batches(be, n, 500, rho, sd, to_sun, o, d, t0, t1, sun_mis=2)
    for x in (nb, be):
        a = _walk_batches(x, n, 500, rho, sd, to_sun, o, d, t0, t1, sun_mis=2, stratify=True)
        ma, mb = plain.mean(0)[:, :, 1:], a.mean(0)[:, :, 1:]
        se = np.sqrt(plain.var(0, ddof=1) / n + a.var(0, ddof=1) / n)[:, :, 1:]
        z = (mb - ma) / np.maximum(se, 1e-12)
        assert np.abs(z).max() < 5.0, f"worst z {np.abs(z).max():.1f}"
        assert abs(mb.sum() / ma.sum() - 1) < 0.05


@needs_cl
def test_sun_mis_same_expectation_less_noise(be):
    """The sun-lobe MIS estimators are unbiased (same mean as the plain walk, per
    node within noise) and cut the seed-to-seed spread at the peaked g node: level 1
    at order 2, level 2 (two sun-lobe directions) at order 3 too. Sun behind the
    camera, as in the default scene: a peaked lobe must turn the light around."""
    rho, sd, to_sun = _blob(16, to_sun=(0.3, 0.2, -0.93))
    o, d, t0, t1 = _rays(16, 4, seed=3)
    runs = [_walk_batches(be, 8, 400, rho, sd, to_sun, o, d, t0, t1, np.arange(4), lvl)[..., 1:, :]
            for lvl in (0, 1, 2)]
    a = runs[0]
    for b in runs[1:]:
        ma, mb = a.mean((0, -1)), b.mean((0, -1))
        se = np.sqrt(a.mean(-1).var(0, ddof=1) / 8 + b.mean(-1).var(0, ddof=1) / 8)
        assert np.abs((mb - ma) / np.maximum(se, 1e-12)).max() < 5.0
    # per-pixel relative spread over seeds at g = 0.8 (index 2), order 2 / order 3
    rel = lambda x, j: (x.std(0, ddof=1) / np.maximum(x.mean(0), 1e-12))[j, 2].mean()
    assert rel(runs[1], 0) < 0.7 * rel(a, 0), (rel(a, 0), rel(runs[1], 0))
    assert rel(runs[2], 1) < 0.8 * rel(runs[1], 1), (rel(runs[1], 1), rel(runs[2], 1))


@needs_cl
def test_random_walk_reproducible_and_layout_independent(be):
    rho, sd, to_sun = _blob(12)
    o, d, t0, t1 = _rays(12, 9, seed=1)
    args = (rho, sd, o, d, t0, t1, to_sun, WALK["sigma"], WALK["g"], WALK["orders"], 64)
    m1, t1_ = be.random_walk(*args, 7, sun_mis=2, **WALK_KW)   # the default estimator
    small = ob.OpenCLBackend(chunk_seconds=1e-6)   # one ray per launch, other layout
    m2, t2_ = small.random_walk(*args, 7, sun_mis=2, **WALK_KW)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(t1_, t2_)
    gpu_layout = ob.OpenCLBackend(interleave=not be.interleave)   # the other memory layout
    m5, t5 = gpu_layout.random_walk(*args, 7, sun_mis=2, **WALK_KW)
    np.testing.assert_allclose(m5, m1, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(t5, t1_, rtol=1e-5, atol=1e-9)
    m3, _ = be.random_walk(*args, 8, sun_mis=2, **WALK_KW)
    assert not np.array_equal(m1, m3)
    m4, _ = be.random_walk(*args, [7, 3], **WALK_KW)   # sequence seeds, as precompute passes
    assert not np.array_equal(m1, m4) and np.all(np.isfinite(m4))


@needs_cl
def test_image_mean_noise_is_that_of_independent_pixels(be):
    """Every pixel in stratum 0 (ms_scale = 1), 3 paths < 9 components: the seed-to-seed
    noise of the image mean is the per-pixel noise / sqrt(P), as in the NumPy
    reference, and one offset shared by all pixels (windows all 0) shows the correlated
    noise the test must catch."""
    rho, sd, to_sun = _blob(16)
    o, d, t0, t1 = _rays(16, 1000, seed=4)
    n = o.shape[0]

    def noise(windows):
        x = _walk_batches(be, 12, 3, rho, sd, to_sun, o, d, t0, t1, np.zeros(n, int), 2,
                          windows)[:, :2, :, 1:].mean((2, 3))          # (seeds, K, R)
        x = x[..., x.mean((0, 1)) > 0]
        img = x.mean(-1)
        return img.std(0, ddof=1), np.sqrt(x.var(0, ddof=1).sum(-1)) / x.shape[-1], x.shape[-1]

    got, expect, P = noise(None)
    assert P > 500
    assert np.all(got < 1.7 * expect), (got, expect)   # 12 seeds: p > 0.998 if independent
    shared, expect_s, _ = noise(np.zeros(n, int))
    # measured 2.5–6× (order 2) and 2.2–3.7× (order 3) over ray layouts
    assert shared[0] > 3.0 * expect_s[0] and shared[1] > 1.8 * expect_s[1], (shared, expect_s)


@needs_cl
def test_random_walk_cancel_and_progress():
    rho, sd, to_sun = _blob(16)
    o, d, t0, t1 = _rays(16, 400, seed=2)
    be = ob.OpenCLBackend(chunk_seconds=0.02)
    seen = []
    with pytest.raises(Cancelled):
        be.random_walk(rho, sd, o, d, t0, t1, to_sun, WALK["sigma"], WALK["g"], WALK["orders"],
                       200, 0, cancel=lambda: len(seen) >= 2, progress=seen.append, **WALK_KW)
    assert len(seen) == 2 and 0 < seen[-1] < 1
    with pytest.raises(Cancelled):
        be.march_primary(rho, sd, o, d, t0, t1, 0.5, WALK["sigma"], cancel=lambda: True)


@needs_cl
def test_fast_exp_is_the_builtin_exp_path(be, monkeypatch):
    """The σ weights' inline exp (kernels.cl exp_nonpos, FAST_EXP) gives what the builtin
    exp gives, to float rounding (the random stream and so the paths are the same)."""
    rho, sd, to_sun = _blob(12)
    o, d, t0, t1 = _rays(12, 6, seed=3)
    args = (rho, sd, o, d, t0, t1, to_sun, WALK["sigma"], WALK["g"], WALK["orders"], 64, 5)
    fast, fast_t = be.random_walk(*args, sun_mis=2, **WALK_KW)
    monkeypatch.setattr(ob, "FAST_EXP", False)
    plain, plain_t = be.random_walk(*args, sun_mis=2, **WALK_KW)
    assert fast.max() > 0 and fast_t.max() > 0
    np.testing.assert_allclose(fast, plain, rtol=2e-4, atol=1e-7 * fast.max())
    np.testing.assert_allclose(fast_t, plain_t, rtol=2e-4, atol=1e-7 * fast_t.max())


@needs_cl
@pytest.mark.parametrize("nodes", [{}, dict(sigma_nodes=(0.4, 0.55, 0.8, 1.0), g_nodes=(0.5, 0.6, 0.7, 0.8)),
                                   dict(sigma_nodes=(0.3, 0.5, 0.7, 0.9), g_nodes=(0.6, 0.9))],
                         ids=["grid", "refine nodes", "uniform nodes off zero"])
def test_precompute_end_to_end_agrees_with_numpy(be, nodes):
    """Also on explicit nodes (core.refine): a part of the range, no σ = 0 node, a
    uniform σ spacing from a non-zero first node (the kernel's regular-grid recurrence)."""
    from cloud_inverse.core.precompute import PrecomputeConfig, precompute
    from cloud_inverse.core.io.procedural import default_scene
    scene = default_scene((32, 20, 32), 40, 30)
    cfg = PrecomputeConfig(n_sigma=5, n_g=4, spp=256, ms_scale=2, k_max=8,
                           tail_beta=(0.5, 0.9), store_float16=False, **nodes)
    a = precompute(scene, cfg, backend="numpy")
    b = precompute(scene, cfg, backend=be)
    assert b.meta["backend"] == "opencl"
    np.testing.assert_array_equal(a.pixels, b.pixels)
    for k in ("t_c", "depth", "single", "ambient"):
        np.testing.assert_allclose(getattr(b, k), getattr(a, k), rtol=1e-3, atol=1e-5, err_msg=k)
    # multiple scattering pooled over g, σ > 0 and the cloud pixels, per order and tail
    # node: a wiring check (slots, strata, seeds); the tight check of the estimator is
    # test_random_walk_matches_numpy_within_noise (seed-to-seed spread here is ~±8 %)
    first = 1 if a.sigma[0] == 0 else 0
    for name in ("multiple", "tail"):
        x = getattr(a, name)[:, :, first:].astype(np.float64).mean((1, 2, 3))
        y = getattr(b, name)[:, :, first:].astype(np.float64).mean((1, 2, 3))
        assert np.all(x > 0)
        np.testing.assert_allclose(y, x, rtol=0.25, err_msg=name)


def test_numpy_grid_cache_is_never_stale(nb):
    """NumpyBackend caches padded grids per array; a new array that reuses a freed one's
    id and buffer must not get the grid of the freed one (keyed by id and address
    alone, some of these 400 look-ups are stale on Python 3.13)."""
    from cloud_inverse.core.precompute.backends.numpy_march import PaddedGrid
    rng = np.random.default_rng(0)
    for _ in range(200):
        rho = rng.random((16, 16, 16)).astype(np.float32)
        sd = rng.random((16, 16, 16)).astype(np.float32)
        for a in (rho, sd):
            assert np.array_equal(nb._grid(a).flat, PaddedGrid(a).flat)
        del rho, sd
