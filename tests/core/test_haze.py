"""κ_a's visibility (core.model.haze): the largest display change eq. 3 makes to a
candidate's model image, which Apply compares with one 8-bit level."""
import numpy as np

from cloud_inverse.core.colour import linear_to_srgb
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.model.haze import HAZE_VISIBLE, haze_effect, is_visible
from cloud_inverse.core.params import Params
from cloud_inverse.core.terms import Precomputed


def _pre(t_c=20.0, P=6):
    """3×4 image, P cloud pixels t_c BU from the eye, hand-made terms (test_model's shape)."""
    rng = np.random.default_rng(0)
    S, G = 5, 4
    return Precomputed(3, 4, np.arange(P, dtype=np.int32) * 2, np.full(P, t_c, np.float32),
                       np.linspace(-1, 1, P).astype(np.float32), rng.random(P).astype(np.float32),
                       np.linspace(0, 2, S), np.linspace(0, 0.9, G), rng.random((S, P)).astype(np.float32),
                       rng.random((S, P)).astype(np.float32), rng.random((2, G, S, P)).astype(np.float32),
                       np.array([2, 3]), meta={})


SKY = np.tile(np.array([0.1, 0.2, 0.6], np.float32), (3, 4, 1))


def test_haze_effect_is_the_display_change_of_eq3():
    pre = _pre()
    p = Params(L_in=2.0, g=0.3, sigma_t=1.0, beta=0.8, L_amb=0.1, kappa_a=(0.01, 0.02, 0.0), c_in=(1, 0.9, 0.8))
    # independently: the whole model image with and without κ_a, in display values
    with_k = model.compose_image(pre, p, SKY)
    without = model.compose_image(pre, Params(**{**p.to_dict(), "kappa_a": (0.0, 0.0, 0.0)}), SKY)
    want = np.abs(linear_to_srgb(with_k) - linear_to_srgb(without)).max()
    assert want > 0.01
    assert np.isclose(haze_effect(pre, p, SKY), want, rtol=1e-5)


def test_threshold_is_one_8bit_level_and_unknown_is_written():
    pre = _pre()
    p0 = Params(L_in=2.0, kappa_a=(0.0, 0.0, 0.0))
    assert haze_effect(pre, p0, SKY) == 0.0
    # L_in 0.3: a dim cloud (a pixel clamped at 1 in display would hide any haze)
    tiny = haze_effect(pre, Params(L_in=0.3, kappa_a=(0.0, 5e-5, 0.0)), SKY)   # 0.1 % at 20 BU
    seen = haze_effect(pre, Params(L_in=0.3, kappa_a=(0.0, 5e-3, 0.0)), SKY)   # 10 %
    assert 0.0 < tiny < HAZE_VISIBLE < seen
    assert HAZE_VISIBLE == 1.0 / 255.0
    assert not is_visible(tiny) and is_visible(seen) and is_visible(None)
    # a negative κ is written as 0 by Apply: no effect
    assert haze_effect(pre, Params(L_in=2.0, kappa_a=(-1.0, 0.0, 0.0)), SKY) == 0.0
