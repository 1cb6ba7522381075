"""The structure term (issue #17) on the shared photographs: D and O with and without it.

    .venv/bin/python scripts/structure_check.py [--volume wdas|procedural|PATH.vdb]
        [--weights 1] [--modes both] [--seeds 0] [--only NAME,…] [--out DIR]
        [--cache DIR] [--width 320] [--photos DIR] [--sheet W:MODE] [--rerun]
        [--cost NAME,…] [--repeats 3]

For each photograph in ../shared/data/photos (or --only) it frames the volume as
``procedural.scene_for_volume`` does at --width and the photograph's aspect, precomputes
once per frame size (cached in --cache), and runs the default search (memetic, Plausible
Clouds on) once with the structure term off (weight 0: the histogram alone, as the
default) and once per --weights × --modes (``EstimateSettings.structure`` /
``.structure_search``) and seed. Every run's best candidate gets its full-image
structure distance D (model.structure.candidate_distance, the figure the panel shows)
recomputed from its parameters with the descriptors of the working tree, so the w = 0
runs, which do not depend on the descriptors, are reused from OUT/structure_<volume>.json
(runs with the term are reused only while model/structure.py is unchanged; --rerun: all
run again).

Prints per setting one table (photo, O and D without, O and D with, ΔO, ΔD, σ_t/β/g/L_in
of both bests) and the summary against the issue's target ("every best's D below the
histogram-only best's, at O at most 0.05 worse"); writes OUT/structure_<volume>.json
and OUT/structure_sheet.png: per photo one row, the photograph | the histogram-only
best | the best with the --sheet setting (default: the first weight and mode), the
model's images over the sky as the candidates panel shows them, O and D under each.

--cost NAME,…: the search iteration's cost with the term against without, measured in
this one process, runs interleaved (off, on, off, on, …) --repeats times per photo, for
the first weight and mode; best and median of the search's ga_iteration_ms (the
search alone: the setup, where the term's model side is built, is reported beside it).

The photos and volumes are third-party files read in place (../shared/data/LICENSES.md).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from cloud_inverse.commands import common  # noqa: E402
from cloud_inverse.core import photo as ph  # noqa: E402
from cloud_inverse.core import pipeline  # noqa: E402
from cloud_inverse.core.model import compose as model, structure  # noqa: E402
from cloud_inverse.core.params import Params, default_ranges  # noqa: E402
from cloud_inverse.core.precompute import PrecomputeConfig  # noqa: E402
from plausibility_check import DATA, analysed_photos, grey_unless_cc0, photo_licences  # noqa: E402

#: the issue's allowance of histogram O given up for structure
O_ALLOWANCE = 0.05
#: the issue's bound on the search iteration's cost with the term
COST_BOUND = 1.5


def descriptor_version() -> str:
    """A hash of model/structure.py: runs with the term are reused only under the same one."""
    return hashlib.sha1(Path(structure.__file__).read_bytes()).hexdigest()[:12]


def variant(weight: float, mode: str) -> str:
    return "w0" if weight == 0 else f"w{weight:g}_{mode}"


class Frames:
    """Precomputes per frame size (W, H), built on first use (cached on disk): (pre,
    ranges, the precompute's cache key: runs are reused only on the same precompute)."""

    def __init__(self, volume, cache: str):
        self.volume, self.cache, self.done = volume, cache, {}

    def get(self, size):
        if size not in self.done:
            from cloud_inverse.core.precompute import cache
            scene = common.command_scene(self.volume, width=size[0], height=size[1])
            cfg = PrecomputeConfig(seed=0)
            pre, _ = common.precompute_cached(scene, cfg, folder=self.cache,
                                              log=lambda m: print(f"{size[0]}×{size[1]} {m}", flush=True))
            self.done[size] = (pre, default_ranges(scene.volume, scene.camera), cache.cache_key(scene, cfg)[:16])
        return self.done[size]


def frame_size(photo, width: int) -> tuple[int, int]:
    """(W, H): --width and the photograph's aspect."""
    h, w = photo.linear.shape[:2]
    return int(width), max(12, int(round(width * h / w)))


def search(pre, ranges, analysis, sky, target, weight: float, mode: str, seed: int):
    """One default estimate → its row (best candidate, timings)."""
    s = pipeline.EstimateSettings(ranges=ranges, seed=seed, structure=weight, structure_search=mode)
    t = time.perf_counter()
    est = pipeline.estimate(pre, s, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky,
                            structure_target=target)
    secs = time.perf_counter() - t
    c = est.candidates[0]
    return {"O": c.O, "params": c.params.to_dict(), "seconds": secs, "n_evals": est.search.n_evals,
            "ga_iteration_ms": est.timings["ga_iteration_ms"], "search_s": est.timings["search_s"],
            "setup_s": est.timings["setup_s"],
            "top": [{"O": x.O, "params": x.params.to_dict()} for x in est.candidates]}


def measured(pre, sky, target, r: dict, seed: int) -> tuple[float, np.ndarray]:
    """(D with the working tree's descriptors, the model's image over the sky) of a row's best."""
    p = Params.from_dict(r["params"])
    img = model.compose_image(pre, p, sky)
    return structure.candidate_distance(pre, img, p.sigma_t, target, seed=seed), img


def describe(p: dict) -> str:
    return f"{p['sigma_t']:.3g}/{p['beta']:.2f}/{p['g']:.2f}/{p['L_in']:.2f}"


def table(results: dict, names, key: str, seeds) -> tuple[list[str], dict]:
    """Markdown lines of one setting against w0 and the summary figures."""
    lines = [f"setting {key}:", "",
             "| photo | seed | O off | D off | O on | D on | ΔO | ΔD | σ_t/β/g/L_in off | σ_t/β/g/L_in on |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    dO, dD, met, n = [], [], 0, 0
    for name in names:
        for seed in seeds:
            off = results.get(name, {}).get("w0", {}).get(str(seed))
            on = results.get(name, {}).get(key, {}).get(str(seed))
            if not off or not on or "D" not in off or "D" not in on:
                continue
            a, b = on["O"] - off["O"], on["D"] - off["D"]
            dO.append(a)
            dD.append(b)
            ok = b < 0 and a <= O_ALLOWANCE
            met += ok
            n += 1
            lines.append(f"| {name} | {seed} | {off['O']:.3f} | {off['D']:.4f} | {on['O']:.3f} | {on['D']:.4f} | "
                         f"{a:+.3f} | {b:+.4f}{'' if ok else ' ✗'} | {describe(off['params'])} | "
                         f"{describe(on['params'])} |")
    fig = {"n": n, "met": met, "dO_mean": float(np.mean(dO)) if n else None, "dO_max": float(max(dO)) if n else None,
           "dD_mean": float(np.mean(dD)) if n else None, "dD_max": float(max(dD)) if n else None,
           "D_lower": int(sum(d < 0 for d in dD))}
    if n:
        lines += ["", f"{key}: target (D lower at ΔO ≤ {O_ALLOWANCE}) met on {met}/{n}; D lower on "
                  f"{fig['D_lower']}/{n}; ΔO mean {fig['dO_mean']:+.3f} max {fig['dO_max']:+.3f}; "
                  f"ΔD mean {fig['dD_mean']:+.4f} max {fig['dD_max']:+.4f}"]
    return lines, fig


def sheet(rows, height: int = 180) -> np.ndarray:
    """Rows of tiles [(RGB uint8, caption, sub)] → one image, rows stacked, padded white."""
    strips = [common.contact_sheet(t, height=height) for t in rows]
    w = max(s.shape[1] for s in strips)
    pad = [np.concatenate([s, np.full((s.shape[0], w - s.shape[1], 3), 255, np.uint8)], 1) for s in strips]
    gap = np.full((6, w, 3), 255, np.uint8)
    return np.concatenate([x for s in pad for x in (s, gap)][:-1], 0)


def cost(frames, photos, width, weight, mode, repeats, seed=0) -> list[str]:
    """Interleaved off/on runs per photo → lines with best and median ga_iteration_ms."""
    lines = [f"search iteration cost, {variant(weight, mode)} against w0 (ga_iteration_ms, {repeats} runs each, "
             "interleaved, one process):", "",
             "| photo | P | off best | off median | on best | on median | ratio best | ratio median | setup s off / on |",
             "|---|---|---|---|---|---|---|---|---|"]
    ratios = []
    for f in photos:
        photo = ph.load_photo(f)
        analysis = ph.analyze_photo(photo)
        pre, ranges, _ = frames.get(frame_size(photo, width))
        sky = analysis.sky_for_frame(pre.height, pre.width)
        target = pipeline.structure_target_of(analysis)
        t, setup = {0: [], 1: []}, {0: [], 1: []}
        for _ in range(repeats):
            for k, w in ((0, 0.0), (1, weight)):
                r = search(pre, ranges, analysis, sky, target, w, mode, seed)
                t[k].append(r["ga_iteration_ms"])
                setup[k].append(r["setup_s"])
        b = [min(t[0]), float(np.median(t[0])), min(t[1]), float(np.median(t[1]))]
        ratios.append((b[2] / b[0], b[3] / b[1]))
        lines.append(f"| {f.stem} | {pre.n_pixels} | {b[0]:.1f} | {b[1]:.1f} | {b[2]:.1f} | {b[3]:.1f} | "
                     f"{ratios[-1][0]:.2f} | {ratios[-1][1]:.2f} | "
                     f"{np.median(setup[0]):.2f} / {np.median(setup[1]):.2f} |")
        print(lines[-1], flush=True)
    if ratios:
        worst = max(max(r) for r in ratios)
        lines += ["", f"cost ratio (best, median) worst {worst:.2f}: "
                  f"{'within' if worst <= COST_BOUND else 'above'} the target ≤ {COST_BOUND}×"]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volume", default="wdas", help="wdas (the shared Disney cloud), procedural, or a .vdb")
    ap.add_argument("--photos", default=str(DATA / "photos"))
    ap.add_argument("--only", default=None, help="comma-separated photo stems (default: all)")
    ap.add_argument("--weights", default="1", help="comma-separated structure weights w_s (> 0)")
    ap.add_argument("--modes", default="both", help="comma-separated structure searches (both, band, rank)")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", default="/tmp/structure_check")
    ap.add_argument("--cache", default=None, help="precompute cache folder (default: OUT/cache)")
    ap.add_argument("--width", type=int, default=320, help="model width in px (height: the photo's aspect)")
    ap.add_argument("--sheet", default=None, help="W:MODE of the sheet's with-structure column "
                                                  "(default: the first weight and mode)")
    ap.add_argument("--rerun", action="store_true", help="run every search again, none reused")
    ap.add_argument("--cost", default="", help="comma-separated photo stems: measure the iteration cost")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cc0-only", action="store_true",
                    help="the sheet shows only CC0 photographs (MANIFEST.json), the others as grey tiles: "
                         "a sheet that may go into the repository")
    a = ap.parse_args(argv)
    weights = [float(x) for x in a.weights.split(",") if x]
    modes = [m for m in a.modes.split(",") if m]
    seeds = [int(x) for x in a.seeds.split(",")]
    if not weights or min(weights) <= 0 or not set(modes) <= set(pipeline.plaus.STRUCTURE_SCORED):
        print(f"error: weights > 0, modes of {', '.join(pipeline.plaus.STRUCTURE_SCORED)}", file=sys.stderr)
        return 2
    vol = {"wdas": str(DATA / "volumes" / "wdas_cloud_sixteenth.vdb"), "procedural": None}.get(a.volume, a.volume)
    tag = a.volume if a.volume in ("wdas", "procedural") else Path(a.volume).stem
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = Frames(vol, a.cache or str(out / "cache"))
    only = set(a.only.split(",")) if a.only else None
    if a.cost:
        want = set(a.cost.split(","))
        lines = cost(frames, [f for f in sorted(Path(a.photos).iterdir()) if f.stem in want], a.width,
                     weights[0], modes[0], a.repeats)
        print("\n".join(lines))
        (out / f"structure_cost_{tag}.md").write_text("\n".join(lines) + "\n")
        return 0
    licences = photo_licences(a.photos)
    store = out / f"structure_{tag}.json"
    results = json.loads(store.read_text()) if store.is_file() else {}
    version = descriptor_version()
    keys = [variant(w, m) for w in weights for m in modes]
    show = variant(*(float(a.sheet.split(":")[0]), a.sheet.split(":")[1])) if a.sheet else keys[0]
    names, rows = [], []
    for f, photo, analysis in analysed_photos(a.photos, only):
        names.append(f.stem)
        pre, ranges, pkey = frames.get(frame_size(photo, a.width))
        sky = analysis.sky_for_frame(pre.height, pre.width)
        target = pipeline.structure_target_of(analysis)
        mine = results.setdefault(f.stem, {})
        images = {}
        for key in ["w0"] + keys:
            w, m = (0.0, "both") if key == "w0" else (float(key[1:].split("_")[0]), key.split("_")[1])
            for seed in seeds:
                r = mine.get(key, {}).get(str(seed))
                fresh = r is None or a.rerun or (key != "w0" and r.get("version") != version) \
                    or r.get("pre") != pkey
                if fresh:
                    r = search(pre, ranges, analysis, sky, target, w, m, seed)
                    r.update(version=version, pre=pkey, size=[pre.width, pre.height])
                r["D"], img = measured(pre, sky, target, r, seed)
                mine.setdefault(key, {})[str(seed)] = r
                if seed == seeds[0]:
                    images[key] = img
                p = r["params"]
                print(f"{f.stem[:34]:34s} {key:9s} seed {seed}: O {r['O']:.4f} D {r['D']:.4f} "
                      f"σ_t {p['sigma_t']:.4g} β {p['beta']:.3f} g {p['g']:.2f} L_in {p['L_in']:.2f} "
                      f"({r['seconds']:.1f} s{'' if fresh else ', reused'})", flush=True)
        store.write_text(json.dumps(results, indent=1))
        r0, r1 = mine["w0"][str(seeds[0])], mine.get(show, {}).get(str(seeds[0]))
        if show not in images and r1 is not None and r1.get("pre") == pkey:
            # the sheet's setting from an earlier run
            r1["D"], images[show] = measured(pre, sky, target, r1, seeds[0])
        shown = (common.srgb8(photo.linear), f.stem[:30], None)
        if a.cc0_only:
            tile, note = grey_unless_cc0(shown[0], f.name, licences)
            shown = (tile, f.stem[:30], note)
        tiles = [shown,
                 (common.srgb8(images["w0"]), "histogram only", f"O {r0['O']:.3f}  D {r0['D']:.4f}")]
        if r1 is not None and show in images:
            tiles.append((common.srgb8(images[show]), f"structure {show}", f"O {r1['O']:.3f}  D {r1['D']:.4f}"))
        rows.append(tiles)
    lines, figures = [], {}
    for key in keys:
        part, figures[key] = table(results, names, key, seeds)
        lines += part + [""]
    print("\n".join(lines))
    (out / f"structure_{tag}.md").write_text("\n".join(lines) + "\n")
    if rows:
        common.write_png(out / ("structure_sheet.png" if tag == "wdas" else f"structure_sheet_{tag}.png"), sheet(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
