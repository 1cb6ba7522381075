"""The precompute against Mitsuba 3, an independent volumetric path tracer (SPEC §8).

First the harness itself is proven (camera rays, grid convention, depth counting,
and τ / single scattering of a homogeneous box against closed form); then the
precompute's terms are compared order by order on a small procedural cloud.

Statistics: for each term we compare the mean over cloud pixels (within 3%) and
the per-pixel RMSE against the Monte Carlo noise of both sides, which we measure:
Mitsuba's from the spread over its independent samples, the precompute's from two
runs with different seeds. CI-sized by default; CLOUD_INVERSE_FULL_CHECKS=1 runs
the issue's size (128³ grid is not needed for a smooth blob: 96³, 160×120).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

mi_mod = pytest.importorskip("mitsuba")

from tests.reference import blob, homogeneous_box as hb, mitsuba_ref as mr  # noqa: E402

FULL = os.environ.get("CLOUD_INVERSE_FULL_CHECKS") == "1"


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
    np.testing.assert_allclose(np.array(got), trilinear_zero_outside(rho, p_idx), atol=2e-6)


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
