"""Core scene types without Blender: camera rays and projection agree."""
import numpy as np

from cloud_inverse.core.scene import Camera, Sun, Volume
from cloud_inverse.core.params import default_ranges


def _look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0, 0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, eye
    return m


def test_rays_hit_their_own_pixel_centres():
    cam = Camera(_look_at([0, -10, 2], [0, 0, 1]), width=64, height=48, shift_x=0.1, shift_y=-0.05)
    o, d = cam.rays()
    pts = (o + 7.0 * d).reshape(-1, 3)
    px = cam.project(pts).reshape(48, 64, 2)
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    assert np.allclose(px[..., 0], jj, atol=1e-6)
    assert np.allclose(px[..., 1], ii, atol=1e-6)


def test_sun_and_volume_basics():
    s = Sun([0, 0, -2])
    assert np.allclose(s.direction, [0, 0, -1]) and np.allclose(s.to_sun, [0, 0, 1])
    m = np.diag([0.1, 0.1, 0.1, 1.0])
    v = Volume(np.ones((10, 20, 30)), m)
    lo, hi = v.world_bounds()
    assert np.allclose(lo, -0.05) and np.allclose(hi, [0.95, 1.95, 2.95])
    r = default_ranges(v)
    assert r.sigma_t[1] > 0 and r.sigma_t[1] >= 40.0 / (30 * 0.1) * 0.999
