"""On-disk cache of precomputed terms: hit, stale miss, corrupt entry rebuilt, cancel."""
import numpy as np
import pytest

from cloud_inverse.core.precompute.cache import PrecomputeCache, cache_key, cached_precompute
from cloud_inverse.core.errors import Cancelled
from cloud_inverse.core.precompute import PrecomputeConfig, precompute
from cloud_inverse.core.scene import Sun

from helpers_volumes import sphere_scene

CFG = PrecomputeConfig(sigma_max=1.0, n_sigma=3, n_g=2, n_m=3, k_max=5, tail_beta=(0.0, 0.9, 1.0),
                       spp=8, ms_scale=1)


@pytest.fixture
def scene():
    return sphere_scene(n=24, radius=1.0, width=8, height=8, lens_mm=900.0)


def test_hit_returns_the_stored_terms(scene, tmp_path):
    a = cached_precompute(scene, CFG, backend="numpy", folder=tmp_path)
    assert a.meta["cache_hit"] is False and a.n_pixels > 0
    b = cached_precompute(scene, CFG, backend="numpy", folder=tmp_path)
    assert b.meta["cache_hit"] is True
    for k in ("pixels", "single", "ambient", "multiple", "tail", "depth"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert b.k_max == 5


def test_stale_key_misses(scene, tmp_path):
    k0 = cache_key(scene, CFG)
    cached_precompute(scene, CFG, backend="numpy", folder=tmp_path)
    other_cfg = PrecomputeConfig(**{**CFG.__dict__, "seed": 1})
    assert cache_key(scene, other_cfg) != k0
    moved = sphere_scene(n=24, radius=1.0, width=8, height=8, lens_mm=900.0)
    moved.sun = Sun(np.array([0.5, 0.3, -0.8]))
    assert cache_key(moved, CFG) != k0
    moved2 = sphere_scene(n=24, radius=1.0, width=8, height=8, lens_mm=900.0)
    moved2.volume.density[3, 3, 3] += 0.5
    assert cache_key(moved2, CFG) != k0
    c = cached_precompute(moved, CFG, backend="numpy", folder=tmp_path)
    assert c.meta["cache_hit"] is False


@pytest.mark.parametrize("damage", ["truncate", "flip", "checksum"])
def test_corrupt_entry_is_rebuilt_not_used(scene, tmp_path, damage):
    key = cache_key(scene, CFG)
    a = cached_precompute(scene, CFG, backend="numpy", folder=tmp_path)
    data, check = PrecomputeCache(tmp_path).paths(key)
    raw = data.read_bytes()
    if damage == "truncate":
        data.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":
        data.write_bytes(raw[:-100] + bytes([raw[-100] ^ 0xFF]) + raw[-99:])
    else:
        check.write_text("0" * 64)
    assert PrecomputeCache(tmp_path).load(key) is None            # detected, removed
    assert not data.exists()
    b = cached_precompute(scene, CFG, backend="numpy", folder=tmp_path)
    assert b.meta["cache_hit"] is False
    np.testing.assert_array_equal(a.single, b.single)             # same seed: same terms
    assert cached_precompute(scene, CFG, backend="numpy", folder=tmp_path).meta["cache_hit"] is True


def test_cancel_raises_promptly_and_stores_nothing(scene, tmp_path):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 3

    with pytest.raises(Cancelled):
        cached_precompute(scene, CFG, backend="numpy", folder=tmp_path, cancel=cancel)
    assert not any(tmp_path.iterdir())
    with pytest.raises(Cancelled):
        precompute(scene, CFG, backend="numpy", cancel=lambda: True)


def test_progress_is_monotone_and_reaches_one(scene):
    seen = []
    precompute(scene, CFG, backend="numpy", progress=lambda f, stage: seen.append((f, stage)))
    fr = [f for f, _ in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0 and all(isinstance(s, str) for _, s in seen)
