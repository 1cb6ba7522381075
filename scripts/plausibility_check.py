"""The plausibility preference on the shared photographs: O given up, β, g, σ_t, renders.

    .venv/bin/python scripts/plausibility_check.py [--volume wdas|procedural|PATH.vdb]
        [--seeds 0,1,2] [--variants off,on,band05,penalty,split] [--out /tmp/plaus]
        [--cache DIR] [--photos DIR] [--only NAME,…]
        [--render NAME,…] [--sun-turn 40] [--unturned] [--render-size 160x120] [--samples 32]

The figures of docs/design-notes.md §2 ("The plausibility preference"):

    .venv/bin/python scripts/plausibility_check.py --volume wdas
    .venv/bin/python scripts/plausibility_check.py --volume procedural
    .venv/bin/python scripts/plausibility_check.py --volume wdas --variants off2x
    .venv/bin/python scripts/plausibility_check.py --volume procedural --variants off2x
    .venv/bin/python scripts/plausibility_check.py --volume wdas --out /tmp/plaus/renders \
        --cache /tmp/plaus/cache --variants off,on --seeds 0 \
        --only humus_ryfjallet_posx_cumulus,humus_nissibeach2_negz_cumulus,commons_cumulus_clouds_in_the_sky_cc0 \
        --render humus_ryfjallet_posx_cumulus,humus_nissibeach2_negz_cumulus,commons_cumulus_clouds_in_the_sky_cc0

Frames the volume as ``procedural.scene_for_volume`` does (320×240), precomputes once
(cached in --cache), and runs the default search against each photo in
../shared/data/photos once per seed and variant:

- off:     ``EstimateSettings(plausible=False)``, the histogram alone (as before);
- off2x:   off on twice the evaluations (the control: as many as on spends);
- on:      the default (search.plausible: the box search as off, then the band search
           on BAND_SHARE × its evaluations more, merged by S = O + λ·P; top-k over
           distinct looks);
- band05:  as on, the band search on half the box search's evaluations;
- penalty: the alternative of a penalty alone: the box search on S, no band search;
- split:   the first design tried: the band search on half of the one budget, then
           the box search on S from its candidates on the other half.

Other λ than search.plausible.WEIGHT are judged on the on-runs' candidates (their raw
O and P), re-ranked in the summary.

Prints one line per run and tables (per photo and variant; per variant: mean best raw
O, O against off, how many bests lie in the band, seconds) and writes
OUT/plausibility_<volume>.json, merged into an existing one (a later run with other
--variants adds to it; the tables cover both). OUT/candidates_<volume>_<photo>_<off|on>.png:
the photo and the model's candidates of the first seed. With --render, the best
candidate of the first seed for off and on is rendered in Cycles (denoised) with the
sun turned --sun-turn degrees in azimuth (--unturned: also at the estimated sun) into
OUT/render_<volume>_<photo>.png (the photo | off | on). The photos and volumes are
third-party files read in place (../shared/data/LICENSES.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from cloud_inverse.commands import common  # noqa: E402
from cloud_inverse.core import photo as ph  # noqa: E402
from cloud_inverse.core import pipeline  # noqa: E402
from cloud_inverse.core.errors import CloudInverseError  # noqa: E402
from cloud_inverse.core.params import default_ranges  # noqa: E402
from cloud_inverse.core.precompute import PrecomputeConfig  # noqa: E402
from cloud_inverse.core.search import plausible as plaus  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
VARIANTS = ("off", "off2x", "on", "band05", "penalty", "split")


def penalty_alone(run, problem, weight=None, share=None):
    """The alternative 'penalty': the optimiser searches S = O + λ·P over the box."""
    problem.prior, problem.weight = plaus.penalty_p5, plaus.WEIGHT
    return run(problem)


def split_budget(run, problem, weight=None, share=None):
    """The alternative 'split': the band search on half of the budget, then the box
    search on S, its top list seeded with the band's, on the rest."""
    from cloud_inverse.core.search import Problem
    total = problem.budget
    sub = Problem(problem.objective, plaus.band_ranges(problem.ranges), problem.c_in,
                  budget=None if total is None else total // 2, top_k=problem.top.k, top_tol=problem.top.tol)
    first = run(sub)
    problem.prior, problem.weight = plaus.penalty_p5, plaus.WEIGHT
    if total is not None:
        problem.budget = total - sub.n_evals
    problem.offer(sub.to_params(sub.top.u), sub.top.kappa, sub.top.raw)
    res = run(problem)
    res.n_evals += first.n_evals
    return res


SUFFIXES = (".jpg", ".jpeg", ".png", ".exr", ".hdr")


def photo_licences(folder) -> dict:
    """{file name: licence} of the photographs in ``folder`` from the shared data's
    MANIFEST.json beside it ({} without one)."""
    manifest = Path(folder).parent / "MANIFEST.json"
    if not manifest.is_file():
        return {}
    return {Path(x["file"]).name: x.get("license") for x in json.loads(manifest.read_text()).get("photos", [])}


def grey_unless_cc0(img: np.ndarray, name: str, licences: dict):
    """(tile, note): the photo itself when its licence is CC0, else a grey tile of its
    size and the licence, for sheets that may go into the repository (the shared
    photographs other than CC0 stay in shared/)."""
    lic = str(licences.get(name) or "licence unknown")
    if lic.startswith("CC0"):
        return img, None
    return np.full(img.shape, 200, np.uint8), f"photo not copied ({lic})"


def analysed_photos(folder, only=None):
    """(path, photo, analysis) of every photograph in ``folder`` (``only``: a set of
    stems), in name order; one whose analysis fails is said and skipped."""
    for f in sorted(Path(folder).iterdir()):
        if f.suffix.lower() not in SUFFIXES or (only and f.stem not in only):
            continue
        try:
            photo = ph.load_photo(f)
            analysis = ph.analyze_photo(photo)
        except CloudInverseError as e:
            print(f"{f.stem}: {e}", flush=True)
            continue
        yield f, photo, analysis


def run_variant(pre, ranges, analysis, sky, variant: str, seed: int):
    """One estimate → (Estimate, seconds); the variants' knobs set and restored here."""
    s = pipeline.EstimateSettings(ranges=ranges, seed=seed, plausible=not variant.startswith("off"))
    if variant == "off2x":
        s.budget = 2 * s.eval_budget()
    saved = plaus.BAND_SHARE, pipeline.plaus.search
    plaus.BAND_SHARE = 0.5 if variant == "band05" else saved[0]
    pipeline.plaus.search = {"penalty": penalty_alone, "split": split_budget}.get(variant, saved[1])
    try:
        t = time.perf_counter()
        est = pipeline.estimate(pre, s, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky)
        return est, time.perf_counter() - t
    finally:
        plaus.BAND_SHARE, pipeline.plaus.search = saved


def row(est, secs) -> dict:
    c = est.candidates[0]
    p = c.params
    prior = float(plaus.penalty(p.beta, p.g))       # also for 'off', which computes none
    return {"O": c.O, "prior": prior, "beta": p.beta, "g": p.g, "sigma_t": p.sigma_t, "L_in": p.L_in,
            "L_amb": p.L_amb, "in_band": bool(prior == 0.0), "seconds": secs,
            "n_evals": est.search.n_evals, "backend": est.timings.get("objective_backend"), "params": p.to_dict(),
            "top": [{"O": x.O, "prior": float(plaus.penalty(x.params.beta, x.params.g)), "beta": x.params.beta,
                     "g": x.params.g, "sigma_t": x.params.sigma_t} for x in est.candidates]}


def summary(results: dict, variants, photos) -> list[str]:
    """Markdown lines: per photo the seed-0 best of each variant; per variant the means."""
    lines = ["| photo | variant | O (mean over seeds) | O seed 0 | β | g | σ_t | L_in | in band |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in photos:
        for v in variants:
            runs = results.get(name, {}).get(v)
            if not runs:
                continue
            r0 = runs[0]
            lines.append(f"| {name} | {v} | {np.mean([r['O'] for r in runs]):.3f} | {r0['O']:.3f} | "
                         f"{r0['beta']:.2f} | {r0['g']:.2f} | {r0['sigma_t']:.3g} | {r0['L_in']:.2f} | "
                         f"{sum(r['in_band'] for r in runs)}/{len(runs)} |")
    lines += ["", "| variant | mean O | O − off (mean) | O − off (worst) | bests in band | s per run |",
              "|---|---|---|---|---|---|"]
    for v in variants:
        o, d, band, secs = [], [], 0, []
        for name in photos:
            runs, off = results.get(name, {}).get(v), results.get(name, {}).get("off")
            if not runs:
                continue
            o += [r["O"] for r in runs]
            band += sum(r["in_band"] for r in runs)
            secs += [r["seconds"] for r in runs]
            if off:
                d += [a["O"] - b["O"] for a, b in zip(runs, off)]
        if o:
            lines.append(f"| {v} | {np.mean(o):.3f} | {np.mean(d) if d else 0:+.3f} | "
                         f"{max(d) if d else 0:+.3f} | {band}/{len(o)} | {np.mean(secs):.1f} |")
    lines += ["", "λ judged on the on-runs' candidates (rank 1 = lowest O + λ·P among them):", "",
              "| λ | mean O | O − off (mean) | O − off (worst) | bests in band |", "|---|---|---|---|---|"]
    for lam in (0.0, 0.005, 0.01, 0.02, 0.05, 0.1):
        o, d, band = [], [], 0
        for name in photos:
            runs, off = results.get(name, {}).get("on"), results.get(name, {}).get("off")
            for i, r in enumerate(runs or []):
                best = min(r["top"], key=lambda c: c["O"] + lam * c["prior"])
                o.append(best["O"])
                band += best["prior"] == 0.0
                if off:
                    d.append(best["O"] - off[i]["O"])
        if o:
            lines.append(f"| {lam:g} | {np.mean(o):.3f} | {np.mean(d) if d else 0:+.3f} | "
                         f"{max(d) if d else 0:+.3f} | {band}/{len(o)} |")
    return lines


def turned(scene, degrees: float):
    """``scene`` with its sun turned ``degrees`` about the world's vertical (z) axis."""
    a = np.radians(degrees)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return dataclasses.replace(scene, sun=dataclasses.replace(scene.sun, direction=rz @ scene.sun.direction))


def render_sheet(scene, pre, photo, analysis, best: dict, out: Path, turns, size, samples):
    """Cycles renders of each variant's best with the sun turned by each of ``turns``
    (degrees) → PNG."""
    from cloud_inverse.core.params import Params
    w, h = size
    sky = analysis.sky_for_frame(h, w)
    tiles = [(common.srgb8(photo.linear), "photo", None)]
    for v, p in best.items():
        params = Params.from_dict(p["params"])
        for deg in turns:
            (img, secs), = common.cycles_renders(turned(scene, deg), params, pre.k_max, sky, samples, [0],
                                                 (w, h), denoise=True)
            tiles.append((common.srgb8(img), f"{v} b{params.beta:.2f} g{params.g:.2f}"
                          + (f" sun+{deg:.0f}" if deg else ""), None))
            print(f"  render {v} sun+{deg:.0f}: {secs:.1f} s", flush=True)
    common.write_png(out, common.contact_sheet(tiles, height=h))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volume", default="wdas", help="wdas (the shared Disney cloud), procedural, or a .vdb")
    ap.add_argument("--photos", default=str(DATA / "photos"))
    ap.add_argument("--only", default=None, help="comma-separated photo stems (default: all)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--variants", default="off,on,band05,penalty,split")
    ap.add_argument("--out", default="/tmp/plaus")
    ap.add_argument("--cache", default=None, help="precompute cache folder (default: OUT/cache)")
    ap.add_argument("--render", default="", help="comma-separated photo stems to render (seed 0, off and on)")
    ap.add_argument("--sun-turn", type=float, default=40.0)
    ap.add_argument("--unturned", action="store_true", help="also render at the estimated sun")
    ap.add_argument("--render-size", default="160x120")
    ap.add_argument("--samples", type=int, default=32)
    a = ap.parse_args(argv)
    variants = [v for v in a.variants.split(",") if v]
    if not set(variants) <= set(VARIANTS):
        print(f"error: variants are {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    seeds = [int(x) for x in a.seeds.split(",")]
    vol = {"wdas": str(DATA / "volumes" / "wdas_cloud_sixteenth.vdb"), "procedural": None}.get(a.volume, a.volume)
    tag = a.volume if a.volume in ("wdas", "procedural") else Path(a.volume).stem
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = common.command_scene(vol, width=320, height=240)
    pre, t = common.precompute_cached(scene, PrecomputeConfig(seed=0), folder=a.cache or str(out / "cache"),
                                      log=print)
    ranges = default_ranges(scene.volume, scene.camera)
    only = set(a.only.split(",")) if a.only else None
    to_render = [x for x in a.render.split(",") if x]
    store = out / f"plausibility_{tag}.json"
    results, names = (json.loads(store.read_text()) if store.is_file() else {}), []
    for f, photo, analysis in analysed_photos(a.photos, only):
        names.append(f.stem)
        sky = analysis.sky_for_frame(pre.height, pre.width)
        results.setdefault(f.stem, {})
        for v in variants:
            runs = []
            for seed in seeds:
                est, secs = run_variant(pre, ranges, analysis, sky, v, seed)
                runs.append(row(est, secs))
                if seed == seeds[0] and v in ("off", "on"):
                    # the model's candidates, to judge by eye how distinct the top-k are
                    tiles = [(common.srgb8(photo.linear), f.stem[:24], None)]
                    tiles += [(common.srgb8(c.image), f"#{c.rank} O {c.O:.3f} b{c.params.beta:.2f} g{c.params.g:.2f}",
                               None) for c in est.candidates]
                    common.write_png(out / f"candidates_{tag}_{f.stem}_{v}.png",
                                     common.contact_sheet(tiles, height=pre.height))
                r = runs[-1]
                print(f"{f.stem[:34]:34s} {v:7s} seed {seed}: O {r['O']:.4f} P {r['prior']:.2f} β {r['beta']:.3f} "
                      f"g {r['g']:.2f} σ_t {r['sigma_t']:.4g} L_in {r['L_in']:.2f} ({secs:.1f} s)", flush=True)
            results[f.stem][v] = runs
        if f.stem in to_render:
            best = {v: results[f.stem][v][0] for v in ("off", "on") if v in results[f.stem]}
            render_sheet(scene, pre, photo, analysis, best, out / f"render_{tag}_{f.stem}.png",
                         ([0.0] if a.unturned else []) + [a.sun_turn],
                         tuple(int(x) for x in a.render_size.split("x")), a.samples)
        store.write_text(json.dumps(results, indent=1))
    shown = [v for v in VARIANTS if any(v in r for r in results.values())]
    print("\n".join(summary(results, shown, names)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
