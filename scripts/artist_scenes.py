"""Artists' own scenes through the command line: does Cycles render what the panel shows?

    .venv/bin/python scripts/artist_scenes.py [--only A B …] [--out DIR] [--samples N]
                                              [--path-factor F] [--no-refine] [--data ../shared/data]

Each case is a .blend built the way an artist or a TD builds one, not with the
project's own helpers: a Volume object reading a shared VDB in place, scaled (uniformly,
non-uniformly, or through a parent), rotated, in the volume's Object or World render
space, with a plain Principled Volume; a camera aimed at it and a sun lamp; the render
resolution at the photograph's aspect. Then, as a user would, ``python -m cloud_inverse
estimate --blend scene.blend --photo P --out DIR/<case>/est --apply`` in its own process,
and Cycles on ``applied.blend`` (``--samples``, denoised) at the model's size; the best
candidate's image (the PNG the panel shows) against that render over the cloud pixels:
O (eq. 2 on display histograms), relative RMSE, and the render's mean over the model's.
DIR/result.json holds a row per case, DIR/<case>/cmp.png the candidate beside its render.
No random choice but the estimate's seed (0). The VDBs and photographs are third-party
files read in place (../shared/data/LICENSES.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

#: (VDB stem, object scale, Euler rotation (rad), photograph, sun (elevation, azimuth °),
#: view direction from the cloud to the camera, extra): the ways artists place a VDB
CASES = {
    "A": dict(vdb="openvdb_smoke1_cortex", scale=(0.05,) * 3, rot=(0.3, 0.0, 0.8),
              photo="commons_cumulus_clouds_in_the_sky_cc0.jpg", sun=(50, -30), view=(0, -1, 0.2)),
    "B": dict(vdb="wdas_cloud_sixteenth", scale=(0.01,) * 3, rot=(0.0, 0.0, 0.6),
              photo="polyhaven_rhodes_memorial_negz_cumulus.png", sun=(40, 120), view=(0.3, -1, -0.1)),
    "C": dict(vdb="dragon_fog_sergeneren", scale=(2.0,) * 3, rot=(0.0, 0.0, 0.0),
              photo="humus_maskonaive_negx_cumulus.jpg", sun=(60, 200), view=(-0.5, -1, 0.3)),
    "D": dict(vdb="wdas_cloud_sixteenth", scale=(1.0,) * 3, parent=0.02, rot=(0.0, 0.0, -0.4),
              photo="humus_nissibeach2_negx_cumulus.jpg", sun=(25, 80), view=(0, -1, 0.0)),
    "E": dict(vdb="wdas_cloud_sixteenth", scale=(0.02, 0.02, 0.01), rot=(0.0, 0.0, 0.2),
              photo="commons_cumulonimbus_malpensa_ximonic.jpg", sun=(70, 10), view=(0.2, -1, 0.1)),
    "F": dict(vdb="openvdb_smoke1_cortex", scale=(0.1,) * 3, rot=(0.0, 0.4, 0.0), space="WORLD",
              photo="polyhaven_the_sky_is_on_fire_negx_sunset.png", sun=(8, 270), view=(-0.3, -1, 0.1)),
}


def build(case: dict, data: Path, blend: Path) -> None:
    """Save the case's scene to ``blend``: plain bpy, as an artist builds it."""
    import bpy
    import cv2
    import mathutils
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    sc = bpy.context.scene
    h, w = cv2.imread(str(data / "photos" / case["photo"])).shape[:2]
    sc.render.resolution_x, sc.render.resolution_y = 320, 2 * round(160 * h / w)
    vol = bpy.data.volumes.new("Cloud")
    vol.filepath = str(data / "volumes" / (case["vdb"] + ".vdb"))
    vol.render.space = case.get("space", "OBJECT")
    ob = bpy.data.objects.new("Cloud", vol)
    sc.collection.objects.link(ob)
    ob.rotation_euler, ob.scale = case["rot"], case["scale"]
    if "parent" in case:
        rig = bpy.data.objects.new("Rig", None)
        sc.collection.objects.link(rig)
        rig.scale, rig.location = (case["parent"],) * 3, (3.0, 1.0, 2.0)
        ob.parent = rig
    mat = bpy.data.materials.new("Smoke")
    nt = mat.node_tree if mat.node_tree is not None else None
    if nt is None:                    # 4.x: a material gets its tree from use_nodes
        mat.use_nodes = True
        nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    pv, out = nt.nodes.new("ShaderNodeVolumePrincipled"), nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    vol.materials.append(mat)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    sc.collection.objects.link(cam)
    sc.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sc.collection.objects.link(sun)
    el, az = (math.radians(a) for a in case["sun"])
    to_sun = mathutils.Vector((math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)))
    sun.rotation_euler = to_sun.to_track_quat("Z", "Y").to_euler()
    bpy.context.view_layer.update()
    corners = [ob.matrix_world @ mathutils.Vector(c) for c in ob.bound_box]
    centre = sum(corners, mathutils.Vector()) / 8
    size = max((a - b).length for a in corners for b in corners)
    cam.location = centre + 1.3 * size * mathutils.Vector(case["view"]).normalized()
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam.data.clip_start, cam.data.clip_end = 0.001 * size, 10.0 * size
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))


def check(name: str, case: dict, data: Path, out: Path, samples: int, path_factor: int,
          refine: bool = True) -> dict:
    """Build, estimate --apply, render applied.blend; the row of DIR/result.json."""
    import bpy
    import cv2
    import numpy as np
    from cloud_inverse.blender import render, scene_io
    from cloud_inverse.commands import common
    from cloud_inverse.core.colour import srgb_to_linear
    from cloud_inverse.core.precompute import PrecomputeConfig
    from cloud_inverse.core.precompute.cache import cached_precompute
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    build(case, data, folder / "scene.blend")
    cmd = [sys.executable, "-m", "cloud_inverse", "estimate", "--blend", str(folder / "scene.blend"),
           "--photo", str(data / "photos" / case["photo"]), "--out", str(folder / "est"), "--apply",
           "--path-factor", str(path_factor)] + ([] if refine else ["--no-refine"])
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    est_s = time.perf_counter() - t
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith(("warning", "error", "best O"))]
    if r.returncode != 0:
        return {"case": name, "rc": r.returncode, "messages": lines}
    res = json.loads((folder / "est" / "result.json").read_text())
    best, refined = res["candidates"][0], res["search"].get("refine")
    bpy.ops.wm.open_mainfile(filepath=str(folder / "est" / "applied.blend"))
    scene = bpy.context.scene
    png = cv2.cvtColor(cv2.imread(str(folder / "est" / best["image"])), cv2.COLOR_BGR2RGB)
    core = scene_io.read_scene(scene)           # at the model's size, as estimate sized it
    cam = dataclasses.replace(core.camera, width=png.shape[1], height=png.shape[0])
    pre = cached_precompute(dataclasses.replace(core, camera=cam), PrecomputeConfig(path_factor=path_factor))
    img, render_s = render.render(scene, samples=samples, seed=1, denoise=True, resolution=(pre.width, pre.height))
    cyc = np.clip(img[..., :3], 0.0, None)
    common.write_png(folder / "cycles.png", cyc)
    model, mask = srgb_to_linear(png / 255.0), pre.mask()
    O, rmse = common.compare_images(model, cyc, mask)
    tiles = [(png, "candidate 1 (model)", f"O {best['O']:.3f}"),
             (common.srgb8(cyc), f"Cycles, {samples} spp", f"vs model O {O:.3f}")]
    common.write_png(folder / "cmp.png", common.contact_sheet(tiles))
    return {"case": name, "rc": 0, "vdb": case["vdb"], "scale": case["scale"], "parent": case.get("parent"),
            "space": case.get("space", "OBJECT"), "photo": case["photo"], "best_O": round(best["O"], 4),
            "params": best["params"], "model_vs_cycles_O": round(O, 4), "rmse": round(rmse, 4),
            "mean_ratio": round(float(cyc[mask].mean() / max(model[mask].mean(), 1e-12)), 4),
            "cloud_px": int(mask.sum()), "estimate_s": round(est_s, 1), "render_s": round(render_s, 1),
            "refine": None if refined is None else {k: refined[k] for k in ("O_full", "O_quiet", "O", "precompute_s")},
            "messages": lines}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", default=sorted(CASES), choices=sorted(CASES))
    ap.add_argument("--out", default="artist_scenes")
    ap.add_argument("--samples", type=int, default=64, help="Cycles samples of the applied render, denoised")
    ap.add_argument("--path-factor", type=int, default=1, help="estimate --path-factor (the panel's Path Factor)")
    ap.add_argument("--no-refine", action="store_true", help="estimate --no-refine (no Refine Best)")
    ap.add_argument("--data", default=str(DATA))
    args = ap.parse_args(argv)
    data, out = Path(args.data), Path(args.out)
    if not (data / "volumes").is_dir():
        print(f"error: no shared data at {data} (the VDBs and photographs are read from there)")
        return 2
    sys.path.insert(0, str(ROOT))
    rows = []
    for name in args.only:
        row = check(name, CASES[name], data, out, args.samples, args.path_factor, refine=not args.no_refine)
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
    (out / "result.json").write_text(json.dumps(rows, indent=1, default=str))
    ok = [r for r in rows if r["rc"] == 0]
    if ok:
        print("model vs Cycles O: " + ", ".join(f"{r['case']} {r['model_vs_cycles_O']:.3f}" for r in ok))
    return 0 if len(ok) == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
