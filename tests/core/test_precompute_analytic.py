"""Precompute against closed forms: a homogeneous slab and a homogeneous sphere
(transmittance and single scattering within 1%), and the sun optical-depth sweep."""
import numpy as np
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.precompute import (PrecomputeConfig, crop_to_density, precompute, sun_depth_volume)
from cloud_inverse.core.scene import Volume

from helpers_volumes import slab_profile, slab_reference, slab_scene, sphere_reference, sphere_scene


def _primary_only(**kw):
    # n_m = 1: no multiple scattering, the primary-ray terms alone
    return PrecomputeConfig.paper(n_m=1, spp=1, ms_scale=1, **kw)


def test_slab_transmittance_and_single_scattering():
    sc = slab_scene()
    pre = precompute(sc, _primary_only(sigma_max=2.0, n_sigma=5), backend="numpy")
    assert pre.n_pixels == sc.camera.width * sc.camera.height
    depth, single, ambient = slab_reference(sc, pre.sigma)
    np.testing.assert_allclose(pre.depth, depth[pre.pixels], rtol=1e-3)
    tau = np.exp(-pre.sigma[:, None] * pre.depth[None])
    np.testing.assert_allclose(tau, np.exp(-pre.sigma[:, None] * depth[None, pre.pixels]), rtol=1e-2)
    np.testing.assert_allclose(pre.single[1:], single[1:, pre.pixels], rtol=1e-2)
    np.testing.assert_allclose(pre.ambient, ambient[:, pre.pixels], rtol=1e-2)
    assert np.all(pre.single[0] == 0)
    # the camera looks straight down: t_c is the distance to the top of the slab
    top = 60.0 - (0.5 * 0.1 * 11 + 0.1)
    assert np.all(np.abs(pre.t_c - top / np.abs(sc.camera.rays()[1].reshape(-1, 3)[pre.pixels, 2])) < 0.06)


def test_sphere_transmittance_and_single_scattering():
    sc = sphere_scene()
    pre = precompute(sc, _primary_only(sigma_max=2.0, n_sigma=5), backend="numpy")
    o, d = sc.camera.rays()
    b = np.linalg.norm(np.cross(d.reshape(-1, 3), -o.reshape(-1, 3)), axis=1)[pre.pixels]
    inner = b < 0.8 * sc.meta["radius"]           # away from the soft limb
    inner[1::3] = False                            # a third of the pixels is enough
    assert inner.sum() > 100
    depth, single = sphere_reference(sc, pre.sigma, pixels=pre.pixels[inner])
    np.testing.assert_allclose(pre.depth[inner], depth[pre.pixels][inner], rtol=1e-2)
    np.testing.assert_allclose(pre.single[1:, inner], single[1:, pre.pixels][:, inner], rtol=1e-2)
    # every ray that meets density is a cloud pixel, and no other
    r_out = sc.meta["radius"] + 1.5 * sc.meta["voxel"]
    b_all = np.linalg.norm(np.cross(d.reshape(-1, 3), -o.reshape(-1, 3)), axis=1)
    assert np.all(b_all[pre.pixels] < r_out + 0.1)
    assert np.all(pre.mask().reshape(-1)[b_all < r_out - 0.1])
    np.testing.assert_allclose(pre.cos_theta, d.reshape(-1, 3)[pre.pixels] @ -sc.sun.direction, atol=1e-6)


@pytest.mark.parametrize("sun", [(0.3, -0.2, -0.93), (-0.7, 0.5, -0.5), (0.0, 0.0, -1.0)])
def test_sun_depth_sweep_slab(sun):
    sc = slab_scene(n=(40, 40, 12), sun_dir=sun)
    rho, i2w = crop_to_density(sc.volume)
    L = np.linalg.inv(i2w)[:3, :3]
    D = sun_depth_volume(rho, L @ sc.sun.to_sun)
    _, above, _ = slab_profile(12, 0.1, 1.0)
    z = (np.arange(12) - 5.5) * 0.1
    exact = above(z) / sc.sun.to_sun[2]
    # voxels whose sun path leaves through the top face
    reach = int(np.ceil(1.2 * 12 * np.hypot(*sc.sun.to_sun[:2]) / sc.sun.to_sun[2])) + 2
    sl = slice(reach, 40 - reach)
    np.testing.assert_allclose(D[sl, sl, :], np.broadcast_to(exact, D[sl, sl, :].shape), rtol=2e-3, atol=1e-4)


def test_empty_volume_and_bad_config_are_clear_errors():
    sc = slab_scene()
    empty = Volume(np.zeros((4, 4, 4), np.float32), np.eye(4))
    with pytest.raises(CloudInverseError, match="no density"):
        crop_to_density(empty)
    with pytest.raises(CloudInverseError, match="k_max"):
        precompute(sc, PrecomputeConfig(n_m=4, k_max=3))
    sc.camera.camera_to_world[:3, 3] = (0.0, 0.0, -60.0)      # looking away from the slab
    with pytest.raises(CloudInverseError, match="no camera ray"):
        precompute(sc, _primary_only(sigma_max=1.0))


def test_sun_lattice_lookup_against_exact_shadow_rays():
    """D_sun looked up anywhere in the cloud (not only at voxel centres) against exact
    shadow rays (fine midpoint march, trilinear density), on 3000 points of the
    48×30×48 procedural cloud (seed 0) with the sun oblique to every axis. The
    transmittance e^{−σD} must be within tol and 3× closer than D read back to the
    voxel centres and interpolated trilinearly (``old``). Figures: docs/design-notes.md."""
    from cloud_inverse.core.io import procedural
    from cloud_inverse.core.precompute.backends.numpy_march import PaddedGrid
    from cloud_inverse.core.precompute.box import box_exit
    from cloud_inverse.core.precompute.backends.sun_lattice import SunLattice
    from cloud_inverse.core.precompute import sun_depth_lattice
    sc = procedural.default_scene(shape=(48, 30, 48), width=32, height=24, seed=0)
    rho, i2w = crop_to_density(sc.volume)
    ts = np.linalg.inv(i2w)[:3, :3] @ sc.sun.to_sun
    g = PaddedGrid(rho)
    rng = np.random.default_rng(0)
    P = rng.uniform(-1, np.array(rho.shape), (20000, 3))
    P = P[g.sample(*P.T.astype(np.float32)) > 0.05][:3000]
    te = box_exit(P, np.broadcast_to(ts, P.shape), rho.shape)
    exact = np.zeros(len(P))
    n = 800
    for k in range(n):
        Q = P + ((k + 0.5) / n * te)[:, None] * ts
        exact += g.sample(*Q.T.astype(np.float32)) * te / n
    lat = sun_depth_lattice(rho, ts)
    D = lat.sample(*P.T, density=g)
    old = PaddedGrid(lat.at_voxels()).sample(*P.T.astype(np.float32))
    # the voxel-volume form of the same structure is plain trilinear interpolation
    np.testing.assert_allclose(SunLattice.from_voxels(lat.at_voxels()).sample(*P.T), old, rtol=1e-5, atol=1e-5)
    assert np.sqrt(np.mean((D - exact) ** 2)) < 0.02
    for sig, tol in ((1.5, 0.005), (5.0, 0.02)):
        err = np.exp(-sig * D).sum() / np.exp(-sig * exact).sum() - 1
        err_old = np.exp(-sig * old).sum() / np.exp(-sig * exact).sum() - 1
        assert abs(err) < tol and abs(err) < abs(err_old) / 3, (sig, err, err_old)
