"""core/vdb.py and core/procedural.py: reading the shared VDBs (Blosc, half float,
index boxes not at 0), writing/reading back, bad files; the procedural cloud."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from conftest import shared_file
from cloud_inverse.core.io import vdb
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.io.procedural import CLOUD_WIDTH_BU, cumulus, default_scene

SHARED_VDBS = ["volumes/dragon_fog_sergeneren.vdb", "volumes/openvdb_smoke1_cortex.vdb",
               "volumes/wdas_cloud_sixteenth.vdb"]

needs_openvdb = pytest.mark.skipif(not vdb.have_openvdb(),
                                   reason="OpenVDB's Python module is not available here "
                                          "(the bpy 4.2 wheel ships none)")


@needs_openvdb
@pytest.mark.parametrize("rel", SHARED_VDBS)
def test_shared_vdb_reads(rel):
    path = shared_file(rel)
    ov = vdb.import_openvdb()
    g = ov.read(str(path), "density")
    bmin, bmax = g.evalActiveVoxelBoundingBox()
    v = vdb.read_vdb(path)
    assert v.grid_name == "density"
    assert v.shape == tuple(int(b - a + 1) for a, b in zip(bmin, bmax))
    assert v.density.dtype == np.float32 and v.density.max() > 0
    # Voxel values and their world positions agree with OpenVDB's own accessor/transform.
    acc = g.getConstAccessor()
    rng = np.random.default_rng(0)
    nz = np.argwhere(v.density > 0)
    for ijk in nz[rng.choice(len(nz), 20, replace=False)]:
        raw = tuple(int(a + b) for a, b in zip(ijk, bmin))
        assert v.density[tuple(ijk)] == pytest.approx(acc.getValue(raw), abs=1e-6)
        world = v.index_to_world @ np.r_[ijk, 1.0]
        assert np.allclose(world[:3], g.transform.indexToWorld(raw), atol=1e-4)


def test_shared_files_cover_the_formats():
    """The three shared files are the formats the reader must handle."""
    if not vdb.have_openvdb():
        pytest.skip("OpenVDB's Python module is not available here")
    ov = vdb.import_openvdb()
    metas = {rel: ov.readAllGridMetadata(str(shared_file(rel)))[0].metadata for rel in SHARED_VDBS}
    assert any(m.get("is_saved_as_half_float") for m in metas.values())
    assert any("blosc" in str(m.get("file_compression", "")) for m in metas.values())
    assert any(min(m["file_bbox_min"]) != 0 for m in metas.values())


@needs_openvdb
def test_object_matrix_is_applied_after_grid_transform():
    path = shared_file(SHARED_VDBS[0])
    a = vdb.read_vdb(path)
    obj = np.array([[0, -2, 0, 1], [2, 0, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1.0]])
    b = vdb.read_vdb(path, object_matrix=obj)
    assert np.allclose(b.index_to_world, obj @ a.index_to_world)


@needs_openvdb
def test_write_read_roundtrip(tmp_path):
    v = cumulus((40, 24, 40), seed=3)
    for half in (False, True):
        p = vdb.write_vdb(v, tmp_path / f"c{int(half)}.vdb", half_float=half)
        w = vdb.read_vdb(p)
        # w holds the active box only: map its voxels back into v through world space.
        idx = np.argwhere(np.ones(w.shape, bool))
        world = idx @ w.index_to_world[:3, :3].T + w.index_to_world[:3, 3]
        back = (world - v.index_to_world[:3, 3]) @ np.linalg.inv(v.index_to_world[:3, :3]).T
        iv = np.rint(back).astype(int)
        assert np.allclose(back, iv, atol=1e-4)
        tol = 1e-3 if half else 0
        assert np.abs(v.density[tuple(iv.T)] - w.density.reshape(-1)).max() <= tol
        assert np.isclose(w.density.sum(), v.density.sum(), rtol=1e-3)


@needs_openvdb
def test_bad_files(tmp_path):
    with pytest.raises(CloudInverseError, match="not found"):
        vdb.read_vdb(tmp_path / "missing.vdb")
    bad = tmp_path / "bad.vdb"
    bad.write_bytes(b"definitely not a vdb")
    with pytest.raises(CloudInverseError, match="cannot read"):
        vdb.read_vdb(bad)
    ov = vdb.import_openvdb()
    # No float grid at all.
    gi = ov.Int32Grid()
    gi.copyFromArray(np.ones((3, 3, 3), np.int32))
    gi.name = "flags"
    ov.write(str(tmp_path / "ints.vdb"), [gi])
    with pytest.raises(CloudInverseError, match="no float density grid") as e:
        vdb.read_vdb(tmp_path / "ints.vdb")
    assert "\n" not in str(e.value)
    # An empty float grid.
    ge = ov.FloatGrid()
    ge.name = "density"
    ov.write(str(tmp_path / "empty.vdb"), [ge])
    with pytest.raises(CloudInverseError, match="empty"):
        vdb.read_vdb(tmp_path / "empty.vdb")


@needs_openvdb
def test_first_float_grid_is_used_with_a_warning(tmp_path):
    ov = vdb.import_openvdb()
    gi = ov.Int32Grid()
    gi.copyFromArray(np.ones((2, 2, 2), np.int32))
    gi.name = "flags"
    gf = ov.FloatGrid()
    gf.copyFromArray(np.full((4, 3, 2), 0.5, np.float32))
    gf.name = "smoke"
    ov.write(str(tmp_path / "smoke.vdb"), [gi, gf])
    with pytest.warns(vdb.VdbWarning, match="smoke"):
        v = vdb.read_vdb(tmp_path / "smoke.vdb")
    assert v.grid_name == "smoke" and v.shape == (4, 3, 2)
    with pytest.raises(CloudInverseError, match="no grid named"):
        vdb.read_vdb(tmp_path / "smoke.vdb", grid="density")


@needs_openvdb
def test_negative_values_read_as_zero_and_level_sets_refused(tmp_path):
    """A simulation cache's small negatives are read as 0 (Cycles clamps σ·density at 0),
    with a warning; a level set (signed distance, negative inside) is no density."""
    ov = vdb.import_openvdb()
    a = np.full((4, 3, 2), 0.5, np.float32)
    a[0, 0, 0], a[1, 2, 1] = -1e-4, -0.02
    g = ov.FloatGrid()
    g.copyFromArray(a)
    g.name = "density"
    ov.write(str(tmp_path / "sim.vdb"), [g])
    with pytest.warns(vdb.VdbWarning, match="2 negative values"):
        v = vdb.read_vdb(tmp_path / "sim.vdb")
    assert v.density.min() == 0.0 and v.density[0, 0, 1] == 0.5
    g.gridClass = ov.GridClass.LEVEL_SET
    ov.write(str(tmp_path / "sdf.vdb"), [g])
    with pytest.raises(CloudInverseError, match="level set"):
        vdb.read_vdb(tmp_path / "sdf.vdb")


def test_cumulus_is_seeded_and_resolution_independent():
    a = cumulus((48, 30, 48), seed=1)
    b = cumulus((48, 30, 48), seed=1)
    c = cumulus((48, 30, 48), seed=2)
    assert np.array_equal(a.density, b.density)
    assert not np.array_equal(a.density, c.density)
    assert 0.0 <= a.density.min() and a.density.max() <= 1.0 and a.density.max() > 0.5
    lo, hi = a.world_bounds()
    assert np.allclose(hi[0] - lo[0], CLOUD_WIDTH_BU) and np.isclose(lo[2], 0.0)
    # The same seed at twice the resolution is the same cloud: similar occupied fraction
    # and centre of mass.
    f = cumulus((96, 60, 96), seed=1)

    def com(v):
        idx = np.argwhere(v.density > 0.05)
        w = v.density[v.density > 0.05]
        p = idx @ v.index_to_world[:3, :3].T + v.index_to_world[:3, 3]
        return (p * w[:, None]).sum(0) / w.sum()

    assert np.linalg.norm(com(a) - com(f)) < 0.5  # BU, on a 20-BU cloud
    assert abs((a.density > 0.05).mean() - (f.density > 0.05).mean()) < 0.02


def test_cumulus_shape():
    v = cumulus((64, 40, 64), seed=0)
    d = v.density
    assert (d[[0, -1]] == 0).all() and (d[:, [0, -1]] == 0).all() and (d[:, :, [0, -1]] == 0).all()
    occ = (d > 0.05).mean()
    assert 0.02 < occ < 0.4
    # Flat base: the lowest occupied layer is occupied over a wide area, far more than
    # the top layer (index axis 1 is up).
    rows = (d > 0.05).sum(axis=(0, 2))
    first = int(np.argmax(rows > 0))
    last = len(rows) - 1 - int(np.argmax(rows[::-1] > 0))
    assert rows[first + 1] > 5 * max(rows[last], 1)
    assert np.allclose(v.index_to_world[:3, :3] @ [0, 1, 0], [0, 0, v.voxel_size()[1]])


def test_cumulus_256_in_reasonable_time():
    import time
    t = time.perf_counter()
    v = cumulus((256, 256, 256), seed=0)
    dt = time.perf_counter() - t
    assert v.shape == (256, 256, 256) and v.density.max() > 0.5
    print(f"cumulus 256^3: {dt:.2f} s")  # reported, not asserted (shared machine)


def test_default_scene_frames_the_cloud():
    sc = default_scene((48, 30, 48), width=160, height=120, seed=0)
    v = sc.volume
    idx = np.argwhere(v.density > 0.05)
    pts = idx @ v.index_to_world[:3, :3].T + v.index_to_world[:3, 3]
    px = sc.camera.project(pts)
    assert (px[:, 0] > 0).all() and (px[:, 0] < 160).all()
    assert (px[:, 1] > 0).all() and (px[:, 1] < 120).all()
    # The cloud covers a good part of the frame, and the sun lights from above.
    assert np.ptp(px[:, 0]) > 0.4 * 160
    assert sc.sun.direction[2] < -0.3


@pytest.mark.parametrize("scale", [0.05, 1.0, 40.0])
def test_scene_for_volume_frames_any_volume(scale):
    from cloud_inverse.core.io.procedural import scene_for_volume
    from cloud_inverse.core.scene import Volume
    base = cumulus((32, 20, 32), seed=4)
    m = base.index_to_world.copy()
    m[:3] *= scale  # the same cloud, scaled (and moved) in world space
    vol = Volume(density=base.density, index_to_world=m)
    sc = scene_for_volume(vol, 96, 64)
    idx = np.argwhere(vol.density > 0.05)
    px = sc.camera.project(idx @ m[:3, :3].T + m[:3, 3])
    assert (px > 0).all() and (px[:, 0] < 96).all() and (px[:, 1] < 64).all()
    assert np.ptp(px[:, 0]) > 0.3 * 96
    lo, hi = vol.world_bounds()
    d = np.linalg.norm(sc.camera.position - 0.5 * (lo + hi))
    assert sc.camera.clip_start < 0.5 * d < sc.camera.clip_end


@needs_openvdb
def test_scene_for_shared_volume():
    from cloud_inverse.core.io.procedural import scene_for_volume
    vol = vdb.read_vdb(shared_file("volumes/wdas_cloud_sixteenth.vdb"))
    sc = scene_for_volume(vol, 64, 48)
    idx = np.argwhere(vol.density > 0.1)
    px = sc.camera.project(idx @ vol.index_to_world[:3, :3].T + vol.index_to_world[:3, 3])
    inside = (px[:, 0] > 0) & (px[:, 0] < 64) & (px[:, 1] > 0) & (px[:, 1] < 48)
    assert inside.mean() > 0.99
