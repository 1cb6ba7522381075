"""The user's whole path on every shared photograph: the real-photo check (issue #13, item 6).

    .venv/bin/python scripts/shared_photos.py [--photos ../shared/data/photos] [--out DIR]
                                              [--only STEM …] [--seed S] [--samples N]
                                              [--width W] [-- DEMO_ARGS …]

For each photograph it runs ``python -m cloud_inverse demo --photo P`` (in its own
process, as a user would): photo analysis with the default mask, a procedural cumulus
seen by a camera of the photograph's aspect, the precompute (one cache for all photos:
photos of one aspect share it), the search, the best candidate applied in Blender with
Composite into Photo, and Cycles rendering it. Each photo gets DIR/<stem>/ with the
demo's contact_sheet.png (the photograph | the best candidates as the model predicts them
| the Cycles render composited into the photograph), composite.png and result.json;
DIR/index.png stacks the sheets and DIR/result.json holds best O, the model-vs-Cycles O
and seconds per photo. The photos are third-party files read in place
(../shared/data/LICENSES.md), never copied into the repository.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SUFFIXES = (".jpg", ".jpeg", ".png", ".exr", ".tif", ".tiff")


def _index(out: Path, stems: list[str], width: int = 1400) -> None:
    """DIR/index.png: each photo's contact sheet scaled to ``width`` px, stacked."""
    import cv2
    import numpy as np
    rows = []
    for s in stems:
        img = cv2.imread(str(out / s / "contact_sheet.png"), cv2.IMREAD_COLOR)
        if img is not None:
            rows.append(cv2.resize(img, (width, max(1, round(img.shape[0] * width / img.shape[1]))),
                                   interpolation=cv2.INTER_AREA))
    if rows:
        cv2.imwrite(str(out / "index.png"), np.vstack(rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", default=str(DATA / "photos"))
    ap.add_argument("--out", default="shared_photos_out")
    ap.add_argument("--only", nargs="*", default=None, metavar="STEM", help="only these photographs (file stems)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=64, help="Cycles samples of each composite (default 64)")
    ap.add_argument("--width", type=int, default=320, help="model and render width in px (default 320)")
    ap.add_argument("demo_args", nargs="*", metavar="-- DEMO_ARGS",
                    help="anything after -- goes to each demo unchanged (e.g. --framing centre)")
    a = ap.parse_args(argv)
    photos = sorted(p for p in Path(a.photos).glob("*") if p.suffix.lower() in SUFFIXES) \
        if Path(a.photos).is_dir() else []
    if a.only:
        photos = [p for p in photos if p.stem in a.only]
    if not photos:
        print(f"error: no photographs in {a.photos} (../shared/data beside the checkout; --only?)", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    result_path = out / "result.json"
    result = json.loads(result_path.read_text()) if result_path.is_file() else {}
    for p in photos:
        t = time.perf_counter()
        cmd = [sys.executable, "-m", "cloud_inverse", "demo", "--photo", str(p), "--out", str(out / p.stem),
               "--cache", str(out / "cache"), "--seed", str(a.seed), "--samples", str(a.samples), "--width", str(a.width), *a.demo_args]
        run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        row = {"rc": run.returncode, "wall_s": round(time.perf_counter() - t, 1)}
        if run.returncode == 0:
            r = json.loads((out / p.stem / "result.json").read_text())
            best = r["candidates"][0]
            row.update(best_O=round(best["O"], 4), params=best["params"],
                       model_vs_cycles_O=r["model_vs_cycles_O"], warnings=r["warnings"],
                       cloud_fraction=r["analysis"].get("cloud_fraction"),
                       c_in=r["analysis"].get("c_in"), mask=r["analysis"].get("classification", {}).get("method"),
                       framing=r.get("framing"), overcast=r["analysis"].get("overcast"))
        else:
            row["error"] = (run.stderr.strip().splitlines() or ["?"])[-1]
        result[p.stem] = row
        result_path.write_text(json.dumps(result, indent=1))
        print(f"{p.stem}: " + (f"best O {row['best_O']:.3f}, model vs Cycles O "
                               f"{row['model_vs_cycles_O'] if row['model_vs_cycles_O'] is None else round(row['model_vs_cycles_O'], 3)}"
                               if run.returncode == 0 else f"rc {run.returncode}: {row['error']}")
              + f", {row['wall_s']:.0f} s", flush=True)
    _index(out, [p.stem for p in photos])
    print(f"wrote {out / 'index.png'} and {result_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
