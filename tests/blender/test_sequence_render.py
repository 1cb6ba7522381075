"""A keyed sequence renders as its keys say (issue 14, point 5), at a test size: a cloud
with a sun animated from high to low, two keys (a day set over a blue sky at frame 1, a
sunset set over an orange sky at frame 21) applied by blender/sequence.py; Cycles at
each key against that key's own model image (its sun, parameters and sky), and at the
frame between them the cloud's and the sky's mean colour lie between the two keys'.

At 64×48 (690 cloud pixels) and 128 spp the histogram O is Cycles' grain (0.2–0.3 at
256 spp), so the key check is the mean per channel (within 2 %) and the relative RMSE
after a 3×3 box; O ≤ 0.05 against the model is the 160×120, 2048 spp test
(tests/blender/test_operators.py). Measured at 256 spp: mean ratio 0.998 and 0.999, RMSE
after the box 2.2 % and 1.1 %.
"""
from __future__ import annotations

import pytest

from blender_subprocess import needs_openvdb, run_bpy

pytestmark = pytest.mark.blender

BODY = """
import math, time
from mathutils import Quaternion
from cloud_inverse.blender import scene_io, render, sequence
from cloud_inverse.commands import common
from cloud_inverse.core.io import procedural
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.params import Params, default_ranges
from cloud_inverse.core.precompute import PrecomputeConfig
from cloud_inverse.core.precompute.cache import cached_precompute
SPP, SAMPLES = 500, 128
W, H = 64, 48
sc_core = procedural.default_scene((40, 26, 40), width=W, height=H)
obs = scene_io.build_scene(sc_core, TMP, density=1.0)
sc = bpy.context.scene
sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
sc.frame_start, sc.frame_end = 1, 21
sun = obs["sun"]
q0 = sun.rotation_quaternion.copy()
sun.keyframe_insert("rotation_quaternion", frame=1)
sun.rotation_quaternion = Quaternion((1, 0, 0), math.radians(35)) @ q0   # the sun goes down
sun.keyframe_insert("rotation_quaternion", frame=21)
hi = default_ranges(sc_core.volume, sc_core.camera).sigma_t[1]
sets = {1: Params(L_in=4.0, g=0.7, sigma_t=0.3 * hi, beta=0.97, L_amb=0.05, c_in=(1.0, 0.97, 0.92)),
        21: Params(L_in=2.5, g=0.75, sigma_t=0.4 * hi, beta=0.98, L_amb=0.08, c_in=(1.0, 0.6, 0.35))}
yy = np.linspace(0, 1, H)[:, None, None] * np.ones((1, W, 1))
skies = {1: procedural.synthetic_sky(H, W), 21: (np.array([0.5, 0.25, 0.12]) * (1.3 - yy) + np.array([0.9, 0.45, 0.15]) * yy).astype(np.float32)}
res = {"keys": {}, "t": {}}
preds, mask, keys = {}, None, []
t = time.perf_counter()
for f, p in sets.items():
    sc.frame_set(f)
    cs = scene_io.read_scene(sc)
    pre = cached_precompute(cs, PrecomputeConfig(spp=SPP, k_max=4))
    preds[f] = model.compose_image(pre, p, skies[f])
    mask = pre.mask()
    keys.append(sequence.Key(f, p, pre.k_max, skies[f]))
    res["keys"][f] = {"sun": [float(x) for x in cs.sun.direction], "cloud_px": int(pre.n_pixels)}
res["t"]["precompute_s"] = time.perf_counter() - t
sequence.apply_sequence(sc, obs["volume"], obs["sun"], keys)
means = {}
for f in (1, 11, 21):
    sc.frame_set(f)
    img, wall = render.render(sc, samples=SAMPLES, filter_size=0.01, seed=1)
    img = img[..., :3]
    means[f] = [float(x) for x in img[mask].mean(0)]
    res["t"][f"render_{f}_s"] = wall
    if f in preds:
        res["keys"][f].update(common.model_vs_render(preds[f], img, mask))
        res["keys"][f]["model_mean"] = [float(x) for x in preds[f][mask].mean(0)]
    res.setdefault("sky", {})[f] = [float(x) for x in img[~mask].mean(0)]
    if f == 21:   # the last key's render against the first key's model: the keys really differ
        res["cross_rmse"] = common.model_vs_render(preds[1], img, mask)["rmse_blur"]
res["means"] = means
emit(res)
"""


@needs_openvdb
def test_sequence_render_matches_each_key_and_lies_between():
    r = run_bpy(BODY)
    k1, k21 = r["keys"]["1"], r["keys"]["21"]
    assert k1["sun"] != k21["sun"], "the sun is animated: each key has its own precompute"
    means = r["means"]
    for f, k in (("1", k1), ("21", k21)):
        for got, want in zip(means[f], k["model_mean"]):
            assert got == pytest.approx(want, rel=0.02), (f, means[f], k["model_mean"])
        assert k["rmse_blur"] <= 0.05, (f, k)
    # the last key is not the first one's look: against key 1's model it is far off
    assert r["cross_rmse"] > 5 * max(k1["rmse_blur"], k21["rmse_blur"]), r
    # between the keys the cloud and the sky are between the keys' renders, per channel
    for what in ("means", "sky"):
        a, m, b = r[what]["1"], r[what]["11"], r[what]["21"]
        for c in range(3):
            lo, hi = sorted((a[c], b[c]))
            assert lo - 0.005 <= m[c] <= hi + 0.005, (what, c, a, m, b)
    print(r["t"], {f: (k["O"], k["O_blur"], k["mean_ratio"], k["rmse_blur"]) for f, k in r["keys"].items()})
