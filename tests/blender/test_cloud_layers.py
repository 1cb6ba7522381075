"""blender/cloud_layers.py: one tiny Cycles layer render (film transparent, black
camera-ray World) whose alpha is the truth: ~1 where dense voxels project, ~0 off the
volume, rgb premultiplied; and the on-disk cache keyed by the case."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from blender_subprocess import needs_openvdb

# The layer goes to Cycles as a .vdb file, so it needs the OpenVDB module (not in bpy 4.2).
pytestmark = [pytest.mark.blender, needs_openvdb]


def _case():
    from cloud_inverse.blender import cloud_layers as cl
    return cl.LayerCase("test_tiny", "procedural:32x20x32:7", light="side", optical_depth=30.0, ambient=0.2,
                        width=64, height=48, samples=8, bounces=2, denoise=False)


def test_layer_alpha_is_the_truth_and_is_cached(tmp_path):
    from cloud_inverse.blender import cloud_layers as cl
    case = _case()
    lay = cl.get_layer(case, cache=tmp_path)
    rgb, alpha = lay["rgb"], lay["alpha"]
    assert rgb.shape == (48, 64, 3) and alpha.shape == (48, 64)
    assert cl.cache_path(case, tmp_path).is_file()
    # alpha is the coverage: ~1 over dense voxels, ~0 away from the volume's projection
    vol, _, _ = cl.core_volume(case.volume, case.name, cl.default_data_dir())
    cam, _, _ = cl.frame_case(case, vol)
    idx = np.argwhere(vol.density >= 0.6 * vol.density.max())
    pts = idx @ vol.index_to_world[:3, :3].T + vol.index_to_world[:3, 3]
    px = np.floor(cam.project(pts)).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < 64) & (px[:, 1] >= 0) & (px[:, 1] < 48)
    dense = np.zeros((48, 64), bool)
    dense[px[ok, 1], px[ok, 0]] = True
    assert dense.sum() >= 10
    assert np.median(alpha[dense]) > 0.8
    lo, hi = vol.world_bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = cam.project(corners)
    box = np.zeros((48, 64), bool)
    box[max(0, int(c[:, 1].min()) - 1): int(c[:, 1].max()) + 2, max(0, int(c[:, 0].min()) - 1): int(c[:, 0].max()) + 2] = True
    assert (~box).any() and alpha[~box].max() < 0.02
    # premultiplied, against a black World: no light where there is no cloud
    assert rgb[~box].max() < 1e-3 and rgb[dense].mean() > 0.01
    assert lay["meta"]["light_colour"] == list(case.sun_colour)
    # the cache gives the same layer back; another case definition is another key
    again = cl.load_cached(case, tmp_path)
    assert again is not None and np.array_equal(again["alpha"], alpha)
    other = dataclasses.replace(case, light="back")
    assert other.key() != case.key() and cl.load_cached(other, tmp_path) is None
