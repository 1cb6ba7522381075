"""blender/scene_io.py against Blender itself: voxel→world vs the object's bound_box,
Camera.project vs bpy_extras' world_to_camera_view, sun direction, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bpy_helpers import fresh_scene
from conftest import shared_file
from cloud_inverse.core.io import vdb
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.io.procedural import cumulus, default_scene
from cloud_inverse.core.scene import Camera, Sun

pytestmark = pytest.mark.blender

SHARED_VDBS = ["volumes/dragon_fog_sergeneren.vdb", "volumes/openvdb_smoke1_cortex.vdb",
               "volumes/wdas_cloud_sixteenth.vdb"]
needs_openvdb = pytest.mark.skipif(not vdb.have_openvdb(),
                                   reason="OpenVDB's Python module is not available here "
                                          "(the bpy 4.2 wheel ships none)")


@pytest.fixture
def scene():
    return fresh_scene()


def _sio():
    from cloud_inverse.blender import scene_io
    return scene_io


def _bound_box_check(ob, volume, path):
    """Blender's bound_box is the grid's LEAF box padded by half a voxel, in object
    space; map the same box through our index→world and compare."""
    ov = vdb.import_openvdb()
    g = ov.read(str(path), volume.grid_name)
    amin = np.array(g.evalActiveVoxelBoundingBox()[0])
    lmin, lmax = (np.array(c, float) for c in g.evalLeafBoundingBox())
    corners = np.array([[x, y, z] for x in (lmin[0] - .5, lmax[0] + .5) for y in (lmin[1] - .5, lmax[1] + .5)
                        for z in (lmin[2] - .5, lmax[2] + .5)]) - amin
    world = corners @ volume.index_to_world[:3, :3].T + volume.index_to_world[:3, 3]
    mw = np.array(ob.matrix_world)
    obj_space = (world - mw[:3, 3]) @ np.linalg.inv(mw[:3, :3]).T
    bb = np.array([list(c) for c in ob.bound_box])
    tol = 1e-4 * max(1.0, np.abs(bb).max())
    assert np.allclose(obj_space.min(0), bb.min(0), atol=tol), (obj_space.min(0), bb.min(0))
    assert np.allclose(obj_space.max(0), bb.max(0), atol=tol), (obj_space.max(0), bb.max(0))
    # And the grid transform Blender reports equals ours (offset removed).
    grid = ob.data.grids[volume.grid_name]
    if hasattr(grid, "matrix_object"):
        ours = np.linalg.inv(mw) @ volume.index_to_world
        ours = ours @ np.linalg.inv(vdb.translation(amin))
        assert np.allclose(np.array(grid.matrix_object), ours, atol=tol)


@needs_openvdb
@pytest.mark.parametrize("rel", SHARED_VDBS)
def test_shared_volume_mapping_matches_bound_box(scene, rel):
    import bpy
    sio = _sio()
    path = shared_file(rel)
    ob = sio.add_volume_from_file(path, scene, density=None)
    ob.location = (1.0, -2.0, 0.5)
    ob.rotation_euler = (0.3, -0.2, 0.7)
    ob.scale = (1.0, 2.0, 0.5)
    bpy.context.view_layer.update()
    v = sio.volume_from_object(ob, scene)
    assert v.density.max() > 0 and v.grid_name == "density"
    _bound_box_check(ob, v, path)


@needs_openvdb
def test_procedural_volume_roundtrip_through_blender(scene, tmp_path):
    import bpy
    sio = _sio()
    src = cumulus((40, 24, 40), seed=5)
    ob = sio.add_volume_object(src, tmp_path, scene, name="Cloud", half_float=True)
    bpy.context.view_layer.update()
    v = sio.volume_from_object(ob, scene)
    _bound_box_check(ob, v, tmp_path / "Cloud.vdb")
    # Same world positions of the densest voxel.
    i_src = np.unravel_index(np.argmax(src.density), src.shape)
    p = src.index_to_world @ np.r_[i_src, 1.0]
    i_new = np.rint(v.world_to_index @ p)[:3].astype(int)
    assert v.density[tuple(i_new)] == pytest.approx(src.density[i_src], abs=1e-3)


def _random_points_in_view(cam: Camera, n=60, seed=0):
    rng = np.random.default_rng(seed)
    o, d = cam.rays()
    h, w = cam.height, cam.width
    rows, cols = rng.integers(0, h, n), rng.integers(0, w, n)
    t = rng.uniform(1.0, 50.0, n)
    return o[rows, cols] + t[:, None] * d[rows, cols]


CAMERA_SETUPS = [
    dict(width=320, height=240, sensor_fit="AUTO"),
    dict(width=200, height=300, sensor_fit="AUTO", lens_mm=28.0),
    dict(width=320, height=180, sensor_fit="HORIZONTAL", shift_x=0.1, shift_y=-0.05),
    dict(width=240, height=320, sensor_fit="VERTICAL", sensor_height_mm=20.0, shift_y=0.2),
    dict(width=300, height=200, sensor_fit="AUTO", pixel_aspect_x=2.0, pixel_aspect_y=1.0, shift_x=-0.15),
    dict(width=160, height=160, sensor_fit="VERTICAL", pixel_aspect_x=1.0, pixel_aspect_y=1.5),
]


@pytest.mark.parametrize("setup", CAMERA_SETUPS, ids=lambda s: "-".join(f"{k}={v}" for k, v in s.items()))
def test_camera_projection_matches_world_to_camera_view(scene, setup):
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    from cloud_inverse.core.io.procedural import look_at
    sio = _sio()
    cam_in = Camera(camera_to_world=look_at((3.0, -12.0, 4.0), (0.5, 0.0, 2.0)), **setup)
    ob = sio.add_camera(cam_in, scene)
    scene.render.resolution_percentage = 50  # the reader must apply the percentage
    ob.scale = (2.0, 2.0, 2.0)  # Blender ignores camera scale for projection
    bpy.context.view_layer.update()
    cam = sio.camera_from_scene(scene)
    assert (cam.width, cam.height) == (setup["width"] // 2, setup["height"] // 2)
    pts = _random_points_in_view(cam)
    ours = cam.project(pts)
    theirs = np.array([list(world_to_camera_view(scene, ob, Vector(p))) for p in pts])
    ref = np.stack([theirs[:, 0] * cam.width, (1.0 - theirs[:, 1]) * cam.height], axis=-1)
    err = np.abs(ours - ref).max()
    assert err < 0.01, f"max projection error {err:.4f} px"


def test_sun_direction_is_minus_z(scene):
    sio = _sio()
    d = np.array([0.3, -0.4, -0.8])
    ob = sio.add_sun(Sun(direction=d), scene, name="Key")
    import bpy
    bpy.context.view_layer.update()
    s = sio.sun_from_object(sio.find_sun_object(scene))
    assert np.allclose(s.direction, d / np.linalg.norm(d), atol=1e-6)
    m = np.array(ob.matrix_world)
    assert np.allclose(-m[:3, 2], s.direction, atol=1e-6)


@needs_openvdb
def test_read_scene_roundtrip(scene, tmp_path):
    sio = _sio()
    core = default_scene((32, 20, 32), width=64, height=48)
    sio.build_scene(core, tmp_path, scene)
    got = sio.read_scene(scene)
    assert np.allclose(got.camera.camera_to_world, core.camera.camera_to_world, atol=1e-5)
    assert (got.camera.width, got.camera.height) == (64, 48)
    assert np.allclose(got.sun.direction, core.sun.direction, atol=1e-6)
    lo, hi = got.volume.world_bounds()
    lo0, hi0 = core.volume.world_bounds()
    assert (lo >= lo0 - 1e-4).all() and (hi <= hi0 + 1e-4).all()  # active box inside the full box
    assert got.meta["volume_object"] == core.volume.name


# -- bad input: one clear line, scene unchanged --------------------------------------------

def _snapshot(scene):
    import bpy
    return (sorted(o.name for o in scene.objects), scene.camera.name if scene.camera else None,
            len(bpy.data.volumes), len(bpy.data.materials), len(bpy.data.images),
            scene.render.resolution_x, scene.world.name if scene.world else None)


def _expect_error(scene, fn, match):
    before = _snapshot(scene)
    with pytest.raises(CloudInverseError, match=match) as e:
        fn()
    msg = str(e.value)
    assert msg and "\n" not in msg
    assert _snapshot(scene) == before
    return msg


def _minimal_scene(scene, tmp_path, with_volume=True, with_cam=True, with_sun=True):
    sio = _sio()
    core = default_scene((24, 16, 24), width=64, height=48)
    if with_volume:
        sio.add_volume_object(core.volume, tmp_path, scene, name="Cloud")
    if with_cam:
        sio.add_camera(core.camera, scene)
    if with_sun:
        sio.add_sun(core.sun, scene, name="Sun")
    return core


@needs_openvdb
def test_missing_vdb_file(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path)
    (tmp_path / "Cloud.vdb").unlink()
    msg = _expect_error(scene, lambda: sio.read_scene(scene), "not found")
    assert "Cloud" in msg


@needs_openvdb
def test_unreadable_vdb_file(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path)
    scene.objects["Cloud"].data.grids.unload()
    (tmp_path / "Cloud.vdb").write_bytes(b"garbage, not OpenVDB")
    _expect_error(scene, lambda: sio.read_scene(scene), "not loaded|cannot read")


@needs_openvdb
def test_volume_without_float_grid(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path, with_volume=False)
    ov = vdb.import_openvdb()
    gi = ov.Int32Grid()
    gi.copyFromArray(np.ones((3, 3, 3), np.int32))
    gi.name = "flags"
    ov.write(str(tmp_path / "ints.vdb"), [gi])
    sio.add_volume_from_file(tmp_path / "ints.vdb", scene, name="Ints", density=None)
    _expect_error(scene, lambda: sio.read_scene(scene), "no float density grid")


def test_orthographic_and_panoramic_cameras_refused(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path, with_volume=False)
    for kind, word in (("ORTHO", "orthographic"), ("PANO", "panoramic")):
        scene.camera.data.type = kind
        _expect_error(scene, lambda: sio.camera_from_scene(scene), word)


def test_no_camera(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path, with_volume=False, with_cam=False)
    _expect_error(scene, lambda: sio.read_scene(scene), "no active camera")


def test_no_sun_and_two_suns(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path, with_volume=False, with_sun=False)
    _expect_error(scene, lambda: sio.read_scene(scene), "no Sun light")
    sio.add_sun(Sun(direction=(0, 0, -1)), scene, name="SunA")
    sio.add_sun(Sun(direction=(0, 1, -1)), scene, name="SunB")
    msg = _expect_error(scene, lambda: sio.read_scene(scene), "2 Sun lights")
    assert "SunA" in msg and "SunB" in msg
    assert sio.find_sun_object(scene, "SunB").name == "SunB"


def test_no_volume_and_two_volumes(scene, tmp_path):
    sio = _sio()
    _minimal_scene(scene, tmp_path, with_volume=False)
    _expect_error(scene, lambda: sio.find_volume_object(scene), "no Volume object")
    if not vdb.have_openvdb():
        return
    core = default_scene((16, 12, 16))
    sio.add_volume_object(core.volume, tmp_path, scene, name="A")
    sio.add_volume_object(core.volume, tmp_path, scene, name="B")
    _expect_error(scene, lambda: sio.find_volume_object(scene), "2 Volume objects")
    assert sio.find_volume_object(scene, "B").name == "B"


@needs_openvdb
def test_frame_sequence_reads_the_current_frame(scene, tmp_path):
    sio = _sio()
    for f in (1, 2, 3):
        vdb.write_vdb(cumulus((16 + 4 * f, 12, 16), seed=f), tmp_path / f"cloud_{f:04d}.vdb")
    ob = sio.add_volume_from_file(tmp_path / "cloud_0001.vdb", scene, name="Seq")
    ob.data.is_sequence = True
    ob.data.frame_start, ob.data.frame_duration = 1, 3
    for f in (3, 1, 2):
        scene.frame_set(f)
        got = sio.volume_from_object(ob, scene)
        want = vdb.read_vdb(tmp_path / f"cloud_{f:04d}.vdb")
        assert got.shape == want.shape and np.array_equal(got.density, want.density)


@needs_openvdb
def test_packed_volume_is_read_from_the_blend(scene, tmp_path):
    import shutil
    import bpy
    sio = _sio()
    src = tmp_path / "dragon.vdb"
    shutil.copy(shared_file(SHARED_VDBS[0]), src)
    ob = sio.add_volume_from_file(src, scene, density=None)
    want = sio.volume_from_object(ob, scene)
    bpy.ops.file.pack_all()
    assert ob.data.packed_file is not None
    src.unlink()
    import tempfile
    before = set(Path(tempfile.gettempdir()).glob("cloud_inverse_packed_*.vdb"))
    got = sio.volume_from_object(ob, scene)
    assert np.array_equal(got.density, want.density)
    assert np.allclose(got.index_to_world, want.index_to_world)
    # the unpacked copy is removed once read: repeated estimates leave nothing behind
    assert set(Path(tempfile.gettempdir()).glob("cloud_inverse_packed_*.vdb")) == before


# -- density in object space: what Cycles integrates --------------------------------------

def _view_depth(core_scene) -> np.ndarray:
    """(H, W) ∫ρ dt along each camera ray (BU), the model's optical depth per unit σ_t."""
    from cloud_inverse.core.precompute.backends.numpy_backend import NumpyBackend
    from cloud_inverse.core.precompute.geometry import prepare_geometry
    geo = prepare_geometry(core_scene)
    hit = np.flatnonzero(geo.t1 > geo.t0)
    out = NumpyBackend().march_primary(geo.density, geo.sun_depth, geo.origins[hit], geo.dirs[hit],
                                       geo.t0[hit], geo.t1[hit], 0.25 * geo.voxel_bu, np.zeros(1))
    d = np.zeros(core_scene.camera.height * core_scene.camera.width)
    d[hit] = out["depth"]
    return d.reshape(core_scene.camera.height, core_scene.camera.width)


@needs_openvdb
@pytest.mark.parametrize("space, scale", [("OBJECT", (0.25, 0.25, 0.25)), ("OBJECT", (0.5, 0.2, 0.35)),
                                          ("WORLD", (0.25, 0.25, 0.25))])
def test_scaled_volume_object_density_is_what_cycles_renders(scene, tmp_path, space, scale):
    """A scaled Volume object (Blender's default render space 'OBJECT' keeps its opacity
    whatever the scale): the core's density × Principled Density gives Cycles' opacity.
    Read without the object-space factor the model saw the cloud 4× too thin here."""
    from cloud_inverse.blender import render
    sio = _sio()
    core = default_scene((32, 20, 32), width=48, height=36)
    vol = cumulus((32, 20, 32), seed=3)
    # The grid 4× larger than the default scene's, the object scaled back to about its size.
    vol.index_to_world = core.volume.index_to_world.copy()
    vol.index_to_world[:3, :] *= 1.0 / np.asarray(scale)[:, None]
    ob = sio.add_volume_object(vol, tmp_path, scene, name="Cloud", density=1.0)
    ob.scale = scale
    ob.rotation_euler = (0.2, -0.3, 0.5)
    ob.data.render.space = space
    sio.add_camera(core.camera, scene)
    sio.add_sun(core.sun, scene, name="Sun")
    import bpy
    bpy.context.view_layer.update()
    got = sio.read_scene(scene)
    f = sio.cycles_density_scale(ob)
    u = np.array(ob.matrix_world)[:3, :3] @ np.full(3, 3 ** -0.5)
    f_expected = 1.0 / np.linalg.norm(u) if space == "OBJECT" else 1.0
    assert f == pytest.approx(f_expected, rel=1e-9)
    sigma = 0.5 / f_expected      # the same optical depths in every case
    ob.data.materials[0].node_tree.nodes["Principled Volume"].inputs["Density"].default_value = sigma
    img, _ = render.render(scene, samples=16, volume_bounces=0, seed=1, film_transparent=True,
                           volume_biased=True)
    alpha = img[..., 3].astype(np.float64)
    tau_model = sigma * _view_depth(got)
    seen = (alpha > 0.05) & (alpha < 0.95) & (tau_model > 0.05)
    assert seen.sum() > 100, "the cloud does not fill the frame"
    # Optical depth where neither saturates: Cycles' −ln(1 − α) against σ_t ∫ρ dt.
    ratio = float(np.median(-np.log1p(-alpha[seen]) / tau_model[seen]))
    print(f"{space} scale {scale}: factor {f:.3f}, optical depth Cycles / model {ratio:.3f} "
          f"(median over {int(seen.sum())} px)")
    assert abs(ratio - 1.0) < 0.05


@needs_openvdb
def test_volume_modifiers_are_reported(scene, tmp_path):
    """A Volume Displace modifier changes what Cycles renders, not the file the model
    reads: read_scene says so in its warnings (the CLI and the panel report them)."""
    sio = _sio()
    _minimal_scene(scene, tmp_path)
    ob = scene.objects["Cloud"]
    assert sio.read_scene(scene).meta["warnings"] == []
    ob.modifiers.new("Wobble", "VOLUME_DISPLACE")
    with pytest.warns(vdb.VdbWarning, match="modifiers"):
        got = sio.read_scene(scene)
    assert any("Wobble" in w for w in got.meta["warnings"])
    ob.modifiers["Wobble"].show_render = False
    assert sio.read_scene(scene).meta["warnings"] == []


@needs_openvdb
def test_grid_not_named_density_is_the_one_cycles_renders_after_apply(scene, tmp_path):
    """A VDB whose only float grid is 'fog': the estimate reads it (with a warning), and
    Apply's material names that grid, or Cycles would render an empty box."""
    from cloud_inverse.blender import apply, render
    from cloud_inverse.core.params import Params
    sio = _sio()
    core = default_scene((24, 16, 24), width=48, height=36)
    path = tmp_path / "fog.vdb"
    vdb.write_vdb(core.volume, path, grid_name="fog")
    ob = sio.add_volume_from_file(path, scene, name="Cloud", density=None)
    sio.add_camera(core.camera, scene)
    sun = sio.add_sun(core.sun, scene, name="Sun")
    with pytest.warns(vdb.VdbWarning, match="'fog'"):
        got = sio.read_scene(scene)
    assert got.volume.grid_name == "fog" and sio.density_grid_name(ob) == "fog"
    apply.apply_candidate(scene, ob, sun, Params(L_in=3.0, g=0.5, sigma_t=2.0, beta=0.9, L_amb=0.1), k_max=4)
    img, _ = render.render(scene, samples=4, volume_bounces=0, seed=1, film_transparent=True,
                           volume_biased=True)
    assert img[..., 3].max() > 0.5, "Cycles renders nothing of the 'fog' grid after Apply"


@needs_openvdb
def test_what_cycles_renders_otherwise_is_reported(scene, tmp_path):
    """A cloud off in renders, depth of field, a lamp besides the sun, another volume,
    the World's fog, a render region: the estimate still runs, and says why Cycles will
    not render what the candidates show."""
    import bpy
    sio = _sio()
    _minimal_scene(scene, tmp_path)
    assert sio.read_scene(scene).meta["warnings"] == []
    lamp = bpy.data.objects.new("Fill", bpy.data.lights.new("Fill", "POINT"))
    scene.collection.objects.link(lamp)
    scene.objects["Cloud"].hide_render = True
    scene.camera.data.dof.use_dof = True
    with pytest.warns(vdb.VdbWarning):
        notes = sio.read_scene(scene).meta["warnings"]
    assert len(notes) == 3 and "disabled in renders" in notes[0] and "depth of field" in notes[1]
    assert "Fill" in notes[2]
    lamp.hide_render = True
    scene.objects["Cloud"].hide_render = False
    scene.camera.data.dof.use_dof = False
    assert sio.read_scene(scene).meta["warnings"] == []
    # another volume, the World's fog, a render region
    fog = bpy.data.objects.new("Fog", bpy.data.volumes.new("Fog"))
    scene.collection.objects.link(fog)
    world = bpy.data.worlds.new("Hazy")
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    wo = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeOutputWorld")
    world.node_tree.links.new(world.node_tree.nodes.new("ShaderNodeVolumePrincipled").outputs[0], wo.inputs["Volume"])
    scene.world = world
    scene.render.use_border = True
    with pytest.warns(vdb.VdbWarning):
        notes = sio.read_scene(scene, volume_name="Cloud").meta["warnings"]
    assert len(notes) == 3 and "Fog" in notes[0] and "fog" in notes[1] and "render region" in notes[2], notes
    # a lamp in a collection the view layer excludes renders nothing: no note
    attic = bpy.data.collections.new("Attic")
    scene.collection.children.link(attic)
    attic.objects.link(bpy.data.objects.new("Old lamp", bpy.data.lights.new("Old lamp", "AREA")))
    bpy.context.view_layer.layer_collection.children["Attic"].exclude = True
    with pytest.warns(vdb.VdbWarning):
        assert not any("Old lamp" in n for n in sio.read_scene(scene, volume_name="Cloud").meta["warnings"])


@needs_openvdb
def test_a_second_cloud_or_sun_that_does_not_render_is_no_choice_to_make(scene, tmp_path):
    """A spare Volume object and a spare sun in a collection the view layer excludes (an
    artist's attic): the one that renders is the cloud, the other the sun, no error."""
    import bpy
    sio = _sio()
    core = _minimal_scene(scene, tmp_path)
    attic = bpy.data.collections.new("Attic")
    scene.collection.children.link(attic)
    spare = sio.add_volume_object(core.volume, tmp_path, scene, name="Spare cloud")
    for c in list(spare.users_collection):
        c.objects.unlink(spare)
    attic.objects.link(spare)
    lamp = bpy.data.objects.new("Spare sun", bpy.data.lights.new("Spare sun", "SUN"))
    attic.objects.link(lamp)
    with pytest.raises(CloudInverseError, match="2 Volume objects"):
        sio.find_volume_object(scene)
    bpy.context.view_layer.layer_collection.children["Attic"].exclude = True
    assert sio.find_volume_object(scene).name == "Cloud" and sio.find_sun_object(scene).name == "Sun"


@needs_openvdb
def test_a_cloud_linked_as_a_collection_instance_is_named_in_the_error(scene, tmp_path):
    """A cloud brought in as a collection instance (an Empty instancing a collection that
    holds the Volume object, which is not in the scene itself): one line saying so and
    what to do, not 'no Volume object'."""
    import bpy
    sio = _sio()
    core = default_scene((24, 16, 24), width=64, height=48)
    lib = bpy.data.collections.new("Cloud asset")
    ob = sio.add_volume_object(core.volume, tmp_path, scene, name="Cloud")
    for c in list(ob.users_collection):
        c.objects.unlink(ob)
    lib.objects.link(ob)
    empty = bpy.data.objects.new("Cloud instance", None)
    empty.instance_type, empty.instance_collection = "COLLECTION", lib
    scene.collection.objects.link(empty)
    msg = _expect_error(scene, lambda: sio.find_volume_object(scene), "collection instance")
    assert "Cloud instance" in msg and "Make Instances Real" in msg
