"""The light's colour per candidate (core/model/light_colour.py): the photo's brightest
cloud pixels less the sky the candidate shows through its own brightest pixels."""
import cv2
import numpy as np
import pytest

from cloud_inverse.core import pipeline
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.model.light_colour import EDGE_PX, SkyCorrectedLight, inner_depth
from cloud_inverse.core.model.objective import histograms
from cloud_inverse.core.model.visible import VISIBLE_DEPTH
from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges

from synthetic_case import composed_source

SKY = np.array([0.05, 0.09, 0.30])        # a blue sky behind the cloud (linear)


@pytest.fixture(scope="module")
def pre():
    return synthetic_precomputed(48, 64)


def _sky_px(pre):
    return np.broadcast_to(SKY.astype(np.float32), (pre.n_pixels, 3)).copy()


def test_inner_depth_is_the_silhouettes_erosion_at_every_sigma(pre):
    """σ·inner_depth ≥ ln 2 is the visible silhouette at σ eroded by EDGE_PX: one
    min-filter serves every candidate."""
    inner = inner_depth(pre)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * EDGE_PX + 1,) * 2)
    for sig in (0.03, 0.1, 0.5, 1.0):
        vis = np.zeros(pre.height * pre.width, np.uint8)
        vis[pre.pixels] = np.float32(sig) * pre.depth.astype(np.float32) >= VISIBLE_DEPTH
        er = cv2.erode(vis.reshape(pre.height, pre.width), disc, borderType=cv2.BORDER_REPLICATE)
        assert np.array_equal(er.ravel()[pre.pixels] > 0, np.float32(sig) * inner >= VISIBLE_DEPTH)


def test_a_thin_candidate_sheds_the_sky_a_dense_one_keeps_the_photos_colour(pre):
    """Bright pixels measured as c·X + τ̄·S̄ (a translucent cloud lit by a warm-white
    sun over a blue sky): the candidate whose own bright pixels show that τ̄ gets c
    back; a dense candidate (τ̄ ≈ 0) keeps the measured colour, the photo's c_in."""
    c_true = np.array([1.0, 0.95, 0.85])
    thin = np.array([[4.0, 0.7, 0.06, 1.0, 0.0]])
    dense = np.array([[4.0, 0.7, 1.0, 1.0, 0.0]])
    probe = SkyCorrectedLight(pre, _sky_px(pre), np.ones(3), SKY, np.ones(3))
    tau = probe.tau_bright(np.vstack([thin, dense]))
    assert tau[0] > 0.2 and tau[1] < 0.01
    bright = 0.6 * c_true + tau[0] * SKY                     # what the photo's brightest pixels hold
    c_photo = bright / bright.max()
    assert c_photo[2] > c_true[2] + 0.05                     # bluer than the light
    light = SkyCorrectedLight(pre, _sky_px(pre), bright, SKY, c_photo)
    c = light(np.vstack([thin, dense]))
    # the thin one's bright pixels, picked with the photo's colour, are the same ones
    assert np.allclose(c[0], c_true, atol=0.02), c[0]
    assert np.allclose(c[1], c_photo, atol=0.01), c[1]
    assert np.allclose(c.max(axis=1), 1.0)
    assert np.array_equal(light(thin), c[:1])                # remembered rows: the same answer


def test_a_sky_brighter_than_the_cloud_leaves_a_colour_not_a_black_channel(pre):
    from cloud_inverse.core.model.light_colour import FLOOR
    light = SkyCorrectedLight(pre, _sky_px(pre), np.array([0.1, 0.1, 0.1]), np.array([0.1, 0.2, 0.9]), np.ones(3))
    c = light(np.array([[4.0, 0.7, 0.06, 1.0, 0.0]]))[0]
    assert c.min() >= FLOOR - 1e-12 and c.max() == 1.0


def test_the_search_reports_each_candidates_own_colour():
    """With light stats the candidates carry the colour they were scored with (what Apply
    writes as the sun's colour); with light "photo" every candidate has the photo's c_in."""
    pre2, sky_img, _, px = composed_source(24, 32)
    hist = histograms(px.T, 32)
    c_photo = np.array([0.95, 0.97, 1.0])
    stats = (0.5 * c_photo, np.array([0.05, 0.1, 0.3]))
    base = dict(ranges=synthetic_ranges(), budget=200, plausible=False, starts=1)
    est = pipeline.estimate(pre2, pipeline.EstimateSettings(**base), target_hist=hist, c_in=c_photo, sky=sky_img,
                            light_stats=stats)
    light = SkyCorrectedLight(pre2, model.sky_at_pixels(pre2, sky_img), stats[0], stats[1], c_photo)
    for c in est.candidates:
        p = c.params
        want = light(np.array([[p.L_in, p.g, p.sigma_t, p.beta, p.L_amb]]))[0]
        assert np.allclose(p.c_in, want, atol=1e-6)
    off = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light="photo"), target_hist=hist, c_in=c_photo,
                            sky=sky_img, light_stats=stats)
    assert all(np.allclose(c.params.c_in, c_photo) for c in off.candidates)
