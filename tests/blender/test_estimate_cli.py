"""`estimate` end to end through the command line, in a subprocess with bpy:
a small procedural scene saved as .blend, a shared photograph, result.json and the
candidate images; --apply writes applied.blend; bad input is a one-line error."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, shared_file

PHOTO = "photos/humus_nissibeach2_negx_cumulus.jpg"

MAKE_BLEND = r"""
import sys, bpy
from cloud_inverse.core.io import procedural
from cloud_inverse.blender import scene_io
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = procedural.default_scene((40, 26, 40), width=64, height=48)
scene_io.build_scene(sc, sys.argv[2])
bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y = 64, 48
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    pytest.importorskip("bpy")
    from cloud_inverse.core.io import vdb
    if not vdb.have_openvdb():
        pytest.skip("OpenVDB's Python module is not available here (the bpy 4.2 wheel ships none)")
    d = tmp_path_factory.mktemp("scene")
    r = _run("-c", MAKE_BLEND, str(d / "scene.blend"), str(d))
    assert r.returncode == 0, r.stderr[-2000:]
    return d / "scene.blend"


FAST = ["--generations", "4", "--spp", "8", "--width", "64", "--top-k", "3"]


@pytest.mark.blender
def test_estimate_writes_result_json_and_candidates(blend, tmp_path):
    photo = shared_file(PHOTO)
    out = tmp_path / "out"
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(blend), "--photo", str(photo), "--out", str(out),
             "--seed", "3", "--cache", str(tmp_path / "cache"), "--apply", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    c = res["candidates"]
    assert 1 <= len(c) <= 3 and [x["rank"] for x in c] == list(range(1, len(c) + 1))
    for x in c:
        assert set(x["params"]) == {"L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a", "c_in"}
        assert len(x["params"]["kappa_a"]) == 3 and len(x["params"]["c_in"]) == 3
        assert (out / x["image"]).is_file() and 0 <= x["O"] <= 2 and 0 <= x["prior"] < 1
    assert "c_in" in res["analysis"] and "estimate_s" in res["timings"]
    assert (out / "applied.blend").is_file()
    assert res["search"]["plausible"] is True and res["search"]["prior_weight"] > 0
    assert res["search"]["light"] == "best" and res["search"]["starts"] == 2
    assert res["scene"]["density_scale"] == 1.0 and res["scene"]["notes"] == []   # a scale-1 object, nothing to say
    assert res["scene"]["volume_object"] and res["scene"]["sun_object"]
    # Refine Best (on by default): the first candidate's image and O from its own quiet terms
    ref = res["search"]["refine"]
    assert c[0]["refined"] and not any(x["refined"] for x in c[1:])
    assert c[0]["O"] == pytest.approx(ref["O"]) and len(ref["sigma_nodes"]) == 4 and len(ref["g_nodes"]) == 4
    assert "refine_s" in res["timings"]


@pytest.mark.blender
def test_estimate_no_plausible_is_the_histogram_alone(blend, tmp_path):
    photo = shared_file(PHOTO)
    out = tmp_path / "out"
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(blend), "--photo", str(photo), "--out", str(out),
             "--cache", str(tmp_path / "cache"), "--no-plausible", "--no-refine", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["search"]["plausible"] is False and res["search"]["prior_weight"] == 0
    o = [x["O"] for x in res["candidates"]]
    assert o == sorted(o) and all(x["prior"] == 0 for x in res["candidates"])
    # --no-refine: every candidate as the search found it
    assert res["search"]["refine"] is None and not any(x["refined"] for x in res["candidates"])


@pytest.mark.blender
def test_estimate_bad_input_is_one_line_error(blend, tmp_path):
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(blend), "--photo", str(tmp_path / "nope.jpg"),
             "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "photo not found" in r.stderr
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(tmp_path / "none.blend"), "--photo", "x",
             "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "scene not found" in r.stderr


@pytest.mark.blender
def test_estimate_bad_input_leaves_no_out_dir(blend, tmp_path):
    """Every input is checked before --out is made, and a run that fails before writing
    anything takes the folders it made back out: bad input leaves nothing behind."""
    photo = shared_file(PHOTO)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 2)   # a JPEG header, then noise
    empty = tmp_path / "empty.blend"
    r = _run("-c", "import bpy, sys; bpy.ops.wm.read_factory_settings(use_empty=True); "
                   "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])", str(empty))
    assert r.returncode == 0, r.stderr[-2000:]
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = {  # name: (blend, photo, --out, what the error says)
        "photo missing": (blend, tmp_path / "nope.jpg", tmp_path / "o1", "photo not found"),
        "photo unreadable": (blend, junk, tmp_path / "o2" / "deep", "photo"),
        "scene without a camera": (empty, photo, tmp_path / "o3", "no active camera"),
        "out under a file": (blend, photo, a_file / "o4", "not a folder"),
        # fails in the search (after DIR was made, before anything is written in it)
        "unknown optimizer": (blend, photo, tmp_path / "o5" / "deep", "unknown optimizer"),
    }
    for name, (b, p, out, needle) in cases.items():
        r = _run("-m", "cloud_inverse", "estimate", "--blend", str(b), "--photo", str(p), "--out", str(out),
                 "--cache", str(tmp_path / "cache"), *FAST, *(["--optimizer", "nope"] if name == "unknown optimizer" else []))
        err = r.stderr.strip()
        assert r.returncode == 2, (name, r.returncode, err[-2000:])
        # one line of error; the warnings printed before it (e.g. the photo's aspect) aside
        errs = [ln for ln in err.splitlines() if not ln.startswith("warning: ")]
        assert len(errs) == 1 and needle in errs[0], (name, err[-2000:])
        assert not out.exists(), f"{name}: {out} was left behind"
    left = {p.name for p in tmp_path.iterdir()} - {"cache"}
    assert left == {"a_file", "empty.blend", "junk.jpg"}, left
