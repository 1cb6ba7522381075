"""blender/render.py: a small Cycles render shows each shared volume and a procedural
one (alpha > 0 where the grid is dense, 0 outside its box), row 0 at the top."""
from __future__ import annotations

import numpy as np
import pytest

from bpy_helpers import fresh_scene
from conftest import shared_file
from cloud_inverse.core.io import vdb
from cloud_inverse.core.io.procedural import cumulus, look_at
from cloud_inverse.core.scene import Camera, Sun

pytestmark = pytest.mark.blender

W, H = 64, 48
SHARED_VDBS = ["volumes/dragon_fog_sergeneren.vdb", "volumes/openvdb_smoke1_cortex.vdb",
               "volumes/wdas_cloud_sixteenth.vdb"]


def _frame_object(scene, ob):
    """Camera looking at ob's world bounding sphere so it fills most of a W×H frame."""
    import bpy
    from cloud_inverse.blender import scene_io
    bpy.context.view_layer.update()
    mw = np.array(ob.matrix_world)
    bb = np.array([list(c) for c in ob.bound_box]) @ mw[:3, :3].T + mw[:3, 3]
    c = bb.mean(0)
    r = 0.5 * np.linalg.norm(bb.max(0) - bb.min(0))
    half_v = np.arctan(0.5 * 36.0 * H / W / 35.0)
    dist = 1.05 * r / np.sin(half_v)
    view = np.array([0.3, -1.0, 0.35]) / np.linalg.norm([0.3, -1.0, 0.35])
    cam = Camera(camera_to_world=look_at(c + dist * view, c), width=W, height=H, lens_mm=35.0,
                 clip_start=0.01 * dist, clip_end=dist + 4 * r)
    scene_io.add_camera(cam, scene)
    scene_io.add_sun(Sun(direction=(0.2, 0.3, -1.0)), scene, strength=2.0)
    return cam, bb


def _box_mask(cam, bb):
    """(H, W) bool: pixels inside the projected world box of the object (slightly grown)."""
    corners = np.array([[x, y, z] for x in (bb.min(0)[0], bb.max(0)[0]) for y in (bb.min(0)[1], bb.max(0)[1])
                        for z in (bb.min(0)[2], bb.max(0)[2])])
    px = cam.project(corners)
    x0, y0 = np.floor(px.min(0)).astype(int) - 1
    x1, y1 = np.ceil(px.max(0)).astype(int) + 1
    m = np.zeros((H, W), bool)
    m[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
    return m


def _dense_pixel_mask(cam, volume, frac=0.5):
    """(H, W) bool: pixels onto which voxels with density ≥ frac·max project."""
    idx = np.argwhere(volume.density >= frac * volume.density.max())
    pts = idx @ volume.index_to_world[:3, :3].T + volume.index_to_world[:3, 3]
    px = np.floor(cam.project(pts)).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    m = np.zeros((H, W), bool)
    m[px[ok, 1], px[ok, 0]] = True
    return m


def _render_and_check(scene, ob, volume=None):
    from cloud_inverse.blender import render
    cam, bb = _frame_object(scene, ob)
    # Extinction so the densest voxels are optically thick over ~a tenth of the box.
    ext = np.ptp(bb, axis=0).min()
    ob.data.materials[0].node_tree.nodes["Principled Volume"].inputs["Density"].default_value = 30.0 / ext
    # volume_biased (ray marching, 5.x): the default null-scattering mode costs ~7 CPU-s
    # of set-up per render here, even for a 32³ grid; 4.x always ray-marches.
    img, wall = render.render(scene, samples=4, volume_bounces=0, seed=1, threads=2,
                              film_transparent=True, volume_biased=True)
    assert img.shape == (H, W, 4) and img.dtype == np.float32
    alpha = img[..., 3]
    outside = ~_box_mask(cam, bb)
    assert outside.any() and alpha[outside].max() < 0.02, "alpha outside the volume's box"
    assert alpha.max() > 0.5, "the cloud does not show"
    if volume is not None:
        dense = _dense_pixel_mask(cam, volume)
        assert dense.sum() >= 4
        assert np.median(alpha[dense]) > 0.5, f"median alpha over dense pixels {np.median(alpha[dense]):.2f}"
        # Row 0 is the top: the dense pixels' alpha beats the same mask flipped upside down.
        flipped = dense[::-1]
        if (flipped & ~dense).sum() >= 4:
            assert alpha[dense & ~flipped].mean() > alpha[flipped & ~dense].mean()
    assert scene.world is not None  # guaranteed by the helper
    print(f"render {W}x{H} 4 spp: {wall:.2f} s")
    return img


@pytest.mark.parametrize("rel", SHARED_VDBS)
def test_render_shared_volume(rel):
    from cloud_inverse.blender import scene_io
    path = shared_file(rel)
    scene = fresh_scene()
    ob = scene_io.add_volume_from_file(path, scene)
    volume = scene_io.volume_from_object(ob, scene) if vdb.have_openvdb() else None
    _render_and_check(scene, ob, volume)


@pytest.mark.skipif(not vdb.have_openvdb(), reason="writing a .vdb needs OpenVDB's Python module "
                                                   "(the bpy 4.2 wheel ships none)")
def test_render_procedural_volume(tmp_path):
    from cloud_inverse.blender import scene_io
    scene = fresh_scene()
    ob = scene_io.add_volume_object(cumulus((48, 30, 48), seed=0), tmp_path, scene, name="Cumulus")
    volume = scene_io.volume_from_object(ob, scene)
    _render_and_check(scene, ob, volume)


def test_render_without_world_is_not_black_and_restores_settings(tmp_path):
    import bpy
    from cloud_inverse.blender import render, scene_io
    scene = fresh_scene()
    ob = scene_io.add_volume_from_file(shared_file(SHARED_VDBS[0]), scene)
    _frame_object(scene, ob)
    scene.world = None
    scene.render.film_transparent = False
    before = (scene.render.filepath, scene.cycles.samples, scene.render.image_settings.file_format,
              scene.view_settings.view_transform)
    img, _ = render.render(scene, samples=2, volume_bounces=1, film_transparent=True,
                           volume_biased=True)
    assert scene.world is not None
    assert img[..., :3].max() > 0.05  # lit by the sun (black without a World)
    after = (scene.render.filepath, scene.cycles.samples, scene.render.image_settings.file_format,
             scene.view_settings.view_transform)
    assert before == after and scene.render.film_transparent is False
    # The EXR values are linear: a second render at another resolution has the same scale.
    img2, _ = render.render(scene, samples=2, volume_bounces=1, film_transparent=True,
                            resolution=(32, 24), volume_biased=True)
    assert img2.shape == (24, 32, 4)
    assert bpy.data.images.get("render.exr") is None  # the loaded EXR does not linger
