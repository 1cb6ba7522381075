"""Where the cloud stands in the frame: a camera that puts it into a photograph's sky.

A scene made for a photograph (``demo --photo``, the shared-photo sheets) frames its
cloud at the image centre (core.io.procedural.scene_for_volume). On a photograph whose
horizon lies at half its height, the ground then hides the cloud's lower half, and the
composite (paper Fig. 14) shows only its tops. :func:`frame_into_sky` moves the
camera back along its view axis (the cloud shrinks, its perspective stays) and shifts
the lens (Blender's Shift X/Y: the view direction, and so the light on the cloud,
stays) until the cloud's silhouette lies in the largest window of the sky region that
holds it, with a margin.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from .scene import Scene

#: the sky region is searched on a grid this many cells wide (a window is exact to a
#: cell; a 4000-px photo's region costs no more than a 320-px one's)
GRID_WIDTH = 96
#: the cloud fills at most this share of its window's width and height: a margin of
#: sky around it, as a photographer frames a cloud
FILL = 0.85
#: the cloud is never enlarged beyond its default framing (its pixel count, and so the
#: precompute's cost, would grow), nor shrunk below this (a few dozen pixels say little)
MIN_SCALE = 0.25
#: voxels denser than this share of the grid's maximum make the silhouette
DENSITY_SHARE = 0.05
#: at most this many voxel centres are projected for the silhouette
MAX_POINTS = 20000


@dataclasses.dataclass
class Framing:
    """What :func:`frame_into_sky` did: the cloud's scale against the default framing,
    its silhouette's box before and after (x0, y0, x1, y1) in pixels, the window of the
    sky region it was fitted into (pixels), and a note when it was left as it was."""

    scale: float
    box_before: tuple
    box_after: tuple
    window: tuple | None
    note: str = ""

    def to_dict(self) -> dict:
        r = lambda b: None if b is None else [round(float(v), 1) for v in b]
        return {"scale": round(float(self.scale), 4), "box_before": r(self.box_before),
                "box_after": r(self.box_after), "window": r(self.window), "note": self.note}


def cloud_points(scene: Scene, max_points: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    """World positions (N, 3) of the voxel centres that make the cloud's silhouette
    (density > DENSITY_SHARE × max), a seeded subsample of at most max_points."""
    d = np.asarray(scene.volume.density)
    idx = np.argwhere(d > DENSITY_SHARE * float(d.max())) if d.size and d.max() > 0 else np.zeros((0, 3))
    if len(idx) > max_points:
        idx = idx[np.random.default_rng(seed).choice(len(idx), max_points, replace=False)]
    ijk1 = np.c_[idx + 0.5, np.ones(len(idx))]
    return (ijk1 @ np.linalg.inv(scene.volume.world_to_index).T)[:, :3]


def silhouette_box(scene: Scene, points: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) pixels: the bounding box of ``points`` (N, 3) in the camera's
    image (x right, y down from the top edge)."""
    p = scene.camera.project(points)
    return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


def sky_windows(region: np.ndarray, grid_width: int = GRID_WIDTH):
    """Yield the maximal windows of a sky region as (x0, y0, x1, y1) fractions of the
    frame: axis-aligned rectangles wholly inside ``region`` ((H, W) bool) that cannot
    grow in any direction. On a grid of ``grid_width`` cells (area average ≥ 0.5: a
    cell is sky when most of it is), by the histogram-stack sweep, O(cells)."""
    region = np.asarray(region, bool)
    H, W = region.shape
    gw = max(1, min(int(grid_width), W))
    gh = max(1, int(round(H * gw / W)))
    cells = cv2.resize(region.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA) >= 0.5
    heights = np.zeros(gw + 1, np.int64)           # the sentinel column closes every bar
    for row in range(gh):
        heights[:gw] = np.where(cells[row], heights[:gw] + 1, 0)
        stack = []                                 # (start column, bar height)
        for col in range(gw + 1):
            h, start = int(heights[col]), col
            while stack and stack[-1][1] >= h:
                start, bh = stack.pop()
                if bh > 0 and (not stack or stack[-1][1] < bh) and bh > h:
                    yield start / gw, (row + 1 - bh) / gh, col / gw, (row + 1) / gh
            stack.append((start, h))


def _window_for(region: np.ndarray, box_w: float, box_h: float, W: int, H: int):
    """The sky window (pixels) in which a w × h box reaches the largest scale, and that
    scale: min(FILL·window / box) on each axis."""
    best, best_s = None, 0.0
    for x0, y0, x1, y1 in sky_windows(region):
        s = FILL * min((x1 - x0) * W / box_w, (y1 - y0) * H / box_h)
        if s > best_s:
            best, best_s = (x0 * W, y0 * H, x1 * W, y1 * H), s
    return best, best_s


def _dolly(scene: Scene, factor: float, pivot: np.ndarray) -> Scene:
    """The camera moved along the line from ``pivot`` (3,) through it to ``factor`` × its
    distance: the pivot's image stays, sizes there scale by 1 / factor."""
    m = scene.camera.camera_to_world.copy()
    m[:3, 3] = pivot + factor * (m[:3, 3] - pivot)
    cam = dataclasses.replace(scene.camera, camera_to_world=m,
                              clip_end=max(scene.camera.clip_end, factor * scene.camera.clip_end))
    return dataclasses.replace(scene, camera=cam)


def _shift_by(scene: Scene, dx: float, dy: float) -> Scene:
    """Lens shift that moves every image point by (dx, dy) pixels (right, down).
    Blender's shift is in units of the fitted sensor side (Camera.view_plane)."""
    cam = scene.camera
    fit = cam._fit()
    viewfac = float(cam.width) if fit == "HORIZONTAL" else cam.pixel_aspect_y / cam.pixel_aspect_x * cam.height
    # a view plane moved right shows the scene further left; one moved up, further down
    cam = dataclasses.replace(cam, shift_x=cam.shift_x - dx / viewfac,
                              shift_y=cam.shift_y + dy * cam.pixel_aspect_y / cam.pixel_aspect_x / viewfac)
    return dataclasses.replace(scene, camera=cam)


def frame_into_sky(scene: Scene, region: np.ndarray, seed: int = 0) -> tuple[Scene, Framing]:
    """The scene with its camera moved so that the cloud lies in the sky region.

    region: (h, w) bool, the photograph's sky region (PhotoAnalysis.region) at any size
    of the camera's aspect. Among the sky's maximal windows the one where the cloud's
    silhouette reaches the largest scale is chosen; the camera dollies back by 1/scale
    when the cloud does not fit at its default size (never forward: MIN_SCALE … 1), and
    the lens shift centres the silhouette in the window. The scene is returned as it
    was, with a note, when no window holds the cloud at MIN_SCALE.
    """
    W, H = scene.camera.width, scene.camera.height
    pts = cloud_points(scene, seed=seed)
    if len(pts) == 0:
        return scene, Framing(1.0, (0, 0, 0, 0), (0, 0, 0, 0), None, "empty volume: left as framed")
    before = silhouette_box(scene, pts)
    bw, bh = max(before[2] - before[0], 1.0), max(before[3] - before[1], 1.0)
    window, s = _window_for(region, bw, bh, W, H)
    if window is None or s < MIN_SCALE:
        return scene, Framing(1.0, before, before, window,
                              "the sky region holds no window for the cloud: left as framed")
    s = min(s, 1.0)
    out = scene
    if s < 1.0:
        lo, hi = scene.volume.world_bounds()
        out = _dolly(scene, 1.0 / s, 0.5 * (lo + hi))
    # shift is linear in pixels, but the dolly scales about the box centre's image, not
    # the silhouette's: measure after it
    b = silhouette_box(out, pts)
    tx, ty = 0.5 * (window[0] + window[2]), 0.5 * (window[1] + window[3])
    out = _shift_by(out, tx - 0.5 * (b[0] + b[2]), ty - 0.5 * (b[1] + b[3]))
    return out, Framing(s, before, silhouette_box(out, pts), window)


#: Composite into Photo warns when more than this share of the cloud lies over the ground
HIDDEN_WARN = 0.25


def hidden_share(pixels: np.ndarray, region: np.ndarray, width: int, height: int) -> float:
    """The share of the cloud's pixels that the photograph's ground hides in a composite.

    pixels: (P,) flat indices of the cloud's pixels in a height × width frame (the
    precompute's ``pixels``); region: (h, w) bool sky region at any size of the same
    aspect (resized to the frame, nearest). 0 when there are no cloud pixels."""
    pixels = np.asarray(pixels)
    if pixels.size == 0:
        return 0.0
    sky = cv2.resize(np.asarray(region, np.uint8), (int(width), int(height)), interpolation=cv2.INTER_NEAREST) > 0
    return float(1.0 - sky.reshape(-1)[pixels].mean())


def hidden_warning(share: float) -> list[str]:
    """Composite into Photo's warning when the ground hides much of the cloud."""
    if share <= HIDDEN_WARN:
        return []
    return [f"{share:.0%} of the cloud lies over the photograph's ground, which the composite keeps in front "
            "of it: raise the cloud or shift the camera's lens up (demo --framing sky does it for its own scene)"]
