"""Best O on each shared photograph with one shared volume: the real-photo check.

    .venv/bin/python scripts/shared_photos.py [--volume ../shared/data/volumes/wdas_cloud_sixteenth.vdb]
                                              [--out DIR] [--seed S]

Frames the volume as ``procedural.scene_for_volume`` does (320×240), precomputes once
with the defaults, runs the default search against each photo in ../shared/data/photos
and writes DIR/<photo>.png (the photo | the three best candidates with their O, in
display space) and DIR/result.json (best O, parameters, seconds per photo). The photos and volumes are
third-party files read in place (../shared/data/LICENSES.md), never copied.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from cloud_inverse.commands import common  # noqa: E402
from cloud_inverse.core import pipeline  # noqa: E402
from cloud_inverse.core import precompute as pc  # noqa: E402
from cloud_inverse.core.io import procedural, vdb  # noqa: E402
from cloud_inverse.core import photo as ph  # noqa: E402
from cloud_inverse.core.errors import CloudInverseError  # noqa: E402
from cloud_inverse.core.params import default_ranges  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volume", default=str(DATA / "volumes" / "wdas_cloud_sixteenth.vdb"))
    ap.add_argument("--photos", default=str(DATA / "photos"))
    ap.add_argument("--out", default="shared_photos_out")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not Path(a.volume).is_file() or not Path(a.photos).is_dir():
        print(f"error: {a.volume} or {a.photos} not found (../shared/data beside the checkout)", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = procedural.scene_for_volume(vdb.read_vdb(a.volume), 320, 240)
    t0 = time.perf_counter()
    pre = pc.precompute(scene, pc.PrecomputeConfig(seed=a.seed))
    print(f"precompute {time.perf_counter() - t0:.1f} s, {pre.n_pixels} cloud pixels", flush=True)
    settings = pipeline.EstimateSettings(ranges=default_ranges(scene.volume, scene.camera), seed=a.seed)
    result = {}
    for f in sorted(Path(a.photos).iterdir()):
        try:
            photo = ph.load_photo(f)
            analysis = ph.analyze_photo(photo)
        except CloudInverseError as e:
            result[f.stem] = {"error": str(e)}
            print(f"{f.stem}: {e}", flush=True)
            continue
        t = time.perf_counter()
        est = pipeline.estimate(pre, settings, analysis)
        best = est.candidates[0]
        result[f.stem] = {"O": best.O, "seconds": time.perf_counter() - t, "params": best.params.to_dict()}
        print(f"{f.stem}: O {best.O:.3f}", flush=True)
        tiles = [(common.srgb8(photo.linear), f.stem, None)]
        tiles += [(common.srgb8(c.image), f"#{c.rank} O={c.O:.3f}", None) for c in est.candidates[:3]]
        common.write_png(out / f"{f.stem}.png", common.contact_sheet(tiles, height=240))
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
