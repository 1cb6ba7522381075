"""The sunset demo sequence (issue 14, point 6) and the keyed timing against one estimate.

    .venv/bin/python scripts/sunset_demo.py [--out /tmp/sunset] [--shape 194,122,194]
        [--size 320x240] [--samples 64] [--frames 1,25,50,75,100] [--turn 40]
        [--keys 1:PHOTO,50:PHOTO,100:PHOTO] [--method sky_model] [--skip-single] [--spp N]
        [--no-render] [--check-samples N [--check-between-samples M] [--check-denoise]]

Builds the procedural cumulus of ``--shape`` voxels (the bench's by default) framed at
``--size``, with its sun animated from high (frame 1) to low (the last frame: turned
``--turn`` degrees down about the world X axis), saves OUT/scene.blend, then runs
``estimate --key …`` on it with three shared photographs from day to sunset (``--apply``,
a fresh cache: every key precomputes and stores its terms), and one plain ``estimate
--photo`` of the first key for comparison, as a user runs it: into its own fresh cache
(it precomputes and stores too). Renders ``applied.blend`` in Cycles at the
``--frames`` (``--samples`` spp, denoised) and writes OUT/strip.png: the key photos over
the frames, each captioned. Prints one JSON line: the timings and per-key O.

``--check-samples N`` adds issue 14's point-5 check at this size (OUT/check.json): at each
key, Cycles at N spp (the experiments' 0.01 px filter; denoised with ``--check-denoise``,
as an artist renders, else raw) against that key's
chosen candidate image (the model's image the panel shows: its own sun, parameters and
sky) over its cloud pixels — O, O after a 3×3 box on both, the mean ratio; and at the
frame halfway between two adjacent keys (``--check-between-samples``, 128 spp: only
means are asked of it), the cloud's and the sky's mean colour per channel between the
two keys' renders.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PHOTOS = REPO.parent / "shared" / "data" / "photos"
DEFAULT_KEYS = (f"1:{PHOTOS / 'commons_cumulonimbus_malpensa_ximonic.jpg'},"
                f"50:{PHOTOS / 'commons_sunnystormcloud_versageek_sunset.jpg'},"
                f"100:{PHOTOS / 'polyhaven_the_sky_is_on_fire_negx_sunset.png'}")

MAKE = r"""
import sys, math, json, bpy
sys.path.insert(0, sys.argv[1])
from mathutils import Quaternion
from cloud_inverse.core.io import procedural
from cloud_inverse.blender import scene_io
a = json.loads(sys.argv[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = procedural.default_scene(tuple(a["shape"]), width=a["w"], height=a["h"])
obs = scene_io.build_scene(sc, a["out"])
s = bpy.context.scene
s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = a["w"], a["h"], 100
s.frame_start, s.frame_end = a["first"], a["last"]
sun = obs["sun"]
q0 = sun.rotation_quaternion.copy()
sun.keyframe_insert("rotation_quaternion", frame=a["first"])
sun.rotation_quaternion = Quaternion((1, 0, 0), math.radians(a["turn"])) @ q0   # the sun goes down
sun.keyframe_insert("rotation_quaternion", frame=a["last"])
bpy.ops.wm.save_as_mainfile(filepath=a["blend"])
"""

RENDER = r"""
import sys, json, bpy
sys.path.insert(0, sys.argv[1])
import numpy as np
from cloud_inverse.blender import render
from cloud_inverse.commands import common
a = json.loads(sys.argv[2])
bpy.ops.wm.open_mainfile(filepath=a["blend"])
sc = bpy.context.scene
out = {}
for f in a["frames"]:
    sc.frame_set(f)
    img, wall = render.render(sc, samples=a["samples"], denoise=True, seed=1)
    common.write_png(f"{a['out']}/frame_{f:04d}.png", img[..., :3])
    out[f] = wall
    print(f"frame {f}: {wall:.1f} s", file=sys.stderr, flush=True)
print("RESULT " + json.dumps(out))
"""


CHECK = r"""
import sys, json, bpy
sys.path.insert(0, sys.argv[1])
import numpy as np
from cloud_inverse.blender import render, scene_io
from cloud_inverse.commands import common
from cloud_inverse.core.photo.load import load_photo
from cloud_inverse.core.precompute import PrecomputeConfig
a = json.loads(sys.argv[2])
res = json.load(open(a["result"]))
bpy.ops.wm.open_mainfile(filepath=a["blend"])
sc = bpy.context.scene
keys = [k for k in res["keys"] if k["status"] == "ok"]
out = {"samples": a["samples"], "between_samples": a["between_samples"], "denoise": a["denoise"], "keys": [],
       "between": []}
means = {}
def frame_means(img, mask):
    return {"cloud": [float(x) for x in img[mask].mean(0)], "sky": [float(x) for x in img[~mask].mean(0)]}
for k in keys:
    f = k["frame"]
    sc.frame_set(f)
    pre, t = common.precompute_cached(scene_io.read_scene(sc), PrecomputeConfig(spp=a["spp"]), folder=a["cache"])
    mask = pre.mask()
    pred = load_photo(a["est"] + "/" + k["chosen"]["image"]).linear      # the candidate PNG, linear
    img, wall = render.render(sc, samples=a["samples"], filter_size=common.CYCLES_FILTER_PX, seed=1,
                              denoise=a["denoise"])
    img = img[..., :3]
    common.write_png(f"{a['out']}/check_{f:04d}.png", img)
    row = {"frame": f, "render_s": wall, "precompute_cached": t["precompute_cached"], "cloud_pixels": int(mask.sum()),
           **common.model_vs_render(pred, img, mask)}
    means[f] = (frame_means(img, mask), mask)
    out["keys"].append(row)
    print(f"key {f}: O {row['O']:.4f} O_blur {row['O_blur']:.4f} mean ratio {row['mean_ratio']:.4f} ({wall:.0f} s)",
          file=sys.stderr, flush=True)
for k0, k1 in zip(keys, keys[1:]):
    f0, f1 = k0["frame"], k1["frame"]
    fm = (f0 + f1) // 2
    if fm in (f0, f1):
        continue
    sc.frame_set(fm)
    img, wall = render.render(sc, samples=a["between_samples"], filter_size=common.CYCLES_FILTER_PX, seed=1)
    img = img[..., :3]
    common.write_png(f"{a['out']}/check_{fm:04d}.png", img)
    # the camera does not move, so the cloud's pixels are the keys' (the sun changes only the light)
    mask = means[f0][1]
    row = {"frame": fm, "between": [f0, f1], "render_s": wall, "same_pixels": bool(np.array_equal(mask, means[f1][1])),
           **frame_means(img, mask)}
    ok = True
    for what in ("cloud", "sky"):
        a0, a1 = means[f0][0][what], means[f1][0][what]
        for c in range(3):
            lo, hi = sorted((a0[c], a1[c]))
            ok &= lo - 0.005 <= row[what][c] <= hi + 0.005
    row["between_ok"] = bool(ok)
    out["between"].append(row)
    print(f"frame {fm} between {f0} and {f1}: {'yes' if ok else 'NO'} ({wall:.0f} s)", file=sys.stderr, flush=True)
out["key_means"] = {str(f): m for f, (m, _) in means.items()}
print("RESULT " + json.dumps(out))
"""


def _run(args, what):
    t = time.perf_counter()
    r = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{what} failed (rc {r.returncode}):\n{r.stderr[-3000:]}")
    return r, time.perf_counter() - t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="/tmp/sunset")
    p.add_argument("--shape", default="194,122,194")
    p.add_argument("--size", default="320x240")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--frames", default="1,25,50,75,100")
    p.add_argument("--turn", type=float, default=40.0)
    p.add_argument("--keys", default=DEFAULT_KEYS)
    p.add_argument("--method", default="sky_model")
    p.add_argument("--skip-single", action="store_true")
    p.add_argument("--spp", default=None, help="precompute paths per pixel (default: automatic)")
    p.add_argument("--no-render", action="store_true", help="the timings only: no Cycles frames, no strip")
    p.add_argument("--cc0-only", action="store_true",
                   help="the strip shows only CC0 key photographs (MANIFEST.json), the others as grey tiles: "
                        "a strip that may go into the repository")
    p.add_argument("--check-samples", type=int, default=0,
                   help="also run the render check at each key (Cycles at this many spp against the key's model "
                        "image) and between keys: OUT/check.json (0: off)")
    p.add_argument("--check-between-samples", type=int, default=128,
                   help="Cycles spp of the frames between keys in the check (only their means are compared)")
    p.add_argument("--check-denoise", action="store_true",
                   help="denoise the check's key renders (OpenImageDenoise, as a final render is)")
    p.add_argument("--strip-only", action="store_true",
                   help="only rebuild OUT/strip.png from an earlier run's frames and result.json in OUT")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    w, h = (int(x) for x in a.size.split("x"))
    frames = [int(x) for x in a.frames.split(",")]
    if a.strip_only:
        _strip(out, frames, json.loads((out / "estimate" / "result.json").read_text()), a.cc0_only)
        print(json.dumps({"strip": str(out / "strip.png")}))
        return 0
    for stale in ("cache", "single_cache"):       # timed from fresh caches, also on a rerun
        shutil.rmtree(out / stale, ignore_errors=True)
    keys = a.keys.split(",")
    key_frames = [int(k.split(":", 1)[0]) for k in keys]
    blend = out / "scene.blend"
    _run(["-c", MAKE, str(REPO), json.dumps({"shape": [int(x) for x in a.shape.split(",")], "w": w, "h": h,
                                             "out": str(out), "first": min(frames + key_frames),
                                             "last": max(frames + key_frames), "turn": a.turn,
                                             "blend": str(blend)})], "scene")
    common = ["--blend", str(blend), "--width", str(w), "--method", a.method, *(["--spp", a.spp] if a.spp else [])]
    kargs = [x for k in keys for x in ("--key", k)]
    est = out / "estimate"
    _, t_keys = _run(["-m", "cloud_inverse", "estimate", *common, *kargs, "--out", str(est), "--apply",
                      "--cache", str(out / "cache")], "keyed estimate")
    res = json.loads((est / "result.json").read_text())
    t_single = None
    if not a.skip_single:
        _, t_single = _run(["-m", "cloud_inverse", "estimate", *common, "--photo", keys[0].split(":", 1)[1],
                            "--out", str(out / "single"), "--cache", str(out / "single_cache")], "single estimate")
    walls, t_render = None, None
    if not a.no_render:
        r, t_render = _run(["-c", RENDER, str(REPO), json.dumps({"blend": str(est / "applied.blend"),
                                                                 "frames": frames, "samples": a.samples,
                                                                 "out": str(out)})], "renders")
        walls = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])
        _strip(out, frames, res, a.cc0_only)
    check = None
    if a.check_samples > 0:
        r, _ = _run(["-c", CHECK, str(REPO), json.dumps({
            "blend": str(est / "applied.blend"), "result": str(est / "result.json"), "est": str(est),
            "cache": str(out / "cache"), "spp": int(a.spp) if a.spp else None, "out": str(out),
            "samples": a.check_samples, "between_samples": a.check_between_samples,
            "denoise": a.check_denoise})], "render check")
        check = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])
        (out / "check.json").write_text(json.dumps(check, indent=1))
    summary = {"keyed_s": t_keys, "single_s": t_single, "ratio": t_keys / t_single if t_single else None,
               "per_key": [{"frame": k["frame"], "status": k["status"], "best_O": k.get("best_O"),
                            "chosen_O": k.get("chosen_O"), "reason": k.get("reason"),
                            "precompute_s": k["timings"].get("precompute_s"),
                            "estimate_s": k["timings"].get("estimate_s")} for k in res["keys"]],
               "renders_s": walls, "render_total_s": t_render,
               "strip": None if a.no_render else str(out / "strip.png"),
               "check": None if check is None else {
                   "keys": [{k: r[k] for k in ("frame", "O", "O_blur", "mean_ratio", "render_s")} for r in check["keys"]],
                   "between_ok": [r["between_ok"] for r in check["between"]]}}
    print(json.dumps(summary))
    return 0


def _strip(out: Path, frames, res, cc0_only: bool = False) -> None:
    """OUT/strip.png: the key photos (top row; with ``cc0_only`` grey tiles for those not
    CC0) over the Cycles frames (bottom row)."""
    import cv2
    import numpy as np
    from cloud_inverse.commands.common import contact_sheet
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from plausibility_check import grey_unless_cc0, photo_licences
    tiles = []
    for f in frames:
        img = cv2.cvtColor(cv2.imread(str(out / f"frame_{f:04d}.png")), cv2.COLOR_BGR2RGB)
        k = next((k for k in res["keys"] if k["frame"] == f), None)
        tiles.append((img, f"frame {f}" + (" (key)" if k else ""),
                      f"O {k['chosen_O']:.3f}" if k and k.get("chosen_O") is not None else None))
    frames_row = contact_sheet(tiles)
    h = frames_row.shape[0] - 34
    photos = []
    for k in res["keys"]:
        img = cv2.cvtColor(cv2.imread(k["photo"]), cv2.COLOR_BGR2RGB)
        note = Path(k["photo"]).stem[:34]
        if cc0_only:
            img, why = grey_unless_cc0(img, Path(k["photo"]).name, photo_licences(Path(k["photo"]).parent))
            note = f"{note}: {why}" if why else note
        photos.append((img, f"key {k['frame']}: photo", note))
    photo_row = contact_sheet(photos, height=h)
    wmax = max(frames_row.shape[1], photo_row.shape[1])
    pad = lambda r: np.pad(r, ((0, 0), (0, wmax - r.shape[1]), (0, 0)), constant_values=255)
    sheet = np.concatenate([pad(photo_row), np.full((6, wmax, 3), 255, np.uint8), pad(frames_row)], axis=0)
    cv2.imwrite(str(out / "strip.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    sys.exit(main())
