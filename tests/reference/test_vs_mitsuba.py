"""The precompute against Mitsuba 3, an independent volumetric path tracer.

First the harness itself is proven (camera rays, grid convention, depth counting,
and τ / single scattering of a homogeneous box against closed form); then the
precompute's terms are compared order by order on a small procedural cloud.

Statistics: for each term we compare the mean over cloud pixels (within 3%) and
the per-pixel RMSE against the Monte Carlo noise of both sides, which we measure:
Mitsuba's from the spread over its independent samples, the precompute's from
N_RUNS runs with different seeds. The CI case reads a stored 1024-spp Mitsuba
reference (tests/reference/golden.py; rendered live at fewer samples when stale).
CLOUD_INVERSE_FULL_CHECKS=1 adds a larger case (blob 96³ at 160×120, both
backends) and the Disney cloud, rendered live (minutes each).

Mitsuba averages each pixel over its area, the precompute takes the pixel centre:
on this smooth cloud that differs only at the silhouette (measured: single
scattering -22% in the outer 2 px of the mask, -3% at 2-4 px, both gone when the
precompute is supersampled 3×3), which the means and z_rms absorb.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from conftest import REPO, shared_file

mi_mod = pytest.importorskip("mitsuba")

from . import blob, compare, homogeneous_box as hb, mitsuba_ref as mr  # noqa: E402

FULL = os.environ.get("CLOUD_INVERSE_FULL_CHECKS") == "1"


def mean_rel_diff(a, a_err, ref, mask):
    """(mean(a)/mean(ref) - 1 over mask, its 1-σ Monte Carlo noise from a_err)."""
    m = ref[mask].mean()
    return a[mask].mean() / m - 1.0, np.sqrt((a_err[mask] ** 2).sum()) / mask.sum() / m


# --------------------------------------------------------------------------- harness
def test_harness_camera_rays_match_ours():
    """Mitsuba's sensor rays through pixel centres are Camera.rays() (directions to
    1e-6; Mitsuba starts them on the near plane, on the same line)."""
    from cloud_inverse.core.scene import Camera
    mi = mr.mitsuba()
    cases = [dict(), dict(shift_x=0.1, shift_y=-0.07), dict(width=30, height=40, shift_y=0.2),
             dict(sensor_fit="VERTICAL", shift_x=0.05, lens_mm=35.0)]
    for kw in cases:
        cam = Camera(blob.look_at((5, -8, 3), (0.3, 0.2, 0.1)), **({"width": 40, "height": 30} | kw))
        o, d = cam.rays()
        sensor = mi.load_dict(mr.sensor_dict(cam, 1))
        for i in range(0, cam.height, 7):
            for j in range(0, cam.width, 9):
                ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((j + 0.5) / cam.width, (i + 0.5) / cam.height),
                                           mi.Point2f(0.5, 0.5))
                np.testing.assert_allclose(np.array(ray.d), d[i, j], atol=2e-6, err_msg=str(kw))
                assert np.linalg.norm(np.cross(np.array(ray.o) - o[i, j], d[i, j])) < 1e-5


def test_harness_grid_equals_our_density_field():
    """Mitsuba's gridvolume, padded and placed by grid_to_world, evaluates to our
    trilinear-with-zero-outside field everywhere, borders included."""
    mi = mr.mitsuba()
    rng = np.random.default_rng(3)
    rho = rng.uniform(0.2, 1.0, (5, 4, 6)).astype(np.float32)
    from cloud_inverse.core.scene import Volume
    m = np.array([[0.3, 0.1, 0.0, 1.0], [-0.1, 0.3, 0.0, -2.0], [0.0, 0.0, 0.5, 0.5], [0, 0, 0, 1]])
    vol = Volume(rho, m)
    med = mr.medium_dict(vol, 1.0, 1.0, 0.0)["sigma_t"]
    grid = mi.load_dict(med)
    p_idx = rng.uniform(-1.6, np.array(rho.shape) + 0.6, (400, 3))
    p_w = p_idx @ m[:3, :3].T + m[:3, 3]
    si = mi.SurfaceInteraction3f()
    got = []
    for p in p_w:
        si.p = mi.Point3f(*p)
        got.append(grid.eval_1(si))
    np.testing.assert_allclose(np.array(got), compare.trilinear_zero_outside(rho, p_idx), atol=2e-6)


def _box_scene(width=48, height=36):
    from cloud_inverse.core.scene import Camera, Scene, Sun
    vol = hb.box_volume(16, 2.0)
    cam = Camera(blob.look_at((1.0, -6.0, -3.0), (0, 0, 0)), width=width, height=height)
    return Scene(vol, cam, Sun((0.0, 0.0, -1.0)))


def test_harness_box_against_closed_form():
    """Homogeneous box: Mitsuba's τ to the background and single scattering match the
    closed form (mean over cloud pixels within 1%, per-pixel scatter = its noise).
    This proves the scene's geometry, units, sun irradiance and HG sign."""
    sc = _box_scene()
    sigma, g, beta = 1.5, 0.6, 0.8
    tau_ref, ss_ref = hb.camera_box_terms(sc, sigma, g, supersample=3, n_steps=600)
    cloud = tau_ref < 0.999
    spp = 128
    tau = mr.transmittance(sc, sigma, spp=spp, seed=1)
    noise = np.sqrt(tau_ref * (1 - tau_ref) / spp)
    assert abs(tau[cloud].mean() / tau_ref[cloud].mean() - 1) < 0.01
    rms_z = np.sqrt(((tau - tau_ref)[cloud] ** 2).mean() / (noise[cloud] ** 2).mean())
    assert rms_z < 1.2, f"τ scatter {rms_z:.2f}× its binomial noise"
    ss, ss_err = mr.order_images(sc, sigma, beta, g, orders=[1], spp=400, seed=5)[1]
    ref = beta * ss_ref
    rel, rel_noise = mean_rel_diff(ss, ss_err, ref, cloud)
    assert rel_noise < 0.0035, "too few samples for a 1% check"
    assert abs(rel) < 0.01, f"single scattering mean off by {rel:+.2%} (noise {rel_noise:.2%})"
    rms_z = np.sqrt(((ss - ref)[cloud] ** 2).mean() / (ss_err[cloud] ** 2).mean())
    assert rms_z < 1.3, f"single scattering scatter {rms_z:.2f}× its noise"


def test_harness_depth_counting():
    """max_depth 1 never sees the sun; orders from same-path differencing are ≥ 0
    and add up to the render of all of them."""
    sc = _box_scene(24, 18)
    o = mr.order_images(sc, 1.5, 0.9, 0.3, orders=[1, 2, 3, (1, 3)], spp=16, seed=2)
    for k in (1, 2, 3):
        assert o[k][0].min() >= -1e-6
        assert o[k][0].max() > 0
    np.testing.assert_allclose(o[1][0] + o[2][0] + o[3][0], o[(1, 3)][0], atol=1e-6)
    direct = mr.render(sc, 1.5, 0.9, 0.3, max_depth=1, spp=4, sun_irradiance=1.0)
    assert direct.max() == 0.0


# --------------------------------------------------------------------------- precompute
from . import golden  # noqa: E402

CASE = golden.CI_CASE
N_RUNS = 4            # precompute seeds: their spread is our side's noise
LIVE_SPP = 96         # Mitsuba samples when the stored reference is missing or stale
#: the estimator's physics with a narrow (3×3) MS filter for every order, so that
#: per-pixel differences are noise, not blur; 64 paths per pixel; the test albedos
#: (0.9 here, 0.95 for the Disney cloud) made tail nodes so that the tail is not
#: judged on its linear interpolation in β (convex in β: it overestimates between nodes)
PHYSICS = dict(sigma_max=16.0, sigma_spacing=1.0, n_sigma=11, spp=576, ms_scale=3, ms_window_growth=0, tail_window=3,
               tail_beta=(0.0, 0.5, 0.8, 0.9, 0.95, 1.0))
#: the product's defaults (only sigma_max set, so σ = 6.4 and g = 0.63 are nodes: σ node 6
#: of the default quadratic grid 40·(i/15)²)
DEFAULTS = dict(sigma_max=40.0)


def _comparison(config):
    pc = pytest.importorskip("cloud_inverse.core.precompute")
    scene = golden.scene_for(CASE)
    try:
        runs = [pc.precompute(scene, pc.PrecomputeConfig(seed=s, **config), backend="numpy")
                for s in range(N_RUNS)]
    except TypeError as e:  # a config field renamed under us: say so rather than crash obscurely
        pytest.fail(f"PrecomputeConfig no longer takes {sorted(config)}: {e}")
    ref = golden.load(CASE)
    source = f"stored {CASE['spp']} spp"
    if ref is None:
        ref = golden.render_case(CASE, spp=LIVE_SPP, tau_spp=4 * LIVE_SPP)
        source = f"live {LIVE_SPP} spp"
    ours = [compare.model_order_images(p, CASE["sigma_t"], CASE["g"], CASE["albedo"]) for p in runs]
    return {"ref": ref, "ours": ours, "runs": runs, "mask": runs[0].mask(), "source": source}


@pytest.fixture(scope="module")
def physics():
    return _comparison(PHYSICS)


@pytest.fixture(scope="module")
def shipped():
    return _comparison(DEFAULTS)


def _stats(bc, ref_key, our_key):
    m, e = bc["ref"][ref_key]
    s = compare.term_stats(m, e, [o[our_key] for o in bc["ours"]], bc["mask"])
    print(f"[Mitsuba {bc['source']}] " + compare.format_stats(str(our_key), s))
    return s


def _check_mean(s, mean_tol):
    # a mean check means something only when the noise is well below the tolerance;
    # when it is not (few runs, live reference) the tolerance widens to 3σ
    tol = max(mean_tol, 3.0 * s["rel_mean_noise"])
    assert abs(s["rel_mean"]) <= tol, (
        f"mean over cloud pixels off by {s['rel_mean']:+.2%} (tolerance {tol:.2%}, noise "
        f"{s['rel_mean_noise']:.2%})")


def _check_pixels(s, z_max=1.25):
    assert s["z_rms"] <= z_max, (
        f"per-pixel difference is {s['z_rms']:.2f}× the combined Monte Carlo noise "
        f"(rel RMSE {s['rel_rmse']:.2%}, noise ref {s['rel_noise_ref']:.2%}, ours {s['rel_noise_ours']:.2%})")


TERMS = [("tau", "tau", 0.01), (1, 1, 0.015), (2, 2, 0.03), (3, 3, 0.03), (4, 4, 0.03),
         ((5, 32), "tail", 0.03), ((1, 32), "sun", 0.03)]
TERM_IDS = ["transmittance", "single", "order2", "order3", "order4", "tail5-32", "sun_total"]


@pytest.mark.parametrize("ref_key,our_key,tol", TERMS, ids=TERM_IDS)
def test_term_vs_mitsuba(physics, ref_key, our_key, tol):
    """Each term against Mitsuba, mean over cloud pixels and per pixel: τ to the
    background (eq. 9), single scattering (eq. 5), β^k f^(k) for k = 2..4 (eq. 7),
    the tail 5..k_max at albedo β, and everything the sun lights as
    model.cloud_terms composes it."""
    if our_key == "tail":
        assert physics["runs"][0].k_max == 32
    s = _stats(physics, ref_key, our_key)
    _check_mean(s, tol)
    _check_pixels(s, 1.2 if our_key in ("tau", 1) else 1.25)


@pytest.mark.parametrize("ref_key,our_key,tol", TERMS[2:], ids=TERM_IDS[2:])
def test_term_mean_vs_mitsuba_at_defaults(shipped, ref_key, our_key, tol):
    """As shipped (default spp, MS filter windows): the mean over cloud pixels."""
    _check_mean(_stats(shipped, ref_key, our_key), tol)


# Shipped defaults per pixel: the MS filter window follows the cloud's size
# (precompute.auto_ms_scale: 3 px on this ~50 px cloud), small enough that MS light is
# not spread from the interior to the silhouette. Figures: docs/design-notes.md.
def test_composed_sun_light_per_pixel_at_defaults(shipped):
    _check_pixels(_stats(shipped, (1, 32), "sun"))


def test_compose_image_vs_mitsuba_terms(physics):
    """model.compose_image at a coloured parameter set against the same image built
    from Mitsuba's terms: L = τ·L_sky + L_in·c_in·(orders 1..32), κ_a = 0."""
    from cloud_inverse.core.model.compose import compose_image
    from cloud_inverse.core.params import Params
    bc = physics
    sky = np.broadcast_to(np.array([0.2, 0.35, 0.7]), (CASE["height"], CASE["width"], 3)).copy()
    p = Params(L_in=3.0, g=CASE["g"], sigma_t=CASE["sigma_t"], beta=CASE["albedo"], L_amb=0.0,
               c_in=(1.0, 0.9, 0.8))
    tau_ref, sun_ref = bc["ref"]["tau"][0], bc["ref"][(1, 32)][0]
    ref = tau_ref[..., None] * sky + p.L_in * sun_ref[..., None] * np.array(p.c_in)
    mask = bc["mask"]
    ours = np.mean([compose_image(pre, p, sky) for pre in bc["runs"]], axis=0)
    assert np.allclose(ours[~mask], sky[~mask])
    for c in range(3):
        rel = ours[..., c][mask].mean() / ref[..., c][mask].mean() - 1
        assert abs(rel) < 0.02, f"channel {c}: composed image mean off by {rel:+.2%}"


# --------------------------------------------------------------------------- bigger, opt-in
full_only = pytest.mark.skipif(not FULL, reason="set CLOUD_INVERSE_FULL_CHECKS=1 for the larger checks")


def _assert_all(stats, mean_tol=0.03):
    bad = []
    for term, s in stats.items():
        tol = 0.01 if term == "tau" else (0.015 if term == 1 else mean_tol)
        tol = max(tol, 3.0 * s["rel_mean_noise"])
        if abs(s["rel_mean"]) > tol or s["z_rms"] > 1.25:
            bad.append(f"{term}: mean {s['rel_mean']:+.2%} (tol {tol:.2%}), z_rms {s['z_rms']:.2f}")
    assert not bad, "; ".join(bad)


@full_only
@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_full_blob_orders_vs_mitsuba(backend):
    """The larger case: blob 96³ at 160×120, Mitsuba 256 spp, 11×11 (σ, g) grid,
    narrow MS filter (PHYSICS)."""
    if backend == "opencl":
        from cloud_inverse.core.precompute import backends
        if "opencl" not in backends.available():
            pytest.skip("no OpenCL device")
    scene = blob.blob_scene(n=96, width=160, height=120)
    stats = compare.run_comparison(scene, 6.4, 0.63, 0.9, spp=256, n_runs=N_RUNS, backend=backend,
                                   config=PHYSICS)
    _assert_all(stats)


@full_only
def test_full_disney_cloud_orders_vs_mitsuba():
    """The Disney cloud (1/16 resolution, 126×86×154) at 160×120: a real cloud's
    structure, optical depth ~10 through the core, β = 0.95."""
    vdb = pytest.importorskip("cloud_inverse.core.io.vdb")
    from cloud_inverse.core.scene import Camera, Scene, Sun
    vol = vdb.read_vdb(shared_file("volumes/wdas_cloud_sixteenth.vdb"))
    lo, hi = vol.world_bounds()
    c = 0.5 * (lo + hi)
    cam = Camera(blob.look_at(c + np.array([220.0, 110.0, 1000.0]), c, up=(0.0, 1.0, 0.0)),
                 width=160, height=120, lens_mm=50.0, clip_end=1e5)
    scene = Scene(vol, cam, Sun(np.array([-0.4, -0.8, -0.45])))
    # σ_t = 0.032 (node 4 of sigma_max 0.08): a column of ρ ~ 300 BU → optical depth ~10
    stats = compare.run_comparison(scene, 0.032, 0.63, 0.95, spp=128, n_runs=N_RUNS,
                                   config=dict(PHYSICS, sigma_max=0.08))
    _assert_all(stats)


#: σ_t = 36 is a thick cloud (optical depth ~56, ~3 per voxel), where the look-up of the
#: sun optical depth (backends/sun_lattice.py) matters. Both σ_t are σ nodes (this
#: grid's step is 4), so the comparison is of the shadow term alone, not of the σ
#: look-up (model.sigma_stencil). Figures: docs/design-notes.md.
@pytest.mark.parametrize("sigma_t", [8.0, 36.0])
def test_single_scattering_vs_exact_shadow_rays(sigma_t):
    """Single scattering on 40 cloud pixels against brute-force exact shadow rays
    (deterministic both sides, so within 1.5% means a real match); the brute force
    agrees with Mitsuba at σ_t = 36 (+0.1% ± 0.8%, 300 px)."""
    pc = pytest.importorskip("cloud_inverse.core.precompute")
    scene = golden.scene_for(CASE)
    pre = pc.precompute(scene, pc.PrecomputeConfig(sigma_max=40.0, sigma_spacing=1.0, n_sigma=11, spp=25, n_g=2, k_max=None),
                        backend="numpy")
    ours = compare.model_order_images(pre, sigma_t, 0.63, 1.0)[1].reshape(-1)
    # the brightest half of the cloud pixels: where single scattering matters
    bright = pre.pixels[np.argsort(ours[pre.pixels])[pre.n_pixels // 2:]]
    pix = np.random.default_rng(0).choice(bright, 40, replace=False)
    exact = compare.brute_force_single(scene, pix, sigma_t, 0.63, 1.0)
    rel = ours[pix].mean() / exact.mean() - 1
    print(f"σ_t = {sigma_t}: precompute single scattering / exact shadow rays - 1 = {rel:+.2%}")
    assert abs(rel) < 0.015, f"single scattering off by {rel:+.2%} against exact shadow rays"
