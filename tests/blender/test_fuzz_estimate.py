"""Fuzz ``estimate`` with odd scenes and output paths, few and small: each
case is a subprocess on a tiny procedural scene and must exit 0 with a sane
result.json or 2 with a one-line reason; never a traceback; the .blend and the
photo byte-identical afterwards; nothing written outside --out and the cache."""
from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

#: scene variants: name → Python run on the base scene before saving it
VARIANTS = {
    "base": "",
    "pct1": "scene.render.resolution_percentage = 1",          # 64×48 at 1 % rounds to 0×0
    "clip_short": "scene.camera.data.clip_end = 1.0",            # ends before the cloud
    "clip_far_start": "scene.camera.data.clip_start = 1e4; scene.camera.data.clip_end = 2e4",
    # the camera 4× and 12× as far along its view ray: a few dozen cloud pixels, then a handful
    "far_camera": "_back(scene.camera, 4.0)",
    "farther_camera": "_back(scene.camera, 12.0)",
    "dense": "",                                                 # densities ×10⁴ (set before building)
    # scenes without or with several cameras, suns, clouds; cameras that are not perspective
    "no_camera": "bpy.data.objects.remove(scene.camera)",
    "no_sun": "bpy.data.objects.remove(_first('LIGHT'))",
    "two_suns": "_copy(_first('LIGHT'))",
    "two_volumes": "_copy(_first('VOLUME'))",
    "two_cameras": "scene.camera = _copy(scene.camera)",        # the active one is used
    "ortho": "scene.camera.data.type = 'ORTHO'",
    "panoramic": "scene.camera.data.type = 'PANO'",
    # the .vdb rewritten after the scene is built: NaN, no active voxel, a vector density
    "nan_grid": "_rewrite_grid(scene, 'nan')",
    "empty_grid": "_rewrite_grid(scene, 'empty')",
    "vector_grid": "_rewrite_grid(scene, 'vector')",
}

MAKE_BLENDS = r"""
import sys, bpy
from cloud_inverse.core.io import procedural
from cloud_inverse.blender import scene_io
folder, variants = sys.argv[1], eval(sys.argv[2])
def _back(cam, k):
    c = __import__("mathutils").Vector(sc.volume.world_bounds()[0] + sc.volume.world_bounds()[1]) / 2
    cam.location = c + (cam.location - c) * k
    cam.data.clip_end = 1e6
def _first(kind):
    return next(o for o in bpy.context.scene.objects if o.type == kind)
def _copy(ob):
    c = ob.copy(); c.data = ob.data.copy(); bpy.context.scene.collection.objects.link(c)
    return c
def _rewrite_grid(scene, kind):
    import numpy as np
    from cloud_inverse.core.io.vdb import import_openvdb
    vdb = import_openvdb()
    blob = np.zeros((8, 8, 8), np.float32); blob[2:6, 2:6, 2:6] = 1.0
    g = vdb.Vec3SGrid() if kind == "vector" else vdb.FloatGrid()
    g.name = "density"
    g.copyFromArray(np.ones((4, 4, 4, 3), np.float32) if kind == "vector" else blob * (kind != "empty"))
    if kind == "nan":             # copyFromArray leaves NaN voxels off: set one on by hand
        g.getAccessor().setValueOn((3, 3, 3), float("nan"))
    vdb.write(bpy.path.abspath(_first("VOLUME").data.filepath), grids=[g])
for name, code in variants.items():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = procedural.default_scene((24, 16, 24), width=64, height=48)
    if name == "dense":
        import dataclasses
        sc = dataclasses.replace(sc, volume=dataclasses.replace(sc.volume, density=sc.volume.density * 1e4))
    import os
    os.makedirs(f"{folder}/{name}_vdb")
    scene_io.build_scene(sc, f"{folder}/{name}_vdb")   # one .vdb per variant
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    exec(code)
    bpy.ops.wm.save_as_mainfile(filepath=f"{folder}/{name}.blend")
"""

FAST = ["--generations", "2", "--spp", "4", "--top-k", "2", "--optimizer", "ga"]


def _run(*args, timeout=300):
    # env: Python's copy of the environment. The bpy this process imported (the fixture)
    # setenv()s OCIO in C, which a child would inherit, and Blender then logs "Using
    # config from OCIO" on stdout: the test's doing, not a user's
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    pytest.importorskip("bpy")
    cv2 = pytest.importorskip("cv2")
    from cloud_inverse.core.io import vdb
    if not vdb.have_openvdb():
        pytest.skip("OpenVDB's Python module is not available here")
    d = tmp_path_factory.mktemp("fuzz_inputs")
    r = _run("-c", MAKE_BLENDS, str(d), repr(VARIANTS))
    assert r.returncode == 0, r.stderr[-2000:]
    y, x = np.mgrid[0:96, 0:128]
    blob = np.exp(-(((x - 64) / 30.0) ** 2 + ((y - 48) / 20.0) ** 2))[..., None]
    sky = np.array([230, 115, 60], np.float64)          # BGR: blue sky
    img = sky * (1 - blob) + 235 * blob + np.random.default_rng(16).normal(0, 2, (96, 128, 1))
    assert cv2.imwrite(str(d / "photo.png"), np.clip(img, 0, 255).astype(np.uint8))
    assert cv2.imwrite(str(d / "white.png"), np.full((96, 128, 3), 255, np.uint8))
    return d


def _digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _estimate(inputs, work, blend="base", photo="photo.png", extra=(), out=None, cache=None, stdout=False):
    """Run estimate under the contract; → (rc, stderr, out folder[, stdout])."""
    out = out or work / "out"
    cache = cache or work / "cache"
    before = _digest(inputs)
    outside = {p for p in work.iterdir()} - {out, cache}
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(inputs / f"{blend}.blend"),
             "--photo", str(inputs / photo), "--out", str(out), "--cache", str(cache), *FAST, *extra)
    assert "Traceback" not in r.stderr + r.stdout, r.stderr[-3000:]
    assert r.returncode in (0, 2), r.stderr[-3000:]
    if r.returncode == 2:
        errors = [ln for ln in r.stderr.strip().splitlines() if "error:" in ln]
        assert len(errors) == 1, r.stderr
    else:
        res = json.loads((out / "result.json").read_text())
        for c in res["candidates"]:
            assert 0 <= c["O"] <= 2 and (out / c["image"]).is_file()
            assert all(math.isfinite(v) for v in (c["params"][k] for k in ("L_in", "g", "sigma_t", "beta", "L_amb")))
    assert _digest(inputs) == before, "an input changed"
    assert {p for p in work.iterdir()} - {out, cache} == outside, "files left outside --out and the cache"
    return (r.returncode, r.stderr, out) + ((r.stdout,) if stdout else ())


@pytest.mark.blender
@pytest.mark.parametrize("blend,needle", [
    ("pct1", "rounds to 0×0 px"),
    ("clip_short", "Clip End"),
    ("clip_far_start", "Clip Start"),
])
def test_estimate_refuses_a_scene_it_cannot_match(inputs, tmp_path, blend, needle):
    rc, err, out = _estimate(inputs, tmp_path, blend)
    assert rc == 2 and needle in err and not out.exists(), err


@pytest.mark.blender
@pytest.mark.parametrize("blend,needle", [
    ("no_camera", "no active camera"),
    ("no_sun", "no Sun light"),
    ("two_suns", "2 Sun lights"),
    ("two_volumes", "2 Volume objects"),
    ("ortho", "only perspective cameras"),
    ("panoramic", "only perspective cameras"),
    ("nan_grid", "NaN"),
    ("empty_grid", "empty"),
    ("vector_grid", "no float density grid"),
])
def test_estimate_refuses_a_scene_without_what_it_needs(inputs, tmp_path, blend, needle):
    rc, err, out = _estimate(inputs, tmp_path, blend)
    assert rc == 2 and needle in err and not out.exists(), err


@pytest.mark.blender
def test_estimate_with_two_cameras_uses_the_active_one(inputs, tmp_path):
    rc, err, out = _estimate(inputs, tmp_path, "two_cameras")
    assert rc == 0, err
    res = json.loads((out / "result.json").read_text())
    assert res["model"]["width"] == 64 and res["model"]["cloud_pixels"] > 0


@pytest.mark.blender
def test_estimate_apply_prints_only_what_a_user_can_act_on(inputs, tmp_path):
    """No chatter (Blender's "Info: Saved copy as …", "Read blend: …", compiler output,
    nanobind's leak report): stdout is the result, stderr one "warning:" line each, and
    Apply's warnings (κ_a's World Volume, …) reach the terminal, not only result.json."""
    rc, err, out, text = _estimate(inputs, tmp_path, extra=["--apply", "--seed", "2"], stdout=True)
    assert rc == 0 and (out / "applied.blend").is_file(), err
    lines = text.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("best O = ") and lines[1].startswith("wrote "), text
    assert all(ln.startswith("warning: ") for ln in err.strip().splitlines()), err
    applied = json.loads((out / "result.json").read_text())["applied"]["warnings"]
    assert all(f"warning: apply: {w}" in err for w in applied), err


@pytest.mark.blender
def test_estimate_on_a_tiny_cloud_warns_then_refuses(inputs, tmp_path):
    rc, err, _ = _estimate(inputs, tmp_path, "far_camera")
    assert rc == 0 and "warning: the cloud covers only" in err, err
    rc, err, out = _estimate(inputs, tmp_path, "farther_camera", out=tmp_path / "out2")
    assert rc == 2 and "at least" in err and not out.exists(), err


@pytest.mark.blender
@pytest.mark.parametrize("occupy", ["cache_is_file", "cache_parent_is_file", "out_is_file", "result_is_folder",
                                    "candidate_is_folder"])
def test_estimate_checks_its_folders_before_the_precompute(inputs, tmp_path, occupy):
    cache, out = tmp_path / "cache", tmp_path / "out"
    if occupy == "cache_is_file":
        cache.write_text("mine")
    elif occupy == "cache_parent_is_file":
        cache.write_text("mine")
        cache = cache / "sub"
    elif occupy == "out_is_file":
        out.write_text("mine")
    elif occupy == "result_is_folder":
        (out / "result.json").mkdir(parents=True)
    else:
        (out / "candidate_01.png").mkdir(parents=True)
    rc, err, _ = _estimate(inputs, tmp_path, out=out, cache=cache)
    assert rc == 2 and "precompute" not in err, err
    assert "Clip" not in err and any(s in err for s in ("is a file", "is a folder", "not a folder")), err


@pytest.mark.blender
def test_estimate_reused_out_is_fresh_and_warns(inputs, tmp_path):
    """A rerun into the same --out removes what a previous run wrote (and nothing
    else); the photo analysis' warnings reach stderr."""
    out = tmp_path / "out"
    out.mkdir()
    for stale in ("candidate_07.png", "applied.blend", "composite.png", "result.json"):
        (out / stale).write_text("stale")
    (out / "notes.txt").write_text("mine")
    rc, err, _ = _estimate(inputs, tmp_path, photo="white.png", out=out)
    assert rc == 0, err
    assert "warning:" in err, err
    assert not (out / "candidate_07.png").exists() and not (out / "applied.blend").exists()
    assert not (out / "composite.png").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "result.json").read_text())["candidates"]


@pytest.mark.blender
def test_estimate_follows_the_density_scale(inputs, tmp_path):
    """Densities ×10⁴: σ_t's range shrinks ×10⁻⁴ and L_amb's with it (past the band of
    params.AMBIENT_SIGMA_BAND), so the search finds
    as good a match as on the plain grid (not every candidate saturated, O = 2)."""
    rc, err, out = _estimate(inputs, tmp_path, "base", extra=["--seed", "1"])
    assert rc == 0, err
    plain = json.loads((out / "result.json").read_text())
    rc, err, out = _estimate(inputs, tmp_path, "dense", extra=["--seed", "1"], out=tmp_path / "dense")
    assert rc == 0, err
    dense = json.loads((out / "result.json").read_text())
    assert dense["ranges"]["sigma_t"][1] == pytest.approx(plain["ranges"]["sigma_t"][1] * 1e-4)
    assert dense["ranges"]["L_amb"][1] <= 0.01 * plain["ranges"]["L_amb"][1]  # params.ambient_upper
    print("O plain", plain["candidates"][0]["O"], "dense", dense["candidates"][0]["O"])
    assert dense["candidates"][0]["O"] < 1.0 and dense["candidates"][0]["O"] < plain["candidates"][0]["O"] + 0.3


@pytest.mark.blender
def test_estimate_never_overwrites_its_inputs(inputs, tmp_path):
    """--out holding the scene as applied.blend: refused, the scene untouched."""
    import shutil
    work = tmp_path / "work"
    work.mkdir()
    shutil.copy(inputs / "base.blend", work / "applied.blend")
    shutil.copytree(inputs / "base_vdb", work / "base_vdb")
    before = (work / "applied.blend").read_bytes()
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(work / "applied.blend"), "--photo",
             str(inputs / "photo.png"), "--out", str(work), "--cache", str(tmp_path / "cache"), *FAST)
    assert r.returncode == 2 and "is an input" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert (work / "applied.blend").read_bytes() == before
