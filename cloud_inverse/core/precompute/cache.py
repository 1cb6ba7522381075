"""Content-keyed on-disk cache of precomputed terms (``terms.Precomputed`` .npz).

The key hashes everything the result depends on: the volume's content hash, the
camera (matrix, lens, sensor, shift, resolution), the sun direction, the whole
PrecomputeConfig (grids, orders, k_max, tail nodes, samples, steps, seed) with the
resolved σ and g grids, and config.CODE_VERSION. A different key is a miss.
Each file carries a SHA-256 of its bytes in a sidecar; a file that fails the
checksum or Precomputed.load's validation is deleted and rebuilt, never used.
Writes go to a temporary file in the same folder and are renamed into place, so a
crash leaves no half-written entry.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .config import CODE_VERSION, PrecomputeConfig, g_grid, sigma_grid
from .engine import precompute
from ..terms import Precomputed


def default_dir() -> Path:
    base = os.environ.get("CLOUD_INVERSE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "cloud_inverse")
    return Path(base)


def cache_key(scene, config: PrecomputeConfig) -> str:
    """Hex digest of everything the precomputed terms depend on."""
    cam, sun = scene.camera, scene.sun
    doc = {
        "code_version": CODE_VERSION,
        "volume": scene.volume.content_hash(),
        "camera": {
            "matrix": np.round(cam.camera_to_world, 9).tolist(),
            "width": int(cam.width), "height": int(cam.height),
            "lens_mm": float(cam.lens_mm), "sensor": [float(cam.sensor_width_mm), float(cam.sensor_height_mm)],
            "fit": cam.sensor_fit, "shift": [float(cam.shift_x), float(cam.shift_y)],
            "aspect": [float(cam.pixel_aspect_x), float(cam.pixel_aspect_y)],
        },
        "sun": np.round(sun.direction, 12).tolist(),
        "config": config.to_dict(),
        "sigma": np.round(sigma_grid(config, scene.volume), 12).tolist(),
        "g": np.round(g_grid(config), 12).tolist(),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class PrecomputeCache:
    """Folder of ``<key>.npz`` + ``<key>.sha256``."""

    def __init__(self, folder=None):
        self.folder = Path(folder) if folder is not None else default_dir()

    def paths(self, key: str) -> tuple[Path, Path]:
        return self.folder / f"{key}.npz", self.folder / f"{key}.sha256"

    def load(self, key: str) -> Precomputed | None:
        """The cached entry, or None when absent; a corrupt entry is removed (None)."""
        data, check = self.paths(key)
        if not data.exists():
            return None
        try:
            want = check.read_text().strip()
            if _sha256(data) != want:
                raise ValueError("checksum mismatch")
            pre = Precomputed.load(data)
            if pre.meta.get("cache_key") != key:
                raise ValueError("entry holds another key")
            return pre
        except Exception:  # truncated, edited, unreadable: never use it
            self.remove(key)
            return None

    def store(self, key: str, pre: Precomputed) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        data, check = self.paths(key)
        pre.meta["cache_key"] = key
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=self.folder)
        os.close(fd)
        try:
            pre.save(tmp)
            digest = _sha256(Path(tmp))
            fd2, tmp2 = tempfile.mkstemp(prefix=".tmp-", suffix=".sha256", dir=self.folder)
            with os.fdopen(fd2, "w") as f:
                f.write(digest + "\n")
            # checksum first: a data file without a matching checksum is rejected anyway
            os.replace(tmp2, check)
            os.replace(tmp, data)
        finally:
            for p in (tmp,):
                if os.path.exists(p):
                    os.unlink(p)
        return data

    def remove(self, key: str) -> None:
        for p in self.paths(key):
            try:
                p.unlink()
            except FileNotFoundError:
                pass


def cached_precompute(scene, config: PrecomputeConfig | None = None, backend="auto", folder=None,
                      progress=None, cancel=None, use_cache: bool = True) -> Precomputed:
    """precompute() through the cache: a valid entry for the same key is returned as
    is (meta["cache_hit"] = True); otherwise it is computed, stored and returned.
    A cancelled run stores nothing (errors.Cancelled propagates)."""
    from . import backends
    # key by the real path count: 'auto' differs per backend, and a NumPy entry
    # (fewer paths) must not be served to an OpenCL user
    if isinstance(backend, str):
        backend = backends.get(backend)
    cfg = (config or PrecomputeConfig()).resolved(backend)
    cache = PrecomputeCache(folder)
    key = cache_key(scene, cfg)
    if use_cache:
        pre = cache.load(key)
        if pre is not None:
            pre.meta["cache_hit"] = True
            if progress is not None:
                progress(1.0, "cached")
            return pre
    pre = precompute(scene, cfg, backend=backend, progress=progress, cancel=cancel)
    pre.meta["cache_key"] = key
    if use_cache:
        cache.store(key, pre)
    pre.meta["cache_hit"] = False
    return pre
