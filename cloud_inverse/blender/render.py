"""Headless Cycles render of the current scene into a float array (tests, bench, demo).

The image goes through an OpenEXR file (32-bit float, linear scene values, no view
transform baked in) and comes back as (H, W, 4) float32 with row 0 at the TOP.
The view transform is set to Standard (exposure 0, gamma 1, no look) so what
Blender displays is sRGB(linear), the model's display convention.

A World is guaranteed (a black one is created when missing): without one Cycles
renders a heterogeneous VDB black.  Every other setting this
helper touches is restored afterwards, so rendering does not change the scene.
Works with Blender 4.2 and 5.x (``volume_biased`` exists only in 5.x).
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

from ..core.errors import CloudInverseError
from .world import ensure_world


class _Settings:
    """Set attributes and remember the old values, to restore them later."""

    def __init__(self):
        self._old = []

    def set(self, obj, attr, value):
        if not hasattr(obj, attr):
            return False
        self._old.append((obj, attr, getattr(obj, attr)))
        setattr(obj, attr, value)
        return True

    def restore(self):
        for obj, attr, value in reversed(self._old):
            try:
                setattr(obj, attr, value)
            except (AttributeError, TypeError, ValueError):
                pass
        self._old.clear()


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 4) float32, row 0 at the top, linear values of an EXR written by Blender."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        ch = img.channels
        buf = np.empty(w * h * ch, dtype=np.float32)
        img.pixels.foreach_get(buf)
        a = buf.reshape(h, w, ch)[::-1]  # Blender's pixel rows start at the bottom
        if ch == 3:
            a = np.concatenate([a, np.ones((h, w, 1), np.float32)], axis=-1)
        return np.ascontiguousarray(a[..., :4])
    finally:
        bpy.data.images.remove(img)


def render(scene=None, samples: int = 16, resolution: tuple[int, int] | None = None,
           volume_bounces: int | None = None, seed: int = 0, threads: int | None = None,
           film_transparent: bool | None = None, filter_size: float | None = None,
           volume_biased: bool | None = None, adaptive: bool = False, compositor: bool | None = None,
           denoise: bool = False, out_path: str | os.PathLike | None = None) -> tuple[np.ndarray, float]:
    """Render ``scene`` (default: the context scene) with Cycles on the CPU.

    samples: samples per pixel (adaptive sampling off unless ``adaptive``).
    resolution: (width, height) in pixels at 100 %; default: the scene's own.
    volume_bounces, seed, threads (None: Blender's automatic count), film_transparent
    (alpha = 1 − transmittance), filter_size (pixel filter width, px), volume_biased
    (5.x ray marching; ignored on 4.x), compositor (run the scene's compositor on the
    image: render.use_compositing, in 4.2 and 5.x alike): None leaves the scene's value.
    out_path: keep the EXR there (default: a temporary file, deleted).
    Returns (image (H, W, 4) float32 linear RGBA, row 0 at the top; wall seconds of
    the render call).
    """
    scene = scene if scene is not None else bpy.context.scene
    if scene.camera is None:
        raise CloudInverseError(f"scene '{scene.name}' has no active camera to render from")
    ensure_world(scene)
    s = _Settings()
    r, cy = scene.render, scene.cycles
    tmpdir = None
    try:
        s.set(r, "engine", "CYCLES")
        s.set(cy, "device", "CPU")
        s.set(cy, "samples", int(samples))
        s.set(cy, "use_adaptive_sampling", bool(adaptive))
        s.set(cy, "seed", int(seed))
        s.set(cy, "use_animated_seed", False)
        s.set(cy, "use_denoising", bool(denoise))
        if denoise:
            s.set(cy, "denoiser", "OPENIMAGEDENOISE")
            s.set(cy, "denoising_input_passes", "RGB_ALBEDO_NORMAL")
            s.set(cy, "denoising_use_gpu", False)
        if volume_bounces is not None:
            s.set(cy, "volume_bounces", int(volume_bounces))
            s.set(cy, "max_bounces", max(int(cy.max_bounces), int(volume_bounces)))
        if volume_biased is not None:
            s.set(cy, "volume_biased", bool(volume_biased))  # absent in 4.x: skipped
        if filter_size is not None:
            s.set(cy, "filter_width", float(filter_size))
        if film_transparent is not None:
            s.set(r, "film_transparent", bool(film_transparent))
        if compositor is not None:
            s.set(r, "use_compositing", bool(compositor))
        # the compositor on the CPU too: its GPU default (5.x) has no display context in
        # `blender -b` or the bpy module and printed EGL errors on every render there
        s.set(r, "compositor_device", "CPU")
        if threads is not None:
            s.set(r, "threads_mode", "FIXED")
            s.set(r, "threads", int(threads))
        if resolution is not None:
            s.set(r, "resolution_x", int(resolution[0]))
            s.set(r, "resolution_y", int(resolution[1]))
            s.set(r, "resolution_percentage", 100)
        s.set(r, "use_border", False)
        vs = scene.view_settings
        s.set(vs, "view_transform", "Standard")
        s.set(vs, "look", "None")
        s.set(vs, "exposure", 0.0)
        s.set(vs, "gamma", 1.0)
        imf = r.image_settings
        s.set(imf, "file_format", "OPEN_EXR")
        s.set(imf, "color_mode", "RGBA")
        s.set(imf, "color_depth", "32")
        s.set(imf, "exr_codec", "ZIP")
        if out_path is None:
            tmpdir = tempfile.TemporaryDirectory(prefix="ci_render_")
            path = Path(tmpdir.name) / "render.exr"
        else:
            path = Path(out_path).with_suffix(".exr")
            path.parent.mkdir(parents=True, exist_ok=True)
        s.set(r, "filepath", str(path))
        s.set(r, "use_file_extension", False)
        t0 = time.perf_counter()
        res = bpy.ops.render.render(write_still=True, scene=scene.name)
        wall = time.perf_counter() - t0
        if "FINISHED" not in res or not path.is_file():
            raise CloudInverseError(f"Cycles render failed (no image written to {path})")
        img = read_exr(path)
        return img, wall
    finally:
        s.restore()
        if tmpdir is not None:
            tmpdir.cleanup()
