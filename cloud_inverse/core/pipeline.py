"""The estimation pipeline shared by the CLI, the demo and the Blender job (pure core).

precomputed terms + photo analysis (h_usr, c_in, L_sky) + settings
    → the optimiser (by default the memetic search: the paper's GA, then CMA-ES
      polishes; search.memetic) with the κ_a linear search
    → the top-k distinct candidates [(rank, O, Params, linear image (H, W, 3))].

With ``EstimateSettings.plausible`` (the default) the search prefers cloud-like β and
g between near-ties, the top-k are distinct looks (search.plausible, model.looks) and
every candidate's sun is one a sky can give, no bluer than white (model.light_colour.
sunlight); off, the search is the histogram's alone, as before the preference existed.

With the photograph's structure descriptors (model.structure, issue #17; from the
analysis' image and cloud mask) every candidate reports its structure distance D beside
O; with ``EstimateSettings.structure`` > 0 the search also scores O + w_s·D (off by
default: an option under measurement, notes in the issue).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .model import compose as model
from .errors import CloudInverseError
from .model import light_colour, looks, structure
from .model.objective import METRICS, KappaObjective
from .params import Params, Ranges
from .search import Problem, SearchResult, kappa_grid, optimizers, plausible as plaus
from .search.ga import GASettings
from .terms import Precomputed


@dataclass
class EstimateSettings:
    ranges: Ranges = field(default_factory=Ranges)
    # memetic (default: the paper's GA operators, then local CMA-ES polishes, both in
    # brightness coordinates, on the GA's budget; search.memetic) |
    # ga (the paper's, stopping on ε_O / n_suc / n_max) | ga_sga | cmaes | gd | gd1 | random
    optimizer: str = "memetic"
    ga: GASettings = field(default_factory=GASettings)
    objective: str = "l1"            # objective.METRICS
    seed: int = 0
    top_k: int = 5
    top_tol: float = 0.05            # distinct: Chebyshev distance in normalised parameters
    budget: int | None = None        # evaluations of one start; None = the GA's (n + (n−1)·n_max);
                                     # × ``starts`` for the memetic search; with ``plausible``
                                     # the band search adds BAND_SHARE × these
    threads: int = 2
    # the plausibility preference (search.plausible): between near-ties (O within λ =
    # search.plausible.WEIGHT) cloud-like β ≥ 0.97 and g 0.6–0.9 win, a search inside
    # that band supplies them, the top-k are distinct looks (model.looks), and the
    # sun's colour keeps R ≥ G ≥ B (within light_colour.SUN_SLACK)
    plausible: bool = True
    # w_s of the structure term (model.structure): the search scores O + w_s·D, D the
    # distance of the candidate's structure descriptors to the photograph's; 0 = off
    structure: float = 0.0
    # with ``plausible``: which of its two searches run on O + w_s·D (both | band |
    # rank: neither, D only ranks their merged candidates; search.plausible.search)
    structure_search: str = "both"
    # the light's colour c_in (model.light_colour): each candidate's own, the photo's
    # cloud colour less the sky it shows through, by "sky_corrected" (its brightest
    # cloud pixels) or "mean" (all of them); "histogram" (the colour whose display
    # means are the photo histogram's); each candidate keeping the better of two rules,
    # "both" (sky_corrected, mean) or "best" (sky_corrected, histogram; the default:
    # design notes, "c_in from the histogram's means"); or "photo" (the photo's c_in for
    # every candidate)
    light: str = "best"
    # independent starts of the memetic search (search.memetic's n_starts), each on the
    # whole budget, into one candidate list: one start alone ends in a wrong basin now
    # and then (render-back case08: O 0.096 at σ_t 4.0 against 0.065 at the true 2.1)
    starts: int = 2

    def eval_budget(self) -> int:
        one = self.budget or self.ga.n_individuals + (self.ga.n_individuals - 1) * self.ga.n_max
        return one * (max(1, int(self.starts)) if self.optimizer == "memetic" else 1)

    @classmethod
    def preset(cls, name: str = "default", **kw) -> "EstimateSettings":
        """'default': the memetic search on the GA's full budget (n + (n−1)·n_max
        evaluations; no ε_O stop, which on real photos ends the paper's GA within a few
        generations because O is already below 0.5 there). 'paper': the paper's GA with
        its stop rules ε_O = 0.5, n_suc = 20, n_max = 100 (§4.2, §5.1). kw override fields."""
        if name == "default":
            return cls(**kw)
        if name == "paper":
            kw.setdefault("ga", GASettings(eps_O=0.5, n_suc=20, n_max=100))
            return cls(optimizer="ga", **kw)
        raise CloudInverseError(f"unknown estimate preset '{name}' (default, paper)")


@dataclass
class Candidate:
    rank: int
    O: float
    params: Params
    image: np.ndarray                # (H, W, 3) linear, the model's prediction
    prior: float = 0.0               # plausibility penalty P in [0, 1) (0 when off); rank by O + λ·P
    structure: float | None = None   # structure distance D of ``image`` to the photo's (None: no photo descriptors)
    refined: bool = False            # O and image from Refine Best's quiet terms (core.refine), not the full ones


@dataclass
class Estimate:
    candidates: list
    search: SearchResult
    timings: dict
    refine: dict | None = None       # core.refine's report when the first candidate was refined


def resize_sky(sky: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w, 3) linear sky → (height, width, 3) float32 (area filter when shrinking)."""
    sky = np.asarray(sky, np.float32)
    if sky.ndim != 3 or sky.shape[2] != 3:
        raise CloudInverseError(f"sky image must be (H, W, 3), got {sky.shape}")
    if sky.shape[:2] == (height, width):
        return sky
    import cv2
    shrink = sky.shape[0] > height or sky.shape[1] > width
    return cv2.resize(sky, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def structure_target_of(analysis) -> np.ndarray | None:
    """The photograph's structure descriptors (structure.N_DESC,) from a PhotoAnalysis
    (its working linear image and cloud mask); None when it has neither."""
    photo, mask = _first(analysis, ("photo",)), _first(analysis, ("mask",))
    linear = _first(photo, ("linear",)) if photo is not None else None
    if linear is None or mask is None or not np.asarray(mask).any():
        return None
    return structure.photo_descriptors(linear, mask)


#: EstimateSettings.light's choices
LIGHT_RULES = ("sky_corrected", "mean", "histogram", "both", "best", "photo")


def light_stats_of(analysis):
    """(M (3,), S̄ (3,), Ī (3,)) of a PhotoAnalysis (PhotoAnalysis.light_stats) or None."""
    f = getattr(analysis, "light_stats", None)
    return f() if callable(f) else None


def analysis_inputs(analysis=None, target_hist=None, c_in=None, sky=None):
    """(h_usr (3, n_L), c_in (3,), sky (h, w, 3)) from a PhotoAnalysis or plain arrays."""
    if analysis is not None:
        target_hist = _first(analysis, ("histogram", "hist", "h_usr"))
        c_in = _first(analysis, ("c_in",))
        sky = _first(analysis, ("sky_linear", "sky", "sky_image"))
    if target_hist is None or c_in is None or sky is None:
        raise CloudInverseError("estimation needs the photo's cloud histogram, c_in and sky")
    return np.asarray(target_hist, np.float64), np.asarray(c_in, np.float64).reshape(3), np.asarray(sky)


def _first(obj, names):
    for n in names:
        v = obj.get(n) if isinstance(obj, dict) else getattr(obj, n, None)
        if v is not None:
            return v
    return None


def make_problem(pre: Precomputed, target, c_in, sky_image, settings: EstimateSettings,
                 progress=None, cancel=None, budget=None, structure_target=None, light_stats=None):
    """(Problem, objective) for the search; sky_image already at (pre.height, pre.width).
    With settings.plausible the candidates are distinct looks: images at least one
    histogram level (1/n_L) apart on average (model.looks). With settings.structure > 0
    the Problem scores the structure distance to ``structure_target`` (N_DESC,) too.
    light_stats (M (3,), S̄ (3,), Ī (3,)): the photo's bright cloud pixels' mean, the
    sky behind them and its whole cloud's mean (PhotoAnalysis.light_stats; without Ī
    "mean" and "both" fall back to "sky_corrected"): with settings.light other than
    "photo" each candidate is lit by its own c_in (model.light_colour); None: by
    ``c_in``. With settings.plausible every colour, ``c_in`` too, is kept to a sun's
    (light_colour.sunlight)."""
    if settings.objective not in METRICS:
        raise CloudInverseError(f"unknown objective '{settings.objective}' (choose from {', '.join(METRICS)})")
    if settings.light not in LIGHT_RULES:
        raise CloudInverseError(f"unknown light colour rule '{settings.light}' (choose from {', '.join(LIGHT_RULES)})")
    sky_px = model.sky_at_pixels(pre, sky_image)
    sun = light_colour.Sunlit if settings.plausible else (lambda rule: rule)
    if settings.plausible:
        c_in = light_colour.sun_colour(np.asarray(c_in, np.float64).reshape(3))
    light = None
    if settings.light != "photo" and light_stats is not None and settings.objective != "pixel":
        whole = light_stats[2] if len(light_stats) > 2 else None
        rules = {"sky_corrected": lambda: light_colour.BrightPixelLight(pre, sky_px, light_stats[0], light_stats[1], c_in),
                 "mean": lambda: light_colour.CloudMeanLight(pre, sky_px, whole, c_in),
                 "histogram": lambda: light_colour.DisplayMeanLight(pre, sky_px, target, c_in)}
        pairs = {"both": ("sky_corrected", "mean"), "best": ("sky_corrected", "histogram")}
        # "mean" and "both" need Ī, which analyses made before it was measured lack
        rule = "sky_corrected" if whole is None and settings.light in ("mean", "both") else settings.light
        light = (light_colour.BestOfLights([sun(rules[r]()) for r in pairs[rule]]) if rule in pairs
                 else sun(rules[rule]()))
    obj = KappaObjective(pre, target, c_in, sky_px, kappa_grid(settings.ranges),
                         metric=settings.objective, threads=settings.threads, light=light)
    look = looks.Looks(pre, sky_px, c_in, light=light) if settings.plausible else None
    st = None
    if settings.structure_search not in plaus.STRUCTURE_SCORED:
        raise CloudInverseError(f"unknown structure search '{settings.structure_search}' "
                                f"(choose from {', '.join(plaus.STRUCTURE_SCORED)})")
    if settings.structure > 0:
        if structure_target is None:
            raise CloudInverseError("the structure term needs the photograph's structure descriptors "
                                    "(its image and cloud mask)")
        st = structure.ModelStructure(pre, sky_px, c_in, structure_target, seed=settings.seed, light=light)
    prob = Problem(obj, settings.ranges, c_in, budget=budget, top_k=settings.top_k,
                   top_tol=settings.top_tol, progress=progress, cancel=cancel, look=look,
                   look_d=1.0 / obj.n_levels, structure=st, structure_weight=settings.structure)
    return prob, obj


def estimate(pre: Precomputed, settings: EstimateSettings | None = None, analysis=None, *,
             target_hist=None, c_in=None, sky=None, target_pixels=None, structure_target=None,
             light_stats=None, progress=None, cancel=None) -> Estimate:
    """Run the search; returns the top-k candidates with their predicted images.

    target_pixels: (P, 3) linear aligned source at ``pre.pixels`` (objective 'pixel' only).
    structure_target: (structure.N_DESC,) the photograph's structure descriptors (default:
    from ``analysis`` when given); each candidate's distance to them is reported, and the
    search scores it with settings.structure > 0.
    light_stats: (M (3,), S̄ (3,), Ī (3,)) for the per-candidate light colour (default: from
    ``analysis``, PhotoAnalysis.light_stats; none: every candidate lit by ``c_in``).
    """
    s = settings or EstimateSettings()
    t0 = time.perf_counter()
    hist, c_in, sky = analysis_inputs(analysis, target_hist, c_in, sky)
    if structure_target is None and analysis is not None:
        structure_target = structure_target_of(analysis)
    sky = resize_sky(sky, pre.height, pre.width)
    target = target_pixels if s.objective == "pixel" else hist
    if target is None:
        raise CloudInverseError("the pixel objective needs an aligned source image")
    runs = optimizers()
    if s.optimizer not in runs:
        raise CloudInverseError(f"unknown optimizer '{s.optimizer}' (choose from {', '.join(runs)})")
    budget = None if s.optimizer == "ga" else s.eval_budget()
    prob, obj = make_problem(pre, target, c_in, sky, s, progress, cancel, budget, structure_target,
                             light_stats if light_stats is not None else light_stats_of(analysis))
    t1 = time.perf_counter()

    def run(problem):
        if s.optimizer == "ga":
            return runs["ga"](problem, seed=s.seed, settings=s.ga)
        kw = {"settings": s.ga, "n_starts": max(1, int(s.starts))} if s.optimizer == "memetic" else {}
        return runs[s.optimizer](problem, seed=s.seed, **kw)

    try:
        res = plaus.search(run, prob, scored=s.structure_search) if s.plausible else run(prob)
    finally:
        obj.close()
    t2 = time.perf_counter()
    priors = res.prior or [0.0] * len(res.top)
    cands = [Candidate(i + 1, o, p, model.compose_image(pre, p, sky), float(q))
             for i, ((o, p), q) in enumerate(zip(res.top, priors))]
    if structure_target is not None:
        # on the full image and its visible pixels, as the photograph's: what the artist
        # compares (the search scored a pixel sample of it)
        for c in cands:
            c.structure = structure.candidate_distance(pre, c.image, c.params.sigma_t, structure_target,
                                                       seed=s.seed)
    t3 = time.perf_counter()
    return Estimate(cands, res, {"setup_s": t1 - t0, "search_s": t2 - t1, "images_s": t3 - t2,
                                 "n_evals": res.n_evals, "n_iterations": res.n_iterations,
                                 # generations evaluated = the initial one + n_iterations
                                 # memetic: per n_individuals evaluations (one GA generation's work)
                                 "ga_iteration_ms": 1000 * (t2 - t1) / (res.n_iterations + 1)
                                 if s.optimizer == "ga" else
                                 1000 * (t2 - t1) * s.ga.n_individuals / max(res.n_evals, 1)
                                 if s.optimizer == "memetic" else None,
                                 "objective_backend": obj.backend})
