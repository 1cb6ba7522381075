"""Blender side of the render-back experiment: the user's scene and the "photograph".

The neutral scene is what an artist starts from: the cloud's Volume object with a
default Principled Volume (Density 1), the camera, and a white sun of Strength 1 in
the case's direction. It is saved as a .blend, and the user's path runs on it.

The photograph is the same scene with the hidden parameters written in (by Apply's
own wiring, so a Density, Color or Strength means what it means to an artist) and
rendered in Cycles with a transparent film: the cloud's premultiplied radiance and
its alpha (1 − transmittance), the truth of where the cloud is. The sky and the haze
are put behind and in front of it afterwards (commands/experiment/photos.py), as a
camera sees them: L = (rgb + (1 − α)·sky)·a + (1 − a)·sky with a = e^{−κ_a t_c}.
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from . import render, scene_io
from .apply import apply_candidate
from .cloud_layers import core_volume, frame_volume


def build_neutral_scene(case, data_dir, folder) -> dict:
    """A fresh file holding the case's cloud, camera and sun, saved as
    ``folder/neutral.blend`` (a procedural cloud's VDB written beside it).

    Returns {'scene', 'volume', 'camera', 'sun' (bpy objects), 'blend' (Path),
    'frame' (camera distance and cloud radius, BU)}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vol, matrix, path = core_volume(case.volume, case.name, data_dir)
    cam, sun, frame = frame_volume(vol, case.width, case.height, case.view_elevation,
                                   case.sun_azimuth, case.sun_elevation)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    if path is not None:
        ob_v = scene_io.add_volume_from_file(path, scene, name="Cloud", matrix_world=matrix)
    else:
        ob_v = scene_io.add_volume_object(vol, folder, scene, name="Cloud")
    ob_c = scene_io.add_camera(cam, scene)
    ob_s = scene_io.add_sun(sun, scene, name="Sun")
    bpy.context.view_layer.update()
    blend = folder / "neutral.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()))
    return {"scene": scene, "volume": ob_v, "camera": ob_c, "sun": ob_s, "blend": blend, "frame": frame}


def render_photo_layer(objs: dict, params, k_max: int, samples: int, denoise: bool = True,
                       threads: int | None = None, seed: int = 1) -> tuple[np.ndarray, np.ndarray, float]:
    """Write ``params`` into the neutral scene ``objs`` (not saved) and render the cloud
    alone with a transparent film, no haze (κ_a is put in afterwards).

    Returns (rgb (H, W, 3) float32 linear premultiplied, alpha (H, W) float32 in [0, 1],
    render seconds)."""
    from dataclasses import replace
    scene = objs["scene"]
    apply_candidate(scene, objs["volume"], objs["sun"], replace(params, kappa_a=(0.0, 0.0, 0.0)),
                    k_max=k_max, sky_image=None)
    img, wall = render.render(scene, samples=samples, seed=seed, threads=threads, film_transparent=True,
                              denoise=denoise)
    return (np.maximum(img[..., :3], 0.0).astype(np.float32), np.clip(img[..., 3], 0.0, 1.0).astype(np.float32),
            wall)
