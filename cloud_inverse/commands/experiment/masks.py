"""``experiment masks [--json] [--out DIR]``: the labelled photo benchmark.

Builds the benchmark's images (core/photo/benchmark/: Cycles cloud layers from
blender/cloud_layers.py, rendered once and cached, composited over skies and ground of
the shared photographs, with ground objects, overcast and clear skies, JPEG-degraded)
and scores each mask method on each image: IoU against the true mask, the
mask-histogram O against the true mask, the c_in error per channel against the light's
colour, the share of ground-object pixels marked cloud, the overcast / clear flags.
Per image and in summary, for the default method (sky_model) and the chroma baseline.

Missing cloud layers are rendered in Cycles first (needs bpy; ~1 min each on 2 busy
cores); ``--no-render`` refuses instead. ``--out DIR`` writes, per image, the photo,
the truth and each method's mask as PNGs, and result.json.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ...core.errors import CloudInverseError
from .. import common

#: the issue's targets, reported beside the figures
TARGETS = {"iou_mean": ">= 0.92", "iou_worst": ">= 0.80", "hist_O_mean": "<= 0.05", "side_lit_iou": ">= 0.90",
           "ground_marked_worst": "<= 0.02", "overcast_flagged": "all", "overcast_false_on_clouds": "none",
           "c_in_err_max_worst": "<= 0.05"}


def add_arguments(p) -> None:
    common.add_option(p, "json")
    p.add_argument("--methods", default="sky_model,chroma",
                   help="comma-separated mask methods (default sky_model,chroma: the new one and the paper's)")
    p.add_argument("--only", nargs="*", default=None, metavar="IMAGE", help="only these benchmark images")
    p.add_argument("--cache", default=None,
                   help="cloud layer cache folder (default $CLOUD_INVERSE_MASK_BENCH or ~/.cache/cloud_inverse/mask_bench)")
    p.add_argument("--data", default=None, help="shared data folder (default ../shared/data beside the checkout)")
    p.add_argument("--no-render", action="store_true", help="fail instead of rendering missing cloud layers")
    p.add_argument("--out", default=None, help="write the images, truths and masks (PNG) and result.json here")


def _layers(names, args, log) -> dict:
    try:
        from ...blender import cloud_layers
    except ImportError as e:
        raise CloudInverseError(f"the cloud layers need the bpy module (Blender as a Python module): {e}") from None
    by_name = {c.name: c for c in cloud_layers.DEFAULT_CASES}
    out = {}
    for n in names:
        if n not in by_name:
            raise CloudInverseError(f"benchmark image uses an unknown cloud layer '{n}'")
        out[n] = cloud_layers.get_layer(by_name[n], args.cache, args.data, render_missing=not args.no_render, log=log)
    return out


def _data_dir(args) -> Path:
    if args.data:
        d = Path(args.data)
    else:
        from ...blender.cloud_layers import default_data_dir
        d = default_data_dir()
    if not (d / "photos").is_dir():
        raise CloudInverseError(f"shared data not found: {d}/photos (the benchmark's backgrounds come from there; "
                                "pass --data)")
    return d


def run(args) -> int:
    from ...core.photo import benchmark as B
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in B.METHODS]
    if bad or not methods:
        raise CloudInverseError(f"unknown mask method(s) {bad or [args.methods]} (choose from {', '.join(B.METHODS)})")
    specs = B.default_suite()
    if args.only:
        known = {s.name for s in specs}
        missing = [n for n in args.only if n not in known]
        if missing:
            raise CloudInverseError(f"unknown benchmark image(s) {missing} (see the suite in core/photo/benchmark/suite.py)")
        specs = tuple(s for s in specs if s.name in args.only)
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None:
        common.make_out_dir(out_dir)
    log = common.logger(args.json)
    t0 = time.perf_counter()
    data = _data_dir(args)
    layers = _layers(B.layer_names(specs), args, log)
    images = B.build_suite(layers, data, specs)
    t_build = time.perf_counter() - t0
    results = {m: [] for m in methods}
    for img in images:
        lin = img.linear
        line = [f"{img.name:24s} {img.kind:13s}"]
        for m in methods:
            res = B.analyse(lin, m)
            row = B.score(img, res, lin)
            results[m].append(row)
            line.append(f"{m}: " + " ".join(f"{k}={row[k]}" for k in ("iou", "hist_O", "c_in_err_max", "ground_marked",
                                                                      "ground_in_region", "cloud_outside_region")
                                            if k in row)
                        + (" OVERCAST" if row["overcast_flag"] else "") + (" CLEAR" if row["clear_flag"] else ""))
            if out_dir is not None:
                common.write_png(out_dir / f"{img.name}_{m}.png", (res["mask"] * 255).astype(np.uint8))
        if out_dir is not None:
            common.write_png(out_dir / f"{img.name}.png", img.srgb8)
            common.write_png(out_dir / f"{img.name}_truth.png", (img.truth * 255).astype(np.uint8))
        log("  ".join(line))
    kinds = {}
    for img in images:
        kinds[img.kind] = kinds.get(img.kind, 0) + 1
    out = {"experiment": "masks", "default_method": methods[0], "suite": {"n_images": len(images), "kinds": kinds,
           "frame": list(B.FRAME), "truth_alpha": B.TRUTH_ALPHA, "layers": sorted(layers)},
           "targets": TARGETS,
           "results": {m: {"summary": B.summarise(rows), "images": rows} for m, rows in results.items()},
           "timings": {"build_s": round(t_build, 2), "total_s": round(time.perf_counter() - t0, 2)}}
    for m in methods:
        s = out["results"][m]["summary"]
        log(f"{m}: " + ", ".join(f"{k} {v}" for k, v in s.items() if k != "by_kind"))
    if out_dir is not None:
        common.write_json(out_dir / "result.json", out)
    if args.json:
        common.print_json(out)
    return 0
