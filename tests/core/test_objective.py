"""Eq. 2 and the alternative metrics; the batched κ_a search; the fast paths against
the reference ones (exact display levels, model.cloud_terms, NumPy vs OpenCL)."""
import numpy as np

from cloud_inverse.core.model.visible import visible
import pytest

from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core.colour import display_levels
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.photo import cloud_histogram
from cloud_inverse.core.search import kappa_grid
from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges

from synthetic_case import TRUE, composed_source


@pytest.fixture(scope="module")
def case():
    pre, sky_img, _, px = composed_source(24, 32)
    return pre, sky_img, model.sky_at_pixels(pre, sky_img), px


def test_histograms_are_the_display_levels_normalised():
    rng = np.random.default_rng(0)
    lin = rng.random((3, 500)) ** 3
    h = objective.histograms(lin, 16)
    assert h.shape == (3, 16) and np.allclose(h.sum(1), 1)
    lv = display_levels(lin[1], 16)
    assert np.allclose(h[1], np.bincount(lv, minlength=16) / 500)


def test_rgb_histograms_take_pixels_last_channel():
    px = np.random.default_rng(7).random((2, 300, 3))
    h = objective.rgb_histograms(px, 8)
    assert h.shape == (2, 3, 8) and np.allclose(h[1, 2], objective.histograms(px[1, :, 2], 8))


def test_photo_histogram_is_the_objectives_histogram():
    rng = np.random.default_rng(1)
    img = rng.random((20, 30, 3)).astype(np.float32)
    mask = rng.random((20, 30)) < 0.5
    a = cloud_histogram(img, mask, 64)
    b = objective.histograms(img[mask].T, 64)
    assert np.allclose(a, b)


def test_level_lut_matches_exact_levels_away_from_boundaries():
    lut = objective.level_lut(64)
    x = np.random.default_rng(2).random(20000)
    exact = display_levels(x, 64)
    fast = lut[(x * (1 << objective.LUT_BITS)).astype(np.intp)]
    assert np.mean(fast != exact) < 1e-3


@pytest.mark.parametrize("metric", ["l1", "correlation", "chi2", "intersection", "bhattacharyya", "emd"])
def test_metrics_agree_with_opencv(metric):
    rng = np.random.default_rng(3)
    for _ in range(3):
        a, b = rng.random(32), rng.random(32)
        a[rng.random(32) < 0.2] = 0
        a, b = a / a.sum(), b / b.sum()
        ours = float(objective.hist_distance(a, b, metric))
        ref = objective.opencv_distance(a, b, metric)
        assert ours == pytest.approx(ref, rel=1e-4, abs=1e-5), metric
        assert float(objective.hist_distance(b, b, metric)) == pytest.approx(0, abs=1e-6)


def test_eq2_is_mean_over_channels_of_l1():
    rng = np.random.default_rng(4)
    h, t = rng.random((3, 8)), rng.random((3, 8))
    h, t = h / h.sum(1, keepdims=True), t / t.sum(1, keepdims=True)
    assert objective.objective(h, t) == pytest.approx(np.abs(h - t).sum() / 3)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_kappa_search_finds_the_true_kappa_per_channel(case, backend):
    pre, _, sky, px = case
    target = objective.histograms(px.T, 64)
    try:
        obj = objective.KappaObjective(pre, target, TRUE.c_in, sky, kappa_grid(synthetic_ranges()),
                                       backend=backend)
    except CloudInverseError:
        pytest.skip("no OpenCL device")
    o, kap = obj(np.stack([TRUE.vector(), TRUE.vector() * [1.3, 1, 1, 1, 1]]))
    assert o[0] < 0.01 and o[1] > 0.05
    assert np.allclose(kap[0], TRUE.kappa_a)
    assert obj.n_evals == 2


def test_opencl_and_numpy_paths_give_the_same_scores(case):
    pre, _, sky, px = case
    target = objective.histograms(px.T, 32)
    kap = kappa_grid(synthetic_ranges())
    a = objective.KappaObjective(pre, target, TRUE.c_in, sky, kap, backend="numpy", threads=2)
    try:
        b = objective.KappaObjective(pre, target, TRUE.c_in, sky, kap, backend="opencl")
    except CloudInverseError:
        pytest.skip("no OpenCL device")
    p5 = np.random.default_rng(5).random((7, 5)) * [10, 0.9, 1, 1, 1]
    sa, sb = a.channel_scores(p5), b.channel_scores(p5)
    # float32 sums in another order may move a pixel across a level boundary
    assert np.abs(sa - sb).max() <= 4.0 / pre.n_pixels and np.abs(sa - sb).mean() < 0.2 / pre.n_pixels


def test_term_table_matches_model_cloud_terms():
    pre = synthetic_precomputed(16, 20)
    pre.multiple = pre.multiple.astype(np.float16)
    pre.tail = pre.tail.astype(np.float16)
    p5 = np.random.default_rng(6).random((9, 5)) * [10, 0.9, 1, 1, 1]
    sun, amb, trans = model.cloud_terms(pre, p5)
    lit, tr = objective.TermTable(pre)(p5)
    assert np.allclose(lit, sun + amb, rtol=2e-5, atol=1e-6)
    assert np.allclose(tr, trans, rtol=1e-5)


def test_mean_terms_are_the_pixel_means_of_the_two_linear_parts():
    """mean_p(sun + amb) = L_in·A + L_amb·B: the brightness coordinates of the memetic
    search rest on it."""
    pre = synthetic_precomputed(16, 20)
    p5 = np.random.default_rng(8).random((9, 5)) * [10, 0.9, 1, 1, 1]
    table = objective.TermTable(pre)
    A, B = table.mean_terms(p5)
    sun, amb, _ = model.cloud_terms(pre, p5)
    assert A.shape == B.shape == (9,) and (A >= 0).all() and (B > 0).all()
    assert np.allclose(p5[:, 0] * A, sun.mean(-1), rtol=1e-4, atol=1e-7)
    assert np.allclose(p5[:, 4] * B, amb.mean(-1), rtol=1e-4, atol=1e-7)


def test_pixel_objective_is_zero_at_truth_and_grows_away(case):
    pre, _, sky, px = case
    obj = objective.KappaObjective(pre, px, TRUE.c_in, sky, kappa_grid(synthetic_ranges()), metric="pixel")
    o, kap = obj(np.stack([TRUE.vector(), TRUE.vector() * [0.7, 1, 1, 1, 1]]))
    assert o[0] < 1e-8 and o[1] > 1e-4
    assert np.allclose(kap[0], TRUE.kappa_a)


def test_bad_inputs_are_one_line_errors(case):
    pre, _, sky, px = case
    with pytest.raises(CloudInverseError):
        objective.KappaObjective(pre, np.ones((3, 8)) / 8, TRUE.c_in, sky, [0.0], metric="nope")
    with pytest.raises(CloudInverseError):
        objective.KappaObjective(pre, np.ones((8,)), TRUE.c_in, sky, [0.0])
    with pytest.raises(CloudInverseError):
        objective.KappaObjective(pre, np.ones((5, 3)), TRUE.c_in, sky, [0.0], metric="pixel")


@pytest.mark.parametrize("n_kappa", [None, 20])   # the float16 κ-vector form and the scalar one (K > 16)
def test_fused_kernel_counts_equal_the_per_pixel_reference_kernel(case, n_kappa):
    """The blocked, κ-vectorised fused kernel counts exactly what the straightforward
    per-pixel kernel counts, so O and the chosen κ are the same bit for bit."""
    pre, _, sky, px = case
    target = objective.histograms(px.T, 64)
    kap = kappa_grid(synthetic_ranges())
    if n_kappa:
        kap = np.linspace(0.0, kap.max(), n_kappa)
    try:
        obj = objective.KappaObjective(pre, target, TRUE.c_in, sky, kap, backend="opencl")
    except CloudInverseError:
        pytest.skip("no OpenCL device")
    assert obj.cl.fused
    p5 = np.random.default_rng(8).random((6, 5)) * [10, 0.9, 1, 1, 1]
    co = obj.terms.coefficients(p5)
    fast = obj.cl.counts_fused(co, obj.c_in)
    ref = obj.cl.counts_fused(co, obj.c_in, reference=True)
    # each histogram counts the pixels where that candidate's cloud is visible
    n_vis = visible(co["sig"], pre.depth).sum(-1)
    assert fast.shape == (6, kap.size, 3, 64) and (fast.sum(-1) == n_vis[:, None, None]).all()
    assert (n_vis < pre.n_pixels).any() and (n_vis > 0).all()
    assert np.array_equal(fast, ref)


def test_each_individual_lit_by_its_own_colour_scores_as_if_alone(case):
    """A per-individual light colour (objective ``light``, model.light_colour) gives every
    row the scores it gets from an objective lit by that colour alone, on the NumPy path,
    the OpenCL fused kernel and its per-pixel reference."""
    pre, _, sky, px = case
    target = objective.histograms(px.T, 32)
    kap = kappa_grid(synthetic_ranges())
    p5 = np.random.default_rng(9).random((5, 5)) * [10, 0.9, 1, 1, 1]
    colours = np.array([[1, 0.9, 0.8], [0.7, 0.8, 1], [1, 1, 1], [1, 0.5, 0.2], [0.9, 1, 0.95]], np.float32)
    rows = {r.tobytes(): c for r, c in zip(p5, colours)}
    light = lambda q: np.stack([rows[r.tobytes()] for r in np.atleast_2d(q)])
    for backend in ("numpy", "opencl"):
        try:
            lit = objective.KappaObjective(pre, target, TRUE.c_in, sky, kap, backend=backend, light=light)
        except CloudInverseError:
            continue
        together = lit.channel_scores(p5)
        for i in range(5):
            alone = objective.KappaObjective(pre, target, colours[i], sky, kap, backend=backend)
            assert np.array_equal(together[i], alone.channel_scores(p5[i:i + 1])[0]), (backend, i)
        if backend == "opencl":
            co = lit.terms.coefficients(p5)
            assert np.array_equal(lit.cl.counts_fused(co, colours), lit.cl.counts_fused(co, colours, reference=True))
