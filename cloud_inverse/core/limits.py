"""Valid ranges of the numbers a user sets, in one place: the command line's options
(commands/common.py turns each into an argparse type) and the add-on's properties
(blender/ui/props.py takes their min/max from here) check the same numbers.

Each limit is (lo, hi), both inclusive; None means unbounded on that side. The reason
for each bound is beside it.
"""
from __future__ import annotations

import argparse
import math

#: px, the side of the model's image. Low: a histogram of cloud pixels needs a few
#: dozen pixels, and an 8 × 8 frame is the smallest that can hold them. High: the
#: precompute keeps ~4 KiB per cloud pixel (16 σ_t × 11 g nodes × the stored orders,
#: float32) besides the rays' per-pixel arrays, so 2048 × 2048 = 4.2 Mpx stays within
#: ~16 GiB even when the cloud fills the frame; the paper works at 320 × 240.
IMAGE_SIDE = (8, 2048)
#: px, the whole frame (width × height): 2048 × 1536, the same memory bound as above
#: with a 4:3 frame, ~12 GiB at worst
IMAGE_PIXELS = (64, 2048 * 1536)
#: the random seed: numpy takes any integer ≥ 0; Blender's IntProperty holds 31 bits
SEED = (0, 2 ** 31 - 1)
#: candidates kept: at least the best; each is one PNG and one entry of result.json
TOP_K = (1, 100)
#: GA generations: at least one; 10⁵ × 20 individuals is a day of search already
GENERATIONS = (1, 100_000)
#: GA individuals: tournament selection and two-point crossover need a pair of
#: parents and elitism keeps one more, so 4; beyond 1000 an iteration costs seconds
POPULATION = (4, 1000)
#: iterations without improvement before the GA stops (paper 20)
N_SUC = (1, 100_000)
#: independent starts of the memetic search (each a whole budget)
STARTS = (1, 16)
#: multiple-scattering paths per pixel of the precompute: ≥ 1; 10⁶ is hours of walks
SPP = (1, 1_000_000)
#: the precompute's path factor (× the resolved paths per pixel): 64× is an hour's walk
PATH_FACTOR = (1, 64)
#: histogram levels n_L: two is the least a histogram can tell apart; a 16-bit photo
#: has 65536 distinct values, so more levels only add empty bins
LEVELS = (2, 65536)
#: stop threshold ε_O of the objective: O is a distance (≥ 0); finite
EPS = (0.0, None)
#: Cycles samples per pixel: ≥ 1; beyond 2¹⁶ a render takes hours
SAMPLES = (1, 65536)
#: highest scattering order k_max (Cycles volume bounces = k_max − 1): single
#: scattering at least; Cycles' volume bounce count stops at 1024
K_MAX = (1, 1024)
#: voxels per side of the procedural cloud: a cloud needs a few voxels of soft edge
#: on each side; 1024³ float32 is 4 GiB
SHAPE_SIDE = (4, 1024)
#: model resolution as a percentage of the render's (the add-on's Resolution %)
RESOLUTION_PERCENT = (1, 100)
#: cloud pixels below which estimation is refused: a 64-level histogram cannot be
#: matched from fewer pixels than this (each level would hold under a pixel on average)
MIN_CLOUD_PIXELS = 16
#: cloud pixels per histogram level below which a warning says the match is coarse:
#: with fewer, most levels hold zero or one pixel and O is mostly sampling noise
PIXELS_PER_LEVEL = 4

#: a short reason shown with an out-of-range value, where the bound is not obvious
REASONS = {
    IMAGE_SIDE: "the precompute's memory grows with the pixel count",
    POPULATION: "tournament selection, crossover and elitism need 4",
}


def check(value, limits: tuple, what: str, finite: bool = True):
    """``value`` when it lies within ``limits`` (lo, hi; None: open) and, for floats,
    is finite; otherwise ValueError "<what> must be …, got <value>"."""
    lo, hi = limits
    if isinstance(value, float) and finite and not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        why = f" ({REASONS[limits]})" if limits in REASONS else ""
        raise ValueError(f"{what} must be {describe(limits)}, got {value}{why}")
    return value


def arg_type(limits_: tuple, what: str = "the value", kind=int):
    """An argparse ``type``: a ``kind`` (int, or float: finite) within ``limits_``, else
    ArgumentTypeError (argparse: exit 2, "argument --x: … must be …, got …")."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'a whole number' if kind is int else 'a number'}, got {text!r}") from None
        try:
            return check(v, limits_, what)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def describe(limits: tuple) -> str:
    """'between 8 and 2048', 'at least 0', 'at most 5' for the (lo, hi) ``limits``."""
    lo, hi = limits
    if lo is not None and hi is not None:
        return f"between {lo:g} and {hi:g}" if isinstance(lo, float) else f"between {lo} and {hi}"
    if lo is not None:
        return f"at least {lo:g}" if isinstance(lo, float) else f"at least {lo}"
    return f"at most {hi:g}" if isinstance(hi, float) else f"at most {hi}"


def cloud_pixel_notes(n_pixels: int, n_levels: int = 64) -> str | None:
    """A warning (str) when ``n_pixels`` cloud pixels are few for an ``n_levels``-level
    histogram; None when enough. ValueError below MIN_CLOUD_PIXELS."""
    if n_pixels < MIN_CLOUD_PIXELS:
        raise ValueError(f"the cloud covers only {n_pixels} pixel(s) of the model's image; at least "
                         f"{MIN_CLOUD_PIXELS} are needed to match a histogram (raise the resolution or "
                         "frame the cloud larger)")
    need = PIXELS_PER_LEVEL * n_levels
    if n_pixels < need:
        return (f"the cloud covers only {n_pixels} pixels of the model's image; a {n_levels}-level "
                f"histogram wants about {need} ({PIXELS_PER_LEVEL} per level) to be matched reliably: "
                "raise the resolution or frame the cloud larger")
    return None
