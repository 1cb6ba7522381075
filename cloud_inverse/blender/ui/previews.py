"""Candidate thumbnails for the panel (bpy.utils.previews), from the model's images.

A preview holds display-encoded (sRGB) RGBA floats, rows from the bottom as Blender
stores them. Headless, ``icon_id`` stays 0 but the pixels are there (tests read them).
"""
from __future__ import annotations

import bpy
import bpy.utils.previews
import numpy as np

from ...core.colour import linear_to_srgb

THUMB_SIDE = 128
_COLLECTIONS: dict = {}


def _collection():
    pc = _COLLECTIONS.get("main")
    if pc is None:
        pc = _COLLECTIONS["main"] = bpy.utils.previews.new()
    return pc


def thumbnail_pixels(linear: np.ndarray, side: int = THUMB_SIDE) -> tuple[tuple[int, int], np.ndarray]:
    """(H, W, 3) linear image (row 0 at the top) → ((w, h), flat RGBA float32 display values,
    bottom row first), the longest side at most ``side`` pixels (nearest neighbour)."""
    img = np.asarray(linear, np.float32)[..., :3]
    h, w = img.shape[:2]
    f = min(1.0, side / max(h, w))
    th, tw = max(1, int(round(h * f))), max(1, int(round(w * f)))
    ys = np.minimum((np.arange(th) + 0.5) / f, h - 1).astype(int)
    xs = np.minimum((np.arange(tw) + 0.5) / f, w - 1).astype(int)
    small = linear_to_srgb(img[ys][:, xs])
    rgba = np.ones((th, tw, 4), np.float32)
    rgba[..., :3] = small[::-1]
    return (tw, th), rgba.ravel()


def key(scene, rank: int) -> str:
    return f"{scene.name}:{rank}"


def set_thumbnails(scene, images) -> None:
    """images: [(rank, (H, W, 3) linear)]; replaces the scene's previous thumbnails."""
    pc = _collection()
    prefix = f"{scene.name}:"
    for k in [k for k in pc.keys() if k.startswith(prefix)]:
        del pc[k]
    for rank, img in images:
        size, px = thumbnail_pixels(img)
        p = pc.new(key(scene, rank))
        p.image_size = size
        p.image_pixels_float.foreach_set(px)


def get(scene, rank: int):
    """The ImagePreview of a candidate, or None."""
    pc = _COLLECTIONS.get("main")
    return None if pc is None else pc.get(key(scene, rank))


def icon_id(scene, rank: int) -> int:
    p = get(scene, rank)
    return 0 if p is None else p.icon_id


classes = ()

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()


def unregister():
    for pc in _COLLECTIONS.values():
        bpy.utils.previews.remove(pc)
    _COLLECTIONS.clear()
    _unregister_classes()
