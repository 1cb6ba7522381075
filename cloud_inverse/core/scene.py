"""Plain scene types shared by every stage: no bpy here.

Conventions (used everywhere in the project):

* Lengths are Blender units (BU), in world space.
* Images are arrays of shape (H, W) or (H, W, C), row 0 at the TOP of the frame
  (like a photograph), column 0 at the left.
* A :class:`Volume` holds density on voxel centres: voxel (i, j, k) of ``density``
  sits at index coordinate (i, j, k) (OpenVDB convention), mapped to world by
  ``index_to_world``. Density is dimensionless (whatever the VDB grid holds);
  extinction in the model is ``sigma_t * density`` per BU, exactly as Cycles'
  Principled Volume computes it from Density = sigma_t.
* A :class:`Sun` is a parallel light; ``direction`` is the direction the light
  TRAVELS (from the sun towards the scene), a unit vector.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Volume:
    """Density grid with its voxel-index → world transform.

    density: (nx, ny, nz) float32, axis 0 is VDB/index x.
    index_to_world: (4, 4) float64 affine matrix, object transform included.
    """

    density: np.ndarray
    index_to_world: np.ndarray
    name: str = "volume"
    grid_name: str = "density"

    def __post_init__(self):
        self.density = np.ascontiguousarray(self.density, dtype=np.float32)
        self.index_to_world = np.asarray(self.index_to_world, dtype=np.float64).reshape(4, 4)
        if self.density.ndim != 3:
            raise ValueError(f"density must be 3-D, got shape {self.density.shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.density.shape)

    @property
    def world_to_index(self) -> np.ndarray:
        return np.linalg.inv(self.index_to_world)

    def world_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned world box (min (3,), max (3,)) of the voxel centres' hull,
        padded by half a voxel so it covers the voxels' extent."""
        n = np.array(self.shape, dtype=np.float64)
        corners = np.array([[x, y, z] for x in (-0.5, n[0] - 0.5)
                            for y in (-0.5, n[1] - 0.5) for z in (-0.5, n[2] - 0.5)])
        w = corners @ self.index_to_world[:3, :3].T + self.index_to_world[:3, 3]
        return w.min(axis=0), w.max(axis=0)

    def voxel_size(self) -> np.ndarray:
        """World length (BU) of one voxel step along each index axis, shape (3,)."""
        return np.linalg.norm(self.index_to_world[:3, :3], axis=0)

    def content_hash(self) -> str:
        """Stable hash of density values and transform (for cache keys)."""
        import hashlib
        h = hashlib.sha256()
        h.update(np.asarray(self.density.shape, np.int64).tobytes())
        h.update(self.density.tobytes())
        h.update(np.round(self.index_to_world, 9).tobytes())
        return h.hexdigest()


@dataclass
class Camera:
    """Perspective pinhole camera with Blender's view-plane conventions.

    camera_to_world: (4, 4) matrix (object matrix_world; scale is removed).
    lens_mm: focal length; sensor_width_mm / sensor_height_mm; sensor_fit in
    {'AUTO', 'HORIZONTAL', 'VERTICAL'}; shift_x / shift_y as in Blender (in units
    of the fitted sensor dimension); width/height in pixels (render resolution with
    the percentage applied); pixel_aspect_x/y as Blender's pixel aspect.
    """

    camera_to_world: np.ndarray
    width: int = 320
    height: int = 240
    lens_mm: float = 50.0
    sensor_width_mm: float = 36.0
    sensor_height_mm: float = 24.0
    sensor_fit: str = "AUTO"
    shift_x: float = 0.0
    shift_y: float = 0.0
    clip_start: float = 0.1
    clip_end: float = 1000.0
    pixel_aspect_x: float = 1.0
    pixel_aspect_y: float = 1.0

    def __post_init__(self):
        m = np.asarray(self.camera_to_world, dtype=np.float64).reshape(4, 4).copy()
        # Blender ignores object scale for camera rays: normalise the rotation part.
        m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0, keepdims=True)
        self.camera_to_world = m
        if self.sensor_fit not in ("AUTO", "HORIZONTAL", "VERTICAL"):
            raise ValueError(f"unknown sensor_fit {self.sensor_fit!r}")

    def _fit(self) -> str:
        if self.sensor_fit != "AUTO":
            return self.sensor_fit
        wx = self.pixel_aspect_x * self.width
        wy = self.pixel_aspect_y * self.height
        return "HORIZONTAL" if wx >= wy else "VERTICAL"

    def view_plane(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the view plane at distance 1 in camera space
        (Blender's BKE_camera_params_compute_viewplane with clip_start = 1)."""
        ycor = self.pixel_aspect_y / self.pixel_aspect_x
        sensor = self.sensor_height_mm if self.sensor_fit == "VERTICAL" else self.sensor_width_mm
        fit = self._fit()
        viewfac = float(self.width) if fit == "HORIZONTAL" else ycor * float(self.height)
        pixsize = sensor / self.lens_mm / viewfac
        xmin, xmax = -0.5 * self.width, 0.5 * self.width
        ymin, ymax = -0.5 * ycor * self.height, 0.5 * ycor * self.height
        dx, dy = self.shift_x * viewfac, self.shift_y * viewfac
        return ((xmin + dx) * pixsize, (xmax + dx) * pixsize,
                (ymin + dy) * pixsize, (ymax + dy) * pixsize)

    @property
    def position(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays through pixel centres.

        Returns origins (H, W, 3) and unit directions (H, W, 3), world space,
        row 0 = top of the frame.
        """
        xmin, xmax, ymin, ymax = self.view_plane()
        u = (np.arange(self.width) + 0.5) / self.width
        v = (np.arange(self.height) + 0.5) / self.height
        x = xmin + u * (xmax - xmin)
        y = ymax - v * (ymax - ymin)  # row 0 at the top
        X, Y = np.meshgrid(x, y)
        d_cam = np.stack([X, Y, -np.ones_like(X)], axis=-1)
        d = d_cam @ self.camera_to_world[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.position, d.shape).copy()
        return o, d

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) → pixel coordinates (N, 2) as (x right, y down from
        the top edge), in pixels; pixel centres are at half-integers."""
        w2c = np.linalg.inv(self.camera_to_world)
        p = np.asarray(points, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
        xmin, xmax, ymin, ymax = self.view_plane()
        x = p[:, 0] / -p[:, 2]
        y = p[:, 1] / -p[:, 2]
        px = (x - xmin) / (xmax - xmin) * self.width
        py = (ymax - y) / (ymax - ymin) * self.height
        return np.stack([px, py], axis=-1)


@dataclass
class Sun:
    """Parallel light. direction: (3,) unit vector the light travels along."""

    direction: np.ndarray
    name: str = "Sun"
    angle_rad: float = 0.0

    def __post_init__(self):
        d = np.asarray(self.direction, dtype=np.float64).reshape(3)
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n == 0:
            raise ValueError("sun direction must be a non-zero vector")
        self.direction = d / n

    @property
    def to_sun(self) -> np.ndarray:
        return -self.direction


@dataclass
class Scene:
    """Everything the precompute depends on."""

    volume: Volume
    camera: Camera
    sun: Sun
    meta: dict = field(default_factory=dict)
