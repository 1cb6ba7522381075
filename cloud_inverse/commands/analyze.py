"""``analyze --photo P --out DIR [--json]``: photograph analysis alone.

Writes DIR/mask.png (8-bit, 255 = cloud, the photo's own size), DIR/sky.png (the sky
behind the clouds, 8-bit sRGB, the photo's size) and DIR/analysis.json (c_in,
cloud_fraction, sky region, warnings, timings). Region options are in the photo's own
pixel coordinates, row 0 at the top. A mask.png corrected by painting can be fed back
with --mask. ``--method`` picks the classifier (sky_model, or chroma: the paper's);
analysis.json's "classification" says which made the mask and how confident it is.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..core.errors import CloudInverseError
from . import common


def add_arguments(p) -> None:
    p.add_argument("--photo", required=True, help="photograph (PNG, JPEG, TIFF, EXR, HDR, …)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    common.add_option(p, "json", help="also print analysis.json on stdout")
    finite = common.float_in((None, None), "a coordinate (px)")
    p.add_argument("--crop", nargs=4, type=finite, metavar=("X0", "Y0", "X1", "Y1"),
                   help="keep only this rectangle of the photo as sky region")
    p.add_argument("--horizon", nargs="+", type=finite, metavar="V",
                   help="sky is above this line: a row Y, or two points X0 Y0 X1 Y1")
    p.add_argument("--region-mask", metavar="PNG", help="sky region image (white = sky region)")
    p.add_argument("--mask", metavar="PNG",
                   help="cloud mask to use instead of the classifier (white = cloud), e.g. a painted mask.png")
    common.add_option(p, "levels")
    common.add_option(p, "method")


def _read_grey(path: str, what: str):
    from ..core.photo import decode_image

    p = common.require_file(path, what)
    img, _ = decode_image(p.read_bytes(), p.name)
    return img


#: a mask whose aspect ratio differs from the photo's by more than this cannot be placed on it
MASK_ASPECT_TOL = 0.01


def _check_mask_size(mask, full_size, what: str) -> str | None:
    """A mask image (H', W'[, C]) against the photo's (h, w): None at the photo's size;
    a warning at another size of the same shape (the analysis scales it); a
    CloudInverseError when the shapes differ (stretching it would move every pixel)."""
    (hm, wm), (h, w) = mask.shape[:2], full_size
    if (hm, wm) == (h, w):
        return None
    if abs((wm / hm) / (w / h) - 1.0) > MASK_ASPECT_TOL:
        raise CloudInverseError(f"the {what} is {wm}×{hm} px, the photo {w}×{h}: a mask of another shape cannot "
                                "be placed on it (paint the analysis' own mask.png, which is the photo's size)")
    return f"the {what} is {wm}×{hm} px, the photo {w}×{h}: it was scaled to the photo"


def run(args) -> int:
    import cv2
    import numpy as np

    from ..core.photo import RegionSpec, analyze_photo, load_photo

    t0, c0 = time.perf_counter(), time.process_time()
    if args.horizon is not None and len(args.horizon) not in (1, 4):
        raise CloudInverseError("--horizon takes one value (a row) or four (x0 y0 x1 y1)")
    spec = RegionSpec(
        crop=tuple(args.crop) if args.crop else None,
        horizon=(args.horizon[0] if len(args.horizon) == 1 else tuple(args.horizon)) if args.horizon else None,
        mask=_read_grey(args.region_mask, "region mask") if args.region_mask else None,
    )
    user_mask = _read_grey(args.mask, "cloud mask") if args.mask else None
    photo = load_photo(args.photo)
    notes = [_check_mask_size(m, photo.full_size, what) for m, what in
             ((spec.mask, "region mask"), (user_mask, "cloud mask")) if m is not None]
    a = analyze_photo(photo, region=spec, n_levels=args.levels, cloud_mask=user_mask,
                      method=args.method)
    a.warnings.extend(n for n in notes if n)

    t = time.perf_counter()
    out = Path(args.out)
    common.make_out_dir(out)
    mask8 = a.mask_full().astype(np.uint8) * 255
    sky8 = a.sky_full_srgb8()
    # fast PNG settings: these are large and read back by tools, not archived
    # (adaptive filtering, the default, costs 3× more here than the SUB filter)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    common.write_png(out / "mask.png", mask8, params)
    common.write_png(out / "sky.png", sky8, params)
    a.timings["write_s"] = time.perf_counter() - t
    a.timings["command_s"] = time.perf_counter() - t0
    # CPU seconds of this process (all threads): on a busy machine wall time says little
    a.timings["command_cpu_s"] = time.process_time() - c0
    report = a.report()
    report["files"] = {"mask": str(out / "mask.png"), "sky": str(out / "sky.png"),
                       "analysis": str(out / "analysis.json")}
    text = json.dumps(report, indent=1)
    (out / "analysis.json").write_text(text + "\n")
    for w in a.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(text)
    else:
        print(f"cloud fraction {a.cloud_fraction:.3f}, c_in {[round(float(v), 3) for v in a.c_in]}, "
              f"{len(a.warnings)} warning(s); wrote {out}/mask.png, sky.png, analysis.json")
    return 0
