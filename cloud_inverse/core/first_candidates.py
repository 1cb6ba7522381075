"""First candidates within seconds, refined when the full precompute is done (issue 15).

The full precompute of a new scene takes most of a minute on a laptop CPU, and the
search after it a few seconds; an artist who presses Estimate should not wait that
long to see what the photograph asks for. So when the full terms are not cached yet,
a quick precompute runs first — QUICK_SIDE of the image side (a quarter of the
pixels) and QUICK_PATHS of the paths per pixel, an eighth of the walk — and the
search on it gives a first ranked set (``publish``), shown while the full precompute
runs; the search on the full terms then replaces it. The quick terms are noisier and
coarser, so their candidates are a preview of the look, not the answer: on the bench
case (320×240, synthetic source) the quick best re-scored on the full terms was O
0.055 against the full search's 0.014, shown after 8.3 s where the full precompute and
search took 43 s (2 cores under load; ``bench --json`` reports ``first_candidates``).
"""
from __future__ import annotations

import dataclasses

from .errors import Cancelled, CloudInverseError
from .precompute import PrecomputeConfig, backends
from .precompute.cache import PrecomputeCache, cache_key, cached_precompute
from .scene import Scene

#: the quick precompute's image side and paths per pixel, as shares of the full one's
QUICK_SIDE = 0.5
QUICK_PATHS = 0.5
#: the quick pass's MS filter window at least (px; config.ms_window)
MIN_WINDOW = 3
#: below this many model pixels (width × height) the full precompute is quick already
MIN_PIXELS = 160 * 120


def quick_inputs(scene: Scene, config: PrecomputeConfig, backend) -> tuple[Scene, PrecomputeConfig]:
    """(scene, config) of the quick precompute: the camera at QUICK_SIDE of its width and
    height (the same framing: only the resolution changes), QUICK_PATHS of the paths
    of ``config`` as resolved for ``backend`` (a backend instance), filtered over at
    least MIN_WINDOW px. spp counts paths per filter window, and the automatic window
    follows the cloud's size in pixels: at a quarter of the pixels it can drop to 1 px
    (no filter, spp paths for every pixel), which made a quick pass as slow as the full one."""
    cam = scene.camera
    cam = dataclasses.replace(cam, width=max(8, int(round(cam.width * QUICK_SIDE))),
                              height=max(6, int(round(cam.height * QUICK_SIDE))))
    cfg = config.resolved(backend)
    return dataclasses.replace(scene, camera=cam), dataclasses.replace(
        cfg, spp=max(1, int(round(cfg.spp * QUICK_PATHS))), ms_scale=max(MIN_WINDOW, cfg.ms_scale or MIN_WINDOW),
        small_cloud_paths=False,   # a preview: its fewer pixels are not to cost the full pass's paths
        path_factor=1)             # nor the path factor's


def is_cached(scene: Scene, config: PrecomputeConfig, backend, folder=None) -> bool:
    """True when the cache holds an entry for (scene, config) on ``backend`` (an
    instance); checked by its file only, the checksum is read when it is loaded."""
    data, _ = PrecomputeCache(folder).paths(cache_key(scene, config.resolved(backend)))
    return data.exists()


def wants_quick(scene: Scene, config: PrecomputeConfig, backend, folder=None) -> bool:
    """A quick first pass pays off: the full terms are not cached and the model is large."""
    cam = scene.camera
    return cam.width * cam.height >= MIN_PIXELS and not is_cached(scene, config, backend, folder)


def estimate(scene: Scene, config: PrecomputeConfig, search, analysis, *, backend="auto", folder=None,
             progress=None, cancel=None, publish=None, quick: bool = True) -> dict:
    """Precompute (cached) and search for ``analysis`` (core photo analysis), with a
    quick first pass when :func:`wants_quick` (and ``quick``).

    publish(result) receives the quick pass's {"pre", "estimate", "sky", "first": True}
    before the full precompute starts; the return value is the full pass's {"pre",
    "estimate", "sky"}. progress(fraction, stage) spans both passes; cancel() → True
    raises errors.Cancelled from either.
    """
    from . import pipeline
    be = backends.get(backend) if isinstance(backend, str) else backend
    report = progress or (lambda f, s: None)

    def search_on(pre, lo, hi):
        sky = analysis.sky_for_frame(pre.height, pre.width)
        sub = lambda f, stg: report(lo + (hi - lo) * f, stg or "search")
        est = pipeline.estimate(pre, search, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky,
                                progress=sub, cancel=cancel, structure_target=pipeline.structure_target_of(analysis),
                                light_stats=pipeline.light_stats_of(analysis))
        return {"pre": pre, "estimate": est, "sky": sky}

    lo = 0.05
    if quick and publish is not None and wants_quick(scene, config, be, folder):
        qs, qcfg = quick_inputs(scene, config, be)
        try:
            qpre = cached_precompute(qs, qcfg, backend=be, folder=folder, cancel=cancel,
                                     progress=lambda f, s: report(0.05 + 0.1 * f, f"first look: {s}"))
            first = search_on(qpre, 0.15, 0.2)
        except Cancelled:
            raise
        except CloudInverseError:
            # a preview only: what fails at a quarter of the pixels (a cloud too small to
            # match there) is the full pass's to judge
            first = None
        if first is not None:
            publish({**first, "first": True})
        lo = 0.2
    pre = cached_precompute(scene, config, backend=be, folder=folder, cancel=cancel,
                            progress=lambda f, s: report(lo + (0.7 - lo) * f, s))
    return search_on(pre, 0.7, 1.0)
