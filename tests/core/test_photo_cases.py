"""commands/experiment/photo_cases.py and the pure parts of experiment photos: the
seeded hidden-parameter draws, their mapping to Params, the photograph's sky and haze,
and the summary."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from cloud_inverse.commands.experiment import photo_cases as pc
from cloud_inverse.commands.experiment import photos


def test_draws_are_seeded_and_do_not_depend_on_the_number_of_cases():
    a, b = pc.draw_cases(20, seed=3), pc.draw_cases(7, seed=3)
    assert a[:7] == b
    assert pc.draw_cases(20, seed=4)[0] != a[0]
    assert [c.name for c in a] == [f"case{i:02d}" for i in range(20)]
    for i, c in enumerate(a):
        assert (c.sky == "sunset") == (i % 5 == 4)
        assert (c.haze < 1.0) == (i % 7 == 3)
        assert 0.96 <= c.beta <= 0.999 and 0.5 <= c.g <= 0.9
        assert 0.05 <= c.sigma_frac <= 0.5 and 0.0 <= c.sun_azimuth <= 160.0
        assert max(c.c_in) == 1.0 and min(c.c_in) > 0.0
        assert c.jpeg == 0 or 85 <= c.jpeg <= 95
        assert c.volume.split(":")[0] in ("vdb", "procedural")
    assert len({c.volume for c in a}) > 4           # procedural clouds get their own seed


def test_params_in_blender_units():
    c = dataclasses.replace(pc.draw_case(0, 3), haze=0.8, ambient=0.2)
    p = c.params(sigma_hi=5.0, distance=40.0)
    assert p.sigma_t == pytest.approx(c.sigma_frac * 5.0)
    assert p.L_amb == pytest.approx(0.2 * c.L_in * p.sigma_t / np.pi)
    k = np.array(p.kappa_a)
    assert np.exp(-k.mean() * 40.0) == pytest.approx(0.8 ** np.mean(pc.HAZE_TINT), rel=1e-9)
    assert k[2] > k[1] > k[0] > 0                    # blue scatters out most
    clear = dataclasses.replace(c, haze=1.0).params(5.0, 40.0)
    assert max(abs(v) for v in clear.kappa_a) == 0.0


def test_photograph_sky_and_haze():
    h, w = 6, 8
    rgb = np.zeros((h, w, 3), np.float32)
    alpha = np.zeros((h, w), np.float32)
    rgb[2:4, 3:5], alpha[2:4, 3:5] = 0.5, 0.75
    sky = np.full((h, w, 3), 0.2, np.float32)
    pix = np.flatnonzero(alpha.ravel() > 0)
    pre = SimpleNamespace(pixels=pix, t_c=np.full(pix.size, 10.0, np.float32))
    clear = pc.Params(kappa_a=(0.0, 0.0, 0.0))
    L = photos.make_photograph(rgb, alpha, sky, pre, clear)
    assert np.allclose(L[alpha == 0], 0.2) and np.allclose(L[2, 3], 0.5 + 0.25 * 0.2)
    hazy = pc.Params(kappa_a=(0.01, 0.02, 0.03))
    H = photos.make_photograph(rgb, alpha, sky, pre, hazy)
    a = np.exp(-10.0 * np.array([0.01, 0.02, 0.03]))
    assert np.allclose(H[2, 3], L[2, 3] * a + (1 - a) * 0.2, atol=1e-6)
    assert np.allclose(H[alpha == 0], 0.2)        # clear sky rays see the sky


def test_sky_kinds(shared_data):
    for sky in ("synthetic", "sunset", *pc.SKY_PHOTOS):
        c = dataclasses.replace(pc.draw_case(0, 0, 64, 48), sky=sky)
        s = pc.case_sky(c, shared_data)
        assert s.shape == (48, 64, 3) and s.dtype == np.float32
        assert np.isfinite(s).all() and s.min() > 0
        if sky not in ("sunset",):
            assert s[..., 2].mean() > s[..., 0].mean()     # a blue day sky


def test_summary_and_table_of_rows():
    def row(i, applied, model, fail=False):
        c = pc.draw_case(0, i)
        r = {"case": c.to_dict(), "truth": c.params(5.0, 40.0).to_dict()}
        if fail:
            return {**r, "error": "estimate exited 2"}
        est = dict(r["truth"], L_in=r["truth"]["L_in"] * 1.1)
        return {**r, "O": {"applied": applied, "model": model, "neutral": 1.5, "reinhard": 0.4, "search_O": model,
                           "mask_iou": 0.95},
                "estimate": est, "errors": photos.param_errors(c.params(5.0, 40.0), est),
                "seconds": {"estimate_s": 10.0, "estimate.precompute_cached": True}}
    rows = [row(0, 0.05, 0.06), row(1, 0.12, 0.07), row(2, 0, 0, fail=True)]
    s = photos.summarise(rows)
    assert s["cases"] == 3 and s["failed"] == ["case02"]
    assert s["applied"]["max"] == pytest.approx(0.12) and s["applied_within_0.10"] == 1
    assert s["model_minus_applied_max"] == pytest.approx(0.05)
    assert s["errors_median_abs"]["L_in"] == pytest.approx(0.1)
    assert s["seconds_median"] == {"estimate_s": 10.0}
    lines = photos.table(rows)
    assert len(lines) == 5 and "case02" in lines[-1] and "+10 %" in lines[2]
